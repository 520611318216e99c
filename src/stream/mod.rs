//! Real-time prediction for a control loop: a trained model, its scaler and its slip forests,
//! loaded from a results folder, fed one raw sensor frame and pose at a time.
//!
//! ```no_run
//! # fn main() -> anyhow::Result<()> {
//! use tactile_bench::stream::{StreamOptions, StreamPredictor};
//! let registry = tactile_bench::models::Registry::builtin();
//! let mut p = StreamPredictor::load("results/quick".as_ref(), Some("actp"), &registry, &StreamOptions::default())?;
//! # let (raw_frame, raw_pose, planned) = (vec![0f32; 48], [0f64; 7], vec![[0f64; 7]; 10]);
//! // Every control step: the sensor's 48 values, the end-effector pose, the next h planned poses.
//! if let Some(pred) = p.push(&raw_frame, &raw_pose, &planned)? {
//!     let slip_soon = pred.slip_alarm.iter().any(|&a| a);
//!     # let _ = slip_soon;
//! }
//! # Ok(()) }
//! ```
//!
//! What a step does: [`StreamPreprocessor`] turns the raw frame into the preprocessed, scaled
//! frame of the batch pipeline (causally; with the study's centred smoothing that frame is
//! emitted 2 raw frames late, see [`preprocess`]); the [`Engine`] predicts the h frames that
//! follow it, equal to the batch evaluation of the window that ends there ([`engine`]: the
//! model's fast path when it has one, else [`Model::forward`] at batch 1); each predicted frame
//! k gets the slip probability of the cell's forest on (frame k, frame k − frame k−1), frame 0
//! being the newest real frame, as the forests were trained ([`crate::slip`]). Step k uses the
//! forest fitted for horizon k when the run fitted one (`slip.horizons`), else the one of the
//! nearest fitted horizon. The alarm is probability > 0.5.

pub mod engine;
pub mod preprocess;
pub mod replay;

pub use engine::{Engine, Staggered, Windowed};
pub use preprocess::StreamPreprocessor;

use crate::data::scaler::Scaler;
use crate::data::TACTILE_DIM;
use crate::models::{Model, ModelConfig, Registry};
use crate::record::{Manifest, ResultRecord};
use crate::slip::features::push_features;
use crate::slip::{SlipFeatures, SlipForest};
use crate::spec::PreprocessSpec;
use anyhow::Context;
use candle_core::Device;
use std::path::Path;
use std::sync::Arc;

/// Which inference path serves the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EnginePath {
    /// The model's fast path when it has one ([`Model::fast_recurrent`]), else candle.
    #[default]
    Auto,
    /// Always [`Model::forward`] at batch 1 (for comparisons).
    Candle,
}

/// How a predictor is built.
#[derive(Debug, Clone, Default)]
pub struct StreamOptions {
    /// The inference path.
    pub engine: EnginePath,
}

/// The prediction of one control step. Frames are indexed as in the preprocessed trial:
/// `frame` is the newest real frame t; step k (1-based) predicts frame t + k.
#[derive(Debug)]
pub struct Prediction<'a> {
    /// Index of the newest real (preprocessed) frame.
    pub frame: usize,
    /// The h predicted frames, normalised (`[h, 48]`, axis-major x1..x16, y1..y16, z1..z16).
    pub normalised: &'a [f32],
    /// The same in sensor units as the sensor reports them (`[h, 48]`, the file's order
    /// x1, y1, z1, x2, ...; the stream's offset removed again).
    pub raw: &'a [f32],
    /// Slip probability per step ahead (empty without slip forests).
    pub slip_probability: &'a [f64],
    /// Slip alarm per step ahead (probability > 0.5).
    pub slip_alarm: &'a [bool],
}

/// A cell's forests: which forest serves each step ahead.
struct Forests {
    kind: SlipFeatures,
    forests: Vec<(usize, SlipForest)>,
    /// Per forest, the steps ahead (0-based) it serves.
    steps: Vec<Vec<usize>>,
}

/// A trained model served one frame at a time (see the module docs).
pub struct StreamPredictor {
    model: Arc<dyn Model>,
    pre: StreamPreprocessor,
    engine: Box<dyn Engine>,
    forests: Option<Forests>,
    frame: Vec<f32>,
    pose: Vec<f32>,
    planned: Vec<f32>,
    normalised: Vec<f32>,
    unscaled: Vec<f32>,
    raw: Vec<f32>,
    features: Vec<f64>,
    rows: Vec<f64>,
    probability: Vec<f64>,
    alarm: Vec<bool>,
}

impl std::fmt::Debug for StreamPredictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamPredictor")
            .field("model", &self.model.info().name)
            .field("engine", &self.engine.name())
            .field("context", &self.engine.context())
            .field("horizon", &self.engine.horizon())
            .field("slip", &self.forests.is_some())
            .finish()
    }
}

impl StreamPredictor {
    /// A predictor from its parts: a model (with its weights), the run's preprocessing, its
    /// scaler, and its slip forests by horizon (may be empty).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: Box<dyn Model>,
        preprocess: &PreprocessSpec,
        scaler: Scaler,
        forests: Vec<(usize, SlipForest)>,
        kind: SlipFeatures,
        context: usize,
        horizon: usize,
        opts: &StreamOptions,
    ) -> anyhow::Result<Self> {
        let model: Arc<dyn Model> = Arc::from(model);
        let pre = StreamPreprocessor::new(preprocess, scaler)?;
        let p = pre.pose_len();
        let fast = match opts.engine {
            EnginePath::Auto => model.fast_recurrent().transpose()?,
            EnginePath::Candle => None,
        };
        let engine: Box<dyn Engine> = match fast {
            Some(cell) => {
                anyhow::ensure!(
                    cell.pose_len() == p,
                    "model takes poses of {} values, the preprocessing gives {p}",
                    cell.pose_len()
                );
                Box::new(Staggered::new(cell, context, horizon)?)
            }
            None => Box::new(Windowed::new(model.clone(), context, horizon, p)?),
        };
        let forests = if forests.is_empty() {
            None
        } else {
            for (k, f) in &forests {
                anyhow::ensure!(
                    f.n_features() == kind.dim(),
                    "slip forest of horizon {k} takes {} features, not {}",
                    f.n_features(),
                    kind.dim()
                );
            }
            let mut steps = vec![Vec::new(); forests.len()];
            for step in 1..=horizon {
                let nearest =
                    forests.iter().enumerate().min_by_key(|(_, (k, _))| (k.abs_diff(step), *k)).expect("a forest");
                steps[nearest.0].push(step - 1);
            }
            Some(Forests { kind, forests, steps })
        };
        let slip = if forests.is_some() { horizon } else { 0 };
        Ok(StreamPredictor {
            model,
            pre,
            engine,
            forests,
            frame: vec![0.0; TACTILE_DIM],
            pose: vec![0.0; p],
            planned: vec![0.0; horizon * p],
            normalised: vec![0.0; horizon * TACTILE_DIM],
            unscaled: vec![0.0; horizon * TACTILE_DIM],
            raw: vec![0.0; horizon * TACTILE_DIM],
            features: Vec::with_capacity(horizon * kind.dim()),
            rows: Vec::with_capacity(horizon * kind.dim()),
            probability: vec![0.0; slip],
            alarm: vec![false; slip],
        })
    }

    /// Loads cell `model` (a registered model name; may be left out when the folder holds
    /// one cell) of the results folder `dir` written by `run`: the model rebuilt through
    /// `registry` from the record and the spec, its weights from
    /// the weight store's `best.safetensors` the record names (or the spec's `checkpoint`), its scaler from the
    /// record, its forests from `forests/` (their saved trees: milliseconds), the preprocessing from the
    /// manifest's spec.
    pub fn load(dir: &Path, model: Option<&str>, registry: &Registry, opts: &StreamOptions) -> anyhow::Result<Self> {
        let manifest = crate::recovery::read_manifest(dir)?;
        let manifest_path = dir.join(Manifest::FILE);
        let spec = &manifest.spec;
        let candidates: Vec<&String> = manifest
            .records
            .iter()
            .filter(|r| {
                model.is_none_or(|m| {
                    Path::new(r)
                        .file_stem()
                        .and_then(|s| s.to_str())
                        .is_some_and(|s| s.starts_with(&format!("{m}-seed")))
                })
            })
            .collect();
        let record_file = match (candidates.as_slice(), model) {
            ([one], _) => *one,
            ([], Some(m)) => anyhow::bail!(
                "{}: no cell of model {m:?}; the models are {}",
                manifest_path.display(),
                manifest.models.join(", ")
            ),
            ([], None) => anyhow::bail!("{}: the run has no cells", manifest_path.display()),
            (many, _) => anyhow::bail!(
                "{}: {} cells to choose from ({}); name one with --model",
                manifest_path.display(),
                many.len(),
                many.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
            ),
        };
        let index = manifest.records.iter().position(|r| r == record_file).unwrap_or(0);
        let recover = |e| crate::recovery::cell_recovery(e, dir, &manifest, index);
        let record = ResultRecord::read(&dir.join(record_file)).map_err(recover)?;
        let name = &record.cell.model;
        let model_spec = spec
            .models
            .iter()
            .find(|m| &m.cell_name() == name)
            .with_context(|| format!("{}: the spec has no model {name:?}", manifest_path.display()))?;
        let cfg = ModelConfig {
            context: record.context,
            horizon: record.horizon,
            pose_dim: crate::data::preprocess::pose_dim(spec.preprocess.angles),
            seed: record.cell.seed,
            device: Device::Cpu,
            options: model_spec.options.clone(),
        };
        let built = registry.build(&model_spec.name, &cfg)?;
        let stem = record.cell.stem();
        // Trained weights, or the values of a closed-form fit, saved alike.
        if let Some(varmap) = built.varmap().or(built.fitted_vars()) {
            match &model_spec.checkpoint {
                Some(path) => {
                    crate::models::torch_import::load_state_dict(built.as_ref(), path)?;
                }
                None => {
                    // The weight store's folder the record names, else (a record written
                    // before the store) the results folder's own checkpoints.
                    let weights = record
                        .provenance
                        .weights
                        .as_ref()
                        .map_or_else(|| dir.join("checkpoints").join(&stem), |w| dir.join(w));
                    let path = weights.join(crate::train::checkpoint::BEST);
                    anyhow::ensure!(
                        path.is_file(),
                        "{}: missing: the trained weights of cell {stem} (the weight store is not committed; re-run `run` on the spec to train them)",
                        path.display()
                    );
                    crate::train::checkpoint::load_weights(varmap, &path, &Device::Cpu).map_err(recover)?;
                }
            }
        }
        let scaler = record.scaler.clone();
        let mut forests = Vec::new();
        let mut kind = spec.slip.features;
        for slip in &record.slip {
            let path = crate::slip::store::forest_path(dir, &stem, slip.horizon);
            anyhow::ensure!(
                path.is_file(),
                "{}: missing: the slip forest of cell {stem} at horizon {} (runs before forests were saved lack it; re-run `run --force`)",
                path.display(),
                slip.horizon
            );
            let (forest, k) = crate::slip::store::load_forest(&path).map_err(recover)?;
            kind = k;
            forests.push((slip.horizon, forest));
        }
        Self::new(built, &spec.preprocess, scaler, forests, kind, record.context, record.horizon, opts)
    }

    /// The served model.
    pub fn model(&self) -> &dyn Model {
        self.model.as_ref()
    }

    /// The inference path in use: `fast` or `candle`.
    pub fn engine_name(&self) -> &'static str {
        self.engine.name()
    }

    /// Context frames c.
    pub fn context(&self) -> usize {
        self.engine.context()
    }

    /// Predicted frames h.
    pub fn horizon(&self) -> usize {
        self.engine.horizon()
    }

    /// Raw frames by which a preprocessed frame trails the newest raw frame (see
    /// [`preprocess`]).
    pub fn delay(&self) -> usize {
        self.pre.delay()
    }

    /// Whether slip forests are loaded.
    pub fn has_slip(&self) -> bool {
        self.forests.is_some()
    }

    /// One control step from the raw sensor frame (48 values in the file's order), the raw
    /// end-effector pose (position, quaternion x, y, z, w) and the planned raw poses of the
    /// next raw frames (at least h − [`Self::delay`] are read). `None` until the context is
    /// full.
    pub fn push(
        &mut self,
        raw_frame: &[f32],
        raw_pose: &[f64; 7],
        planned: &[[f64; 7]],
    ) -> anyhow::Result<Option<Prediction<'_>>> {
        if !self.pre.push(raw_frame, raw_pose, &mut self.frame, &mut self.pose)? {
            return Ok(None);
        }
        let index = self.pre.next_index() - 1;
        let h = self.horizon();
        self.pre.planned(planned, h, &mut self.planned)?;
        if !self.engine.push(&self.frame, &self.pose, &self.planned, &mut self.normalised)? {
            return Ok(None);
        }
        self.finish(index).map(Some)
    }

    /// One control step from an already preprocessed, scaled frame, its pose and the h
    /// planned poses (`[h, P]`, scaled), bypassing [`StreamPreprocessor`]; `index` is the
    /// frame's index, reported back in the prediction.
    pub fn push_preprocessed(
        &mut self,
        index: usize,
        frame: &[f32],
        pose: &[f32],
        planned: &[f32],
    ) -> anyhow::Result<Option<Prediction<'_>>> {
        self.frame.copy_from_slice(frame);
        if !self.engine.push(frame, pose, planned, &mut self.normalised)? {
            return Ok(None);
        }
        self.finish(index).map(Some)
    }

    /// Raw units and slip of the predicted frames in `normalised`.
    fn finish(&mut self, index: usize) -> anyhow::Result<Prediction<'_>> {
        let shift = self.pre.shift();
        self.pre.scaler().unscale_tactile_into(&self.normalised, &mut self.unscaled);
        for (u, r) in self.unscaled.chunks_exact(TACTILE_DIM).zip(self.raw.chunks_exact_mut(TACTILE_DIM)) {
            for axis in 0..3 {
                for k in 0..TACTILE_DIM / 3 {
                    let c = k * 3 + axis;
                    r[c] = (u[axis * (TACTILE_DIM / 3) + k] as f64 - shift[c]) as f32;
                }
            }
        }
        if let Some(f) = &self.forests {
            self.features.clear();
            for k in 0..self.normalised.len() / TACTILE_DIM {
                let frame = &self.normalised[k * TACTILE_DIM..(k + 1) * TACTILE_DIM];
                let previous =
                    if k == 0 { &self.frame[..] } else { &self.normalised[(k - 1) * TACTILE_DIM..k * TACTILE_DIM] };
                push_features(frame, Some(previous), f.kind, &mut self.features);
            }
            let dim = f.kind.dim();
            for ((_, forest), steps) in f.forests.iter().zip(&f.steps) {
                if steps.is_empty() {
                    continue;
                }
                self.rows.clear();
                for &s in steps {
                    self.rows.extend_from_slice(&self.features[s * dim..(s + 1) * dim]);
                }
                let mut probs = [0f64; 64];
                for (chunk_steps, chunk_rows) in steps.chunks(64).zip(self.rows.chunks(64 * dim)) {
                    let out = &mut probs[..chunk_steps.len()];
                    forest.proba_rows(chunk_rows, out);
                    for (&s, &p) in chunk_steps.iter().zip(out.iter()) {
                        self.probability[s] = p;
                        self.alarm[s] = p > 0.5;
                    }
                }
            }
        }
        Ok(Prediction {
            frame: index,
            normalised: &self.normalised,
            raw: &self.raw,
            slip_probability: &self.probability,
            slip_alarm: &self.alarm,
        })
    }

    /// Forgets the stream: the next frame starts a new trial.
    pub fn reset(&mut self) {
        self.pre.reset();
        self.engine.reset();
    }
}
