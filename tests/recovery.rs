//! Damaged files in a results folder: a record, checkpoint, forest or manifest that does not
//! parse is an error naming the file and the command that recovers it, and that command
//! brings the study back to the same tables.

mod common;

use std::path::{Path, PathBuf};
use tactile_bench::models::Registry;
use tactile_bench::runner::{run, RunOptions, Selection};
use tactile_bench::stream::{StreamOptions, StreamPredictor};

/// A small synthetic study (cell 0: persistence, cell 1: mlp), run once; returns the spec,
/// the results folder and its Markdown tables.
fn study(root: &Path) -> (PathBuf, PathBuf, String) {
    let yaml = format!(
        "name: recover\n{}preprocess: {{ scaler_fit: train, stride: 2 }}\nmodels:\n  - name: persistence\n  - name: mlp\ntraining: {{ epochs: 2, threads: 1 }}\nslip: {{ forest: {{ trees: 5 }}, horizons: [5] }}\noutput: {{ dir: {}, formats: [markdown] }}\n",
        common::synthetic_data_yaml(root),
        root.join("results").display()
    );
    let spec = common::write_spec(root, &yaml);
    let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    let tables = std::fs::read_to_string(out.dir.join("tables.md")).unwrap();
    (spec, out.dir, tables)
}

/// Cuts a file to half its bytes, as a full disk or a partial copy would.
fn damage(path: &Path) {
    let bytes = std::fs::read(path).unwrap();
    std::fs::write(path, &bytes[..bytes.len() / 2]).unwrap();
}

fn report(dir: &Path) -> anyhow::Result<String> {
    tactile_bench::report::report(dir, &[tactile_bench::spec::Format::Markdown], None)
}

fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "message {msg:?} lacks {p:?}");
    }
}

/// The recovery the message names: `run SPEC --cell 1 --force`.
fn recompute_cell_1(spec: &Path) {
    run(spec, &Registry::builtin(), &RunOptions { force: true, select: Selection::Cell(1), ..Default::default() })
        .unwrap();
}

#[test]
fn a_damaged_record_names_the_file_and_the_cell_to_recompute() {
    let root = tempfile::tempdir().unwrap();
    let (spec, dir, tables) = study(root.path());
    let record = dir.join("records/mlp-seed42.json");
    damage(&record);
    let e = format!("{:#}", report(&dir).unwrap_err());
    let cmd = "`tactile-bench run SPEC.yaml --cell 1 --force`";
    assert_has(
        &e,
        &[&record.display().to_string(), "damaged or unreadable result record", "recompute cell 1 (mlp-seed42)", cmd],
    );
    assert_has(&e, &["(SPEC.yaml: the spec named `recover`)"]);
    assert_has(&e, &[&format!("then `tactile-bench report {}`", dir.display())]);
    recompute_cell_1(&spec);
    report(&dir).unwrap();
    assert_eq!(std::fs::read_to_string(dir.join("tables.md")).unwrap(), tables);
}

#[test]
fn a_damaged_checkpoint_names_the_file_and_force_retrains_the_cell() {
    let root = tempfile::tempdir().unwrap();
    let (spec, dir, tables) = study(root.path());
    // Killed after training, before the record: the run needs the checkpoint.
    std::fs::remove_file(dir.join("records/mlp-seed42.json")).unwrap();
    let best = common::weights_of(&root.path().join("results/weights"), "mlp-seed42")[0].join("best.safetensors");
    damage(&best);
    let e = format!("{:#}", run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap_err());
    let cmd = format!("`tactile-bench run {} --cell 1 --force` recomputes the cell", spec.display());
    assert_has(&e, &[&best.display().to_string(), "damaged or unreadable checkpoint", &cmd, "retrained from scratch"]);
    // Nothing was removed without --force: the study is as it was found.
    assert!(best.exists() && dir.join("records/persistence-seed42.json").exists());
    recompute_cell_1(&spec);
    report(&dir).unwrap();
    assert_eq!(
        std::fs::read_to_string(dir.join("tables.md")).unwrap(),
        tables,
        "retrained from scratch: the same numbers"
    );
}

#[test]
fn a_damaged_forest_names_the_file_and_the_cell_to_recompute() {
    let root = tempfile::tempdir().unwrap();
    let (spec, dir, _) = study(root.path());
    let forest = dir.join("forests/mlp-seed42-h5.safetensors");
    damage(&forest);
    let registry = Registry::builtin();
    let Err(e) = StreamPredictor::load(&dir, Some("mlp"), &registry, &StreamOptions::default()) else {
        panic!("a damaged forest loaded")
    };
    let e = format!("{e:#}");
    assert_has(&e, &[&forest.display().to_string(), "damaged or unreadable slip forest file", "--cell 1 --force"]);
    recompute_cell_1(&spec);
    StreamPredictor::load(&dir, Some("mlp"), &registry, &StreamOptions::default()).expect("recovered");
}

#[test]
fn a_damaged_manifest_names_the_file_and_the_run_that_rewrites_it() {
    let root = tempfile::tempdir().unwrap();
    let (spec, dir, tables) = study(root.path());
    let manifest = dir.join("manifest.json");
    damage(&manifest);
    let e = format!("{:#}", report(&dir).unwrap_err());
    let cmd = format!("`tactile-bench run SPEC.yaml --out {}`", root.path().join("results").display());
    assert_has(
        &e,
        &[&manifest.display().to_string(), "damaged or unreadable run manifest", &cmd, "finished cells are reused"],
    );
    run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    assert_eq!(std::fs::read_to_string(dir.join("tables.md")).unwrap(), tables);
}
