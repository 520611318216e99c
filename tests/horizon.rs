//! Extended horizons (`evaluation.horizon`): recurrent models rolled out past their trained
//! horizon on longer windows, fixed-horizon models kept and marked in tables 3–4.

mod common;

use tactile_bench::models::Registry;
use tactile_bench::record::ResultRecord;
use tactile_bench::runner::{run, RunOptions};

fn yaml(root: &std::path::Path, evaluation: &str) -> String {
    format!(
        "name: hz\n{}preprocess: {{ horizon: 5, stride: 4 }}\nmodels:\n  - name: persistence\n  - name: mlp\n  - name: actp\n    options: {{ hidden: 8 }}\ntraining: {{ epochs: 1 }}\nslip: {{ horizons: [5], forest: {{ trees: 5 }} }}\nevaluation: {evaluation}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(root),
        root.join("results").display()
    )
}

fn table(dir: &std::path::Path, id: &str) -> serde_json::Value {
    let all: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("tables.json")).unwrap()).unwrap();
    all.as_array().unwrap().iter().find(|t| t["id"] == id).unwrap_or_else(|| panic!("no table {id}")).clone()
}

fn row<'a>(t: &'a serde_json::Value, model: &str) -> Vec<&'a str> {
    let r = t["rows"].as_array().unwrap().iter().find(|r| r[0] == model).unwrap_or_else(|| panic!("no row {model}"));
    r.as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect()
}

#[test]
fn recurrent_models_roll_out_past_the_trained_horizon() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = common::write_spec(tmp.path(), &yaml(tmp.path(), "{ ssim: false, horizon: 8, table_steps: [1, 5, 8] }"));
    let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    let rec = |m: &str| ResultRecord::read(&out.dir.join(format!("records/{m}-seed42.json"))).unwrap();
    let (actp, mlp, persistence) = (rec("actp"), rec("mlp"), rec("persistence"));
    assert_eq!((actp.horizon, actp.evaluated_horizon), (5, Some(8)));
    assert_eq!((mlp.horizon, mlp.evaluated_horizon), (5, None));
    assert_eq!(persistence.evaluated_horizon, Some(8));

    // Window counts: c + 8 frames for the extended models, c + 5 for the MLP.
    let spec_v = tactile_bench::spec::load_spec(&spec).unwrap();
    let ds = tactile_bench::data::source::load_dataset(&spec_v.data, &spec_v.preprocess).unwrap();
    let train: Vec<_> = ds.trials.iter().filter(|t| t.folder == "train").collect();
    let scaler = tactile_bench::data::scaler::Scaler::fit(&train);
    for (a, m) in actp.trials.iter().zip(&mlp.trials).filter(|(a, _)| a.role.is_test()) {
        let frames = scaler.apply(ds.trials.iter().find(|t| t.name == a.trial).unwrap()).len();
        assert_eq!(a.windows, frames - 18 + 1, "{}", a.trial);
        assert_eq!(m.windows, frames - 15 + 1, "{}", m.trial);
        assert_eq!((a.taxels.mae.len(), m.taxels.mae.len()), (8, 5));
    }

    // Persistence at t+8 equals an independent computation on the scaled data.
    let score = persistence.trials.iter().find(|t| t.role.is_test()).unwrap();
    let scaled = scaler.apply(ds.trials.iter().find(|t| t.name == score.trial).unwrap());
    let frame = |i: usize| &scaled.tactile[i * 48..(i + 1) * 48];
    let windows = scaled.len() - 18 + 1;
    let expected = (0..windows)
        .map(|s| frame(s + 9).iter().zip(frame(s + 17)).map(|(a, b)| (a - b).abs() as f64).sum::<f64>() / 48.0)
        .sum::<f64>()
        / windows as f64;
    assert!((score.taxels.mae[7] - expected).abs() < 1e-9, "{} vs {expected}", score.taxels.mae[7]);

    // Table 3: whole-horizon MAE over the trained 5 steps, the extended column, n/a for the MLP.
    let t3 = table(&out.dir, "3");
    let header: Vec<&str> = t3["header"].as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect();
    assert_eq!(&header[..4], ["Model", "MAE×100", "MAE×100 t+1..t+8", "MAE×100 x"]);
    let tests: Vec<_> = actp.trials.iter().filter(|t| t.role.is_test()).collect();
    let mean = |f: &dyn Fn(&[f64]) -> f64| tests.iter().map(|t| f(&t.taxels.mae)).sum::<f64>() / tests.len() as f64;
    let whole5 = mean(&|m| m[..5].iter().sum::<f64>() / 5.0);
    let whole8 = mean(&|m| m.iter().sum::<f64>() / 8.0);
    assert_eq!(row(&t3, "ACTP")[1], format!("{:.3}", whole5 * 100.0));
    assert_eq!(row(&t3, "ACTP")[2], format!("{:.3}", whole8 * 100.0));
    assert_eq!(row(&t3, "MLP")[2], "n/a (fixed horizon 5)");
    assert!(t3["caption"].as_str().unwrap().contains("rolled out to t+8"));

    // Table 4: steps 1, 5, 8; the MLP keeps its row with t+8 marked.
    let t4 = table(&out.dir, "4");
    let header: Vec<&str> = t4["header"].as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect();
    assert_eq!(&header[..5], ["Model", "MAE×100 t+1", "MAE×100 t+5", "MAE×100 t+8", "ΔMAE×100 t+8−t+1"]);
    let mlp_row = row(&t4, "MLP");
    assert!(mlp_row[1].parse::<f64>().is_ok() && mlp_row[2].parse::<f64>().is_ok(), "{mlp_row:?}");
    assert_eq!(&mlp_row[3..5], ["n/a (fixed horizon 5)", "n/a (fixed horizon 5)"]);
    let actp_row = row(&t4, "ACTP");
    assert_eq!(actp_row[3], format!("{:.3}", mean(&|m| m[7]) * 100.0));
    assert!(actp_row[4].parse::<f64>().is_ok(), "{actp_row:?}");
    // The figure trace of the extended model reaches t+8; the MLP's stops at t+5.
    assert_eq!(actp.trace.as_ref().unwrap().steps.iter().map(|s| s.step).collect::<Vec<_>>(), [1, 5, 8]);
    assert_eq!(mlp.trace.as_ref().unwrap().steps.iter().map(|s| s.step).collect::<Vec<_>>(), [1, 5]);
}

#[test]
fn evaluation_horizon_is_validated() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = common::write_spec(tmp.path(), &yaml(tmp.path(), "{ horizon: 4, table_steps: [1] }"));
    let err = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("evaluation.horizon: must be >= every model's trained horizon; models[0] (persistence) has horizon 5, got 4"), "{err}");
    let spec = common::write_spec(tmp.path(), &yaml(tmp.path(), "{ horizon: 8, table_steps: [1, 9] }"));
    let err = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("evaluation.table_steps[1]: must be in 1..=8 (evaluation.horizon), got 9"), "{err}");
}
