//! Convolutions that change the image size: the encoders and decoders of the video-prediction
//! baselines (SVG's DCGAN, CDNA) downsample with strided convolutions and upsample with
//! transposed ones ([`crate::ops::strided`] computes them). Weights use PyTorch's layouts and
//! parameter names.

use super::mode::{weight_for, Mode};
use super::param::{Init, ParamStore};
use crate::ops::strided::{conv2d_strided, conv_transpose2d, ConvShape};
use candle_core::{Result, Tensor};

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
        let (w, b) = (weight_for(&self.weight, mode), weight_for(&self.bias, mode));
        conv2d_strided(x, &w, &b, self.shape)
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
        let (w, b) = (weight_for(&self.weight, mode), weight_for(&self.bias, mode));
        conv_transpose2d(x, &w, &b, self.shape)
    }
}
