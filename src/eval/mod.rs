//! Evaluation (STUDY §6): metrics per trial and horizon step.

pub mod metrics;
pub mod ssim;
