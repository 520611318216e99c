//! Fully connected layers: PyTorch's `nn.Linear` and a one-shot horizon head.

use super::mode::{weight_for, Mode};
use super::param::{Init, ParamStore};
use crate::ops::{linear, path};
use candle_core::{Result, Tensor};

/// A fully connected layer `y = x·Wᵀ + b`, PyTorch's `nn.Linear` (weight `[out, in]`).
pub struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    /// Registers `<name>.weight` `[out, in]` and `<name>.bias` `[out]`, both
    /// U(-1/√in, 1/√in) (PyTorch's default).
    pub fn new(p: &mut ParamStore, name: &str, in_dim: usize, out_dim: usize) -> Result<Self> {
        Linear::with_init(p, name, in_dim, out_dim, Init::PyTorch)
    }

    /// [`Linear::new`] with the weights drawn under `init`.
    pub fn with_init(p: &mut ParamStore, name: &str, in_dim: usize, out_dim: usize, init: Init) -> Result<Self> {
        let (weight, bias) = init.weight_and_bias(p, name, &[out_dim, in_dim], out_dim, in_dim)?;
        Ok(Linear { weight, bias })
    }

    /// The weight and the bias, as registered.
    pub fn parameters(&self) -> [&Tensor; 2] {
        [&self.weight, &self.bias]
    }

    /// The layer as used in one forward pass.
    pub fn bind(&self, mode: Mode) -> Result<BoundLinear> {
        Ok(BoundLinear { weight: weight_for(&self.weight, mode), bias: weight_for(&self.bias, mode) })
    }
}

/// A [`Linear`] bound for one forward pass.
pub struct BoundLinear {
    weight: Tensor,
    bias: Tensor,
}

impl BoundLinear {
    /// Applies the layer to `x`: `[B, in]` → `[B, out]`. On the CPU, a product of at most
    /// [`linear::WHOLE_PRODUCT`] multiply-adds runs as one operation
    /// ([`linear::linear`]); otherwise (and on other devices) it is a product with
    /// the transposed weight view, which gemm reads without a copy, and a broadcast addition.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (out_dim, in_dim) = self.weight.dims2()?;
        if path::fast(x) && x.dims()[0] * in_dim * out_dim <= linear::WHOLE_PRODUCT {
            return linear::linear(x, &self.weight, &self.bias);
        }
        x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)
    }
}

/// A one-shot output head for models that predict the whole horizon at once:
/// Linear(in → h·frame) → tanh → `[B, h, frame]`. Its linear layer is named `fc1`.
pub struct HorizonHead {
    fc: Linear,
    horizon: usize,
    frame: usize,
}

impl HorizonHead {
    /// Registers `fc1` for `in_dim` inputs and `horizon` frames of `frame` values.
    pub fn new(p: &mut ParamStore, in_dim: usize, horizon: usize, frame: usize) -> Result<Self> {
        Ok(HorizonHead { fc: Linear::new(p, "fc1", in_dim, horizon * frame)?, horizon, frame })
    }

    /// Maps `x` (`[B, in]`) to the predictions `[B, h, frame]`.
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let b = x.dims()[0];
        self.fc.bind(mode)?.forward(x)?.tanh()?.reshape((b, self.horizon, self.frame))
    }
}
