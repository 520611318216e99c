//! `run --dry-run`: the cells, what each needs — "cached" (its record matches), "to re-score"
//! (its trained weights are in the weight store: evaluation and slip only), "to score" (a
//! model with nothing to train), "to train" — and an estimate of the time the others have
//! left from throughput measured earlier (nothing is trained or timed for it), in total and
//! per kind.
//!
//! A cell still to run is estimated from the best measurement there is, in this order:
//! 1. its own checkpoint in the weight store (a run of the same training key was
//!    interrupted, after an epoch or at a mid-epoch checkpoint; or it finished, and only the
//!    evaluation is left): the pace it measured, times the windows it has left to train at
//!    most, plus the evaluation time 2. gives;
//! 2. an earlier record of the same cell (same model and seed, another key: the spec changed):
//!    its training throughput (windows per second) times this cell's windows (train and
//!    validation) and maximum epochs, and its evaluation time scaled by the windows this cell
//!    scores against the ones it scored;
//! 3. a measurement of the same model build by `tactile-bench throughput` in this results
//!    folder (`throughput.json`), taken at this spec's own settings: training windows per
//!    second × this cell's windows and maximum epochs, plus its scored windows at the
//!    measured evaluation pace (the model's forward passes only: metrics and slip forests not
//!    counted);
//! 4. a record of the same model build (options, input size) in another cell of this results
//!    folder (another seed or fold), else in another study's folder beside it
//!    (`results/quick` for `results/all`), scaled as in 2.;
//! 5. failing all of these, the dry run times the cell's model itself, as `throughput` would
//!    but for [`TIMED_NOW`]'s few steps (seconds for most models; it says so, and writes
//!    nothing), once per model build.
//!
//! Records and measurements count only when they ran on the same device and operations path
//! as this run (a GPU's pace says nothing about the CPU's).
//!
//! Early stopping can end training sooner, so an estimate is an upper bound for the epochs
//! it counts; a record measured on another machine or under another load is only as good as
//! that measurement, which is why each estimate names its basis.

use super::options::Selection;
use super::plan::{evaluated_horizon, Cell, Plan};
use super::throughput::{self, Throughput, ThroughputOptions};
use super::weights::cell_weights_dir;
use crate::eval::EvalSettings;
use crate::models::ModelInfo;
use crate::record::ResultRecord;
use crate::train::{self, checkpoint, format_duration};
use candle_core::Device;
use std::path::{Path, PathBuf};

/// How a dry run times a model build that nothing measured yet: one untimed step, two timed
/// ones, half a minute at most.
pub const TIMED_NOW: ThroughputOptions =
    ThroughputOptions { steps: 2, warmup: 1, max_seconds: 30.0, device: None, out: None };

/// The listing: one line per cell (index, name, cached or to run, and the estimate with its
/// basis), then the total time left of the selected cells.
pub(super) fn listing(plan: &Plan) -> anyhow::Result<String> {
    let paces = throughput::read(&plan.dir)?;
    let mut timed: Vec<Throughput> = Vec::new();
    let select = plan.opts.select;
    let mut out = format!("{} cells for spec {} ({}):\n", plan.cells.len(), plan.spec.name, plan.spec_path.display());
    let mut tally = Tally::default();
    for (i, c) in plan.cells.iter().enumerate() {
        let mark = if select != Selection::All && select.includes(i) { "  (selected)" } else { "" };
        let stem = c.id.stem();
        if plan.cached(c) {
            out += &format!("  {i:>4}  {stem:<32} cached{mark}\n");
            continue;
        }
        let cell = pending(plan, c)?;
        let work = cell.work();
        let mut estimate = estimate(&plan.dir, &cell, &paces);
        if estimate.is_none() && select.includes(i) {
            if !timed.iter().any(|t| t.model == cell.model) {
                eprintln!("{stem}: no record or measurement of this model build here; timing a few steps of it now");
                let label = plan.device_label.unwrap_or("cpu");
                let (spec, registry) = (plan.spec, plan.registry);
                timed.push(throughput::time_now(
                    spec,
                    registry,
                    plan.ds,
                    c.fold,
                    c.model,
                    plan.device,
                    label,
                    &TIMED_NOW,
                )?);
            }
            estimate = from_throughput(&cell, &timed, "timed now");
        }
        if select.includes(i) {
            tally.add(work, estimate.as_ref());
        }
        let guess = match estimate {
            Some(e) => format!("≤ {} ({})", format_duration(e.seconds), e.basis),
            None => "time unknown: no record of this model build here yet".into(),
        };
        out += &format!("  {i:>4}  {stem:<32} {}  {guess}{mark}\n", work.label());
    }
    Ok(out + &tally.summary())
}

/// The estimates of the selected cells still to run, added up.
#[derive(Default)]
struct Tally {
    /// Seconds left of the measured cells.
    total: f64,
    /// Cells with an estimate.
    measured: usize,
    /// Cells without one.
    unknown: usize,
    /// Seconds and measured cells per kind of work, in [`Work`] order.
    per_kind: [(f64, usize); 3],
}

impl Tally {
    /// Counts a cell needing `work`, with its estimate if it has one.
    fn add(&mut self, work: Work, estimate: Option<&CellEstimate>) {
        match estimate {
            Some(e) => {
                self.total += e.seconds;
                self.measured += 1;
                self.per_kind[work as usize].0 += e.seconds;
                self.per_kind[work as usize].1 += 1;
            }
            None => self.unknown += 1,
        }
    }

    /// The listing's last line: the time left, in total and per kind of work (none when no
    /// cell is left to run).
    fn summary(&self) -> String {
        let (measured, unknown) = (self.measured, self.unknown);
        if measured == 0 {
            return match unknown {
                0 => String::new(),
                n => format!("time left: not measured yet for any of the {n} {} to run\n", cells_word(n)),
            };
        }
        let kinds: Vec<String> = [Work::Train, Work::Rescore, Work::Score]
            .iter()
            .filter(|&&w| self.per_kind[w as usize].1 > 0)
            .map(|&w| {
                let (seconds, cells) = self.per_kind[w as usize];
                format!("{} ≤ {} ({cells})", w.label(), format_duration(seconds))
            })
            .collect();
        let mut out = format!(
            "time left: ≤ {} for {measured} {} from measured throughput (early stopping can end training sooner): {}",
            format_duration(self.total),
            cells_word(measured),
            kinds.join(", ")
        );
        if unknown > 0 {
            out += &format!("; plus {unknown} {} not measured yet", cells_word(unknown));
        }
        out + "\n"
    }
}

/// What a cell that is not cached needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Work {
    /// Training (from scratch or from its checkpoint), then scoring.
    Train = 0,
    /// Scoring only: its trained weights are in the weight store.
    Rescore = 1,
    /// Scoring only: the model has nothing to train (no parameters, or a checkpoint file).
    Score = 2,
}

impl Work {
    /// How the listing names it.
    fn label(self) -> &'static str {
        match self {
            Work::Train => "to train",
            Work::Rescore => "to re-score",
            Work::Score => "to score",
        }
    }
}

/// "cell" or "cells", for `n` of them.
fn cells_word(n: usize) -> &'static str {
    if n == 1 {
        "cell"
    } else {
        "cells"
    }
}

/// What a dry run knows about a cell it did not find cached.
struct PendingCell {
    /// The cell's file stem (`actp-seed42`).
    stem: String,
    /// The model as built for the cell: records of another build of it (other options, input
    /// size or parameter count) do not measure it.
    model: ModelInfo,
    /// The training key a resumable checkpoint must carry (its tag).
    training_key: String,
    /// The cell's folder in the weight store.
    weights: PathBuf,
    /// Maximum epochs of the cell's training (0 for a model without parameters or one loaded
    /// from a checkpoint file).
    max_epochs: usize,
    /// Windows an epoch passes through the model: train and validation.
    epoch_windows: usize,
    /// Windows its evaluation scores, over every trial of the fold.
    scored_windows: usize,
    /// The device label records carry (`Machine::device`; `None`: the CPU kernels).
    device: Option<String>,
}

/// Builds the cell's model (for its training defaults and horizon) and counts its windows.
fn pending(plan: &Plan, c: &Cell) -> anyhow::Result<PendingCell> {
    let (spec, ds) = (plan.spec, plan.ds);
    let cfg = c.model_config(spec, ds.trials.first().map_or(6, |t| t.pose_dim), Device::Cpu);
    let model = plan.registry.build(&c.model.name, &cfg)?;
    let trains = model.varmap().is_some() && c.model.checkpoint.is_none();
    let max_epochs = if trains {
        let s = train::TrainSettings::resolve(
            &model.info().training,
            &spec.training,
            &c.model.training,
            c.id.seed,
            PathBuf::new(),
            String::new(),
        );
        s.epochs
    } else {
        0
    };
    let (context, horizon) = c.model.window(&spec.preprocess);
    let h = evaluated_horizon(spec, horizon, model.info().extends_horizon);
    let settings = EvalSettings::of(spec, context, h, Device::Cpu);
    let scored_windows =
        c.fold.scored().iter().map(|&(t, role)| settings.window_starts(ds.trials[t].len(), role).len()).sum();
    Ok(PendingCell {
        stem: c.id.stem(),
        model: model.info().clone(),
        training_key: c.training_key.clone(),
        weights: cell_weights_dir(&plan.weights, &c.id.stem(), &c.training_key),
        max_epochs,
        epoch_windows: if trains { c.train_windows(spec, |t| ds.trials[t].len()).len() } else { 0 },
        scored_windows,
        device: plan.device_label.map(str::to_string),
    })
}

impl PendingCell {
    /// Its checkpoint in the weight store, when it is of its training key.
    fn state(&self) -> Option<checkpoint::TrainState> {
        checkpoint::read_state(&self.weights).ok().flatten().filter(|s| s.tag == self.training_key)
    }

    /// What it needs: training, unless it has nothing to train or finished training.
    fn work(&self) -> Work {
        if self.max_epochs == 0 {
            Work::Score
        } else if self.state().is_some_and(|s| s.stop_reason.is_some()) {
            Work::Rescore
        } else {
            Work::Train
        }
    }
}

/// The time one cell is expected to take, and what the estimate rests on.
struct CellEstimate {
    /// Seconds left: training at most its remaining epochs, then evaluation and slip.
    seconds: f64,
    /// Where the throughput came from, for the listing.
    basis: String,
}

/// Estimates `cell` from the checkpoints and records under the results folder `dir` (and
/// the study folders beside it), else from the folder's throughput measurements `paces`;
/// `None` when its model was never measured there on this device.
fn estimate(dir: &Path, cell: &PendingCell, paces: &[Throughput]) -> Option<CellEstimate> {
    let state = cell
        .state()
        .filter(|s| s.stop_reason.is_none() && (s.epochs_done > 0 || s.partial.is_some_and(|p| p.windows > 0)));
    let reference = reference_record(dir, cell);
    let own = reference.as_ref().is_some_and(|(_, name)| name == OWN_RECORD);
    if state.is_none() && !own {
        if let Some(measured) = from_throughput(cell, paces, "measured throughput") {
            return Some(measured);
        }
    }
    let eval = reference.as_ref().map(|(r, _)| {
        let scored: usize = r.trials.iter().map(|t| t.windows).sum();
        r.timings.eval_s * if scored > 0 { cell.scored_windows as f64 / scored as f64 } else { 1.0 }
    });
    let (train_s, basis) = match (&state, &reference) {
        (Some(s), _) => {
            // Progress in windows: every window of the finished epochs, and the train windows
            // of an unfinished one (a mid-epoch checkpoint), at the pace the run measured.
            let partial = s.partial.map_or(0, |p| p.windows);
            let done = s.epochs_done * cell.epoch_windows + partial;
            let left =
                if s.stop_reason.is_some() { 0 } else { (cell.max_epochs * cell.epoch_windows).saturating_sub(done) };
            let mut basis = format!("its checkpoint: {} of at most {} epochs done", s.epochs_done, cell.max_epochs);
            if let Some(p) = s.partial {
                basis += &format!(
                    " and {} batch{} of the next",
                    p.batches_done,
                    if p.batches_done == 1 { "" } else { "es" }
                );
            }
            match &reference {
                Some((_, name)) => basis += &format!("; evaluation from {name}"),
                None => basis += "; evaluation not measured yet",
            }
            (left as f64 * s.wall_s / done as f64, basis)
        }
        (None, Some((_, name))) if cell.max_epochs == 0 => (0.0, name.clone()),
        (None, Some((_, name))) if cell.work() == Work::Rescore => {
            (0.0, format!("trained weights reused; evaluation from {name}"))
        }
        (None, Some((r, name))) => (cell.max_epochs as f64 * epoch_seconds(r, cell.epoch_windows)?, name.clone()),
        (None, None) => return from_throughput(cell, paces, "measured throughput"),
    };
    Some(CellEstimate { seconds: train_s + eval.unwrap_or(0.0), basis })
}

/// The estimate from a `throughput` measurement of the cell's model build on its device,
/// its basis named by `source`.
fn from_throughput(cell: &PendingCell, paces: &[Throughput], source: &str) -> Option<CellEstimate> {
    let device = cell.device.as_deref().unwrap_or("cpu");
    let t = paces.iter().find(|t| t.model == cell.model && t.device == device)?;
    let train = if cell.max_epochs == 0 || cell.work() == Work::Rescore {
        0.0
    } else if t.train_windows_per_s > 0.0 {
        cell.max_epochs as f64 * cell.epoch_windows as f64 / t.train_windows_per_s
    } else {
        return None;
    };
    let eval = cell.scored_windows as f64 / t.eval_windows_per_s.max(f64::MIN_POSITIVE);
    let basis = match t.steps {
        0 => format!("{source} on {device}: evaluation only"),
        n => format!(
            "{source} on {device}: {:.0} ms per step of {}, {n} step{}",
            t.step_s_median * 1e3,
            t.batch_size,
            if n == 1 { "" } else { "s" }
        ),
    };
    Some(CellEstimate { seconds: train + eval, basis })
}

/// Seconds an epoch of `windows` windows takes at the record's training throughput, else (a
/// report without one) at the record's seconds per epoch; `None` if it trained nothing.
fn epoch_seconds(r: &ResultRecord, windows: usize) -> Option<f64> {
    let t = r.training.as_ref()?.report()?;
    if t.windows_per_s > 0.0 {
        return Some(windows as f64 / t.windows_per_s);
    }
    let epochs = Some(t.epochs_run).filter(|&e| e > 0)?;
    Some(r.timings.train_s / epochs as f64)
}

/// How an estimate names the cell's own earlier record.
const OWN_RECORD: &str = "an earlier record of this cell";

/// The record that measured the cell best, with how to name it: its own earlier record, else
/// the first record of the same model build (by file name) in `dir`, else in the study folders
/// beside it.
fn reference_record(dir: &Path, cell: &PendingCell) -> Option<(ResultRecord, String)> {
    let same_build = |r: &ResultRecord| r.model == cell.model && r.provenance.machine.device == cell.device;
    let own = ResultRecord::read(&dir.join("records").join(format!("{}.json", cell.stem)));
    if let Some(r) = own.ok().filter(same_build) {
        return Some((r, OWN_RECORD.into()));
    }
    let same_model = |study: &Path| {
        sorted_entries(&study.join("records")).into_iter().find_map(|p| {
            let r = ResultRecord::read(&p).ok().filter(same_build)?;
            Some((r, p.file_stem()?.to_string_lossy().into_owned()))
        })
    };
    if let Some((r, stem)) = same_model(dir) {
        return Some((r, format!("the record {stem}")));
    }
    sorted_entries(dir.parent()?).into_iter().filter(|d| d != dir && d.is_dir()).find_map(|d| {
        let (r, stem) = same_model(&d)?;
        Some((r, format!("the record {}/{stem}", d.file_name()?.to_string_lossy())))
    })
}

/// The entries of a folder, sorted; none if it cannot be read.
fn sorted_entries(dir: &Path) -> Vec<PathBuf> {
    let mut paths: Vec<PathBuf> =
        std::fs::read_dir(dir).map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect()).unwrap_or_default();
    paths.sort();
    paths
}
