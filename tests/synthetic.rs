//! The synthetic dataset: deterministic, in the real schema, physically plausible.

use tactile_bench::data::synthetic::generate;
use tactile_bench::data::{RawTrial, TACTILE_DIM};
use tactile_bench::spec::SyntheticSpec;

fn spec(seed: u64) -> SyntheticSpec {
    SyntheticSpec { train_trials: 12, test_trials: 6, frames: 300, seed }
}

/// zyx Euler a1 (degrees) of a quaternion (x, y, z, w): R = Rx(a3)·Ry(a2)·Rz(a1), so
/// a1 = atan2(−R01, R00).
fn a1(e: &[f64; 7]) -> f64 {
    let (x, y, z, w) = (e[3], e[4], e[5], e[6]);
    let r00 = 1.0 - 2.0 * (y * y + z * z);
    let r01 = 2.0 * (x * y - z * w);
    (-r01).atan2(r00).to_degrees()
}

/// Moving average of the present marker values over `w` samples.
fn smoothed_marker(t: &RawTrial, w: usize) -> Vec<f64> {
    let z: Vec<f64> = t.marker_z.iter().flatten().copied().collect();
    z.windows(w).map(|s| s.iter().sum::<f64>() / w as f64).collect()
}

fn range(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::MIN, f64::max) - v.iter().copied().fold(f64::MAX, f64::min)
}

#[test]
fn same_seed_same_data_other_seed_other_data() {
    assert_eq!(generate(&spec(3)), generate(&spec(3)));
    let (a, b) = (generate(&spec(3)), generate(&spec(4)));
    assert_ne!(a[0].tactile, b[0].tactile);
    assert_ne!(a[0].ee, b[0].ee);
}

#[test]
fn trials_do_not_depend_on_later_ones() {
    let small = generate(&SyntheticSpec { train_trials: 2, ..spec(3) });
    assert_eq!(small[..2], generate(&spec(3))[..2]);
}

#[test]
fn folders_names_and_lengths() {
    let s = spec(11);
    let trials = generate(&s);
    assert_eq!(trials.len(), 18);
    assert!(trials[..12].iter().all(|t| t.folder == "train"));
    assert!(trials[12..].iter().all(|t| t.folder == "test"));
    assert_eq!(trials[0].name, "data_sample_synthetic-000");
    assert_eq!(trials[17].name, "data_sample_synthetic-017");
    let names: Vec<_> = trials.iter().map(|t| t.name.clone()).collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(names, sorted);
    for t in &trials {
        let n = t.ee.len();
        assert!((270..=330).contains(&n), "{}: {n} frames", t.name);
        assert_eq!(t.tactile.len(), n * TACTILE_DIM);
        assert_eq!(t.marker_z.len(), n);
        assert!(t.truncation.is_none());
    }
    let lens: std::collections::BTreeSet<_> = trials.iter().map(|t| t.ee.len()).collect();
    assert!(lens.len() > 1, "lengths vary");
}

#[test]
fn objects_seen_and_novel() {
    let trials = generate(&spec(5));
    for t in trials.iter().filter(|t| t.folder == "train") {
        assert!([1, 2, 3].contains(&t.meta.object_id) && t.meta.seen);
    }
    let test: Vec<_> = trials.iter().filter(|t| t.folder == "test").collect();
    for t in &test {
        assert_eq!(t.meta.seen, t.meta.object_id == 1);
        assert!([1, 4, 5].contains(&t.meta.object_id));
    }
    let ids: std::collections::BTreeSet<_> = test.iter().map(|t| t.meta.object_id).collect();
    assert_eq!(ids.into_iter().collect::<Vec<_>>(), vec![1, 4, 5]);
    let two = generate(&SyntheticSpec { train_trials: 1, test_trials: 2, frames: 50, seed: 1 });
    assert!(two[1].meta.seen && !two[2].meta.seen);
    for t in &trials {
        assert_eq!(t.meta.object_class, "box");
        assert!((38.0..42.0).contains(&t.meta.frequency_hz));
        assert!(t.meta.notes.starts_with("synthetic "));
    }
}

#[test]
fn poses_are_unit_quaternions_pointing_down_with_wrapping_a1() {
    let trials = generate(&spec(2));
    let mut wraps = 0;
    for t in &trials {
        for e in &t.ee {
            let norm = (e[3] * e[3] + e[4] * e[4] + e[5] * e[5] + e[6] * e[6]).sqrt();
            assert!((norm - 1.0).abs() < 1e-12);
            assert!((0.3..0.7).contains(&e[0]) && e[1].abs() < 0.2 && (0.2..0.4).contains(&e[2]));
            assert!(a1(e).abs() > 140.0, "{}: a1 = {}", t.name, a1(e));
        }
        let signs: Vec<bool> = t.ee.iter().map(|e| a1(e) > 0.0).collect();
        wraps += signs.windows(2).filter(|w| w[0] != w[1]).count();
    }
    assert!(wraps > 0, "a1 should wrap across ±180°");
}

#[test]
fn tactile_in_sensor_ranges_and_integer_valued() {
    let trials = generate(&spec(9));
    let ranges = [(47_500.0, 50_500.0), (15_700.0, 17_300.0), (35_700.0, 38_500.0)];
    for t in &trials {
        for (i, &v) in t.tactile.iter().enumerate() {
            let (lo, hi) = ranges[i % 3];
            assert!(v >= lo && v <= hi, "{} value {i} = {v}", t.name);
            assert_eq!(v, v.round());
        }
    }
}

#[test]
fn grip_raises_the_normal_force() {
    for t in generate(&spec(4)).iter().filter(|t| !t.meta.dropped) {
        let z_mean = |f: usize| (0..16).map(|k| t.tactile[f * TACTILE_DIM + 3 * k + 2] as f64).sum::<f64>() / 16.0;
        let n = t.ee.len();
        assert!(z_mean(n / 2) - z_mean(0) > 300.0, "{}", t.name);
    }
}

#[test]
fn shear_follows_the_motion() {
    // Mean shear x (relative to the first frame) against the horizontal acceleration along
    // the gripper's x axis, computed from the poses alone.
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for t in generate(&spec(6)).iter().filter(|t| !t.meta.dropped) {
        let dt = 1.0 / t.meta.frequency_hz;
        let shear = |f: usize| (0..16).map(|k| t.tactile[f * TACTILE_DIM + 3 * k] as f64).sum::<f64>() / 16.0;
        for i in 1..t.ee.len() - 1 {
            let acc = |a: usize| (t.ee[i + 1][a] - 2.0 * t.ee[i][a] + t.ee[i - 1][a]) / (dt * dt);
            let yaw = (180.0 - a1(&t.ee[i])).to_radians();
            xs.push(yaw.cos() * acc(0) + yaw.sin() * acc(1));
            ys.push(shear(i) - shear(0));
        }
    }
    let r = pearson(&xs, &ys);
    assert!(r > 0.5, "correlation {r}");
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

#[test]
fn slips_move_the_marker_and_quiet_trials_do_not() {
    let trials = generate(&spec(8));
    let quiet: Vec<_> = trials.iter().filter(|t| t.meta.notes.contains("zero slip")).collect();
    let slipping: Vec<_> = trials.iter().filter(|t| !t.meta.notes.contains("zero slip")).collect();
    assert!(!quiet.is_empty() && !slipping.is_empty());
    for t in quiet.iter().filter(|t| !t.meta.dropped) {
        assert!(range(&smoothed_marker(t, 7)) < 0.001, "{}", t.name);
    }
    for t in &slipping {
        assert!(range(&smoothed_marker(t, 7)) > 0.0012, "{}", t.name);
    }
    for t in &trials {
        let z: Vec<f64> = t.marker_z.iter().flatten().copied().collect();
        assert!(z.iter().all(|z| (0.15..0.23).contains(z)), "{}", t.name);
        assert!(range(&smoothed_marker(t, 7)) < 0.045);
    }
}

#[test]
fn dropped_trials_and_missing_markers() {
    let trials = generate(&spec(1));
    let dropped: Vec<_> = trials.iter().filter(|t| t.meta.dropped).collect();
    assert_eq!(dropped.len(), 3, "1 in 6 of 18");
    for t in &dropped {
        assert!(t.meta.notes.contains("drop"));
        assert!(t.marker_z.last().unwrap().is_none(), "box out of view after the drop");
        let z = smoothed_marker(t, 7);
        assert!(range(&z) > 0.015, "{}: large final slip", t.name);
    }
    let frames: usize = trials.iter().filter(|t| !t.meta.dropped).map(|t| t.ee.len()).sum();
    let missing: usize =
        trials.iter().filter(|t| !t.meta.dropped).map(|t| t.marker_z.iter().filter(|z| z.is_none()).count()).sum();
    let fraction = missing as f64 / frames as f64;
    assert!((0.05..0.14).contains(&fraction), "missing fraction {fraction}");
}

#[test]
fn tiny_trials_do_not_panic() {
    for frames in [1, 2, 5, 19, 40] {
        let t = generate(&SyntheticSpec { train_trials: 6, test_trials: 2, frames, seed: 0 });
        assert!(t.iter().all(|t| !t.ee.is_empty()));
    }
}
