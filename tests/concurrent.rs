//! Two `run`s of one spec into one results folder, started together (a user starting the
//! same command twice, Slurm tasks sharing a folder): every cell is trained once, by one of
//! them, the other picks its record up, and both write the tables of a single run.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};

const BIN: &str = env!("CARGO_BIN_EXE_tactile-bench");

fn start(spec: &Path, out: &Path, log: &Path) -> std::process::Child {
    let log = std::fs::File::create(log).unwrap();
    Command::new(BIN).arg("run").arg(spec).arg("--out").arg(out).stdout(Stdio::null()).stderr(log).spawn().unwrap()
}

/// Lines of the logs that start computing cell `stem` (`[i/n] stem`).
fn computed(logs: &[String], stem: &str) -> usize {
    logs.iter().flat_map(|l| l.lines()).filter(|l| l.starts_with('[') && l.ends_with(&format!("] {stem}"))).count()
}

#[test]
fn two_concurrent_runs_into_one_folder_train_each_cell_once_and_give_the_tables_of_one_run() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: shared\n{}preprocess: {{ stride: 2 }}\nmodels: [{{name: persistence}}, {{name: mlp}}, {{name: actp, options: {{hidden: 24}}}}]\ntraining: {{ epochs: 4, patience: 0 }}\nevaluation: {{ ssim: false }}\nslip: {{ forest: {{ trees: 5 }} }}\nseeds: [1, 2]\n",
        common::synthetic_data_yaml(tmp.path())
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let single = tmp.path().join("single");
    assert!(start(&spec, &single, &tmp.path().join("single.log")).wait().unwrap().success());

    let shared = tmp.path().join("shared");
    let logs_at = [tmp.path().join("a.log"), tmp.path().join("b.log")];
    let mut runs: Vec<_> = logs_at.iter().map(|log| start(&spec, &shared, log)).collect();
    let ok: Vec<bool> = runs.iter_mut().map(|r| r.wait().unwrap().success()).collect();
    let logs: Vec<String> = logs_at.iter().map(|l| std::fs::read_to_string(l).unwrap()).collect();
    assert_eq!(ok, [true, true], "{logs:#?}");
    for stem in ["persistence-seed1", "persistence-seed2", "mlp-seed1", "mlp-seed2", "actp-seed1", "actp-seed2"] {
        assert_eq!(computed(&logs, stem), 1, "{stem} computed once: {logs:#?}");
    }
    let trained = logs.iter().map(|l| l.matches("training on").count()).sum::<usize>();
    assert_eq!(trained, 4, "mlp and actp, two seeds each, trained once: {logs:#?}");
    assert_eq!(common::table_files(&shared.join("shared")), common::table_files(&single.join("shared")));
    assert!(
        std::fs::read_dir(shared.join("shared/locks")).unwrap().flatten().all(|e| e.file_name() == ".takeover"),
        "no lock left behind"
    );
}
