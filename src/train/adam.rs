//! Adam (Kingma & Ba), written out so that its state can be saved and restored exactly.
//!
//! The update is PyTorch's `torch.optim.Adam` (single-tensor path, no weight decay, no
//! amsgrad), in f32: m ← β₁m + (1−β₁)g; v ← β₂v + (1−β₂)g²;
//! θ ← θ − (lr / (1−β₁ᵗ))·m / (√v / √(1−β₂ᵗ) + ε).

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
    m: Vec<f32>,
    v: Vec<f32>,
}

/// Adam over every variable of a [`VarMap`], in name order.
pub struct Adam {
    lr: f64,
    step: u64,
    slots: Vec<Slot>,
}

impl Adam {
    /// Adam with learning rate `lr` over the variables of `varmap`, moments zero.
    pub fn new(varmap: &VarMap, lr: f64) -> Self {
        let mut vars: Vec<(String, Var)> =
            varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                let n = var.elem_count();
                Slot { name, var, m: vec![0.0; n], v: vec![0.0; n] }
            })
            .collect();
        Adam { lr, step: 0, slots }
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
        let (b1, b2) = (BETA1 as f32, BETA2 as f32);
        let step_size = (self.lr / (1.0 - BETA1.powi(t))) as f32;
        let bc2_sqrt = (1.0 - BETA2.powi(t)).sqrt() as f32;
        let eps = EPS as f32;
        for slot in &mut self.slots {
            let Some(grad) = grads.get(slot.var.as_tensor()) else { continue };
            let g = grad.flatten_all()?.to_vec1::<f32>()?;
            let mut theta = slot.var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            for k in 0..theta.len() {
                let gk = g[k];
                slot.m[k] += (gk - slot.m[k]) * (1.0 - b1);
                slot.v[k] = slot.v[k] * b2 + (1.0 - b2) * gk * gk;
                let denom = slot.v[k].sqrt() / bc2_sqrt + eps;
                theta[k] -= step_size * slot.m[k] / denom;
            }
            let shape = slot.var.shape().clone();
            slot.var.set(&Tensor::from_vec(theta, shape, slot.var.device())?)?;
        }
        Ok(())
    }

    /// The moments as named tensors, `adam.m.<name>` and `adam.v.<name>`.
    pub fn state_tensors(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out = Vec::with_capacity(2 * self.slots.len());
        for slot in &self.slots {
            let shape = slot.var.shape().clone();
            let dev = slot.var.device();
            out.push((format!("adam.m.{}", slot.name), Tensor::from_slice(&slot.m, shape.clone(), dev)?));
            out.push((format!("adam.v.{}", slot.name), Tensor::from_slice(&slot.v, shape, dev)?));
        }
        Ok(out)
    }

    /// Restores the moments written by [`Adam::state_tensors`] and the update count.
    pub fn load_state(&mut self, tensors: &HashMap<String, Tensor>, steps: u64) -> Result<()> {
        for slot in &mut self.slots {
            for (kind, dst) in [("m", &mut slot.m), ("v", &mut slot.v)] {
                let key = format!("adam.{kind}.{}", slot.name);
                let t = tensors.get(&key).ok_or_else(|| candle_core::Error::Msg(format!("checkpoint lacks {key}")))?;
                let values = t.flatten_all()?.to_vec1::<f32>()?;
                if values.len() != dst.len() {
                    candle_core::bail!("checkpoint {key} has {} values, the model {}", values.len(), dst.len());
                }
                *dst = values;
            }
        }
        self.step = steps;
        Ok(())
    }
}
