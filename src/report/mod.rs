//! The study's tables (STUDY §8), rendered from result records alone: `run` and `report`
//! produce the same bytes from the same records.

mod aggregate;
pub mod compare;
mod figures;
pub mod html;
pub mod plot;
mod render;
mod results;
mod slip;
mod sweep;
mod table;
mod tables;

pub use aggregate::{Metric, Space, Stat, Steps, Summary};
pub use render::{detect_terminal_width, printed_width, render, terminal_fit, LOG_WIDTH};
pub use results::{load_results, Results};
pub use table::Table;

use crate::record::SweepManifest;
use crate::recovery;
use crate::spec::{FigureSpec, Format};
use std::path::Path;

/// Builds every table from a manifest, its records and its ground-truth slip records.
pub fn build_tables(results: &Results) -> Vec<Table> {
    let mut tables =
        tables::all(&results.manifest, &Summary::new(&results.manifest, &results.records), &results.records);
    tables.extend(slip::table(&results.manifest, &results.records, &results.ground_truth));
    tables
}

/// Whether `dir` is the folder of a label-sensitivity study (it holds `sweep.json`).
fn is_sweep(dir: &Path) -> bool {
    dir.join(SweepManifest::FILE).is_file()
}

/// File name a format is written to inside a results folder (CSV: one file per table).
fn file_name(format: Format, table: Option<&Table>) -> String {
    match (format, table) {
        (Format::Terminal, _) => "tables.txt".into(),
        (Format::Markdown, _) => "tables.md".into(),
        (Format::Latex, _) => "tables.tex".into(),
        (Format::Json, _) => "tables.json".into(),
        (Format::Csv, Some(t)) => format!("table{}.csv", t.id),
        (Format::Csv, None) => "table.csv".into(),
    }
}

/// Width the returned terminal rendering fits (0: none, every table whole).
static TERMINAL_WIDTH: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);

/// Makes [`write_tables`] (and so `run` and `report`) return the tables fitted to a terminal
/// this wide ([`terminal_fit`]), or whole (`None`, the default). The files are unaffected.
pub fn set_terminal_width(width: Option<usize>) {
    TERMINAL_WIDTH.store(width.unwrap_or(0), std::sync::atomic::Ordering::Relaxed);
}

/// Writes the tables in every format atomically into `dir`; returns the terminal rendering
/// (fitted to the width of [`set_terminal_width`], if set).
pub fn write_tables(dir: &Path, tables: &[Table], formats: &[Format]) -> anyhow::Result<String> {
    for &format in formats {
        if format == Format::Csv {
            for t in tables {
                let path = dir.join(file_name(format, Some(t)));
                crate::common::write_atomic(&path, render::csv(t)?.as_bytes())?;
            }
        } else {
            let path = dir.join(file_name(format, None));
            crate::common::write_atomic(&path, render(tables, format)?.as_bytes())?;
        }
    }
    match TERMINAL_WIDTH.load(std::sync::atomic::Ordering::Relaxed) {
        0 => render(tables, Format::Terminal),
        width => Ok(terminal_fit(tables, width)),
    }
}

/// The table formats the spec of a results folder asks for (`output.formats`).
pub fn spec_formats(dir: &Path) -> anyhow::Result<Vec<Format>> {
    let spec = if is_sweep(dir) { SweepManifest::read(dir)?.spec } else { recovery::read_manifest(dir)?.spec };
    Ok(spec.output.formats)
}

/// Re-renders the tables and figures of a results folder from its saved records (no
/// recomputation), and the page showing them all, `index.html` ([`html`]). `figure`
/// overrides the spec's choice of taxel signal.
///
/// The folder of a label-sensitivity study (`slip.sweep`, with its `sweep.json`) gets the
/// sweep's tables and figures, from its settings' folders (each of which `report` renders
/// like any study).
pub fn report(dir: &Path, formats: &[Format], figure: Option<&FigureSpec>) -> anyhow::Result<String> {
    if is_sweep(dir) {
        let manifest = SweepManifest::read(dir)?;
        let (tables, figures) = sweep::tables_and_figures(dir, &manifest)?;
        let printed = write_tables(dir, &tables, formats)?;
        html::write(dir, &html::sweep_page(dir, &manifest, &tables, &figures)?)?;
        return Ok(printed);
    }
    let results = load_results(dir)?;
    let spec_figure = &results.manifest.spec.evaluation.figure;
    let mut figures =
        figures::prediction_figures(dir, &results.manifest, &results.records, figure.unwrap_or(spec_figure))?;
    figures.extend(slip::figures(dir, &results.manifest, &results.records, &results.ground_truth)?);
    let tables = build_tables(&results);
    let printed = write_tables(dir, &tables, formats)?;
    html::write(dir, &html::study_page(dir, &results, &tables, &figures)?)?;
    Ok(printed)
}
