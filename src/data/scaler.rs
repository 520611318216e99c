//! Per-channel min-max scaling to [0, 1] (STUDY §2.4), fitted on a chosen set of trials and
//! saved with the results so a run can be replayed.

use super::{ScaledTrial, Trial, TACTILE_DIM};
use serde::{Deserialize, Serialize};

/// Per-channel minima and maxima of the 48 tactile channels and the pose channels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scaler {
    /// Minimum of each tactile channel (axis-major).
    pub tactile_min: Vec<f32>,
    /// Maximum of each tactile channel.
    pub tactile_max: Vec<f32>,
    /// Minimum of each pose channel.
    pub pose_min: Vec<f32>,
    /// Maximum of each pose channel.
    pub pose_max: Vec<f32>,
}

impl Scaler {
    /// Fits minima and maxima over every frame of `trials`. A channel no frame covers (no
    /// trials, or only empty ones) gets min = max = 0. The pose width is the first trial's.
    pub fn fit(trials: &[&Trial]) -> Scaler {
        let pose_dim = trials.first().map_or(0, |t| t.pose_dim);
        let (tactile_min, tactile_max) = min_max(trials.iter().map(|t| t.tactile.as_slice()), TACTILE_DIM);
        let (pose_min, pose_max) = min_max(trials.iter().map(|t| t.pose.as_slice()), pose_dim);
        Scaler { tactile_min, tactile_max, pose_min, pose_max }
    }

    /// Scales a trial: `(v - min) / (max - min)` per channel; a constant channel
    /// (max == min) maps to 0. Values outside the fitted range fall outside [0, 1].
    pub fn apply(&self, t: &Trial) -> ScaledTrial {
        ScaledTrial {
            tactile: scale(&t.tactile, &self.tactile_min, &self.tactile_max),
            pose: scale(&t.pose, &self.pose_min, &self.pose_max),
            pose_dim: t.pose_dim,
        }
    }

    /// Maps normalised tactile values (one or more 48-value frames) back to sensor units.
    pub fn unscale_tactile(&self, normalised: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; normalised.len()];
        self.unscale_tactile_into(normalised, &mut out);
        out
    }

    /// [`Scaler::unscale_tactile`] into `out` (as long as `normalised`).
    pub fn unscale_tactile_into(&self, normalised: &[f32], out: &mut [f32]) {
        for (i, (o, &v)) in out.iter_mut().zip(normalised).enumerate() {
            let c = i % TACTILE_DIM;
            let (lo, hi) = (self.tactile_min[c] as f64, self.tactile_max[c] as f64);
            *o = (v as f64 * (hi - lo) + lo) as f32;
        }
    }

    /// Scales tactile frames (rows of 48) into `out`, as [`Scaler::apply`] does.
    pub fn scale_tactile_into(&self, values: &[f32], out: &mut [f32]) {
        scale_into(values, &self.tactile_min, &self.tactile_max, out);
    }

    /// Scales poses (rows of the pose width) into `out`, as [`Scaler::apply`] does.
    pub fn scale_pose_into(&self, values: &[f32], out: &mut [f32]) {
        scale_into(values, &self.pose_min, &self.pose_max, out);
    }
}

/// Per-channel minimum and maximum of row-major data with `dim` channels.
fn min_max<'a>(data: impl Iterator<Item = &'a [f32]>, dim: usize) -> (Vec<f32>, Vec<f32>) {
    if dim == 0 {
        return (Vec::new(), Vec::new());
    }
    let mut lo = vec![f32::INFINITY; dim];
    let mut hi = vec![f32::NEG_INFINITY; dim];
    for values in data {
        for row in values.chunks_exact(dim) {
            for c in 0..dim {
                lo[c] = lo[c].min(row[c]);
                hi[c] = hi[c].max(row[c]);
            }
        }
    }
    for c in 0..dim {
        if lo[c] > hi[c] {
            (lo[c], hi[c]) = (0.0, 0.0);
        }
    }
    (lo, hi)
}

/// `(v - min) / (max - min)` per channel, computed in f64; 0 for a constant channel.
fn scale(values: &[f32], min: &[f32], max: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0; values.len()];
    scale_into(values, min, max, &mut out);
    out
}

/// [`scale`] into `out`.
fn scale_into(values: &[f32], min: &[f32], max: &[f32], out: &mut [f32]) {
    let dim = min.len();
    for (i, (o, &v)) in out.iter_mut().zip(values).enumerate() {
        let c = i % dim;
        let (lo, hi) = (min[c] as f64, max[c] as f64);
        *o = if hi > lo { ((v as f64 - lo) / (hi - lo)) as f32 } else { 0.0 };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::TrialMeta;

    fn trial(tactile: Vec<f32>, pose: Vec<f32>) -> Trial {
        Trial {
            name: "t".into(),
            folder: "train".into(),
            meta: TrialMeta {
                object_id: 1,
                object_class: "box".into(),
                seen: true,
                dropped: false,
                notes: String::new(),
                frequency_hz: 40.0,
            },
            tactile,
            pose,
            pose_dim: 2,
            marker_z: vec![None; 2],
            raw_frames: 2,
            truncation: None,
        }
    }

    #[test]
    fn fit_apply_unscale() {
        let mut tactile = vec![5.0; 96];
        tactile[0] = 1.0;
        tactile[48] = 3.0;
        let a = trial(tactile, vec![0.0, 1.0, 2.0, 1.0]);
        let s = Scaler::fit(&[&a]);
        assert_eq!((s.tactile_min[0], s.tactile_max[0]), (1.0, 3.0));
        assert_eq!((s.pose_min.clone(), s.pose_max.clone()), (vec![0.0, 1.0], vec![2.0, 1.0]));
        let scaled = s.apply(&a);
        assert_eq!(scaled.tactile[0], 0.0);
        assert_eq!(scaled.tactile[48], 1.0);
        assert_eq!(scaled.tactile[1], 0.0, "a constant channel maps to 0");
        assert_eq!(scaled.pose, vec![0.0, 0.0, 1.0, 0.0]);
        let back = s.unscale_tactile(&scaled.tactile);
        assert_eq!(back[0], 1.0);
        assert_eq!(back[48], 3.0);
    }

    #[test]
    fn fit_on_nothing() {
        let s = Scaler::fit(&[]);
        assert_eq!(s.tactile_min, vec![0.0; TACTILE_DIM]);
        assert!(s.pose_min.is_empty());
    }
}
