//! Cells run as separate processes (`run --cell I`, `run --shard k/n`, as Slurm array tasks
//! do), concurrently into one folder, then merged by `report`, or side by side in one process
//! (`run --jobs N`): the same table bytes as one plain run. And `plan --slurm` writes the
//! array for them.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use tactile_bench::models::Registry;
use tactile_bench::runner::{run, RunOptions};

const BIN: &str = env!("CARGO_BIN_EXE_tactile-bench");

fn yaml(root: &Path, splits: &str) -> String {
    format!(
        "name: cells\n{}preprocess: {{ stride: 4 }}\n{splits}models: [{{name: persistence}}, {{name: mlp}}]\ntraining: {{ epochs: 2 }}\nevaluation: {{ ssim: false }}\nslip: {{ forest: {{ trees: 5 }} }}\nseeds: [1, 2]\nslurm: {{ partition: debug, cpus_per_task: 3, mem: 2G, time: \"00:10:00\", extra: [\"--account=lab\"] }}\n",
        common::synthetic_data_yaml(root)
    )
}

/// The table files of a results folder.
fn tables(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let out = common::table_files(dir);
    assert!(out.contains_key("tables.txt") && out.contains_key("table5.csv"), "{:?}", out.keys());
    out
}

fn spawn(spec: &Path, out: &Path, args: &[&str]) -> Child {
    Command::new(BIN)
        .arg("run")
        .arg(spec)
        .arg("--out")
        .arg(out)
        .args(args)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap()
}

fn report(dir: &Path) {
    let o = Command::new(BIN).arg("report").arg(dir).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A plain run of `spec` under `root/plain`; returns its results folder.
fn plain(spec: &Path, root: &Path) -> PathBuf {
    let out =
        run(spec, &Registry::builtin(), &RunOptions { out: Some(root.join("plain")), ..Default::default() }).unwrap();
    out.dir
}

#[test]
fn cells_and_shards_merge_to_the_tables_of_one_run() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = common::write_spec(tmp.path(), &yaml(tmp.path(), ""));
    let reference = tables(&plain(&spec, tmp.path()));

    // Every cell as its own process, all at once, into one folder.
    let by_cell = tmp.path().join("by-cell");
    let children: Vec<Child> = (0..4).map(|i| spawn(&spec, &by_cell, &["--cell", &i.to_string()])).collect();
    for mut c in children {
        assert!(c.wait().unwrap().success());
    }
    let dir = by_cell.join("cells");
    assert!(!dir.join("tables.txt").exists(), "a single cell must not write tables");
    report(&dir);
    assert_eq!(tables(&dir), reference, "--cell 0..3 merged");

    // Two shards, one after the other.
    let sharded = tmp.path().join("sharded");
    for k in ["0/2", "1/2"] {
        assert!(spawn(&spec, &sharded, &["--shard", k]).wait().unwrap().success());
    }
    report(&sharded.join("cells"));
    assert_eq!(tables(&sharded.join("cells")), reference, "--shard 0/2 + 1/2 merged");

    // A missing cell makes the merge fail and names the record.
    let partial = tmp.path().join("partial");
    assert!(spawn(&spec, &partial, &["--cell", "1"]).wait().unwrap().success());
    let o = Command::new(BIN).arg("report").arg(partial.join("cells")).output().unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("persistence-seed1.json"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );

    let o = Command::new(BIN).arg("run").arg(&spec).args(["--cell", "4", "--dry-run"]).output().unwrap();
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--cell 4: the spec has 4 cells (indices 0..=3)"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = Command::new(BIN).arg("run").arg(&spec).args(["--shard", "2/2"]).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("--shard: expected k/n with 0 <= k < n"));
}

#[test]
fn cells_side_by_side_give_the_tables_of_one_after_the_other() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = common::write_spec(tmp.path(), &yaml(tmp.path(), "splits:\n  folds: { holdout: [2, 4] }\n"));
    let reference = tables(&plain(&spec, tmp.path()));
    let opts = RunOptions { out: Some(tmp.path().join("jobs")), jobs: 3, ..Default::default() };
    let side_by_side = run(&spec, &Registry::builtin(), &opts).unwrap();
    assert_eq!(tables(&side_by_side.dir), reference, "--jobs 3");
    // The records' scores and training curves too (their times and spec hash differ).
    let numbers = |p: PathBuf| {
        let r = tactile_bench::record::ResultRecord::read(&p).unwrap();
        let curves = r.training.as_ref().and_then(|t| t.report()).map(|t| (t.train_loss.clone(), t.val_loss.clone()));
        serde_json::to_string(&(r.trials, curves, r.provenance.cell_key)).unwrap()
    };
    for stem in ["mlp-seed1-fold2", "persistence-seed2-fold4", "mlp-seed2-fold4"] {
        let name = format!("records/{stem}.json");
        let same = numbers(side_by_side.dir.join(&name)) == numbers(tmp.path().join("plain/cells").join(&name));
        assert!(same, "{name}: other scores, curves or key at --jobs 3");
    }
}

#[test]
fn leave_one_object_out_folds_merge_too() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = common::write_spec(tmp.path(), &yaml(tmp.path(), "splits:\n  folds: { holdout: [2, 4] }\n"));
    let reference = tables(&plain(&spec, tmp.path()));
    let out = tmp.path().join("shards");
    let children: Vec<Child> = ["0/3", "1/3", "2/3"].iter().map(|k| spawn(&spec, &out, &["--shard", k])).collect();
    for mut c in children {
        assert!(c.wait().unwrap().success());
    }
    let dir = out.join("cells");
    for f in ["records/ground-truth-fold2.json", "records/ground-truth-fold4.json"] {
        assert!(dir.join(f).is_file(), "{f}");
    }
    report(&dir);
    assert_eq!(tables(&dir), reference);
}

#[test]
fn plan_writes_a_job_array_with_the_spec_resources() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = common::write_spec(tmp.path(), &yaml(tmp.path(), ""));
    let script = tmp.path().join("plan.sh");
    let shared = tmp.path().join("shared");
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
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&script).unwrap();
    for line in [
        "#SBATCH --array=0-3",
        "#SBATCH --partition=debug",
        "#SBATCH --cpus-per-task=3",
        "#SBATCH --mem=2G",
        "#SBATCH --time=00:10:00",
        "#SBATCH --account=lab",
        "#   0: records/persistence-seed1.json",
        "#   3: records/mlp-seed2.json",
        "exec \"$BIN\" run \"$SPEC\" --cell \"$SLURM_ARRAY_TASK_ID\" --out \"$OUT\"",
        "--dependency=afterok:",
    ] {
        assert!(text.contains(line), "missing {line:?} in\n{text}");
    }
    assert!(text.contains(&format!("#SBATCH --output={}/cells/slurm/%A_%a.out", shared.display())), "{text}");
    assert!(shared.join("cells/slurm").is_dir(), "the log folder exists before submission");
    // Every #SBATCH line comes before the first command.
    let first_command = text.lines().position(|l| !l.starts_with('#')).unwrap();
    assert!(text.lines().skip(first_command).all(|l| !l.starts_with("#SBATCH")));
    let o = Command::new("bash").arg("-n").arg(&script).output().unwrap();
    assert!(o.status.success(), "bash -n: {}", String::from_utf8_lossy(&o.stderr));

    let o = Command::new(BIN).arg("plan").arg(&spec).output().unwrap();
    let listing = String::from_utf8_lossy(&o.stdout);
    assert!(listing.contains("4 cells") && listing.contains("   3  mlp-seed2"), "{listing}");
}
