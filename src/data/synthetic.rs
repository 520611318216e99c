//! The built-in synthetic dataset: trials with exactly the flat dataset's schema, generated
//! deterministically from [`SyntheticSpec::seed`], for tests, CI and quick runs.
//!
//! The physical story of one trial, sampled at ≈ 40 Hz:
//!
//! 1. The gripper rests pointing down at about (0.5, 0, 0.3) m, closes on a box (the grip
//!    ramps up over ≈ 10 frames) and holds it briefly.
//! 2. It moves through smooth random waypoints (smoother-step segments, so velocity and
//!    acceleration are continuous) and small rotations about the vertical, so the zyx Euler
//!    angle a1 sits near ±180° and wraps. Segment durations follow the trial's speed
//!    (slow, medium, fast), named in the notes.
//! 3. The tactile sensor reads raw counts in the real sensor's ranges (x ≈ 48,800,
//!    y ≈ 16,400, z ≈ 36,500 plus a fixed per-taxel bias): normal force z rises with the
//!    grip and follows the vertical acceleration; shear x and y follow the horizontal
//!    accelerations in the gripper's frame, and y also carries the box's weight. The
//!    response lags the force (first-order, ≈ 2 frames), has per-taxel gains and sensor
//!    noise, and is rounded to integers. Heavier objects press harder.
//! 4. A few slips per trial (none in some), started near acceleration peaks: for 5–15
//!    frames shear drops, and marker 1's z (the box relative to the wrist camera, ≈ 0.18 m)
//!    drifts by 1.5–5 mm and stays there. About 1 trial in 6 ends with the box dropped: a
//!    final large slip, the grip released, and the marker out of view.
//! 5. Marker 1 is missing (`None`) in short runs covering ≈ 9 % of frames.
//!
//! Lengths: each trial has a uniformly drawn length in `round(0.9·frames) ..=
//! round(1.1·frames)` (at least 1). Names are `data_sample_synthetic-NNN`, numbered over
//! train then test, so folder-name order is generation order. Train trials use objects 1, 2,
//! 3 (seen); test trials alternate object 1 (seen) with objects 4 and 5 (novel). Each trial
//! draws from its own ChaCha8 stream (the seed, stream = trial number), so a trial does not
//! depend on the trials before it.

use crate::data::{RawTrial, TrialMeta, TACTILE_DIM, TAXELS};
use crate::spec::SyntheticSpec;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Marker-1 z at rest, metres.
const MARKER_REST_Z: f64 = 0.18;
/// Rest readings of the three axes, counts.
const REST: [f64; 3] = [48_800.0, 16_400.0, 36_500.0];
/// Standard gravity, m/s².
const GRAVITY: f64 = 9.81;
/// Every sixth trial (shifted by the seed) is dropped.
const DROP_EVERY: u64 = 6;
/// Stream of the per-sensor constants (taxel biases and gains), apart from the trials'.
const SENSOR_STREAM: u64 = u64::MAX;

/// Generates the synthetic trials of `spec`: train trials first, then test, each in name
/// order.
pub fn generate(spec: &SyntheticSpec) -> Vec<RawTrial> {
    let sensor = Sensor::new(spec.seed);
    let total = spec.train_trials + spec.test_trials;
    let digits = total.saturating_sub(1).to_string().len().max(3);
    (0..total)
        .map(|g| {
            let (folder, object, seen) = if g < spec.train_trials {
                ("train", 1 + (g % 3) as u32, true)
            } else {
                let j = g - spec.train_trials;
                match j % 4 {
                    0 | 2 => ("test", 1, true),
                    1 => ("test", 4, false),
                    _ => ("test", 5, false),
                }
            };
            let dropped = (g as u64 + spec.seed) % DROP_EVERY == DROP_EVERY - 1;
            let plan = TrialPlan {
                name: format!("data_sample_synthetic-{g:0digits$}"),
                folder,
                object,
                seen,
                dropped,
                nominal_frames: spec.frames,
            };
            let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
            rng.set_stream(g as u64);
            plan.generate(&sensor, &mut rng)
        })
        .collect()
}

/// Fixed properties of the simulated sensor: per-taxel rest bias and gains.
struct Sensor {
    /// Rest bias per taxel and axis, counts.
    bias: [[f64; 3]; TAXELS],
    /// Response gain per taxel and axis (≈ 1, larger near the pad's centre).
    gain: [[f64; 3]; TAXELS],
}

impl Sensor {
    fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(SENSOR_STREAM);
        let mut bias = [[0.0; 3]; TAXELS];
        let mut gain = [[0.0; 3]; TAXELS];
        for k in 0..TAXELS {
            let (r, c) = ((k / 4) as f64 - 1.5, (k % 4) as f64 - 1.5);
            let centre = 1.0 - 0.12 * (r * r + c * c);
            for a in 0..3 {
                bias[k][a] = rng.random_range(-300.0..300.0);
                gain[k][a] = centre * rng.random_range(0.85..1.15);
            }
        }
        Sensor { bias, gain }
    }
}

/// How fast a trial moves.
#[derive(Debug, Clone, Copy)]
enum Speed {
    Slow,
    Medium,
    Fast,
}

impl Speed {
    fn name(self) -> &'static str {
        match self {
            Speed::Slow => "slow",
            Speed::Medium => "medium",
            Speed::Fast => "fast",
        }
    }

    /// Frames per waypoint segment.
    fn segment_frames(self) -> std::ops::Range<usize> {
        match self {
            Speed::Slow => 60..90,
            Speed::Medium => 35..60,
            Speed::Fast => 20..35,
        }
    }
}

/// Mass (kg) of each synthetic object id; heavier boxes press and shear more.
fn object_mass(object: u32) -> f64 {
    match object {
        1 => 0.3,
        2 => 0.5,
        3 => 0.8,
        4 => 0.4,
        _ => 0.65,
    }
}

/// What a trial is, before its random draws.
struct TrialPlan {
    name: String,
    folder: &'static str,
    object: u32,
    seen: bool,
    dropped: bool,
    nominal_frames: usize,
}

/// End-effector motion: position (m) and yaw / tilts (rad) per frame.
struct Motion {
    pos: Vec<[f64; 3]>,
    /// Rotation about world z, then small tilts about world y and x.
    angles: Vec<[f64; 3]>,
}

/// A slip: frames `start .. start + len`, marker drift in metres.
#[derive(Debug, Clone, Copy)]
struct Slip {
    start: usize,
    len: usize,
    drift: f64,
}

impl TrialPlan {
    fn generate(&self, sensor: &Sensor, rng: &mut ChaCha8Rng) -> RawTrial {
        let lo = ((self.nominal_frames as f64 * 0.9).round() as usize).max(1);
        let hi = ((self.nominal_frames as f64 * 1.1).round() as usize).max(lo);
        let n = rng.random_range(lo..=hi);
        let frequency_hz = rng.random_range(38.0..42.0);
        let speed = [Speed::Slow, Speed::Medium, Speed::Fast][rng.random_range(0..3)];
        let grasp = grasp_frame(n, rng);
        let motion = motion(n, grasp + grasp_ramp(n) + 5.min(n / 20), speed, rng);
        let dt = 1.0 / frequency_hz;
        let accel = acceleration(&motion.pos, dt);
        let mut slips = slips(n, grasp + grasp_ramp(n), &accel, rng);
        let drop = self.dropped.then(|| drop_slip(n, rng));
        slips.extend(drop);
        let grip = grip_profile(n, grasp, drop);
        let tactile = tactile(sensor, &motion, &accel, &grip, &slips, object_mass(self.object), rng);
        let marker_z = marker(n, &slips, drop, rng);
        let ee = poses(&motion);
        let notes = notes(speed, &slips, drop.is_some());
        RawTrial {
            name: self.name.clone(),
            folder: self.folder.into(),
            meta: TrialMeta {
                object_id: self.object,
                object_class: "box".into(),
                seen: self.seen,
                dropped: self.dropped,
                notes,
                frequency_hz,
            },
            tactile,
            ee,
            marker_z,
            truncation: None,
        }
    }
}

/// Frame at which the grip starts closing (≈ 3–6 % into the trial).
fn grasp_frame(n: usize, rng: &mut ChaCha8Rng) -> usize {
    let lo = n * 3 / 100 + 1;
    let hi = (n * 6 / 100 + 2).max(lo + 1);
    rng.random_range(lo..hi).min(n.saturating_sub(1))
}

/// Frames the grip takes to close.
fn grasp_ramp(n: usize) -> usize {
    (n / 20).clamp(1, 10)
}

/// `6u⁵ − 15u⁴ + 10u³`: zero velocity and acceleration at both ends.
fn smoother_step(u: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    u * u * u * (u * (u * 6.0 - 15.0) + 10.0)
}

/// The end-effector path: at rest until `start`, then segments between random waypoints.
fn motion(n: usize, start: usize, speed: Speed, rng: &mut ChaCha8Rng) -> Motion {
    let home =
        [0.5 + rng.random_range(-0.02..0.02), rng.random_range(-0.02..0.02), 0.3 + rng.random_range(-0.01..0.01)];
    let home_angles = [rng.random_range(-0.2..0.2), 0.0, 0.0];
    let mut pos = vec![home; n];
    let mut angles = vec![home_angles; n];
    let (mut from, mut from_a) = (home, home_angles);
    let mut t = start;
    while t < n {
        let len = rng.random_range(speed.segment_frames());
        let to =
            [0.5 + rng.random_range(-0.12..0.12), rng.random_range(-0.15..0.15), 0.3 + rng.random_range(-0.06..0.06)];
        let to_a = [rng.random_range(-0.45..0.45), rng.random_range(-0.05..0.05), rng.random_range(-0.05..0.05)];
        for i in t..(t + len).min(n) {
            let s = smoother_step((i - t) as f64 / len as f64);
            pos[i] = std::array::from_fn(|a| from[a] + s * (to[a] - from[a]));
            angles[i] = std::array::from_fn(|a| from_a[a] + s * (to_a[a] - from_a[a]));
        }
        (from, from_a) = (to, to_a);
        t += len;
    }
    Motion { pos, angles }
}

/// Central second differences of the positions (m/s²), zero at the ends.
fn acceleration(pos: &[[f64; 3]], dt: f64) -> Vec<[f64; 3]> {
    let n = pos.len();
    (0..n)
        .map(|i| {
            if i == 0 || i + 1 >= n {
                return [0.0; 3];
            }
            std::array::from_fn(|a| (pos[i + 1][a] - 2.0 * pos[i][a] + pos[i - 1][a]) / (dt * dt))
        })
        .collect()
}

/// Zero to three slips after the grasp, each placed at the strongest horizontal
/// acceleration of a few random candidate frames.
fn slips(n: usize, after: usize, accel: &[[f64; 3]], rng: &mut ChaCha8Rng) -> Vec<Slip> {
    let count = [0, 1, 1, 2, 2, 3][rng.random_range(0..6)];
    let mut out: Vec<Slip> = Vec::new();
    if n < after + 40 {
        return out;
    }
    for _ in 0..count {
        let start = (0..4)
            .map(|_| rng.random_range(after + 5..n - 20))
            .max_by(|&a, &b| horizontal(accel[a]).total_cmp(&horizontal(accel[b])))
            .expect("candidates");
        let len = rng.random_range(5..16);
        let overlaps = out.iter().any(|s| start < s.start + s.len + 5 && s.start < start + len + 5);
        if !overlaps {
            let drift = rng.random_range(0.0015..0.005) * if rng.random_bool(0.8) { 1.0 } else { -1.0 };
            out.push(Slip { start, len, drift });
        }
    }
    out.sort_by_key(|s| s.start);
    out
}

/// Magnitude of the horizontal acceleration.
fn horizontal(a: [f64; 3]) -> f64 {
    a[0].hypot(a[1])
}

/// The final large slip of a dropped trial, in its last 10–25 % of frames.
fn drop_slip(n: usize, rng: &mut ChaCha8Rng) -> Slip {
    let start = n.saturating_sub((n as f64 * rng.random_range(0.10..0.25)).round().max(2.0) as usize);
    let len = n.saturating_sub(start).clamp(1, 12);
    Slip { start, len, drift: rng.random_range(0.02..0.04) }
}

/// Grip closure per frame in [0, 1]: rises at the grasp, released after a drop.
fn grip_profile(n: usize, grasp: usize, drop: Option<Slip>) -> Vec<f64> {
    let ramp = grasp_ramp(n) as f64;
    (0..n)
        .map(|i| {
            let closed = smoother_step((i as f64 - grasp as f64) / ramp);
            match drop {
                Some(d) if i >= d.start => closed * (1.0 - smoother_step((i - d.start) as f64 / d.len as f64)),
                _ => closed,
            }
        })
        .collect()
}

/// How much of the shear a slip leaves at frame `i` (1 outside slips).
fn shear_factor(slips: &[Slip], i: usize) -> f64 {
    slips.iter().filter(|s| i >= s.start && i < s.start + s.len).map(|_| 0.3).fold(1.0, f64::min)
}

/// Normal-force factor at frame `i`: a slip loosens the contact slightly.
fn normal_factor(slips: &[Slip], i: usize) -> f64 {
    if shear_factor(slips, i) < 1.0 {
        0.85
    } else {
        1.0
    }
}

/// Raw tactile rows (taxel-major: x1, y1, z1, x2, …), integer-valued counts.
fn tactile(
    sensor: &Sensor,
    motion: &Motion,
    accel: &[[f64; 3]],
    grip: &[f64],
    slips: &[Slip],
    mass: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    let n = grip.len();
    let trial_offset: [f64; 3] = std::array::from_fn(|_| rng.random_range(-50.0..50.0));
    let grip_counts = rng.random_range(700.0..900.0) * (0.7 + 0.5 * mass);
    let mut state = [0.0f64; 3];
    let mut out = Vec::with_capacity(n * TACTILE_DIM);
    for i in 0..n {
        let yaw = motion.angles[i][0];
        let (s, c) = yaw.sin_cos();
        let a = accel[i];
        let (au, av) = (c * a[0] + s * a[1], -s * a[0] + c * a[1]);
        let shear = shear_factor(slips, i) * grip[i];
        let target = [
            shear * saturate(mass * 400.0 * au, 700.0),
            shear * (250.0 * mass + saturate(mass * 300.0 * av, 400.0)),
            grip[i] * normal_factor(slips, i) * (grip_counts + mass * 2_000.0 * a[2] / GRAVITY),
        ];
        for ax in 0..3 {
            state[ax] += 0.45 * (target[ax] - state[ax]);
        }
        for k in 0..TAXELS {
            for ax in 0..3 {
                let noise = gaussian(rng) * if ax == 2 { 8.0 } else { 5.0 };
                let v = REST[ax] + sensor.bias[k][ax] + trial_offset[ax] + sensor.gain[k][ax] * state[ax] + noise;
                out.push(v.round() as f32);
            }
        }
    }
    out
}

/// `limit · tanh(x / limit)`: linear for small forces, saturating like a friction cone.
fn saturate(x: f64, limit: f64) -> f64 {
    limit * (x / limit).tanh()
}

/// A standard normal draw (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

/// Marker-1 z per frame: rest distance, slip drifts, noise, missing runs, and out of view
/// once a dropped box has fallen.
fn marker(n: usize, slips: &[Slip], drop: Option<Slip>, rng: &mut ChaCha8Rng) -> Vec<Option<f64>> {
    let rest = MARKER_REST_Z + rng.random_range(-0.005..0.005);
    let mut missing_left = 0usize;
    (0..n)
        .map(|i| {
            let drift: f64 = slips
                .iter()
                .map(|s| s.drift * ((i as f64 - s.start as f64 + 1.0) / s.len as f64).clamp(0.0, 1.0))
                .sum();
            let z = rest + drift + 0.0002 * gaussian(rng);
            if missing_left == 0 && rng.random_bool(0.028) {
                missing_left = rng.random_range(1..7);
            }
            let gone = drop.is_some_and(|d| i >= d.start + d.len);
            if missing_left > 0 {
                missing_left -= 1;
                None
            } else if gone {
                None
            } else {
                Some(z)
            }
        })
        .collect()
}

/// Hamilton product of quaternions (x, y, z, w).
fn quat_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// The rotation by `angle` about a unit axis, as a quaternion (x, y, z, w).
fn axis_angle(axis: [f64; 3], angle: f64) -> [f64; 4] {
    let (s, c) = (angle / 2.0).sin_cos();
    [axis[0] * s, axis[1] * s, axis[2] * s, c]
}

/// End-effector rows (position, quaternion x y z w): pointing down (180° about y), then
/// the tilts about world x and y, then the yaw about world z.
fn poses(motion: &Motion) -> Vec<[f64; 7]> {
    let down = axis_angle([0.0, 1.0, 0.0], PI);
    motion
        .pos
        .iter()
        .zip(&motion.angles)
        .map(|(p, &[yaw, tilt_y, tilt_x])| {
            let q = quat_mul(
                axis_angle([0.0, 0.0, 1.0], yaw),
                quat_mul(axis_angle([0.0, 1.0, 0.0], tilt_y), quat_mul(axis_angle([1.0, 0.0, 0.0], tilt_x), down)),
            );
            let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            [p[0], p[1], p[2], q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm]
        })
        .collect()
}

/// The trial's notes, in the spirit of the real ones.
fn notes(speed: Speed, slips: &[Slip], dropped: bool) -> String {
    let small = slips.len() - usize::from(dropped);
    let slip = match small {
        0 => "zero slip".to_string(),
        1 => "one slip".to_string(),
        k => format!("{k} slips"),
    };
    let end = if dropped { ", high slip and drop" } else { "" };
    format!("synthetic {} motion, {slip}{end}", speed.name())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Mean |shear x − rest| over the taxels in frames `range`.
    fn shear(tactile: &[f32], range: std::ops::Range<usize>) -> f64 {
        let first: Vec<f64> = (0..TAXELS).map(|k| tactile[3 * k] as f64).collect();
        let frames = range.len() as f64;
        range
            .flat_map(|f| (0..TAXELS).map(move |k| (f, k)))
            .map(|(f, k)| (tactile[f * TACTILE_DIM + 3 * k] as f64 - first[k]).abs())
            .sum::<f64>()
            / (frames * TAXELS as f64)
    }

    #[test]
    fn a_slip_drops_the_shear() {
        let n = 120;
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let sensor = Sensor::new(1);
        let motion = motion(n, 10, Speed::Fast, &mut rng);
        let accel = acceleration(&motion.pos, 1.0 / 40.0);
        let grip = grip_profile(n, 2, None);
        let slip = Slip { start: 40, len: 30, drift: 0.003 };
        let run = |slips: &[Slip]| {
            let mut rng = ChaCha8Rng::seed_from_u64(2);
            tactile(&sensor, &motion, &accel, &grip, slips, 0.5, &mut rng)
        };
        let (calm, slipping) = (run(&[]), run(&[slip]));
        assert_eq!(calm[..40 * TACTILE_DIM], slipping[..40 * TACTILE_DIM]);
        assert!(shear(&slipping, 45..70) < 0.6 * shear(&calm, 45..70));
    }

    #[test]
    fn euler_a1_of_the_down_pose_is_180_minus_yaw() {
        let motion = Motion { pos: vec![[0.5, 0.0, 0.3]], angles: vec![[0.3, 0.0, 0.0]] };
        let [_, _, _, x, y, z, w] = poses(&motion)[0];
        let a1 = (-(2.0 * (x * y - z * w))).atan2(1.0 - 2.0 * (y * y + z * z));
        assert!((a1 - (PI - 0.3)).abs() < 1e-12);
    }
}
