//! The PixelMotionNet family (STUDY §4) on 32×32 tactile images, as in the study's PyTorch
//! code: one architecture with two switches.
//!
//! conv1 3 → 32 (3×3) ReLU, max-pool 2 → out1 (16×16); conv2 32 → 64 ReLU, max-pool 2 (8×8);
//! ConvLSTM1 64 → 32; ConvLSTM2 on h1 (PMN-AC, PMN-AC-NA: the 2·P values [state, action]
//! tiled as 8×8 planes first, 2·P + 32 → 32); upconv1 32 → 32 ReLU, nearest ×2;
//! concat(out1, ·) 64 → upconv2 → 32 ReLU, nearest ×2; outconv 32 → 3, tanh = the motion
//! map M; the prediction is M + x_i (PMN, PMN-AC) or M alone (PMN-AC-NA). All kernels 3×3.
//! Driven by the shared [`rollout`](crate::nn::rollout::rollout). Under `conventions:
//! authors` the layers are the same, fed the authors' mirrored images
//! ([`Model::authors_images_mirrored`]).

use super::model::{Features, Model, ModelConfig, ModelInfo, TrainingDefaults};
use crate::data::image::CHANNELS;
use crate::data::{Batch, Representation};
use crate::nn::{
    max_pool2, rollout, upsample_nearest2, BoundConv2d, BoundConvLstmCell, Channels, Conv2d, ConvLstmCell,
    ConvLstmState, Mode, RecurrentCell,
};
use crate::spec::LossKind;
use candle_core::{Result, Tensor};
use candle_nn::VarMap;

/// Side of the PMN family's tactile images.
pub const IMAGE_SIZE: usize = 32;
/// Kernel size of every convolution.
const KERNEL: usize = 3;

/// The three members of the family.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PmnVariant {
    /// PMN: not action-conditioned, adds the motion map to the input.
    Pmn,
    /// PMN-AC: [state, action] planes into ConvLSTM2, adds the motion map to the input.
    PmnAc,
    /// PMN-AC-NA: PMN-AC without the final addition.
    PmnAcNa,
}

impl PmnVariant {
    /// The registered (spec) name.
    pub fn name(self) -> &'static str {
        match self {
            PmnVariant::Pmn => "pmn",
            PmnVariant::PmnAc => "pmn_ac",
            PmnVariant::PmnAcNa => "pmn_ac_na",
        }
    }

    /// The study's spelling.
    pub fn display_name(self) -> &'static str {
        match self {
            PmnVariant::Pmn => "PMN",
            PmnVariant::PmnAc => "PMN-AC",
            PmnVariant::PmnAcNa => "PMN-AC-NA",
        }
    }

    /// Whether the [state, action] planes feed ConvLSTM2.
    pub fn action_conditioned(self) -> bool {
        self != PmnVariant::Pmn
    }

    /// Whether the prediction is the motion map added to the input frame (the "optical
    /// flow" flag of the study's table).
    pub fn adds_input(self) -> bool {
        self != PmnVariant::PmnAcNa
    }
}

/// A PMN-family model. Parameter names follow the PyTorch module: `conv1`, `conv2`,
/// `convlstm1.conv`, `convlstm2.conv`, `upconv1`, `upconv2`, `outconv` (`.weight`, `.bias`).
pub struct Pmn {
    info: ModelInfo,
    variant: PmnVariant,
    conv1: Conv2d,
    conv2: Conv2d,
    convlstm1: ConvLstmCell,
    convlstm2: ConvLstmCell,
    upconv1: Conv2d,
    upconv2: Conv2d,
    outconv: Conv2d,
    varmap: VarMap,
}

impl Pmn {
    /// Builds `variant` for `cfg.pose_dim` (2·P tile planes in the action-conditioned
    /// variants), weights drawn from `cfg.seed` in the order of the PyTorch constructor.
    pub fn new(cfg: &ModelConfig, variant: PmnVariant) -> anyhow::Result<Self> {
        cfg.no_options(variant.name())?;
        let tile = if variant.action_conditioned() { 2 * cfg.pose_dim } else { 0 };
        let mut p = cfg.param_store();
        let conv1 = Conv2d::new(&mut p, "conv1", CHANNELS, 32, KERNEL)?;
        let conv2 = Conv2d::new(&mut p, "conv2", 32, 64, KERNEL)?;
        let convlstm1 = ConvLstmCell::new(&mut p, "convlstm1", 64, 32, KERNEL)?;
        let convlstm2 = ConvLstmCell::new(&mut p, "convlstm2", tile + 32, 32, KERNEL)?;
        let upconv1 = Conv2d::new(&mut p, "upconv1", 32, 32, KERNEL)?;
        let upconv2 = Conv2d::new(&mut p, "upconv2", 64, 32, KERNEL)?;
        let outconv = Conv2d::new(&mut p, "outconv", 32, CHANNELS, KERNEL)?;
        let info = ModelInfo {
            name: variant.name().into(),
            display_name: variant.display_name().into(),
            representation: Representation::Image { size: IMAGE_SIZE },
            features: Features {
                action_conditioned: variant.action_conditioned(),
                optical_flow: variant.adds_input(),
                image: true,
                ..Features::default()
            },
            parameters: p.parameter_count(),
            extends_horizon: true,
            training: TrainingDefaults { loss: LossKind::L1, epochs: 25, learning_rate: 1e-3, batch_size: 32 },
            residual: false,
        };
        Ok(Pmn {
            info,
            variant,
            conv1,
            conv2,
            convlstm1,
            convlstm2,
            upconv1,
            upconv2,
            outconv,
            varmap: p.into_varmap(),
        })
    }

    /// The layers bound for one forward pass in `mode`.
    fn cell(&self, mode: Mode) -> Result<PmnCell> {
        Ok(PmnCell {
            variant: self.variant,
            conv1: self.conv1.bind(mode)?,
            conv2: self.conv2.bind(mode)?,
            convlstm1: self.convlstm1.bind(mode)?,
            convlstm2: self.convlstm2.bind(mode)?,
            upconv1: self.upconv1.bind(mode)?,
            upconv2: self.upconv2.bind(mode)?,
            outconv: self.outconv.bind(mode)?,
        })
    }
}

/// A PMN-family model's layers bound for one forward pass.
struct PmnCell {
    variant: PmnVariant,
    conv1: BoundConv2d,
    conv2: BoundConv2d,
    convlstm1: BoundConvLstmCell,
    convlstm2: BoundConvLstmCell,
    upconv1: BoundConv2d,
    upconv2: BoundConv2d,
    outconv: BoundConv2d,
}

impl RecurrentCell for PmnCell {
    type State = (ConvLstmState, ConvLstmState);

    fn zero_state(&self, _batch: usize) -> Result<Self::State> {
        Ok((ConvLstmState::zero(), ConvLstmState::zero()))
    }

    fn step(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: Self::State) -> Result<(Tensor, Self::State)> {
        let (out1, s1, s2) = self.encode(x, action, state_pose, s)?;
        let out3 = upsample_nearest2(&self.upconv1.forward_relu(&[Channels::Hidden(&s2)])?)?;
        let out4 = upsample_nearest2(&self.upconv2.forward_relu(&[Channels::All(&out1), Channels::All(&out3)])?)?;
        let motion = self.outconv.forward(&[Channels::All(&out4)])?.tanh()?;
        let y = if self.variant.adds_input() { (motion + x)? } else { motion };
        Ok((y, (s1, s2)))
    }

    /// The encoder and the ConvLSTMs; the decoder only in [`RecurrentCell::step`].
    fn advance(&self, x: &Tensor, action: &Tensor, state_pose: &Tensor, s: Self::State) -> Result<Self::State> {
        let (_, s1, s2) = self.encode(x, action, state_pose, s)?;
        Ok((s1, s2))
    }
}

impl PmnCell {
    /// The first convolution's pooled output (the decoder's skip) and the new states.
    fn encode(
        &self,
        x: &Tensor,
        action: &Tensor,
        state_pose: &Tensor,
        s: (ConvLstmState, ConvLstmState),
    ) -> Result<(Tensor, ConvLstmState, ConvLstmState)> {
        let out1 = max_pool2(&self.conv1.forward_relu(&[Channels::All(x)])?)?;
        let out2 = max_pool2(&self.conv2.forward_relu(&[Channels::All(&out1)])?)?;
        let s1 = self.convlstm1.step(&[Channels::All(&out2)], &s.0)?;
        let s2 = if self.variant.action_conditioned() {
            let tile = Tensor::cat(&[state_pose, action], 1)?;
            self.convlstm2.step(&[Channels::Constant(&tile), Channels::Hidden(&s1)], &s.1)?
        } else {
            self.convlstm2.step(&[Channels::Hidden(&s1)], &s.1)?
        };
        Ok((out1, s1, s2))
    }
}

impl Model for Pmn {
    fn info(&self) -> &ModelInfo {
        &self.info
    }

    fn forward(&self, batch: &Batch, mode: Mode) -> Result<Tensor> {
        if let Some(&size) = batch.frames.dims().last() {
            if size % 4 != 0 {
                candle_core::bail!(
                    "{}: the image side ({size}) must be a multiple of 4 (two 2×2 poolings)",
                    self.info.display_name
                );
            }
        }
        rollout(&self.cell(mode)?, batch)
    }

    fn varmap(&self) -> Option<&VarMap> {
        Some(&self.varmap)
    }

    fn authors_images_mirrored(&self) -> bool {
        true
    }

    /// The `encoder` the study's three PMN classes define and never call (`nn.Sequential`:
    /// Conv2d 1 → 16 3×3, ReLU, max-pool, Conv2d 16 → 8 3×3, ReLU, max-pool): their saved
    /// modules hold its two convolutions.
    fn unused_checkpoint_entries(&self) -> Vec<(String, Vec<usize>)> {
        [
            ("encoder.0.weight", vec![16, 1, 3, 3]),
            ("encoder.0.bias", vec![16]),
            ("encoder.3.weight", vec![8, 16, 3, 3]),
            ("encoder.3.bias", vec![8]),
        ]
        .into_iter()
        .map(|(n, s)| (n.to_string(), s))
        .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::{Pmn, PmnVariant};
    use crate::models::model::ModelConfig;
    use crate::nn::rollout::checks::{assert_advance_is_step, batch};
    use crate::nn::Mode;

    #[test]
    fn context_steps_without_the_decoder_change_nothing() {
        for variant in [PmnVariant::Pmn, PmnVariant::PmnAc, PmnVariant::PmnAcNa] {
            let model = Pmn::new(&ModelConfig::study(), variant).unwrap();
            let batch = batch(2, &[3, 8, 8], 6, 2);
            assert_advance_is_step(&model.cell(Mode::Train).unwrap(), &batch, Some(&model.varmap));
        }
    }
}
