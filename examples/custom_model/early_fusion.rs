//! An image model defined outside tactile-bench, with the plugin prelude alone: an
//! action-conditioned ConvLSTM encoder–decoder on 32×32 tactile images whose planned motion
//! enters early, at the first ConvLSTM, instead of after the recurrence as in PMN-AC.
//!
//! Per step, on the input image x (3 × 32 × 32) and the 2·P values [state, action] tiled
//! as constant planes:
//!
//! - encoder: conv 3 → 32 (3×3) ReLU, max-pool 2 → e1 (16×16); conv 32 → 64 ReLU, max-pool 2
//!   → e2 (8×8);
//! - recurrence: ConvLSTM1 (2·P + 64) → 32 on concat(tile, e2); ConvLSTM2 32 → 32 on h1;
//! - decoder: conv 32 → 32 ReLU, nearest ×2; conv on concat(e1, ·) 64 → 32 ReLU, nearest ×2;
//!   conv 32 → 3, tanh = the change M; the prediction is x + M.
//!
//! The layers are PMN-AC's with the tile moved from ConvLSTM2 to ConvLSTM1, so a step makes
//! the same multiply-adds as PMN-AC's: `cargo bench --bench plugin` compares their training
//! steps.

use candle_core::{Result, Tensor};
use candle_nn::VarMap;
use tactile_bench::plugin::*;

/// Side of the tactile images.
const IMAGE_SIZE: usize = 32;
/// Every kernel is 3×3.
const KERNEL: usize = 3;

/// The early-fusion encoder–decoder. Parameter names follow PyTorch's module attributes:
/// `enc1.*`, `enc2.*`, `convlstm1.conv.*`, `convlstm2.conv.*`, `dec1.*`, `dec2.*`, `out.*`.
pub struct EarlyFusion {
    info: ModelInfo,
    enc1: Conv2d,
    enc2: Conv2d,
    convlstm1: ConvLstmCell,
    convlstm2: ConvLstmCell,
    dec1: Conv2d,
    dec2: Conv2d,
    out: Conv2d,
    varmap: VarMap,
}

impl EarlyFusion {
    /// Builds the model for `cfg.pose_dim` (a tile of 2·P planes), weights drawn from
    /// `cfg.seed` in the order of the fields.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        cfg.no_options("early_fusion")?;
        let tile = 2 * cfg.pose_dim;
        let mut p = cfg.param_store();
        let enc1 = Conv2d::new(&mut p, "enc1", CHANNELS, 32, KERNEL)?;
        let enc2 = Conv2d::new(&mut p, "enc2", 32, 64, KERNEL)?;
        let convlstm1 = ConvLstmCell::new(&mut p, "convlstm1", tile + 64, 32, KERNEL)?;
        let convlstm2 = ConvLstmCell::new(&mut p, "convlstm2", 32, 32, KERNEL)?;
        let dec1 = Conv2d::new(&mut p, "dec1", 32, 32, KERNEL)?;
        let dec2 = Conv2d::new(&mut p, "dec2", 64, 32, KERNEL)?;
        let out = Conv2d::new(&mut p, "out", 32, CHANNELS, KERNEL)?;
        let info = ModelInfo {
            name: "early_fusion".into(),
            display_name: "EarlyFusion".into(),
            representation: Representation::Image { size: IMAGE_SIZE },
            features: Features {
                action_conditioned: true,
                optical_flow: true,
                image: true,
                encoder_decoder: true,
                ..Features::default()
            },
            parameters: p.parameter_count(),
            extends_horizon: true,
            training: TrainingDefaults { loss: LossKind::L1, epochs: 25, learning_rate: 1e-3, batch_size: 32 },
            residual: false,
        };
        let varmap = p.into_varmap();
        Ok(EarlyFusion { info, enc1, enc2, convlstm1, convlstm2, dec1, dec2, out, varmap })
    }
}

/// The layers bound for one forward pass: one step of the shared rollout.
struct Step {
    enc1: BoundConv2d,
    enc2: BoundConv2d,
    convlstm1: BoundConvLstmCell,
    convlstm2: BoundConvLstmCell,
    dec1: BoundConv2d,
    dec2: BoundConv2d,
    out: BoundConv2d,
}

impl RecurrentCell for Step {
    type State = (ConvLstmState, ConvLstmState);

    fn zero_state(&self, _batch: usize) -> Result<Self::State> {
        Ok((ConvLstmState::zero(), ConvLstmState::zero()))
    }

    fn step(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: Self::State) -> Result<(Tensor, Self::State)> {
        let e1 = max_pool2(&self.enc1.forward_relu(&[Channels::All(x)])?)?;
        let e2 = max_pool2(&self.enc2.forward_relu(&[Channels::All(&e1)])?)?;
        let tile = Tensor::cat(&[state_pose, action], 1)?;
        let s1 = self.convlstm1.step(&[Channels::Constant(&tile), Channels::All(&e2)], &s.0)?;
        let s2 = self.convlstm2.step(&[Channels::Hidden(&s1)], &s.1)?;
        let d1 = upsample_nearest2(&self.dec1.forward_relu(&[Channels::Hidden(&s2)])?)?;
        let d2 = upsample_nearest2(&self.dec2.forward_relu(&[Channels::All(&e1), Channels::All(&d1)])?)?;
        let change = self.out.forward(&[Channels::All(&d2)])?.tanh()?;
        Ok(((x + change)?, (s1, s2)))
    }
}

impl Model for EarlyFusion {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        let step = Step {
            enc1: self.enc1.bind(mode)?,
            enc2: self.enc2.bind(mode)?,
            convlstm1: self.convlstm1.bind(mode)?,
            convlstm2: self.convlstm2.bind(mode)?,
            dec1: self.dec1.bind(mode)?,
            dec2: self.dec2.bind(mode)?,
            out: self.out.bind(mode)?,
        };
        rollout(&step, batch)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }
}
