//! The plan of a study: its spec file read and validated, what it is planned on (the device,
//! the dataset and its folds), and its cells in run order with their keys.

use super::keys;
use super::options::RunOptions;
use crate::data::splits::{self, Fold};
use crate::data::windows::window_starts;
use crate::data::{Dataset, WindowRef};
use crate::models::{ModelConfig, Registry};
use crate::ops::path::composed_on_cpu;
use crate::record::{CellId, ResultRecord};
use crate::spec::{self, ModelSpec, Spec};
use candle_core::Device;
use std::path::{Path, PathBuf};
use std::time::Instant;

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

/// The models of the spec that the registry has, in the spec's order (the others are
/// planned ones, named in the manifest).
pub(super) fn registered<'a>(spec: &'a Spec, registry: &'a Registry) -> impl Iterator<Item = &'a ModelSpec> + 'a {
    spec.models.iter().filter(|m| registry.contains(&m.name))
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
        for m in registered(spec, registry) {
            for &seed in &spec.seeds {
                ids.push(CellId { model: m.cell_name(), seed, fold });
            }
        }
    }
    ids
}

/// One cell of a study: a model of the spec with one seed on one fold, and its keys
/// ([`super::keys`]).
pub(super) struct Cell<'a> {
    /// Its name (model, seed, fold).
    pub(super) id: CellId,
    /// The model as the spec gives it.
    pub(super) model: &'a ModelSpec,
    /// Its fold's trials.
    pub(super) fold: &'a Fold,
    /// The scoring key, that its record carries.
    pub(super) key: String,
    /// The training key, that names its folder in the weight store.
    pub(super) training_key: String,
}

impl<'a> Cell<'a> {
    /// The cell `id` of `model` on `fold`, with its keys on the dataset `ds`.
    pub(super) fn new(spec: &Spec, ds: &Dataset, id: CellId, model: &'a ModelSpec, fold: &'a Fold) -> Self {
        let key = keys::cell_key(spec, ds, model, &id);
        let training_key = keys::training_key(spec, ds, model, &id);
        Cell { id, model, fold, key, training_key }
    }

    /// How the cell's model is built: its window, the data's pose size, its seed and options.
    pub(super) fn model_config(&self, spec: &Spec, pose_dim: usize, device: Device) -> ModelConfig {
        let (context, horizon) = self.model.window(&spec.preprocess);
        ModelConfig {
            context,
            horizon,
            pose_dim,
            seed: self.id.seed,
            device,
            options: self.model.options.clone(),
            conventions: self.model.conventions,
        }
    }

    /// The cell's training windows (validation ones included) on its fold's train trials,
    /// whose lengths in frames `len` gives.
    pub(super) fn train_windows(&self, spec: &Spec, len: impl Fn(usize) -> usize) -> Vec<WindowRef> {
        let (context, horizon) = self.model.window(&spec.preprocess);
        let stride = self.model.training.stride.unwrap_or(spec.preprocess.stride);
        self.fold
            .train
            .iter()
            .flat_map(|&trial| {
                window_starts(len(trial), context, horizon, stride, spec.preprocess.window_starts)
                    .into_iter()
                    .map(move |start| WindowRef { trial, start })
            })
            .collect()
    }
}

/// What a study is planned on, loaded before its cells are: the device (opened first, so
/// that a missing GPU is reported before anything is loaded or trained), the dataset and
/// its folds.
pub(super) struct Inputs {
    device: Device,
    device_label: Option<String>,
    ds: Dataset,
    folds: Vec<Fold>,
}

impl Inputs {
    /// Opens the spec's device and loads its dataset and folds (`verbose`: every per-trial
    /// loading note); errors name the spec file `path`.
    pub(super) fn load(spec: &Spec, path: &Path, verbose: bool) -> anyhow::Result<Self> {
        let device = spec.device()?;
        let device_label = device_label(spec, &device);
        if let Some(label) = &device_label {
            eprintln!("device: {label}");
        }
        let t0 = Instant::now();
        let ds = crate::data::source::load_dataset(&spec.data, &spec.preprocess)?;
        eprintln!("data: {} trials from {} ({:.1} s)", ds.trials.len(), ds.source, t0.elapsed().as_secs_f64());
        for line in ds.load_messages(verbose) {
            eprintln!("data: {line}");
        }
        let folds = splits::resolve(&spec.splits, &ds).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(Inputs { device, device_label, ds, folds })
    }
}

/// A study's plan: its spec and how it is run, what it is planned on, and its cells.
pub(super) struct Plan<'a> {
    /// The spec (its `output.dir` and `device:` as the run overrides them).
    pub(super) spec: &'a Spec,
    /// The spec file, for messages.
    pub(super) spec_path: &'a Path,
    /// The models.
    pub(super) registry: &'a Registry,
    /// How the run behaves.
    pub(super) opts: &'a RunOptions,
    /// The dataset.
    pub(super) ds: &'a Dataset,
    /// Its folds, in the spec's order.
    pub(super) folds: &'a [Fold],
    /// Where models train and predict (`device:`).
    pub(super) device: &'a Device,
    /// Where the cells compute, for records, when not on the CPU kernels ([`device_label`]).
    pub(super) device_label: Option<&'a str>,
    /// The results folder.
    pub(super) dir: PathBuf,
    /// The weight store ([`Spec::weights_dir`]).
    pub(super) weights: PathBuf,
    /// Every cell of the study in run order ([`cell_ids`]), the selected ones and the others.
    pub(super) cells: Vec<Cell<'a>>,
}

impl<'a> Plan<'a> {
    /// The plan of `spec` (read from `spec_path`) on `inputs`, run as `opts` says; fails when
    /// `--cell` names no cell of it.
    pub(super) fn new(
        spec: &'a Spec,
        spec_path: &'a Path,
        registry: &'a Registry,
        opts: &'a RunOptions,
        inputs: &'a Inputs,
    ) -> anyhow::Result<Self> {
        let cells: Vec<Cell> = cell_ids(spec, registry)
            .into_iter()
            .map(|id| {
                let model = registered(spec, registry)
                    .find(|m| m.cell_name() == id.model)
                    .expect("a registered model of the spec");
                let fold = inputs.folds.iter().find(|f| f.holdout == id.fold).expect("a resolved fold");
                Cell::new(spec, &inputs.ds, id, model, fold)
            })
            .collect();
        opts.select.check(cells.len())?;
        Ok(Plan {
            spec,
            spec_path,
            registry,
            opts,
            ds: &inputs.ds,
            folds: &inputs.folds,
            device: &inputs.device,
            device_label: inputs.device_label.as_deref(),
            dir: spec.results_dir(),
            weights: spec.weights_dir(),
            cells,
        })
    }

    /// The record file of cell `c`, relative to the results folder.
    pub(super) fn record_file(c: &Cell) -> String {
        format!("records/{}.json", c.id.stem())
    }

    /// The record file of cell `c`.
    pub(super) fn record_path(&self, c: &Cell) -> PathBuf {
        self.dir.join(Self::record_file(c))
    }

    /// Whether the results folder holds a record of cell `c` under its key.
    pub(super) fn has_record(&self, c: &Cell) -> bool {
        ResultRecord::read(&self.record_path(c)).is_ok_and(|r| r.provenance.cell_key == c.key)
    }

    /// Whether cell `c` is cached: it has its record and `--force` does not recompute it.
    pub(super) fn cached(&self, c: &Cell) -> bool {
        !self.opts.force && self.has_record(c)
    }
}

/// Where a run computes, for records, when not on the CPU kernels: the spec's device
/// (`cuda:0`), or `cpu (composed ops)` with the composed path forced on the CPU.
pub(super) fn device_label(spec: &Spec, device: &Device) -> Option<String> {
    if !device.is_cpu() {
        spec.device.clone()
    } else {
        composed_on_cpu().then(|| "cpu (composed ops)".to_string())
    }
}

/// The horizon a cell is scored at: recurrent models may be rolled out past their trained
/// horizon (on longer windows) when `evaluation.horizon` says so.
pub(super) fn evaluated_horizon(spec: &Spec, horizon: usize, extends_horizon: bool) -> usize {
    match spec.evaluation.horizon {
        Some(n) if extends_horizon => n.max(horizon),
        _ => horizon,
    }
}
