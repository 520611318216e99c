//! MLP-AC (STUDY §4): concat(all c+h poses flattened, the c context frames flattened
//! time-major) → Linear((c+h)·P + c·48 → h·48) → tanh, all h frames at once.

use super::model::{Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
use crate::data::TACTILE_DIM;
use crate::data::{Batch, Representation};
use crate::nn::{HorizonHead, Mode};
use crate::spec::LossKind;
use candle_core::{Result, Tensor};
use candle_nn::VarMap;

/// The action-conditioned MLP baseline.
pub struct MlpAc {
    info: ModelInfo,
    head: HorizonHead,
    poses: usize,
    varmap: VarMap,
}

impl MlpAc {
    /// Builds the model for `cfg.context`, `cfg.horizon` and `cfg.pose_dim`, weights drawn
    /// from `cfg.seed`.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        cfg.no_options("mlp_ac")?;
        let poses = cfg.context + cfg.horizon;
        let mut p = cfg.param_store();
        let in_dim = poses * cfg.pose_dim + cfg.context * TACTILE_DIM;
        let head = HorizonHead::new(&mut p, in_dim, cfg.horizon, TACTILE_DIM)?;
        let info = ModelInfo {
            name: "mlp_ac".into(),
            display_name: "MLP-AC".into(),
            representation: Representation::Taxels,
            features: Features { action_conditioned: true, linear: true, ..Features::default() },
            parameters: p.parameter_count(),
            extends_horizon: false,
            training: TrainingDefaults { loss: LossKind::L1, epochs: 50, learning_rate: 1e-3, batch_size: 32 },
            residual: false,
        };
        Ok(MlpAc { info, head, poses, varmap: p.into_varmap() })
    }
}

impl Model for MlpAc {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        let poses = batch.poses.narrow(1, 0, self.poses)?.flatten_from(1)?;
        let context = batch.context_frames()?.flatten_from(1)?;
        self.head.forward(&Tensor::cat(&[poses, context], 1)?, mode)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }
}
