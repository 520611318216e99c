//! Pixel-wise metrics (STUDY §6): MAE, MSE and PSNR, accumulated in f64.

/// Smallest RMSE used by [`psnr`]: identical frames score `20·log10(peak / RMSE_FLOOR)`,
/// i.e. 160 dB in the standard convention and ≈ 208.13 dB in the study's, instead of
/// infinity.
pub const RMSE_FLOOR: f64 = 1e-8;

/// Mean absolute error.
///
/// # Panics
/// If the slices differ in length or are empty.
pub fn mae(pred: &[f32], gt: &[f32]) -> f64 {
    mean_of(pred, gt, |d| d.abs())
}

/// Mean squared error.
///
/// # Panics
/// If the slices differ in length or are empty.
pub fn mse(pred: &[f32], gt: &[f32]) -> f64 {
    mean_of(pred, gt, |d| d * d)
}

/// The mean of `f(pred − gt)` over all values, in f64.
fn mean_of(pred: &[f32], gt: &[f32], f: impl Fn(f64) -> f64) -> f64 {
    assert_eq!(pred.len(), gt.len(), "prediction and ground truth differ in length");
    assert!(!pred.is_empty(), "metric of an empty frame");
    let sum: f64 = pred.iter().zip(gt).map(|(&p, &g)| f(p as f64 - g as f64)).sum();
    sum / pred.len() as f64
}

/// The peak of a PSNR on [0, 1] data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PsnrConvention {
    /// The study's: `20·log10(255 / RMSE)` on [0, 1] data, the standard value + 48.13 dB.
    Study,
    /// Peak 1: `20·log10(1 / RMSE)`.
    Standard,
}

impl PsnrConvention {
    /// The peak value of the convention.
    pub fn peak(self) -> f64 {
        match self {
            PsnrConvention::Study => 255.0,
            PsnrConvention::Standard => 1.0,
        }
    }
}

/// PSNR of one frame in dB, with the RMSE floored at [`RMSE_FLOOR`].
///
/// # Panics
/// If the slices differ in length or are empty.
pub fn psnr(pred: &[f32], gt: &[f32], conv: PsnrConvention) -> f64 {
    let rmse = mse(pred, gt).sqrt().max(RMSE_FLOOR);
    20.0 * (conv.peak() / rmse).log10()
}
