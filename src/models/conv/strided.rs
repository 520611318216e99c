//! Convolutions that change the image size, on candle's own `conv2d` / `conv_transpose2d`
//! (forward and backward): the encoders and decoders of the video-prediction baselines
//! (SVG's DCGAN, CDNA) downsample with strided convolutions and upsample with transposed
//! ones. Weights use PyTorch's layouts and parameter names.

use super::super::layers::{weight_for, Init, ParamStore};
use super::super::Mode;
use candle_core::{Result, Tensor};

/// The size arguments of a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvShape {
    /// Input channels.
    pub in_ch: usize,
    /// Output channels.
    pub out_ch: usize,
    /// Square kernel side.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
}

/// Adds a per-channel bias `[C]` to `[B, C, H, W]`.
fn add_channel_bias(y: Tensor, bias: &Tensor) -> Result<Tensor> {
    let c = bias.dims1()?;
    y.broadcast_add(&bias.reshape((1, c, 1, 1))?)
}

/// PyTorch's `nn.Conv2d(in, out, k, stride, padding)` with bias: weight `[out, in, k, k]`.
/// Output side `(H + 2·padding − k) / stride + 1`.
pub struct StridedConv2d {
    weight: Tensor,
    bias: Tensor,
    shape: ConvShape,
}

impl StridedConv2d {
    /// Registers `<name>.weight` and `<name>.bias` under `init` (PyTorch's bound uses
    /// fan_in = in·k·k).
    pub fn new(p: &mut ParamStore, name: &str, shape: ConvShape, init: Init) -> Result<Self> {
        let ConvShape { in_ch, out_ch, k, .. } = shape;
        let (weight, bias) = init.weight_and_bias(p, name, &[out_ch, in_ch, k, k], out_ch, in_ch * k * k)?;
        Ok(StridedConv2d { weight, bias, shape })
    }

    /// `[B, in, H, W]` → `[B, out, H', W']`.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let s = self.shape;
        let y = x.conv2d(&weight_for(&self.weight, mode), s.padding, s.stride, 1, 1)?;
        add_channel_bias(y, &weight_for(&self.bias, mode))
    }
}

/// PyTorch's `nn.ConvTranspose2d(in, out, k, stride, padding)` with bias (no output padding):
/// weight `[in, out, k, k]`. Output side `(H − 1)·stride − 2·padding + k`.
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Tensor,
    shape: ConvShape,
}

impl ConvTranspose2d {
    /// Registers `<name>.weight` `[in, out, k, k]` and `<name>.bias` `[out]` under `init`
    /// (PyTorch's bound uses its fan_in of a transposed kernel, out·k·k).
    pub fn new(p: &mut ParamStore, name: &str, shape: ConvShape, init: Init) -> Result<Self> {
        let ConvShape { in_ch, out_ch, k, .. } = shape;
        let (weight, bias) = init.weight_and_bias(p, name, &[in_ch, out_ch, k, k], out_ch, out_ch * k * k)?;
        Ok(ConvTranspose2d { weight, bias, shape })
    }

    /// `[B, in, H, W]` → `[B, out, H', W']`.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let s = self.shape;
        let y = x.conv_transpose2d(&weight_for(&self.weight, mode), s.padding, 0, s.stride, 1)?;
        add_channel_bias(y, &weight_for(&self.bias, mode))
    }
}
