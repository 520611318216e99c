//! Causal preprocessing of a raw sensor stream: the steps of
//! [`crate::data::preprocess::prepare`] and the scaler, one raw frame at a time, giving the
//! same values as the batch pipeline.
//!
//! - **Offset**: taken from the first raw frame of the stream, as the batch step takes it from
//!   the trial's first frame (causal).
//! - **Angles**: per frame; `unwrapped` carries its unwrapping state along the stream (causal).
//! - **Smoothing** is centred in the batch pipeline (the value of frame i averages raw frames
//!   i−lo ..= i+hi, [`smoothing_trim`]), so it is not causal. Streaming computes exactly the
//!   same value, late: preprocessed frame i is emitted when raw frame i+lo+hi arrives, i.e.
//!   [`StreamPreprocessor::delay`] = `hi` raw frames after the raw frame it is centred on (2
//!   frames, 50 ms at 40 Hz, for the study's 6 taps). Its pose is the raw pose of frame i+lo,
//!   as in the batch (poses are trimmed, not smoothed). Without smoothing the delay is 0.

use crate::data::preprocess::{axis_major_row, offsets, pose_dim, smoothing_trim, PoseConverter};
use crate::data::scaler::Scaler;
use crate::data::TACTILE_DIM;
use crate::spec::PreprocessSpec;
use std::collections::VecDeque;

/// Raw stream → preprocessed, scaled frames and poses (see the module docs).
pub struct StreamPreprocessor {
    spec: PreprocessSpec,
    scaler: Scaler,
    /// Smoothing taps before and after the centre frame.
    lo: usize,
    hi: usize,
    shift: Option<[f64; TACTILE_DIM]>,
    /// The last lo + hi + 1 axis-major rows.
    rows: VecDeque<Vec<f64>>,
    /// The last hi + 1 raw poses (the front is the pose of the next emitted frame).
    poses: VecDeque<[f64; 7]>,
    converter: PoseConverter,
    values: Vec<f64>,
    staged: Vec<f32>,
    raw_frames: usize,
    emitted: usize,
}

impl StreamPreprocessor {
    /// A preprocessor with the run's settings and scaler.
    pub fn new(spec: &PreprocessSpec, scaler: Scaler) -> anyhow::Result<Self> {
        let p = pose_dim(spec.angles);
        anyhow::ensure!(
            scaler.tactile_min.len() == TACTILE_DIM && scaler.pose_min.len() == p,
            "scaler has {} tactile and {} pose channels; the preprocessing gives {TACTILE_DIM} and {p}",
            scaler.tactile_min.len(),
            scaler.pose_min.len()
        );
        let (lo, hi) = if spec.smoothing { smoothing_trim(spec.smoothing_window) } else { (0, 0) };
        Ok(StreamPreprocessor {
            spec: spec.clone(),
            scaler,
            lo,
            hi,
            shift: None,
            rows: VecDeque::new(),
            poses: VecDeque::new(),
            converter: PoseConverter::new(spec.angles),
            values: Vec::with_capacity(TACTILE_DIM),
            staged: vec![0.0; TACTILE_DIM.max(p)],
            raw_frames: 0,
            emitted: 0,
        })
    }

    /// Values per preprocessed pose.
    pub fn pose_len(&self) -> usize {
        pose_dim(self.spec.angles)
    }

    /// Raw frames between the raw frame a preprocessed frame is centred on and the raw frame
    /// whose arrival emits it.
    pub fn delay(&self) -> usize {
        self.hi
    }

    /// The scaler.
    pub fn scaler(&self) -> &Scaler {
        &self.scaler
    }

    /// The offset of every file column (zeros before the first frame or without `offset`).
    pub fn shift(&self) -> [f64; TACTILE_DIM] {
        self.shift.unwrap_or([0.0; TACTILE_DIM])
    }

    /// Index (in the preprocessed trial) of the next frame [`Self::push`] emits.
    pub fn next_index(&self) -> usize {
        self.emitted
    }

    /// Feeds raw frame (48 values in the file's taxel-major order) and its end-effector pose
    /// (position, quaternion x, y, z, w). When a preprocessed frame is complete, writes it
    /// (scaled, axis-major) to `frame` and its scaled pose to `pose` and returns true.
    pub fn push(&mut self, raw: &[f32], ee: &[f64; 7], frame: &mut [f32], pose: &mut [f32]) -> anyhow::Result<bool> {
        anyhow::ensure!(
            raw.len() == TACTILE_DIM,
            "streaming: a raw sensor frame has {TACTILE_DIM} values, got {}",
            raw.len()
        );
        anyhow::ensure!(
            raw.iter().all(|v| v.is_finite()) && ee.iter().all(|v| v.is_finite()),
            "streaming: raw frame {} is not finite",
            self.raw_frames
        );
        let shift = *self.shift.get_or_insert_with(|| if self.spec.offset { offsets(raw) } else { [0.0; TACTILE_DIM] });
        let mut row = if self.rows.len() > self.lo + self.hi {
            self.rows.pop_front().expect("full ring")
        } else {
            Vec::with_capacity(TACTILE_DIM)
        };
        row.clear();
        axis_major_row(raw, &shift, &mut row);
        self.rows.push_back(row);
        self.poses.push_back(*ee);
        if self.poses.len() > self.hi + 1 {
            self.poses.pop_front();
        }
        self.raw_frames += 1;
        // Batch drops the first lo raw frames; frame i is centred on raw i+lo.
        if self.raw_frames < self.lo + self.hi + 1 {
            return Ok(false);
        }
        let staged = &mut self.staged[..TACTILE_DIM];
        if self.spec.smoothing {
            let taps = (self.lo + self.hi + 1) as f64;
            for (c, v) in staged.iter_mut().enumerate() {
                let sum: f64 = self.rows.iter().map(|r| r[c]).sum();
                *v = (sum / taps) as f32;
            }
        } else {
            for (v, &x) in staged.iter_mut().zip(&self.rows[0]) {
                *v = x as f32;
            }
        }
        self.scaler.scale_tactile_into(staged, frame);
        let front = self.poses[0];
        let mut converter = self.converter;
        self.scaled_pose(&mut converter, &front, pose);
        self.converter = converter;
        self.emitted += 1;
        Ok(true)
    }

    /// The scaled poses of the h frames after the last emitted one, from the raw poses
    /// already received after it and then `planned` (raw poses of the next raw frames; the
    /// first `h − delay` are read), into `out` (`[h, P]`).
    pub fn planned(&mut self, planned: &[[f64; 7]], h: usize, out: &mut [f32]) -> anyhow::Result<()> {
        let known = self.poses.len().saturating_sub(1);
        anyhow::ensure!(
            known + planned.len() >= h,
            "streaming: {h} poses ahead are needed; {known} are known and {} planned were given",
            planned.len()
        );
        let p = self.pose_len();
        let mut converter = self.converter;
        for k in 0..h {
            let ee = if k < known { self.poses[k + 1] } else { planned[k - known] };
            self.scaled_pose(&mut converter, &ee, &mut out[k * p..(k + 1) * p]);
        }
        Ok(())
    }

    /// One pose through `converter` and the scaler into `out`.
    fn scaled_pose(&mut self, converter: &mut PoseConverter, ee: &[f64; 7], out: &mut [f32]) {
        let p = self.pose_len();
        self.values.clear();
        converter.push(ee, &mut self.values);
        let staged = &mut self.staged[..p];
        for (s, &v) in staged.iter_mut().zip(&self.values) {
            *s = v as f32;
        }
        self.scaler.scale_pose_into(staged, out);
    }

    /// Forgets the stream (a new trial: a new offset, smoothing and unwrapping from scratch).
    pub fn reset(&mut self) {
        self.shift = None;
        self.rows.clear();
        self.poses.clear();
        self.converter = PoseConverter::new(self.spec.angles);
        self.raw_frames = 0;
        self.emitted = 0;
    }
}
