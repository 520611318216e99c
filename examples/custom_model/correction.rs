//! A model defined outside tactile-bench: "correction" predicts every horizon frame as the last
//! context frame plus a learned correction from the last tactile change and the planned
//! motion: x̂_{c-1+k} = x_{c-1} + tanh(W·[x_{c-1} − x_{c-2}, p_{c-1+k} − p_{c-1}] + b).
//! One Linear layer, trained by tactile-bench's own trainer.

use candle_core::{Result, Tensor};
use candle_nn::VarMap;
use tactile_bench::plugin::*;

/// The correction model.
pub struct Correction {
    info: ModelInfo,
    correction: Linear,
    varmap: VarMap,
}

impl Correction {
    /// Builds the model for `cfg`, weights drawn from `cfg.seed`.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        cfg.no_options("correction")?;
        anyhow::ensure!(cfg.context >= 2, "correction needs at least 2 context frames");
        let mut p = cfg.param_store();
        let correction = Linear::new(&mut p, "correction", TACTILE_DIM + cfg.pose_dim, TACTILE_DIM)?;
        let info = ModelInfo {
            name: "correction".into(),
            display_name: "Correction".into(),
            representation: Representation::Taxels,
            features: Features { action_conditioned: true, linear: true, ..Features::default() },
            parameters: p.parameter_count(),
            extends_horizon: true,
            training: TrainingDefaults { loss: LossKind::L1, epochs: 10, learning_rate: 1e-3, batch_size: 32 },
            residual: false,
        };
        Ok(Correction { info, correction, varmap: p.into_varmap() })
    }
}

impl Model for Correction {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        let (c, h) = (batch.context, batch.horizon);
        let last = batch.frames.narrow(1, c - 1, 1)?.squeeze(1)?;
        let change = (&last - batch.frames.narrow(1, c - 2, 1)?.squeeze(1)?)?;
        let pose_now = batch.poses.narrow(1, c - 1, 1)?.squeeze(1)?;
        let layer = self.correction.bind(mode)?;
        let steps = (1..=h)
            .map(|k| {
                let motion = (batch.poses.narrow(1, c - 1 + k, 1)?.squeeze(1)? - &pose_now)?;
                let input = Tensor::cat(&[&change, &motion], 1)?;
                last.add(&layer.forward(&input)?.tanh()?)
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::stack(&steps, 1)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }
}
