//! `throughput SPEC`: every model of a spec timed at the spec's own settings — its image
//! size, batch size, windows and device — for a bounded number of training steps (forward,
//! backward, Adam) and evaluation batches on the real training windows, without training a
//! cell. The measurements go to `<results>/throughput.json`, where `run --dry-run` takes them
//! as the basis of an estimate for cells that have no checkpoint or record to go by (a study
//! about to start on a new GPU, say).

use super::plan::{device_label, load_validated_on, registered, Cell};
use super::study::scale;
use crate::common::threads::on_pool;
use crate::data::splits::Fold;
use crate::data::{Batch, Dataset, ScaledTrial};
use crate::models::{Mode, Model, ModelInfo, Registry};
use crate::record::{self, CellId, Machine};
use crate::spec::{ModelSpec, Spec};
use crate::train::{self, adam::Adam, TrainSettings};
use candle_core::Device;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How many steps `throughput` times, and for how long at most.
#[derive(Debug, Clone)]
pub struct ThroughputOptions {
    /// Timed training steps per model (after the warm-up).
    pub steps: usize,
    /// Untimed steps first (memory pools, kernel loading).
    pub warmup: usize,
    /// A model's timing stops after this many seconds even if fewer steps ran (at least one).
    pub max_seconds: f64,
    /// Device instead of the spec's (`cpu`, `cuda:N`).
    pub device: Option<String>,
    /// Results root instead of the spec's `output.dir`.
    pub out: Option<PathBuf>,
}

impl Default for ThroughputOptions {
    fn default() -> Self {
        ThroughputOptions { steps: 200, warmup: 3, max_seconds: 60.0, device: None, out: None }
    }
}

/// One model's measured pace on one device.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Throughput {
    /// The model as built for the spec's first cell of it.
    pub model: ModelInfo,
    /// Where it ran: `cpu`, `cuda:0`, or `cpu (composed ops)` with the composed path forced.
    pub device: String,
    /// Training windows per batch.
    pub batch_size: usize,
    /// Timed training steps (0 for a model without parameters).
    pub steps: usize,
    /// Median seconds per training step, batch assembly included.
    pub step_s_median: f64,
    /// 90th percentile of the seconds per training step.
    pub step_s_p90: f64,
    /// Training windows per second at the median step.
    pub train_windows_per_s: f64,
    /// Windows per second of evaluation forward passes (batch of `evaluation.batch_size`,
    /// predictions copied back to the host; metrics and slip forests not included).
    pub eval_windows_per_s: f64,
    /// The machine (threads: `training.threads`).
    pub machine: Machine,
    /// Commit of the build that measured it.
    pub git_commit: String,
    /// Seconds since the Unix epoch when it was measured.
    pub created_unix: u64,
}

/// The file under a results folder that holds its measurements.
pub const FILE: &str = "throughput.json";

/// Reads `<dir>/throughput.json`: none if there is no such file, an error naming it if it
/// does not parse.
pub fn read(dir: &Path) -> anyhow::Result<Vec<Throughput>> {
    let path = dir.join(FILE);
    match std::fs::read(&path) {
        Ok(bytes) => serde_json::from_slice(&bytes).map_err(|e| {
            anyhow::anyhow!(
                "{}: not a throughput file ({e}); delete it and run `tactile-bench throughput` again",
                path.display()
            )
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(anyhow::anyhow!("reading {}: {e}", path.display())),
    }
}

/// Times every model of the spec at `path` and merges the measurements into the results
/// folder's `throughput.json` (replacing earlier ones of the same model build and device).
/// Returns the table of what was measured.
pub fn measure(path: &Path, registry: &Registry, opts: &ThroughputOptions) -> anyhow::Result<String> {
    let (mut spec, _) = load_validated_on(path, registry, opts.device.as_deref())?;
    if let Some(out) = &opts.out {
        spec.output.dir = out.clone();
    }
    train::set_threads(spec.training.threads);
    let device = spec.device()?;
    let label = device_label(&spec, &device).unwrap_or_else(|| "cpu".into());
    let ds = crate::data::source::load_dataset(&spec.data, &spec.preprocess)?;
    let folds =
        crate::data::splits::resolve(&spec.splits, &ds).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let fold = folds.first().ok_or_else(|| anyhow::anyhow!("{}: the spec resolves to no fold", path.display()))?;
    let (_, trials) = scale(&spec, &ds, fold);
    let bench = Bench { spec: &spec, registry, ds: &ds, fold, trials: &trials, device: &device, label: &label, opts };
    let measured = registered(&spec, registry).map(|m| bench.time(m)).collect::<anyhow::Result<Vec<_>>>()?;
    let dir = spec.results_dir();
    let mut all = read(&dir)?;
    all.retain(|old| !measured.iter().any(|new| new.model == old.model && new.device == old.device));
    all.extend(measured.iter().cloned());
    std::fs::create_dir_all(&dir)?;
    crate::common::write_atomic(&dir.join(FILE), &serde_json::to_vec_pretty(&all)?)?;
    Ok(format!("{}written to {}\n", table(&measured), dir.join(FILE).display()))
}

/// Times model `m` of `spec` as [`measure`] does, on `fold` of `ds` (for the cells of `run
/// --dry-run` that nothing measured yet); nothing is written.
#[allow(clippy::too_many_arguments)]
pub(super) fn time_now(
    spec: &Spec,
    registry: &Registry,
    ds: &Dataset,
    fold: &Fold,
    m: &ModelSpec,
    device: &Device,
    label: &str,
    opts: &ThroughputOptions,
) -> anyhow::Result<Throughput> {
    let (_, trials) = scale(spec, ds, fold);
    Bench { spec, registry, ds, fold, trials: &trials, device, label, opts }.time(m)
}

/// What the timing of every model of a spec shares: the spec's first fold, its scaled
/// trials, and the device.
struct Bench<'a> {
    spec: &'a Spec,
    registry: &'a Registry,
    ds: &'a Dataset,
    fold: &'a Fold,
    trials: &'a [ScaledTrial],
    device: &'a Device,
    /// The device as measurements name it ([`Throughput::device`]).
    label: &'a str,
    opts: &'a ThroughputOptions,
}

impl Bench<'_> {
    /// Times model `m` as built for the spec's first cell of it, on that cell's training
    /// windows (shuffled by its seed, reused in a cycle when the steps need more).
    fn time(&self, m: &ModelSpec) -> anyhow::Result<Throughput> {
        let (spec, trials) = (self.spec, self.trials);
        let seed = spec.seeds.first().copied().unwrap_or(42);
        let c = Cell::new(spec, self.ds, CellId { model: m.cell_name(), seed, fold: self.fold.holdout }, m, self.fold);
        let cfg = c.model_config(spec, trials.first().map_or(6, |t| t.pose_dim), self.device.clone());
        let model = self.registry.build(&m.name, &cfg)?;
        let settings = TrainSettings::resolve(
            &model.info().training,
            &spec.training,
            &m.training,
            seed,
            PathBuf::new(),
            String::new(),
        );
        let mut windows = c.train_windows(spec, |t| trials[t].len());
        anyhow::ensure!(!windows.is_empty(), "{}: no training windows to time", m.name);
        windows.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        let (context, horizon) = m.window(&spec.preprocess);
        let repr = model.info().representation;
        let make_batch = |start: usize, size: usize| {
            let refs: Vec<_> = (0..size).map(|k| windows[(start + k) % windows.len()]).collect();
            crate::data::windows::build_batch(trials, &refs, context, horizon, repr, self.device)
        };
        eprintln!("{}: timing on {} (batch {})", m.name, self.label, settings.batch_size);
        let mut times = match model.varmap().filter(|_| m.checkpoint.is_none()) {
            Some(varmap) => self.time_training(model.as_ref(), varmap, &settings, &make_batch)?,
            None => Vec::new(),
        };
        let eval_windows_per_s = self.time_evaluation(model.as_ref(), &make_batch)?;
        times.sort_by(f64::total_cmp);
        let quantile = |q: f64| times.get(((times.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(0.0);
        let median = quantile(0.5);
        Ok(Throughput {
            model: model.info().clone(),
            device: self.label.to_string(),
            batch_size: settings.batch_size,
            steps: times.len(),
            step_s_median: median,
            step_s_p90: quantile(0.9),
            train_windows_per_s: if median > 0.0 { settings.batch_size as f64 / median } else { 0.0 },
            eval_windows_per_s,
            machine: Machine::current(),
            git_commit: record::git_commit(),
            created_unix: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        })
    }

    /// Seconds of each timed training step (forward, backward, Adam) after the untimed
    /// warm-up ones, until the steps or the seconds allowed run out; `make_batch(start,
    /// size)` builds the batch of the windows from `start` on.
    fn time_training(
        &self,
        model: &dyn Model,
        varmap: &candle_nn::VarMap,
        settings: &TrainSettings,
        make_batch: &dyn Fn(usize, usize) -> candle_core::Result<Batch>,
    ) -> anyhow::Result<Vec<f64>> {
        let opts = self.opts;
        let mut adam = Adam::new(varmap, settings.learning_rate)?;
        let mut times = Vec::new();
        let started = Instant::now();
        for step in 0..opts.warmup + opts.steps {
            let t0 = Instant::now();
            let batch = make_batch(step * settings.batch_size, settings.batch_size)?;
            train::train_step(model, &mut adam, &batch, settings.loss)?;
            if step >= opts.warmup {
                times.push(t0.elapsed().as_secs_f64());
                if started.elapsed().as_secs_f64() > opts.max_seconds {
                    break;
                }
            }
        }
        Ok(times)
    }

    /// Windows per second of evaluation forward passes, predictions copied back to the host
    /// (at most 20 batches of `evaluation.batch_size`, and a quarter of the seconds allowed).
    fn time_evaluation(
        &self,
        model: &dyn Model,
        make_batch: &dyn Fn(usize, usize) -> candle_core::Result<Batch>,
    ) -> anyhow::Result<f64> {
        let eval_batch = self.spec.evaluation.batch_size;
        let (started, mut scored) = (Instant::now(), 0);
        for b in 0..20 {
            let batch = make_batch(b * eval_batch, eval_batch)?;
            on_pool(|| model.forward(&batch, Mode::Eval)?.flatten_all()?.to_vec1::<f32>())?;
            scored += eval_batch;
            if started.elapsed().as_secs_f64() > self.opts.max_seconds / 4.0 {
                break;
            }
        }
        Ok(scored as f64 / started.elapsed().as_secs_f64())
    }
}

/// The measurements as a terminal table.
fn table(rows: &[Throughput]) -> String {
    let mut t = comfy_table::Table::new();
    t.load_style(comfy_table::presets::UTF8_FULL).set_header(vec![
        "model",
        "device",
        "batch",
        "steps",
        "step (median)",
        "step (p90)",
        "train windows/s",
        "eval windows/s",
    ]);
    for r in rows {
        let ms = |s: f64| if r.steps == 0 { "—".into() } else { format!("{:.1} ms", s * 1e3) };
        t.add_row(vec![
            r.model.display_name.clone(),
            r.device.clone(),
            r.batch_size.to_string(),
            r.steps.to_string(),
            ms(r.step_s_median),
            ms(r.step_s_p90),
            if r.steps == 0 { "—".into() } else { format!("{:.1}", r.train_windows_per_s) },
            format!("{:.1}", r.eval_windows_per_s),
        ]);
    }
    format!("{t}\n")
}
