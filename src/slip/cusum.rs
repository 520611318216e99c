//! The CUSUM change detector on frame-to-frame changes, with the slip duration rule.

use crate::spec::{Sided, SlipDuration, SlipSpec};

/// Runs the detector over a gap-free series `z`; returns (labels, statistic) per frame.
///
/// `d(0) = 0`; `S+ = max(0, S+ + d - k)`, `S- = max(0, S- - d - k)` (two-sided only);
/// the statistic is `S+` or `max(S+, S-)`. See the module docs of [`crate::slip`] for the
/// alarm and duration rules.
pub fn detect(z: &[f64], spec: &SlipSpec) -> (Vec<bool>, Vec<f64>) {
    let k = spec.drift_k;
    let (mut up, mut down) = (0.0f64, 0.0f64);
    let mut labels = Vec::with_capacity(z.len());
    let mut statistic = Vec::with_capacity(z.len());
    // Frames since the current slip's alarm, while slipping.
    let mut since: Option<usize> = None;
    for t in 0..z.len() {
        let d = if t == 0 { 0.0 } else { z[t] - z[t - 1] };
        up = (up + d - k).max(0.0);
        if spec.sided == Sided::Two {
            down = (down - d - k).max(0.0);
        }
        let mut s = up.max(down);
        if let Some(n) = since {
            let n = n + 1;
            let reset = s <= spec.reset_level;
            let long = n >= spec.min_frames;
            let ends = match spec.duration {
                SlipDuration::UntilReset => reset,
                SlipDuration::MinFrames => long,
                SlipDuration::Both => reset && long,
            };
            since = if ends { None } else { Some(n) };
            if ends && spec.duration == SlipDuration::MinFrames {
                up = 0.0;
                down = 0.0;
                s = 0.0;
            }
        }
        if since.is_none() && s > spec.threshold_h {
            since = Some(0);
        }
        labels.push(since.is_some());
        statistic.push(s);
    }
    (labels, statistic)
}
