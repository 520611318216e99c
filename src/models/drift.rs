//! Drift: linear extrapolation of the last context frames (darts' `NaiveDrift`, over a
//! window). With k the option `k` (2 ≤ k ≤ c, default c), the slope is the mean change per
//! frame over the last k context frames, s = (x_{c-1} − x_{c-k}) / (k − 1), and horizon step
//! j (1-based) predicts x_{c-1} + j·s, clamped to [0, 1], the range the scaler maps the data
//! it was fitted on. No training; not action-conditioned.

use super::model::{parse_options, Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
use crate::data::{Batch, Representation};
use crate::nn::Mode;
use candle_core::{Result, Tensor};
use serde::Deserialize;

/// Options of `drift`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct DriftOptions {
    /// Context frames the slope is taken over (default: every context frame).
    #[serde(default)]
    k: Option<usize>,
}

/// The drift baseline.
pub struct Drift {
    info: ModelInfo,
    k: usize,
}

impl Drift {
    /// Builds the baseline for `cfg.context`; `k` from `cfg.options`.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        let o: DriftOptions = parse_options(cfg, "drift")?;
        let k = o.k.unwrap_or(cfg.context);
        anyhow::ensure!(
            (2..=cfg.context).contains(&k),
            "options of model drift: k: must be in 2..={} (the context frames), got {k}",
            cfg.context
        );
        let info = ModelInfo {
            name: "drift".into(),
            display_name: "Drift".into(),
            representation: Representation::Taxels,
            features: Features { linear: true, ..Features::default() },
            parameters: 0,
            extends_horizon: true,
            training: TrainingDefaults { epochs: 0, ..TrainingDefaults::default() },
            residual: false,
        };
        Ok(Drift { info, k })
    }
}

impl Model for Drift {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, _mode: Mode) -> Result<Tensor> {
        let (c, h) = (batch.context, batch.horizon);
        if self.k > c {
            candle_core::bail!("drift: k = {} needs at least {} context frames, the batch has {c}", self.k, self.k);
        }
        let last = batch.frames.narrow(1, c - 1, 1)?;
        let first = batch.frames.narrow(1, c - self.k, 1)?;
        let slope = ((&last - &first)? / (self.k - 1) as f64)?;
        let steps: Vec<f32> = (1..=h).map(|j| j as f32).collect();
        let steps = Tensor::from_vec(steps, (1, h, 1), batch.frames.device())?.to_dtype(batch.frames.dtype())?;
        last.broadcast_add(&slope.broadcast_mul(&steps)?)?.clamp(0f32, 1f32)
    }
}
