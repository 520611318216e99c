//! `slip.sweep`: a label-sensitivity study, every label setting run as a study of its own
//! that shares the cells' training and evaluation, then the sweep's manifest and tables.

use super::options::{RunOptions, RunOutcome, Selection};
use super::schedule::run_study;
use super::study::ScoreCache;
use crate::common::write_atomic;
use crate::models::Registry;
use crate::record::{self, SweepManifest, SweepSetting};
use crate::report::report;
use crate::slip::SlipSpec;
use crate::spec::Spec;
use std::path::Path;

/// Runs a label-sensitivity study (`slip.sweep`): every label setting as a study of its own
/// in `<results>/<setting>/` (a results folder like any other, its cells' weights shared
/// through the weight store, so the cells train once), then the sweep's tables and figures
/// in `<results>/` ([`crate::report`]). Within the run each cell is evaluated once: the
/// settings re-score its predictions (labels, forests, slip scores).
pub(super) fn run_sweep(spec: Spec, path: &Path, registry: &Registry, opts: &RunOptions) -> anyhow::Result<RunOutcome> {
    anyhow::ensure!(
        opts.select == Selection::All,
        "{}: slip.sweep: a sweep runs every cell of every setting; --cell and --shard are for studies without one",
        path.display()
    );
    let dir = spec.results_dir();
    let own = SlipSpec { sweep: None, ..spec.slip.clone() }.label();
    let settings = spec.slip.sweep_settings();
    let cache = ScoreCache::default();
    let mut listing = String::new();
    let mut manifest_settings = Vec::new();
    for (i, slip) in settings.iter().enumerate() {
        let label = slip.label();
        eprintln!(
            "slip setting {}/{}: {label} (drift k {} mm/frame, threshold h {} mm, reset level {} mm)",
            i + 1,
            settings.len(),
            slip.drift_k * 1e3,
            slip.threshold_h * 1e3,
            slip.reset_level * 1e3
        );
        let out = run_study(setting_spec(&spec, slip, &dir), path, registry, opts, Some(&cache))?;
        if opts.dry_run {
            listing += &format!("slip setting {}/{}, {label}: {}", i + 1, settings.len(), out.tables);
        }
        manifest_settings.push(SweepSetting {
            dir: label.clone(),
            drift_k: slip.drift_k,
            threshold_h: slip.threshold_h,
            reset_level: slip.reset_level,
            is_default: label == own,
        });
    }
    if opts.dry_run {
        return Ok(RunOutcome { dir, tables: listing });
    }
    let manifest = SweepManifest {
        schema: record::RECORD_SCHEMA,
        spec_name: spec.name.clone(),
        description: spec.description.clone(),
        spec_hash: spec.hash(),
        spec: spec.clone(),
        settings: manifest_settings,
    };
    write_atomic(&dir.join(SweepManifest::FILE), &serde_json::to_vec_pretty(&manifest)?)?;
    let tables = report(&dir, &spec.output.formats, None)?;
    Ok(RunOutcome { dir, tables })
}

/// The study of one label setting `slip` of the sweep `spec`: named by its label, in the
/// sweep's results folder `dir`, sharing the sweep's weight store.
fn setting_spec(spec: &Spec, slip: &SlipSpec, dir: &Path) -> Spec {
    let mut variant = spec.clone();
    variant.name = slip.label();
    variant.output.dir = dir.to_path_buf();
    variant.output.weights = Some(spec.weights_dir());
    variant.slip = slip.clone();
    variant
}
