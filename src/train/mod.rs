//! Training: one loop for every model with trainable variables (STUDY §5).
//!
//! [`fit`] runs Adam ([`adam`]) over shuffled batches, evaluates the validation windows after
//! every epoch, stops early after `patience` consecutive rises of the validation loss, keeps
//! the best-validation weights, and checkpoints every epoch so that an interrupted run resumes
//! where it stopped with results identical to an uninterrupted one ([`checkpoint`]).

pub mod adam;
pub mod checkpoint;
mod progress;

pub use progress::Progress;

use crate::common::threads::on_pool;
use crate::data::WindowRef;
use crate::models::{Batch, Mode, Model, TrainingDefaults};
use crate::spec::{LossKind, TrainingOverrides, TrainingSpec, Validation};
use adam::Adam;
use anyhow::Context;
use checkpoint::{PartialEpoch, TrainState, BEST, LAST, STATE};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

/// Sets the number of CPU threads candle's kernels use (0 = all cores), through
/// `RAYON_NUM_THREADS` (matrix products) and `CANDLE_NUM_THREADS` (element-wise operations).
///
/// Call it first, before any candle operation: both thread pools are sized once, on first use,
/// and the setting is process-wide.
pub fn set_threads(n: usize) {
    let n = if n == 0 { std::thread::available_parallelism().map_or(1, |p| p.get()) } else { n };
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    std::env::set_var("CANDLE_NUM_THREADS", n.to_string());
}

/// One optimiser step of `model` on `batch`: the training loss, its gradients and Adam's
/// update, on rayon's pool ([`on_pool`]). Returns the loss (reading it waits for the device
/// to finish the step).
pub fn train_step(model: &dyn Model, adam: &mut Adam, batch: &Batch, loss: LossKind) -> candle_core::Result<f32> {
    on_pool(|| {
        model.set_training_step(adam.steps());
        let loss = model.training_loss(batch, loss)?;
        adam.step(&loss.backward()?)?;
        loss.to_scalar::<f32>()
    })
}

/// Everything [`fit`] needs to know about one training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainSettings {
    /// Loss over the horizon predictions.
    pub loss: LossKind,
    /// Maximum epochs.
    pub epochs: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Windows per batch (train and validation).
    pub batch_size: usize,
    /// Consecutive rises of the validation loss that stop training (0: never stop early).
    pub patience: usize,
    /// Seed of the per-epoch shuffles.
    pub seed: u64,
    /// Wall-clock budget in seconds, all sessions of the run together (0: none); training
    /// stops after the epoch that crosses it.
    pub time_budget_s: f64,
    /// Seconds between mid-epoch checkpoints (0: only at epoch ends), so that an interrupted
    /// long epoch resumes where it was.
    pub checkpoint_every_s: f64,
    /// Folder of the checkpoints (`best.safetensors`, `last.safetensors`, `state.json`).
    pub checkpoint_dir: PathBuf,
    /// Identifies the run (spec hash + cell key); stored in the checkpoint, a resume requires
    /// the same tag.
    pub tag: String,
}

impl TrainSettings {
    /// The settings of one cell: the model's own spec overrides, else the spec-wide
    /// `training.epochs` / `training.batch_size`, else the model's study defaults; patience
    /// from the spec; the time budget from the model's overrides, else the spec.
    pub fn resolve(
        defaults: &TrainingDefaults,
        spec: &TrainingSpec,
        model_overrides: &TrainingOverrides,
        seed: u64,
        checkpoint_dir: PathBuf,
        tag: String,
    ) -> Self {
        TrainSettings {
            loss: model_overrides.loss.unwrap_or(defaults.loss),
            epochs: model_overrides.epochs.or(spec.epochs).unwrap_or(defaults.epochs),
            learning_rate: model_overrides.learning_rate.unwrap_or(defaults.learning_rate),
            batch_size: model_overrides.batch_size.or(spec.batch_size).unwrap_or(defaults.batch_size),
            patience: spec.patience,
            seed,
            time_budget_s: model_overrides.time_budget_s.unwrap_or(spec.time_budget_s),
            checkpoint_every_s: spec.checkpoint_every_s,
            checkpoint_dir,
            tag,
        }
    }
}

/// What a training run did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    /// Epochs finished, all sessions together.
    pub epochs_run: usize,
    /// The epoch (1-based) whose weights the model holds at the end; 0 if none ran.
    pub best_epoch: usize,
    /// Mean train loss per epoch.
    pub train_loss: Vec<f64>,
    /// Mean validation loss per epoch (empty without validation windows).
    pub val_loss: Vec<f64>,
    /// Why training ended.
    pub stop_reason: String,
    /// The epochs already done when this call started from a checkpoint.
    pub resumed_from: Option<usize>,
    /// Training wall time, all sessions together.
    pub wall_s: f64,
    /// Train windows per second in this call's training batches (0 if it trained none, or
    /// in a report written before it was recorded).
    #[serde(default)]
    pub windows_per_s: f64,
}

/// Trains `model` on `train`, selecting on `val`, as `settings` says.
///
/// Each epoch shuffles `train` with a ChaCha8 generator seeded by `settings.seed` on stream
/// `epoch` (0-based), so the order depends on nothing else; the last batch may be short.
/// After every epoch the validation loss (the same loss over the horizon predictions of a
/// [`Mode::Eval`] forward pass, no gradients, in batches) is computed. The validation loss
/// *rose* in an epoch when it is strictly greater than the previous epoch's; training stops
/// once it has risen in `patience` consecutive epochs. The best epoch (lowest validation
/// loss; without validation windows, lowest train loss) is saved as `best.safetensors` and
/// loaded back into the model at the end. A run whose `state.json` carries the same tag
/// resumes after its last finished epoch (a finished run returns at once with its best
/// weights loaded); a checkpoint of another tag is discarded. A model without variables is
/// not trained. Training also stops when a loss is not finite. Before every batch the model
/// is told how many Adam steps have been taken ([`Model::set_training_step`]); that count is
/// saved in `state.json` and restored on resume, so step-dependent training (scheduled
/// sampling) continues where it stopped.
pub fn fit(
    model: &dyn Model,
    settings: &TrainSettings,
    train: &[WindowRef],
    val: &[WindowRef],
    make_batch: &dyn Fn(&[WindowRef]) -> candle_core::Result<Batch>,
    progress: &Progress,
) -> anyhow::Result<TrainReport> {
    let Some(varmap) = model.varmap() else {
        return Ok(TrainReport {
            epochs_run: 0,
            best_epoch: 0,
            train_loss: Vec::new(),
            val_loss: Vec::new(),
            stop_reason: "no trainable parameters".into(),
            resumed_from: None,
            wall_s: 0.0,
            windows_per_s: 0.0,
        });
    };
    anyhow::ensure!(settings.batch_size > 0, "training batch size must be positive");
    anyhow::ensure!(!train.is_empty(), "no train windows to fit {}", model.info().name);
    let dir = &settings.checkpoint_dir;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let device =
        varmap.all_vars().first().map(|v| v.device().clone()).context("the model's varmap holds no variable")?;
    let mut adam = Adam::new(varmap, settings.learning_rate)?;
    let (mut state, resumed_from) = match resume(varmap, &mut adam, settings, &device, progress)? {
        Resumed::Finished(report) => return Ok(report),
        Resumed::At(state, resumed_from) => (state, resumed_from),
    };

    let clock = Clock { started: Instant::now(), wall_before: state.wall_s };
    let (mut trained_windows, mut train_secs) = (0usize, 0.0f64);
    let batches = train.len().div_ceil(settings.batch_size);
    while state.stop_reason.is_none() {
        let epoch = state.epochs_done;
        if epoch >= settings.epochs {
            state.stop_reason = Some(reached_max_epochs(settings.epochs));
            state.wall_s = clock.wall_s();
            checkpoint::write_state(dir, &state)?;
            break;
        }
        let resumed = state.partial.take().unwrap_or(PartialEpoch { batches_done: 0, loss_sum: 0.0, windows: 0 });
        let bar = progress.epoch(epoch + 1, settings.epochs, batches, resumed.batches_done);
        let t0 = Instant::now();
        let epoch_run = EpochRun { model, varmap, settings, clock };
        let (sum, n) = epoch_run.train(&mut adam, &mut state, train, make_batch, resumed, &bar)?;
        let secs = t0.elapsed().as_secs_f64();
        train_secs += secs;
        trained_windows += n - resumed.windows;
        let train_loss = sum / n as f64;
        let val_loss = if val.is_empty() {
            None
        } else {
            Some(validation_loss(model, val, settings.batch_size, settings.loss, make_batch)?)
        };
        let selection = val_loss.unwrap_or(train_loss);
        if !train_loss.is_finite() || !selection.is_finite() {
            state.stop_reason = Some(format!("the loss is not finite in epoch {}", epoch + 1));
            state.wall_s = clock.wall_s();
            checkpoint::write_state(dir, &state)?;
            bar.finish(&format!("epoch {}: the loss is not finite; stopping", epoch + 1));
            break;
        }
        record_epoch(&mut state, varmap, &adam, settings, (train_loss, val_loss))?;
        state.wall_s = clock.wall_s();
        state.stop_reason = stop_reason(settings, &state);
        save_last(varmap, &adam, settings, &mut state, None)?;

        let eta = if state.stop_reason.is_some() {
            0.0
        } else {
            (settings.epochs - state.epochs_done) as f64
                * (clock.started.elapsed().as_secs_f64() / (state.epochs_done - resumed_from.unwrap_or(0)) as f64)
        };
        let val_text = val_loss.map_or("-".to_string(), |v| format!("{v:.6}"));
        bar.finish(&format!(
            "epoch {}/{}: train {train_loss:.6} val {val_text} (best epoch {}) | {:.0} windows/s | {secs:.1} s | eta ≤ {}",
            epoch + 1,
            settings.epochs,
            state.best_epoch,
            n as f64 / secs,
            format_duration(eta)
        ));
    }
    if let Some(reason) = &state.stop_reason {
        progress.note(reason);
    }
    load_best(varmap, &state, dir, &device)?;
    let windows_per_s = if train_secs > 0.0 { trained_windows as f64 / train_secs } else { 0.0 };
    Ok(report(&state, resumed_from, windows_per_s))
}

/// Where [`fit`] starts: a finished training's report, or the state to go on from and the
/// epochs already done when it is a resume.
enum Resumed {
    Finished(TrainReport),
    At(TrainState, Option<usize>),
}

/// Reads the checkpoint folder: a finished training of the same tag loads its best weights;
/// an unfinished one loads its last weights and Adam's moments; one of another tag is
/// discarded, as is nothing, and training starts from the model's initial weights.
fn resume(
    varmap: &candle_nn::VarMap,
    adam: &mut Adam,
    settings: &TrainSettings,
    device: &candle_core::Device,
    progress: &Progress,
) -> anyhow::Result<Resumed> {
    let dir = &settings.checkpoint_dir;
    let fresh = TrainState {
        tag: settings.tag.clone(),
        epochs_done: 0,
        train_loss: Vec::new(),
        val_loss: Vec::new(),
        best_epoch: 0,
        best_loss: None,
        rises: 0,
        adam_steps: 0,
        wall_s: 0.0,
        stop_reason: None,
        partial: None,
    };
    let prev = match checkpoint::read_state(dir)?.map(|prev| newer_state_in_last(dir, prev, device)).transpose()? {
        Some(prev) if prev.tag == settings.tag => prev,
        other => {
            if let Some(prev) = other {
                progress.note(&format!("discarding the checkpoint of another run (tag {:?})", prev.tag));
            }
            checkpoint::discard(dir)?;
            return Ok(Resumed::At(fresh, None));
        }
    };
    if prev.stop_reason.is_some() {
        progress.note(&format!("training already finished after epoch {}; loading its best weights", prev.epochs_done));
        load_best(varmap, &prev, dir, device)?;
        return Ok(Resumed::Finished(report(&prev, Some(prev.epochs_done), 0.0)));
    }
    if prev.epochs_done == 0 && prev.partial.is_none() {
        return Ok(Resumed::At(prev, None));
    }
    let path = dir.join(LAST);
    let (tensors, meta) = checkpoint::load_tensors(&path, device)?;
    let at = |key: &str| meta.get(key).and_then(|e| e.parse::<usize>().ok()).unwrap_or(0);
    let batches_done = prev.partial.map_or(0, |p| p.batches_done);
    anyhow::ensure!(
        (at("epochs_done"), at("batches_done")) == (prev.epochs_done, batches_done),
        "{} is from epoch {} batch {} but {} says epoch {} batch {batches_done}",
        path.display(),
        at("epochs_done"),
        at("batches_done"),
        STATE,
        prev.epochs_done
    );
    checkpoint::set_weights(varmap, &tensors, &path)?;
    adam.load_state(&tensors, prev.adam_steps)?;
    progress.note(&match batches_done {
        0 => format!("resuming after epoch {}", prev.epochs_done),
        b => format!("resuming epoch {} after batch {b}", prev.epochs_done + 1),
    });
    let epochs_done = prev.epochs_done;
    Ok(Resumed::At(prev, Some(epochs_done)))
}

/// Training wall time across sessions: this session's start and the time before it.
#[derive(Clone, Copy)]
struct Clock {
    started: Instant,
    wall_before: f64,
}

impl Clock {
    /// Wall time so far, all sessions together.
    fn wall_s(&self) -> f64 {
        self.wall_before + self.started.elapsed().as_secs_f64()
    }
}

/// One epoch's batches of one training run.
struct EpochRun<'a> {
    model: &'a dyn Model,
    varmap: &'a candle_nn::VarMap,
    settings: &'a TrainSettings,
    clock: Clock,
}

impl EpochRun<'_> {
    /// Trains epoch `state.epochs_done + 1` from where `resumed` left it, in the order its
    /// seed gives, checkpointing mid-epoch every `checkpoint_every_s`; returns the sum of
    /// the batch losses weighted by their windows, and the windows.
    fn train(
        &self,
        adam: &mut Adam,
        state: &mut TrainState,
        train: &[WindowRef],
        make_batch: &dyn Fn(&[WindowRef]) -> candle_core::Result<Batch>,
        resumed: PartialEpoch,
        bar: &progress::EpochProgress,
    ) -> anyhow::Result<(f64, usize)> {
        let settings = self.settings;
        let mut order = train.to_vec();
        let mut rng = ChaCha8Rng::seed_from_u64(settings.seed);
        rng.set_stream(state.epochs_done as u64);
        order.shuffle(&mut rng);
        let batches = train.len().div_ceil(settings.batch_size);
        let t0 = Instant::now();
        let mut last_save = Instant::now();
        let (mut sum, mut n) = (resumed.loss_sum, resumed.windows);
        for (b, chunk) in order.chunks(settings.batch_size).enumerate().skip(resumed.batches_done) {
            let loss = train_step(self.model, adam, &make_batch(chunk)?, settings.loss)?;
            sum += loss as f64 * chunk.len() as f64;
            n += chunk.len();
            bar.batch(sum / n as f64, (n - resumed.windows) as f64 / t0.elapsed().as_secs_f64());
            let every = settings.checkpoint_every_s;
            if every > 0.0 && b + 1 < batches && last_save.elapsed().as_secs_f64() >= every {
                let partial = PartialEpoch { batches_done: b + 1, loss_sum: sum, windows: n };
                state.wall_s = self.clock.wall_s();
                save_last(self.varmap, adam, settings, state, Some(partial))?;
                last_save = Instant::now();
            }
        }
        Ok((sum, n))
    }
}

/// Adds a finished epoch's `(train, validation)` losses to `state`: the count of rises of
/// the validation loss, and the best weights (`best.safetensors`) when its selection loss
/// (validation, else train) is the lowest so far.
fn record_epoch(
    state: &mut TrainState,
    varmap: &candle_nn::VarMap,
    adam: &Adam,
    settings: &TrainSettings,
    (train_loss, val_loss): (f64, Option<f64>),
) -> anyhow::Result<()> {
    if let (Some(v), Some(&prev)) = (val_loss, state.val_loss.last()) {
        state.rises = if v > prev { state.rises + 1 } else { 0 };
    }
    let epoch = state.epochs_done + 1;
    state.train_loss.push(train_loss);
    state.val_loss.extend(val_loss);
    state.epochs_done = epoch;
    state.adam_steps = adam.steps();
    let selection = val_loss.unwrap_or(train_loss);
    if state.best_loss.is_none_or(|b| selection < b) {
        state.best_loss = Some(selection);
        state.best_epoch = epoch;
        let meta = HashMap::from([("tag".to_string(), settings.tag.clone()), ("epoch".to_string(), epoch.to_string())]);
        let path = settings.checkpoint_dir.join(BEST);
        crate::common::tensors::save_tensors(&path, &checkpoint::named_weights(varmap), meta)?;
    }
    Ok(())
}

/// Why training ends after the epoch `state` has just recorded, if it does: early stopping,
/// the epoch limit or the time budget.
fn stop_reason(settings: &TrainSettings, state: &TrainState) -> Option<String> {
    if settings.patience > 0 && state.rises >= settings.patience {
        Some(format!("early stopping: the validation loss rose in {} consecutive epochs", state.rises))
    } else if state.epochs_done >= settings.epochs {
        Some(reached_max_epochs(settings.epochs))
    } else if settings.time_budget_s > 0.0 && state.wall_s >= settings.time_budget_s {
        Some(format!("time budget of {} s spent", settings.time_budget_s))
    } else {
        None
    }
}

/// Saves the weights and Adam's state as `last.safetensors`, then `state` (with `partial`, the
/// progress of an unfinished epoch) as `state.json`: each file atomically, the weights first,
/// carrying the same state in their metadata.
fn save_last(
    varmap: &candle_nn::VarMap,
    adam: &Adam,
    settings: &TrainSettings,
    state: &mut TrainState,
    partial: Option<PartialEpoch>,
) -> anyhow::Result<()> {
    state.partial = partial;
    state.adam_steps = adam.steps();
    let mut tensors = checkpoint::named_weights(varmap);
    tensors.extend(adam.state_tensors()?);
    let meta = HashMap::from([
        ("tag".to_string(), settings.tag.clone()),
        ("epochs_done".to_string(), state.epochs_done.to_string()),
        ("batches_done".to_string(), partial.map_or(0, |p| p.batches_done).to_string()),
        // The state rides along: a run killed between this write and `state.json`'s resumes
        // from it (see `newer_state_in_last`).
        ("state".to_string(), serde_json::to_string(state)?),
    ]);
    let dir = &settings.checkpoint_dir;
    crate::common::tensors::save_tensors(&dir.join(LAST), &tensors, meta)?;
    checkpoint::write_state(dir, state)
}

/// `state.json` is written right after `last.safetensors`, from the same state, which the
/// weights also carry in their metadata; a run killed between the two writes leaves the
/// weights of epoch k+1 beside the state of epoch k. An unfinished `prev` that differs from
/// the state in the weights (same tag) is therefore that case: the weights' state is taken
/// and `state.json` repaired. Otherwise `prev` is returned unchanged.
fn newer_state_in_last(
    dir: &std::path::Path,
    prev: TrainState,
    device: &candle_core::Device,
) -> anyhow::Result<TrainState> {
    let path = dir.join(LAST);
    if prev.stop_reason.is_some() || !path.exists() {
        return Ok(prev);
    }
    let (_, meta) = checkpoint::load_tensors(&path, device)?;
    let newer = meta.get("state").and_then(|s| serde_json::from_str::<TrainState>(s).ok());
    match newer {
        Some(n) if n.tag == prev.tag && n != prev => {
            checkpoint::write_state(dir, &n)?;
            Ok(n)
        }
        _ => Ok(prev),
    }
}

/// Loads `best.safetensors` into `varmap` when an epoch has been selected.
fn load_best(
    varmap: &candle_nn::VarMap,
    state: &TrainState,
    dir: &std::path::Path,
    device: &candle_core::Device,
) -> anyhow::Result<()> {
    if state.best_epoch > 0 {
        checkpoint::load_weights(varmap, &dir.join(BEST), device)?;
    }
    Ok(())
}

fn report(state: &TrainState, resumed_from: Option<usize>, windows_per_s: f64) -> TrainReport {
    TrainReport {
        epochs_run: state.epochs_done,
        best_epoch: state.best_epoch,
        train_loss: state.train_loss.clone(),
        val_loss: state.val_loss.clone(),
        stop_reason: state.stop_reason.clone().unwrap_or_default(),
        resumed_from,
        wall_s: state.wall_s,
        windows_per_s,
    }
}

/// The mean loss `kind` of `model`'s [`Mode::Eval`] predictions over `windows`, in batches
/// of `batch_size` (each batch weighted by its windows).
pub fn validation_loss(
    model: &dyn Model,
    windows: &[WindowRef],
    batch_size: usize,
    kind: LossKind,
    make_batch: &dyn Fn(&[WindowRef]) -> candle_core::Result<Batch>,
) -> anyhow::Result<f64> {
    anyhow::ensure!(!windows.is_empty() && batch_size > 0, "validation needs windows and a positive batch size");
    let (mut sum, mut n) = (0.0f64, 0usize);
    for chunk in windows.chunks(batch_size) {
        let batch = make_batch(chunk)?;
        let loss = on_pool(|| {
            let pred = model.forward(&batch, Mode::Eval)?;
            crate::nn::loss::horizon_loss(kind, &pred, &batch.target()?)?.to_scalar::<f32>()
        })?;
        sum += loss as f64 * chunk.len() as f64;
        n += chunk.len();
    }
    Ok(sum / n as f64)
}

/// Splits the train windows into (train, validation) as `spec.validation` says:
///
/// - `Tail`: the last `validation_fraction` of the windows in trial order (sorted by trial,
///   then start): the first ⌊n·(1 − fraction)⌋ train, the rest validate (the study).
/// - `Random`: the same number of windows drawn at random (ChaCha8 from `seed`).
/// - `Objects(ids)`: every window of a trial whose object (`objects_of_trial(trial)`) is
///   listed; the fraction is not used.
///
/// Both parts keep the order of `train`.
pub fn split_validation(
    train: &[WindowRef],
    spec: &TrainingSpec,
    objects_of_trial: &dyn Fn(usize) -> u32,
    seed: u64,
) -> (Vec<WindowRef>, Vec<WindowRef>) {
    let n = train.len();
    let fraction = spec.validation_fraction.clamp(0.0, 1.0);
    let n_val = n - ((n as f64) * (1.0 - fraction)).floor() as usize;
    let held: Vec<bool> = match &spec.validation {
        Validation::Tail => {
            let mut idx: Vec<usize> = (0..n).collect();
            idx.sort_by_key(|&i| train[i]);
            let mut held = vec![false; n];
            for &i in &idx[n - n_val..] {
                held[i] = true;
            }
            held
        }
        Validation::Random => {
            let mut idx: Vec<usize> = (0..n).collect();
            idx.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
            let mut held = vec![false; n];
            for &i in &idx[..n_val] {
                held[i] = true;
            }
            held
        }
        Validation::Objects(ids) => train.iter().map(|w| ids.contains(&objects_of_trial(w.trial))).collect(),
    };
    let (mut kept, mut validation) = (Vec::new(), Vec::new());
    for (w, h) in train.iter().zip(held) {
        if h {
            validation.push(*w);
        } else {
            kept.push(*w);
        }
    }
    (kept, validation)
}

/// The stop reason of a run that trained all its epochs.
fn reached_max_epochs(epochs: usize) -> String {
    format!("reached the maximum of {epochs} epoch{}", if epochs == 1 { "" } else { "s" })
}

/// `1h 02m`, `3m 05s` or `12s`.
pub fn format_duration(secs: f64) -> String {
    let s = secs.round() as u64;
    match (s / 3600, (s / 60) % 60, s % 60) {
        (0, 0, s) => format!("{s}s"),
        (0, m, s) => format!("{m}m {s:02}s"),
        (h, m, _) => format!("{h}h {m:02}m"),
    }
}
