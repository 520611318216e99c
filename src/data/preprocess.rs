//! Per-trial preprocessing, STUDY §2 steps 1–3: tactile offset, axis-major reordering,
//! end-effector poses with Euler angles, and the moving average that trims the trial ends.
//! Everything is computed in f64 and stored as f32.

use super::{RawTrial, Trial, TACTILE_DIM, TAXELS};
use crate::spec::{Angles, PreprocessSpec};
use std::f64::consts::PI;

/// Values per pose for an angle presentation: 3 positions + 3 angles, or + 3 (sin, cos).
pub fn pose_dim(angles: Angles) -> usize {
    match angles {
        Angles::Wrapped | Angles::Unwrapped => 6,
        Angles::Sincos => 9,
    }
}

/// Turns an aligned raw trial into a preprocessed [`Trial`] (STUDY §2 steps 1–3).
///
/// 1. Offset (when `p.offset`): per axis, the mean of the first frame's 16 taxels truncated
///    toward zero; every taxel is shifted by a constant so its first-frame value equals it.
///    The 48 values are then ordered axis-major: x1..x16, y1..y16, z1..z16.
/// 2. Pose per frame: `[px, py, pz, a1, a2, a3]` with [`quat_to_euler_zyx_deg`];
///    [`Angles::Unwrapped`] unwraps each angle along the (trimmed) trial,
///    [`Angles::Sincos`] gives `[px, py, pz, sin a1, cos a1, sin a2, cos a2, sin a3, cos a3]`.
/// 3. Smoothing (when `p.smoothing`): see [`smoothing_trim`] for the window and the frames
///    dropped; tactile channels are averaged, pose and marker are only trimmed.
pub fn prepare(raw: &RawTrial, p: &PreprocessSpec) -> Trial {
    let n = raw.tactile.len() / TACTILE_DIM;
    let mut tactile = axis_major(&raw.tactile, p.offset);
    let (lo, hi) = if p.smoothing { smoothing_trim(p.smoothing_window) } else { (0, 0) };
    let start = lo.min(n);
    let keep = start..n.saturating_sub(lo).max(start);
    if p.smoothing {
        tactile = moving_average(&tactile, n, lo, hi, keep.clone());
    }
    let pose = poses(&raw.ee[keep.clone()], p.angles);
    Trial {
        name: raw.name.clone(),
        folder: raw.folder.clone(),
        meta: raw.meta.clone(),
        tactile: tactile.iter().map(|&v| v as f32).collect(),
        pose: pose.iter().map(|&v| v as f32).collect(),
        pose_dim: pose_dim(p.angles),
        marker_z: raw.marker_z[keep].to_vec(),
        raw_frames: raw.truncation.map_or(n, |t| t.tactile_rows),
        truncation: raw.truncation,
    }
}

/// The moving-average window of `w` taps, as `(lo, hi)`: the value at frame i is the mean
/// of frames `i - lo ..= i + hi`, with `lo = w / 2` and `hi = w - 1 - lo`, and the first
/// `lo` and the last `lo` frames of the trial are dropped (so every kept value averages `w`
/// real frames). For the study's `w = 6`: frames i-3 ..= i+2, first 3 and last 3 dropped
/// (STUDY §2.3). `w <= 1` leaves the trial unchanged.
pub fn smoothing_trim(w: usize) -> (usize, usize) {
    if w <= 1 {
        return (0, 0);
    }
    let lo = w / 2;
    (lo, w - 1 - lo)
}

/// Frames left after smoothing a trial of `frames` frames with a `w`-tap window.
pub fn smoothed_len(frames: usize, w: usize) -> usize {
    let (lo, _) = smoothing_trim(w);
    frames.saturating_sub(2 * lo)
}

/// Offset (optional) and axis-major reordering of taxel-major rows, in f64.
fn axis_major(tactile: &[f32], offset: bool) -> Vec<f64> {
    let shift = if offset { offsets(tactile) } else { [0.0; TACTILE_DIM] };
    let mut out = Vec::with_capacity(tactile.len());
    for row in tactile.chunks_exact(TACTILE_DIM) {
        axis_major_row(row, &shift, &mut out);
    }
    out
}

/// Appends one taxel-major sensor row, shifted by `shift` (per file column), in axis-major
/// order: x1..x16, y1..y16, z1..z16, in f64.
pub fn axis_major_row(row: &[f32], shift: &[f64; TACTILE_DIM], out: &mut Vec<f64>) {
    for axis in 0..3 {
        for k in 0..TAXELS {
            let c = k * 3 + axis;
            out.push(row[c] as f64 + shift[c]);
        }
    }
}

/// Per file column (taxel-major), the constant that brings the first frame's value to its
/// axis's truncated mean (the offset of step 1; `tactile` starts with the trial's first
/// frame; all zeros when it has none).
pub fn offsets(tactile: &[f32]) -> [f64; TACTILE_DIM] {
    let mut shift = [0.0; TACTILE_DIM];
    let Some(first) = tactile.get(..TACTILE_DIM) else { return shift };
    for axis in 0..3 {
        let mean = (0..TAXELS).map(|k| first[k * 3 + axis] as f64).sum::<f64>() / TAXELS as f64;
        let target = mean.trunc();
        for k in 0..TAXELS {
            shift[k * 3 + axis] = target - first[k * 3 + axis] as f64;
        }
    }
    shift
}

/// Mean over frames `i - lo ..= i + hi` of every channel, for the frames `keep`.
fn moving_average(x: &[f64], n: usize, lo: usize, hi: usize, keep: std::ops::Range<usize>) -> Vec<f64> {
    let taps = (lo + hi + 1) as f64;
    let mut out = Vec::with_capacity(keep.len() * TACTILE_DIM);
    for i in keep {
        debug_assert!(i >= lo && i + hi < n);
        for c in 0..TACTILE_DIM {
            let sum: f64 = (i - lo..=i + hi).map(|j| x[j * TACTILE_DIM + c]).sum();
            out.push(sum / taps);
        }
    }
    out
}

/// Poses, row-major, in the given angle presentation.
fn poses(ee: &[[f64; 7]], angles: Angles) -> Vec<f64> {
    let mut converter = PoseConverter::new(angles);
    let mut out = Vec::with_capacity(ee.len() * pose_dim(angles));
    for e in ee {
        converter.push(e, &mut out);
    }
    out
}

/// Turns end-effector poses into the pose values of step 2, one frame at a time in trial
/// order (causal: [`Angles::Unwrapped`] carries its unwrapping state from frame to frame).
/// Cloning it continues a trial on a copy (for planned poses).
#[derive(Debug, Clone, Copy)]
pub struct PoseConverter {
    angles: Angles,
    unwrap: [Unwrapper; 3],
}

impl PoseConverter {
    /// A converter at the start of a trial.
    pub fn new(angles: Angles) -> Self {
        PoseConverter { angles, unwrap: [Unwrapper::default(); 3] }
    }

    /// Appends the [`pose_dim`] values of the next frame's pose `e` (position, quaternion
    /// x, y, z, w).
    pub fn push(&mut self, e: &[f64; 7], out: &mut Vec<f64>) {
        let mut a = quat_to_euler_zyx_deg([e[3], e[4], e[5], e[6]]);
        if self.angles == Angles::Unwrapped {
            for (v, u) in a.iter_mut().zip(&mut self.unwrap) {
                *v = u.next(*v);
            }
        }
        out.extend_from_slice(&e[..3]);
        match self.angles {
            Angles::Wrapped | Angles::Unwrapped => out.extend_from_slice(&a),
            Angles::Sincos => {
                for v in a {
                    let (s, c) = v.to_radians().sin_cos();
                    out.extend_from_slice(&[s, c]);
                }
            }
        }
    }
}

/// [`unwrap_deg`] one value at a time.
#[derive(Debug, Clone, Copy, Default)]
pub struct Unwrapper {
    previous: Option<f64>,
    correction: f64,
}

impl Unwrapper {
    /// The unwrapped value of the next angle `x` (degrees) of the series.
    pub fn next(&mut self, x: f64) -> f64 {
        let Some(previous) = self.previous else {
            self.previous = Some(x);
            return x;
        };
        let d = x - (previous - self.correction);
        let mut dm = (d + 180.0).rem_euclid(360.0) - 180.0;
        if dm == -180.0 && d > 0.0 {
            dm = 180.0;
        }
        if d.abs() >= 180.0 {
            self.correction += dm - d;
        }
        let y = x + self.correction;
        self.previous = Some(y);
        y
    }
}

/// Unwraps a series of angles in degrees in place, like `numpy.unwrap(x, period=360)`:
/// every jump of 180° or more between neighbours is replaced by its equivalent in
/// [-180, 180) (a jump of exactly +180 stays +180).
pub fn unwrap_deg(x: &mut [f64]) {
    let mut u = Unwrapper::default();
    for v in x {
        *v = u.next(*v);
    }
}

/// Extrinsic z-y-x Euler angles in degrees of a quaternion `[x, y, z, w]` (normalised
/// first), as scipy's `Rotation.from_quat(q).as_euler('zyx', degrees=True)`: the same
/// quaternion-based algorithm (Bernardes & Viollet 2022) and gimbal-lock rule (second angle
/// within 1e-7 rad of ±90°: third angle set to 0). Angles lie in (-180, 180]: where scipy
/// returns exactly -180 this returns +180, the same angle.
pub fn quat_to_euler_zyx_deg(q: [f64; 4]) -> [f64; 3] {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [x, y, z, w] = q.map(|v| v / norm);
    // scipy's permutation for the sequence (i, j, k) = (z, y, x), extrinsic, sign = -1.
    let sign = -1.0;
    let (a, b, c, d) = (w - y, z + x * sign, y + w, x * sign - z);
    let half_sum = b.atan2(a);
    let half_diff = d.atan2(c);
    let mut angles = [0.0, 2.0 * c.hypot(d).atan2(a.hypot(b)), 0.0];
    let eps = 1e-7;
    if angles[1].abs() <= eps {
        angles[0] = 2.0 * half_sum;
    } else if (angles[1] - PI).abs() <= eps {
        angles[0] = -2.0 * half_diff;
    } else {
        angles[0] = half_sum - half_diff;
        angles[2] = (half_sum + half_diff) * sign;
    }
    angles[1] -= PI / 2.0;
    angles.map(|v| wrap_pi(v).to_degrees())
}

/// Wraps an angle in radians into (-π, π].
fn wrap_pi(v: f64) -> f64 {
    if v <= -PI {
        v + 2.0 * PI
    } else if v > PI {
        v - 2.0 * PI
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Golden values from scipy 1.17.1, computed once with:
    ///
    /// ```text
    /// python3 -c "from scipy.spatial.transform import Rotation as R; import numpy as np
    /// for q in QS: print(q, R.from_quat(q).as_euler('zyx', degrees=True).tolist())"
    /// ```
    /// where QS is the list of quaternions below. scipy returns -180.0 for the first angle
    /// of `[0, 0, -1, 0]` and the third of `[0, 1, 0, 0]`; the harness's convention is
    /// (-180, 180], so those expected values read +180 (marked).
    #[allow(clippy::approx_constant)] // inputs pasted as printed by python
    const GOLDEN: &[([f64; 4], [f64; 3])] = &[
        ([0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0]),
        ([0.0, 0.0, 1.0, 0.0], [180.0, 0.0, 0.0]),
        ([0.0, 0.0, -1.0, 0.0], [180.0, 0.0, 0.0]), // scipy: -180
        ([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 180.0]),
        ([0.0, 1.0, 0.0, 0.0], [180.0, 0.0, 180.0]), // scipy: third -180
        (
            [-0.0132141594089, 0.922558626575, -0.385136881992, 0.0195076481111],
            [179.46339240842127, 2.646425589595743, 134.69463780284136],
        ),
        ([0.5, 0.5, 0.5, 0.5], [90.0, 90.0, 0.0]),
        ([0.0, 0.7071067811865475, 0.0, 0.7071067811865476], [0.0, 90.0, 0.0]),
        ([0.0, 0.7071067194798373, 0.0, 0.7071068428932523], [0.0, 89.99999000000001, 0.0]),
        (
            [0.1, 0.706489444943837, 0.2, 0.7077235789366842],
            [101.26965944586189, 82.08553822598734, -77.31619896368896],
        ),
        ([0.7071, 0.0, 0.7071, 0.0001], [89.99594853773034, 89.99189707548095, 89.99594853773034]),
        ([1e-09, 0.999, 1e-09, 0.0447], [-179.99999989020642, 5.1239523406381595, -179.99999989020642]),
        ([2.0, 0.0, 0.0, 2.0], [0.0, 0.0, 90.0]),
        ([0.01, 0.9999, 0.005, -0.003], [-178.85230767635088, -0.3380349895046482, -179.4236039652394]),
        ([0.01, -0.9999, 0.005, 0.003], [178.8523076763509, -0.3380349895046482, 179.42360396523944]),
    ];

    #[test]
    fn euler_matches_scipy() {
        for (q, want) in GOLDEN {
            let got = quat_to_euler_zyx_deg(*q);
            for a in 0..3 {
                assert!((got[a] - want[a]).abs() < 1e-9, "q {q:?}: got {got:?}, want {want:?}");
            }
        }
    }

    #[test]
    fn euler_range_is_half_open() {
        for i in 0..2000 {
            let t = i as f64 * 0.0137;
            let q = [t.sin() * 0.3, t.cos(), (2.0 * t).sin() * 0.2, (3.0 * t).cos() * 0.1];
            for a in quat_to_euler_zyx_deg(q) {
                assert!(a > -180.0 && a <= 180.0, "{a}");
            }
        }
    }

    #[test]
    fn unwrap_like_numpy() {
        // numpy.unwrap([179, -179, -170, 170, 10], period=360) = [179, 181, 190, 170, 10]
        let mut x = [179.0, -179.0, -170.0, 170.0, 10.0];
        unwrap_deg(&mut x);
        assert_eq!(x, [179.0, 181.0, 190.0, 170.0, 10.0]);
        // numpy.unwrap([0, 180, 0, -180], period=360) = [0, 180, 0, -180]
        let mut x = [0.0, 180.0, 0.0, -180.0];
        unwrap_deg(&mut x);
        assert_eq!(x, [0.0, 180.0, 0.0, -180.0]);
        // numpy.unwrap([0, 190, 20], period=360) = [0, -170, -340]
        let mut x = [0.0, 190.0, 20.0];
        unwrap_deg(&mut x);
        assert_eq!(x, [0.0, -170.0, -340.0]);
    }

    /// A trial whose file column c at frame i reads `1000 c + i²`, pose rotating about z.
    fn raw(n: usize) -> RawTrial {
        let tactile = (0..n).flat_map(|i| (0..TACTILE_DIM).map(move |c| (1000 * c + i * i) as f32)).collect();
        let ee = (0..n)
            .map(|i| {
                let half = (170.0 + 5.0 * i as f64).to_radians() / 2.0;
                [i as f64, 0.5, 0.25, 0.0, 0.0, half.sin(), half.cos()]
            })
            .collect();
        RawTrial {
            name: "t".into(),
            folder: "train".into(),
            meta: crate::data::TrialMeta {
                object_id: 1,
                object_class: "box".into(),
                seen: true,
                dropped: false,
                notes: String::new(),
                frequency_hz: 40.0,
            },
            tactile,
            ee,
            marker_z: (0..n).map(|i| (i % 3 != 0).then_some(i as f64)).collect(),
            truncation: None,
        }
    }

    #[test]
    fn prepare_offset_order_smoothing_and_trim() {
        let n = 12;
        let p = PreprocessSpec { offset: false, ..Default::default() };
        let t = prepare(&raw(n), &p);
        assert_eq!((t.len(), t.pose_dim, t.raw_frames), (n - 6, 6, n));
        // Frame 0 of the trial is raw frame 3: mean of raw frames 0..=5 of i².
        let mean_sq = (0..=5).map(|j| (j * j) as f64).sum::<f64>() / 6.0;
        // Axis-major: output channel 16 is y of taxel 1 = file column 1.
        assert_eq!(t.frame(0)[16], (1000.0 + mean_sq) as f32);
        assert_eq!(t.frame(0)[1], (3000.0 + mean_sq) as f32, "x of taxel 2 = file column 3");
        assert_eq!(t.pose[0], 3.0, "pose trimmed, not smoothed");
        assert_eq!(t.marker_z, (3..n - 3).map(|i| (i % 3 != 0).then_some(i as f64)).collect::<Vec<_>>());

        let p = PreprocessSpec { smoothing: false, ..Default::default() };
        let t = prepare(&raw(n), &p);
        assert_eq!(t.len(), n);
        // x axis, first frame: columns 0, 3, .., 45 → mean 22500; y: 23500; z: 24500.
        assert!(t.frame(0)[..16].iter().all(|&v| v == 22500.0));
        assert!(t.frame(0)[32..].iter().all(|&v| v == 24500.0));
        assert_eq!(t.frame(2)[0], 22500.0 + 4.0);
    }

    #[test]
    fn angle_presentations() {
        let n = 6;
        let at = |angles| {
            let p = PreprocessSpec { smoothing: false, angles, ..Default::default() };
            prepare(&raw(n), &p).pose
        };
        let wrapped = at(Angles::Wrapped);
        let yaw: Vec<f32> = (0..n).map(|i| wrapped[i * 6 + 3]).collect();
        assert!((yaw[0] - 170.0).abs() < 1e-4, "{yaw:?}");
        assert!((yaw[3] + 175.0).abs() < 1e-4, "wrapped past 180: {yaw:?}");
        let unwrapped = at(Angles::Unwrapped);
        for i in 0..n {
            assert!((unwrapped[i * 6 + 3] - (170.0 + 5.0 * i as f32)).abs() < 1e-4);
        }
        let sincos = at(Angles::Sincos);
        assert_eq!(sincos.len(), n * 9);
        let a = 185.0f32.to_radians();
        assert!((sincos[3 * 9 + 3] - a.sin()).abs() < 1e-5 && (sincos[3 * 9 + 4] - a.cos()).abs() < 1e-5);
        assert_eq!(sincos[3 * 9], 3.0);
    }

    #[test]
    fn too_short_to_smooth() {
        let t = prepare(&raw(2), &PreprocessSpec::default());
        assert!(t.is_empty() && t.pose.is_empty() && t.marker_z.is_empty());
        assert_eq!(t.raw_frames, 2);
    }

    #[test]
    fn smoothing_rule() {
        assert_eq!(smoothing_trim(6), (3, 2));
        assert_eq!(smoothing_trim(5), (2, 2));
        assert_eq!(smoothing_trim(1), (0, 0));
        assert_eq!(smoothed_len(100, 6), 94);
        assert_eq!(smoothed_len(5, 6), 0);
    }
}
