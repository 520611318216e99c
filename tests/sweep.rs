//! A label-sensitivity study (`slip.sweep`): every CUSUM setting of the grid is a study of
//! its own, scored from cells trained once; its folders give the tables of plain runs with
//! that setting, and the sweep's tables rank the models per setting.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use tactile_bench::models::Registry;
use tactile_bench::runner::{run, RunOptions};

const BIN: &str = env!("CARGO_BIN_EXE_tactile-bench");

/// A synthetic study of three models; `slip` is its slip block.
fn spec(root: &Path, file: &str, name: &str, slip: &str) -> PathBuf {
    let yaml = format!(
        "name: {name}\n{}preprocess: {{ stride: 2 }}\nmodels: [{{name: persistence}}, {{name: mlp}}, {{name: mlp_ac}}]\n\
         training: {{ epochs: 2, patience: 0 }}\nevaluation: {{ ssim: false }}\nslip: {slip}\nseeds: [1]\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(root),
        root.join("results").display()
    );
    let path = root.join(file);
    std::fs::write(&path, yaml).unwrap();
    path
}

fn log_of(spec: &Path, extra: &[&str]) -> String {
    let o = Command::new(BIN).arg("run").arg(spec).args(extra).stdout(Stdio::null()).output().unwrap();
    let log = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{log}");
    log
}

#[test]
fn a_sweep_trains_once_scores_every_setting_as_a_plain_run_would_and_ranks_the_models() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let grid = "{ forest: { trees: 10 }, sweep: { drift_k: [0.0002, 0.0003], threshold_h: [0.0008, 0.001] } }";
    let sweep = spec(root, "sweep.yaml", "sens", grid);
    let log = log_of(&sweep, &[]);
    assert_eq!(log.matches("training on").count(), 2, "mlp and mlp_ac train once: {log}");
    assert_eq!(
        log.matches("re-scoring: trained weights reused").count(),
        6,
        "3 more settings × 2 trained cells: {log}"
    );
    let dir = root.join("results/sens");
    let labels = ["k0.20-h0.80-r0.50", "k0.20-h1.00-r0.50", "k0.30-h0.80-r0.50", "k0.30-h1.00-r0.50"];
    for label in labels {
        assert!(dir.join(label).join("tables.md").is_file(), "{label}");
    }

    // A setting's folder holds what a plain run of the spec with that setting writes.
    let plain = spec(root, "plain.yaml", "plain", "{ forest: { trees: 10 }, drift_k: 0.0002, threshold_h: 0.0008 }");
    let plain_out =
        run(&plain, &Registry::builtin(), &RunOptions { out: Some(root.join("plain")), ..Default::default() }).unwrap();
    assert_eq!(common::table_files(&dir.join(labels[0])), common::table_files(&plain_out.dir));

    // The sweep's tables: one row per setting, the spec's own marked; report renders the same.
    let s1 = std::fs::read_to_string(dir.join("tableS1.csv")).unwrap();
    let lines: Vec<&str> = s1.lines().collect();
    assert_eq!(lines.len(), 5, "{s1}");
    assert!(lines[0].starts_with("#,k (mm/frame),h (mm),reset (mm),slip frames,Persistence,MLP,MLP-AC"), "{s1}");
    assert!(lines[4].starts_with("4*,0.30,1.00,0.50,"), "{s1}");
    let fraction = |line: &str| line.split(',').nth(4).unwrap().trim_end_matches(" %").parse::<f64>().unwrap();
    // A lower threshold labels at least as many frames, at either drift.
    assert!(fraction(lines[1]) >= fraction(lines[2]) && fraction(lines[3]) >= fraction(lines[4]), "{s1}");
    assert!(std::fs::read_to_string(dir.join("tableS2.csv")).unwrap().contains("ranked first"));
    for f in ["sweep-score-t10.png", "sweep-score-t10.svg", "sweep-rank-t10.png", "sweep-rank-t10.svg"] {
        assert!(dir.join("figures").join(f).is_file(), "{f}");
    }
    let tables = common::table_files(&dir);
    tactile_bench::report::report(&dir, &tactile_bench::report::spec_formats(&dir).unwrap(), None).unwrap();
    assert_eq!(common::table_files(&dir), tables, "report re-renders the sweep's tables");

    // A run again finds everything cached; a new threshold only re-scores.
    let again = log_of(&sweep, &[]);
    assert_eq!((again.matches(": cached").count(), again.matches("re-scoring").count()), (4 * 4, 0), "{again}");
    let wider = spec(root, "sweep.yaml", "sens", &grid.replace("[0.0008, 0.001]", "[0.0008, 0.001, 0.0012]"));
    let listing =
        run(&wider, &Registry::builtin(), &RunOptions { dry_run: true, ..Default::default() }).unwrap().tables;
    assert_eq!(listing.matches(" cached").count(), 12, "{listing}");
    let rescore = listing.lines().filter(|l| l.contains("-seed1") && l.contains("to re-score")).count();
    assert_eq!(rescore, 2 * 2, "2 new settings × 2 trained cells: {listing}");
    assert_eq!(listing.matches("to train").count(), 0, "{listing}");
}

#[test]
fn a_sweep_with_a_bad_setting_names_it() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = spec(tmp.path(), "bad.yaml", "bad", "{ sweep: { threshold_h: [0.001, 0.0004] } }");
    let e = format!("{:#}", run(&bad, &Registry::builtin(), &RunOptions::default()).unwrap_err());
    assert!(e.contains("slip.sweep (setting 2 of 2, k0.30-h0.40-r0.50).reset_level: must be below threshold_h"), "{e}");
    let same = spec(tmp.path(), "same.yaml", "same", "{ sweep: { drift_k: [0.0003, 0.000301] } }");
    let e = format!("{:#}", run(&same, &Registry::builtin(), &RunOptions::default()).unwrap_err());
    assert!(e.contains("two settings share the name k0.30-h1.00-r0.50"), "{e}");
    let sweep = spec(tmp.path(), "sweep.yaml", "sweep", "{ sweep: { drift_k: [0.0002, 0.0003] } }");
    for args in [&["run", "--cell", "0"][..], &["plan"][..]] {
        let o = Command::new(BIN).arg(args[0]).arg(&sweep).args(&args[1..]).output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains("sweep.yaml: slip.sweep: a"), "{args:?}: {e}");
    }
}

#[test]
fn a_list_of_grids_takes_each_setting_once_in_order() {
    let yaml = "sweep:\n  - { drift_k: [0.0002, 0.0003], threshold_h: [0.0008, 0.001] }\n  - { reset_level: [0.00025, 0.0005] }\n";
    let slip: tactile_bench::slip::SlipSpec = serde_yaml_ng::from_str(yaml).unwrap();
    let labels: Vec<String> = slip.sweep_settings().iter().map(|s| s.label()).collect();
    assert_eq!(
        labels,
        ["k0.20-h0.80-r0.50", "k0.20-h1.00-r0.50", "k0.30-h0.80-r0.50", "k0.30-h1.00-r0.50", "k0.30-h1.00-r0.25"],
        "the second grid's k0.30-h1.00-r0.50 is the first grid's"
    );
    assert!(slip.validate("slip").is_empty());
    let empty: tactile_bench::slip::SlipSpec = serde_yaml_ng::from_str("sweep: [{ drift_k: [0.0002] }, {}]\n").unwrap();
    assert_eq!(empty.validate("slip"), ["slip.sweep[1]: must list values of drift_k, threshold_h or reset_level"]);
}
