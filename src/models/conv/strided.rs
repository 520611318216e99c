//! Convolutions that change the image size: the encoders and decoders of the video-prediction
//! baselines (SVG's DCGAN, CDNA) downsample with strided convolutions and upsample with
//! transposed ones. On the CPU (f32) both run as one custom op with its own backward pass
//! (`strided_op.rs`: matrix multiply + im2col / col2im); elsewhere on candle's own `conv2d` /
//! `conv_transpose2d`. Weights use PyTorch's layouts and parameter names.

use super::super::layers::{weight_for, Init, ParamStore};
use super::super::Mode;
use super::strided_op;
use candle_core::{Result, Tensor};

/// The size arguments of a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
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
    /// Transposed convolutions only: extra output rows and columns at the bottom and right
    /// (PyTorch's `output_padding`, less than the stride); 0 for a strided convolution.
    pub output_padding: usize,
}

impl ConvShape {
    /// The output side of a strided convolution on an input side `h`:
    /// `(h + 2·padding − k) / stride + 1`.
    pub fn strided_side(&self, h: usize) -> Result<usize> {
        if self.stride == 0 || h + 2 * self.padding < self.k {
            candle_core::bail!("conv {self:?}: input side {h} (with padding) is smaller than the kernel, or stride 0");
        }
        Ok((h + 2 * self.padding - self.k) / self.stride + 1)
    }

    /// The output side of a transposed convolution on an input side `h`:
    /// `(h − 1)·stride − 2·padding + k + output_padding`.
    pub fn transposed_side(&self, h: usize) -> Result<usize> {
        let full = h.saturating_sub(1) * self.stride + self.k + self.output_padding;
        if h == 0 || self.stride == 0 || full <= 2 * self.padding {
            candle_core::bail!("transposed conv {self:?}: no output for input side {h}");
        }
        Ok(full - 2 * self.padding)
    }
}

/// Adds a per-channel bias `[C]` to `[B, C, H, W]`.
fn add_channel_bias(y: Tensor, bias: &Tensor) -> Result<Tensor> {
    let c = bias.dims1()?;
    y.broadcast_add(&bias.reshape((1, c, 1, 1))?)
}

/// Whether `x` runs through the custom op (f32 on the CPU, see [`crate::models::op_path`]).
fn custom(x: &Tensor) -> bool {
    crate::models::op_path::fast(x)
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
        let ConvShape { in_ch, out_ch, k, stride, output_padding, .. } = shape;
        if output_padding != 0 || stride == 0 {
            candle_core::bail!("conv {name}: {shape:?}: a strided convolution takes stride ≥ 1 and no output_padding");
        }
        let (weight, bias) = init.weight_and_bias(p, name, &[out_ch, in_ch, k, k], out_ch, in_ch * k * k)?;
        Ok(StridedConv2d { weight, bias, shape })
    }

    /// `[B, in, H, W]` → `[B, out, H', W']`.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let s = self.shape;
        let (w, b) = (weight_for(&self.weight, mode), weight_for(&self.bias, mode));
        if custom(x) {
            return strided_op::run(x, &w, &b, s, false);
        }
        add_channel_bias(x.conv2d(&w, s.padding, s.stride, 1, 1)?, &b)
    }
}

/// PyTorch's `nn.ConvTranspose2d(in, out, k, stride, padding, output_padding)` with bias:
/// weight `[in, out, k, k]`. Output side `(H − 1)·stride − 2·padding + k + output_padding`.
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Tensor,
    shape: ConvShape,
}

impl ConvTranspose2d {
    /// Registers `<name>.weight` `[in, out, k, k]` and `<name>.bias` `[out]` under `init`
    /// (PyTorch's bound uses its fan_in of a transposed kernel, out·k·k).
    pub fn new(p: &mut ParamStore, name: &str, shape: ConvShape, init: Init) -> Result<Self> {
        let ConvShape { in_ch, out_ch, k, stride, output_padding, .. } = shape;
        if stride == 0 || output_padding >= stride {
            candle_core::bail!("transposed conv {name}: {shape:?}: stride ≥ 1 and output_padding < stride expected");
        }
        let (weight, bias) = init.weight_and_bias(p, name, &[in_ch, out_ch, k, k], out_ch, out_ch * k * k)?;
        Ok(ConvTranspose2d { weight, bias, shape })
    }

    /// `[B, in, H, W]` → `[B, out, H', W']`.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let s = self.shape;
        let (w, b) = (weight_for(&self.weight, mode), weight_for(&self.bias, mode));
        if custom(x) {
            return strided_op::run(x, &w, &b, s, true);
        }
        add_channel_bias(x.conv_transpose2d(&w, s.padding, s.output_padding, s.stride, 1)?, &b)
    }
}
