//! The study's slip score (STUDY §7): `Score = 1·f1 + 0.1·s1 + 0.2·s2`, with the alignment
//! stated in the module docs of [`crate::slip`].
//!
//! Edge cases: with no positive alarm and no positive label (TP + FP + FN = 0) f1 is 1 (the
//! forest did all there was to do); s1 is `None` without a counted slip instance and s2 is
//! `None` without a predicted one, and a `None` term adds 0 to the score. Every model scored
//! on the same trials sees the same instances, so this keeps scores comparable per object.

use serde::{Deserialize, Serialize};

/// Weight of f1 in the score.
pub const C1: f64 = 1.0;
/// Weight of s1 in the score.
pub const C2: f64 = 0.1;
/// Weight of s2 in the score.
pub const C3: f64 = 0.2;

/// Pooled counts of one or more trials (an object's score pools all its trials).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SlipCounts {
    /// Alarms followed by a slip frame at t+h.
    pub tp: usize,
    /// Alarms at t with no slip at t+h.
    pub fp: usize,
    /// Slip frames at t+h without an alarm at t.
    pub fn_: usize,
    /// No alarm, no slip.
    pub tn: usize,
    /// Slip instances whose whole prediction window lay inside the test times.
    pub instances: usize,
    /// Of those, instances with an alarm in their window.
    pub predicted: usize,
    /// Sum over predicted instances of onset minus earliest alarm (frames).
    pub distance_sum: usize,
}

/// f1, s1, s2 and the combined score.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct SlipScore {
    /// F1 of A(t) against label(t+h).
    pub f1: f64,
    /// Predicted instances / instances; `None` without instances.
    pub s1: Option<f64>,
    /// 0.1 × mean distance of predicted instances; `None` without predicted instances.
    pub s2: Option<f64>,
    /// `C1·f1 + C2·s1 + C3·s2`, a `None` term counting 0.
    pub score: f64,
}

impl SlipCounts {
    /// Adds one trial. `alarms[i]` is A(first_t + i); `labels` are the trial's frame labels
    /// (from frame 0); test times run `first_t .. first_t + alarms.len()`.
    ///
    /// # Panics
    /// When `horizon` is 0 or a test time's target frame t+h lies past the labels.
    pub fn add_trial(&mut self, alarms: &[bool], labels: &[bool], first_t: usize, horizon: usize) {
        self.add_trial_strided(alarms, labels, first_t, 1, horizon);
    }

    /// [`SlipCounts::add_trial`] for test times `stride` frames apart: `alarms[i]` is
    /// A(first_t + i·stride). F1 counts the scored times only; an instance (onset o, with
    /// o-h ..= o-1 inside the scored span) is predicted by the earliest scored alarm in
    /// o-h ..= o-1, so a stride above the horizon leaves some instances without a chance.
    ///
    /// # Panics
    /// When `horizon` or `stride` is 0 or a test time's target frame lies past the labels.
    pub fn add_trial_strided(
        &mut self,
        alarms: &[bool],
        labels: &[bool],
        first_t: usize,
        stride: usize,
        horizon: usize,
    ) {
        assert!(horizon >= 1 && stride >= 1, "slip score: horizon and stride must be >= 1");
        if alarms.is_empty() {
            return;
        }
        let last_t = first_t + (alarms.len() - 1) * stride;
        assert!(
            last_t + horizon < labels.len(),
            "slip score: test time {last_t} + horizon {horizon} is past the trial's {} frames",
            labels.len()
        );
        for (i, &a) in alarms.iter().enumerate() {
            self.add_pair(a, labels[first_t + i * stride + horizon]);
        }
        // Onsets o whose window o-h ..= o-1 lies within first_t ..= last_t.
        let onsets = (first_t + horizon..=last_t + 1).filter(|&o| labels[o] && !labels[o - 1]);
        for o in onsets {
            self.instances += 1;
            let scored = |t: &usize| (t - first_t).is_multiple_of(stride);
            if let Some(t) = (o - horizon..o).filter(scored).find(|&t| alarms[(t - first_t) / stride]) {
                self.predicted += 1;
                self.distance_sum += o - t;
            }
        }
    }

    /// Counts one test time: its alarm A(t) against the label of t+h.
    pub fn add_pair(&mut self, alarm: bool, label: bool) {
        match (alarm, label) {
            (true, true) => self.tp += 1,
            (true, false) => self.fp += 1,
            (false, true) => self.fn_ += 1,
            (false, false) => self.tn += 1,
        }
    }

    /// F1 of the counts; 1 when there is neither an alarm nor a slip (TP + FP + FN = 0), the
    /// one convention of table 5, `replay` and the library.
    pub fn f1(&self) -> f64 {
        let errors = self.fp + self.fn_;
        if self.tp + errors == 0 {
            1.0
        } else {
            2.0 * self.tp as f64 / (2 * self.tp + errors) as f64
        }
    }

    /// Adds another set of counts (pooling trials or objects).
    pub fn merge(&mut self, other: &SlipCounts) {
        self.tp += other.tp;
        self.fp += other.fp;
        self.fn_ += other.fn_;
        self.tn += other.tn;
        self.instances += other.instances;
        self.predicted += other.predicted;
        self.distance_sum += other.distance_sum;
    }

    /// The score of the pooled counts.
    pub fn score(&self) -> SlipScore {
        let f1 = self.f1();
        let s1 = (self.instances > 0).then(|| self.predicted as f64 / self.instances as f64);
        let s2 = (self.predicted > 0).then(|| 0.1 * self.distance_sum as f64 / self.predicted as f64);
        let score = C1 * f1 + C2 * s1.unwrap_or(0.0) + C3 * s2.unwrap_or(0.0);
        SlipScore { f1, s1, s2, score }
    }
}
