//! The tables and figures of a label-sensitivity study (`slip.sweep`), from the results
//! folders of its settings alone: per CUSUM setting, each model's slip score (table 5's
//! Score: the mean over test objects) and rank, beside the forest on ground truth and the
//! slip-frame fraction of the setting's labels; then, per model, how its rank moved.

use super::plot::{LineChart, Series, PALETTE};
use super::slip::{fmt, rows, spread, GROUND_TRUTH};
use super::table::Table;
use crate::record::{SweepManifest, SweepSetting};
use std::collections::BTreeSet;
use std::path::Path;

/// One setting's scores at one slip horizon.
struct SettingScores {
    setting: SweepSetting,
    /// Slip-labelled fraction of the train frames (mean over folds).
    fraction: Option<f64>,
    /// Per model (in table order): the score.
    scores: Vec<Option<f64>>,
    /// The forest on ground truth's score.
    truth: Option<f64>,
}

/// Competition ranks (1 = best: highest score; ties share a rank); `None` for a missing score.
fn ranks(scores: &[Option<f64>]) -> Vec<Option<usize>> {
    scores.iter().map(|s| s.map(|v| 1 + scores.iter().flatten().filter(|&&o| o > v).count())).collect()
}

/// The models from best to worst, ties joined by `=`: `MLP-AC > MLP = Persistence`.
fn ranking(models: &[String], scores: &[Option<f64>]) -> String {
    let r = ranks(scores);
    let mut order: Vec<(usize, &String)> = r.iter().zip(models).filter_map(|(r, m)| r.map(|r| (r, m))).collect();
    order.sort();
    let mut out = String::new();
    for (i, (rank, m)) in order.iter().enumerate() {
        if i > 0 {
            out += if order[i - 1].0 == *rank { " = " } else { " > " };
        }
        out += m;
    }
    out
}

/// Per slip horizon, every setting's scores.
type ByHorizon = Vec<(usize, Vec<SettingScores>)>;

/// The scores of every setting at every slip horizon: the models (in table order) and,
/// per horizon, the settings' scores.
fn collect(dir: &Path, manifest: &SweepManifest) -> anyhow::Result<(Vec<String>, ByHorizon)> {
    let mut models: Vec<String> = Vec::new();
    let mut per_setting = Vec::new();
    for s in &manifest.settings {
        let results = super::results::load_results(&dir.join(&s.dir))?;
        let rows = rows(&results.manifest, &results.records, &results.ground_truth);
        for r in rows.iter().filter(|r| r.label != GROUND_TRUTH) {
            if !models.contains(&r.label) {
                models.push(r.label.clone());
            }
        }
        let fractions: Vec<f64> = results.ground_truth.iter().map(|g| g.train_slip_fraction).collect();
        let fraction = (!fractions.is_empty()).then(|| fractions.iter().sum::<f64>() / fractions.len() as f64);
        per_setting.push((s.clone(), fraction, rows));
    }
    let horizons: BTreeSet<usize> =
        per_setting.iter().flat_map(|(_, _, rows)| rows.iter().map(|r| r.horizon)).collect();
    let by_horizon = horizons
        .into_iter()
        .map(|k| {
            let settings = per_setting
                .iter()
                .map(|(setting, fraction, rows)| {
                    let score = |label: &str| {
                        rows.iter().find(|r| r.horizon == k && r.label == label).and_then(|r| spread(r, 3).0)
                    };
                    SettingScores {
                        setting: setting.clone(),
                        fraction: *fraction,
                        scores: models.iter().map(|m| score(m)).collect(),
                        truth: score(GROUND_TRUTH),
                    }
                })
                .collect();
            (k, settings)
        })
        .collect();
    Ok((models, by_horizon))
}

/// Table id for horizon `k`: `S1` (and `S2`) with one slip horizon, else `S1t<k>`.
fn id(n: usize, k: usize, horizons: usize) -> String {
    if horizons == 1 {
        format!("S{n}")
    } else {
        format!("S{n}t{k}")
    }
}

fn mm(v: f64) -> String {
    format!("{:.2}", v * 1e3)
}

/// The per-setting table at horizon `k`.
fn per_setting_table(id: String, k: usize, models: &[String], settings: &[SettingScores]) -> Table {
    let mut header: Vec<String> =
        ["#", "k (mm/frame)", "h (mm)", "reset (mm)", "slip frames"].map(String::from).to_vec();
    header.extend(models.iter().cloned());
    header.extend([GROUND_TRUTH.to_string(), "Ranking".to_string()]);
    let rows = settings
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let r = ranks(&s.scores);
            let mut row = vec![
                format!("{}{}", i + 1, if s.setting.is_default { "*" } else { "" }),
                mm(s.setting.drift_k),
                mm(s.setting.threshold_h),
                mm(s.setting.reset_level),
                s.fraction.map_or("—".into(), |f| format!("{:.1} %", 100.0 * f)),
            ];
            row.extend(s.scores.iter().zip(&r).map(|(v, r)| match (v, r) {
                (Some(_), Some(r)) => format!("{} ({r})", fmt(*v)),
                _ => fmt(*v),
            }));
            row.extend([fmt(s.truth), ranking(models, &s.scores)]);
            row
        })
        .collect();
    Table {
        id,
        title: format!("Slip score and rank per label setting (t+{k})"),
        header,
        rows,
        caption: format!(
            "Each setting labels slip with the one-sided CUSUM on the marker's z (drift k, threshold h, a slip lasting until \
             the statistic falls to the reset level) and scores the same trained cells under those labels: a model's cell is \
             table 5's Score (mean over test objects) with its rank among the models in brackets (1 = best); the forest on \
             ground truth is the reference and not ranked. Slip frames: the labelled fraction of the train frames. * marks \
             the spec's own setting. Each setting's study is in its folder ({}).",
            settings.iter().map(|s| s.setting.dir.as_str()).collect::<Vec<_>>().join(", ")
        ),
    }
}

/// How each model's rank moved over the settings at horizon `k`.
fn stability_table(id: String, k: usize, models: &[String], settings: &[SettingScores]) -> Table {
    let all_ranks: Vec<Vec<Option<usize>>> = settings.iter().map(|s| ranks(&s.scores)).collect();
    let default = settings.iter().position(|s| s.setting.is_default);
    let orders: Vec<String> = settings.iter().map(|s| ranking(models, &s.scores)).collect();
    let distinct: BTreeSet<&String> = orders.iter().collect();
    let rows = models
        .iter()
        .enumerate()
        .map(|(m, name)| {
            let seen: Vec<usize> = all_ranks.iter().filter_map(|r| r[m]).collect();
            let scores: Vec<f64> = settings.iter().filter_map(|s| s.scores[m]).collect();
            let mean = (!seen.is_empty()).then(|| seen.iter().sum::<usize>() as f64 / seen.len() as f64);
            vec![
                name.clone(),
                default.and_then(|d| all_ranks[d][m]).map_or("—".into(), |r| r.to_string()),
                mean.map_or("—".into(), |v| format!("{v:.2}")),
                match (seen.iter().min(), seen.iter().max()) {
                    (Some(lo), Some(hi)) => format!("{lo}–{hi}"),
                    _ => "—".into(),
                },
                format!("{} of {}", seen.iter().filter(|&&r| r == 1).count(), settings.len()),
                fmt(scores.iter().copied().reduce(f64::min)),
                fmt(scores.iter().copied().reduce(f64::max)),
            ]
        })
        .collect();
    let same = default.map(|d| orders.iter().filter(|o| **o == orders[d]).count());
    let held = match (default, same) {
        (Some(d), Some(n)) => format!(
            " The ranking at the spec's own setting ({}) holds in {n} of {} settings.",
            orders[d],
            settings.len()
        ),
        _ => String::new(),
    };
    Table {
        id,
        title: format!("Rank stability over {} label settings (t+{k})", settings.len()),
        header: ["Model", "rank at *", "mean rank", "ranks", "ranked first", "score min", "score max"].map(String::from).to_vec(),
        rows,
        caption: format!(
            "Per model over the settings of the table above: its rank at the spec's own setting (*), its mean, best and worst \
             rank, how often it ranked first, and the range of its score. {} distinct rankings over {} settings.{held}",
            distinct.len(),
            settings.len()
        ),
    }
}

/// Writes `figures/sweep-score-t<k>` and `figures/sweep-rank-t<k>` (PNG and SVG): per
/// model, its score and its rank against the setting's number in the table; returns the two
/// file stems.
fn figures(dir: &Path, k: usize, models: &[String], settings: &[SettingScores]) -> anyhow::Result<[String; 2]> {
    let x = |i: usize| (i + 1) as f64;
    let series = |name: &str, i: usize, values: Vec<Option<f64>>| Series {
        name: name.to_string(),
        points: values.into_iter().enumerate().filter_map(|(j, v)| v.map(|v| (x(j), v))).collect(),
        color: PALETTE[i % PALETTE.len()],
    };
    let mut scores: Vec<Series> = models
        .iter()
        .enumerate()
        .map(|(m, name)| series(name, m, settings.iter().map(|s| s.scores[m]).collect()))
        .collect();
    scores.push(series(GROUND_TRUTH, models.len(), settings.iter().map(|s| s.truth).collect()));
    let all_ranks: Vec<Vec<Option<usize>>> = settings.iter().map(|s| ranks(&s.scores)).collect();
    let rank_series = models
        .iter()
        .enumerate()
        .map(|(m, name)| series(name, m, all_ranks.iter().map(|r| r[m].map(|v| v as f64)).collect()))
        .collect();
    let size = (960, 540);
    let stems = [format!("figures/sweep-score-t{k}"), format!("figures/sweep-rank-t{k}")];
    LineChart {
        title: format!("Slip score (t+{k}) per label setting"),
        x_label: "label setting (# of table S1)".into(),
        y_label: "Score".into(),
        series: scores,
    }
    .write(&dir.join(&stems[0]), size)?;
    LineChart {
        title: format!("Slip rank (t+{k}) per label setting, 1 = best"),
        x_label: "label setting (# of table S1)".into(),
        y_label: "rank".into(),
        series: rank_series,
    }
    .write(&dir.join(&stems[1]), size)?;
    Ok(stems)
}

/// The sweep's tables (per horizon: scores and ranks per setting, then rank stability),
/// writing its figures into `dir`; returns the tables and the figures' file stems.
pub fn tables_and_figures(dir: &Path, manifest: &SweepManifest) -> anyhow::Result<(Vec<Table>, Vec<String>)> {
    let (models, by_horizon) = collect(dir, manifest)?;
    let n = by_horizon.len();
    let (mut tables, mut stems) = (Vec::new(), Vec::new());
    for (k, settings) in &by_horizon {
        stems.extend(figures(dir, *k, &models, settings)?);
        tables.push(per_setting_table(id(1, *k, n), *k, &models, settings));
        tables.push(stability_table(id(2, *k, n), *k, &models, settings));
    }
    Ok((tables, stems))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranks_share_ties_and_skip_missing_scores() {
        assert_eq!(ranks(&[Some(0.2), Some(0.5), None, Some(0.2)]), vec![Some(2), Some(1), None, Some(2)]);
        let models = ["a", "b", "c", "d"].map(String::from);
        assert_eq!(ranking(&models, &[Some(0.2), Some(0.5), None, Some(0.2)]), "b > a = d");
    }
}
