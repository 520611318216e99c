//! Batch normalisation, layer normalisation and leaky ReLU as single CPU operations with
//! hand-written gradients.
//!
//! Composed from candle operations, a batch norm of `[B, C, H, W]` is a transposed copy, two
//! reductions and three broadcast passes forward, and about ten full-size passes backward
//! (each broadcast's gradient is a strided reduction); a leaky ReLU is five passes. SVG runs
//! both after every convolution on all frames of a batch, so they were a third of its
//! training step. CDNA's layer norms (nine per rollout step) are the same story: candle's
//! strided reductions of their γ and β gradients ran on one thread. Here each is one pass
//! forward and one or two backward.
//!
//! Every sum runs in a fixed order in f64, whatever the thread count: a batch norm's
//! statistics per channel (batch item, then pixel), a layer norm's per batch item (channel,
//! then pixel), and the γ and β gradients of both per channel (batch item, then pixel). The
//! work is split over channels or batch items, never inside a sum. Other devices (and
//! `TACTILE_COMPOSED_OPS=1`) take the composed form ([`super::path`]).

use super::storage::{cpu_f32, with_f32};
use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The biased batch statistics of `x` `[B, C, ...]` per channel: (mean, variance), each
/// summed in f64 in the order batch item, then pixel.
pub fn channel_stats(x: &[f32], b: usize, c: usize, s: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (b * s) as f64;
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let planes = || (0..b).map(move |i| &x[(i * c + ch) * s..(i * c + ch + 1) * s]);
            let mean = planes().flatten().map(|&v| v as f64).sum::<f64>() / n;
            let var = planes().flatten().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
            (mean as f32, var as f32)
        })
        .unzip()
}

/// y = γ·(x − μ)/√(σ² + ε) + β over dim 1 of `x` `[B, C, ...]`, with the batch's own mean
/// μ and biased variance σ² (`mean`, `var`, from [`channel_stats`]); the gradient flows to
/// x through the statistics as well, as in PyTorch's training mode.
pub fn batch_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, mean: Vec<f32>, var: &[f32], eps: f64) -> Result<Tensor> {
    let inv_std = var.iter().map(|&v| (1.0 / (v as f64 + eps).sqrt()) as f32).collect();
    x.contiguous()?.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, BatchNormOp { mean, inv_std })
}

/// TensorFlow's layer norm of `x` `[B, C, ...]`: each batch item normalised to zero mean and
/// unit biased variance over all its values, then y = γ·x̂ + β per channel (`gamma`, `beta`
/// `[C]`), the gradient flowing through the statistics.
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    let x = x.contiguous()?;
    let (b, _, _) = planes(x.layout(), "layer-norm")?;
    let n = x.elem_count() / b.max(1);
    let stats = with_f32([&x], |[v]| item_stats(v, n, eps))?;
    x.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, LayerNormOp { stats })
}

/// Each batch item's mean and 1/√(σ² + ε) (biased variance) over its `n` values of `x`,
/// summed in f64 in order.
fn item_stats(x: &[f32], n: usize, eps: f64) -> Vec<(f32, f32)> {
    x.par_chunks(n.max(1))
        .map(|xi| {
            let mean = xi.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
            let var = xi.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
            (mean as f32, (1.0 / (var + eps).sqrt()) as f32)
        })
        .collect()
}

/// Leaky ReLU: x for x > 0, `slope`·x otherwise (gradient `slope` at 0, as PyTorch's).
pub fn leaky_relu(x: &Tensor, slope: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op1(LeakyOp { slope })
}

/// Plane (batch item `i`, channel `ch`) of `t` `[B, C, s pixels]`.
fn plane(t: &[f32], i: usize, ch: usize, c: usize, s: usize) -> &[f32] {
    &t[(i * c + ch) * s..(i * c + ch + 1) * s]
}

/// (B, C, pixels per plane) of a `[B, C, ...]` layout, for the operation `op`.
fn planes(l: &Layout, op: &str) -> Result<(usize, usize, usize)> {
    match l.dims() {
        [b, c, rest @ ..] => Ok((*b, *c, rest.iter().product())),
        d => candle_core::bail!("{op}: expected [B, C, ...], got {d:?}"),
    }
}

/// y = (x − m)·(k·γ) + β on every plane (batch item i, channel ch) of `x` `[B, C, s pixels]`,
/// with (m, k) = `stats(i, ch)`: the forward pass of both norms.
fn normalise(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    (c, s): (usize, usize),
    stats: impl Fn(usize, usize) -> (f32, f32) + Sync,
) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    y.par_chunks_mut(c * s).zip(x.par_chunks(c * s)).enumerate().for_each(|(i, (yi, xi))| {
        for ch in 0..c {
            let (m, k) = stats(i, ch);
            let (scale, b) = (k * gamma[ch], beta[ch]);
            for (o, &v) in yi[ch * s..(ch + 1) * s].iter_mut().zip(&xi[ch * s..(ch + 1) * s]) {
                *o = (v - m) * scale + b;
            }
        }
    });
    y
}

/// Σ dy and Σ dy·x̂ per channel (the gradients of β and γ), x̂ = (x − m)·k with (m, k) =
/// `stats(i, ch)`, over `x` and `dy` `[B, C, s pixels]`, in f64 in the order batch item,
/// then pixel.
fn channel_sums(
    x: &[f32],
    dy: &[f32],
    (b, c, s): (usize, usize, usize),
    stats: impl Fn(usize, usize) -> (f32, f32) + Sync,
) -> (Vec<f64>, Vec<f64>) {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let (mut sum, mut dot) = (0f64, 0f64);
            for i in 0..b {
                let (m, k) = stats(i, ch);
                for (&d, &v) in plane(dy, i, ch, c, s).iter().zip(plane(x, i, ch, c, s)) {
                    sum += d as f64;
                    dot += d as f64 * ((v - m) * k) as f64;
                }
            }
            (sum, dot)
        })
        .unzip()
}

/// f64 sums as f32.
fn to_f32(v: Vec<f64>) -> Vec<f32> {
    v.into_iter().map(|g| g as f32).collect()
}

/// The operation behind [`batch_norm`]: the batch statistics it normalises with.
struct BatchNormOp {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
}

impl CustomOp3 for BatchNormOp {
    fn name(&self) -> &'static str {
        "batch-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c, s) = planes(l1, self.name())?;
        let (x, gamma, beta) =
            (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?, cpu_f32(s3, l3, self.name())?);
        if gamma.len() != c || beta.len() != c || self.mean.len() != c {
            candle_core::bail!("batch norm: {c} channels, γ {}, β {}", gamma.len(), beta.len());
        }
        let y = normalise(x, gamma, beta, (c, s), |_, ch| (self.mean[ch], self.inv_std[ch]));
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, c, s) = planes(x.layout(), self.name())?;
        let (dx, dgamma, dbeta) = with_f32([x, gamma, grad], |[x, gamma, dy]| {
            let n = (b * s) as f64;
            let (dbeta, dgamma) = channel_sums(x, dy, (b, c, s), |_, ch| (self.mean[ch], self.inv_std[ch]));
            let mut dx = vec![0f32; x.len()];
            dx.par_chunks_mut(c * s).enumerate().for_each(|(i, dxi)| {
                for ch in 0..c {
                    let (m, k) = (self.mean[ch], self.inv_std[ch]);
                    let (mean_dy, mean_dot) = ((dbeta[ch] / n) as f32, (dgamma[ch] / n) as f32);
                    let scale = gamma[ch] * k;
                    for ((o, &d), &v) in
                        dxi[ch * s..(ch + 1) * s].iter_mut().zip(plane(dy, i, ch, c, s)).zip(plane(x, i, ch, c, s))
                    {
                        *o = scale * (d - mean_dy - (v - m) * k * mean_dot);
                    }
                }
            });
            (dx, to_f32(dgamma), to_f32(dbeta))
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dgamma, c, dev)?),
            Some(Tensor::from_vec(dbeta, c, dev)?),
        ))
    }
}

/// The operation behind [`layer_norm`]: each batch item's (mean, 1/√(σ² + ε)).
struct LayerNormOp {
    stats: Vec<(f32, f32)>,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, c, s) = planes(l1, self.name())?;
        let (x, gamma, beta) =
            (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?, cpu_f32(s3, l3, self.name())?);
        if gamma.len() != c || beta.len() != c {
            candle_core::bail!("layer norm: {c} channels, γ {}, β {}", gamma.len(), beta.len());
        }
        let y = normalise(x, gamma, beta, (c, s), |i, _| self.stats[i]);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, c, s) = planes(x.layout(), self.name())?;
        let (dx, dgamma, dbeta) = with_f32([x, gamma, grad], |[x, gamma, dy]| {
            let (dbeta, dgamma) = channel_sums(x, dy, (b, c, s), |i, _| self.stats[i]);
            // Per item, with g = γ·dy: dx = k·(g − mean(g) − x̂·mean(g·x̂)).
            let n = (c * s) as f64;
            let mut dx = vec![0f32; x.len()];
            dx.par_chunks_mut(c * s).enumerate().for_each(|(i, dxi)| {
                let (m, k) = self.stats[i];
                let (mut sum, mut dot) = (0f64, 0f64);
                for (ch, &gc) in gamma.iter().enumerate() {
                    for (&d, &v) in plane(dy, i, ch, c, s).iter().zip(plane(x, i, ch, c, s)) {
                        let g = (gc * d) as f64;
                        sum += g;
                        dot += g * ((v - m) * k) as f64;
                    }
                }
                let (mean_g, mean_dot) = ((sum / n) as f32, (dot / n) as f32);
                for ((ch, &gc), dxc) in gamma.iter().enumerate().zip(dxi.chunks_mut(s)) {
                    for ((o, &d), &v) in dxc.iter_mut().zip(plane(dy, i, ch, c, s)).zip(plane(x, i, ch, c, s)) {
                        *o = k * (gc * d - mean_g - (v - m) * k * mean_dot);
                    }
                }
            });
            (dx, to_f32(dgamma), to_f32(dbeta))
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dgamma, c, dev)?),
            Some(Tensor::from_vec(dbeta, c, dev)?),
        ))
    }
}

/// The operation behind [`leaky_relu`].
struct LeakyOp {
    slope: f32,
}

impl CustomOp1 for LeakyOp {
    fn name(&self) -> &'static str {
        "leaky-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, self.name())?;
        let y = x.iter().map(|&v| if v > 0.0 { v } else { v * self.slope }).collect();
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let dx = with_f32([x, grad], |[x, dy]| {
            x.iter().zip(dy).map(|(&v, &d)| if v > 0.0 { d } else { d * self.slope }).collect::<Vec<f32>>()
        })?;
        Ok(Some(Tensor::from_vec(dx, x.shape(), x.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        values(a).iter().zip(values(b)).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    fn random(dims: &[usize], seed: u64) -> Var {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|_| crate::common::random::standard_normal(&mut rng) as f32 * 1.5 + 0.3).collect();
        Var::from_tensor(&Tensor::from_vec(v, dims, &Device::Cpu).unwrap()).unwrap()
    }

    /// candle's own operations: the reference.
    fn composed_bn(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Tensor {
        let c = x.dims()[1];
        let xc = x.transpose(0, 1).unwrap().flatten_from(1).unwrap();
        let mean = xc.mean_keepdim(1).unwrap();
        let var = xc.broadcast_sub(&mean).unwrap().sqr().unwrap().mean_keepdim(1).unwrap();
        let shape = [1, c, 1, 1];
        let scale = (var + eps)
            .unwrap()
            .sqrt()
            .unwrap()
            .recip()
            .unwrap()
            .reshape(&shape)
            .unwrap()
            .broadcast_mul(&gamma.reshape(&shape).unwrap())
            .unwrap();
        x.broadcast_sub(&mean.reshape(&shape).unwrap())
            .unwrap()
            .broadcast_mul(&scale)
            .unwrap()
            .broadcast_add(&beta.reshape(&shape).unwrap())
            .unwrap()
    }

    #[test]
    fn batch_norm_matches_candles_ops_values_and_gradients() {
        let (x, gamma, beta) = (random(&[5, 3, 4, 6], 1), random(&[3], 2), random(&[3], 3));
        let w = random(&[5, 3, 4, 6], 4); // a loss Σ w·y weighs every output differently
        let (mean, var) = with_f32([x.as_tensor()], |[v]| channel_stats(v, 5, 3, 24)).unwrap();
        let ours = batch_norm(x.as_tensor(), gamma.as_tensor(), beta.as_tensor(), mean, &var, 1e-5).unwrap();
        let reference = composed_bn(x.as_tensor(), gamma.as_tensor(), beta.as_tensor(), 1e-5);
        assert!(max_diff(&ours, &reference) < 1e-5, "values differ by {}", max_diff(&ours, &reference));
        let g1 = (&ours * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&reference * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &gamma, &beta] {
            let (a, b) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
            assert!(max_diff(a, b) < 1e-4, "gradient differs by {}", max_diff(a, b));
        }
    }

    /// candle's own operations (the composed path of `norm::LayerNorm`): the reference.
    fn composed_ln(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Tensor {
        let dims = x.dims().to_vec();
        let flat = x.flatten_from(1).unwrap();
        let centred = flat.broadcast_sub(&flat.mean_keepdim(1).unwrap()).unwrap();
        let inv_std = (centred.sqr().unwrap().mean_keepdim(1).unwrap() + eps).unwrap().sqrt().unwrap().recip().unwrap();
        let normed = centred.broadcast_mul(&inv_std).unwrap().reshape(dims.as_slice()).unwrap();
        let shape = [1, dims[1], 1, 1];
        normed
            .broadcast_mul(&gamma.reshape(&shape).unwrap())
            .unwrap()
            .broadcast_add(&beta.reshape(&shape).unwrap())
            .unwrap()
    }

    #[test]
    fn layer_norm_matches_candles_ops_values_and_gradients() {
        let (x, gamma, beta) = (random(&[3, 4, 5, 6], 7), random(&[4], 8), random(&[4], 9));
        let w = random(&[3, 4, 5, 6], 10); // a loss Σ w·y weighs every output differently
        let ours = layer_norm(x.as_tensor(), gamma.as_tensor(), beta.as_tensor(), 1e-12).unwrap();
        let reference = composed_ln(x.as_tensor(), gamma.as_tensor(), beta.as_tensor(), 1e-12);
        assert!(max_diff(&ours, &reference) < 1e-5, "values differ by {}", max_diff(&ours, &reference));
        let g1 = (&ours * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&reference * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &gamma, &beta] {
            let (a, b) = (g1.get(v.as_tensor()).unwrap(), g2.get(v.as_tensor()).unwrap());
            assert!(max_diff(a, b) < 1e-4, "gradient differs by {}", max_diff(a, b));
        }
    }

    #[test]
    fn layer_norm_rejects_a_channel_count_it_was_not_given() {
        let (x, gamma) = (random(&[2, 3, 4], 11), random(&[4], 12));
        let err = layer_norm(x.as_tensor(), gamma.as_tensor(), gamma.as_tensor(), 1e-5).unwrap_err();
        assert!(err.to_string().contains("layer norm: 3 channels, γ 4, β 4"), "{err}");
    }

    #[test]
    fn leaky_relu_matches_candles_ops_values_and_gradients() {
        let x = random(&[4, 7, 3], 5);
        let ours = leaky_relu(x.as_tensor(), 0.2).unwrap();
        let reference =
            (x.as_tensor().relu().unwrap() - (x.as_tensor().neg().unwrap().relu().unwrap() * 0.2).unwrap()).unwrap();
        assert_eq!(values(&ours), values(&reference));
        let w = random(&[4, 7, 3], 6);
        let g1 = (&ours * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&reference * w.as_tensor()).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(max_diff(g1.get(x.as_tensor()).unwrap(), g2.get(x.as_tensor()).unwrap()) < 1e-6);
    }
}
