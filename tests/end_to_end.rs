//! End to end: a spec runs through data → models → eval → report; `report` re-renders the
//! same bytes; finished cells are cached; bad input leaves no partial result.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use tactile_bench::data::splits::Role;
use tactile_bench::models::Registry;
use tactile_bench::record::{Manifest, ResultRecord, Training};
use tactile_bench::runner::{run, RunOptions};

fn spec_yaml(root: &Path, models: &[&str]) -> String {
    spec_yaml_with(root, &models.iter().map(|m| format!("  - name: {m}\n{}", small_options(m))).collect::<String>())
}

/// Options that keep the costliest models fast here: CDNA on 16×16 images (the smallest that
/// standard SSIM takes; the architecture is the same, its 64×64 training step takes about a
/// minute on a 2-core machine).
fn small_options(model: &str) -> &'static str {
    match model {
        "cdna" => "    options: { image_size: 16 }\n",
        _ => "",
    }
}

/// A synthetic-data spec whose `models:` list is `models` (YAML list items).
fn spec_yaml_with(root: &Path, models: &str) -> String {
    format!(
        "name: e2e\n{}preprocess: {{ scaler_fit: train, stride: 4 }}\nmodels:\n{models}training: {{ epochs: 2, threads: 1 }}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(root),
        root.join("results").display()
    )
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_file() && e.file_name() != Manifest::FILE)
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect()
}

#[test]
fn synthetic_study_writes_records_and_tables_that_report_reproduces() {
    let tmp = tempfile::tempdir().unwrap();
    let registry = Registry::builtin();
    let models: Vec<&str> = registry.names();
    let spec = common::write_spec(tmp.path(), &spec_yaml(tmp.path(), &models));
    let out = run(&spec, &registry, &RunOptions::default()).unwrap();
    assert!(out.tables.contains("Table 1: Model features"), "{}", out.tables);
    assert!(out.tables.contains("Persistence"));

    let manifest = Manifest::read(&out.dir).unwrap();
    assert_eq!(manifest.models, models);
    for rec in &manifest.records {
        let r = ResultRecord::read(&out.dir.join(rec)).unwrap();
        assert_eq!(r.provenance.spec_hash, manifest.spec_hash);
        assert_eq!(r.provenance.machine.threads, 1);
        assert!(!r.provenance.git_commit.is_empty() && !r.provenance.data_hash.is_empty());
        assert!(r.provenance.crates.contains_key("candle-core"));
        assert!(r.trials.iter().any(|t| t.role == Role::TestSeen));
        assert!(r.trials.iter().any(|t| t.role == Role::TestNovel));
        for t in r.trials.iter().filter(|t| t.role.is_test()) {
            assert_eq!(t.taxels.mae.len(), 10);
            assert!(t.taxels.ssim_study.is_some() && t.taxels.psnr_standard.is_some());
        }
    }
    for name in
        ["tables.txt", "tables.md", "tables.tex", "tables.json", "table1.csv", "table2.csv", "table3.csv", "table4.csv"]
    {
        assert!(out.dir.join(name).is_file(), "missing {name}");
    }

    for m in &models {
        for ext in ["png", "svg"] {
            let fig = out.dir.join(format!("figures/prediction-{m}.{ext}"));
            assert!(std::fs::metadata(&fig).is_ok_and(|m| m.len() > 1000), "missing figure {}", fig.display());
        }
    }

    let before = files(&out.dir);
    let printed =
        tactile_bench::report::report(&out.dir, &tactile_bench::spec::OutputSpec::default().formats, None).unwrap();
    assert_eq!(printed, out.tables);
    assert_eq!(files(&out.dir), before, "report must re-render the same bytes");

    // A second run finds every cell cached and prints the same tables.
    let again = run(&spec, &registry, &RunOptions::default()).unwrap();
    assert_eq!(again.tables, out.tables);
    let dry = run(&spec, &registry, &RunOptions { dry_run: true, ..Default::default() }).unwrap();
    assert_eq!(dry.tables.matches("cached").count(), models.len(), "{}", dry.tables);
}

/// The record's first test trial score and that trial scaled independently of the runner
/// (scaler fitted on the train folder).
fn first_test_trial<'a>(
    spec_path: &Path,
    rec: &'a ResultRecord,
) -> (&'a tactile_bench::eval::TrialScore, tactile_bench::data::ScaledTrial) {
    let spec = tactile_bench::spec::load_spec(spec_path).unwrap();
    let ds = tactile_bench::data::source::load_dataset(&spec.data, &spec.preprocess).unwrap();
    let train: Vec<_> = ds.trials.iter().filter(|t| t.folder == "train").collect();
    let scaler = tactile_bench::data::scaler::Scaler::fit(&train);
    let score = rec.trials.iter().find(|t| t.role.is_test()).unwrap();
    (score, scaler.apply(ds.trials.iter().find(|t| t.name == score.trial).unwrap()))
}

#[test]
fn persistence_scores_equal_an_independent_computation() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: p\n{}preprocess: {{ scaler_fit: train }}\nmodels: [{{name: persistence}}]\nevaluation: {{ ssim: false }}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec_path = common::write_spec(tmp.path(), &yaml);
    let registry = Registry::builtin();
    let out = run(&spec_path, &registry, &RunOptions::default()).unwrap();
    let rec = ResultRecord::read(&out.dir.join("records/persistence-seed42.json")).unwrap();

    // Recompute t+1 and t+10 MAE of the first test trial from the scaled data directly.
    let (score, scaled) = first_test_trial(&spec_path, &rec);
    let frame = |i: usize| &scaled.tactile[i * 48..(i + 1) * 48];
    let windows = scaled.len() - 20 + 1;
    assert_eq!(score.windows, windows);
    for step in [0usize, 9] {
        let mut sum = 0.0f64;
        for s in 0..windows {
            let (last, target) = (frame(s + 9), frame(s + 10 + step));
            sum += last.iter().zip(target).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / 48.0;
        }
        let expected = sum / windows as f64;
        assert!(
            (score.taxels.mae[step] - expected).abs() < 1e-9,
            "step {step}: {} vs {expected}",
            score.taxels.mae[step]
        );
    }
}

#[test]
fn a_split_that_selects_nothing_fails_before_writing_anything() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = spec_yaml(tmp.path(), &["persistence"])
        + "splits:\n  train: { folder: train }\n  test_seen: { folder: test, objects: [2] }\n  test_novel: { folder: test, seen: false }\n";
    let spec = common::write_spec(tmp.path(), &yaml);
    let err = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("splits.test_seen: selects no trial"), "{err}");
    assert!(!tmp.path().join("results").exists(), "nothing may be written");
}

#[test]
fn an_unknown_object_id_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = spec_yaml(tmp.path(), &["persistence"]) + "splits:\n  train: { folder: train, objects: [1, 99] }\n";
    let spec = common::write_spec(tmp.path(), &yaml);
    let err = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("splits.train.objects[1]: object 99 does not exist"), "{err}");
}

#[test]
fn cli_exits_non_zero_with_the_error_on_stderr() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = common::write_spec(tmp.path(), "name: x\nmodels: [{name: persistence}]\npreprocess: {horizon: 0}\n");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tactile-bench")).arg("run").arg(&spec).output().unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("preprocess.horizon: must be >= 1, got 0"), "{stderr}");
}

/// `evaluation.test_stride: 3` scores test windows 0, 3, 6, ... (every model and the slip test
/// times alike), and the tables say so.
#[test]
fn test_stride_thins_the_scored_test_windows() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: p\n{}preprocess: {{ scaler_fit: train }}\nmodels: [{{name: persistence}}]\nevaluation: {{ ssim: false, test_stride: 3 }}\nslip: {{ forest: {{ trees: 5 }} }}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec_path = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec_path, &Registry::builtin(), &RunOptions::default()).unwrap();
    let rec = ResultRecord::read(&out.dir.join("records/persistence-seed42.json")).unwrap();
    let (score, scaled) = first_test_trial(&spec_path, &rec);
    let frame = |i: usize| &scaled.tactile[i * 48..(i + 1) * 48];
    let starts: Vec<usize> = (0..scaled.len() - 20 + 1).step_by(3).collect();
    assert_eq!(score.windows, starts.len());
    let sum: f64 = starts
        .iter()
        .map(|&s| frame(s + 9).iter().zip(frame(s + 19)).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / 48.0)
        .sum();
    assert!((score.taxels.mae[9] - sum / starts.len() as f64).abs() < 1e-9);
    let trace = rec.slip.iter().find_map(|s| s.trace.as_ref()).expect("a slip trace");
    assert_eq!(trace.stride, 3);
    assert!(rec.trace.as_ref().unwrap().steps.iter().all(|s| s.stride == 3));
    assert!(out.tables.contains("one window in 3 (evaluation.test_stride = 3"), "{}", out.tables);
}

#[test]
fn real_data_persistence_scores_every_test_window() {
    let Some(dir) = common::real_data() else {
        eprintln!("TACTILE_DATA not set: real-data end-to-end test skipped (synthetic tests ran)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: real\n{}models: [{{name: persistence}}]\nslip: {{ forest: {{ trees: 10 }} }}\noutput: {{ dir: {} }}\n",
        common::flat_data_yaml(&dir, tmp.path()),
        tmp.path().join("results").display()
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    let rec = ResultRecord::read(&out.dir.join("records/persistence-seed42.json")).unwrap();
    let test_windows: usize = rec.trials.iter().filter(|t| t.role.is_test()).map(|t| t.windows).sum();
    let train_windows: usize = rec.trials.iter().filter(|t| t.role == Role::Train).map(|t| t.windows).sum();
    assert_eq!((train_windows, test_windows), (39_801, 10_969));
    assert_eq!(rec.trials.iter().filter(|t| t.role == Role::TestSeen).count(), 7);
    assert_eq!(rec.trials.iter().filter(|t| t.role == Role::TestNovel).count(), 16);
}

#[test]
fn leave_one_object_out_folds_run_one_cell_per_held_out_object() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = spec_yaml(tmp.path(), &["persistence"]) + "splits:\n  folds: { holdout: [2, 4] }\n";
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    let manifest = Manifest::read(&out.dir).unwrap();
    assert_eq!(manifest.records, ["records/persistence-seed42-fold2.json", "records/persistence-seed42-fold4.json"]);
    for (file, held) in manifest.records.iter().zip([2u32, 4]) {
        let r = ResultRecord::read(&out.dir.join(file)).unwrap();
        assert!(r.trials.iter().filter(|t| t.role.is_test()).all(|t| t.object == held && t.role == Role::TestNovel));
        assert!(r.trials.iter().filter(|t| t.role == Role::Train).all(|t| t.object != held));
    }
    let table2 = out.tables.split("Table 2").nth(1).unwrap().split("Table 3").next().unwrap();
    assert!(table2.contains("2 (test)") && table2.contains("4 (test)"), "{table2}");
    let err = run(
        &common::write_spec(
            tmp.path(),
            &(spec_yaml(tmp.path(), &["persistence"]) + "splits:\n  folds: { holdout: [42] }\n"),
        ),
        &Registry::builtin(),
        &RunOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("splits.folds.holdout[0]: object 42 does not exist"), "{err}");
}

#[test]
fn a_pytorch_checkpoint_is_evaluated_without_training() {
    let tmp = tempfile::tempdir().unwrap();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/actp_h8.pt");
    let yaml = spec_yaml_with(
        tmp.path(),
        &format!("  - name: actp\n    options: {{ hidden: 8 }}\n    checkpoint: {}\n", fixture.display()),
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    let rec = ResultRecord::read(&out.dir.join("records/actp-seed42.json")).unwrap();
    let Some(Training::Imported { checkpoint, .. }) = rec.training else {
        panic!("a checkpoint is recorded: {:?}", rec.training)
    };
    assert!(checkpoint.ends_with("actp_h8.pt"), "{checkpoint:?}: no training may run");
    assert!(!out.dir.join("checkpoints").exists() && !tmp.path().join("results/weights").exists());
}
