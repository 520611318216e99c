//! Normalisation layers built from primitive candle ops, so that every parameter gets a
//! gradient (candle_nn's `LayerNorm` returns none, a trap measured in candle 0.11). On the
//! CPU both take one fused operation of [`crate::ops::norm`] instead (for batch norm: when it
//! normalises with the batch's statistics), the same function with its own gradients.
//!
//! - [`BatchNorm`]: PyTorch's `nn.BatchNorm2d` / `BatchNorm1d` (statistics over every dimension
//!   but the channels, dim 1), with running statistics kept as buffers
//!   (`<name>.running_mean`, `<name>.running_var`) that checkpoints save.
//! - [`LayerNorm`]: normalisation over every dimension but the batch (dim 0), with a
//!   per-channel scale and shift, as TensorFlow's `layer_norm` on NHWC images (CDNA's), or
//!   one per element ([`LayerNorm::per_element`], as Chainer's `LayerNormalization` on the
//!   flattened image).

use super::mode::{weight_for, Mode};
use super::param::{Init, ParamStore};
use crate::ops::storage::with_f32;
use crate::ops::{norm, path};
use candle_core::{Result, Tensor, Var};

/// How a [`BatchNorm`] normalises in a forward pass.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchStats {
    /// With the batch's own statistics, updating the running ones (PyTorch's `train()`).
    Batch,
    /// With the running statistics (PyTorch's `eval()`).
    Running,
    /// With the batch's own statistics, leaving the running ones as they are: evaluating a
    /// model the way PyTorch's `train()` mode normalises, without a forward pass changing the
    /// model (so evaluation stays read-only and parallel). A single value per channel is
    /// allowed here (its variance is 0), where PyTorch's training mode refuses it.
    BatchFrozen,
}

impl BatchStats {
    /// PyTorch's behaviour in `mode`: batch statistics while training, running ones in
    /// evaluation.
    pub fn for_mode(mode: Mode) -> Self {
        match mode {
            Mode::Train => BatchStats::Batch,
            Mode::Eval => BatchStats::Running,
        }
    }
}

/// Batch normalisation over dim 1 of `[B, C, ...]` inputs: y = γ·(x − μ)/√(σ² + ε) + β, with
/// PyTorch's defaults (ε = 1e-5, momentum 0.1, the running variance unbiased).
pub struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Var,
    running_var: Var,
    channels: usize,
    eps: f64,
    momentum: f64,
}

impl BatchNorm {
    /// Registers `<name>.weight` (γ) and `<name>.bias` (β) `[channels]` and the buffers
    /// `<name>.running_mean` (0) and `<name>.running_var` (1). `init` [`Init::PyTorch`] gives
    /// γ = 1, β = 0 (PyTorch's default); [`Init::Normal`] gives γ ~ N(1, std²), β = 0 (DCGAN).
    pub fn new(p: &mut ParamStore, name: &str, channels: usize, init: Init) -> Result<Self> {
        let weight = match init {
            Init::PyTorch => p.constant(&format!("{name}.weight"), &[channels], 1.0)?,
            Init::Normal { std } => p.normal(&format!("{name}.weight"), &[channels], 1.0, std)?,
        };
        let bias = p.constant(&format!("{name}.bias"), &[channels], 0.0)?;
        let running_mean = p.buffer(&format!("{name}.running_mean"), &[channels], 0.0)?;
        let running_var = p.buffer(&format!("{name}.running_var"), &[channels], 1.0)?;
        Ok(BatchNorm { weight, bias, running_mean, running_var, channels, eps: 1e-5, momentum: 0.1 })
    }

    /// Normalises `x` `[B, C, ...]`. With [`BatchStats::Batch`] it uses the batch's mean and
    /// biased variance and moves the running statistics towards them (unbiased variance);
    /// with [`BatchStats::Running`] it uses the running statistics. Gradients flow to γ, β
    /// and `x` when `mode` is [`Mode::Train`].
    pub fn forward(&self, x: &Tensor, stats: BatchStats, mode: Mode) -> Result<Tensor> {
        let dims = x.dims();
        if dims.len() < 2 || dims[1] != self.channels {
            candle_core::bail!("batch norm over {} channels got an input of shape {dims:?}", self.channels);
        }
        // [1, C, 1, ...]: broadcasts the per-channel values over every other dimension.
        let mut channel_shape = vec![1; dims.len()];
        channel_shape[1] = self.channels;
        let per_channel = |t: &Tensor| t.reshape(channel_shape.as_slice());
        let n = x.elem_count() / self.channels;
        if n < 2 && stats == BatchStats::Batch {
            candle_core::bail!("batch norm with batch statistics needs more than one value per channel, got {dims:?}");
        }
        if stats != BatchStats::Running && path::fast(x) {
            return self.forward_fused(x, n, stats, mode);
        }
        let (mean, var) = match stats {
            BatchStats::Batch | BatchStats::BatchFrozen => {
                let xc = x.transpose(0, 1)?.flatten_from(1)?; // [C, n]
                let mean = xc.mean_keepdim(1)?;
                let var = xc.broadcast_sub(&mean)?.sqr()?.mean_keepdim(1)?;
                if stats == BatchStats::Batch {
                    self.update_running(&mean.flatten_all()?.detach(), &var.flatten_all()?.detach(), n)?;
                }
                (per_channel(&mean)?, per_channel(&var)?)
            }
            BatchStats::Running => (
                per_channel(&self.running_mean.as_tensor().detach())?,
                per_channel(&self.running_var.as_tensor().detach())?,
            ),
        };
        let gamma = per_channel(&weight_for(&self.weight, mode))?;
        let beta = per_channel(&weight_for(&self.bias, mode))?;
        let scale = (var + self.eps)?.sqrt()?.recip()?.broadcast_mul(&gamma)?;
        x.broadcast_sub(&mean)?.broadcast_mul(&scale)?.broadcast_add(&beta)
    }

    /// [`BatchNorm::forward`] with the batch's statistics (`n` values per channel) as one CPU
    /// operation ([`norm::batch_norm`]).
    fn forward_fused(&self, x: &Tensor, n: usize, stats: BatchStats, mode: Mode) -> Result<Tensor> {
        let (b, c) = (x.dims()[0], self.channels);
        let (mean, var) = with_f32([x], |[v]| norm::channel_stats(v, b, c, n / b))?;
        if stats == BatchStats::Batch {
            let dev = x.device();
            self.update_running(&Tensor::new(mean.as_slice(), dev)?, &Tensor::new(var.as_slice(), dev)?, n)?;
        }
        let (gamma, beta) = (weight_for(&self.weight, mode), weight_for(&self.bias, mode));
        norm::batch_norm(x, &gamma, &beta, mean, &var, self.eps)
    }

    /// running ← (1 − momentum)·running + momentum·batch, the variance made unbiased (n/(n−1)).
    fn update_running(&self, mean: &Tensor, var: &Tensor, n: usize) -> Result<()> {
        let m = self.momentum;
        let unbiased = (var * (n as f64 / (n as f64 - 1.0)))?;
        self.running_mean.set(&((self.running_mean.as_tensor() * (1.0 - m))? + (mean * m)?)?)?;
        self.running_var.set(&((self.running_var.as_tensor() * (1.0 - m))? + (unbiased * m)?)?)?;
        Ok(())
    }
}

/// Layer normalisation of `[B, C, ...]` inputs over every dimension but the batch, with a
/// per-channel scale γ (init 1) and shift β (init 0): TensorFlow's `layers.layer_norm` on an
/// NHWC image (normalised over H, W, C; parameters per C), here in NCHW. Built with
/// [`LayerNorm::per_element`], γ and β have one value per element of an item instead.
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    channels: usize,
    eps: f64,
    /// The shape of an item (`[C, ...]`) when γ and β are per element.
    item: Option<Vec<usize>>,
}

impl LayerNorm {
    /// Registers `<name>.weight` (γ = 1) and `<name>.bias` (β = 0), `[channels]`; `eps` is
    /// added to the variance (TensorFlow's `layer_norm` uses 1e-12, PyTorch's 1e-5).
    pub fn new(p: &mut ParamStore, name: &str, channels: usize, eps: f64) -> Result<Self> {
        let weight = p.constant(&format!("{name}.weight"), &[channels], 1.0)?;
        let bias = p.constant(&format!("{name}.bias"), &[channels], 0.0)?;
        Ok(LayerNorm { weight, bias, channels, eps, item: None })
    }

    /// A layer norm whose γ (`<name>.weight`, 1) and β (`<name>.bias`, 0) have one value per
    /// element of an item of shape `item` (`[C, H, W]`), flattened: Chainer's
    /// `L.LayerNormalization()` applied to the image reshaped to `[B, C·H·W]` (the study's
    /// CDNA), or PyTorch's `nn.LayerNorm([C, H, W])`.
    pub fn per_element(p: &mut ParamStore, name: &str, item: &[usize], eps: f64) -> Result<Self> {
        let n = item.iter().product();
        let mut norm = LayerNorm::new(p, name, n, eps)?;
        norm.item = Some(item.to_vec());
        Ok(norm)
    }

    /// Normalises each item of `x` `[B, C, ...]` to zero mean and unit (biased) variance over
    /// all its values, then applies γ and β per channel (per element with [`LayerNorm::per_element`]).
    pub fn forward(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        if let Some(item) = &self.item {
            // Each element its own channel: [B, n, 1] normalised as n channels of one value.
            let dims = x.dims();
            if dims.len() < 2 || dims[1..] != item[..] {
                candle_core::bail!("layer norm over items of shape {item:?} got an input of shape {dims:?}");
            }
            let flat = x.reshape((dims[0], self.channels, 1))?;
            return self.forward_per_channel(&flat, mode)?.reshape(dims);
        }
        self.forward_per_channel(x, mode)
    }

    /// [`LayerNorm::forward`] with γ and β per channel (dim 1).
    fn forward_per_channel(&self, x: &Tensor, mode: Mode) -> Result<Tensor> {
        let dims = x.dims();
        if dims.len() < 2 || dims[1] != self.channels {
            candle_core::bail!("layer norm over {} channels got an input of shape {dims:?}", self.channels);
        }
        if path::fast(x) {
            return norm::layer_norm(x, &weight_for(&self.weight, mode), &weight_for(&self.bias, mode), self.eps);
        }
        let flat = x.flatten_from(1)?; // [B, n]
        let mean = flat.mean_keepdim(1)?;
        let centred = flat.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(1)?;
        let normed = centred.broadcast_mul(&(var + self.eps)?.sqrt()?.recip()?)?.reshape(dims)?;
        let mut channel_shape = vec![1; dims.len()];
        channel_shape[1] = self.channels;
        let gamma = weight_for(&self.weight, mode).reshape(channel_shape.as_slice())?;
        let beta = weight_for(&self.bias, mode).reshape(channel_shape.as_slice())?;
        normed.broadcast_mul(&gamma)?.broadcast_add(&beta)
    }
}

#[cfg(test)]
mod tests {
    use super::LayerNorm;
    use crate::nn::mode::Mode;
    use crate::nn::param::ParamStore;
    use candle_core::Device;

    #[test]
    fn a_per_element_layer_norm_scales_each_value_by_its_own_gamma() {
        let mut p = ParamStore::new(2, &Device::Cpu);
        let norm = LayerNorm::per_element(&mut p, "n", &[2, 3, 4], 1e-6).unwrap();
        let gamma = p.normal("g", &[24], 1.0, 0.5).unwrap();
        let beta = p.normal("b", &[24], 0.0, 0.5).unwrap();
        let x = p.normal("x", &[3, 2, 3, 4], 0.3, 2.0).unwrap();
        let vars = p.into_varmap();
        vars.data().lock().unwrap()["n.weight"].set(&gamma).unwrap();
        vars.data().lock().unwrap()["n.bias"].set(&beta).unwrap();
        let got = norm.forward(&x, Mode::Eval).unwrap();
        // Chainer's layer_normalization on the items flattened to [B, 24].
        let flat = x.flatten_from(1).unwrap();
        let mean = flat.mean_keepdim(1).unwrap();
        let centred = flat.broadcast_sub(&mean).unwrap();
        let var = centred.sqr().unwrap().mean_keepdim(1).unwrap();
        let normed = centred.broadcast_div(&(var + 1e-6).unwrap().sqrt().unwrap()).unwrap();
        let want = normed.broadcast_mul(&gamma).unwrap().broadcast_add(&beta).unwrap().reshape(x.dims()).unwrap();
        let diff: f32 =
            (got - want).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
        assert!(diff < 1e-5, "{diff}");
        let err = norm.forward(&x.reshape((3, 2, 4, 3)).unwrap(), Mode::Eval).unwrap_err().to_string();
        assert!(err.contains("items of shape [2, 3, 4] got an input of shape [3, 2, 4, 3]"), "{err}");
    }
}
