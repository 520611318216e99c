//! The runner: a spec becomes cells (model × seed × fold); each cell builds its model,
//! trains it if it has parameters, scores every trial, and writes its record; then the
//! tables are rendered from the records.

use crate::data::scaler::Scaler;
use crate::data::splits::{self, Fold};
use crate::data::windows::{build_batch, window_starts};
use crate::data::{Dataset, ScaledTrial, WindowRef};
use crate::eval::TrialScore;
use crate::eval::{self, EvalSettings};
use crate::models::{Model, ModelConfig, Registry};
use crate::record::{
    self, CellId, GroundTruthRecord, Machine, Manifest, Provenance, ResultRecord, Timings, Trace, TraceStep, Training,
};
use crate::report;
use crate::slip::pipeline::{
    first_test_time, forest_result, frame, predicted_samples, true_samples, Samples, TestSamples, TestTrial,
};
use crate::slip::SlipForest;
use crate::spec::{self, ModelSpec, ScalerFit, Spec};
use crate::train;
use candle_core::Device;
use std::path::{Path, PathBuf};
use std::time::Instant;

mod dry_run;
pub mod lock;
mod side_by_side;
pub mod throughput;

/// How `run` behaves.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Recompute cells whose record is already there.
    pub force: bool,
    /// Print the cells and which are cached; compute nothing.
    pub dry_run: bool,
    /// Results root instead of the spec's `output.dir`.
    pub out: Option<PathBuf>,
    /// Which cells to compute (the others are left to other processes).
    pub select: Selection,
    /// Device instead of the spec's `device:` (`cpu` or `cuda:N`; `--device`).
    pub device: Option<String>,
    /// Cells computed at once (`--jobs`; 0 and 1: one after the other).
    pub jobs: usize,
    /// Print the per-trial loading notes (`-v`), not only their summary.
    pub verbose: bool,
}

/// Which cells of a study one `run` computes. A partial run writes its cells' records and
/// the manifest but no tables: `report` renders them once every cell has finished.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Selection {
    /// Every cell.
    #[default]
    All,
    /// One cell by its 0-based index (`--cell I`, a Slurm array task).
    Cell(usize),
    /// Every cell whose index is `index` modulo `count` (`--shard k/n`).
    Shard {
        /// k, 0-based.
        index: usize,
        /// n.
        count: usize,
    },
}

impl Selection {
    /// Parses `k/n` (`0 <= k < n`).
    pub fn parse_shard(text: &str) -> anyhow::Result<Self> {
        let bad = || anyhow::anyhow!("--shard: expected k/n with 0 <= k < n (e.g. 0/4), got {text:?}");
        let (k, n) = text.split_once('/').ok_or_else(bad)?;
        let (index, count): (usize, usize) =
            (k.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
        anyhow::ensure!(index < count, bad());
        Ok(Selection::Shard { index, count })
    }

    /// Whether cell `i` is computed.
    pub fn includes(self, i: usize) -> bool {
        match self {
            Selection::All => true,
            Selection::Cell(c) => c == i,
            Selection::Shard { index, count } => i % count == index,
        }
    }

    fn check(self, cells: usize) -> anyhow::Result<()> {
        if let Selection::Cell(c) = self {
            anyhow::ensure!(
                c < cells,
                "--cell {c}: the spec has {cells} cells (indices 0..={})",
                cells.saturating_sub(1)
            );
        }
        Ok(())
    }
}

/// The cells of a spec in run order (fold, then model, then seed), from the spec alone:
/// `plan` numbers Slurm array tasks with it and `run --cell` resolves the same index.
pub fn cell_ids(spec: &Spec, registry: &Registry) -> Vec<CellId> {
    let folds: Vec<Option<u32>> = match &spec.splits.folds {
        Some(f) => f.holdout.iter().copied().map(Some).collect(),
        None => vec![None],
    };
    let mut ids = Vec::new();
    for fold in folds {
        for m in spec.models.iter().filter(|m| registry.contains(&m.name)) {
            for &seed in &spec.seeds {
                ids.push(CellId { model: m.cell_name(), seed, fold });
            }
        }
    }
    ids
}

/// What a finished run leaves behind.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// The results folder.
    pub dir: PathBuf,
    /// The tables as printed on the terminal.
    pub tables: String,
}

/// Reads and validates a spec file; returns it with its warnings, or every error.
pub fn load_validated(path: &Path, registry: &Registry) -> anyhow::Result<(Spec, Vec<String>)> {
    load_validated_on(path, registry, None)
}

/// [`load_validated`] with `device` (if given) in place of the spec's `device:`, validated
/// like it.
pub fn load_validated_on(
    path: &Path,
    registry: &Registry,
    device: Option<&str>,
) -> anyhow::Result<(Spec, Vec<String>)> {
    let mut spec = spec::load_spec(path)?;
    if let Some(d) = device {
        spec.device = Some(d.to_string());
    }
    let file = path.display().to_string();
    match spec::validate(&spec, &registry.names(), &file) {
        Ok(warnings) => Ok((spec, warnings)),
        Err(errors) => {
            let lines: Vec<String> = errors.iter().map(|e| e.to_string()).collect();
            anyhow::bail!("invalid spec:\n  {}", lines.join("\n  "))
        }
    }
}

/// One cell of a study.
struct Cell<'a> {
    id: CellId,
    model: &'a ModelSpec,
    fold: &'a Fold,
}

/// Runs every cell of the spec at `path` and writes results and tables.
pub fn run(path: &Path, registry: &Registry, opts: &RunOptions) -> anyhow::Result<RunOutcome> {
    let (mut spec, warnings) = load_validated_on(path, registry, opts.device.as_deref())?;
    if let Some(out) = &opts.out {
        spec.output.dir = out.clone();
    }
    train::set_threads(spec.training.threads);
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    if spec.slip.sweep.is_some() {
        return run_sweep(spec, path, registry, opts);
    }
    run_spec(spec, path, registry, opts, None)
}

/// Runs a label-sensitivity study (`slip.sweep`): every label setting as a study of its own
/// in `<results>/<setting>/` (a results folder like any other, its cells' weights shared
/// through the weight store, so the cells train once), then the sweep's tables and figures
/// in `<results>/` ([`crate::report`]). Within the run each cell is evaluated once: the
/// settings re-score its predictions (labels, forests, slip scores).
fn run_sweep(spec: Spec, path: &Path, registry: &Registry, opts: &RunOptions) -> anyhow::Result<RunOutcome> {
    anyhow::ensure!(
        opts.select == Selection::All,
        "{}: slip.sweep: a sweep runs every cell of every setting; --cell and --shard are for studies without one",
        path.display()
    );
    let dir = spec.results_dir();
    let own = crate::slip::SlipSpec { sweep: None, ..spec.slip.clone() }.label();
    let settings = spec.slip.sweep_settings();
    let cache = ScoreCache::default();
    let mut listing = String::new();
    let mut manifest_settings = Vec::new();
    for (i, slip) in settings.iter().enumerate() {
        let label = slip.label();
        let mut variant = spec.clone();
        variant.name = label.clone();
        variant.output.dir = dir.clone();
        variant.output.weights = Some(spec.weights_dir());
        variant.slip = slip.clone();
        eprintln!(
            "slip setting {}/{}: {label} (drift k {} mm/frame, threshold h {} mm, reset level {} mm)",
            i + 1,
            settings.len(),
            slip.drift_k * 1e3,
            slip.threshold_h * 1e3,
            slip.reset_level * 1e3
        );
        let out = run_spec(variant, path, registry, opts, Some(&cache))?;
        if opts.dry_run {
            listing += &format!("slip setting {}/{}, {label}: {}", i + 1, settings.len(), out.tables);
        }
        manifest_settings.push(record::SweepSetting {
            dir: label.clone(),
            drift_k: slip.drift_k,
            threshold_h: slip.threshold_h,
            reset_level: slip.reset_level,
            is_default: label == own,
        });
    }
    if opts.dry_run {
        return Ok(RunOutcome { dir, tables: listing });
    }
    let manifest = record::SweepManifest {
        schema: record::RECORD_SCHEMA,
        spec_name: spec.name.clone(),
        description: spec.description.clone(),
        spec_hash: spec.hash(),
        spec: spec.clone(),
        settings: manifest_settings,
    };
    crate::common::write_atomic(&dir.join(record::SweepManifest::FILE), &serde_json::to_vec_pretty(&manifest)?)?;
    let tables = report::report(&dir, &spec.output.formats, None)?;
    Ok(RunOutcome { dir, tables })
}

/// Predictions and scores of the cells evaluated so far in this process, by their training
/// key and evaluation settings, so that the label settings of a sweep score each cell's
/// predictions without evaluating it again (the same numbers: evaluation is deterministic).
#[derive(Default)]
struct ScoreCache(std::sync::Mutex<std::collections::HashMap<String, std::sync::Arc<Vec<eval::Scored>>>>);

impl ScoreCache {
    /// The scores under `key`, computing them with `score` the first time.
    fn get_or(
        &self,
        key: String,
        score: impl FnOnce() -> anyhow::Result<Vec<eval::Scored>>,
    ) -> anyhow::Result<std::sync::Arc<Vec<eval::Scored>>> {
        if let Some(hit) = self.0.lock().unwrap_or_else(|e| e.into_inner()).get(&key) {
            return Ok(hit.clone());
        }
        let scored = std::sync::Arc::new(score()?);
        self.0.lock().unwrap_or_else(|e| e.into_inner()).insert(key, scored.clone());
        Ok(scored)
    }
}

/// Runs the cells of one study (no sweep), sharing evaluated cells through `cache` when given.
fn run_spec(
    spec: Spec,
    path: &Path,
    registry: &Registry,
    opts: &RunOptions,
    cache: Option<&ScoreCache>,
) -> anyhow::Result<RunOutcome> {
    // Opened first, so that a missing GPU is reported before anything is loaded or trained.
    let device = spec.device()?;
    let device_label = device_label(&spec, &device);
    if let Some(label) = &device_label {
        eprintln!("device: {label}");
    }
    let t0 = Instant::now();
    let ds = crate::data::source::load_dataset(&spec.data, &spec.preprocess)?;
    eprintln!("data: {} trials from {} ({:.1} s)", ds.trials.len(), ds.source, t0.elapsed().as_secs_f64());
    for line in ds.load_messages(opts.verbose) {
        eprintln!("data: {line}");
    }
    let folds = splits::resolve(&spec.splits, &ds).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let dir = spec.results_dir();
    let models: Vec<&ModelSpec> = spec.models.iter().filter(|m| registry.contains(&m.name)).collect();
    let cells: Vec<Cell> = cell_ids(&spec, registry)
        .into_iter()
        .map(|id| Cell {
            model: models.iter().find(|m| m.cell_name() == id.model).expect("a registered model of the spec"),
            fold: folds.iter().find(|f| f.holdout == id.fold).expect("a resolved fold"),
            id,
        })
        .collect();
    opts.select.check(cells.len())?;
    let keys: Vec<String> = cells.iter().map(|c| cell_key(&spec, &ds, c)).collect();
    let training_keys: Vec<String> = cells.iter().map(|c| training_key(&spec, &ds, c)).collect();
    let record_path = |c: &Cell| dir.join("records").join(format!("{}.json", c.id.stem()));
    let cached = |c: &Cell, key: &str| {
        !opts.force && ResultRecord::read(&record_path(c)).is_ok_and(|r| r.provenance.cell_key == key)
    };
    if opts.dry_run {
        let tables = dry_run::listing(
            &spec,
            path,
            registry,
            &ds,
            &dir,
            &cells,
            &keys,
            &training_keys,
            &cached,
            opts.select,
            device_label.as_deref(),
        )?;
        return Ok(RunOutcome { dir, tables });
    }
    let scaled: Vec<(Scaler, Vec<ScaledTrial>)> = folds.iter().map(|f| scale(&spec, &ds, f)).collect();
    let labels = if spec.slip.enabled {
        ds.trials.iter().map(|t| crate::slip::slip_labels(&t.marker_z, &spec.slip).labels).collect()
    } else {
        Vec::new()
    };
    let study = Study {
        spec: &spec,
        spec_hash: spec.hash(),
        ds: &ds,
        registry,
        dir: dir.clone(),
        weights: spec.weights_dir(),
        labels,
        device,
        device_label,
        force: opts.force,
        scores: cache,
    };
    // A fold's ground-truth forest is computed by the run that computes the fold's first
    // cell, so that cells run as separate processes write it once.
    // Work another live process is doing in this folder (its lock, [`lock`]) is left to it
    // and waited for before the tables.
    let mut ground_truth = Vec::new();
    let mut held_folds = Vec::new();
    if spec.slip.enabled {
        for (fold, (_, trials)) in folds.iter().zip(&scaled) {
            let first = cells.iter().position(|c| std::ptr::eq(c.fold, fold));
            if first.is_some_and(|i| opts.select.includes(i)) {
                let file = ground_truth_file(fold);
                let path =
                    lock::lock_path(&dir, &Path::new(&file).file_stem().expect("a record file").to_string_lossy());
                if let Some(h) = lock::run_locked(&path, || ground_truth_slip(&study, fold, trials, opts.force))? {
                    eprintln!("ground-truth slip forest: being computed by {h}; going on");
                    held_folds.push((path, fold, trials));
                }
            }
            ground_truth.push(ground_truth_file(fold));
        }
    }
    // Computes cell i (holding its lock) unless another process has just written its record;
    // `waited`: the cell was left to another process, whose record is taken even under --force.
    let compute = |i: usize, waited: bool| -> anyhow::Result<()> {
        let (c, key) = (&cells[i], &keys[i]);
        if (waited || !opts.force) && ResultRecord::read(&record_path(c)).is_ok_and(|r| &r.provenance.cell_key == key) {
            eprintln!("[{}/{}] {}: computed by another process", i + 1, cells.len(), c.id.stem());
            return Ok(());
        }
        eprintln!("[{}/{}] {}", i + 1, cells.len(), c.id.stem());
        let fold_index = folds.iter().position(|f| std::ptr::eq(f, c.fold)).expect("fold of cell");
        let (scaler, trials) = &scaled[fold_index];
        let record = run_cell(&study, c, (key, &training_keys[i]), scaler, trials)
            .map_err(|e| crate::recovery::during_run(e, path, opts.out.as_deref(), i))?;
        record.write(&record_path(c))
    };
    let mut todo = Vec::new();
    for (i, (c, key)) in cells.iter().zip(&keys).enumerate() {
        if !opts.select.includes(i) {
            continue;
        }
        if cached(c, key) {
            eprintln!("[{}/{}] {}: cached", i + 1, cells.len(), c.id.stem());
        } else {
            todo.push(i);
        }
    }
    // Cells another live process holds are left to it, and waited for before the tables.
    let held_cells = std::sync::Mutex::new(Vec::new());
    let attempt = |i: usize| -> anyhow::Result<()> {
        if let Some(h) = lock::run_locked(&lock::lock_path(&dir, &cells[i].id.stem()), || compute(i, false))? {
            eprintln!(
                "[{}/{}] {}: being computed by {h}; going on, its record is picked up when it appears",
                i + 1,
                cells.len(),
                cells[i].id.stem()
            );
            held_cells.lock().unwrap_or_else(|e| e.into_inner()).push(i);
        }
        Ok(())
    };
    side_by_side::run(&todo, opts.jobs, spec.training.threads, &|i| cells[i].id.stem(), &attempt)?;
    let mut held_cells = held_cells.into_inner().unwrap_or_else(|e| e.into_inner());
    held_cells.sort_unstable();
    for i in held_cells {
        eprintln!("waiting for {} (being computed by another process)", cells[i].id.stem());
        lock::wait_then(&lock::lock_path(&dir, &cells[i].id.stem()), || compute(i, true))?;
    }
    for (path, fold, trials) in held_folds {
        eprintln!("waiting for the ground-truth slip forest (being computed by another process)");
        lock::wait_then(&path, || ground_truth_slip(&study, fold, trials, false))?;
    }
    let manifest = Manifest {
        schema: record::RECORD_SCHEMA,
        spec_name: spec.name.clone(),
        description: spec.description.clone(),
        spec_hash: study.spec_hash.clone(),
        spec: spec.clone(),
        models: models.iter().map(|m| m.cell_name()).collect(),
        not_registered: spec
            .models
            .iter()
            .filter_map(|m| registry.planned_reason(&m.name).map(|r| (m.name.clone(), r.to_string())))
            .collect(),
        records: cells.iter().map(|c| format!("records/{}.json", c.id.stem())).collect(),
        ground_truth,
        table_steps: spec.evaluation.table_steps.clone(),
    };
    // The manifest depends on the spec and the build only: every partial run writes the same
    // bytes (atomically), so concurrent cells cannot lose each other's writes.
    crate::common::write_atomic(&dir.join(Manifest::FILE), &serde_json::to_vec_pretty(&manifest)?)?;
    if opts.select != Selection::All {
        let ran = (0..cells.len()).filter(|&i| opts.select.includes(i)).count();
        let tables = format!(
            "ran {ran} of {} cells; once every cell has finished, merge with: tactile-bench report {}\n",
            cells.len(),
            dir.display()
        );
        return Ok(RunOutcome { dir, tables });
    }
    let tables = report::report(&dir, &spec.output.formats, None)?;
    Ok(RunOutcome { dir, tables })
}

/// Where a run computes, for records, when not on the CPU kernels: the spec's device
/// (`cuda:0`), or `cpu (composed ops)` with the composed path forced on the CPU.
fn device_label(spec: &Spec, device: &Device) -> Option<String> {
    if !device.is_cpu() {
        spec.device.clone()
    } else {
        crate::models::op_path::composed_on_cpu().then(|| "cpu (composed ops)".to_string())
    }
}

/// Fits the fold's scaler (on its train trials, or on all of its trials) and scales every
/// trial of the dataset with it.
fn scale(spec: &Spec, ds: &Dataset, fold: &Fold) -> (Scaler, Vec<ScaledTrial>) {
    let fit_on: Vec<usize> = match spec.preprocess.scaler_fit {
        ScalerFit::Train => fold.train.clone(),
        ScalerFit::All => fold.scored().into_iter().map(|(i, _)| i).collect(),
    };
    let refs: Vec<&crate::data::Trial> = fit_on.iter().map(|&i| &ds.trials[i]).collect();
    let scaler = Scaler::fit(&refs);
    let scaled = ds.trials.iter().map(|t| scaler.apply(t)).collect();
    (scaler, scaled)
}

/// The scoring key: hash of everything that affects a cell's record, the inputs of its
/// training key and the evaluation and slip settings. Its inputs are those of the cell key
/// before the weight store, so records written then are still reused; `training.threads`
/// enters as 1 whatever the spec says (the thread count changes no number, and records
/// written when the key took it as given, at the default of 1, keep their key).
fn cell_key(spec: &Spec, ds: &Dataset, c: &Cell) -> String {
    let mut inputs = key_inputs(spec, ds, c);
    inputs["training"] = serde_json::to_value(&spec.training).expect("the training settings serialise");
    inputs["training"]["threads"] = 1.into();
    inputs["evaluation"] = evaluation_key(spec);
    inputs["slip"] = serde_json::to_value(&spec.slip).expect("the slip settings serialise");
    crate::common::sha256_hex(inputs.to_string().as_bytes())
}

/// The training key: hash of what a cell's trained weights depend on — the data, its
/// preprocessing and splits, the model with its options and training overrides, the
/// training settings (without `threads` and `checkpoint_every_s`, which change no number),
/// the seed, the fold and the device — and nothing of evaluation or slip. It names the
/// cell's folder in the weight store, so every spec with the same training inputs reuses
/// the weights.
fn training_key(spec: &Spec, ds: &Dataset, c: &Cell) -> String {
    let mut training = serde_json::to_value(&spec.training).expect("the training settings serialise");
    if let Some(t) = training.as_object_mut() {
        t.remove("threads");
        t.remove("checkpoint_every_s");
    }
    let mut inputs = key_inputs(spec, ds, c);
    inputs["training"] = training;
    inputs["key"] = "training".into();
    crate::common::sha256_hex(inputs.to_string().as_bytes())
}

/// What both keys hash: the data, its preprocessing and splits, the model with its options,
/// the seed, the fold, the code and record versions, and where the cell computes
/// ([`add_device`]). The object's keys are sorted when it is written, so the order of
/// insertion changes no key.
fn key_inputs(spec: &Spec, ds: &Dataset, c: &Cell) -> serde_json::Value {
    let mut inputs = serde_json::json!({
        "data_hash": ds.hash,
        "sensor": spec.data.sensor,
        "preprocess": spec.preprocess,
        "splits": spec.splits,
        "model": c.model,
        "seed": c.id.seed,
        "fold": c.id.fold,
        "code": env!("CARGO_PKG_VERSION"),
        "schema": record::RECORD_SCHEMA,
    });
    add_device(spec, &mut inputs);
    inputs
}

/// Adds where the cell computes to a key's inputs: a device other than the CPU, or the
/// composed operations forced on the CPU (they give other last digits than its kernels).
fn add_device(spec: &Spec, inputs: &mut serde_json::Value) {
    if let Some(device) = spec.device.as_deref().filter(|d| *d != "cpu") {
        inputs["device"] = device.into();
    }
    if spec.device.as_deref().is_none_or(|d| d == "cpu") && crate::models::op_path::composed_on_cpu() {
        inputs["ops"] = "composed".into();
    }
}

/// The folder of a cell's trained weights in the weight store `weights`: the cell's name and
/// the start of its training key (`mlp-seed42-0123456789abcdef`; the whole key is the
/// checkpoint's tag).
pub fn cell_weights_dir(weights: &Path, stem: &str, training_key: &str) -> PathBuf {
    weights.join(format!("{stem}-{}", &training_key[..16.min(training_key.len())]))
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
    let mut out: PathBuf = b[common..].iter().map(|_| std::path::Component::ParentDir).collect();
    out.extend(&p[common..]);
    out
}

/// The evaluation settings that change a cell's numbers, for its key (`samples` only when
/// not 1 and `horizon` only when set, so that the keys of runs without them stay as they were).
fn evaluation_key(spec: &Spec) -> serde_json::Value {
    let e = &spec.evaluation;
    let mut key = serde_json::json!({
        "ssim": e.ssim,
        "train_stride": e.train_stride,
        "test_stride": e.test_stride,
        "table_steps": e.table_steps,
        "trace_trial": e.trace_trial,
    });
    if e.samples != 1 {
        key["samples"] = spec.evaluation.samples.into();
    }
    if let Some(n) = e.horizon {
        key["horizon"] = n.into();
    }
    key
}

/// What every cell of one run shares.
struct Study<'a> {
    spec: &'a Spec,
    spec_hash: String,
    ds: &'a Dataset,
    registry: &'a Registry,
    dir: PathBuf,
    /// The weight store ([`Spec::weights_dir`]).
    weights: PathBuf,
    /// Slip labels of every trial (empty when slip prediction is off).
    labels: Vec<Vec<bool>>,
    /// Where models train and predict (`device:`).
    device: Device,
    /// Where the cells compute, for records, when not on the CPU kernels ([`device_label`]).
    device_label: Option<String>,
    /// `--force`: a damaged checkpoint is discarded and its cell retrained from scratch.
    force: bool,
    /// Cells evaluated earlier in this process (a sweep), if they are kept.
    scores: Option<&'a ScoreCache>,
}

/// The horizon a cell is scored at: recurrent models may be rolled out past their trained
/// horizon (on longer windows) when `evaluation.horizon` says so.
fn evaluated_horizon(spec: &Spec, horizon: usize, extends_horizon: bool) -> usize {
    match spec.evaluation.horizon {
        Some(n) if extends_horizon => n.max(horizon),
        _ => horizon,
    }
}

/// The cell's training windows (validation ones included) on its fold's train trials, whose
/// lengths in frames `len` gives.
fn train_windows(spec: &Spec, c: &Cell, len: impl Fn(usize) -> usize) -> Vec<WindowRef> {
    let (context, horizon) = c.model.window(&spec.preprocess);
    let stride = c.model.training.stride.unwrap_or(spec.preprocess.stride);
    c.fold
        .train
        .iter()
        .flat_map(|&trial| {
            window_starts(len(trial), context, horizon, stride, spec.preprocess.window_starts)
                .into_iter()
                .map(move |start| WindowRef { trial, start })
        })
        .collect()
}

/// How the cell's model is built: its window, the data's pose size, its seed and options.
fn model_config(spec: &Spec, c: &Cell, pose_dim: usize, device: Device) -> ModelConfig {
    let (context, horizon) = c.model.window(&spec.preprocess);
    ModelConfig { context, horizon, pose_dim, seed: c.id.seed, device, options: c.model.options.clone() }
}

/// Computes cell `c` under its scoring and training keys `(key, training_key)`: trains its
/// model (or reuses its trained weights from the weight store), scores it and returns its
/// record.
fn run_cell(
    study: &Study,
    c: &Cell,
    (key, training_key): (&str, &str),
    scaler: &Scaler,
    trials: &[ScaledTrial],
) -> anyhow::Result<ResultRecord> {
    let (spec, ds) = (study.spec, study.ds);
    let (context, horizon) = c.model.window(&spec.preprocess);
    let cfg = model_config(spec, c, trials.first().map_or(6, |t| t.pose_dim), study.device.clone());
    let model = study.registry.build(&c.model.name, &cfg)?;
    let t_train = Instant::now();
    let (training, weights) = train_model(study, c, training_key, model.as_ref(), trials)?;
    let train_s = t_train.elapsed().as_secs_f64();
    let t_eval = Instant::now();
    let eval_h = evaluated_horizon(spec, horizon, model.info().extends_horizon);
    let settings = EvalSettings::of(spec, context, eval_h, cfg.device.clone());
    let traced = trace_trial(spec, ds, c.fold)?;
    let steps = slip_steps(spec, horizon);
    let kind = spec.slip.features;
    let mut train_samples: Vec<Samples> = steps.iter().map(|_| Samples::new(kind)).collect();
    let mut test_samples: Vec<TestSamples> = Vec::new();
    let mut scores = Vec::new();
    let mut trace = None;
    let jobs = c.fold.scored();
    let score = || eval::score_trials(model.as_ref(), trials, &jobs, &settings, spec.evaluation.threads);
    let scored = match study.scores {
        Some(cache) => {
            let key =
                serde_json::json!({ "training": training_key, "evaluation": evaluation_key(spec), "horizon": eval_h });
            cache.get_or(crate::common::sha256_hex(key.to_string().as_bytes()), score)?
        }
        None => std::sync::Arc::new(score()?),
    };
    for (&(index, role), s) in jobs.iter().zip(scored.iter()) {
        let t = &ds.trials[index];
        if index == traced {
            trace = Some(make_trace(
                &t.name,
                &trials[index],
                s,
                (context, eval_h),
                spec.evaluation.test_stride,
                &spec.evaluation.table_steps,
            ));
        }
        if !steps.is_empty() {
            let labels = &study.labels[index];
            let per_step = predicted_samples(labels, &trials[index].tactile, s, (context, eval_h), &steps, kind);
            if role.is_test() {
                test_samples.push(TestSamples { index, role, first_t: first_test_time(&s.starts, context), per_step });
            } else {
                train_samples.iter_mut().zip(per_step).for_each(|(all, one)| all.append(one));
            }
        }
        scores.push(TrialScore {
            trial: t.name.clone(),
            folder: t.folder.clone(),
            object: t.meta.object_id,
            role,
            windows: s.windows,
            taxels: s.taxels.clone(),
            image: s.image.clone(),
            best_of: s.best_of.clone(),
        });
    }
    let mut slip = Vec::new();
    for (j, &k) in steps.iter().enumerate() {
        let tests = test_trials(study, &test_samples, j);
        let (result, forest) = forest_result(k, &train_samples[j], &tests, &spec.slip.forest, traced)?;
        save_forest(study, c, k, &train_samples[j], &forest)?;
        slip.push(result);
    }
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
        provenance: Provenance {
            spec_hash: study.spec_hash.clone(),
            cell_key: key.to_string(),
            training_key: Some(training_key.to_string()),
            weights: weights.map(|w| relative_to(&w, &study.dir).display().to_string()),
            data_hash: ds.hash.clone(),
            data_source: ds.source.clone(),
            git_commit: record::git_commit(),
            crate_version: env!("CARGO_PKG_VERSION").to_string(),
            crates: record::crate_versions(),
            machine: Machine { device: study.device_label.clone(), ..Machine::current() },
            created_unix: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
            alignment: record::AlignmentDrop::of(ds, spec.data.max_misalignment),
        },
        timings: Timings { train_s, eval_s },
        scaler: scaler.clone(),
        training,
        trials: scores,
        trace,
        slip,
    })
}

/// Keeps the cell's slip forest at horizon `k` (its trees and training samples) in the
/// results folder ([`crate::slip::store`]), for the streaming predictor.
fn save_forest(study: &Study, c: &Cell, k: usize, train: &Samples, forest: &SlipForest) -> anyhow::Result<()> {
    let path = crate::slip::store::forest_path(&study.dir, &c.id.stem(), k);
    crate::slip::store::save_forest(&path, train, &study.spec.slip.forest, forest)
}

/// The test trials of a forest at slip horizon number `step` (of [`slip_steps`]).
fn test_trials<'a>(study: &'a Study, samples: &'a [TestSamples], step: usize) -> Vec<TestTrial<'a>> {
    samples
        .iter()
        .map(|t| TestTrial {
            index: t.index,
            name: &study.ds.trials[t.index].name,
            object: study.ds.trials[t.index].meta.object_id,
            role: t.role,
            first_t: t.first_t,
            stride: study.spec.evaluation.test_stride,
            samples: &t.per_step[step],
            labels: &study.labels[t.index],
        })
        .collect()
}

/// The slip horizons scored for a model of horizon `horizon`.
fn slip_steps(spec: &Spec, horizon: usize) -> Vec<usize> {
    if spec.slip.enabled {
        spec.slip.horizons.iter().copied().filter(|&k| k <= horizon).collect()
    } else {
        Vec::new()
    }
}

/// The forest on ground-truth frames for one fold (the reference row of table 5): fitted on
/// every frame of the train trials, scored at the same test times as the models. Reused
/// from its record when its inputs are unchanged.
fn ground_truth_slip(study: &Study, fold: &Fold, trials: &[ScaledTrial], force: bool) -> anyhow::Result<()> {
    let spec = study.spec;
    let (c, h) = (spec.preprocess.context, spec.preprocess.horizon);
    let file = ground_truth_file(fold);
    let key = crate::common::sha256_hex(
        serde_json::json!({
            "data_hash": study.ds.hash, "sensor": spec.data.sensor, "preprocess": spec.preprocess,
            "splits": spec.splits, "slip": spec.slip, "fold": fold.holdout,
            "test_stride": spec.evaluation.test_stride,
            "code": env!("CARGO_PKG_VERSION"), "schema": record::RECORD_SCHEMA,
        })
        .to_string()
        .as_bytes(),
    );
    let path = study.dir.join(&file);
    if !force && GroundTruthRecord::read(&path).is_ok_and(|r| r.key == key) {
        eprintln!("ground-truth slip forest: cached");
        return Ok(());
    }
    let kind = spec.slip.features;
    let mut train = Samples::new(kind);
    for &i in &fold.train {
        let tactile = &trials[i].tactile;
        for f in 0..trials[i].len() {
            train.push(frame(tactile, f), (f > 0).then(|| frame(tactile, f - 1)), study.labels[i][f]);
        }
    }
    let traced = trace_trial(spec, study.ds, fold)?;
    let steps = slip_steps(spec, h);
    let mut slip = Vec::new();
    let settings = EvalSettings::of(spec, c, h, Device::Cpu);
    let test_samples: Vec<TestSamples> = fold
        .test
        .iter()
        .map(|&(index, role)| {
            let starts = settings.window_starts(trials[index].len(), role);
            let (labels, tactile) = (&study.labels[index], &trials[index].tactile);
            let per_step = steps.iter().map(|&k| true_samples(labels, tactile, &starts, c, k, kind)).collect();
            TestSamples { index, role, first_t: first_test_time(&starts, c), per_step }
        })
        .collect();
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
    crate::common::write_atomic(&path, &serde_json::to_vec_pretty(&rec)?)?;
    eprintln!("ground-truth slip forest: {} train frames, {:.1} % slip", train.len(), 100.0 * rec.train_slip_fraction);
    Ok(())
}

/// The ground-truth slip record of a fold, relative to the results folder.
fn ground_truth_file(fold: &Fold) -> String {
    match fold.holdout {
        Some(o) => format!("records/ground-truth-fold{o}.json"),
        None => "records/ground-truth.json".to_string(),
    }
}

/// The test trial whose predictions the figures show: the spec's, else the first novel one.
fn trace_trial(spec: &Spec, ds: &Dataset, fold: &Fold) -> anyhow::Result<usize> {
    match &spec.evaluation.trace_trial {
        Some(name) => fold
            .test
            .iter()
            .map(|&(i, _)| i)
            .find(|&i| ds.trials[i].name == *name || format!("{}/{}", ds.trials[i].folder, ds.trials[i].name) == *name)
            .ok_or_else(|| anyhow::anyhow!("evaluation.trace_trial: {name:?} is not a test trial of this study")),
        None => Ok(fold
            .test
            .iter()
            .find(|(_, r)| *r == crate::data::Role::TestNovel)
            .or(fold.test.first())
            .map(|&(i, _)| i)
            .expect("a fold has test trials")),
    }
}

/// Keeps a trial's predictions at the table steps within the scored horizon `h` (windows
/// `stride` frames apart).
fn make_trace(
    name: &str,
    trial: &ScaledTrial,
    s: &eval::Scored,
    (c, h): (usize, usize),
    stride: usize,
    steps: &[usize],
) -> Trace {
    let d = crate::data::TACTILE_DIM;
    let first = s.starts.first().copied().unwrap_or(0);
    Trace {
        trial: name.to_string(),
        truth: trial.tactile.clone(),
        steps: steps
            .iter()
            .filter(|&&k| k <= h)
            .map(|&k| TraceStep {
                step: k,
                first_frame: first + c + k - 1,
                stride,
                values: (0..s.windows)
                    .flat_map(|w| s.predictions[(w * h + k - 1) * d..(w * h + k) * d].iter().copied())
                    .collect(),
            })
            .collect(),
    }
}

/// Trains a model that has parameters on the fold's train windows into its folder of the
/// weight store (or loads the spec's checkpoint instead), holding the training lock of its
/// training key; a finished training there is reused, not repeated ("re-scoring"). Returns
/// the training report for the record and the folder of the weights.
fn train_model(
    study: &Study,
    c: &Cell,
    training_key: &str,
    model: &dyn Model,
    trials: &[ScaledTrial],
) -> anyhow::Result<(Option<Training>, Option<PathBuf>)> {
    if model.varmap().is_none() && model.fitted_vars().is_none() {
        return Ok((None, None));
    }
    if let Some(path) = &c.model.checkpoint {
        crate::models::torch_import::load_state_dict(model, path)?;
        return Ok((Some(Training::Imported { checkpoint: path.clone() }), None));
    }
    let spec = study.spec;
    let (context, horizon) = c.model.window(&spec.preprocess);
    let windows = train_windows(spec, c, |trial| trials[trial].len());
    let objects = |trial: usize| study.ds.trials[trial].meta.object_id;
    let (train, val) = train::split_validation(&windows, &spec.training, &objects, c.id.seed);
    let dir = cell_weights_dir(&study.weights, &c.id.stem(), training_key);
    let settings = train::TrainSettings::resolve(
        &model.info().training,
        &spec.training,
        &c.model.training,
        c.id.seed,
        dir.clone(),
        training_key.to_string(),
    );
    let repr = model.info().representation;
    let make_batch = |refs: &[WindowRef]| build_batch(trials, refs, context, horizon, repr, &study.device);
    if let Some(fitted) = model.fitted_vars() {
        // A closed-form fit takes seconds: it is redone rather than reused, into the same
        // folder of the weight store (the same values for the same training key).
        let report = fit_closed_form(model, fitted, &settings, &train, &val, &make_batch)?;
        return Ok((Some(Training::ClosedForm(report)), Some(dir)));
    }
    let progress = train::Progress::auto(c.id.stem());
    let lock_name = dir.file_name().expect("a weights folder").to_string_lossy().into_owned();
    let lock = lock::lock_path(&study.weights, &lock_name);
    let mut out = None;
    let mut work = || -> anyhow::Result<()> {
        if study.force {
            match train::checkpoint::probe(&dir) {
                Err(e) if crate::common::is_damaged(&e) => {
                    progress.note(&format!("{e:#}: --force: discarding the checkpoint, retraining from scratch"));
                    train::checkpoint::discard(&dir)?;
                }
                other => other?,
            }
        }
        let trained = train::checkpoint::read_state(&dir)?.filter(|s| s.tag == training_key && s.stop_reason.is_some());
        match &trained {
            Some(_) => eprintln!("  re-scoring: trained weights reused ({})", dir.display()),
            None => eprintln!(
                "  training on {} windows ({} validation), at most {} epoch{}, batch {}, lr {}",
                train.len(),
                val.len(),
                settings.epochs,
                if settings.epochs == 1 { "" } else { "s" },
                settings.batch_size,
                settings.learning_rate
            ),
        }
        let report = train::fit(model, &settings, &train, &val, &make_batch, &progress)?;
        let report_path = dir.join(TRAIN_REPORT);
        // The report of the run that trained the weights; a reuse records it (its epochs,
        // losses and throughput), marked as reused.
        let value = match trained.map(|_| std::fs::read(&report_path)) {
            Some(Ok(bytes)) => Training::Trained {
                report: serde_json::from_slice(&bytes)
                    .map_err(|e| crate::common::damaged(&report_path, "training report", e))?,
                weights_reused: true,
            },
            Some(Err(_)) => Training::Trained { report, weights_reused: true },
            None => {
                crate::common::write_atomic(&report_path, &serde_json::to_vec_pretty(&report)?)?;
                Training::Trained { report, weights_reused: false }
            }
        };
        out = Some(value);
        Ok(())
    };
    match lock::try_lock(&lock)? {
        lock::Lock::Mine(_held) => work()?,
        lock::Lock::Held(h) => {
            eprintln!("  its training (key {}) is being done by {h}: waiting for it", &training_key[..16]);
            lock::wait_then(&lock, work)?;
        }
    }
    Ok((out, Some(dir)))
}

/// Fits a model that learns in closed form ([`Model::fit_closed_form`]) on the cell's train
/// windows, choosing on its validation windows, and saves the fitted values as
/// `best.safetensors` in its folder of the weight store (for scoring and the streaming
/// predictor); returns the fit's report.
fn fit_closed_form(
    model: &dyn Model,
    fitted: &candle_nn::VarMap,
    settings: &train::TrainSettings,
    train: &[WindowRef],
    val: &[WindowRef],
    make_batch: &dyn Fn(&[WindowRef]) -> candle_core::Result<crate::models::Batch>,
) -> anyhow::Result<crate::models::ClosedFormFit> {
    eprintln!("  fitting in closed form on {} windows ({} validation)", train.len(), val.len());
    let windows =
        crate::models::FitWindows { train, val, batch_size: settings.batch_size, loss: settings.loss, make_batch };
    let report = model
        .fit_closed_form(&windows)
        .ok_or_else(|| anyhow::anyhow!("{} has fitted variables but no closed-form fit", model.info().name))??;
    let dir = &settings.checkpoint_dir;
    std::fs::create_dir_all(dir).map_err(|e| anyhow::anyhow!("creating {}: {e}", dir.display()))?;
    let meta = std::collections::HashMap::from([("tag".to_string(), settings.tag.clone())]);
    crate::common::tensors::save_tensors(
        &dir.join(train::checkpoint::BEST),
        &train::checkpoint::named_weights(fitted),
        meta,
    )?;
    Ok(report)
}

/// File of the training report in a cell's folder of the weight store.
const TRAIN_REPORT: &str = "report.json";
