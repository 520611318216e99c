//! Slip prediction over a study's windows: the samples a forest learns from (a model's
//! predicted frame t+k with its predecessor, or the true frames), the alarms it raises, and
//! the per-trial counts of the score. Alignment as in the module docs of [`crate::slip`].

use super::features::push_features;
use super::forest::{SlipForest, SlipForestParams};
use super::results::{SlipResult, SlipTrace, SlipTrial};
use super::score::SlipCounts;
use crate::data::{splits::Role, TACTILE_DIM};
use crate::eval::Scored;
use crate::spec::{ForestSpec, SlipFeatures};
use linfa::prelude::{Fit, Predict};
use ndarray::{Array1, Array2};

/// Feature rows and slip targets for fitting a forest.
#[derive(Debug, Clone)]
pub struct Samples {
    kind: SlipFeatures,
    features: Vec<f64>,
    targets: Vec<bool>,
}

impl Samples {
    /// An empty set of `kind` features.
    pub fn new(kind: SlipFeatures) -> Self {
        Samples { kind, features: Vec::new(), targets: Vec::new() }
    }

    /// Rows so far.
    pub fn len(&self) -> usize {
        self.targets.len()
    }

    /// Whether no row was added.
    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }

    /// Adds the row of `frame` (with `previous`, the frame before it) labelled `slip`.
    pub fn push(&mut self, frame: &[f32], previous: Option<&[f32]>, slip: bool) {
        push_features(frame, previous, self.kind, &mut self.features);
        self.targets.push(slip);
    }

    /// Fits a forest on the rows.
    pub fn fit(&self, spec: &ForestSpec) -> anyhow::Result<SlipForest> {
        let x = Array2::from_shape_vec((self.len(), self.kind.dim()), self.features.clone())?;
        let dataset = linfa::Dataset::new(x, Array1::from(self.targets.clone()));
        Ok(SlipForestParams(spec.clone()).fit(&dataset)?)
    }

    /// The forest's slip alarm for every row, in order.
    pub fn alarms(&self, forest: &SlipForest) -> anyhow::Result<Vec<bool>> {
        let x = Array2::from_shape_vec((self.len(), self.kind.dim()), self.features.clone())?;
        Ok(forest.predict(&x).to_vec())
    }
}

/// The predicted frame `step` (1-based) of window `w` and the frame before it: the window's
/// own prediction of `step - 1`, or for step 1 the last context frame `last_context`.
///
/// `predictions` is `[windows, horizon, 48]` row-major.
pub fn predicted_pair<'a>(
    predictions: &'a [f32],
    w: usize,
    horizon: usize,
    step: usize,
    last_context: &'a [f32],
) -> (&'a [f32], &'a [f32]) {
    let at = |k: usize| &predictions[(w * horizon + k - 1) * TACTILE_DIM..(w * horizon + k) * TACTILE_DIM];
    (at(step), if step > 1 { at(step - 1) } else { last_context })
}

/// Frame `i` of a trial's row-major taxels.
pub fn frame(tactile: &[f32], i: usize) -> &[f32] {
    &tactile[i * TACTILE_DIM..(i + 1) * TACTILE_DIM]
}

/// One trial's counts: `alarms[i]` is A(first_t + i·stride) for a slip expected `step`
/// frames later.
pub fn count_trial(alarms: &[bool], labels: &[bool], first_t: usize, stride: usize, step: usize) -> SlipCounts {
    let mut counts = SlipCounts::default();
    counts.add_trial_strided(alarms, labels, first_t, stride, step);
    counts
}

impl Samples {
    /// Moves the rows of `other` (of the same feature kind) to the end of `self`.
    pub fn append(&mut self, mut other: Samples) {
        self.features.append(&mut other.features);
        self.targets.append(&mut other.targets);
    }

    /// Rows labelled slip.
    pub fn slip_rows(&self) -> usize {
        self.targets.iter().filter(|t| **t).count()
    }

    /// The feature kind of the rows.
    pub fn kind(&self) -> SlipFeatures {
        self.kind
    }

    /// The feature rows, row-major `len × kind.dim()`.
    pub fn features(&self) -> &[f64] {
        &self.features
    }

    /// The slip target of every row.
    pub fn targets(&self) -> &[bool] {
        &self.targets
    }

    /// Rows from their features (row-major, `kind.dim()` per row) and targets.
    pub fn from_parts(kind: SlipFeatures, features: Vec<f64>, targets: Vec<bool>) -> anyhow::Result<Self> {
        anyhow::ensure!(
            features.len() == targets.len() * kind.dim(),
            "slip samples: {} feature values for {} rows of {}",
            features.len(),
            targets.len(),
            kind.dim()
        );
        Ok(Samples { kind, features, targets })
    }
}

/// One test trial's samples for a forest: row i is the frame expected at
/// `first_t + i·stride + step`.
pub struct TestTrial<'a> {
    /// Index of the trial in the dataset.
    pub index: usize,
    /// Trial folder name.
    pub name: &'a str,
    /// Object id.
    pub object: u32,
    /// Role in the cell.
    pub role: Role,
    /// Frame of the first test time.
    pub first_t: usize,
    /// Frames between consecutive test times (`evaluation.test_stride`).
    pub stride: usize,
    /// One row per test time.
    pub samples: &'a Samples,
    /// The trial's slip labels, every frame.
    pub labels: &'a [bool],
}

/// The forest samples of one test trial: one set of rows per slip horizon, at its test times.
pub struct TestSamples {
    /// Index of the trial in the dataset.
    pub index: usize,
    /// Role in the cell.
    pub role: Role,
    /// Frame of the first test time ([`first_test_time`]).
    pub first_t: usize,
    /// The rows at each slip horizon, in the order of the horizons.
    pub per_step: Vec<Samples>,
}

/// The frame of a trial's first test time: the last context frame of its first window
/// (0 when no window fits).
pub fn first_test_time(starts: &[usize], context: usize) -> usize {
    starts.first().map_or(0, |s0| s0 + context - 1)
}

/// Forest samples of one trial from a model's predictions `s` (of windows `(context,
/// horizon)`): per slip horizon k of `steps`, one row per window (the predicted frame t+k and
/// its predecessor), labelled with the slip of t+k.
pub fn predicted_samples(
    labels: &[bool],
    tactile: &[f32],
    s: &Scored,
    (context, horizon): (usize, usize),
    steps: &[usize],
    kind: SlipFeatures,
) -> Vec<Samples> {
    let mut per_step: Vec<Samples> = steps.iter().map(|_| Samples::new(kind)).collect();
    for (w, &start) in s.starts.iter().enumerate() {
        let t = start + context - 1;
        for (samples, &k) in per_step.iter_mut().zip(steps) {
            let (predicted, previous) = predicted_pair(&s.predictions, w, horizon, k, frame(tactile, t));
            samples.push(predicted, Some(previous), labels[t + k]);
        }
    }
    per_step
}

/// The ground-truth forest's samples of one test trial at slip horizon `k`: one row per
/// window start (the true frame t+k and its predecessor), labelled with the slip of t+k.
pub fn true_samples(
    labels: &[bool],
    tactile: &[f32],
    starts: &[usize],
    context: usize,
    k: usize,
    kind: SlipFeatures,
) -> Samples {
    let mut samples = Samples::new(kind);
    for &start in starts {
        let f = start + context - 1 + k;
        samples.push(frame(tactile, f), Some(frame(tactile, f - 1)), labels[f]);
    }
    samples
}

/// Fits a forest on `train` and scores it on every test trial at `step` frames ahead; keeps
/// the alarms of trial `traced` for the figure. Returns the forest beside its result.
pub fn forest_result(
    step: usize,
    train: &Samples,
    tests: &[TestTrial],
    spec: &ForestSpec,
    traced: usize,
) -> anyhow::Result<(SlipResult, SlipForest)> {
    let t0 = std::time::Instant::now();
    let forest = train.fit(spec)?;
    let fit_s = t0.elapsed().as_secs_f64();
    let mut trials = Vec::with_capacity(tests.len());
    let mut trace = None;
    for t in tests {
        let alarms = if t.samples.is_empty() { Vec::new() } else { t.samples.alarms(&forest)? };
        trials.push(SlipTrial {
            trial: t.name.to_string(),
            object: t.object,
            role: t.role,
            counts: count_trial(&alarms, t.labels, t.first_t, t.stride, step),
        });
        if t.index == traced {
            trace = Some(SlipTrace {
                trial: t.name.to_string(),
                first_t: t.first_t,
                stride: t.stride,
                alarms,
                labels: t.labels.to_vec(),
            });
        }
    }
    Ok((
        SlipResult { horizon: step, samples: train.len(), slip_samples: train.slip_rows(), fit_s, trials, trace },
        forest,
    ))
}
