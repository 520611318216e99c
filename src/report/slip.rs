//! Table 5 (slip prediction) and the two slip figures, from the records' per-trial counts.
//!
//! Per model and slip horizon: each test object's counts are pooled over its trials and
//! scored (f1, s1, s2, Score); with several seeds an object's values are the mean over seeds.
//! The table shows the mean over test objects and, for the score, the worst and best object.

use super::table::Table;
use crate::record::{GroundTruthRecord, Manifest, ResultRecord};
use crate::slip::SlipCounts;
use crate::slip::{SlipResult, SlipTrace};
use std::collections::BTreeMap;
use std::path::Path;

/// Name of the reference row: the forest on ground-truth frames.
pub(super) const GROUND_TRUTH: &str = "Forest on ground truth";

/// Per-object (f1, s1, s2, score) of one row, averaged over seeds.
pub(super) struct Row {
    pub(super) label: String,
    pub(super) horizon: usize,
    objects: BTreeMap<u32, [Option<f64>; 4]>,
}

fn mean(values: &[f64]) -> Option<f64> {
    (!values.is_empty()).then(|| values.iter().sum::<f64>() / values.len() as f64)
}

/// Scores every object of each seed's result, then averages each object over seeds.
fn row(label: String, horizon: usize, results: &[&SlipResult]) -> Row {
    let mut per_object: BTreeMap<u32, Vec<[Option<f64>; 4]>> = BTreeMap::new();
    for r in results {
        let mut pooled: BTreeMap<u32, SlipCounts> = BTreeMap::new();
        for t in &r.trials {
            pooled.entry(t.object).or_default().merge(&t.counts);
        }
        for (object, counts) in pooled {
            let s = counts.score();
            per_object.entry(object).or_default().push([Some(s.f1), s.s1, s.s2, Some(s.score)]);
        }
    }
    let objects = per_object
        .into_iter()
        .map(|(o, seeds)| {
            let avg = |i: usize| mean(&seeds.iter().filter_map(|s| s[i]).collect::<Vec<_>>());
            (o, [avg(0), avg(1), avg(2), avg(3)])
        })
        .collect();
    Row { label, horizon, objects }
}

/// One row per model and slip horizon, then the ground-truth forest's, per horizon.
pub(super) fn rows(manifest: &Manifest, records: &[ResultRecord], truth: &[GroundTruthRecord]) -> Vec<Row> {
    let mut out = Vec::new();
    let horizons: std::collections::BTreeSet<usize> = records
        .iter()
        .flat_map(|r| r.slip.iter().map(|s| s.horizon))
        .chain(truth.iter().flat_map(|g| g.slip.iter().map(|s| s.horizon)))
        .collect();
    for &k in &horizons {
        for model in &manifest.models {
            let results: Vec<&SlipResult> = records
                .iter()
                .filter(|r| &r.cell.model == model)
                .flat_map(|r| r.slip.iter().filter(|s| s.horizon == k))
                .collect();
            if let Some(first) = records.iter().find(|r| &r.cell.model == model) {
                if !results.is_empty() {
                    out.push(row(first.model.display_name.clone(), k, &results));
                }
            }
        }
        let gt: Vec<&SlipResult> = truth.iter().flat_map(|g| g.slip.iter().filter(|s| s.horizon == k)).collect();
        if !gt.is_empty() {
            out.push(row(GROUND_TRUTH.into(), k, &gt));
        }
    }
    out
}

pub(super) fn fmt(v: Option<f64>) -> String {
    v.map_or("—".into(), |v| format!("{v:.3}"))
}

/// Mean, min and max over objects of component `i`.
pub(super) fn spread(r: &Row, i: usize) -> (Option<f64>, Option<f64>, Option<f64>) {
    let v: Vec<f64> = r.objects.values().filter_map(|o| o[i]).collect();
    (mean(&v), v.iter().copied().reduce(f64::min), v.iter().copied().reduce(f64::max))
}

/// Table 5, or `None` when no record has slip results.
pub fn table(manifest: &Manifest, records: &[ResultRecord], truth: &[GroundTruthRecord]) -> Option<Table> {
    let rows = rows(manifest, records, truth);
    if rows.is_empty() {
        return None;
    }
    let body = rows
        .iter()
        .map(|r| {
            let (score, worst, best) = spread(r, 3);
            vec![
                r.label.clone(),
                format!("t+{}", r.horizon),
                fmt(spread(r, 0).0),
                fmt(spread(r, 1).0),
                fmt(spread(r, 2).0),
                fmt(score),
                fmt(worst),
                fmt(best),
            ]
        })
        .collect();
    // The study's fraction is a fact of its dataset: compared only on that data.
    let study_data = records.iter().all(|r| r.provenance.data_hash == crate::data::flat::STUDY_DATA_HASH);
    let fraction = truth.first().map_or(String::new(), |g| {
        let study = if study_data {
            format!(" (the study reports {:.1} %)", crate::slip::labels::STUDY_SLIP_PERCENT)
        } else {
            String::new()
        };
        format!(" Slip labels: {:.1} % of train frames{study}.", 100.0 * g.train_slip_fraction)
    });
    Some(Table {
        id: "5".into(),
        title: "Slip prediction".into(),
        header: ["Model", "Slip at", "f1", "s1", "s2", "Score", "worst object", "best object"].map(String::from).to_vec(),
        rows: body,
        caption: format!(
            "Score = 1·f1 + 0.1·s1 + 0.2·s2, mean over test objects (worst and best object beside it). At every test time t \
             the model predicts t+1..t+h and a random forest, trained on that model's predictions over the train split, \
             classifies the predicted frame t+h (features: the frame and its change from the predicted t+h−1): \
             alarm A(t). f1: A(t) against the label of frame t+h. s1: predicted slip instances / instances, an instance \
             (a maximal run of slip frames with onset o, whose window o−h..o−1 lies inside the test times) being \
             predicted when some A(t) = 1 with o−h ≤ t < o. s2: 0.1 × mean of o − t for the earliest such t. Counts \
             pool over an object's trials; an undefined s1 or s2 adds 0. The last row's forest sees the true frame t+h.{fraction}{}",
            super::tables::test_stride_note(manifest)
        ),
    })
}

/// Writes `figures/slip-score-t<k>.{png,svg}` (score per model, best/worst object as error
/// bars) and `figures/slip-trial-<model>-t<k>.{png,svg}` (the traced trial's labels, the
/// ground-truth forest and the model's alarms over time); returns the file stems written.
pub fn figures(
    dir: &Path,
    manifest: &Manifest,
    records: &[ResultRecord],
    truth: &[GroundTruthRecord],
) -> anyhow::Result<Vec<String>> {
    let rows = rows(manifest, records, truth);
    let horizons: std::collections::BTreeSet<usize> = rows.iter().map(|r| r.horizon).collect();
    let mut written = Vec::new();
    for k in horizons {
        let bars: Vec<(String, f64, f64, f64)> = rows
            .iter()
            .filter(|r| r.horizon == k)
            .filter_map(|r| match spread(r, 3) {
                (Some(m), Some(lo), Some(hi)) => Some((r.label.clone(), m, lo, hi)),
                _ => None,
            })
            .collect();
        let stem = format!("figures/slip-score-t{k}");
        crate::slip::plots::plot_slip_scores(&dir.join(&stem), &bars)?;
        written.push(stem);
        let gt_trace =
            truth.first().and_then(|g| g.slip.iter().find(|s| s.horizon == k)).and_then(|s| s.trace.as_ref());
        for model in &manifest.models {
            let Some(rec) = records.iter().find(|r| &r.cell.model == model) else { continue };
            let Some(trace) = rec.slip.iter().find(|s| s.horizon == k).and_then(|s| s.trace.as_ref()) else { continue };
            let gt_by_frame = gt_trace.map(|g| by_frame(g, k)).unwrap_or_default();
            let title = format!("{}: slip on test trial {} (t+{k})", rec.model.display_name, trace.trial);
            let stem = format!("figures/slip-trial-{model}-t{k}");
            crate::slip::plots::plot_trial_classification(
                &dir.join(&stem),
                &title,
                &trace.labels,
                &gt_by_frame,
                &by_frame(trace, k),
                k,
            )?;
            written.push(stem);
        }
    }
    Ok(written)
}

/// A trace's alarms placed at the frame they are about (A(t) at frame t+k), each held for
/// the `stride` frames until the next test time.
fn by_frame(trace: &SlipTrace, k: usize) -> Vec<bool> {
    let mut frames = vec![false; trace.labels.len()];
    for (i, &a) in trace.alarms.iter().enumerate() {
        let first = trace.first_t + i * trace.stride + k;
        for f in frames.iter_mut().skip(first).take(trace.stride) {
            *f = a;
        }
    }
    frames
}
