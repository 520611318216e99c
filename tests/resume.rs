//! Kill and restart: a `run` (the spawned binary, on a small synthetic study) is killed with
//! SIGKILL three times, each a seeded random delay after it finished an epoch, and restarted
//! each time; the final tables must equal those of an uninterrupted run byte for byte
//! (finished cells are reused, the running cell resumes after its last finished epoch).

mod common;

use rand::{RngExt, SeedableRng};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

const BIN: &str = env!("CARGO_BIN_EXE_tactile-bench");

fn start(spec: &Path, out: &Path) -> std::process::Child {
    Command::new(BIN)
        .arg("run")
        .arg(spec)
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// The training checkpoints (`state.json`) of the weight store `dir`: (cell folder, state).
fn training_states(dir: &Path) -> Vec<(String, serde_json::Value)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let Ok(text) = std::fs::read_to_string(e.path().join("state.json")) else { continue };
        out.push((e.file_name().to_string_lossy().into_owned(), serde_json::from_str(&text).unwrap()));
    }
    out
}

/// Cells whose training checkpoint says "not finished": (cell, epochs done).
fn unfinished_training(dir: &Path) -> Vec<(String, u64)> {
    training_states(dir)
        .into_iter()
        .filter(|(_, state)| state["stop_reason"].is_null())
        .map(|(cell, state)| (cell, state["epochs_done"].as_u64().unwrap()))
        .collect()
}

/// Epochs finished over all training checkpoints of the weight store `dir`.
fn epochs_done(dir: &Path) -> u64 {
    training_states(dir).iter().filter_map(|(_, state)| state["epochs_done"].as_u64()).sum()
}

#[test]
fn killed_three_times_and_restarted_gives_the_tables_of_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: resume\n{}preprocess: {{ stride: 2 }}\nmodels: [{{name: persistence}}, {{name: mlp}}, {{name: actp, options: {{hidden: 24}}}}]\ntraining: {{ epochs: 8, patience: 0 }}\nevaluation: {{ ssim: false }}\nslip: {{ forest: {{ trees: 5 }} }}\nseeds: [1, 2]\n",
        common::synthetic_data_yaml(tmp.path())
    );
    let spec = common::write_spec(tmp.path(), &yaml);

    let whole = tmp.path().join("whole");
    let t0 = Instant::now();
    assert!(start(&spec, &whole).wait().unwrap().success());
    let took = t0.elapsed();
    let reference = common::table_files(&whole.join("resume"));
    assert!(reference.contains_key("tables.txt"));

    // Three kills, each a seeded delay (up to 5 % of the uninterrupted wall time) after the
    // restarted run has finished one more epoch, so that together they land before the end.
    let out = tmp.path().join("killed");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut killed_running = 0;
    let mut mid_training = false;
    for _ in 0..3 {
        let extra = took.mul_f64(rng.random_range(0.0..0.05));
        let mut child = start(&spec, &out);
        let epochs = || epochs_done(&out.join("weights"));
        killed_running += usize::from(common::kill_after_progress(&mut child, epochs, extra));
        let unfinished = unfinished_training(&out.join("weights"));
        eprintln!("killed {extra:?} after an epoch (uninterrupted run: {took:?}); unfinished training: {unfinished:?}");
        mid_training |= !unfinished.is_empty();
    }
    assert!(mid_training, "no kill interrupted a training run, so no epoch resume was exercised");
    assert!(
        killed_running >= 2,
        "only {killed_running} of the kills hit a running process (uninterrupted run: {took:?})"
    );
    let records = std::fs::read_dir(out.join("resume/records"))
        .map_or(0, |d| d.flatten().filter(|e| !e.file_name().to_string_lossy().starts_with('.')).count());
    assert!(records < 7, "the kills left {records} of 6 records and the ground truth: nothing was interrupted");
    assert!(start(&spec, &out).wait().unwrap().success());
    assert_eq!(common::table_files(&out.join("resume")), reference, "tables after 3 kills and restarts");
}
