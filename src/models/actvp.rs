//! ACTVP (STUDY §4), the study's action-conditioned tactile-video predictor, as in its
//! PyTorch code, on 32×32 tactile images: ConvLSTM1 3 → 12 (3×3) on the input image; the
//! 2·P values [state, action] tiled as constant planes; ConvLSTM2 (2·P + 12) → 24 (3×3) on
//! concat(tile, h1); concat(h2, input image) → conv 5×5 (24 + 3) → 24 → conv 5×5 24 → 3, no
//! activations: 66,123 parameters, STUDY §4's count. Driven by the shared
//! [`rollout`](crate::nn::rollout::rollout).
//!
//! Under `conventions: authors` it is the class of the authors' `ACTVP_model.py` instead: one
//! conv 5×5 (24 + 3) → 3 after the ConvLSTMs (`conv1`, no `conv2`; their `ACTVP_double` is
//! the two-conv form), 50,124 parameters, fed their mirrored images
//! ([`Model::authors_images_mirrored`]).

use super::model::{Conventions, Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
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
/// `convlstm2.conv.*`, `conv1.*`, `conv2.*` (no `conv2` in the authors' class).
pub struct Actvp {
    info: ModelInfo,
    convlstm1: ConvLstmCell,
    convlstm2: ConvLstmCell,
    conv1: Conv2d,
    conv2: Option<Conv2d>,
    varmap: VarMap,
}

impl Actvp {
    /// Builds the model for `cfg.pose_dim` (tile of 2·P planes), weights drawn from `cfg.seed`
    /// in the order convlstm1, convlstm2, conv1, conv2; the authors' class under
    /// [`Conventions::Authors`].
    pub fn new(cfg: &ModelConfig) -> anyhow::Result<Self> {
        cfg.no_options("actvp")?;
        let tile = 2 * cfg.pose_dim;
        let mut p = cfg.param_store();
        let convlstm1 = ConvLstmCell::new(&mut p, "convlstm1", CHANNELS, HIDDEN1, LSTM_KERNEL)?;
        let convlstm2 = ConvLstmCell::new(&mut p, "convlstm2", tile + HIDDEN1, HIDDEN2, LSTM_KERNEL)?;
        let (conv1, conv2) = match cfg.conventions {
            Conventions::Harness => (
                Conv2d::new(&mut p, "conv1", HIDDEN2 + CHANNELS, HIDDEN2, OUT_KERNEL)?,
                Some(Conv2d::new(&mut p, "conv2", HIDDEN2, CHANNELS, OUT_KERNEL)?),
            ),
            Conventions::Authors => (Conv2d::new(&mut p, "conv1", HIDDEN2 + CHANNELS, CHANNELS, OUT_KERNEL)?, None),
        };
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

    /// The layers bound for one forward pass in `mode`.
    fn cell(&self, mode: Mode) -> Result<ActvpCell> {
        Ok(ActvpCell {
            convlstm1: self.convlstm1.bind(mode)?,
            convlstm2: self.convlstm2.bind(mode)?,
            conv1: self.conv1.bind(mode)?,
            conv2: self.conv2.as_ref().map(|c| c.bind(mode)).transpose()?,
        })
    }
}

/// ACTVP's layers bound for one forward pass.
struct ActvpCell {
    convlstm1: BoundConvLstmCell,
    convlstm2: BoundConvLstmCell,
    conv1: BoundConv2d,
    conv2: Option<BoundConv2d>,
}

impl RecurrentCell for ActvpCell {
    type State = (ConvLstmState, ConvLstmState);

    fn zero_state(&self, _batch: usize) -> Result<Self::State> {
        Ok((ConvLstmState::zero(), ConvLstmState::zero()))
    }

    fn step(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: Self::State) -> Result<(Tensor, Self::State)> {
        let (s1, s2) = self.advance(x, action, state_pose, s)?;
        let y1 = self.conv1.forward(&[Channels::Hidden(&s2), Channels::All(x)])?;
        let y = match &self.conv2 {
            Some(conv2) => conv2.forward(&[Channels::All(&y1)])?,
            None => y1,
        };
        Ok((y, (s1, s2)))
    }

    /// The two ConvLSTMs; the output convolutions only in [`RecurrentCell::step`].
    fn advance(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: Self::State) -> Result<Self::State> {
        let s1 = self.convlstm1.step(&[Channels::All(x)], &s.0)?;
        let tile = Tensor::cat(&[state_pose, action], 1)?;
        let s2 = self.convlstm2.step(&[Channels::Constant(&tile), Channels::Hidden(&s1)], &s.1)?;
        Ok((s1, s2))
    }
}

impl Model for Actvp {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        rollout(&self.cell(mode)?, batch)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }

    fn authors_images_mirrored(&self) -> bool {
        true
    }

    /// The authors' class (no `conv2`) as held, its kernels in their orientation; STUDY's two
    /// output convolutions are refused: the authors' class has one (27 → 3), which they cannot
    /// be written as.
    fn authors_weights(&self, named: Vec<(String, Tensor)>) -> anyhow::Result<Vec<(String, Tensor)>> {
        anyhow::ensure!(
            self.conv2.is_none(),
            "model actvp: trained with STUDY's two output convolutions (conv1 27 → 24, conv2 24 → 3, 66,123 \
             parameters), which the authors' ACTVP class (one conv1 27 → 3, 50,124 parameters) cannot hold; \
             train it with conventions: authors to run it in their code, or export with --conventions harness"
        );
        Ok(named)
    }
}

#[cfg(test)]
mod tests {
    use super::Actvp;
    use crate::models::model::{Conventions, ModelConfig};
    use crate::nn::rollout::checks::{assert_advance_is_step, batch};
    use crate::nn::Mode;

    #[test]
    fn context_steps_without_the_output_convolutions_change_nothing() {
        for conventions in [Conventions::Harness, Conventions::Authors] {
            let model = Actvp::new(&ModelConfig { conventions, ..ModelConfig::study() }).unwrap();
            let batch = batch(2, &[3, 8, 8], 6, 1);
            assert_advance_is_step(&model.cell(Mode::Train).unwrap(), &batch, Some(&model.varmap));
        }
    }
}
