//! Slip labels per frame from marker-1 z (STUDY §3), their summary, and the calibration of
//! the detector's settings against a target slip fraction.

use std::collections::BTreeMap;

use super::cusum::detect;
use crate::spec::SlipSpec;

/// The labels of one trial and what they were computed from.
#[derive(Clone, Debug, PartialEq)]
pub struct SlipLabels {
    /// Slip (true) or not, per frame.
    pub labels: Vec<bool>,
    /// The CUSUM statistic per frame (metres).
    pub statistic: Vec<f64>,
    /// Marker z per frame with missing frames filled (metres; all 0 when never seen).
    pub z_filled: Vec<f64>,
    /// Frames whose marker was not seen.
    pub missing: usize,
}

impl SlipLabels {
    /// Whether the marker was never seen in this trial (labels are then all false).
    pub fn never_seen(&self) -> bool {
        self.missing == self.labels.len() && !self.labels.is_empty()
    }

    /// Number of slip frames.
    pub fn slip_frames(&self) -> usize {
        self.labels.iter().filter(|&&l| l).count()
    }

    /// Number of slip instances (maximal runs of slip frames).
    pub fn instances(&self) -> usize {
        (0..self.labels.len()).filter(|&t| self.labels[t] && (t == 0 || !self.labels[t - 1])).count()
    }
}

/// Fills missing frames (last seen value carried forward, leading gaps take the first seen
/// value); `None` when no frame was seen.
pub fn fill_missing(marker_z: &[Option<f64>]) -> Option<Vec<f64>> {
    let first = marker_z.iter().flatten().next().copied()?;
    let mut last = first;
    Some(
        marker_z
            .iter()
            .map(|z| {
                if let Some(v) = z {
                    last = *v;
                }
                last
            })
            .collect(),
    )
}

/// Labels one trial: fills gaps, runs the CUSUM detector and the duration rule of `spec`.
/// A trial whose marker was never seen gets all-false labels, a zero statistic and
/// `missing` = its length (see [`SlipLabels::never_seen`]).
pub fn slip_labels(marker_z: &[Option<f64>], spec: &SlipSpec) -> SlipLabels {
    let missing = marker_z.iter().filter(|z| z.is_none()).count();
    match fill_missing(marker_z) {
        Some(z) => {
            let (labels, statistic) = detect(&z, spec);
            SlipLabels { labels, statistic, z_filled: z, missing }
        }
        None => {
            let n = marker_z.len();
            SlipLabels { labels: vec![false; n], statistic: vec![0.0; n], z_filled: vec![0.0; n], missing }
        }
    }
}

/// Slip frames out of all frames, and missing marker frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Fraction {
    /// Slip frames.
    pub slip: usize,
    /// All frames.
    pub frames: usize,
    /// Frames without a marker reading.
    pub missing: usize,
}

impl Fraction {
    /// slip / frames (0 for no frames).
    pub fn fraction(&self) -> f64 {
        if self.frames == 0 {
            0.0
        } else {
            self.slip as f64 / self.frames as f64
        }
    }

    fn add(&mut self, l: &SlipLabels) {
        self.slip += l.slip_frames();
        self.frames += l.labels.len();
        self.missing += l.missing;
    }
}

/// One trial as [`summarize`] needs it.
#[derive(Clone, Copy, Debug)]
pub struct TrialLabelInfo<'a> {
    /// Trial folder name.
    pub name: &'a str,
    /// `train` or `test`.
    pub split: &'a str,
    /// Object id.
    pub object: u32,
    /// Whether the trial's metadata says the object was dropped.
    pub dropped: bool,
    /// The trial's labels.
    pub labels: &'a SlipLabels,
}

/// One trial's row of a [`LabelSummary`].
#[derive(Clone, Debug, PartialEq)]
pub struct TrialRow {
    /// Trial folder name.
    pub name: String,
    /// `train` or `test`.
    pub split: String,
    /// Object id.
    pub object: u32,
    /// Dropped flag from the metadata.
    pub dropped: bool,
    /// Slip / missing counts.
    pub counts: Fraction,
    /// Slip instances.
    pub instances: usize,
}

/// Slip fractions overall, per split, per (split, object) and per trial.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelSummary {
    /// All trials together.
    pub overall: Fraction,
    /// Per split, sorted by name.
    pub per_split: Vec<(String, Fraction)>,
    /// Per (split, object), sorted.
    pub per_object: Vec<((String, u32), Fraction)>,
    /// Per trial, in input order.
    pub per_trial: Vec<TrialRow>,
}

/// Pools the labels of `trials` into a [`LabelSummary`].
pub fn summarize(trials: &[TrialLabelInfo]) -> LabelSummary {
    let mut overall = Fraction::default();
    let mut per_split: BTreeMap<String, Fraction> = BTreeMap::new();
    let mut per_object: BTreeMap<(String, u32), Fraction> = BTreeMap::new();
    let mut per_trial = Vec::with_capacity(trials.len());
    for t in trials {
        overall.add(t.labels);
        per_split.entry(t.split.to_string()).or_default().add(t.labels);
        per_object.entry((t.split.to_string(), t.object)).or_default().add(t.labels);
        let mut counts = Fraction::default();
        counts.add(t.labels);
        per_trial.push(TrialRow {
            name: t.name.to_string(),
            split: t.split.to_string(),
            object: t.object,
            dropped: t.dropped,
            counts,
            instances: t.labels.instances(),
        });
    }
    LabelSummary {
        overall,
        per_split: per_split.into_iter().collect(),
        per_object: per_object.into_iter().collect(),
        per_trial,
    }
}

impl LabelSummary {
    /// The summary as plain-text tables (overall, per split, per object, per trial).
    pub fn render(&self) -> String {
        let line = |label: &str, f: &Fraction| {
            format!("{label:<40} {:>7} {:>7} {:>7.1}% {:>7}\n", f.frames, f.slip, 100.0 * f.fraction(), f.missing)
        };
        let header =
            |title: &str| format!("{title:<40} {:>7} {:>7} {:>8} {:>7}\n", "frames", "slip", "slip %", "missing");
        let mut out = header("overall");
        out += &line("all", &self.overall);
        out += "\n";
        out += &header("split");
        for (s, f) in &self.per_split {
            out += &line(s, f);
        }
        out += "\n";
        out += &header("split / object");
        for ((s, o), f) in &self.per_object {
            out += &line(&format!("{s} / {o}"), f);
        }
        out += "\n";
        out += &format!(
            "{:<40} {:>7} {:>7} {:>8} {:>7} {:>6} {:>9} {:>7}\n",
            "trial", "frames", "slip", "slip %", "missing", "object", "instances", "dropped"
        );
        for r in &self.per_trial {
            let never =
                if r.counts.missing == r.counts.frames && r.counts.frames > 0 { " (marker never seen)" } else { "" };
            out += &format!(
                "{:<40} {:>7} {:>7} {:>7.1}% {:>7} {:>6} {:>9} {:>7}{never}\n",
                format!("{}/{}", r.split, r.name),
                r.counts.frames,
                r.counts.slip,
                100.0 * r.counts.fraction(),
                r.counts.missing,
                r.object,
                r.instances,
                if r.dropped { "yes" } else { "no" },
            );
        }
        out
    }
}

/// The percentage of frames the study labels slip on its dataset (STUDY §3), shown beside
/// ours when the data is the study's.
pub const STUDY_SLIP_PERCENT: f64 = 10.5;

/// Pooled slip fraction of `trials` under each candidate setting, and the index of the
/// candidate closest to `target` (the first, on ties). Use it on the train split only.
pub fn calibrate(trials: &[Vec<Option<f64>>], candidates: &[SlipSpec], target: f64) -> (Option<usize>, Vec<f64>) {
    let fractions: Vec<f64> = candidates
        .iter()
        .map(|spec| {
            let mut total = Fraction::default();
            for z in trials {
                total.add(&slip_labels(z, spec));
            }
            total.fraction()
        })
        .collect();
    let best = (0..fractions.len()).min_by(|&a, &b| {
        let (da, db) = ((fractions[a] - target).abs(), (fractions[b] - target).abs());
        da.total_cmp(&db)
    });
    (best, fractions)
}
