//! What the cells of a study share once they compute: the plan, each fold's scaled trials,
//! the slip labels of every trial, and the scores of cells evaluated earlier in the process.

use super::plan::Plan;
use crate::data::scaler::Scaler;
use crate::data::splits::Fold;
use crate::data::{Dataset, ScaledTrial, Trial};
use crate::eval::Scored;
use crate::spec::{ScalerFit, Spec};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// What every cell of one run shares.
pub(super) struct Study<'a> {
    /// The plan.
    pub(super) plan: Plan<'a>,
    /// The spec's hash, for records and the manifest.
    pub(super) spec_hash: String,
    /// Per fold of the plan, in its order: the fold's scaler and every trial scaled with it.
    scaled: Vec<(Scaler, Vec<ScaledTrial>)>,
    /// Slip labels of every trial (empty when slip prediction is off).
    pub(super) labels: Vec<Vec<bool>>,
    /// Cells evaluated earlier in this process (a sweep), if they are kept.
    pub(super) scores: Option<&'a ScoreCache>,
}

impl<'a> Study<'a> {
    /// Scales the trials of every fold of `plan` and labels their slip; `scores`: the cells
    /// evaluated earlier, to be reused.
    pub(super) fn new(plan: Plan<'a>, scores: Option<&'a ScoreCache>) -> Self {
        let (spec, ds) = (plan.spec, plan.ds);
        let scaled = plan.folds.iter().map(|f| scale(spec, ds, f)).collect();
        let labels = if spec.slip.enabled {
            ds.trials.iter().map(|t| crate::slip::slip_labels(&t.marker_z, &spec.slip).labels).collect()
        } else {
            Vec::new()
        };
        Study { spec_hash: spec.hash(), plan, scaled, labels, scores }
    }

    /// The scaler of `fold` (one of the plan's) and every trial scaled with it.
    pub(super) fn scaled(&self, fold: &Fold) -> (&Scaler, &[ScaledTrial]) {
        let i = self.plan.folds.iter().position(|f| std::ptr::eq(f, fold)).expect("a fold of the plan");
        let (scaler, trials) = &self.scaled[i];
        (scaler, trials)
    }
}

/// Fits the fold's scaler (on its train trials, or on all of its trials) and scales every
/// trial of the dataset with it.
pub(super) fn scale(spec: &Spec, ds: &Dataset, fold: &Fold) -> (Scaler, Vec<ScaledTrial>) {
    let fit_on: Vec<usize> = match spec.preprocess.scaler_fit {
        ScalerFit::Train => fold.train.clone(),
        ScalerFit::All => fold.scored().into_iter().map(|(i, _)| i).collect(),
    };
    let refs: Vec<&Trial> = fit_on.iter().map(|&i| &ds.trials[i]).collect();
    let scaler = Scaler::fit(&refs);
    let scaled = ds.trials.iter().map(|t| scaler.apply(t)).collect();
    (scaler, scaled)
}

/// Predictions and scores of the cells evaluated so far in this process, by their training
/// key and evaluation settings, so that the label settings of a sweep score each cell's
/// predictions without evaluating it again (the same numbers: evaluation is deterministic).
#[derive(Default)]
pub(super) struct ScoreCache(Mutex<HashMap<String, Arc<Vec<Scored>>>>);

impl ScoreCache {
    /// The scores under `key`, computing them with `score` the first time.
    pub(super) fn get_or(
        &self,
        key: String,
        score: impl FnOnce() -> anyhow::Result<Vec<Scored>>,
    ) -> anyhow::Result<Arc<Vec<Scored>>> {
        if let Some(hit) = self.0.lock().unwrap_or_else(|e| e.into_inner()).get(&key) {
            return Ok(hit.clone());
        }
        let scored = Arc::new(score()?);
        self.0.lock().unwrap_or_else(|e| e.into_inner()).insert(key, scored.clone());
        Ok(scored)
    }
}
