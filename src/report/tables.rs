//! Tables 1–4 of STUDY §8 from a [`Summary`].

use super::aggregate::{Draw, Metric, Space, Stat, Steps, Summary};
use super::compare::{self, CompareOptions, Split};
use super::table::Table;
use crate::data::splits::Role;
use crate::eval::TrialScore;
use crate::record::{Manifest, ResultRecord};

/// Formats a statistic: `mean` for one seed, `mean ± std` for several; `—` when absent.
fn cell(stat: Option<Stat>, scale: f64, decimals: usize) -> String {
    match stat {
        None => "—".into(),
        Some(s) if s.n > 1 => format!("{:.*} ± {:.*}", decimals, s.mean * scale, decimals, s.std * scale),
        Some(s) => format!("{:.*}", decimals, s.mean * scale),
    }
}

/// The cell of a model at a step it was not scored at.
fn fixed(horizon: usize) -> String {
    format!("n/a (fixed horizon {horizon})")
}

/// The longest scored horizon when some model was rolled out past its trained horizon.
fn extended_horizon(s: &Summary) -> Option<usize> {
    s.models.iter().filter(|r| r.evaluated_horizon.is_some()).map(|r| r.scored_horizon()).max()
}

/// Caption sentence for extended rollouts.
fn extended_note(s: &Summary) -> String {
    match extended_horizon(s) {
        Some(n) => format!(
            " Models that can extend were rolled out to t+{n} at evaluation (evaluation.horizon), on windows of \
             context + {n} frames (fewer windows per trial than at the trained horizon); n/a: the model predicts \
             a fixed horizon."
        ),
        None => String::new(),
    }
}

fn mark(b: bool) -> String {
    if b { "✓" } else { "×" }.into()
}

fn is_test(t: &TrialScore) -> bool {
    t.role.is_test()
}

/// Every table, in order; tables with nothing to show are left out. `records`: every cell's
/// record (table 3's paired comparison with persistence).
pub fn all(manifest: &Manifest, s: &Summary, records: &[ResultRecord]) -> Vec<Table> {
    let mut tables = vec![features(manifest, s), per_object(s), whole_horizon(manifest, s, Space::Taxels, records)];
    if s.models.iter().any(|r| r.model.features.image) {
        tables.push(whole_horizon(manifest, s, Space::Image, records));
    }
    tables.push(per_step(manifest, s));
    tables
}

/// The caption sentence for a run whose test windows were thinned (`evaluation.test_stride`),
/// else nothing.
pub fn test_stride_note(manifest: &Manifest) -> String {
    match manifest.spec.evaluation.test_stride {
        1 => String::new(),
        s => format!(" Test trials are scored on one window in {s} (evaluation.test_stride = {s}; the study scores every window)."),
    }
}

fn seeds_note(s: &Summary) -> String {
    match s.max_seeds() {
        1 => "One seed.".into(),
        n => format!("Mean ± standard deviation over {n} seeds (each seed: mean over trials)."),
    }
}

fn features(manifest: &Manifest, s: &Summary) -> Table {
    let rows = s
        .models
        .iter()
        .map(|r| {
            let (m, f) = (&r.model, &r.model.features);
            vec![
                m.display_name.clone(),
                mark(f.action_conditioned),
                mark(f.optical_flow),
                mark(f.stochastic),
                mark(f.image),
                mark(f.linear),
                mark(f.encoder_decoder),
                m.representation.label(),
                m.parameters.to_string(),
            ]
        })
        .collect();
    let mut caption = "AC: action-conditioned; OF: optical flow; St: stochastic; E-D: encoder-decoder. \
        Params: trainable scalars."
        .to_string();
    if !manifest.not_registered.is_empty() {
        let names: Vec<&str> = manifest.not_registered.iter().map(|(n, _)| n.as_str()).collect();
        caption.push_str(&format!(" Not registered in this build, so not run: {}.", names.join(", ")));
    }
    Table {
        id: "1".into(),
        title: "Model features".into(),
        header: ["Model", "AC", "OF", "St", "Image", "Linear", "E-D", "Input", "Params"].map(String::from).to_vec(),
        rows,
        caption,
    }
}

fn per_object(s: &Summary) -> Table {
    let train_objects = s.objects(|r| r == Role::Train);
    let test_objects = s.objects(Role::is_test);
    let mut header = vec!["Model".to_string()];
    header.extend(train_objects.iter().map(|o| format!("{o} (train)")));
    header.extend(test_objects.iter().map(|o| format!("{o} (test)")));
    header.extend(["Seen", "Novel", "Dif"].map(String::from));
    let rows = s
        .models
        .iter()
        .map(|r| {
            let name = &r.cell.model;
            let mae = |keep: &dyn Fn(&TrialScore) -> bool| s.stat(name, Space::Taxels, Metric::Mae, Steps::Whole, keep);
            let mut row = vec![r.model.display_name.clone()];
            row.extend(train_objects.iter().map(|&o| cell(mae(&|t| t.role == Role::Train && t.object == o), 100.0, 3)));
            row.extend(test_objects.iter().map(|&o| cell(mae(&|t| t.role.is_test() && t.object == o), 100.0, 3)));
            let seen = mae(&|t| t.role == Role::TestSeen);
            let novel = mae(&|t| t.role == Role::TestNovel);
            row.push(cell(seen, 100.0, 3));
            row.push(cell(novel, 100.0, 3));
            let dif = match (seen, novel) {
                (Some(a), Some(b)) => Some(Stat { mean: a.mean - b.mean, std: 0.0, n: 1 }),
                _ => None,
            };
            row.push(cell(dif, 100.0, 3));
            row
        })
        .collect();
    Table {
        id: "2".into(),
        title: "MAE × 100 per object".into(),
        header,
        rows,
        caption: format!(
            "Whole-horizon MAE on the normalised 48 taxels (image models: predictions downsampled to 4×4), \
             mean over each object's trials; train objects are scored on their train trials. \
             Seen/Novel: test trials of objects in / not in train; Dif = Seen − Novel (of the means). {}",
            seeds_note(s)
        ),
    }
}

/// The model table 3 compares every other model with.
const FLOOR: &str = "persistence";

/// Bootstrap resamples and seed of table 3's comparison with persistence.
const FLOOR_RESAMPLES: usize = 10_000;

/// Table 3's two cells comparing `model` with persistence over the test trials: the mean
/// whole-horizon MAE difference × 100 with its 95 % bootstrap interval, and the verdict mark
/// with the Wilcoxon p (the legend is in the caption). `—` where no trial pairs.
fn versus_floor(records: &[ResultRecord], model: &str) -> [String; 2] {
    if model == FLOOR {
        return ["—".into(), "(reference)".into()];
    }
    let options = CompareOptions {
        a: model.to_string(),
        b: FLOOR.to_string(),
        metric: Metric::Mae,
        space: Space::Taxels,
        split: Split::Test,
        step: None,
        resamples: FLOOR_RESAMPLES,
        seed: 0,
    };
    let Ok(c) = compare::compare(records, &options) else { return ["—".into(), "—".into()] };
    let (b, w) = (&c.bootstrap, &c.wilcoxon);
    let significant = w.p < 0.05;
    let mark = if b.ci_high < 0.0 && significant {
        "✓"
    } else if b.ci_low > 0.0 && significant {
        "×"
    } else {
        "~"
    };
    let p = if w.p < 1e-3 { format!("{:.1e}", w.p) } else { format!("{:.3}", w.p) };
    [
        format!("{:+.3} [{:+.3}, {:+.3}]", 100.0 * c.mean_diff, 100.0 * b.ci_low, 100.0 * b.ci_high),
        format!("{mark} (p {p})"),
    ]
}

fn whole_horizon(manifest: &Manifest, s: &Summary, space: Space, records: &[ResultRecord]) -> Table {
    let (id, title, what) = match space {
        Space::Taxels => ("3", "Whole-horizon scores on the test split (taxels)", "the normalised 48 taxels of every model (image models: predictions downsampled to 4×4); SSIM on both frames upsampled bicubically to 32×32"),
        Space::Image => ("3b", "Whole-horizon scores on the test split (images, as the study scored them)", "each image model's own tactile images"),
    };
    let extended = extended_horizon(s);
    // The comparison with persistence: in the taxel table, when persistence was run.
    let floor = space == Space::Taxels && s.models.iter().any(|r| r.cell.model == FLOOR);
    let row = |r: &ResultRecord, label: String, draw: Draw| {
        let name = &r.cell.model;
        let st = |m| s.stat_of(name, draw, space, m, Steps::Whole, is_test);
        let mut row = vec![label, cell(st(Metric::Mae), 100.0, 3)];
        if let Some(n) = extended {
            row.push(if r.scored_horizon() >= n {
                cell(s.stat_of(name, draw, space, Metric::Mae, Steps::Extended, is_test), 100.0, 3)
            } else {
                fixed(r.horizon)
            });
        }
        if space == Space::Taxels {
            row.extend((0..3).map(|a| cell(st(Metric::MaeAxis(a)), 100.0, 3)));
        }
        row.push(cell(st(Metric::PsnrStudy), 1.0, 2));
        row.push(cell(st(Metric::PsnrStandard), 1.0, 2));
        row.push(cell(st(Metric::SsimStudy), 1.0, 4));
        row.push(cell(st(Metric::SsimStandard), 1.0, 4));
        if floor {
            match draw {
                Draw::Mean => row.extend(versus_floor(records, name)),
                Draw::Best => row.extend(["—".to_string(), "—".to_string()]),
            }
        }
        row
    };
    let mut rows = Vec::new();
    let mut sampled = Vec::new();
    for r in s.models.iter().filter(|r| space == Space::Taxels || r.model.features.image) {
        rows.push(row(r, r.model.display_name.clone(), Draw::Mean));
        let n = s.samples(&r.cell.model);
        if n > 1 {
            rows.push(row(r, format!("{} (best of {n})", r.model.display_name), Draw::Best));
            sampled.push(format!("{} ({n} samples)", r.model.display_name));
        }
    }
    let sampling_note = if sampled.is_empty() {
        String::new()
    } else {
        format!(
            " Stochastic models ({}): the model's row is the mean over the samples drawn per window; \
             \"best of N\" scores, per window, the sample with the lowest whole-horizon MAE (chosen \
             against the ground truth, as video-prediction papers report it).",
            sampled.join(", ")
        )
    };
    let mut header = vec!["Model".to_string(), "MAE×100".to_string()];
    if let Some(n) = extended {
        header.push(format!("MAE×100 t+1..t+{n}"));
    }
    if space == Space::Taxels {
        header.extend(["MAE×100 x", "MAE×100 y", "MAE×100 z"].map(String::from));
    }
    header.extend(["PSNR‡ dB", "PSNR dB", "SSIM‡", "SSIM"].map(String::from));
    let floor_note = if floor {
        header.extend(["ΔMAE×100 vs Persistence [95 % CI]", "Beats Persistence? (Wilcoxon p)"].map(String::from));
        format!(
            " vs Persistence: the mean over (seed, fold, test trial) pairs of the model's whole-horizon MAE minus \
             persistence's, × 100, with its paired-bootstrap 95 % interval ({FLOOR_RESAMPLES} resamples, seed 0) and \
             the two-sided Wilcoxon signed-rank p; ✓ beats persistence (the interval below 0 and p < 0.05), \
             × persistence is better (the interval above 0 and p < 0.05), ~ no significant difference or the two \
             tests disagree (`tactile-bench compare --a MODEL --b persistence` gives the details)."
        )
    } else {
        String::new()
    };
    Table {
        id: id.into(),
        title: title.into(),
        header,
        rows,
        caption: format!(
            "Mean over the horizon steps and over the test trials (seen and novel), on {what}. \
             ‡ study conventions: PSNR = 20·log10(255/RMSE) on [0, 1] data (standard + 48.13 dB); \
             SSIM with a 32-wide Gaussian window (σ 1.5) and zero padding, averaged over all steps. \
             Unmarked: standard PSNR (peak 1) and SSIM (11×11 Gaussian, σ 1.5, valid region).{sampling_note}{floor_note}{} {}{}",
            extended_note(s),
            seeds_note(s),
            test_stride_note(manifest)
        ),
    }
}

fn per_step(manifest: &Manifest, s: &Summary) -> Table {
    let steps = &manifest.table_steps;
    let (first, last) = (steps.first().copied().unwrap_or(1), steps.last().copied().unwrap_or(1));
    let mut header = vec!["Model".to_string()];
    let groups = [
        (Metric::Mae, "MAE×100", 100.0, 3),
        (Metric::PsnrStudy, "PSNR‡", 1.0, 2),
        (Metric::PsnrStandard, "PSNR", 1.0, 2),
        (Metric::SsimStudy, "SSIM‡", 1.0, 4),
        (Metric::SsimStandard, "SSIM", 1.0, 4),
    ];
    for (i, (_, label, _, _)) in groups.iter().enumerate() {
        header.extend(steps.iter().map(|k| format!("{label} t+{k}")));
        if i == 0 {
            header.push(format!("ΔMAE×100 t+{last}−t+{first}"));
        }
    }
    let rows = s
        .models
        .iter()
        .map(|r| {
            let name = &r.cell.model;
            let mut row = vec![r.model.display_name.clone()];
            let scored = r.scored_horizon();
            for (i, &(metric, _, scale, dec)) in groups.iter().enumerate() {
                let at = |k: usize| s.stat(name, Space::Taxels, metric, Steps::At(k - 1), is_test);
                row.extend(steps.iter().map(|&k| if k > scored { fixed(r.horizon) } else { cell(at(k), scale, dec) }));
                if i == 0 {
                    if last > scored {
                        row.push(fixed(r.horizon));
                        continue;
                    }
                    let growth = match (at(first), at(last)) {
                        (Some(a), Some(b)) => Some(Stat { mean: b.mean - a.mean, std: 0.0, n: 1 }),
                        _ => None,
                    };
                    row.push(cell(growth, scale, dec));
                }
            }
            row
        })
        .collect();
    Table {
        id: "4".into(),
        title: "Scores per horizon step on the test split (taxels)".into(),
        header,
        rows,
        caption: format!(
            "Test trials (seen and novel), scores as in table 3 at single horizon steps; ΔMAE is the growth \
             of the mean MAE from the first to the last listed step. ‡ study conventions.{} {}{}",
            extended_note(s),
            seeds_note(s),
            test_stride_note(manifest)
        ),
    }
}
