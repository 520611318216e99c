//! The metric-regression check: a run's headline metrics against a committed baseline,
//! within the spec's tolerances and in each metric's better direction (MAE may not rise,
//! PSNR and SSIM may not fall).

use crate::data::splits::Role;
use crate::eval::TrialScore;
use crate::record::{Manifest, ResultRecord};
use crate::report::{Metric, Space, Steps, Summary};
use crate::spec::{CheckSpec, Tolerance};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Headline metrics of every model of a run: `model → metric → value`.
pub type Metrics = BTreeMap<String, BTreeMap<String, f64>>;

/// A committed reference: the metrics of a run and why they became the baseline.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Baseline {
    /// The spec the baseline was made from.
    pub spec_name: String,
    /// Its hash.
    pub spec_hash: String,
    /// Why the baseline was (re)made.
    pub reason: String,
    /// Commit of the run.
    pub git_commit: String,
    /// Seconds since the Unix epoch when it was written.
    pub created_unix: u64,
    /// The metrics.
    pub metrics: Metrics,
}

/// The metrics `check` compares: whole-horizon test MAE (all, seen, novel), PSNR and SSIM in
/// both conventions, and MAE at the first and last horizon step, on taxels, mean over seeds.
pub fn headline_metrics(manifest: &Manifest, records: &[ResultRecord]) -> Metrics {
    let summary = Summary::new(manifest, records);
    let test = |t: &TrialScore| t.role.is_test();
    let mut out = Metrics::new();
    for r in &summary.models {
        let name = &r.cell.model;
        let mut m = BTreeMap::new();
        let mut put = |key: String, metric, steps, keep: &dyn Fn(&TrialScore) -> bool| {
            if let Some(s) = summary.stat(name, Space::Taxels, metric, steps, keep) {
                m.insert(key, s.mean);
            }
        };
        put("mae".into(), Metric::Mae, Steps::Whole, &test);
        put("mae_seen".into(), Metric::Mae, Steps::Whole, &|t| t.role == Role::TestSeen);
        put("mae_novel".into(), Metric::Mae, Steps::Whole, &|t| t.role == Role::TestNovel);
        put("mae_t1".into(), Metric::Mae, Steps::At(0), &test);
        put(format!("mae_t{}", r.horizon), Metric::Mae, Steps::At(r.horizon - 1), &test);
        put("psnr_study".into(), Metric::PsnrStudy, Steps::Whole, &test);
        put("psnr_standard".into(), Metric::PsnrStandard, Steps::Whole, &test);
        put("ssim_study".into(), Metric::SsimStudy, Steps::Whole, &test);
        put("ssim_standard".into(), Metric::SsimStandard, Steps::Whole, &test);
        out.insert(name.clone(), m);
    }
    out
}

/// Whether lower values of `metric` are better, and its tolerance.
fn rule<'a>(metric: &str, spec: &'a CheckSpec) -> (bool, &'a Tolerance) {
    if metric.starts_with("mae") {
        (true, &spec.mae)
    } else if metric.starts_with("psnr") {
        (false, &spec.psnr)
    } else {
        (false, &spec.ssim)
    }
}

/// One compared metric.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    /// Model name.
    pub model: String,
    /// Metric name.
    pub metric: String,
    /// Baseline value (`None`: new metric).
    pub baseline: Option<f64>,
    /// This run's value (`None`: the run lacks it).
    pub current: Option<f64>,
    /// Whether it moved past its tolerance in the worse direction, or went missing.
    pub regressed: bool,
}

/// Compares `current` with `baseline` metric by metric.
pub fn compare(current: &Metrics, baseline: &Metrics, spec: &CheckSpec) -> Vec<Comparison> {
    let mut out = Vec::new();
    let models: std::collections::BTreeSet<&String> = current.keys().chain(baseline.keys()).collect();
    for model in models {
        let (cur, base) = (current.get(model), baseline.get(model));
        let metrics: std::collections::BTreeSet<&String> =
            cur.into_iter().flat_map(|m| m.keys()).chain(base.into_iter().flat_map(|m| m.keys())).collect();
        for metric in metrics {
            let c = cur.and_then(|m| m.get(metric)).copied();
            let b = base.and_then(|m| m.get(metric)).copied();
            let regressed = match (b, c) {
                (Some(b), Some(c)) => {
                    let (lower_better, tol) = rule(metric, spec);
                    let worse = if lower_better { c - b } else { b - c };
                    // Written so that a NaN metric counts as a regression.
                    #[allow(clippy::neg_cmp_op_on_partial_ord)]
                    let regressed = !(worse <= tol.abs + tol.rel * b.abs());
                    regressed
                }
                (Some(_), None) => true,
                (None, _) => false,
            };
            out.push(Comparison { model: model.clone(), metric: metric.clone(), baseline: b, current: c, regressed });
        }
    }
    out
}

/// The comparisons that moved at all, as a table, with the verdict column.
pub fn render(comparisons: &[Comparison]) -> String {
    let mut table = comfy_table::Table::new();
    table
        .load_style(comfy_table::presets::UTF8_FULL)
        .set_header(vec!["model", "metric", "baseline", "current", "change", "verdict"]);
    let fmt = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.6}"));
    let mut moved = 0;
    for c in comparisons.iter().filter(|c| c.regressed || c.baseline != c.current) {
        moved += 1;
        let change = match (c.baseline, c.current) {
            (Some(b), Some(a)) => format!("{:+.6}", a - b),
            _ => "—".into(),
        };
        let verdict = if c.regressed {
            "REGRESSION"
        } else if c.baseline.is_none() {
            "new"
        } else {
            "within tolerance"
        };
        table.add_row(vec![c.model.clone(), c.metric.clone(), fmt(c.baseline), fmt(c.current), change, verdict.into()]);
    }
    if moved == 0 {
        format!("all {} metrics equal the baseline\n", comparisons.len())
    } else {
        format!("{table}\n{moved} of {} metrics moved\n", comparisons.len())
    }
}

/// Reads a baseline file, naming it in errors.
pub fn read_baseline(path: &Path) -> anyhow::Result<Baseline> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: cannot read baseline: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: not a valid baseline: {e}", path.display()))
}

/// Checks the results in `dir` against `baseline` with the spec's tolerances times `scale`
/// (1 in CI; more for arithmetic that rounds differently, a GPU's); returns the report and
/// whether it passed.
pub fn check(dir: &Path, baseline: &Path, scale: f64) -> anyhow::Result<(String, bool)> {
    let crate::report::Results { manifest, records, .. } = crate::report::load_results(dir)?;
    let spec = &manifest.spec.check;
    let scaled = |t: &Tolerance| Tolerance { abs: t.abs * scale, rel: t.rel * scale };
    let spec = CheckSpec { mae: scaled(&spec.mae), psnr: scaled(&spec.psnr), ssim: scaled(&spec.ssim) };
    let base = read_baseline(baseline)?;
    let comparisons = compare(&headline_metrics(&manifest, &records), &base.metrics, &spec);
    let passed = !comparisons.iter().any(|c| c.regressed);
    Ok((render(&comparisons), passed))
}

/// Writes the metrics of the results in `dir` as the baseline at `path`, with the reason.
pub fn update_baseline(dir: &Path, path: &Path, reason: &str) -> anyhow::Result<Baseline> {
    anyhow::ensure!(!reason.trim().is_empty(), "a baseline update needs a reason (--reason \"...\")");
    let crate::report::Results { manifest, records, .. } = crate::report::load_results(dir)?;
    let baseline = Baseline {
        spec_name: manifest.spec_name.clone(),
        spec_hash: manifest.spec_hash.clone(),
        reason: reason.to_string(),
        git_commit: crate::record::git_commit(),
        created_unix: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
        metrics: headline_metrics(&manifest, &records),
    };
    crate::common::write_atomic(path, &serde_json::to_vec_pretty(&baseline)?)?;
    Ok(baseline)
}
