//! MLP (STUDY §4): the c context frames flattened time-major → Linear(c·48 → h·48) → tanh,
//! all h frames at once. Not action-conditioned.

use super::model::{Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
use crate::data::TACTILE_DIM;
use crate::data::{Batch, Representation};
use crate::nn::{HorizonHead, Mode};
use crate::spec::LossKind;
use candle_core::{Result, Tensor};
use candle_nn::VarMap;

/// The MLP baseline.
pub struct Mlp {
    info: ModelInfo,
    head: HorizonHead,
    varmap: VarMap,
}

impl Mlp {
    /// Builds the model for `cfg.context` and `cfg.horizon`, weights drawn from `cfg.seed`.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        cfg.no_options("mlp")?;
        let mut p = cfg.param_store();
        let head = HorizonHead::new(&mut p, cfg.context * TACTILE_DIM, cfg.horizon, TACTILE_DIM)?;
        let info = ModelInfo {
            name: "mlp".into(),
            display_name: "MLP".into(),
            representation: Representation::Taxels,
            features: Features { linear: true, ..Features::default() },
            parameters: p.parameter_count(),
            extends_horizon: false,
            training: TrainingDefaults { loss: LossKind::L1, epochs: 50, learning_rate: 1e-3, batch_size: 32 },
            residual: false,
        };
        Ok(Mlp { info, head, varmap: p.into_varmap() })
    }
}

impl Model for Mlp {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        let context = batch.context_frames()?.flatten_from(1)?;
        self.head.forward(&context, mode)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }
}
