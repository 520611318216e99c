//! Adam (Kingma & Ba), written out so that its state can be saved and restored exactly.
//!
//! The update is PyTorch's `torch.optim.Adam` (single-tensor path, no weight decay, no
//! amsgrad), in f32: m ← β₁m + (1−β₁)g; v ← β₂v + (1−β₂)g²;
//! θ ← θ − (lr / (1−β₁ᵗ))·m / (√v / √(1−β₂ᵗ) + ε).
//!
//! On the CPU the update is one loop over plain f32 buffers that writes the parameters in
//! place and reads the gradient where it lies (no copies); a variable of at least
//! 4·[`PARALLEL_CHUNK`] values is updated in chunks of that size on rayon's threads. The
//! update is element-wise, so the values do not depend on the thread count. On another device
//! (or with the composed path forced, [`crate::ops::path`]) the moments stay on the
//! device and the same formulas run as tensor operations, so a GPU step copies nothing to the
//! host.

use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, InplaceOp2, Layout, Result, Tensor, Var};
use candle_nn::VarMap;
use rayon::prelude::*;
use std::cell::RefCell;
use std::collections::HashMap;

/// First-moment decay β₁.
pub const BETA1: f64 = 0.9;
/// Second-moment decay β₂.
pub const BETA2: f64 = 0.999;
/// Denominator guard ε.
pub const EPS: f64 = 1e-8;
/// Values per chunk of a CPU update spread over threads. Variables of fewer than
/// `4 · PARALLEL_CHUNK` values are updated on the calling thread: spreading ACTP's small ones
/// over 2 threads made its step slower (58.7 → 77–92 ms), and a first build that chunked from
/// 2 chunks (the MLPs' 230,400-value weights included, beside a lower product-split threshold)
/// made the MLPs' steps slower.
pub const PARALLEL_CHUNK: usize = 1 << 16;

/// One variable and its moments.
struct Slot {
    name: String,
    var: Var,
    moments: Moments,
}

/// The first and second moments of one variable: host buffers for the CPU loop, tensors on
/// the variable's device for the composed update.
enum Moments {
    Host { m: Vec<f32>, v: Vec<f32> },
    Device { m: Tensor, v: Tensor },
}

/// The step's constants: β₁, β₂, lr / (1−β₁ᵗ), √(1−β₂ᵗ), ε.
struct Coefficients {
    b1: f32,
    b2: f32,
    step_size: f32,
    bc2_sqrt: f32,
    eps: f32,
}

impl Coefficients {
    /// The update of the parameters `theta` with their moments `m`, `v` and gradients `g`
    /// (all of one length), as one zipped loop (no bounds checks, so it vectorises).
    fn update(&self, theta: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
        for (((theta, m), v), &g) in theta.iter_mut().zip(m).zip(v).zip(g) {
            *m += (g - *m) * (1.0 - self.b1);
            *v = *v * self.b2 + (1.0 - self.b2) * g * g;
            let denom = v.sqrt() / self.bc2_sqrt + self.eps;
            *theta -= self.step_size * *m / denom;
        }
    }

    /// [`Coefficients::update`], in chunks of [`PARALLEL_CHUNK`] on rayon's threads for a
    /// variable of at least four chunks when rayon has more than one thread.
    fn update_chunked(&self, theta: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
        if theta.len() < 4 * PARALLEL_CHUNK || rayon::current_num_threads() == 1 {
            return self.update(theta, m, v, g);
        }
        let c = PARALLEL_CHUNK;
        theta
            .par_chunks_mut(c)
            .zip(m.par_chunks_mut(c))
            .zip(v.par_chunks_mut(c))
            .zip(g.par_chunks(c))
            .for_each(|(((theta, m), v), g)| self.update(theta, m, v, g));
    }
}

/// The CPU update of one variable as an in-place operation on its storage: the gradient is
/// the operation's second argument, the moments are host buffers.
struct HostUpdate<'a> {
    c: &'a Coefficients,
    moments: RefCell<(&'a mut [f32], &'a mut [f32])>,
}

impl InplaceOp2 for HostUpdate<'_> {
    fn name(&self) -> &'static str {
        "adam-update"
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
        let g = crate::ops::storage::cpu_f32(s2, l2, self.name())?;
        let (CpuStorage::F32(theta), Some((a, b))) = (s1, l1.contiguous_offsets()) else {
            candle_core::bail!("adam-update: contiguous f32 parameters only")
        };
        let theta = &mut theta[a..b];
        let (m, v) = &mut *self.moments.borrow_mut();
        if theta.len() != g.len() || m.len() != g.len() || v.len() != g.len() {
            candle_core::bail!("adam-update: {} parameters, {} gradients, {} moments", theta.len(), g.len(), m.len());
        }
        self.c.update_chunked(theta, m, v, g);
        Ok(())
    }
}

impl Moments {
    /// Zero moments for `var`, where its update runs.
    fn zeros(var: &Var) -> Result<Self> {
        let n = var.elem_count();
        Ok(if crate::ops::path::fast(var.as_tensor()) {
            Moments::Host { m: vec![0.0; n], v: vec![0.0; n] }
        } else {
            Moments::Device { m: var.as_tensor().zeros_like()?, v: var.as_tensor().zeros_like()? }
        })
    }

    /// Updates the moments from `grad` and `var` from them.
    fn update(&mut self, var: &Var, grad: &Tensor, c: &Coefficients) -> Result<()> {
        match self {
            Moments::Host { m, v } => {
                let update = HostUpdate { c, moments: RefCell::new((m, v)) };
                var.as_tensor().inplace_op2(&grad.contiguous()?, &update)
            }
            Moments::Device { m, v } => {
                let grad = grad.to_dtype(m.dtype())?;
                *m = (&*m + ((&grad - &*m)? * f64::from(1.0 - c.b1))?)?;
                *v = ((&*v * f64::from(c.b2))? + (grad.sqr()? * f64::from(1.0 - c.b2))?)?;
                let denom = ((v.sqrt()? / f64::from(c.bc2_sqrt))? + f64::from(c.eps))?;
                var.set(&(var.as_tensor() - ((&*m * f64::from(c.step_size))? / denom)?)?)
            }
        }
    }

    /// The moments as tensors of `shape` on `device`.
    fn tensors(&self, shape: &candle_core::Shape, device: &candle_core::Device) -> Result<(Tensor, Tensor)> {
        match self {
            Moments::Host { m, v } => {
                Ok((Tensor::from_slice(m, shape, device)?, Tensor::from_slice(v, shape, device)?))
            }
            Moments::Device { m, v } => Ok((m.clone(), v.clone())),
        }
    }

    /// Replaces the moments with saved ones (`m`, `v` of the variable's shape).
    fn load(&mut self, m_saved: &Tensor, v_saved: &Tensor) -> Result<()> {
        match self {
            Moments::Host { m, v } => {
                *m = m_saved.flatten_all()?.to_vec1::<f32>()?;
                *v = v_saved.flatten_all()?.to_vec1::<f32>()?;
            }
            Moments::Device { m, v } => {
                *m = m_saved.to_device(m.device())?.to_dtype(m.dtype())?;
                *v = v_saved.to_device(v.device())?.to_dtype(v.dtype())?;
            }
        }
        Ok(())
    }
}

/// Adam over every variable of a [`VarMap`], in name order.
pub struct Adam {
    lr: f64,
    step: u64,
    slots: Vec<Slot>,
}

impl Adam {
    /// Adam with learning rate `lr` over the variables of `varmap`, moments zero.
    pub fn new(varmap: &VarMap, lr: f64) -> Result<Self> {
        let mut vars: Vec<(String, Var)> =
            varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = vars
            .into_iter()
            .map(|(name, var)| Ok(Slot { moments: Moments::zeros(&var)?, name, var }))
            .collect::<Result<_>>()?;
        Ok(Adam { lr, step: 0, slots })
    }

    /// Updates taken so far.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// One update from the gradients of a backward pass. A variable without a gradient is left
    /// unchanged, moments included (as PyTorch does).
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let c = Coefficients {
            b1: BETA1 as f32,
            b2: BETA2 as f32,
            step_size: (self.lr / (1.0 - BETA1.powi(t))) as f32,
            bc2_sqrt: (1.0 - BETA2.powi(t)).sqrt() as f32,
            eps: EPS as f32,
        };
        for slot in &mut self.slots {
            if let Some(grad) = grads.get(slot.var.as_tensor()) {
                slot.moments.update(&slot.var, grad, &c)?;
            }
        }
        Ok(())
    }

    /// The moments as named tensors, `adam.m.<name>` and `adam.v.<name>`.
    pub fn state_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::with_capacity(2 * self.slots.len());
        for slot in &self.slots {
            let (m, v) = slot.moments.tensors(slot.var.shape(), slot.var.device())?;
            out.push((format!("adam.m.{}", slot.name), m));
            out.push((format!("adam.v.{}", slot.name), v));
        }
        Ok(out)
    }

    /// Restores the moments written by [`Adam::state_tensors`] and the update count.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, steps: u64) -> Result<()> {
        for slot in &mut self.slots {
            let [m, v] = ["m", "v"].map(|kind| {
                let key = format!("adam.{kind}.{}", slot.name);
                let t = tensors.get(&key).ok_or_else(|| candle_core::Error::Msg(format!("checkpoint lacks {key}")))?;
                if t.elem_count() != slot.var.elem_count() {
                    candle_core::bail!(
                        "checkpoint {key} has {} values, the model {}",
                        t.elem_count(),
                        slot.var.elem_count()
                    );
                }
                t.reshape(slot.var.shape())
            });
            slot.moments.load(&m?, &v?)?;
        }
        self.step = steps;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// The in-place, chunked CPU update gives the bits of the plain loop over copies, for a
    /// variable below and one above the parallel threshold.
    #[test]
    fn the_in_place_update_equals_the_plain_loop() {
        let varmap = VarMap::new();
        let lens = [("small", 1000), ("large", 5 * PARALLEL_CHUNK + 5)];
        let values = |n: usize, k: f32| (0..n).map(|i| (i as f32 * 0.37 + k).sin()).collect::<Vec<f32>>();
        let mut vars = Vec::new();
        for (name, n) in lens {
            varmap.get(n, name, candle_nn::Init::Const(0.0), DType::F32, &Device::Cpu).unwrap();
            let var = varmap.data().lock().unwrap()[name].clone();
            var.set(&Tensor::from_vec(values(n, 1.0), n, &Device::Cpu).unwrap()).unwrap();
            vars.push((var, n));
        }
        let loss = vars
            .iter()
            .map(|(v, n)| (v.as_tensor() * Tensor::from_vec(values(*n, 2.0), *n, &Device::Cpu).unwrap()).unwrap())
            .map(|t| t.sqr().unwrap().sum_all().unwrap())
            .reduce(|a, b| (a + b).unwrap())
            .unwrap();
        let grads = loss.backward().unwrap();
        let mut adam = Adam::new(&varmap, 1e-2).unwrap();
        let mut expected: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> =
            vars.iter().map(|(v, n)| (v.as_tensor().to_vec1().unwrap(), vec![0.0; *n], vec![0.0; *n])).collect();
        for t in 1..=3 {
            adam.step(&grads).unwrap();
            let c = Coefficients {
                b1: BETA1 as f32,
                b2: BETA2 as f32,
                step_size: (1e-2 / (1.0 - BETA1.powi(t))) as f32,
                bc2_sqrt: (1.0 - BETA2.powi(t)).sqrt() as f32,
                eps: EPS as f32,
            };
            for ((v, _), (theta, m, s)) in vars.iter().zip(&mut expected) {
                let g: Vec<f32> = grads.get(v.as_tensor()).unwrap().to_vec1().unwrap();
                c.update(theta, m, s, &g);
            }
        }
        for ((v, n), (theta, _, _)) in vars.iter().zip(&expected) {
            let got: Vec<f32> = v.as_tensor().to_vec1().unwrap();
            assert_eq!(got.len(), *n);
            assert!(got.iter().zip(theta).all(|(a, b)| a.to_bits() == b.to_bits()), "{n} values differ");
        }
    }
}
