//! Persistence: predicts the last context frame for every horizon step. No training; the
//! floor every model must beat.

use super::model::{Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
use crate::data::{Batch, Representation};
use crate::nn::Mode;
use candle_core::{Result, Tensor};

/// The persistence baseline.
pub struct Persistence {
    info: ModelInfo,
}

impl Persistence {
    /// Builds the baseline; it works on taxels, and on images of any size alike. It takes no
    /// options (an error names the first one given).
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        cfg.no_options("persistence")?;
        Ok(Persistence {
            info: ModelInfo {
                name: "persistence".into(),
                display_name: "Persistence".into(),
                representation: Representation::Taxels,
                features: Features { linear: true, ..Features::default() },
                parameters: 0,
                extends_horizon: true,
                training: TrainingDefaults { epochs: 0, ..TrainingDefaults::default() },
                residual: false,
            },
        })
    }
}

impl Model for Persistence {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, _mode: Mode) -> Result<Tensor> {
        let last = batch.frames.narrow(1, batch.context - 1, 1)?;
        let mut dims = last.dims().to_vec();
        dims[1] = batch.horizon;
        last.broadcast_as(dims)?.contiguous()
    }
}
