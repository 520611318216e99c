//! Train once, score many ways: a spec whose evaluation or slip settings changed re-scores
//! from the trained weights in the weight store (`<output.dir>/weights`) instead of training
//! again, and gives the tables of a run from scratch with those settings; two specs with the
//! same training inputs share one checkpoint, and the first spec's records stay valid; a
//! re-scoring run killed with SIGKILL resumes, still without training.

mod common;

use rand::{RngExt, SeedableRng};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;
use tactile_bench::models::Registry;
use tactile_bench::record::{ResultRecord, Training};
use tactile_bench::stream::{StreamOptions, StreamPredictor};

const BIN: &str = env!("CARGO_BIN_EXE_tactile-bench");

/// A small synthetic study named `name` with `extra` appended (evaluation or slip settings).
fn spec(root: &Path, name: &str, extra: &str) -> PathBuf {
    let yaml = format!(
        "name: {name}\n{}preprocess: {{ stride: 2 }}\nmodels: [{{name: persistence}}, {{name: mlp}}, {{name: actp, options: {{hidden: 16}}}}]\n\
         training: {{ epochs: 3, patience: 0 }}\nseeds: [1]\n{extra}",
        common::synthetic_data_yaml(root)
    );
    let path =
        root.join(format!("{name}-{}.yaml", tactile_bench::common::sha256_hex(extra.as_bytes()).get(..8).unwrap()));
    std::fs::write(&path, yaml).unwrap();
    path
}

/// Runs the binary on `spec` into the results root `out`; returns its log (stderr).
fn run(spec: &Path, out: &Path) -> String {
    let o = Command::new(BIN).arg("run").arg(spec).arg("--out").arg(out).stdout(Stdio::null()).output().unwrap();
    let log = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{log}");
    log
}

fn count(log: &str, text: &str) -> usize {
    log.matches(text).count()
}

#[test]
fn a_changed_slip_or_evaluation_setting_rescores_from_the_trained_weights_with_the_tables_of_a_fresh_run() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let shared = root.join("shared");
    let first = run(&spec(root, "s", ""), &shared);
    assert_eq!(count(&first, "training on"), 2, "mlp and actp train: {first}");
    for (i, extra) in
        ["slip: { threshold_h: 0.0008 }\n", "evaluation: { test_stride: 2, ssim: false }\n"].into_iter().enumerate()
    {
        let changed = spec(root, "s", extra);
        let log = run(&changed, &shared);
        assert_eq!(count(&log, "training on"), 0, "{extra}: nothing trains again: {log}");
        assert_eq!(count(&log, "re-scoring: trained weights reused"), 2, "{extra}: {log}");
        let fresh = root.join(format!("fresh{i}"));
        assert_eq!(count(&run(&changed, &fresh), "training on"), 2);
        assert_eq!(
            common::table_files(&shared.join("s")),
            common::table_files(&fresh.join("s")),
            "{extra}: re-scored tables against a run from scratch"
        );
    }
    for stem in ["mlp-seed1", "actp-seed1"] {
        assert_eq!(common::weights_of(&shared.join("weights"), stem).len(), 1, "{stem}: one trained model");
    }
    assert!(common::weights_of(&shared.join("weights"), "persistence-seed1").is_empty(), "persistence has no weights");
    let rec = ResultRecord::read(&shared.join("s/records/mlp-seed1.json")).unwrap();
    let Some(Training::Trained { report, weights_reused }) = rec.training else { panic!("{:?}", rec.training) };
    assert!(weights_reused, "the record says its weights were reused");
    assert_eq!(report.epochs_run, 3, "and keeps the report of the training that made them");
}

#[test]
fn two_specs_sharing_a_training_key_in_one_folder_share_one_checkpoint_and_the_first_records_stay_valid() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, out) = (tmp.path(), tmp.path().join("results"));
    let a = spec(root, "a", "");
    run(&a, &out);
    let tables_a = common::table_files(&out.join("a"));
    let weights = common::weights_of(&out.join("weights"), "mlp-seed1");
    assert_eq!(weights.len(), 1);
    let best = std::fs::read(weights[0].join("best.safetensors")).unwrap();

    // Another spec (another results folder in the same root), other slip labels and forest.
    let log = run(&spec(root, "b", "slip: { drift_k: 0.0002, forest: { trees: 20 } }\n"), &out);
    assert_eq!((count(&log, "training on"), count(&log, "re-scoring: trained weights reused")), (0, 2), "{log}");
    assert_eq!(common::weights_of(&out.join("weights"), "mlp-seed1"), weights, "one checkpoint for both specs");
    let (ra, rb) = (
        ResultRecord::read(&out.join("a/records/mlp-seed1.json")).unwrap(),
        ResultRecord::read(&out.join("b/records/mlp-seed1.json")).unwrap(),
    );
    assert_eq!(ra.provenance.training_key, rb.provenance.training_key);
    assert_ne!(ra.provenance.cell_key, rb.provenance.cell_key);
    assert_eq!(
        ra.provenance.weights.as_deref(),
        Some(format!("../weights/{}", weights[0].file_name().unwrap().to_string_lossy()).as_str())
    );
    assert_eq!(ra.provenance.weights, rb.provenance.weights);
    assert_ne!(common::table_files(&out.join("b")), tables_a, "b scored other labels");

    // The first spec's records still point at the weights they were scored with: a run of it
    // finds every cell cached, its tables are unchanged, and its cells load for streaming.
    assert_eq!(
        std::fs::read(weights[0].join("best.safetensors")).unwrap(),
        best,
        "b changed no weight a's records name"
    );
    let again = run(&a, &out);
    assert_eq!(count(&again, "-seed1: cached"), 3, "{again}");
    assert_eq!(common::table_files(&out.join("a")), tables_a);
    StreamPredictor::load(&out.join("a"), Some("mlp"), &Registry::builtin(), &StreamOptions::default())
        .expect("a's mlp cell loads");
}

#[test]
fn two_specs_started_together_that_share_training_keys_train_each_once() {
    let tmp = tempfile::tempdir().unwrap();
    let (root, out) = (tmp.path(), tmp.path().join("results"));
    let (a, b) = (spec(root, "a", ""), spec(root, "b", "slip: { threshold_h: 0.0008 }\n"));
    let start = |spec: &Path| {
        Command::new(BIN)
            .arg("run")
            .arg(spec)
            .arg("--out")
            .arg(&out)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let runs = [start(&a), start(&b)];
    let logs: Vec<String> = runs
        .into_iter()
        .map(|r| {
            let o = r.wait_with_output().unwrap();
            let log = String::from_utf8_lossy(&o.stderr).into_owned();
            assert!(o.status.success(), "{log}");
            log
        })
        .collect();
    let all = logs.concat();
    // Each trained cell (mlp, actp) is trained by one of the runs, under the training lock;
    // the other waits for it, or finds it done, and re-scores.
    assert_eq!((count(&all, "training on"), count(&all, "re-scoring: trained weights reused")), (2, 2), "{logs:#?}");
    for stem in ["mlp-seed1", "actp-seed1"] {
        assert_eq!(common::weights_of(&out.join("weights"), stem).len(), 1, "{stem}");
    }
    assert!(
        std::fs::read_dir(out.join("weights/locks")).unwrap().flatten().all(|e| e.file_name() == ".takeover"),
        "no lock left behind"
    );
    for (spec, name) in [(&a, "a"), (&b, "b")] {
        let alone = root.join(format!("alone-{name}"));
        run(spec, &alone);
        assert_eq!(common::table_files(&out.join(name)), common::table_files(&alone.join(name)), "{name}");
    }
}

/// Copies the folder `from` to `to`, recursively.
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), target).unwrap();
        }
    }
}

/// Records of `dir` scored under the cell key of the matching record in `reference`.
fn rescored(dir: &Path, reference: &Path) -> usize {
    std::fs::read_dir(reference.join("records"))
        .unwrap()
        .flatten()
        .filter(|e| !e.file_name().to_string_lossy().starts_with("ground-truth"))
        .filter(|e| {
            let key = ResultRecord::read(&e.path()).unwrap().provenance.cell_key;
            ResultRecord::read(&dir.join("records").join(e.file_name())).is_ok_and(|r| r.provenance.cell_key == key)
        })
        .count()
}

#[test]
fn a_rescoring_run_killed_three_times_resumes_without_training_to_the_tables_of_an_uninterrupted_one() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    // Several cells with forests large enough that re-scoring takes a while; each kill comes
    // soon after the restarted run has re-scored one more cell, so the kills land before its end.
    let yaml = |name: &str, threshold: &str| {
        format!(
            "name: {name}\n{}preprocess: {{ stride: 2 }}\nmodels: [{{name: persistence}}, {{name: mlp}}, {{name: mlp_ac}}]\n\
             training: {{ epochs: 2, patience: 0 }}\nslip: {{ threshold_h: {threshold}, forest: {{ trees: 300 }} }}\nseeds: [1, 2, 3]\n",
            common::synthetic_data_yaml(root)
        )
    };
    let trained = root.join("trained");
    let first = root.join("first.yaml");
    std::fs::write(&first, yaml("k", "0.001")).unwrap();
    run(&first, &trained);
    let changed = root.join("changed.yaml");
    std::fs::write(&changed, yaml("k", "0.0008")).unwrap();

    let whole = root.join("whole");
    copy_dir(&trained, &whole);
    let t0 = Instant::now();
    let log = run(&changed, &whole);
    let took = t0.elapsed();
    assert_eq!((count(&log, "training on"), count(&log, "re-scoring: trained weights reused")), (0, 6), "{log}");
    let reference = common::table_files(&whole.join("k"));

    let killed = root.join("killed");
    copy_dir(&trained, &killed);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut killed_running, mut partial) = (0, false);
    let mut logs = String::new();
    for _ in 0..3 {
        let log_path = root.join("kill.log");
        let mut child = Command::new(BIN)
            .arg("run")
            .arg(&changed)
            .arg("--out")
            .arg(&killed)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log_path).unwrap())
            .spawn()
            .unwrap();
        // After one more cell is re-scored, a seeded delay of up to one cell's average time.
        let extra = took.mul_f64(rng.random_range(0.0..1.0) / 9.0);
        let progress = || rescored(&killed.join("k"), &whole.join("k"));
        killed_running += usize::from(common::kill_after_progress(&mut child, progress, extra));
        logs += &std::fs::read_to_string(&log_path).unwrap();
        let done = progress();
        eprintln!("killed {extra:?} after a cell was re-scored (uninterrupted: {took:?}): {done} of 9 cells re-scored");
        partial |= (1..9).contains(&done);
    }
    assert!(killed_running >= 2, "only {killed_running} of the kills hit a running process (uninterrupted: {took:?})");
    assert!(partial, "no kill left the re-scoring half done");
    logs += &run(&changed, &killed);
    assert_eq!(count(&logs, "training on"), 0, "a killed re-scoring never trains: {logs}");
    assert_eq!(common::table_files(&killed.join("k")), reference, "tables after 3 kills during re-scoring");
}
