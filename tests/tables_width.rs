//! Terminal tables that fit: printed for an 80- or 120-column terminal, every table fits
//! its width and still shows every cell; printed into a log (stdout not a terminal), the
//! tables fit 120 columns; the `tables.txt` file keeps each table whole.

mod common;

use std::path::Path;
use std::process::Command;
use tactile_bench::report::{build_tables, load_results, render, terminal_fit, LOG_WIDTH};
use tactile_bench::spec::Format;

const QUICK: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/results/quick");

fn widest(text: &str) -> usize {
    text.lines().map(|l| l.chars().count()).max().unwrap_or(0)
}

#[test]
fn the_quick_tables_fit_80_and_120_columns_and_show_every_cell() {
    let tables = build_tables(&load_results(Path::new(QUICK)).unwrap());
    let whole = render(&tables, Format::Terminal).unwrap();
    assert!(widest(&whole) > 200, "table 4 is wide in the file: {}", widest(&whole));
    for width in [80, 120] {
        let fitted = terminal_fit(&tables, width);
        assert!(widest(&fitted) <= width, "{width} columns: a line of {}:\n{fitted}", widest(&fitted));
        for t in &tables {
            for cell in t.header.iter().chain(t.rows.iter().flatten()) {
                assert!(fitted.contains(cell.as_str()), "{width} columns, table {}: cell {cell:?} missing", t.id);
            }
        }
    }
    let table4 = terminal_fit(&tables, 120);
    assert!(table4.contains("Table 4: Scores per horizon step on the test split (taxels) (columns 2–"), "{table4}");
}

/// A copy of the quick study's manifest and records in `root/quick`.
fn quick_copy(root: &Path) -> std::path::PathBuf {
    let dir = root.join("quick");
    std::fs::create_dir_all(dir.join("records")).unwrap();
    std::fs::copy(Path::new(QUICK).join("manifest.json"), dir.join("manifest.json")).unwrap();
    for entry in std::fs::read_dir(Path::new(QUICK).join("records")).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, dir.join("records").join(path.file_name().unwrap())).unwrap();
    }
    dir
}

#[test]
fn report_prints_for_the_terminal_and_writes_the_file_whole() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = quick_copy(tmp.path());
    let out = Command::new(env!("CARGO_BIN_EXE_tactile-bench"))
        .args(["report", dir.to_str().unwrap(), "--format", "terminal"])
        .env("COLUMNS", "80")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let printed = String::from_utf8(out.stdout).unwrap();
    assert!(widest(&printed) <= 80, "{printed}");
    let file = std::fs::read(dir.join("tables.txt")).unwrap();
    assert_eq!(
        file,
        std::fs::read(Path::new(QUICK).join("tables.txt")).unwrap(),
        "the file is the whole tables, as committed"
    );
}

#[test]
fn report_into_a_log_prints_tables_at_most_120_columns_wide_with_every_cell() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = quick_copy(tmp.path());
    let out = Command::new(env!("CARGO_BIN_EXE_tactile-bench"))
        .args(["report", dir.to_str().unwrap(), "--format", "terminal"])
        .env_remove("COLUMNS")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let printed = String::from_utf8(out.stdout).unwrap();
    assert_eq!(LOG_WIDTH, 120);
    assert!(widest(&printed) <= LOG_WIDTH, "a line of {} columns:\n{printed}", widest(&printed));
    for t in build_tables(&load_results(&dir).unwrap()) {
        for cell in t.header.iter().chain(t.rows.iter().flatten()) {
            assert!(printed.contains(cell.as_str()), "table {}: cell {cell:?} missing", t.id);
        }
    }
}

#[test]
fn run_into_a_log_prints_tables_at_most_120_columns_wide() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: log\n{}models: [{{name: persistence}}, {{name: drift}}]\nevaluation: {{ ssim: false }}\nslip: {{ forest: {{ trees: 5 }} }}\n",
        common::synthetic_data_yaml(tmp.path())
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = Command::new(env!("CARGO_BIN_EXE_tactile-bench"))
        .args(["run", spec.to_str().unwrap(), "--out", tmp.path().join("results").to_str().unwrap()])
        .env_remove("COLUMNS")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let printed = String::from_utf8(out.stdout).unwrap();
    let whole = std::fs::read_to_string(tmp.path().join("results/log/tables.txt")).unwrap();
    assert!(widest(&whole) > LOG_WIDTH, "table 4 is wider than a log in the file: {}", widest(&whole));
    assert!(printed.contains("Table 4: Scores per horizon step"), "{printed}");
    assert!(widest(&printed) <= LOG_WIDTH, "a line of {} columns:\n{printed}", widest(&printed));
}
