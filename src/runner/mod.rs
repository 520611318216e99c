//! The runner: a spec becomes cells (model × seed × fold); each cell builds its model,
//! trains it if it has parameters, scores every trial, and writes its record; then the
//! tables are rendered from the records.
//!
//! One concern a file, each using only the files above it in this list:
//! - `options.rs`, `keys.rs`, `lock.rs`, `side_by_side.rs`: what a run is asked, the keys of
//!   a cell, the locks of a results folder, cells computed at once;
//! - `plan.rs`: the spec validated, its data, its cells and their keys;
//! - `study.rs`: what the cells share when they compute (scaled trials, slip labels);
//! - `trace.rs`: the trial the figures follow;
//! - `weights.rs`, `slip.rs`: a cell's weights; its slip forests and each fold's ground truth;
//! - `cell.rs`: one cell's training and scoring, and its record;
//! - `throughput.rs`, `dry_run.rs`: timing the models; the cells listed with estimates;
//! - `schedule.rs`, `sweep.rs`: one study run; a label-sensitivity sweep of studies.

mod cell;
mod dry_run;
mod keys;
pub mod lock;
mod options;
mod plan;
mod schedule;
mod side_by_side;
mod slip;
mod study;
mod sweep;
pub mod throughput;
mod trace;
mod weights;

pub use options::{RunOptions, RunOutcome, Selection};
pub use plan::{cell_ids, load_validated, load_validated_on};
pub use weights::cell_weights_dir;

use crate::models::Registry;
use crate::train;
use std::path::Path;

/// Runs every cell of the spec at `path` and writes results and tables.
pub fn run(path: &Path, registry: &Registry, opts: &RunOptions) -> anyhow::Result<RunOutcome> {
    let (mut spec, warnings) = load_validated_on(path, registry, opts.device.as_deref())?;
    if let Some(out) = &opts.out {
        spec.output.dir = out.clone();
    }
    train::set_threads(spec.training.threads);
    for w in &warnings {
        eprintln!("warning: {w}");
    }
    if spec.slip.sweep.is_some() {
        return sweep::run_sweep(spec, path, registry, opts);
    }
    schedule::run_study(spec, path, registry, opts, None)
}
