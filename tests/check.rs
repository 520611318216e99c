//! The metric-regression check passes against its own baseline and fails on a planted
//! regression, in each metric's worse direction.

mod common;

use tactile_bench::check::{check, compare, read_baseline, update_baseline, Metrics};
use tactile_bench::models::Registry;
use tactile_bench::runner::{run, RunOptions};
use tactile_bench::spec::CheckSpec;

fn metrics(pairs: &[(&str, f64)]) -> Metrics {
    let mut m = Metrics::new();
    m.insert("m".into(), pairs.iter().map(|(k, v)| (k.to_string(), *v)).collect());
    m
}

#[test]
fn directions_and_tolerances() {
    let spec = CheckSpec::default();
    let base = metrics(&[("mae", 0.0100), ("ssim_study", 0.90), ("psnr_study", 70.0)]);
    let same = compare(&base, &base, &spec);
    assert!(same.iter().all(|c| !c.regressed));
    let better = metrics(&[("mae", 0.0090), ("ssim_study", 0.95), ("psnr_study", 71.0)]);
    assert!(compare(&better, &base, &spec).iter().all(|c| !c.regressed));
    let within = metrics(&[("mae", 0.01005), ("ssim_study", 0.899), ("psnr_study", 69.96)]);
    assert!(compare(&within, &base, &spec).iter().all(|c| !c.regressed));
    let worse = metrics(&[("mae", 0.0110), ("ssim_study", 0.89), ("psnr_study", 69.0)]);
    let regressed: Vec<_> =
        compare(&worse, &base, &spec).into_iter().filter(|c| c.regressed).map(|c| c.metric).collect();
    assert_eq!(regressed, ["mae", "psnr_study", "ssim_study"]);
    let missing = metrics(&[("mae", 0.0100)]);
    assert_eq!(compare(&missing, &base, &spec).iter().filter(|c| c.regressed).count(), 2);
}

#[test]
fn a_run_passes_its_own_baseline_and_fails_a_perturbed_one() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: chk\n{}models: [{{name: persistence}}, {{name: mlp, training: {{epochs: 1}}}}]\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    let baseline = out.dir.join("baseline.json");
    let err = update_baseline(&out.dir, &baseline, " ").unwrap_err().to_string();
    assert!(err.contains("needs a reason"), "{err}");
    update_baseline(&out.dir, &baseline, "first baseline").unwrap();
    let (report, passed) = check(&out.dir, &baseline, 1.0).unwrap();
    assert!(passed, "{report}");
    assert!(report.contains("equal the baseline"), "{report}");

    // Plant a regression: pretend the baseline's MLP was 10 % better than this run.
    let mut b = read_baseline(&baseline).unwrap();
    *b.metrics.get_mut("mlp").unwrap().get_mut("mae").unwrap() *= 0.9;
    let planted = tmp.path().join("planted.json");
    std::fs::write(&planted, serde_json::to_vec(&b).unwrap()).unwrap();
    let (report, passed) = check(&out.dir, &planted, 1.0).unwrap();
    assert!(!passed);
    assert!(report.contains("REGRESSION") && report.contains("mlp"), "{report}");
    // Twenty times the spec's 1 % lets the 11 % rise through; five times does not.
    assert!(check(&out.dir, &planted, 20.0).unwrap().1);
    assert!(!check(&out.dir, &planted, 5.0).unwrap().1);

    // The CLI exits non-zero on it.
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_tactile-bench"))
        .args(["check"])
        .arg(&out.dir)
        .arg("--baseline")
        .arg(&planted)
        .output()
        .unwrap();
    assert!(!status.status.success());
    assert!(String::from_utf8_lossy(&status.stderr).contains("metrics regressed"));
}
