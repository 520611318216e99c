//! One cell's computation: its model built and trained (or its weights reused or imported,
//! [`super::weights`]), every trial of its fold scored, its slip forests fitted
//! ([`super::slip`]), and its record.

use super::keys::evaluation_key;
use super::plan::{evaluated_horizon, Cell};
use super::slip::{cell_slip, slip_steps, CellSamples};
use super::study::Study;
use super::trace::{make_trace, trace_trial};
use super::weights::train_model;
use crate::common::sha256_hex;
use crate::data::splits::Role;
use crate::data::ScaledTrial;
use crate::eval::{self, EvalSettings, Scored, TrialScore};
use crate::models::Model;
use crate::record::{self, Machine, Provenance, ResultRecord, Timings};
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// Computes cell `c`: trains its model (or reuses its trained weights from the weight
/// store), scores it and returns its record.
pub(super) fn run_cell(study: &Study, c: &Cell) -> anyhow::Result<ResultRecord> {
    let (spec, ds) = (study.plan.spec, study.plan.ds);
    let (scaler, trials) = study.scaled(c.fold);
    let (context, horizon) = c.model.window(&spec.preprocess);
    let cfg = c.model_config(spec, trials.first().map_or(6, |t| t.pose_dim), study.plan.device.clone());
    let model = study.plan.registry.build(&c.model.name, &cfg)?;
    let t_train = Instant::now();
    let (training, weights) = train_model(study, c, model.as_ref(), trials)?;
    let train_s = t_train.elapsed().as_secs_f64();
    let t_eval = Instant::now();
    let eval_h = evaluated_horizon(spec, horizon, model.info().extends_horizon);
    let traced = trace_trial(spec, ds, c.fold)?;
    let steps = slip_steps(spec, horizon);
    let jobs = c.fold.scored();
    let scored = score(study, c, model.as_ref(), trials, &jobs, eval_h)?;
    // The traced trial's last scoring: its test one (the fold's test trials are scored last).
    let trace = jobs
        .iter()
        .zip(scored.iter())
        .rev()
        .find(|((index, _), _)| *index == traced)
        .map(|(&(index, _), s)| make_trace(spec, &ds.trials[index].name, &trials[index], s, (context, eval_h)));
    let samples = CellSamples::of(study, trials, &jobs, &scored, (context, eval_h), &steps);
    let slip = cell_slip(study, c, &steps, &samples, traced)?;
    let scores = trial_scores(study, &jobs, &scored);
    let eval_s = t_eval.elapsed().as_secs_f64();
    eprintln!("  trained {train_s:.1} s, evaluated {} trials and slip in {eval_s:.1} s", scores.len());
    Ok(ResultRecord {
        schema: record::RECORD_SCHEMA,
        spec_name: spec.name.clone(),
        cell: c.id.clone(),
        model: model.info().clone(),
        context,
        horizon,
        evaluated_horizon: (eval_h != horizon).then_some(eval_h),
        provenance: provenance(study, c, weights.as_deref()),
        timings: Timings { train_s, eval_s },
        scaler: scaler.clone(),
        training,
        trials: scores,
        trace,
        slip,
    })
}

/// Scores `model` on the trials `jobs` of the cell's fold (scaled: `trials`) at horizon
/// `eval_h`, or takes the scores of the same training at the same evaluation settings from
/// earlier in this process (another label setting of a sweep).
fn score(
    study: &Study,
    c: &Cell,
    model: &dyn Model,
    trials: &[ScaledTrial],
    jobs: &[(usize, Role)],
    eval_h: usize,
) -> anyhow::Result<Arc<Vec<Scored>>> {
    let spec = study.plan.spec;
    let (context, _) = c.model.window(&spec.preprocess);
    let settings = EvalSettings::of(spec, context, eval_h, study.plan.device.clone());
    let score = || eval::score_trials(model, trials, jobs, &settings, spec.evaluation.threads);
    match study.scores {
        Some(cache) => {
            let key = serde_json::json!({ "training": c.training_key, "evaluation": evaluation_key(spec), "horizon": eval_h });
            cache.get_or(sha256_hex(key.to_string().as_bytes()), score)
        }
        None => Ok(Arc::new(score()?)),
    }
}

/// The record's scores of each trial of `jobs` (with its role) from its scores `scored`.
fn trial_scores(study: &Study, jobs: &[(usize, Role)], scored: &[Scored]) -> Vec<TrialScore> {
    jobs.iter()
        .zip(scored)
        .map(|(&(index, role), s)| {
            let t = &study.plan.ds.trials[index];
            TrialScore {
                trial: t.name.clone(),
                folder: t.folder.clone(),
                object: t.meta.object_id,
                role,
                windows: s.windows,
                taxels: s.taxels.clone(),
                image: s.image.clone(),
                best_of: s.best_of.clone(),
            }
        })
        .collect()
}

/// Where the record of cell `c` comes from: the spec, its keys, its weights' folder
/// (`weights`, named relative to the results folder), the data, the build and the machine.
fn provenance(study: &Study, c: &Cell, weights: Option<&Path>) -> Provenance {
    let (spec, ds) = (study.plan.spec, study.plan.ds);
    Provenance {
        spec_hash: study.spec_hash.clone(),
        cell_key: c.key.clone(),
        training_key: Some(c.training_key.clone()),
        weights: weights.map(|w| relative_to(w, &study.plan.dir).display().to_string()),
        data_hash: ds.hash.clone(),
        data_source: ds.source.clone(),
        git_commit: record::git_commit(),
        crate_version: env!("CARGO_PKG_VERSION").to_string(),
        crates: record::crate_versions(),
        machine: Machine { device: study.plan.device_label.map(str::to_string), ..Machine::current() },
        created_unix: SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        alignment: record::AlignmentDrop::of(ds, spec.data.max_misalignment),
        conventions: c.model.conventions,
    }
}

/// `path` relative to `base` (both made absolute against the working folder), so that a
/// record names weights beside its results folder by a path that moves with both.
fn relative_to(path: &Path, base: &Path) -> PathBuf {
    let (Ok(path), Ok(base)) = (std::path::absolute(path), std::path::absolute(base)) else {
        return path.to_path_buf();
    };
    let (p, b): (Vec<_>, Vec<_>) = (path.components().collect(), base.components().collect());
    let common = p.iter().zip(&b).take_while(|(x, y)| x == y).count();
    if common == 0 {
        return path;
    }
    let mut out: PathBuf = b[common..].iter().map(|_| Component::ParentDir).collect();
    out.extend(&p[common..]);
    out
}
