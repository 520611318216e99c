//! What slip prediction writes into a result record: counts per test trial, scores per
//! horizon, alarms over time.

use super::score::SlipCounts;
use crate::data::splits::Role;
use serde::{Deserialize, Serialize};

/// The slip counts of one test trial.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SlipTrial {
    /// Trial folder name.
    pub trial: String,
    /// Object id.
    pub object: u32,
    /// Role in the cell.
    pub role: Role,
    /// TP/FP/FN/TN, instances, predicted instances and distances.
    pub counts: SlipCounts,
}

/// Slip prediction at one horizon: a forest on the train predictions (or true frames),
/// scored on every test trial.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SlipResult {
    /// Frames ahead the forest classifies (k in t+k).
    pub horizon: usize,
    /// Train samples the forest was fitted on.
    pub samples: usize,
    /// Of them, slip-labelled.
    pub slip_samples: usize,
    /// Forest fit wall time, seconds.
    pub fit_s: f64,
    /// Per test trial counts.
    pub trials: Vec<SlipTrial>,
    /// The traced trial's alarms A(t) for its test times.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trace: Option<SlipTrace>,
}

/// One trial's alarms over time, for the classification figure.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SlipTrace {
    /// Trial folder name.
    pub trial: String,
    /// Frame of the first test time.
    pub first_t: usize,
    /// Frames between test times (1 is left out).
    #[serde(default = "crate::common::one", skip_serializing_if = "crate::common::is_one")]
    pub stride: usize,
    /// A(t) for t = first_t, first_t + stride, ...
    pub alarms: Vec<bool>,
    /// The trial's slip labels, every frame.
    pub labels: Vec<bool>,
}
