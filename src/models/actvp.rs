//! ACTVP (STUDY §4), the study's action-conditioned tactile-video predictor, as in its
//! PyTorch code, on 32×32 tactile images: ConvLSTM1 3 → 12 (3×3) on the input image; the
//! 2·P values [state, action] tiled as constant planes; ConvLSTM2 (2·P + 12) → 24 (3×3) on
//! concat(tile, h1); concat(h2, input image) → conv 5×5 (24 + 3) → 24 → conv 5×5 24 → 3, no
//! activations. Driven by the shared [`rollout`](crate::nn::rollout::rollout).

use super::model::{Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
use crate::data::image::CHANNELS;
use crate::data::{Batch, Representation};
use crate::nn::{
    rollout, BoundConv2d, BoundConvLstmCell, Channels, Conv2d, ConvLstmCell, ConvLstmState, Mode, RecurrentCell,
};
use crate::spec::LossKind;
use candle_core::{Result, Tensor};
use candle_nn::VarMap;

/// Side of ACTVP's tactile images.
pub const IMAGE_SIZE: usize = 32;
/// Hidden channels of ConvLSTM1.
const HIDDEN1: usize = 12;
/// Hidden channels of ConvLSTM2 and of the first output convolution.
const HIDDEN2: usize = 24;
/// Kernel size of the ConvLSTMs.
const LSTM_KERNEL: usize = 3;
/// Kernel size of the output convolutions.
const OUT_KERNEL: usize = 5;

/// The ACTVP model. Parameter names follow the PyTorch module: `convlstm1.conv.*`,
/// `convlstm2.conv.*`, `conv1.*`, `conv2.*`.
pub struct Actvp {
    info: ModelInfo,
    convlstm1: ConvLstmCell,
    convlstm2: ConvLstmCell,
    conv1: Conv2d,
    conv2: Conv2d,
    varmap: VarMap,
}

impl Actvp {
    /// Builds the model for `cfg.pose_dim` (tile of 2·P planes), weights drawn from `cfg.seed`
    /// in the order convlstm1, convlstm2, conv1, conv2.
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        cfg.no_options("actvp")?;
        let tile = 2 * cfg.pose_dim;
        let mut p = cfg.param_store();
        let convlstm1 = ConvLstmCell::new(&mut p, "convlstm1", CHANNELS, HIDDEN1, LSTM_KERNEL)?;
        let convlstm2 = ConvLstmCell::new(&mut p, "convlstm2", tile + HIDDEN1, HIDDEN2, LSTM_KERNEL)?;
        let conv1 = Conv2d::new(&mut p, "conv1", HIDDEN2 + CHANNELS, HIDDEN2, OUT_KERNEL)?;
        let conv2 = Conv2d::new(&mut p, "conv2", HIDDEN2, CHANNELS, OUT_KERNEL)?;
        let info = ModelInfo {
            name: "actvp".into(),
            display_name: "ACTVP".into(),
            representation: Representation::Image { size: IMAGE_SIZE },
            features: Features { action_conditioned: true, image: true, ..Features::default() },
            parameters: p.parameter_count(),
            extends_horizon: true,
            training: TrainingDefaults { loss: LossKind::WeightedL1, epochs: 50, learning_rate: 1e-3, batch_size: 32 },
            residual: false,
        };
        Ok(Actvp { info, convlstm1, convlstm2, conv1, conv2, varmap: p.into_varmap() })
    }
}

/// ACTVP's layers bound for one forward pass.
struct ActvpCell {
    convlstm1: BoundConvLstmCell,
    convlstm2: BoundConvLstmCell,
    conv1: BoundConv2d,
    conv2: BoundConv2d,
}

impl RecurrentCell for ActvpCell {
    type State = (ConvLstmState, ConvLstmState);

    fn zero_state(&self, _batch: usize) -> Result<Self::State> {
        Ok((ConvLstmState::zero(), ConvLstmState::zero()))
    }

    fn step(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: Self::State) -> Result<(Tensor, Self::State)> {
        let s1 = self.convlstm1.step(&[Channels::All(x)], &s.0)?;
        let tile = Tensor::cat(&[state_pose, action], 1)?;
        let s2 = self.convlstm2.step(&[Channels::Constant(&tile), Channels::Hidden(&s1)], &s.1)?;
        let y1 = self.conv1.forward(&[Channels::Hidden(&s2), Channels::All(x)])?;
        let y = self.conv2.forward(&[Channels::All(&y1)])?;
        Ok((y, (s1, s2)))
    }
}

impl Model for Actvp {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        let cell = ActvpCell {
            convlstm1: self.convlstm1.bind(mode)?,
            convlstm2: self.convlstm2.bind(mode)?,
            conv1: self.conv1.bind(mode)?,
            conv2: self.conv2.bind(mode)?,
        };
        rollout(&cell, batch)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }
}
