//! What scoring writes into a result record: metrics per trial, role and horizon step.

use crate::data::splits::Role;
use serde::{Deserialize, Serialize};

/// Scores of one trial per horizon step (index 0 = t+1); each is the mean over the trial's
/// windows. Metrics not computed for a role are `None`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct StepScores {
    /// Mean absolute error.
    pub mae: Vec<f64>,
    /// Mean absolute error per force axis (x, y, z).
    pub mae_axis: Vec<[f64; 3]>,
    /// PSNR, study convention (peak 255 on [0, 1] data).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub psnr_study: Option<Vec<f64>>,
    /// PSNR, standard convention (peak 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub psnr_standard: Option<Vec<f64>>,
    /// SSIM, study convention (window 32, zero padding).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ssim_study: Option<Vec<f64>>,
    /// SSIM, standard convention (11×11 Gaussian, valid region).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ssim_standard: Option<Vec<f64>>,
}

/// The scores of one trial in one cell.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrialScore {
    /// Trial folder name.
    pub trial: String,
    /// Dataset folder (`train` / `test`).
    pub folder: String,
    /// Object id.
    pub object: u32,
    /// Role in this cell.
    pub role: Role,
    /// Windows scored.
    pub windows: usize,
    /// Scores on the 48 taxels (image models: their predictions downsampled to 4×4).
    pub taxels: StepScores,
    /// Scores on the model's own images (image models only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<StepScores>,
    /// Stochastic models scored on several samples per window: `taxels` and `image` are then
    /// the mean over the samples, and this the best of them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_of: Option<BestOf>,
}

/// Best-of-N scores of a stochastic model, as video-prediction papers report them: per window
/// and space, the sample with the lowest whole-horizon MAE (against the ground truth, so an
/// oracle choice), scored with every metric.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct BestOf {
    /// Samples drawn per window (N > 1).
    pub samples: usize,
    /// On the 48 taxels, the best sample chosen by taxel MAE.
    pub taxels: StepScores,
    /// On the model's images, the best sample chosen by image MAE.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<StepScores>,
}
