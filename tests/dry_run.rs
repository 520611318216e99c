//! `run --dry-run`: which cells are cached, and the time the others have left, estimated from
//! what earlier runs measured in the same results folder (records, checkpoints).

mod common;

use std::path::Path;
use tactile_bench::models::Registry;
use tactile_bench::runner::{run, RunOptions, Selection};
use tactile_bench::train::checkpoint::{write_state, PartialEpoch, TrainState};

fn spec(root: &Path, out: &Path, mlp_epochs: usize, seeds: &str) -> std::path::PathBuf {
    let yaml = format!(
        "name: d\n{}models:\n  - name: persistence\n  - name: mlp\n    training: {{ epochs: {mlp_epochs} }}\n\
         training: {{ patience: 0 }}\nevaluation: {{ ssim: false }}\nseeds: {seeds}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(root),
        out.display()
    );
    common::write_spec(root, &yaml)
}

/// The windows a record scored on its train trials: with train_stride 1, every training window.
fn train_windows(record: &serde_json::Value) -> u64 {
    record["trials"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|t| t["role"] == "train")
        .map(|t| t["windows"].as_u64().unwrap())
        .sum()
}

/// Sets a record's evaluation time and (for a trained model) its training throughput to
/// round numbers, as if measured: an epoch over every train window in `epoch_s` seconds.
fn set_timings(record: &Path, epoch_s: Option<f64>, eval_s: f64) {
    let mut r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(record).unwrap()).unwrap();
    r["timings"]["eval_s"] = eval_s.into();
    if let Some(epoch_s) = epoch_s {
        r["training"]["windows_per_s"] = (train_windows(&r) as f64 / epoch_s).into();
    }
    std::fs::write(record, serde_json::to_vec_pretty(&r).unwrap()).unwrap();
}

/// The dry-run listing with each line's runs of spaces (the column padding) made one.
fn dry(spec: &Path) -> String {
    let listing = run(spec, &Registry::builtin(), &RunOptions { dry_run: true, ..Default::default() }).unwrap().tables;
    listing.lines().map(|l| l.split_whitespace().collect::<Vec<_>>().join(" ") + "\n").collect()
}

#[test]
fn dry_run_estimates_the_time_left_from_measured_records_and_checkpoints() {
    let tmp = tempfile::tempdir().unwrap();
    let results = tmp.path().join("results");
    let first = spec(tmp.path(), &results, 4, "[1]");
    // Nothing measured either model build here: the dry run times them itself.
    let listing = dry(&first);
    let timed = |cell: &str, basis: &str| {
        let line = listing.lines().find(|l| l.contains(cell)).unwrap_or_else(|| panic!("no {cell}:\n{listing}"));
        assert!(line.contains(" ≤ ") && line.contains(&format!("(timed now on cpu: {basis}")), "{listing}");
    };
    timed("persistence-seed1 to score", "evaluation only)");
    timed("mlp-seed1 to train", "");
    assert!(listing.contains("ms per step of 32, 2 steps)"), "{listing}");
    assert!(listing.contains("time left: ≤ "), "{listing}");
    assert!(!results.join("throughput.json").exists(), "a dry run writes nothing");
    let out = run(&first, &Registry::builtin(), &RunOptions::default()).unwrap();
    let listing = dry(&first);
    assert_eq!(listing.matches("cached").count(), 2, "{listing}");
    assert!(!listing.contains("time left"), "nothing left to run:\n{listing}");
    set_timings(&out.dir.join("records/mlp-seed1.json"), Some(25.0), 20.0);
    set_timings(&out.dir.join("records/persistence-seed1.json"), None, 7.0);

    // Only a slip setting changed: the MLP's trained weights are reused, only its evaluation
    // (20 s, as its record measured) is left; persistence has nothing to train.
    let rescore_root = tmp.path().join("rescore");
    std::fs::create_dir_all(&rescore_root).unwrap();
    let rescore = spec(&rescore_root, &results, 4, "[1]");
    std::fs::write(&rescore, std::fs::read_to_string(&rescore).unwrap() + "slip: { forest: { trees: 3 } }\n").unwrap();
    let listing = dry(&rescore);
    assert!(listing.contains("persistence-seed1 to score ≤ 7s (an earlier record of this cell)"), "{listing}");
    assert!(
        listing.contains(
            "mlp-seed1 to re-score ≤ 20s (trained weights reused; evaluation from an earlier record of this cell)"
        ),
        "{listing}"
    );
    assert!(listing.ends_with("time left: ≤ 27s for 2 cells from measured throughput (early stopping can end training sooner): to re-score ≤ 20s (1), to score ≤ 7s (1)\n"), "{listing}");

    // Twice the epochs and a second seed: the MLP's own record measured 25 s an epoch and
    // 20 s of evaluation; the new seed's cells borrow the first seed's records.
    let second = spec(tmp.path(), &results, 8, "[1, 2]");
    let listing = dry(&second);
    let lines: Vec<&str> = listing.lines().collect();
    assert_eq!(lines[0], format!("4 cells for spec d ({}):", second.display()));
    assert!(lines[1].ends_with("persistence-seed1 cached"), "{listing}");
    assert!(lines[2].ends_with("persistence-seed2 to score ≤ 7s (the record persistence-seed1)"), "{listing}");
    assert!(lines[3].ends_with("mlp-seed1 to train ≤ 3m 40s (an earlier record of this cell)"), "{listing}");
    assert!(lines[4].ends_with("mlp-seed2 to train ≤ 3m 40s (the record mlp-seed1)"), "{listing}");
    assert_eq!(
        lines[5],
        "time left: ≤ 7m 27s for 3 cells from measured throughput (early stopping can end training sooner): to train ≤ 7m 20s (2), to score ≤ 7s (1)"
    );

    // An interrupted run of the changed MLP cell left a checkpoint after 2 of its 8 epochs,
    // 30 s in: 6 epochs of 15 s are left, and the evaluation its earlier record measured.
    let other = tmp.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    let probe = spec(&other, &other.join("results"), 8, "[1, 2]");
    let probed =
        run(&probe, &Registry::builtin(), &RunOptions { select: Selection::Cell(2), ..Default::default() }).unwrap();
    let key = tactile_bench::record::ResultRecord::read(&probed.dir.join("records/mlp-seed1.json"))
        .unwrap()
        .provenance
        .training_key
        .unwrap();
    let weights = tactile_bench::runner::cell_weights_dir(&results.join("weights"), "mlp-seed1", &key);
    let state = TrainState {
        tag: key,
        epochs_done: 2,
        train_loss: vec![0.1, 0.05],
        val_loss: vec![0.1, 0.05],
        best_epoch: 2,
        best_loss: Some(0.05),
        rises: 0,
        adam_steps: 10,
        wall_s: 30.0,
        stop_reason: None,
        partial: None,
    };
    write_state(&weights, &state).unwrap();
    let listing = dry(&second);
    assert!(
        listing.contains(
            "mlp-seed1 to train ≤ 1m 50s (its checkpoint: 2 of at most 8 epochs done; evaluation from an earlier record of this cell)"
        ),
        "{listing}"
    );
    assert!(listing.contains("time left: ≤ 5m 37s for 3 cells"), "{listing}");

    // Killed in its first epoch after a mid-epoch checkpoint: half an epoch's windows in 10 s,
    // so 7.5 epochs of 20 s are left.
    let record: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.dir.join("records/mlp-seed1.json")).unwrap()).unwrap();
    let windows = train_windows(&record) as usize;
    assert_eq!(windows % 2, 0, "the fixture's epoch has an even number of windows");
    let half = windows / 2;
    let first_epoch = TrainState {
        epochs_done: 0,
        wall_s: 10.0,
        partial: Some(PartialEpoch { batches_done: 1, loss_sum: 0.1, windows: half }),
        ..state.clone()
    };
    write_state(&weights, &first_epoch).unwrap();
    let listing = dry(&second);
    assert!(
        listing.contains(
            "mlp-seed1 to train ≤ 2m 50s (its checkpoint: 0 of at most 8 epochs done and 1 batch of the next; evaluation from an earlier record of this cell)"
        ),
        "{listing}"
    );

    // Another study in the same results root borrows this one's records, and shares the
    // weight store: the same training inputs resume the same checkpoint.
    let third = tmp.path().join("third");
    std::fs::create_dir_all(&third).unwrap();
    let beside = spec(&third, &results, 8, "[1]");
    std::fs::write(&beside, std::fs::read_to_string(&beside).unwrap().replacen("name: d\n", "name: e\n", 1)).unwrap();
    let listing = dry(&beside);
    assert!(listing.contains("persistence-seed1 to score ≤ 7s (the record d/persistence-seed1)"), "{listing}");
    assert!(
        listing.contains("mlp-seed1 to train ≤ 2m 50s (its checkpoint: 0 of at most 8 epochs done and 1 batch of the next; evaluation from the record d/mlp-seed1)"),
        "{listing}"
    );

    // A model build measured nowhere here is timed by the dry run, once for its two cells.
    std::fs::remove_dir_all(&weights).unwrap();
    std::fs::remove_file(out.dir.join("records/mlp-seed1.json")).unwrap();
    let listing = dry(&second);
    assert_eq!(listing.matches("(timed now on cpu: ").count(), 2, "{listing}");
    assert!(listing.contains("mlp-seed1 to train ≤ "), "{listing}");
}

/// A `throughput` measurement at the spec's own settings comes before another study's record
/// of the same model build, scaled to this one (but after the cell's own record).
#[test]
fn a_throughput_measurement_of_this_spec_comes_before_another_studys_record() {
    use tactile_bench::runner::throughput::{measure, ThroughputOptions};
    let tmp = tempfile::tempdir().unwrap();
    let results = tmp.path().join("results");
    let first = spec(tmp.path(), &results, 1, "[1]");
    run(&first, &Registry::builtin(), &RunOptions::default()).unwrap();
    let other = tmp.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    let beside = spec(&other, &results, 2, "[1]");
    std::fs::write(&beside, std::fs::read_to_string(&beside).unwrap().replacen("name: d\n", "name: e\n", 1)).unwrap();
    assert!(dry(&beside).contains("mlp-seed1 to train ≤ "), "{}", dry(&beside));
    assert!(dry(&beside).contains("(the record d/mlp-seed1)"), "{}", dry(&beside));
    let opts = ThroughputOptions { steps: 2, warmup: 0, max_seconds: 5.0, ..Default::default() };
    measure(&beside, &Registry::builtin(), &opts).unwrap();
    let listing = dry(&beside);
    let line = listing.lines().find(|l| l.contains("mlp-seed1 to train")).unwrap();
    assert!(line.contains("(measured throughput on cpu: "), "{listing}");
}
