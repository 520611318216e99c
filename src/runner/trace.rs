//! The trial the figures follow: which test trial of a fold is traced, and a model's
//! predictions on it kept at the table steps.

use crate::data::splits::Fold;
use crate::data::splits::Role;
use crate::data::{Dataset, ScaledTrial, TACTILE_DIM};
use crate::eval::Scored;
use crate::record::{Trace, TraceStep};
use crate::spec::Spec;

/// The test trial whose predictions the figures show: the spec's, else the first novel one.
pub(super) fn trace_trial(spec: &Spec, ds: &Dataset, fold: &Fold) -> anyhow::Result<usize> {
    match &spec.evaluation.trace_trial {
        Some(name) => fold
            .test
            .iter()
            .map(|&(i, _)| i)
            .find(|&i| ds.trials[i].name == *name || format!("{}/{}", ds.trials[i].folder, ds.trials[i].name) == *name)
            .ok_or_else(|| anyhow::anyhow!("evaluation.trace_trial: {name:?} is not a test trial of this study")),
        None => Ok(fold
            .test
            .iter()
            .find(|(_, r)| *r == Role::TestNovel)
            .or(fold.test.first())
            .map(|&(i, _)| i)
            .expect("a fold has test trials")),
    }
}

/// Keeps the predictions `s` on trial `name` at the spec's table steps within the scored
/// horizon `h` (windows `evaluation.test_stride` frames apart).
pub(super) fn make_trace(spec: &Spec, name: &str, trial: &ScaledTrial, s: &Scored, (c, h): (usize, usize)) -> Trace {
    let d = TACTILE_DIM;
    let first = s.starts.first().copied().unwrap_or(0);
    Trace {
        trial: name.to_string(),
        truth: trial.tactile.clone(),
        steps: spec
            .evaluation
            .table_steps
            .iter()
            .filter(|&&k| k <= h)
            .map(|&k| TraceStep {
                step: k,
                first_frame: first + c + k - 1,
                stride: spec.evaluation.test_stride,
                values: (0..s.windows)
                    .flat_map(|w| s.predictions[(w * h + k - 1) * d..(w * h + k) * d].iter().copied())
                    .collect(),
            })
            .collect(),
    }
}
