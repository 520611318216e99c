//! The slip score on hand-built sequences (STUDY §7).

use tactile_bench::slip::{SlipCounts, SlipScore};

fn flags(s: &str) -> Vec<bool> {
    s.chars().map(|c| c == '1').collect()
}

fn score_of(alarms: &str, labels: &str, first_t: usize, h: usize) -> (SlipCounts, SlipScore) {
    let mut c = SlipCounts::default();
    c.add_trial(&flags(alarms), &flags(labels), first_t, h);
    (c, c.score())
}

#[test]
fn instance_predicted_three_frames_early_has_distance_three() {
    // h = 4, onset at frame 10, alarm at t = 7: 3 frames early.
    let labels = "00000000001111000000";
    let mut alarms = vec![false; 16]; // t = 0 .. 15, targets t+4 = 4 .. 19
    alarms[7] = true;
    let mut c = SlipCounts::default();
    c.add_trial(&alarms, &flags(labels), 0, 4);
    assert_eq!((c.instances, c.predicted, c.distance_sum), (1, 1, 3));
    let s = c.score();
    assert!((s.s2.unwrap() - 0.3).abs() < 1e-12);
    assert_eq!(s.s1, Some(1.0));
    // A(7) is about frame 11, a slip frame: one TP; the other 3 slip frames are FNs.
    assert_eq!((c.tp, c.fp, c.fn_), (1, 0, 3));
    assert!((s.f1 - 2.0 / 5.0).abs() < 1e-12);
    assert!((s.score - (0.4 + 0.1 + 0.2 * 0.3)).abs() < 1e-12);
}

#[test]
fn earliest_alarm_in_window_sets_the_distance() {
    let labels = "00000000001111000000";
    let mut alarms = vec![false; 16];
    alarms[6] = true;
    alarms[9] = true;
    let mut c = SlipCounts::default();
    c.add_trial(&alarms, &flags(labels), 0, 4);
    assert_eq!((c.predicted, c.distance_sum), (1, 4));
}

#[test]
fn unalarmed_instance_counts_only_in_s1_denominator() {
    // Two instances (onsets 6 and 14), only the first alarmed (t = 4, h = 3).
    let labels = "000000110000001100";
    let mut alarms = vec![false; 15];
    alarms[4] = true;
    let mut c = SlipCounts::default();
    c.add_trial(&alarms, &flags(labels), 0, 3);
    assert_eq!((c.instances, c.predicted, c.distance_sum), (2, 1, 2));
    let s = c.score();
    assert_eq!(s.s1, Some(0.5));
    assert!((s.s2.unwrap() - 0.2).abs() < 1e-12);
}

#[test]
fn alarm_without_slip_after_it_is_a_false_positive() {
    let (c, s) = score_of("0010000", "0000000000", 0, 3);
    assert_eq!((c.tp, c.fp, c.fn_, c.tn), (0, 1, 0, 6));
    assert_eq!(c.instances, 0);
    assert_eq!(s.f1, 0.0);
    assert_eq!((s.s1, s.s2), (None, None));
    assert_eq!(s.score, 0.0);
}

#[test]
fn alarm_one_frame_before_the_window_does_not_predict() {
    // h = 3, onset o = 8: the window is t = 5 ..= 7; t = o - h - 1 = 4 is too early.
    let labels = "000000001100";
    let (c, s) = score_of("000010000", labels, 0, 3);
    assert_eq!((c.instances, c.predicted), (1, 0));
    assert_eq!(s.s1, Some(0.0));
    assert_eq!(s.s2, None);
    // ... and t = o - h = 5 does.
    let (c, _) = score_of("000001000", labels, 0, 3);
    assert_eq!((c.predicted, c.distance_sum), (1, 3));
    // ... and t = o - 1 = 7 too, 1 frame early.
    let (c, _) = score_of("000000010", labels, 0, 3);
    assert_eq!((c.predicted, c.distance_sum), (1, 1));
}

#[test]
fn perfect_predictions_score_the_maximum_for_their_alarms() {
    // A(t) = label(t + h) exactly: f1 = 1, every instance alarmed exactly h frames early.
    let labels = flags("0000011100000111100000");
    let h = 3;
    let alarms: Vec<bool> = (0..labels.len() - h).map(|t| labels[t + h]).collect();
    let mut c = SlipCounts::default();
    c.add_trial(&alarms, &labels, 0, h);
    let s = c.score();
    assert_eq!((c.fp, c.fn_), (0, 0));
    assert_eq!(s.f1, 1.0);
    assert_eq!(s.s1, Some(1.0));
    assert!((s.s2.unwrap() - 0.1 * h as f64).abs() < 1e-12);
    assert!((s.score - (1.0 + 0.1 + 0.2 * 0.3)).abs() < 1e-12);
}

#[test]
fn empty_cases() {
    // No alarms and no slip: nothing to find and nothing falsely raised.
    let (c, s) = score_of("00000", "00000000", 0, 3);
    assert_eq!(c.tn, 5);
    assert_eq!(s.f1, 1.0);
    assert_eq!((s.s1, s.s2), (None, None));
    assert_eq!(s.score, 1.0);
    // No test time at all.
    let mut c = SlipCounts::default();
    c.add_trial(&[], &flags("0110"), 0, 3);
    assert_eq!(c, SlipCounts::default());
    // Slip but no alarm: f1 = 0, s1 = 0.
    let (_, s) = score_of("0000000", "0000011111", 0, 3);
    assert_eq!(s.f1, 0.0);
    assert_eq!(s.s1, Some(0.0));
    assert_eq!(s.s2, None);
}

#[test]
fn onsets_outside_the_test_times_are_not_instances() {
    // first_t = 3, h = 3: windows must lie in t = 3 ..= 8, so onsets 6 ..= 9 count.
    // Onset 1 (before) and onset 10 (its window 7 ..= 9 runs past t = 8) do not.
    let labels = "011000100011";
    let (c, _) = score_of("000000", labels, 3, 3);
    assert_eq!(c.instances, 1);
    // A run already slipping at the first target frame has its onset earlier: not counted.
    let (c, _) = score_of("000", "0111111", 1, 3);
    assert_eq!(c.instances, 0);
}

#[test]
fn pooling_trials_sums_counts() {
    let mut a = SlipCounts::default();
    a.add_trial(&flags("0001000"), &flags("0000001110"), 0, 3);
    let mut b = SlipCounts::default();
    b.add_trial(&flags("0000000"), &flags("0000001110"), 0, 3);
    let mut pooled = a;
    pooled.merge(&b);
    let mut direct = SlipCounts::default();
    direct.add_trial(&flags("0001000"), &flags("0000001110"), 0, 3);
    direct.add_trial(&flags("0000000"), &flags("0000001110"), 0, 3);
    assert_eq!(pooled, direct);
    assert_eq!((pooled.instances, pooled.predicted, pooled.distance_sum), (2, 1, 3));
    assert_eq!(pooled.score().s1, Some(0.5));
}

#[test]
#[should_panic(expected = "past the trial")]
fn alarms_past_the_labels_panic() {
    score_of("0000000", "00000", 0, 3);
}

#[test]
fn score_and_classification_plots_are_written_as_png_and_svg() {
    let dir = tempfile::tempdir().unwrap();
    let rows = vec![
        ("ground truth".to_string(), 0.81, 0.62, 0.95),
        ("ACTP".to_string(), 0.55, 0.31, 0.70),
        ("persistence".to_string(), 0.42, 0.20, 0.61),
    ];
    let stem = dir.path().join("slip_scores");
    tactile_bench::slip::plots::plot_slip_scores(&stem, &rows).unwrap();
    let labels = flags("0000000000111111100000000000001111111111000000000000");
    let gt: Vec<bool> = labels.iter().enumerate().map(|(i, &l)| l != (i % 17 == 0)).collect();
    let h = 5;
    let pred: Vec<bool> = (0..labels.len()).map(|f| f >= 9 + h && labels[f - 1]).collect();
    let stem2 = dir.path().join("nested").join("trial");
    tactile_bench::slip::plots::plot_trial_classification(&stem2, "test trial, t+5", &labels, &gt, &pred, h).unwrap();
    for stem in [&stem, &stem2] {
        let png = std::fs::read(stem.with_extension("png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let svg = std::fs::read_to_string(stem.with_extension("svg")).unwrap();
        assert!(svg.contains("<svg"));
    }
    assert!(std::fs::read_to_string(stem.with_extension("svg")).unwrap().contains("persistence"));
    // No temporary file is left behind.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    if let Some(keep) = std::env::var_os("SLIP_KEEP_PLOTS") {
        for f in ["slip_scores.png", "nested/trial.png"] {
            std::fs::copy(dir.path().join(f), std::path::Path::new(&keep).join(f.replace('/', "_"))).unwrap();
        }
    }
}

#[test]
fn strided_test_times_count_only_the_scored_times() {
    // h = 4, onset at frame 10; test times t = 1, 3, 5, ..., 15 (stride 2). A(7) is scored and
    // predicts the onset 3 frames early; A(6) would be earlier but is not a test time.
    let labels = flags("00000000001111000000");
    let times: Vec<usize> = (1..=15).step_by(2).collect();
    let alarms: Vec<bool> = times.iter().map(|&t| t == 7).collect();
    let mut c = SlipCounts::default();
    c.add_trial_strided(&alarms, &labels, 1, 2, 4);
    assert_eq!((c.instances, c.predicted, c.distance_sum), (1, 1, 3));
    // Targets t+4 = 5, 7, ..., 19: slip frames 11 and 13 are scored; A(7) hits 11, 13 is missed.
    assert_eq!((c.tp, c.fp, c.fn_, c.tn), (1, 0, 1, 6));
    // Stride 1 through the strided entry point equals add_trial.
    let dense: Vec<bool> = (0..16).map(|t| t == 7 || t == 9).collect();
    let (mut a, mut b) = (SlipCounts::default(), SlipCounts::default());
    a.add_trial(&dense, &labels, 0, 4);
    b.add_trial_strided(&dense, &labels, 0, 1, 4);
    assert_eq!(a, b);
}
