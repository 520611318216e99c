//! The training losses of STUDY §5, over the h horizon predictions.

use crate::spec::LossKind;
use candle_core::{Result, Tensor};

/// The loss `kind` between predictions and ground truth, both `[B, h, ...]`; a scalar.
///
/// - `Mse`: mean of (pred − gt)² over every element.
/// - `L1`: mean of |pred − gt| over every element.
/// - `WeightedL1`: (1/h)·Σ_t γ_t·L1(pred_t, gt_t), L1 per horizon step t as the mean over the
///   batch and the frame, γ = linspace(0, 1, h) (γ_0 = 0, γ_{h-1} = 1; with h = 1, γ = `[0]`,
///   as numpy and torch give, so the loss is 0).
pub fn horizon_loss(kind: LossKind, pred: &Tensor, target: &Tensor) -> Result<Tensor> {
    if pred.dims() != target.dims() {
        candle_core::bail!("loss: prediction {:?} and target {:?} differ in shape", pred.dims(), target.dims());
    }
    let diff = (pred - target)?;
    match kind {
        LossKind::Mse => diff.sqr()?.mean_all(),
        LossKind::L1 => diff.abs()?.mean_all(),
        LossKind::WeightedL1 => {
            let dims = pred.dims();
            if dims.len() < 2 {
                candle_core::bail!("weighted L1 needs [B, h, ...] tensors, got {dims:?}");
            }
            let (b, h) = (dims[0], dims[1]);
            let per_step = diff.abs()?.reshape((b, h, ()))?.mean(2)?.mean(0)?;
            let gamma = linspace01(h);
            let gamma = Tensor::from_vec(gamma, h, pred.device())?.to_dtype(pred.dtype())?;
            (per_step * gamma)?.sum_all()? / h as f64
        }
    }
}

/// linspace(0, 1, n) as numpy computes it: i·(1/(n−1)), the last value exactly 1.
fn linspace01(n: usize) -> Vec<f32> {
    match n {
        0 => Vec::new(),
        1 => vec![0.0],
        _ => {
            let step = 1.0 / (n - 1) as f64;
            (0..n).map(|i| if i + 1 == n { 1.0 } else { (i as f64 * step) as f32 }).collect()
        }
    }
}
