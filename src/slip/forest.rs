//! The slip random forest behind linfa's `Fit` / `Predict` traits.
//!
//! Backend: `biosphere` (chosen by measurement, `results/forest_backends.md`). It grows
//! regression trees on the 0/1 slip target with a fresh feature draw at every split
//! (variance reduction on a 0/1 target is the Gini criterion), so a forest's output is the
//! mean of its trees' leaf slip fractions: [`SlipForest::predict_proba`]. The class is slip
//! when that exceeds 0.5. `class_weight: balanced` is done by replicating every minority-class
//! sample `round(majority / minority)` times before fitting, the integer-weight equivalent of
//! scikit-learn's balanced weights. Trees are seeded from `seed` one by one in order, so the
//! same seed and data give the same forest whatever the thread count. The fitted trees are
//! kept flat ([`Trees`]), which is what predicts and what is saved: predictions equal the
//! biosphere forest's bit for bit.

use biosphere::{MaxFeatures, RandomForest, RandomForestParameters};
use linfa::dataset::{AsSingleTargets, DatasetBase};
use linfa::traits::{Fit, PredictInplace};
use ndarray::{Array1, ArrayBase, Data, Ix2};
use ndarray_biosphere as nd17;

use super::trees::Trees;
use crate::spec::{ClassWeight, FeaturesPerSplit, ForestSpec};

/// Errors of fitting or using a [`SlipForest`].
#[derive(Debug, thiserror::Error)]
pub enum SlipForestError {
    /// An error reported by linfa.
    #[error(transparent)]
    Linfa(#[from] linfa::error::Error),
    /// No training samples.
    #[error("slip forest: no training samples")]
    Empty,
    /// Records and targets disagree in length.
    #[error("slip forest: {records} records but {targets} targets")]
    Mismatch {
        /// Record rows.
        records: usize,
        /// Target values.
        targets: usize,
    },
    /// A feature value is NaN or infinite.
    #[error("slip forest: non-finite feature in sample {0}")]
    NonFinite(usize),
}

/// Unfitted forest: the settings, fitted with [`Fit::fit`].
#[derive(Clone, Debug, PartialEq)]
pub struct SlipForestParams(pub ForestSpec);

/// A fitted slip forest.
#[derive(Debug, Clone, PartialEq)]
pub struct SlipForest {
    trees: Trees,
    n_features: usize,
}

fn backend_params(spec: &ForestSpec) -> RandomForestParameters {
    let max_features = match spec.features_per_split {
        FeaturesPerSplit::Sqrt => MaxFeatures::Sqrt,
        FeaturesPerSplit::All => MaxFeatures::None,
        FeaturesPerSplit::Count(c) => MaxFeatures::Value(c),
    };
    RandomForestParameters::default()
        .with_n_estimators(spec.trees)
        .with_seed(spec.seed)
        .with_max_depth(spec.max_depth)
        .with_max_features(max_features)
        .with_min_samples_split(spec.min_samples_split)
        .with_min_samples_leaf(1)
        .with_n_jobs(Some(-1))
}

/// Row indices to train on: all rows, plus replicas of the minority class when balanced.
fn training_rows(y: &[bool], weight: ClassWeight) -> Vec<usize> {
    let mut rows: Vec<usize> = (0..y.len()).collect();
    let positives = y.iter().filter(|&&v| v).count();
    let negatives = y.len() - positives;
    if weight == ClassWeight::Balanced && positives > 0 && negatives > 0 {
        let minority = positives < negatives;
        let copies = (positives.max(negatives) as f64 / positives.min(negatives) as f64).round() as usize;
        for _ in 1..copies {
            rows.extend((0..y.len()).filter(|&i| y[i] == minority));
        }
    }
    rows
}

impl<D, T> Fit<ArrayBase<D, Ix2>, T, SlipForestError> for SlipForestParams
where
    D: Data<Elem = f64>,
    T: AsSingleTargets<Elem = bool>,
{
    type Object = SlipForest;

    fn fit(&self, dataset: &DatasetBase<ArrayBase<D, Ix2>, T>) -> Result<SlipForest, SlipForestError> {
        let forest = self.fit_backend(dataset)?;
        Ok(SlipForest { trees: Trees::from_forest(&forest), n_features: dataset.records.ncols() })
    }
}

impl SlipForestParams {
    /// The biosphere forest of `dataset` (what [`Fit::fit`] flattens).
    fn fit_backend<D, T>(&self, dataset: &DatasetBase<ArrayBase<D, Ix2>, T>) -> Result<RandomForest, SlipForestError>
    where
        D: Data<Elem = f64>,
        T: AsSingleTargets<Elem = bool>,
    {
        let x = &dataset.records;
        let y = dataset.targets.as_single_targets();
        if x.nrows() != y.len() {
            return Err(SlipForestError::Mismatch { records: x.nrows(), targets: y.len() });
        }
        if x.nrows() == 0 {
            return Err(SlipForestError::Empty);
        }
        if let Some((i, _)) = x.outer_iter().enumerate().find(|(_, r)| r.iter().any(|v| !v.is_finite())) {
            return Err(SlipForestError::NonFinite(i));
        }
        let y: Vec<bool> = y.iter().copied().collect();
        let rows = training_rows(&y, self.0.class_weight);
        let d = x.ncols();
        let mut flat = Vec::with_capacity(rows.len() * d);
        for &r in &rows {
            flat.extend(x.row(r).iter().copied());
        }
        let xs = nd17::Array2::from_shape_vec((rows.len(), d), flat).expect("rows × d values");
        let ys = nd17::Array1::from_iter(rows.iter().map(|&r| if y[r] { 1.0 } else { 0.0 }));
        let mut forest = RandomForest::new(backend_params(&self.0));
        forest.fit(&xs.view(), &ys.view());
        Ok(forest)
    }
}

impl SlipForest {
    /// A forest from its trees over `n_features` features (a saved forest, [`super::store`]).
    pub fn from_trees(trees: Trees, n_features: usize) -> Self {
        SlipForest { trees, n_features }
    }

    /// The trees.
    pub fn trees(&self) -> &Trees {
        &self.trees
    }

    /// Number of features per sample the forest was fitted on.
    pub fn n_features(&self) -> usize {
        self.n_features
    }

    /// Slip probability per row (mean over trees of the leaf's slip fraction).
    ///
    /// # Panics
    /// When the rows do not have [`Self::n_features`] columns.
    pub fn predict_proba<D: Data<Elem = f64>>(&self, x: &ArrayBase<D, Ix2>) -> Array1<f64> {
        assert_eq!(x.ncols(), self.n_features, "slip forest: fitted on {} features", self.n_features);
        Array1::from_iter(
            x.outer_iter().map(|row| self.trees.proba(row.as_standard_layout().as_slice().expect("standard layout"))),
        )
    }

    /// Slip probability of one sample (the control step's single-frame call).
    ///
    /// # Panics
    /// When `features` does not have [`Self::n_features`] values.
    pub fn proba_one(&self, features: &[f64]) -> f64 {
        assert_eq!(features.len(), self.n_features, "slip forest: fitted on {} features", self.n_features);
        self.trees.proba(features)
    }

    /// Slip probability of every row of `features` (row-major, [`Self::n_features`] per
    /// row) into `out` (one value per row).
    ///
    /// # Panics
    /// When the lengths do not fit.
    pub fn proba_rows(&self, features: &[f64], out: &mut [f64]) {
        let rows = out.len();
        assert_eq!(features.len(), rows * self.n_features, "slip forest: fitted on {} features", self.n_features);
        for (o, row) in out.iter_mut().zip(features.chunks_exact(self.n_features)) {
            *o = self.trees.proba(row);
        }
    }

    /// Slip (true) or not for one sample.
    pub fn predict_one(&self, features: &[f64]) -> bool {
        self.proba_one(features) > 0.5
    }
}

impl<D: Data<Elem = f64>> PredictInplace<ArrayBase<D, Ix2>, Array1<bool>> for SlipForest {
    fn predict_inplace(&self, x: &ArrayBase<D, Ix2>, y: &mut Array1<bool>) {
        assert_eq!(x.nrows(), y.len(), "slip forest: one target per record");
        for (t, p) in y.iter_mut().zip(self.predict_proba(x)) {
            *t = p > 0.5;
        }
    }

    fn default_target(&self, x: &ArrayBase<D, Ix2>) -> Array1<bool> {
        Array1::from_elem(x.nrows(), false)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;
    use rand::{RngExt, SeedableRng};

    /// Features on a coarse grid (ties between samples, as sensor counts give) and a noisy
    /// slip target; `rows` samples of `d` features.
    fn dataset(rows: usize, d: usize, seed: u64) -> DatasetBase<Array2<f64>, Array1<bool>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let x = Array2::from_shape_fn((rows, d), |_| (rng.random::<f64>() * 20.0).round() / 20.0);
        let y = Array1::from_iter(x.outer_iter().map(|r| r[0] + r[1] > 1.0 || r[2] > 0.95));
        DatasetBase::new(x, y)
    }

    #[test]
    fn flat_trees_predict_bit_for_bit_what_the_biosphere_forest_predicts() {
        for spec in [
            ForestSpec::default(),
            ForestSpec {
                max_depth: Some(4),
                features_per_split: FeaturesPerSplit::All,
                class_weight: ClassWeight::Balanced,
                ..ForestSpec::default()
            },
        ] {
            let params = SlipForestParams(ForestSpec { trees: 30, ..spec });
            let train = dataset(400, 12, 1);
            let backend = params.fit_backend(&train).unwrap();
            let forest = params.fit(&train).unwrap();
            for x in [train.records, dataset(300, 12, 2).records] {
                let xs = nd17::Array2::from_shape_vec(x.dim(), x.iter().copied().collect()).unwrap();
                let expected: Vec<u64> = backend.predict(&xs.view()).iter().map(|p| p.to_bits()).collect();
                let got: Vec<u64> = forest.predict_proba(&x).iter().map(|p| p.to_bits()).collect();
                assert_eq!(got, expected);
            }
        }
    }
}
