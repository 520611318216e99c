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

/// The study's learned models (CDNA aside) at the sizes of the authors' fixtures
/// (`tests/fixtures/authors/`: c = 3, h = 2, ACTP's hidden size 8, SVG's nf 4, g 8, z 2,
/// LSTMs 8), trained a few steps from their seeded weights on two windows, then written in
/// the authors' conventions (what `export` writes by default). Read back through
/// `checkpoint:`'s loader under `conventions: authors`, the file predicts what the trained
/// model predicted: the taxel models bit for bit, the image models trained in the harness's
/// orientation to float rounding (their kernels mirrored, their inputs and outputs mirrored
/// back), ACTVP trained in the authors' conventions (STUDY's two output convolutions cannot
/// be written as their one) bit for bit. SVG is compared at a fixed noise draw with the
/// authors' test settings (batch statistics over the windows padded to 16, [p_0, p_i]). With
/// `TACTILE_EXPORT_CHECK=DIR` each model's `DIR/<model>.pt` and its taxels, poses, noise and
/// predictions (`DIR/<model>.safetensors`) are kept, for
/// `tests/fixtures/authors/check_export.py`, which loads them into the authors' PyTorch
/// classes and runs those on the authors' images.
#[test]
fn trained_models_export_for_the_authors_classes() {
    use candle_core::{Device, Tensor};
    use rand::{RngExt, SeedableRng};
    use tactile_bench::data::image::mirror_width;
    use tactile_bench::export::weights_in;
    use tactile_bench::models::svg::Svg;
    use tactile_bench::models::torch_export::save_state_dict;
    use tactile_bench::models::torch_import::load_state_dict;
    use tactile_bench::models::{Batch, Mode, ModelConfig, Representation};
    use tactile_bench::train::{adam::Adam, train_step};
    let tmp = tempfile::tempdir().unwrap();
    let dir = std::env::var_os("TACTILE_EXPORT_CHECK").map_or_else(|| tmp.path().to_path_buf(), Into::into);
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = |options: &str, seed, conventions| ModelConfig {
        context: 3,
        horizon: 2,
        seed,
        options: serde_yaml_ng::from_str(options).unwrap(),
        conventions,
        ..ModelConfig::study()
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut random = |dims: &[usize]| {
        let values: Vec<f32> = (0..dims.iter().product()).map(|_| rng.random_range(0f32..1.0)).collect();
        Tensor::from_vec(values, dims, &Device::Cpu).unwrap()
    };
    let (taxels, poses) = (random(&[2, 5, 48]), random(&[2, 5, 6]));
    let eps = random(&[4, 16, 2]).affine(2.0, -1.0).unwrap();
    let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let relative = |a: &Tensor, b: &Tensor| {
        let (a, b) = (values(a), values(b));
        let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
        a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max) / scale
    };
    let (harness, authors) = (Conventions::Harness, Conventions::Authors);
    let small_svg = "{ nf: 4, g_dim: 8, z_dim: 2, rnn_size: 8 }";
    for (name, options, trained_in) in [
        ("mlp", "{}", harness),
        ("mlp_ac", "{}", harness),
        ("actp", "{hidden: 8}", harness),
        ("actvp", "{}", authors),
        ("pmn", "{}", harness),
        ("pmn_ac", "{}", harness),
        ("pmn_ac_na", "{}", harness),
        ("svg", small_svg, harness),
    ] {
        let model = Registry::builtin().build(name, &cfg(options, 42, trained_in)).unwrap();
        let frames = match model.info().representation {
            Representation::Taxels => taxels.clone(),
            Representation::Image { size } => common::images_of(&taxels, size),
        };
        let batch = Batch { frames, poses: poses.clone(), context: 3, horizon: 2 };
        let mut adam = Adam::new(model.varmap().unwrap(), 1e-2).unwrap();
        for _ in 0..3 {
            train_step(model.as_ref(), &mut adam, &batch, model.info().training.loss).unwrap();
        }
        let pt = dir.join(format!("{name}.pt"));
        save_state_dict(&pt, &weights_in(model.as_ref(), model.varmap().unwrap(), authors).unwrap()).unwrap();
        let mut kept = vec![("taxels", taxels.clone()), ("poses", poses.clone())];
        if name == "svg" {
            // The trained weights as held, with the authors' test settings, on our images
            // padded to 16 windows: the exported file in the authors' conventions on their
            // images, mirrored back, predicts the same.
            let held = tmp.path().join("svg-held.pt");
            save_state_dict(&held, &weights_in(model.as_ref(), model.varmap().unwrap(), harness).unwrap()).unwrap();
            let test_settings =
                "{ nf: 4, g_dim: 8, z_dim: 2, rnn_size: 8, batch_norm_at_test: batch, action: current }";
            let ours = Svg::new(&cfg(test_settings, 7, harness)).unwrap();
            load_state_dict(&ours, &held).unwrap();
            let pad = |t: &Tensor| {
                let mut dims = t.dims().to_vec();
                dims[0] = 14;
                Tensor::cat(&[t, &Tensor::zeros(dims, t.dtype(), t.device()).unwrap()], 0).unwrap()
            };
            let padded = Batch { frames: pad(&batch.frames), poses: pad(&batch.poses), ..batch.clone() };
            let trained = ours.forward_with_noise(&padded, Mode::Eval, &eps).unwrap().narrow(0, 0, 2).unwrap();
            let theirs = Svg::new(&cfg(small_svg, 7, authors)).unwrap();
            load_state_dict(&theirs, &pt).unwrap();
            let mirrored = Batch { frames: mirror_width(&batch.frames).unwrap(), ..batch.clone() };
            let again = mirror_width(&theirs.forward_with_noise(&mirrored, Mode::Eval, &eps).unwrap()).unwrap();
            assert!(relative(&again, &trained) <= 1e-5, "{name}: {}", relative(&again, &trained));
            kept.extend([("eps", eps.clone()), ("predicted", again)]);
        } else {
            let trained = model.forward(&batch, Mode::Eval).unwrap();
            let fresh = Registry::builtin().build(name, &cfg(options, 7, authors)).unwrap();
            load_state_dict(fresh.as_ref(), &pt).unwrap();
            let again = fresh.forward(&batch, Mode::Eval).unwrap();
            if model.info().representation == Representation::Taxels || trained_in == authors {
                assert_eq!(values(&again), values(&trained), "{name}");
            } else {
                assert!(relative(&again, &trained) <= 1e-5, "{name}: {}", relative(&again, &trained));
            }
            kept.push(("predicted", again));
        }
        let kept: Vec<(String, Tensor)> = kept.into_iter().map(|(k, t)| (k.to_string(), t)).collect();
        tactile_bench::common::tensors::save_tensors(
            &dir.join(format!("{name}.safetensors")),
            &kept,
            Default::default(),
        )
        .unwrap();
    }
    // ACTVP with STUDY's two output convolutions has no form in the authors' class.
    let actvp = Registry::builtin().build("actvp", &cfg("{}", 42, harness)).unwrap();
    let err = weights_in(actvp.as_ref(), actvp.varmap().unwrap(), authors).unwrap_err().to_string();
    assert!(err.contains("two output convolutions") && err.contains("cannot hold"), "{err}");
}
