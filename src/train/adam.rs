//! Adam (Kingma & Ba), written out so that its state can be saved and restored exactly.
//!
//! The update is PyTorch's `torch.optim.Adam` (single-tensor path, no weight decay, no
//! amsgrad), in f32: m ← β₁m + (1−β₁)g; v ← β₂v + (1−β₂)g²;
//! θ ← θ − (lr / (1−β₁ᵗ))·m / (√v / √(1−β₂ᵗ) + ε).
//!
//! On the CPU the update is one loop over plain f32 buffers, on the calling thread (spread
//! over 2 threads it made ACTP's step slower, 58.7 → 77–92 ms); on another device (or with the
//! composed path forced, [`crate::models::op_path`]) the moments stay on the device and the
//! same formulas run as tensor operations, so a GPU step copies nothing to the host.

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;
use std::collections::HashMap;

/// First-moment decay β₁.
pub const BETA1: f64 = 0.9;
/// Second-moment decay β₂.
pub const BETA2: f64 = 0.999;
/// Denominator guard ε.
pub const EPS: f64 = 1e-8;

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
}

impl Moments {
    /// Zero moments for `var`, where its update runs.
    fn zeros(var: &Var) -> Result<Self> {
        let n = var.elem_count();
        Ok(if crate::models::op_path::fast(var.as_tensor()) {
            Moments::Host { m: vec![0.0; n], v: vec![0.0; n] }
        } else {
            Moments::Device { m: var.as_tensor().zeros_like()?, v: var.as_tensor().zeros_like()? }
        })
    }

    /// Updates the moments from `grad` and `var` from them.
    fn update(&mut self, var: &Var, grad: &Tensor, c: &Coefficients) -> Result<()> {
        match self {
            Moments::Host { m, v } => {
                let g = grad.flatten_all()?.to_vec1::<f32>()?;
                let mut theta = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
                c.update(&mut theta, m, v, &g);
                var.set(&Tensor::from_vec(theta, var.shape().clone(), var.device())?)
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
