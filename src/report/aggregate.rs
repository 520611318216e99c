//! From per-trial scores to table cells: mean over a group's trials per (model, seed), then
//! mean ± standard deviation over seeds.

use crate::data::splits::Role;
use crate::eval::{StepScores, TrialScore};
use crate::record::{Manifest, ResultRecord};
use std::collections::BTreeMap;

/// A scalar metric of [`StepScores`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Metric {
    /// Mean absolute error.
    Mae,
    /// MAE of one force axis (0 = x, 1 = y, 2 = z).
    MaeAxis(usize),
    /// PSNR, study convention.
    PsnrStudy,
    /// PSNR, peak 1.
    PsnrStandard,
    /// SSIM, study convention.
    SsimStudy,
    /// SSIM, standard convention.
    SsimStandard,
}

impl Metric {
    /// The per-step values of this metric, if computed.
    pub(crate) fn steps(self, s: &StepScores) -> Option<Vec<f64>> {
        match self {
            Metric::Mae => Some(s.mae.clone()),
            Metric::MaeAxis(a) => (!s.mae_axis.is_empty()).then(|| s.mae_axis.iter().map(|v| v[a]).collect()),
            Metric::PsnrStudy => s.psnr_study.clone(),
            Metric::PsnrStandard => s.psnr_standard.clone(),
            Metric::SsimStudy => s.ssim_study.clone(),
            Metric::SsimStandard => s.ssim_standard.clone(),
        }
    }
}

/// Which scores: on taxels (every model) or on the model's own images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Space {
    /// The 48 taxels.
    Taxels,
    /// The model's images.
    Image,
}

/// Which scores of a stochastic model scored on several samples per window.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Draw {
    /// The mean over samples (a deterministic model's only scores).
    Mean,
    /// The best of N samples per window.
    Best,
}

/// Which horizon steps: the trained horizon averaged, every scored step averaged, or one
/// (0-based).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Steps {
    /// Mean over the steps of the model's trained horizon.
    Whole,
    /// Mean over every scored step (past the trained horizon for a model rolled out further
    /// at evaluation, `evaluation.horizon`).
    Extended,
    /// One step, 0-based (t+1 is 0).
    At(usize),
}

/// Mean and spread over seeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stat {
    /// Mean over seeds.
    pub mean: f64,
    /// Sample standard deviation over seeds (0 for one seed).
    pub std: f64,
    /// Number of seeds.
    pub n: usize,
}

/// Every record's trial scores, grouped by model then seed (folds merged).
pub struct Summary<'a> {
    by_model: BTreeMap<String, BTreeMap<u64, Vec<&'a TrialScore>>>,
    /// Trained horizon per model.
    horizon: BTreeMap<String, usize>,
    /// One record per model (for its info), in manifest order.
    pub models: Vec<&'a ResultRecord>,
}

impl<'a> Summary<'a> {
    /// Groups `records` by model and seed.
    pub fn new(manifest: &Manifest, records: &'a [ResultRecord]) -> Self {
        let mut by_model: BTreeMap<String, BTreeMap<u64, Vec<&TrialScore>>> = BTreeMap::new();
        let mut horizon = BTreeMap::new();
        for r in records {
            horizon.insert(r.cell.model.clone(), r.horizon);
            by_model.entry(r.cell.model.clone()).or_default().entry(r.cell.seed).or_default().extend(r.trials.iter());
        }
        let models = manifest.models.iter().filter_map(|m| records.iter().find(|r| &r.cell.model == m)).collect();
        Summary { by_model, horizon, models }
    }

    /// The metric over the trials that `keep` selects, per seed, then over seeds.
    pub fn stat(
        &self,
        model: &str,
        space: Space,
        metric: Metric,
        steps: Steps,
        keep: impl Fn(&TrialScore) -> bool,
    ) -> Option<Stat> {
        self.stat_of(model, Draw::Mean, space, metric, steps, keep)
    }

    /// [`Summary::stat`] of a stochastic model's `draw` (the mean over samples, or the
    /// best of N where the records hold it).
    pub fn stat_of(
        &self,
        model: &str,
        draw: Draw,
        space: Space,
        metric: Metric,
        steps: Steps,
        keep: impl Fn(&TrialScore) -> bool,
    ) -> Option<Stat> {
        let seeds = self.by_model.get(model)?;
        let trained = self.horizon.get(model).copied().unwrap_or(usize::MAX);
        let per_seed: Vec<f64> = seeds
            .values()
            .filter_map(|trials| {
                let values: Vec<f64> = trials
                    .iter()
                    .filter(|t| keep(t))
                    .filter_map(|t| {
                        let scores = match (draw, space) {
                            (Draw::Mean, Space::Taxels) => Some(&t.taxels),
                            (Draw::Mean, Space::Image) => t.image.as_ref(),
                            (Draw::Best, Space::Taxels) => t.best_of.as_ref().map(|b| &b.taxels),
                            (Draw::Best, Space::Image) => t.best_of.as_ref().and_then(|b| b.image.as_ref()),
                        }?;
                        let v = metric.steps(scores)?;
                        match steps {
                            Steps::Whole => {
                                let h = trained.min(v.len());
                                Some(v[..h].iter().sum::<f64>() / h as f64)
                            }
                            Steps::Extended => Some(v.iter().sum::<f64>() / v.len() as f64),
                            Steps::At(i) => v.get(i).copied(),
                        }
                    })
                    .collect();
                (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
            })
            .collect();
        if per_seed.is_empty() {
            return None;
        }
        let n = per_seed.len();
        let mean = per_seed.iter().sum::<f64>() / n as f64;
        let std = if n > 1 {
            (per_seed.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
        } else {
            0.0
        };
        Some(Stat { mean, std, n })
    }

    /// Objects scored in `role`s satisfying `pick`, sorted.
    pub fn objects(&self, pick: impl Fn(Role) -> bool) -> Vec<u32> {
        let mut objects: Vec<u32> = self
            .by_model
            .values()
            .flat_map(|s| s.values().flatten())
            .filter(|t| pick(t.role))
            .map(|t| t.object)
            .collect();
        objects.sort_unstable();
        objects.dedup();
        objects
    }

    /// The most samples per window any of `model`'s trials was scored on (1 without best-of
    /// scores).
    pub fn samples(&self, model: &str) -> usize {
        self.by_model
            .get(model)
            .into_iter()
            .flat_map(|s| s.values().flatten())
            .filter_map(|t| t.best_of.as_ref().map(|b| b.samples))
            .max()
            .unwrap_or(1)
    }

    /// The most seeds any model has.
    pub fn max_seeds(&self) -> usize {
        self.by_model.values().map(|s| s.len()).max().unwrap_or(0)
    }
}
