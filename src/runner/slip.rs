//! Slip detection in a run: the slip horizons a cell scores, the forests fitted on a model's
//! predicted frames (kept for the streaming predictor), and each fold's ground-truth forest,
//! fitted on true frames (the reference row of table 5).

use super::lock;
use super::plan::{Cell, Plan};
use super::study::Study;
use super::trace::trace_trial;
use crate::common::{sha256_hex, write_atomic};
use crate::data::splits::Fold;
use crate::data::splits::Role;
use crate::data::ScaledTrial;
use crate::eval::{EvalSettings, Scored};
use crate::record::{self, GroundTruthRecord};
use crate::slip::pipeline::{
    first_test_time, forest_result, frame, predicted_samples, true_samples, Samples, TestSamples, TestTrial,
};
use crate::slip::{store, SlipForest, SlipResult};
use crate::spec::Spec;
use candle_core::Device;
use std::path::{Path, PathBuf};

/// The slip horizons scored for a model of horizon `horizon`.
pub(super) fn slip_steps(spec: &Spec, horizon: usize) -> Vec<usize> {
    if spec.slip.enabled {
        spec.slip.horizons.iter().copied().filter(|&k| k <= horizon).collect()
    } else {
        Vec::new()
    }
}

/// A model's forest rows at each slip horizon: those of its train trials, all together, and
/// each test trial's.
pub(super) struct CellSamples {
    train: Vec<Samples>,
    test: Vec<TestSamples>,
}

impl CellSamples {
    /// The rows of the predictions `scored` of the trials `jobs` (with their roles; windows
    /// `(context, horizon)`) at each slip horizon of `steps`.
    pub(super) fn of(
        study: &Study,
        trials: &[ScaledTrial],
        jobs: &[(usize, Role)],
        scored: &[Scored],
        window: (usize, usize),
        steps: &[usize],
    ) -> Self {
        let kind = study.plan.spec.slip.features;
        let mut samples = CellSamples { train: steps.iter().map(|_| Samples::new(kind)).collect(), test: Vec::new() };
        if steps.is_empty() {
            return samples;
        }
        for (&(index, role), s) in jobs.iter().zip(scored) {
            let per_step = predicted_samples(&study.labels[index], &trials[index].tactile, s, window, steps, kind);
            if role.is_test() {
                samples.test.push(TestSamples { index, role, first_t: first_test_time(&s.starts, window.0), per_step });
            } else {
                samples.train.iter_mut().zip(per_step).for_each(|(all, one)| all.append(one));
            }
        }
        samples
    }
}

/// The slip results of cell `c` at each horizon of `steps`: a forest fitted on the rows of
/// its train trials, scored on its test trials (keeping the alarms of trial `traced`) and
/// kept in the results folder.
pub(super) fn cell_slip(
    study: &Study,
    c: &Cell,
    steps: &[usize],
    samples: &CellSamples,
    traced: usize,
) -> anyhow::Result<Vec<SlipResult>> {
    let mut slip = Vec::new();
    for (j, &k) in steps.iter().enumerate() {
        let tests = test_trials(study, &samples.test, j);
        let train = &samples.train[j];
        let (result, forest) = forest_result(k, train, &tests, &study.plan.spec.slip.forest, traced)?;
        save_forest(study, c, k, train, &forest)?;
        slip.push(result);
    }
    Ok(slip)
}

/// Keeps the cell's slip forest at horizon `k` (its trees and training samples) in the
/// results folder ([`crate::slip::store`]), for the streaming predictor.
fn save_forest(study: &Study, c: &Cell, k: usize, train: &Samples, forest: &SlipForest) -> anyhow::Result<()> {
    let path = store::forest_path(&study.plan.dir, &c.id.stem(), k);
    store::save_forest(&path, train, &study.plan.spec.slip.forest, forest)
}

/// The test trials of a forest at slip horizon number `step` (of [`slip_steps`]).
fn test_trials<'a>(study: &'a Study, samples: &'a [TestSamples], step: usize) -> Vec<TestTrial<'a>> {
    let ds = study.plan.ds;
    samples
        .iter()
        .map(|t| TestTrial {
            index: t.index,
            name: &ds.trials[t.index].name,
            object: ds.trials[t.index].meta.object_id,
            role: t.role,
            first_t: t.first_t,
            stride: study.plan.spec.evaluation.test_stride,
            samples: &t.per_step[step],
            labels: &study.labels[t.index],
        })
        .collect()
}

/// Computes, holding its lock, the ground-truth forest of every fold whose first cell this
/// run computes, so that cells run as separate processes write it once. Returns the folds
/// another live process is computing, with their locks, to be waited for.
pub(super) fn ground_truth_forests<'s>(study: &'s Study) -> anyhow::Result<Vec<(PathBuf, &'s Fold)>> {
    let plan = &study.plan;
    let mut held = Vec::new();
    if !plan.spec.slip.enabled {
        return Ok(held);
    }
    for fold in plan.folds {
        let first = plan.cells.iter().position(|c| std::ptr::eq(c.fold, fold));
        if first.is_some_and(|i| plan.opts.select.includes(i)) {
            let file = ground_truth_file(fold);
            let stem = Path::new(&file).file_stem().expect("a record file").to_string_lossy().into_owned();
            let path = lock::lock_path(&plan.dir, &stem);
            if let Some(h) = lock::run_locked(&path, || ground_truth_slip(study, fold, plan.opts.force))? {
                eprintln!("ground-truth slip forest: being computed by {h}; going on");
                held.push((path, fold));
            }
        }
    }
    Ok(held)
}

/// The forest on ground-truth frames for one fold (the reference row of table 5): fitted on
/// every frame of the train trials, scored at the same test times as the models. Reused
/// from its record when its inputs are unchanged (unless `force`).
pub(super) fn ground_truth_slip(study: &Study, fold: &Fold, force: bool) -> anyhow::Result<()> {
    let spec = study.plan.spec;
    let (c, h) = (spec.preprocess.context, spec.preprocess.horizon);
    let key = ground_truth_key(study, fold);
    let path = study.plan.dir.join(ground_truth_file(fold));
    if !force && GroundTruthRecord::read(&path).is_ok_and(|r| r.key == key) {
        eprintln!("ground-truth slip forest: cached");
        return Ok(());
    }
    let (_, trials) = study.scaled(fold);
    let train = true_train_samples(study, fold, trials);
    let traced = trace_trial(spec, study.plan.ds, fold)?;
    let steps = slip_steps(spec, h);
    let settings = EvalSettings::of(spec, c, h, Device::Cpu);
    let test_samples: Vec<TestSamples> = fold
        .test
        .iter()
        .map(|&(index, role)| {
            let starts = settings.window_starts(trials[index].len(), role);
            let (labels, tactile) = (&study.labels[index], &trials[index].tactile);
            let per_step =
                steps.iter().map(|&k| true_samples(labels, tactile, &starts, c, k, spec.slip.features)).collect();
            TestSamples { index, role, first_t: first_test_time(&starts, c), per_step }
        })
        .collect();
    let mut slip = Vec::new();
    for (j, &k) in steps.iter().enumerate() {
        let tests = test_trials(study, &test_samples, j);
        slip.push(forest_result(k, &train, &tests, &spec.slip.forest, traced)?.0);
    }
    let rec = GroundTruthRecord {
        schema: record::RECORD_SCHEMA,
        key,
        fold: fold.holdout,
        context: c,
        slip,
        train_slip_fraction: train.slip_rows() as f64 / train.len().max(1) as f64,
    };
    write_atomic(&path, &serde_json::to_vec_pretty(&rec)?)?;
    eprintln!("ground-truth slip forest: {} train frames, {:.1} % slip", train.len(), 100.0 * rec.train_slip_fraction);
    Ok(())
}

/// The key of a fold's ground-truth forest: the data, its preprocessing and splits, the slip
/// settings, the fold, the test stride, the code and record versions.
fn ground_truth_key(study: &Study, fold: &Fold) -> String {
    let spec = study.plan.spec;
    sha256_hex(
        serde_json::json!({
            "data_hash": study.plan.ds.hash, "sensor": spec.data.sensor, "preprocess": spec.preprocess,
            "splits": spec.splits, "slip": spec.slip, "fold": fold.holdout,
            "test_stride": spec.evaluation.test_stride,
            "code": env!("CARGO_PKG_VERSION"), "schema": record::RECORD_SCHEMA,
        })
        .to_string()
        .as_bytes(),
    )
}

/// The ground-truth forest's training rows: every frame of the fold's train trials (scaled:
/// `trials`) after its predecessor.
fn true_train_samples(study: &Study, fold: &Fold, trials: &[ScaledTrial]) -> Samples {
    let mut train = Samples::new(study.plan.spec.slip.features);
    for &i in &fold.train {
        let tactile = &trials[i].tactile;
        for f in 0..trials[i].len() {
            train.push(frame(tactile, f), (f > 0).then(|| frame(tactile, f - 1)), study.labels[i][f]);
        }
    }
    train
}

/// The ground-truth slip record of a fold, relative to the results folder.
fn ground_truth_file(fold: &Fold) -> String {
    match fold.holdout {
        Some(o) => format!("records/ground-truth-fold{o}.json"),
        None => "records/ground-truth.json".to_string(),
    }
}

/// The ground-truth slip records of a plan's folds, relative to the results folder, for the
/// manifest (none when slip prediction is off).
pub(super) fn ground_truth_files(plan: &Plan) -> Vec<String> {
    if plan.spec.slip.enabled {
        plan.folds.iter().map(ground_truth_file).collect()
    } else {
        Vec::new()
    }
}
