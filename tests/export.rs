//! `export`: a trained cell's weights as a PyTorch state dict and as safetensors, with its
//! parameter names; either file, given back as `checkpoint:`, scores exactly as the cell did.

mod common;

use std::path::Path;
use std::process::Command;
use tactile_bench::models::{Conventions, Registry};
use tactile_bench::record::ResultRecord;
use tactile_bench::runner::{run, RunOptions};

/// A synthetic-data study named `name` with the YAML list items `models`.
fn spec(root: &Path, name: &str, models: &str) -> std::path::PathBuf {
    let yaml = format!(
        "name: {name}\n{}preprocess: {{ scaler_fit: train, stride: 4 }}\nmodels:\n{models}training: {{ epochs: 1, threads: 1 }}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(root),
        root.join("results").display()
    );
    let path = root.join(format!("{name}.yaml"));
    std::fs::write(&path, yaml).unwrap();
    path
}

/// The record's per-trial scores and slip results, without the forests' fit times.
fn scores(rec: &ResultRecord) -> serde_json::Value {
    let mut slip = serde_json::to_value(&rec.slip).unwrap();
    for s in slip.as_array_mut().unwrap() {
        s.as_object_mut().unwrap().remove("fit_s");
    }
    serde_json::json!({ "trials": rec.trials, "slip": slip })
}

#[test]
fn an_exported_cell_loaded_back_scores_bit_identically() {
    let tmp = tempfile::tempdir().unwrap();
    let trained = spec(tmp.path(), "trained", "  - name: persistence\n  - name: mlp\n  - name: actp\n");
    let out = run(&trained, &Registry::builtin(), &RunOptions::default()).unwrap();
    let exported = tmp.path().join("exported");
    let mut files = Vec::new();
    for model in ["mlp", "actp"] {
        files.extend(
            tactile_bench::export::export(&out.dir, Some(model), &Registry::builtin(), &exported, Conventions::Harness)
                .unwrap(),
        );
    }
    let names: Vec<String> = files.iter().map(|f| f.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(names, ["mlp-seed42.pt", "mlp-seed42.safetensors", "actp-seed42.pt", "actp-seed42.safetensors"]);

    // The state dict holds the model's PyTorch parameter names, nothing else.
    let mut in_pt: Vec<String> =
        candle_core::pickle::read_all(&files[2]).unwrap().into_iter().map(|(name, _)| name).collect();
    in_pt.sort();
    let lstms = ["lstm1", "lstm2"]
        .map(|l| ["bias_hh_l0", "bias_ih_l0", "weight_hh_l0", "weight_ih_l0"].map(|p| format!("{l}.{p}")));
    let fcs = ["fc1", "fc2"].map(|l| ["bias", "weight"].map(|p| format!("{l}.{p}")));
    let mut expected: Vec<String> = fcs.into_iter().flatten().chain(lstms.into_iter().flatten()).collect();
    expected.sort();
    assert_eq!(in_pt, expected);

    // Each file, given back as the model's checkpoint, scores as the trained cell did.
    let reload = spec(
        tmp.path(),
        "reloaded",
        &format!(
            "  - name: mlp\n    checkpoint: {}\n  - name: actp\n    checkpoint: {}\n",
            files[0].display(),
            files[3].display()
        ),
    );
    let again = run(&reload, &Registry::builtin(), &RunOptions::default()).unwrap();
    for stem in ["mlp-seed42", "actp-seed42"] {
        let a = ResultRecord::read(&out.dir.join(format!("records/{stem}.json"))).unwrap();
        let b = ResultRecord::read(&again.dir.join(format!("records/{stem}.json"))).unwrap();
        assert!(matches!(b.training, Some(tactile_bench::record::Training::Imported { .. })), "{stem}");
        assert_eq!(scores(&a), scores(&b), "{stem}");
    }

    // A cell without weights is named; nothing is written for it.
    let err = tactile_bench::export::export(
        &out.dir,
        Some("persistence"),
        &Registry::builtin(),
        &exported,
        Conventions::Authors,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("cell persistence-seed42") && err.contains("no weights to export"), "{err}");
    assert!(!exported.join("persistence-seed42.pt").exists());

    // The command line says what it wrote.
    let cli = tmp.path().join("cli");
    let o = Command::new(env!("CARGO_BIN_EXE_tactile-bench"))
        .args(["export", out.dir.to_str().unwrap(), "--model", "mlp", "--out", cli.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("wrote") && stdout.contains("mlp-seed42.pt"), "{stdout}");
    assert_eq!(std::fs::read(cli.join("mlp-seed42.pt")).unwrap(), std::fs::read(&files[0]).unwrap());
}

/// The study's taxel models at the sizes of the authors' fixtures (`tests/fixtures/authors/`:
/// c = 3, h = 2, ACTP's hidden size 8), trained a few steps from their seeded weights, then
/// exported: the state dict loads back into a fresh model with the same predictions, bit for
/// bit. With `TACTILE_EXPORT_CHECK=DIR` each model's `DIR/<model>.pt` and its inputs and
/// predictions (`DIR/<model>.safetensors`) are kept, for `tests/fixtures/authors/check_export.py`,
/// which loads them into the authors' PyTorch classes.
#[test]
fn trained_taxel_models_export_for_the_authors_classes() {
    use tactile_bench::models::{Mode, ModelConfig};
    use tactile_bench::train::{adam::Adam, checkpoint::named_weights, train_step};
    let tmp = tempfile::tempdir().unwrap();
    let dir = std::env::var_os("TACTILE_EXPORT_CHECK").map_or_else(|| tmp.path().to_path_buf(), Into::into);
    std::fs::create_dir_all(&dir).unwrap();
    for (name, options) in [("mlp", "{}"), ("mlp_ac", "{}"), ("actp", "{hidden: 8}")] {
        let cfg = |seed| ModelConfig {
            context: 3,
            horizon: 2,
            seed,
            options: serde_yaml_ng::from_str(options).unwrap(),
            ..ModelConfig::study()
        };
        let model = Registry::builtin().build(name, &cfg(42)).unwrap();
        let batch = common::random_batch(model.as_ref(), &cfg(42), 2, 7);
        let mut adam = Adam::new(model.varmap().unwrap(), 1e-2).unwrap();
        for _ in 0..3 {
            train_step(model.as_ref(), &mut adam, &batch, model.info().training.loss).unwrap();
        }
        let predicted = model.forward(&batch, Mode::Eval).unwrap();
        let pt = dir.join(format!("{name}.pt"));
        tactile_bench::models::torch_export::save_state_dict(&pt, &named_weights(model.varmap().unwrap())).unwrap();

        let fresh = Registry::builtin().build(name, &cfg(7)).unwrap();
        tactile_bench::models::torch_import::load_state_dict(fresh.as_ref(), &pt).unwrap();
        let again = fresh.forward(&batch, Mode::Eval).unwrap();
        let values = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(values(&again), values(&predicted), "{name}");

        let tensors = [("frames", &batch.frames), ("poses", &batch.poses), ("predicted", &predicted)]
            .map(|(k, t)| (k.to_string(), t.clone()));
        tactile_bench::common::tensors::save_tensors(
            &dir.join(format!("{name}.safetensors")),
            &tensors,
            Default::default(),
        )
        .unwrap();
    }
}
