//! The Slurm job array for real, on a one-node cluster (`.ci/slurm-up` installs and starts
//! one on localhost): `plan --slurm` for a small synthetic spec, `bash plan.sh` submits the
//! array (one task per cell) and the merge job, and the merged tables must equal a local run.
//! Skipped, with a message, only where `sbatch` / `squeue` are not installed. The spec is
//! synthetic (seconds per cell) rather than configs/ci.yaml (minutes), to keep CI short.

mod common;

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};
use tactile_bench::models::Registry;
use tactile_bench::runner::{run, RunOptions};

const BIN: &str = env!("CARGO_BIN_EXE_tactile-bench");

fn installed(tool: &str) -> bool {
    Command::new(tool).arg("--version").output().is_ok_and(|o| o.status.success())
}

/// Every log of the study's Slurm jobs, for a failure message.
fn logs(dir: &Path) -> String {
    let mut out = String::new();
    for e in std::fs::read_dir(dir.join("slurm")).into_iter().flatten().flatten() {
        out += &format!("--- {}\n{}\n", e.path().display(), std::fs::read_to_string(e.path()).unwrap_or_default());
    }
    out
}

#[test]
fn job_array_on_a_one_node_cluster_merges_to_the_local_tables() {
    if !installed("sbatch") || !installed("squeue") {
        eprintln!("SKIPPED tests/slurm.rs: sbatch/squeue are not installed (run .ci/slurm-up as root to install and start a one-node cluster)");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: slurm\n{}preprocess: {{ stride: 4 }}\nmodels: [{{name: persistence}}, {{name: mlp}}, {{name: actp, options: {{hidden: 8}}}}]\ntraining: {{ epochs: 2 }}\nevaluation: {{ ssim: false }}\nslip: {{ forest: {{ trees: 5 }} }}\nseeds: [1, 2]\nslurm: {{ cpus_per_task: 1, mem: 200M, time: \"00:05:00\" }}\n",
        common::synthetic_data_yaml(tmp.path())
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let local =
        run(&spec, &Registry::builtin(), &RunOptions { out: Some(tmp.path().join("local")), ..Default::default() })
            .unwrap();
    let reference = common::table_files(&local.dir);

    let shared = tmp.path().join("shared");
    let script = tmp.path().join("plan.sh");
    let o = Command::new(BIN)
        .arg("plan")
        .arg(&spec)
        .arg("--slurm")
        .arg("--out")
        .arg(&script)
        .arg("--results")
        .arg(&shared)
        .output()
        .unwrap();
    assert!(o.status.success(), "plan: {}", String::from_utf8_lossy(&o.stderr));
    let o = Command::new("bash").arg(&script).output().unwrap();
    let said = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "submission failed (is the cluster up? .ci/slurm-up): {said}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // "submitted array <id> (6 tasks) and merge job <id>; ..."
    let words: Vec<&str> = said.split_whitespace().collect();
    let array = words[2].to_string();
    let merge = words[words.iter().position(|w| *w == "job").unwrap() + 1].trim_end_matches(';').to_string();
    assert!(said.contains("(6 tasks)"), "{said}");

    let dir = shared.join("slurm");
    let start = Instant::now();
    loop {
        let q = Command::new("squeue").args(["-h", "-j", &format!("{array},{merge}"), "-o", "%i %T"]).output().unwrap();
        let queued = String::from_utf8_lossy(&q.stdout).into_owned();
        if queued.trim().is_empty() {
            break;
        }
        if start.elapsed() > Duration::from_secs(300) {
            let _ = Command::new("scancel").args([&array, &merge]).status();
            panic!("Slurm jobs still queued after 300 s:\n{queued}\n{}", logs(&dir));
        }
        std::thread::sleep(Duration::from_secs(1));
    }
    assert!(dir.join("tables.txt").is_file(), "the merge job wrote no tables:\n{}", logs(&dir));
    assert_eq!(common::table_files(&dir), reference, "merged tables differ from the local run:\n{}", logs(&dir));
    for i in 0..6 {
        assert!(dir.join(format!("slurm/{array}_{i}.out")).is_file(), "no log of task {i}:\n{}", logs(&dir));
    }
    eprintln!("slurm: array {array} (6 tasks) and merge {merge} finished in {:.1} s", start.elapsed().as_secs_f64());
}
