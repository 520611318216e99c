//! One study's run: its plan (only listed, under `--dry-run`), each fold's ground-truth
//! forest, the selected cells computed under their locks (`--jobs` at once), the work another
//! live process holds left to it and waited for, then the manifest and the tables.

use super::options::{RunOptions, RunOutcome, Selection};
use super::plan::{registered, Inputs, Plan};
use super::study::{ScoreCache, Study};
use super::{cell, dry_run, lock, side_by_side, slip};
use crate::common::write_atomic;
use crate::data::splits::Fold;
use crate::models::Registry;
use crate::record::{self, Manifest};
use crate::recovery::during_run;
use crate::report::report;
use crate::spec::Spec;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Runs the cells of one study (no sweep) of `spec`, read from `path`, sharing evaluated
/// cells through `cache` when given.
pub(super) fn run_study(
    spec: Spec,
    path: &Path,
    registry: &Registry,
    opts: &RunOptions,
    cache: Option<&ScoreCache>,
) -> anyhow::Result<RunOutcome> {
    let inputs = Inputs::load(&spec, path, opts.verbose)?;
    let plan = Plan::new(&spec, path, registry, opts, &inputs)?;
    if opts.dry_run {
        let tables = dry_run::listing(&plan)?;
        return Ok(RunOutcome { dir: plan.dir, tables });
    }
    let study = Study::new(plan, cache);
    // Work another live process is doing in this folder (its lock, [`lock`]) is left to it
    // and waited for before the tables.
    let held_folds = slip::ground_truth_forests(&study)?;
    let held_cells = compute_selected(&study)?;
    wait_for_others(&study, &held_cells, &held_folds)?;
    // The manifest depends on the spec and the build only: every partial run writes the same
    // bytes (atomically), so concurrent cells cannot lose each other's writes.
    write_atomic(&study.plan.dir.join(Manifest::FILE), &serde_json::to_vec_pretty(&manifest(&study))?)?;
    outcome(&study.plan)
}

/// Computes the selected cells that are not cached, `--jobs` at a time, each holding its
/// lock; returns, in order, those another live process holds, to be waited for.
fn compute_selected(study: &Study) -> anyhow::Result<Vec<usize>> {
    let plan = &study.plan;
    let held = Mutex::new(Vec::new());
    let attempt = |i: usize| -> anyhow::Result<()> {
        let stem = plan.cells[i].id.stem();
        if let Some(h) = lock::run_locked(&lock::lock_path(&plan.dir, &stem), || compute(study, i, false))? {
            eprintln!(
                "[{}/{}] {stem}: being computed by {h}; going on, its record is picked up when it appears",
                i + 1,
                plan.cells.len(),
            );
            held.lock().unwrap_or_else(|e| e.into_inner()).push(i);
        }
        Ok(())
    };
    side_by_side::run(
        &to_compute(plan),
        plan.opts.jobs,
        plan.spec.training.threads,
        &|i| plan.cells[i].id.stem(),
        &attempt,
    )?;
    let mut held = held.into_inner().unwrap_or_else(|e| e.into_inner());
    held.sort_unstable();
    Ok(held)
}

/// The selected cells that are not cached, in order; the cached ones are announced.
fn to_compute(plan: &Plan) -> Vec<usize> {
    let mut todo = Vec::new();
    for (i, c) in plan.cells.iter().enumerate().filter(|&(i, _)| plan.opts.select.includes(i)) {
        if plan.cached(c) {
            eprintln!("[{}/{}] {}: cached", i + 1, plan.cells.len(), c.id.stem());
        } else {
            todo.push(i);
        }
    }
    todo
}

/// Computes cell `i` (holding its lock) unless another process has just written its record;
/// `waited`: the cell was left to another process, whose record is taken even under --force.
fn compute(study: &Study, i: usize, waited: bool) -> anyhow::Result<()> {
    let plan = &study.plan;
    let c = &plan.cells[i];
    if (waited || !plan.opts.force) && plan.has_record(c) {
        eprintln!("[{}/{}] {}: computed by another process", i + 1, plan.cells.len(), c.id.stem());
        return Ok(());
    }
    eprintln!("[{}/{}] {}", i + 1, plan.cells.len(), c.id.stem());
    let record = cell::run_cell(study, c).map_err(|e| during_run(e, plan.spec_path, plan.opts.out.as_deref(), i))?;
    record.write(&plan.record_path(c))
}

/// Waits for the cells `held_cells` and the ground-truth forests `held_folds` (with their
/// locks) that other live processes were computing, taking their records (or computing
/// what such a process left undone).
fn wait_for_others(study: &Study, held_cells: &[usize], held_folds: &[(PathBuf, &Fold)]) -> anyhow::Result<()> {
    for &i in held_cells {
        let stem = study.plan.cells[i].id.stem();
        eprintln!("waiting for {stem} (being computed by another process)");
        lock::wait_then(&lock::lock_path(&study.plan.dir, &stem), || compute(study, i, true))?;
    }
    for (path, fold) in held_folds {
        eprintln!("waiting for the ground-truth slip forest (being computed by another process)");
        lock::wait_then(path, || slip::ground_truth_slip(study, fold, false))?;
    }
    Ok(())
}

/// The study's manifest: the spec, its models (and the planned ones it names), the records
/// of every cell and fold, and the table steps.
fn manifest(study: &Study) -> Manifest {
    let plan = &study.plan;
    let (spec, registry) = (plan.spec, plan.registry);
    Manifest {
        schema: record::RECORD_SCHEMA,
        spec_name: spec.name.clone(),
        description: spec.description.clone(),
        spec_hash: study.spec_hash.clone(),
        spec: spec.clone(),
        models: registered(spec, registry).map(|m| m.cell_name()).collect(),
        not_registered: spec
            .models
            .iter()
            .filter_map(|m| registry.planned_reason(&m.name).map(|r| (m.name.clone(), r.to_string())))
            .collect(),
        records: plan.cells.iter().map(Plan::record_file).collect(),
        ground_truth: slip::ground_truth_files(plan),
        table_steps: spec.evaluation.table_steps.clone(),
    }
}

/// What the run leaves behind: the tables, or for a partial run (`--cell`, `--shard`) how to
/// merge its records once every cell has finished.
fn outcome(plan: &Plan) -> anyhow::Result<RunOutcome> {
    let dir = plan.dir.clone();
    if plan.opts.select != Selection::All {
        let ran = (0..plan.cells.len()).filter(|&i| plan.opts.select.includes(i)).count();
        let tables = format!(
            "ran {ran} of {} cells; once every cell has finished, merge with: tactile-bench report {}\n",
            plan.cells.len(),
            dir.display()
        );
        return Ok(RunOutcome { dir, tables });
    }
    let tables = report(&dir, &plan.spec.output.formats, None)?;
    Ok(RunOutcome { dir, tables })
}
