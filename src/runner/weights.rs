//! A cell's weights: trained into its folder of the weight store (or a finished training
//! there reused, "re-scoring"), holding the training lock of its key; fitted in closed form;
//! or imported from the spec's PyTorch checkpoint.

use super::lock;
use super::plan::Cell;
use super::study::Study;
use crate::common::tensors::save_tensors;
use crate::common::{damaged, is_damaged, write_atomic};
use crate::data::windows::build_batch;
use crate::data::{Batch, ScaledTrial, WindowRef};
use crate::models::torch_import::load_state_dict;
use crate::models::{ClosedFormFit, FitWindows, Model};
use crate::record::Training;
use crate::train::{self, checkpoint, Progress, TrainReport, TrainSettings};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// File of the training report in a cell's folder of the weight store.
const TRAIN_REPORT: &str = "report.json";

/// The folder of a cell's trained weights in the weight store `weights`: the cell's name and
/// the start of its training key (`mlp-seed42-0123456789abcdef`; the whole key is the
/// checkpoint's tag).
pub fn cell_weights_dir(weights: &Path, stem: &str, training_key: &str) -> PathBuf {
    weights.join(format!("{stem}-{}", &training_key[..16.min(training_key.len())]))
}

/// Trains a model that has parameters on the fold's train windows into its folder of the
/// weight store (or loads the spec's checkpoint instead), holding the training lock of its
/// training key; a finished training there is reused, not repeated ("re-scoring"). Returns
/// the training report for the record and the folder of the weights.
pub(super) fn train_model(
    study: &Study,
    c: &Cell,
    model: &dyn Model,
    trials: &[ScaledTrial],
) -> anyhow::Result<(Option<Training>, Option<PathBuf>)> {
    if model.varmap().is_none() && model.fitted_vars().is_none() {
        return Ok((None, None));
    }
    if let Some(path) = &c.model.checkpoint {
        let imported = load_state_dict(model, path)?;
        eprintln!("  weights from {} ({})", path.display(), imported.layout);
        if !imported.ignored.is_empty() {
            eprintln!("  ignored, known to be unused: {}", imported.ignored.join(", "));
        }
        if !imported.settings.is_empty() {
            eprintln!("  skipped, holding no tensor: {}", imported.settings.join(", "));
        }
        let ignored = imported.ignored;
        return Ok((Some(Training::Imported { checkpoint: path.clone(), ignored }), None));
    }
    let (context, horizon) = c.model.window(&study.plan.spec.preprocess);
    let (repr, device) = (model.info().representation, study.plan.device);
    let make_batch = |refs: &[WindowRef]| build_batch(trials, refs, context, horizon, repr, device);
    let job = Job::new(study, c, model, trials, &make_batch);
    let training = match model.fitted_vars() {
        // A closed-form fit takes seconds: it is redone rather than reused, into the same
        // folder of the weight store (the same values for the same training key).
        Some(fitted) => Training::ClosedForm(fit_closed_form(&job, fitted)?),
        None => train_locked(study, c, &job)?,
    };
    Ok((Some(training), Some(job.settings.checkpoint_dir)))
}

/// One training of a cell's model: its settings (the folder in the weight store and the
/// training key as its tag among them), its windows, and how their batches are built.
struct Job<'a> {
    model: &'a dyn Model,
    settings: TrainSettings,
    train: Vec<WindowRef>,
    val: Vec<WindowRef>,
    make_batch: &'a dyn Fn(&[WindowRef]) -> candle_core::Result<Batch>,
}

impl<'a> Job<'a> {
    /// The training of cell `c`'s `model` on its fold's train windows of `trials`, split into
    /// train and validation ones.
    fn new(
        study: &Study,
        c: &Cell,
        model: &'a dyn Model,
        trials: &[ScaledTrial],
        make_batch: &'a dyn Fn(&[WindowRef]) -> candle_core::Result<Batch>,
    ) -> Self {
        let spec = study.plan.spec;
        let windows = c.train_windows(spec, |trial| trials[trial].len());
        let objects = |trial: usize| study.plan.ds.trials[trial].meta.object_id;
        let (train, val) = train::split_validation(&windows, &spec.training, &objects, c.id.seed);
        let settings = TrainSettings::resolve(
            &model.info().training,
            &spec.training,
            &c.model.training,
            c.id.seed,
            cell_weights_dir(&study.plan.weights, &c.id.stem(), &c.training_key),
            c.training_key.clone(),
        );
        Job { model, settings, train, val, make_batch }
    }
}

/// Runs the job holding the training lock of its folder, waiting for another process that
/// holds it first (and then reusing its training).
fn train_locked(study: &Study, c: &Cell, job: &Job) -> anyhow::Result<Training> {
    let progress = Progress::auto(c.id.stem());
    let dir = &job.settings.checkpoint_dir;
    let lock_name = dir.file_name().expect("a weights folder").to_string_lossy().into_owned();
    let lock = lock::lock_path(&study.plan.weights, &lock_name);
    let mut out = None;
    let mut work = || -> anyhow::Result<()> {
        out = Some(train_or_reuse(job, &progress, study.plan.opts.force)?);
        Ok(())
    };
    match lock::try_lock(&lock)? {
        lock::Lock::Mine(_held) => work()?,
        lock::Lock::Held(h) => {
            eprintln!("  its training (key {}) is being done by {h}: waiting for it", &c.training_key[..16]);
            lock::wait_then(&lock, work)?;
        }
    }
    Ok(out.expect("the training ran"))
}

/// Trains the job's model in its folder (resuming its checkpoint there), or reuses the
/// finished training of the same key there; `force`: a damaged checkpoint is discarded and
/// the model trained from scratch.
fn train_or_reuse(job: &Job, progress: &Progress, force: bool) -> anyhow::Result<Training> {
    let settings = &job.settings;
    let dir = &settings.checkpoint_dir;
    if force {
        discard_damaged(dir, progress)?;
    }
    let trained = checkpoint::read_state(dir)?.is_some_and(|s| s.tag == settings.tag && s.stop_reason.is_some());
    if trained {
        eprintln!("  re-scoring: trained weights reused ({})", dir.display());
    } else {
        eprintln!(
            "  training on {} windows ({} validation), at most {} epoch{}, batch {}, lr {}",
            job.train.len(),
            job.val.len(),
            settings.epochs,
            if settings.epochs == 1 { "" } else { "s" },
            settings.batch_size,
            settings.learning_rate
        );
    }
    let report = train::fit(job.model, settings, &job.train, &job.val, job.make_batch, progress)?;
    training_record(dir, trained, report)
}

/// Discards the checkpoint in `dir` if it is damaged, so that its model trains from scratch.
fn discard_damaged(dir: &Path, progress: &Progress) -> anyhow::Result<()> {
    match checkpoint::probe(dir) {
        Err(e) if is_damaged(&e) => {
            progress.note(&format!("{e:#}: --force: discarding the checkpoint, retraining from scratch"));
            checkpoint::discard(dir)
        }
        other => other,
    }
}

/// The training for the record: the report of the run that trained the weights in `dir`. A
/// reuse (`reused`) records that run's report (its epochs, losses and throughput) from the
/// folder, marked as reused; a training writes its `report` there.
fn training_record(dir: &Path, reused: bool, report: TrainReport) -> anyhow::Result<Training> {
    let report_path = dir.join(TRAIN_REPORT);
    if !reused {
        write_atomic(&report_path, &serde_json::to_vec_pretty(&report)?)?;
        return Ok(Training::Trained { report, weights_reused: false });
    }
    let report = match std::fs::read(&report_path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| damaged(&report_path, "training report", e))?,
        Err(_) => report,
    };
    Ok(Training::Trained { report, weights_reused: true })
}

/// Fits a model that learns in closed form ([`Model::fit_closed_form`]) on the job's train
/// windows, choosing on its validation windows, and saves the fitted values `fitted` as
/// `best.safetensors` in its folder of the weight store (for scoring and the streaming
/// predictor); returns the fit's report.
fn fit_closed_form(job: &Job, fitted: &candle_nn::VarMap) -> anyhow::Result<ClosedFormFit> {
    let settings = &job.settings;
    eprintln!("  fitting in closed form on {} windows ({} validation)", job.train.len(), job.val.len());
    let windows = FitWindows {
        train: &job.train,
        val: &job.val,
        batch_size: settings.batch_size,
        loss: settings.loss,
        make_batch: job.make_batch,
    };
    let report = job
        .model
        .fit_closed_form(&windows)
        .ok_or_else(|| anyhow::anyhow!("{} has fitted variables but no closed-form fit", job.model.info().name))??;
    let dir = &settings.checkpoint_dir;
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("creating {}: {e}", dir.display()))?;
    let meta = HashMap::from([("tag".to_string(), settings.tag.clone())]);
    save_tensors(&dir.join(checkpoint::BEST), &checkpoint::named_weights(fitted), meta)?;
    Ok(report)
}
