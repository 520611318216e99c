//! Slip labels (STUDY §3): the detector on hand-built series, the spec, and — with
//! `TACTILE_DATA` set — the calibration of the defaults on the train split and the sanity
//! anchors from the trial notes.

mod slip_data;

use tactile_bench::slip::{
    calibrate, slip_labels, summarize, Sided, SlipDuration, SlipLabels, SlipSpec, TrialLabelInfo,
};

fn spec(k: f64, h: f64, reset: f64) -> SlipSpec {
    SlipSpec { drift_k: k, threshold_h: h, reset_level: reset, ..SlipSpec::default() }
}

fn seen(z: &[f64]) -> Vec<Option<f64>> {
    z.iter().map(|&v| Some(v)).collect()
}

#[test]
fn missing_frames_carry_the_last_value_forward() {
    let z = [None, None, Some(0.2), None, Some(0.3), None];
    let l = slip_labels(&z, &SlipSpec::default());
    assert_eq!(l.z_filled, vec![0.2, 0.2, 0.2, 0.2, 0.3, 0.3]);
    assert_eq!(l.missing, 4);
    assert!(!l.never_seen());
}

#[test]
fn a_trial_without_marker_is_all_no_slip() {
    let l = slip_labels(&[None; 5], &SlipSpec::default());
    assert_eq!(l.labels, vec![false; 5]);
    assert_eq!(l.missing, 5);
    assert!(l.never_seen());
}

#[test]
fn one_sided_cusum_alarms_on_a_rise_and_ends_at_the_reset_level() {
    // Rises of 1 per frame for 4 frames, then flat; k = 0.5, h = 1.2, reset 0.4.
    let z = [0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 4.0];
    let l = slip_labels(&seen(&z), &spec(0.5, 1.2, 0.4));
    let expected_stat = [0.0, 0.0, 0.5, 1.0, 1.5, 2.0, 1.5, 1.0, 0.5, 0.0, 0.0, 0.0];
    for (a, b) in l.statistic.iter().zip(expected_stat) {
        assert!((a - b).abs() < 1e-12, "{:?}", l.statistic);
    }
    // Alarm at frame 4 (1.5 > 1.2); slip until the statistic is <= 0.4 at frame 9.
    let expected: Vec<bool> = (0..12).map(|t| (4..9).contains(&t)).collect();
    assert_eq!(l.labels, expected);
}

#[test]
fn one_sided_ignores_a_fall_that_two_sided_catches() {
    let z: Vec<f64> = (0..10).map(|t| -(t as f64)).collect();
    let one = slip_labels(&seen(&z), &spec(0.5, 1.2, 0.4));
    assert!(one.labels.iter().all(|&l| !l));
    let two = slip_labels(&seen(&z), &SlipSpec { sided: Sided::Two, ..spec(0.5, 1.2, 0.4) });
    // Sums 0.5, 1.0, 1.5 at frames 1, 2, 3: alarm at 3.
    assert!(two.labels[3..].iter().all(|&l| l) && !two.labels[2], "{:?}", two.labels);
}

#[test]
fn drift_absorbs_small_changes() {
    let z: Vec<f64> = (0..100).map(|t| 0.4 * t as f64).collect();
    let l = slip_labels(&seen(&z), &spec(0.5, 1.2, 0.4));
    assert!(l.statistic.iter().all(|&s| s == 0.0));
}

#[test]
fn min_frames_gives_fixed_length_slips_and_restarts_the_sum() {
    // A steady rise of 1 per frame, k = 0, h = 2.5: alarms whenever 3 rises accumulate.
    let z: Vec<f64> = (0..14).map(|t| t as f64).collect();
    let s = SlipSpec { duration: SlipDuration::MinFrames, min_frames: 2, ..spec(0.0, 2.5, 0.0) };
    let l = slip_labels(&seen(&z), &s);
    // Alarm at 3 (sum 3), slip frames 3, 4; frame 5 ends it and restarts the sum at 0;
    // sums 1, 2, 3 at frames 6, 7, 8: alarm at 8, and so on.
    let expected: Vec<bool> = (0..14).map(|t| [3, 4, 8, 9, 13].contains(&t)).collect();
    assert_eq!(l.labels, expected);
}

#[test]
fn both_needs_min_frames_and_the_reset() {
    // A jump then flat: the statistic falls below the reset quickly, min_frames extends it.
    let z = [0.0, 0.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0];
    let base = spec(0.5, 1.0, 0.6);
    let reset_only = slip_labels(&seen(&z), &base);
    assert_eq!(reset_only.labels.iter().filter(|&&l| l).count(), 2, "{:?}", reset_only.statistic);
    let both = slip_labels(&seen(&z), &SlipSpec { duration: SlipDuration::Both, min_frames: 5, ..base });
    let expected: Vec<bool> = (0..10).map(|t| (2..7).contains(&t)).collect();
    assert_eq!(both.labels, expected);
}

#[test]
fn spec_defaults_and_validation() {
    let s: SlipSpec = serde_yaml_ng::from_str("{}").unwrap();
    assert_eq!(s, SlipSpec::default());
    assert!(s.validate("slip").is_empty());
    assert_eq!(s.horizons, vec![10]);
    assert_eq!(s.forest.trees, 100);
    assert!(serde_yaml_ng::from_str::<SlipSpec>("drift: 1").is_err());
    let s: SlipSpec = serde_yaml_ng::from_str("forest: {features_per_split: 12}\nsided: two").unwrap();
    assert_eq!(s.forest.features_per_split, tactile_bench::slip::FeaturesPerSplit::Count(12));
    assert!(serde_yaml_ng::from_str::<SlipSpec>("forest: {features_per_split: half}").is_err());
    let bad = SlipSpec { threshold_h: 0.0, horizons: vec![0], ..SlipSpec::default() };
    let errors = bad.validate("slip");
    assert!(errors.contains(&"slip.threshold_h: must be > 0, got 0".to_string()), "{errors:?}");
    assert!(errors.contains(&"slip.horizons[0]: must be >= 1, got 0".to_string()), "{errors:?}");
    let bad = SlipSpec { duration: SlipDuration::MinFrames, ..SlipSpec::default() };
    assert_eq!(bad.validate("slip"), vec!["slip.min_frames: must be >= 1 with duration min_frames, got 0".to_string()]);
}

#[test]
fn summary_pools_frames() {
    let a = slip_labels(&seen(&[0.0, 0.0, 0.01, 0.02, 0.03, 0.03]), &SlipSpec::default());
    let b = slip_labels(&[None, None], &SlipSpec::default());
    let trials = [
        TrialLabelInfo { name: "a", split: "train", object: 4, dropped: true, labels: &a },
        TrialLabelInfo { name: "b", split: "test", object: 9, dropped: false, labels: &b },
    ];
    let s = summarize(&trials);
    assert_eq!((s.overall.frames, s.overall.slip, s.overall.missing), (8, a.slip_frames(), 2));
    assert!(a.slip_frames() > 0);
    assert_eq!(s.per_split.len(), 2);
    let text = s.render();
    assert!(text.contains("train/a") && text.contains("marker never seen"), "{text}");
}

// ---- real data ----

use slip_data::{data_dir, read_trials};

fn fraction(l: &SlipLabels) -> f64 {
    l.slip_frames() as f64 / l.labels.len() as f64
}

#[test]
fn defaults_are_the_train_calibration() {
    let Some(dir) = data_dir() else { return };
    let train = read_trials(&dir, "train");
    assert_eq!(train.len(), 52);
    let mut candidates = Vec::new();
    for sided in [Sided::One, Sided::Two] {
        for k in [1e-4, 2e-4, 3e-4, 4e-4, 5e-4] {
            for h in [1e-3, 2e-3, 3e-3, 4e-3, 5e-3, 7.5e-3, 1e-2] {
                candidates.push(SlipSpec { sided, ..spec(k, h, h / 2.0) });
            }
        }
    }
    let zs: Vec<Vec<Option<f64>>> = train.iter().map(|t| t.marker_z.clone()).collect();
    let (best, fractions) = calibrate(&zs, &candidates, 0.105);
    let best = best.unwrap();
    for (c, f) in candidates.iter().zip(&fractions) {
        eprintln!("{:?} k={:.1e} h={:.1e}: {:.2} %", c.sided, c.drift_k, c.threshold_h, 100.0 * f);
    }
    eprintln!("calibrated: {:?} → {:.2} % of train frames (study: 10.5 %)", candidates[best], 100.0 * fractions[best]);
    assert_eq!(candidates[best], SlipSpec::default());
    assert!((fractions[best] - 0.105).abs() < 0.005, "train slip fraction {}", fractions[best]);
}

#[test]
fn anchor_trials_agree_with_their_notes() {
    let Some(dir) = data_dir() else { return };
    let spec = SlipSpec::default();
    let mut trials = read_trials(&dir, "train");
    trials.extend(read_trials(&dir, "test"));
    assert_eq!(trials.len(), 75);
    let labels: Vec<SlipLabels> = trials.iter().map(|t| slip_labels(&t.marker_z, &spec)).collect();
    let info: Vec<TrialLabelInfo> = trials
        .iter()
        .zip(&labels)
        .map(|(t, l)| TrialLabelInfo { name: &t.name, split: t.split, object: t.object, dropped: t.dropped, labels: l })
        .collect();
    eprintln!("{}", summarize(&info).render());
    let of = |name: &str| {
        let i = trials.iter().position(|t| t.name == format!("data_sample_{name}")).unwrap();
        fraction(&labels[i])
    };
    assert!(of("2021-11-25-13-42-05") < 0.02, "zero slip side to side motions: {}", of("2021-11-25-13-42-05"));
    assert!(of("2021-11-25-13-20-06") > 0.15, "slow motion very high slip: {}", of("2021-11-25-13-20-06"));
    assert!(of("2021-11-25-13-12-16") > 0.03, "high slip and drop: {}", of("2021-11-25-13-12-16"));
    for (t, l) in trials.iter().zip(&labels) {
        if t.dropped {
            assert!(fraction(l) > 0.02, "{} is dropped but has {:.1} % slip", t.name, 100.0 * fraction(l));
        }
    }
    // The one test trial whose marker was never seen is all no-slip, and says so.
    let never: Vec<&str> =
        trials.iter().zip(&labels).filter(|(_, l)| l.never_seen()).map(|(t, _)| t.name.as_str()).collect();
    assert_eq!(never, vec!["data_sample_2021-11-25-13-39-20"]);
}

#[test]
fn label_plot_of_an_anchor_trial() {
    let Some(dir) = data_dir() else { return };
    let trials = read_trials(&dir, "test");
    let t = trials.iter().find(|t| t.name.ends_with("13-20-06")).unwrap();
    let l = slip_labels(&t.marker_z, &SlipSpec::default());
    let out = std::env::temp_dir().join(format!("slip_labels_{}", std::process::id()));
    let path = out.join("labels.png");
    tactile_bench::slip::plots::plot_labels(&path, &format!("test/{}", t.name), &l.z_filled, &l.statistic, &l.labels)
        .unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    if std::env::var_os("SLIP_KEEP_PLOTS").is_some() {
        eprintln!("kept {}", path.display());
    } else {
        std::fs::remove_dir_all(&out).unwrap();
    }
}
