//! Slip prediction (STUDY §3 and §7): slip labels from the marker, a random forest that
//! classifies tactile frames as slip / no slip, and the study's slip score.
//!
//! # Alignment rules, exactly as implemented
//!
//! **Labels** ([`labels::slip_labels`]). The input is marker-1 position z per frame of one
//! trial (metres, `None` where the marker was not seen). Missing frames carry the last seen
//! value forward; leading missing frames take the first seen value; a trial with no seen
//! frame is labelled all no-slip and its missing count equals its length. The detector runs
//! on the frame-to-frame change `d(t) = z(t) - z(t-1)`, with `d(0) = 0`:
//! `S+(t) = max(0, S+(t-1) + d(t) - k)` and, two-sided, `S-(t) = max(0, S-(t-1) - d(t) - k)`,
//! both starting at 0; the statistic is `S+` (one-sided: the object sliding away from the
//! wrist camera, z increasing) or `max(S+, S-)` (two-sided). Frame t raises an alarm when it
//! is not already slipping and its statistic exceeds `h`; frame t is then labelled slip, and
//! so is every following frame until the slip ends. Under `until_reset` the first frame whose
//! statistic is `<= reset_level` ends the slip and is itself labelled no slip; under
//! `min_frames` the slip covers exactly `min_frames` frames from the alarm, after which both
//! sums restart at 0; under `both` it ends at the first frame that is at least `min_frames`
//! after the alarm and whose statistic is `<= reset_level`.
//!
//! **Forest samples** ([`features`]). The sample of frame t is the 48 scaled taxels of t,
//! followed (`frame_and_delta`) by `x(t) - x(t-1)`; the first frame of a trial has a zero
//! delta. Its target is the slip label of frame t.
//!
//! **Score** ([`score`]). For a test time t, the model has seen frames up to t and predicts
//! t+1 .. t+h; the forest classifies the predicted frame t+h, giving the alarm `A(t)` =
//! "slip expected at t+h". `f1` compares `A(t)` with `label(t+h)` over every test time t of
//! the trial (TP, FP, FN counted over those pairs). A slip instance is a maximal run of
//! slip-labelled frames with onset o (its first frame); it is predicted when some
//! `A(t) = 1` with `o - h <= t < o`, and its distance is `o - t` for the earliest such t
//! (1 ..= h frames). Only instances whose whole window `o-h .. o-1` lies inside the test
//! times are counted (an onset that no test time could have predicted is left out of s1 and
//! s2). Trials pool into an object's score by summing counts: f1 from pooled TP/FP/FN, s1 =
//! pooled predicted / pooled instances, s2 = 0.1 × pooled distance sum / pooled predicted.

pub mod cusum;
pub mod features;
pub mod forest;
pub mod labels;
pub mod pipeline;
pub mod plots;
mod results;
pub mod score;
pub mod store;
pub mod synthetic;
pub mod trees;

pub use crate::spec::{
    ClassWeight, FeaturesPerSplit, ForestSpec, Sided, SlipDuration, SlipFeatures, SlipGrid, SlipSpec, SlipSweep,
};
pub use features::frame_features;
pub use forest::{SlipForest, SlipForestError, SlipForestParams};
pub use labels::{calibrate, slip_labels, summarize, LabelSummary, SlipLabels, TrialLabelInfo};
pub use results::{SlipResult, SlipTrace, SlipTrial};
pub use score::{SlipCounts, SlipScore};
