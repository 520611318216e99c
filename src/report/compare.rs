//! `compare A B`: does model A beat model B on a metric, over seeds and test trials?
//!
//! The two models' per-trial scores are paired by (seed, fold, trial): the per-trial value is
//! the trial's mean over its windows (as in the records) of the metric, averaged over the
//! model's trained horizon (or taken at one step). On the differences d = A − B two tests
//! run:
//!
//! - a **paired bootstrap** of the mean difference: `resamples` resamples of the n pairs with
//!   replacement (ChaCha8 from `seed`, so the same inputs give the same interval), the 95 %
//!   percentile interval of the resampled means, and a two-sided p-value from the same
//!   resamples shifted to a zero mean (the null), `(1 + #{|m*| ≥ |m|}) / (1 + resamples)`;
//! - the **Wilcoxon signed-rank test**: zero differences dropped (Wilcoxon's method), tied
//!   |d| given their average rank; exact (the permutation distribution of W+ given the
//!   ranks, ties included) for n ≤ 20 non-zero pairs, else the normal approximation with the
//!   tie correction of the variance and a continuity correction of 0.5. Two-sided.
//!
//! Pairs of the same trial under different seeds are not independent; both tests treat the
//! pairs as the units, as a user comparing two models over seeds and trials does.

use super::aggregate::{Metric, Space};
use crate::data::splits::Role;
use crate::eval::StepScores;
use crate::record::ResultRecord;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Which test trials are paired.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Every test trial (seen and novel).
    Test,
    /// Test trials of objects in train.
    Seen,
    /// Test trials of objects not in train.
    Novel,
}

impl Split {
    fn keeps(self, role: Role) -> bool {
        match self {
            Split::Test => role.is_test(),
            Split::Seen => role == Role::TestSeen,
            Split::Novel => role == Role::TestNovel,
        }
    }
}

/// What to compare and how.
#[derive(Debug, Clone)]
pub struct CompareOptions {
    /// Model A (registered name, as in the records).
    pub a: String,
    /// Model B.
    pub b: String,
    /// The metric.
    pub metric: Metric,
    /// Taxel or image space.
    pub space: Space,
    /// Which trials.
    pub split: Split,
    /// One horizon step (1-based) instead of the mean over the trained horizon.
    pub step: Option<usize>,
    /// Bootstrap resamples.
    pub resamples: usize,
    /// Bootstrap seed.
    pub seed: u64,
}

/// Result of the paired bootstrap.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Bootstrap {
    /// Resamples drawn.
    pub resamples: usize,
    /// Seed of the generator.
    pub seed: u64,
    /// 2.5 % percentile of the resampled mean differences.
    pub ci_low: f64,
    /// 97.5 % percentile.
    pub ci_high: f64,
    /// Two-sided p-value of a zero mean difference (shifted-null resamples).
    pub p: f64,
}

/// Result of the Wilcoxon signed-rank test.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Wilcoxon {
    /// Non-zero differences ranked.
    pub n: usize,
    /// Zero differences dropped.
    pub zeros: usize,
    /// Sum of the ranks of the positive differences.
    pub w_plus: f64,
    /// Normal deviate (normal approximation only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub z: Option<f64>,
    /// Two-sided p-value.
    pub p: f64,
    /// `exact` or `normal`.
    pub method: &'static str,
}

/// Everything `compare` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    /// Model A.
    pub a: String,
    /// Model B.
    pub b: String,
    /// Metric name, e.g. `mae`.
    pub metric: String,
    /// `taxels` or `image`.
    pub space: &'static str,
    /// Which trials.
    pub split: Split,
    /// `whole horizon` or `t+k`.
    pub steps: String,
    /// Whether lower values are better.
    pub lower_is_better: bool,
    /// Pairs (seed, fold, trial).
    pub pairs: usize,
    /// Seeds paired.
    pub seeds: Vec<u64>,
    /// Mean of A over the pairs.
    pub mean_a: f64,
    /// Mean of B.
    pub mean_b: f64,
    /// Mean of A − B.
    pub mean_diff: f64,
    /// The bootstrap.
    pub bootstrap: Bootstrap,
    /// The signed-rank test.
    pub wilcoxon: Wilcoxon,
    /// In words: which model is better and how sure.
    pub verdict: String,
}

/// Metric names on the command line.
pub fn parse_metric(name: &str) -> anyhow::Result<Metric> {
    Ok(match name {
        "mae" => Metric::Mae,
        "mae_x" => Metric::MaeAxis(0),
        "mae_y" => Metric::MaeAxis(1),
        "mae_z" => Metric::MaeAxis(2),
        "psnr" => Metric::PsnrStandard,
        "psnr_study" => Metric::PsnrStudy,
        "ssim" => Metric::SsimStandard,
        "ssim_study" => Metric::SsimStudy,
        other => anyhow::bail!(
            "unknown metric {other:?}; expected mae, mae_x, mae_y, mae_z, psnr, psnr_study, ssim or ssim_study"
        ),
    })
}

fn metric_name(m: Metric) -> String {
    match m {
        Metric::Mae => "mae".into(),
        Metric::MaeAxis(a) => format!("mae_{}", ["x", "y", "z"][a]),
        Metric::PsnrStandard => "psnr".into(),
        Metric::PsnrStudy => "psnr_study".into(),
        Metric::SsimStandard => "ssim".into(),
        Metric::SsimStudy => "ssim_study".into(),
    }
}

/// Per (seed, fold, folder/trial): the trial's value of the metric.
type Values = BTreeMap<(u64, Option<u32>, String), f64>;

fn values(records: &[&ResultRecord], o: &CompareOptions) -> anyhow::Result<Values> {
    let mut out = Values::new();
    for r in records {
        for t in r.trials.iter().filter(|t| o.split.keeps(t.role)) {
            let scores: Option<&StepScores> = match o.space {
                Space::Taxels => Some(&t.taxels),
                Space::Image => t.image.as_ref(),
            };
            let Some(steps) = scores.and_then(|s| o.metric.steps(s)) else { continue };
            let v = match o.step {
                Some(k) => *steps.get(k - 1).ok_or_else(|| {
                    anyhow::anyhow!(
                        "model {} was scored on {} horizon steps; t+{k} does not exist",
                        r.cell.model,
                        steps.len()
                    )
                })?,
                None => {
                    let h = r.horizon.min(steps.len());
                    steps[..h].iter().sum::<f64>() / h as f64
                }
            };
            out.insert((r.cell.seed, r.cell.fold, format!("{}/{}", t.folder, t.trial)), v);
        }
    }
    Ok(out)
}

/// Compares two models of the results folder `dir`.
pub fn compare_dir(dir: &Path, o: &CompareOptions) -> anyhow::Result<Comparison> {
    let results = super::results::load_results(dir)?;
    compare(&results.records, o)
}

/// Compares two models over `records`.
pub fn compare(records: &[ResultRecord], o: &CompareOptions) -> anyhow::Result<Comparison> {
    anyhow::ensure!(o.a != o.b, "compare needs two different models, got {:?} twice", o.a);
    anyhow::ensure!(o.resamples >= 1, "--resamples must be >= 1");
    anyhow::ensure!(o.step != Some(0), "--step is 1-based (t+1 is 1)");
    let mut present: Vec<&str> = records.iter().map(|r| r.cell.model.as_str()).collect();
    present.sort_unstable();
    present.dedup();
    let of = |name: &str| -> anyhow::Result<Vec<&ResultRecord>> {
        let rs: Vec<&ResultRecord> = records.iter().filter(|r| r.cell.model == name).collect();
        anyhow::ensure!(!rs.is_empty(), "model {name:?} is not in these results; they hold: {}", present.join(", "));
        Ok(rs)
    };
    let (va, vb) = (values(&of(&o.a)?, o)?, values(&of(&o.b)?, o)?);
    let pairs: Vec<(f64, f64)> = va.iter().filter_map(|(k, &a)| vb.get(k).map(|&b| (a, b))).collect();
    let space = match o.space {
        Space::Taxels => "taxels",
        Space::Image => "image",
    };
    anyhow::ensure!(
        !pairs.is_empty(),
        "no (seed, fold, trial) has a {} score in {space} space for both {} ({} trials) and {} ({} trials) on the {:?} split",
        metric_name(o.metric),
        o.a,
        va.len(),
        o.b,
        vb.len(),
        o.split
    );
    let mut seeds: Vec<u64> = va.keys().filter(|k| vb.contains_key(*k)).map(|k| k.0).collect();
    seeds.dedup();
    let n = pairs.len() as f64;
    let mean_a = pairs.iter().map(|p| p.0).sum::<f64>() / n;
    let mean_b = pairs.iter().map(|p| p.1).sum::<f64>() / n;
    let diffs: Vec<f64> = pairs.iter().map(|(a, b)| a - b).collect();
    let mean_diff = diffs.iter().sum::<f64>() / n;
    let bootstrap = paired_bootstrap(&diffs, o.resamples, o.seed);
    let wilcoxon = wilcoxon_signed_rank(&diffs);
    let lower_is_better = matches!(o.metric, Metric::Mae | Metric::MaeAxis(_));
    let verdict = verdict(&o.a, &o.b, mean_diff, lower_is_better, &bootstrap, &wilcoxon);
    Ok(Comparison {
        a: o.a.clone(),
        b: o.b.clone(),
        metric: metric_name(o.metric),
        space,
        split: o.split,
        steps: o.step.map_or("whole horizon".into(), |k| format!("t+{k}")),
        lower_is_better,
        pairs: pairs.len(),
        seeds,
        mean_a,
        mean_b,
        mean_diff,
        bootstrap,
        wilcoxon,
        verdict,
    })
}

fn verdict(a: &str, b: &str, diff: f64, lower_is_better: bool, boot: &Bootstrap, w: &Wilcoxon) -> String {
    if diff == 0.0 {
        return format!("no difference between {a} and {b}");
    }
    let a_better = (diff < 0.0) == lower_is_better;
    let (better, worse) = if a_better { (a, b) } else { (b, a) };
    let ci_excludes_zero = boot.ci_low > 0.0 || boot.ci_high < 0.0;
    let wilcoxon_sig = w.p < 0.05;
    match (ci_excludes_zero, wilcoxon_sig) {
        (true, true) => format!("{better} better than {worse} (95 % CI excludes 0, Wilcoxon p < 0.05)"),
        (true, false) => {
            format!("{better} better than {worse} by the bootstrap (CI excludes 0), not by Wilcoxon (p ≥ 0.05)")
        }
        (false, true) => {
            format!("{better} better than {worse} by Wilcoxon (p < 0.05), not by the bootstrap (CI contains 0)")
        }
        (false, false) => {
            let side = if lower_is_better { "lower" } else { "higher" };
            format!("no significant difference at 5 % ({better} has the {side} mean)")
        }
    }
}

/// Paired bootstrap of the mean of `diffs`: percentile 95 % interval and shifted-null
/// two-sided p-value, from `resamples` resamples drawn by ChaCha8 seeded with `seed`.
pub fn paired_bootstrap(diffs: &[f64], resamples: usize, seed: u64) -> Bootstrap {
    let n = diffs.len();
    let mean = diffs.iter().sum::<f64>() / n as f64;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| diffs[rng.random_range(0..n as u32) as usize]).sum::<f64>() / n as f64)
        .collect();
    // Under the null the resampled means are centred at 0: m* − mean.
    let extreme = means.iter().filter(|m| (*m - mean).abs() >= mean.abs()).count();
    means.sort_by(f64::total_cmp);
    Bootstrap {
        resamples,
        seed,
        ci_low: percentile(&means, 0.025),
        ci_high: percentile(&means, 0.975),
        p: (1 + extreme) as f64 / (1 + resamples) as f64,
    }
}

/// Linear-interpolated percentile of sorted `v` (`q` in [0, 1]).
fn percentile(v: &[f64], q: f64) -> f64 {
    let pos = q * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

/// Non-zero differences up to which the signed-rank test is exact.
pub const WILCOXON_EXACT_MAX: usize = 20;

/// Wilcoxon signed-rank test of `diffs` (two-sided; see the module doc).
pub fn wilcoxon_signed_rank(diffs: &[f64]) -> Wilcoxon {
    let nonzero: Vec<f64> = diffs.iter().copied().filter(|d| *d != 0.0).collect();
    let zeros = diffs.len() - nonzero.len();
    let n = nonzero.len();
    if n == 0 {
        return Wilcoxon { n, zeros, w_plus: 0.0, z: None, p: 1.0, method: "exact" };
    }
    // Average ranks of |d|, doubled so that they are integers.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| nonzero[i].abs().total_cmp(&nonzero[j].abs()));
    let mut rank2 = vec![0u64; n];
    let mut tie_term = 0.0;
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && nonzero[order[j + 1]].abs() == nonzero[order[i]].abs() {
            j += 1;
        }
        // Ranks i+1 ..= j+1 share (i+1 + j+1)/2; doubled: i + j + 2.
        for &k in &order[i..=j] {
            rank2[k] = (i + j + 2) as u64;
        }
        let t = (j - i + 1) as f64;
        tie_term += t * t * t - t;
        i = j + 1;
    }
    let w2: u64 = (0..n).filter(|&k| nonzero[k] > 0.0).map(|k| rank2[k]).sum();
    let w_plus = w2 as f64 / 2.0;
    if n <= WILCOXON_EXACT_MAX {
        // counts[s]: sign assignments whose doubled positive-rank sum is s.
        let total: u64 = rank2.iter().sum();
        let mut counts = vec![0f64; total as usize + 1];
        counts[0] = 1.0;
        for &r in &rank2 {
            for s in (r as usize..=total as usize).rev() {
                counts[s] += counts[s - r as usize];
            }
        }
        let all = 2f64.powi(n as i32);
        let below: f64 = counts[..=w2 as usize].iter().sum::<f64>() / all;
        let above: f64 = counts[w2 as usize..].iter().sum::<f64>() / all;
        let p = (2.0 * below.min(above)).min(1.0);
        return Wilcoxon { n, zeros, w_plus, z: None, p, method: "exact" };
    }
    let nf = n as f64;
    let mean = nf * (nf + 1.0) / 4.0;
    let var = nf * (nf + 1.0) * (2.0 * nf + 1.0) / 24.0 - tie_term / 48.0;
    let dev = w_plus - mean;
    let corrected = if dev.abs() <= 0.5 { 0.0 } else { dev - 0.5 * dev.signum() };
    let z = if var > 0.0 { corrected / var.sqrt() } else { 0.0 };
    let p = erfc(z.abs() / std::f64::consts::SQRT_2).min(1.0);
    Wilcoxon { n, zeros, w_plus, z: Some(z), p, method: "normal" }
}

/// The complementary error function, to about 1e-15 relative error: the series
/// erf(x) = 2/√π Σ (−1)^k x^(2k+1) / (k! (2k+1)) for x < 2.5, else the continued fraction
/// of erfc (Lentz's method).
pub fn erfc(x: f64) -> f64 {
    if x < 0.0 {
        return 2.0 - erfc(-x);
    }
    if x < 2.5 {
        let (mut term, mut sum, x2) = (x, x, x * x);
        for k in 1..200 {
            term *= -x2 / k as f64;
            let add = term / (2 * k + 1) as f64;
            sum += add;
            if add.abs() < 1e-17 * sum.abs() {
                break;
            }
        }
        return 1.0 - 2.0 / std::f64::consts::PI.sqrt() * sum;
    }
    // erfc(x) = exp(−x²)/√π · 1/(x + (1/2)/(x + 1/(x + (3/2)/(x + 2/(x + ...))))).
    let tiny = 1e-300;
    let mut f = x;
    let (mut c, mut d) = (x, 0.0);
    for k in 1..300 {
        let a = k as f64 / 2.0;
        d = x + a * d;
        d = if d.abs() < tiny { tiny } else { d };
        c = x + a / c;
        c = if c.abs() < tiny { tiny } else { c };
        d = 1.0 / d;
        let delta = c * d;
        f *= delta;
        if (delta - 1.0).abs() < 1e-16 {
            break;
        }
    }
    (-x * x).exp() / std::f64::consts::PI.sqrt() / f
}

fn fmt_p(p: f64) -> String {
    if p < 1e-3 {
        format!("{p:.2e}")
    } else {
        format!("{p:.4}")
    }
}

/// The comparison as text.
pub fn render(c: &Comparison) -> String {
    let dir = if c.lower_is_better { "lower is better" } else { "higher is better" };
    let w = &c.wilcoxon;
    let b = &c.bootstrap;
    let z = w.z.map_or(String::new(), |z| format!(", z = {z:.4}"));
    format!(
        "compare {a} (A) vs {b_} (B): {metric} ({dir}), {space} space, {split:?} trials, {steps}\n\
         pairs (seed, fold, trial): {pairs} over seeds {seeds:?}\n\
         mean A    {ma:.6}\n\
         mean B    {mb:.6}\n\
         A − B     {md:+.6}  95 % CI [{lo:+.6}, {hi:+.6}] (paired bootstrap, {r} resamples, seed {s})\n\
         p-values  bootstrap {bp}; Wilcoxon signed-rank {wp} ({method}, n = {n}, {zeros} zero differences dropped, W+ = {wplus}{z})\n\
         verdict   {verdict}\n",
        a = c.a,
        b_ = c.b,
        metric = c.metric,
        space = c.space,
        split = c.split,
        steps = c.steps,
        pairs = c.pairs,
        seeds = c.seeds,
        ma = c.mean_a,
        mb = c.mean_b,
        md = c.mean_diff,
        lo = b.ci_low,
        hi = b.ci_high,
        r = b.resamples,
        s = b.seed,
        bp = fmt_p(b.p),
        wp = fmt_p(w.p),
        method = w.method,
        n = w.n,
        zeros = w.zeros,
        wplus = w.w_plus,
        verdict = c.verdict,
    )
}
