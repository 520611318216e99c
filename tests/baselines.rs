//! The classic baselines and the residual option: drift on a constructed sequence, ridge
//! against a closed-form solution computed here independently, every trained model's
//! residual form against its plain form and persistence, and a study running them side by
//! side with table 3's comparison with persistence, re-rendered byte for byte by `report`.

mod common;

use candle_core::{Device, Tensor};
use tactile_bench::data::{WindowRef, TACTILE_DIM};
use tactile_bench::models::{Batch, FitWindows, Mode, Model, ModelConfig, Registry};
use tactile_bench::record::{Manifest, ResultRecord, Training};
use tactile_bench::runner::{run, RunOptions};
use tactile_bench::spec::LossKind;

fn options(yaml: &str) -> serde_yaml_ng::Mapping {
    serde_yaml_ng::from_str(yaml).unwrap()
}

fn build(name: &str, cfg: &ModelConfig) -> Box<dyn Model> {
    Registry::builtin().build(name, cfg).unwrap_or_else(|e| panic!("{name}: {e:#}"))
}

/// `cfg` without its model options (persistence takes none).
fn without_options(cfg: &ModelConfig) -> ModelConfig {
    ModelConfig { options: Default::default(), ..cfg.clone() }
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// A batch of one window whose frame t, channel ch is `f(t, ch)`; poses zero.
fn window(c: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> Batch {
    let frames: Vec<f32> =
        (0..c + h).flat_map(|t| (0..TACTILE_DIM).map(move |ch| (t, ch))).map(|(t, ch)| f(t, ch)).collect();
    Batch {
        frames: Tensor::from_vec(frames, (1, c + h, TACTILE_DIM), &Device::Cpu).unwrap(),
        poses: Tensor::zeros((1, c + h, 6), candle_core::DType::F32, &Device::Cpu).unwrap(),
        context: c,
        horizon: h,
    }
}

#[test]
fn drift_extrapolates_the_slope_of_the_last_k_frames_and_clamps() {
    let (c, h) = (5, 4);
    // Channel 0 rises by 0.05 a frame, channel 1 is quadratic, channel 2 falls towards 0,
    // channel 3 rises towards 1; the others stay at 0.5.
    let f = |t: usize, ch: usize| {
        let t = t as f32;
        match ch {
            0 => 0.1 + 0.05 * t,
            1 => 0.01 * t * t,
            2 => 0.5 - 0.1 * t,
            3 => 0.6 + 0.08 * t,
            _ => 0.5,
        }
    };
    let batch = window(c, h, f);
    for (k, slope1) in [(2, 0.01 * (16.0 - 9.0)), (5, 0.01 * 16.0 / 4.0)] {
        let cfg = ModelConfig { context: c, horizon: h, options: options(&format!("k: {k}")), ..ModelConfig::study() };
        let pred = values(&build("drift", &cfg).forward(&batch, Mode::Eval).unwrap());
        for j in 1..=h {
            let at = |ch: usize| pred[(j - 1) * TACTILE_DIM + ch];
            let jf = j as f32;
            assert!((at(0) - (0.3 + 0.05 * jf)).abs() < 1e-6, "k {k}, t+{j}: {} (linear)", at(0));
            assert!((at(1) - (0.16 + slope1 * jf)).abs() < 1e-6, "k {k}, t+{j}: {} (quadratic)", at(1));
            assert!((at(2) - (0.1 - 0.1 * jf).max(0.0)).abs() < 1e-6, "k {k}, t+{j}: {} (falling)", at(2));
            assert!(at(2) >= 0.0 && (j < 2 || at(2) == 0.0), "k {k}, t+{j}: clamped at 0, got {}", at(2));
            assert!(at(3) <= 1.0 && (j < 2 || at(3) == 1.0), "k {k}, t+{j}: clamped at 1, got {}", at(3));
            assert_eq!(at(4), 0.5);
        }
    }
    // The default k is the whole context, the same as k = c here.
    let default = build("drift", &ModelConfig { context: c, horizon: h, ..ModelConfig::study() });
    let all = build("drift", &ModelConfig { context: c, horizon: h, options: options("k: 5"), ..ModelConfig::study() });
    assert_eq!(
        values(&default.forward(&batch, Mode::Eval).unwrap()),
        values(&all.forward(&batch, Mode::Eval).unwrap())
    );
    for bad in ["k: 1", "k: 6", "slope: 2"] {
        let cfg = ModelConfig { context: c, horizon: h, options: options(bad), ..ModelConfig::study() };
        let err = format!("{:#}", Registry::builtin().build("drift", &cfg).err().unwrap());
        let field = bad.split(':').next().unwrap();
        assert!(err.contains("drift") && err.contains(field), "{bad}: {err}");
    }
}

/// Windows of a random linear system: frames drift with a per-window rate, plus an effect of
/// the poses; `noise` scales independent noise.
fn linear_windows(n: usize, c: usize, h: usize, p: usize, noise: f32, seed: u64) -> (Tensor, Tensor) {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let t = c + h;
    let mut frames = vec![0f32; n * t * TACTILE_DIM];
    let mut poses = vec![0f32; n * t * p];
    for w in 0..n {
        let rate: f32 = rng.random_range(-0.01f32..0.01);
        for i in 0..t {
            for q in 0..p {
                poses[(w * t + i) * p + q] = rng.random_range(0f32..1.0);
            }
            for ch in 0..TACTILE_DIM {
                let base = 0.3 + 0.004 * ch as f32 + rate * i as f32;
                let push = 0.02 * poses[(w * t + i) * p + ch % p];
                frames[(w * t + i) * TACTILE_DIM + ch] = base + push + noise * rng.random_range(-1f32..1.0);
            }
        }
    }
    (
        Tensor::from_vec(frames, (n, t, TACTILE_DIM), &Device::Cpu).unwrap(),
        Tensor::from_vec(poses, (n, t, p), &Device::Cpu).unwrap(),
    )
}

/// Solves `a x = b` (`a` d×d, `b` d×q, row-major) by Gauss-Jordan elimination with partial
/// pivoting.
fn gauss_jordan(mut a: Vec<f64>, mut b: Vec<f64>, d: usize, q: usize) -> Vec<f64> {
    for col in 0..d {
        let pivot = (col..d).max_by(|&i, &j| a[i * d + col].abs().total_cmp(&a[j * d + col].abs())).unwrap();
        for k in 0..d {
            a.swap(col * d + k, pivot * d + k);
        }
        for k in 0..q {
            b.swap(col * q + k, pivot * q + k);
        }
        let p = a[col * d + col];
        for row in 0..d {
            if row == col {
                continue;
            }
            let f = a[row * d + col] / p;
            if f == 0.0 {
                continue;
            }
            for k in 0..d {
                a[row * d + k] -= f * a[col * d + k];
            }
            for k in 0..q {
                b[row * q + k] -= f * b[col * q + k];
            }
        }
    }
    (0..d * q).map(|i| b[i] / a[(i / q) * d + i / q]).collect()
}

#[test]
fn ridge_matches_the_closed_form_solution_computed_independently() {
    let (c, h, p, n, lambda) = (3usize, 2usize, 6usize, 300usize, 0.01f64);
    let (frames, poses) = linear_windows(n, c, h, p, 0.003, 5);
    let cfg = ModelConfig {
        context: c,
        horizon: h,
        pose_dim: p,
        options: options(&format!("lambdas: [{lambda}]")),
        ..ModelConfig::study()
    };
    let model = build("ridge", &cfg);
    assert_eq!(model.info().parameters, (c * 48 + (h + 1) * p + 1) * h * 48);
    assert!(model.info().features.action_conditioned && model.varmap().is_none() && model.fitted_vars().is_some());
    let batch_of = |refs: &[WindowRef]| -> candle_core::Result<Batch> {
        let idx: Vec<u32> = refs.iter().map(|w| w.start as u32).collect();
        let idx = Tensor::new(idx.as_slice(), &Device::Cpu)?;
        Ok(Batch { frames: frames.index_select(&idx, 0)?, poses: poses.index_select(&idx, 0)?, context: c, horizon: h })
    };
    let refs: Vec<WindowRef> = (0..n).map(|start| WindowRef { trial: 0, start }).collect();
    let (train, val) = refs.split_at(250);
    let all = batch_of(&refs).unwrap();
    // Unfitted, ridge is persistence.
    let persistence = build("persistence", &without_options(&cfg)).forward(&all, Mode::Eval).unwrap();
    assert_eq!(values(&model.forward(&all, Mode::Eval).unwrap()), values(&persistence));
    let report = model
        .fit_closed_form(&FitWindows { train, val, batch_size: 64, loss: LossKind::Mse, make_batch: &batch_of })
        .unwrap()
        .unwrap();
    assert_eq!(report.details["lambda"], lambda);
    assert_eq!(report.details["train_windows"], 250);

    // The same regression, written out: features [x_{c-1}, x_i − x_{i−1}, p_{c-1..c+h-1}, 1].
    let f = values(&frames);
    let ps = values(&poses);
    let t = c + h;
    let x = |w: usize, i: usize, ch: usize| f[(w * t + i) * 48 + ch] as f64;
    let row = |w: usize| -> Vec<f64> {
        let mut r: Vec<f64> = (0..48).map(|ch| x(w, c - 1, ch)).collect();
        for i in 1..c {
            r.extend((0..48).map(|ch| (f[(w * t + i) * 48 + ch] - f[(w * t + i - 1) * 48 + ch]) as f64));
        }
        for i in c - 1..t {
            r.extend((0..p).map(|q| ps[(w * t + i) * p + q] as f64));
        }
        r.push(1.0);
        r
    };
    let target = |w: usize| -> Vec<f64> {
        (0..h).flat_map(|j| (0..48).map(move |ch| (j, ch))).map(|(j, ch)| x(w, c + j, ch) - x(w, c - 1, ch)).collect()
    };
    let d = c * 48 + (h + 1) * p + 1;
    let q = h * 48;
    let (mut a, mut b) = (vec![0f64; d * d], vec![0f64; d * q]);
    for w in 0..250 {
        let (r, y) = (row(w), target(w));
        for i in 0..d {
            for j in 0..d {
                a[i * d + j] += r[i] * r[j] / 250.0;
            }
            for j in 0..q {
                b[i * q + j] += r[i] * y[j] / 250.0;
            }
        }
    }
    for i in 0..d - 1 {
        a[i * d + i] += lambda;
    }
    let weights = gauss_jordan(a, b, d, q);
    let pred = values(&model.forward(&all, Mode::Eval).unwrap());
    let mut worst = 0f64;
    for w in 0..n {
        let r = row(w);
        for k in 0..q {
            let expected = x(w, c - 1, k % 48) + (0..d).map(|i| r[i] * weights[i * q + k]).sum::<f64>();
            worst = worst.max((pred[w * q + k] as f64 - expected).abs());
        }
    }
    assert!(worst < 2e-5, "ridge differs from the closed form by {worst}");
}

#[test]
fn ridge_chooses_lambda_on_the_validation_windows() {
    let (c, h, p) = (3, 2, 6);
    let (frames, poses) = linear_windows(200, c, h, p, 0.0005, 9);
    let batch_of = |refs: &[WindowRef]| -> candle_core::Result<Batch> {
        let idx: Vec<u32> = refs.iter().map(|w| w.start as u32).collect();
        let idx = Tensor::new(idx.as_slice(), &Device::Cpu)?;
        Ok(Batch { frames: frames.index_select(&idx, 0)?, poses: poses.index_select(&idx, 0)?, context: c, horizon: h })
    };
    let refs: Vec<WindowRef> = (0..200).map(|start| WindowRef { trial: 0, start }).collect();
    let (train, val) = refs.split_at(160);
    let cfg = ModelConfig {
        context: c,
        horizon: h,
        pose_dim: p,
        options: options("lambdas: [100.0, 0.000001, 1.0]"),
        ..ModelConfig::study()
    };
    let model = build("ridge", &cfg);
    let report = model
        .fit_closed_form(&FitWindows { train, val, batch_size: 50, loss: LossKind::L1, make_batch: &batch_of })
        .unwrap()
        .unwrap();
    // Nearly noise-free linear data: the least regularised fit validates best.
    assert_eq!(report.details["lambda"], 1e-6, "{report:?}");
    let losses: Vec<f64> = report.details["losses"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert!(losses[1] < losses[2] && losses[2] < losses[0], "{losses:?}");
    for bad in ["lambdas: []", "lambdas: [0.0]", "lambda: 1.0"] {
        let err = format!(
            "{:#}",
            Registry::builtin()
                .build("ridge", &ModelConfig { options: options(bad), ..ModelConfig::study() })
                .err()
                .unwrap()
        );
        assert!(err.contains("ridge") && err.contains(bad.split(':').next().unwrap()), "{bad}: {err}");
    }
}

/// Models whose output is exactly zero when every variable is zero (tanh(0), zero
/// convolutions, an LSTM with zero weights).
const ZERO_OUTPUT_AT_ZERO_WEIGHTS: [&str; 5] = ["mlp", "mlp_ac", "actp", "actvp", "pmn_ac_na"];

#[test]
fn residual_adds_the_last_frame_to_every_trained_model_and_starts_as_persistence() {
    let cfg = ModelConfig { context: 3, horizon: 3, ..ModelConfig::study() };
    let residual_cfg = ModelConfig { options: options("residual: true"), ..cfg.clone() };
    let registry = Registry::builtin();
    let mut checked = Vec::new();
    for name in registry.names() {
        let plain = registry.build(name, &cfg).unwrap();
        if plain.varmap().is_none() {
            let err = format!(
                "{:#}",
                registry.build(name, &residual_cfg).err().unwrap_or_else(|| panic!("{name}: residual accepted"))
            );
            assert!(err.contains(name) && err.contains("residual"), "{name}: {err}");
            continue;
        }
        let residual = registry.build(name, &residual_cfg).unwrap();
        assert!(residual.info().residual && !plain.info().residual, "{name}");
        assert_eq!(residual.info().display_name, format!("{} (residual)", plain.info().display_name));
        assert_eq!(residual.info().parameters, plain.info().parameters, "{name}");
        let batch = common::random_batch(plain.as_ref(), &cfg, 2, 4);
        let last = batch.frames.narrow(1, cfg.context - 1, 1).unwrap();
        let expected = plain.forward(&batch, Mode::Eval).unwrap().broadcast_add(&last).unwrap();
        assert_eq!(values(&residual.forward(&batch, Mode::Eval).unwrap()), values(&expected), "{name}: x_(c-1) + f");
        // The same weights train the same way: the loss of f against the changes.
        let loss = residual.training_loss(&batch, LossKind::Mse).unwrap().to_scalar::<f32>().unwrap();
        assert!(loss.is_finite(), "{name}");
        if ZERO_OUTPUT_AT_ZERO_WEIGHTS.contains(&name) {
            for var in residual.varmap().unwrap().all_vars() {
                var.set(&var.as_tensor().zeros_like().unwrap()).unwrap();
            }
            let persistence =
                registry.build("persistence", &without_options(&cfg)).unwrap().forward(&batch, Mode::Eval).unwrap();
            assert_eq!(
                values(&residual.forward(&batch, Mode::Eval).unwrap()),
                values(&persistence),
                "{name}: zero change is persistence"
            );
            checked.push(name);
        }
    }
    assert_eq!(checked, ZERO_OUTPUT_AT_ZERO_WEIGHTS, "every zero-output model was checked against persistence");
    let err = format!(
        "{:#}",
        registry.build("mlp", &ModelConfig { options: options("residual: yes"), ..cfg.clone() }).err().unwrap()
    );
    assert!(err.contains("residual") && err.contains("true or false"), "{err}");
}

#[test]
fn residual_training_loss_is_the_loss_of_the_residual_prediction() {
    let cfg = ModelConfig { context: 4, horizon: 3, options: options("residual: true"), ..ModelConfig::study() };
    for name in ["mlp", "actp"] {
        let model = build(name, &cfg);
        let batch = common::random_batch(model.as_ref(), &cfg, 3, 8);
        for kind in [LossKind::L1, LossKind::Mse] {
            let loss = model.training_loss(&batch, kind).unwrap().to_scalar::<f32>().unwrap();
            let direct = tactile_bench::nn::horizon_loss(
                kind,
                &model.forward(&batch, Mode::Train).unwrap(),
                &batch.target().unwrap(),
            )
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
            assert!((loss - direct).abs() <= 1e-6 * direct.abs().max(1.0), "{name} {kind:?}: {loss} vs {direct}");
        }
    }
}

#[test]
fn list_shows_the_baselines() {
    let list = tactile_bench::cli::list(&Registry::builtin()).unwrap();
    for name in ["persistence", "drift", "ridge"] {
        assert!(list.lines().any(|l| l.contains(&format!(" {name} "))), "{name} missing from list:\n{list}");
    }
    let ridge = list.lines().find(|l| l.contains(" ridge ")).unwrap();
    assert!(ridge.contains("Ridge") && ridge.contains(&((480 + 11 * 6 + 1) * 480).to_string()), "{ridge}");
}

#[test]
fn a_study_of_baselines_and_residual_models_compares_each_with_persistence() {
    let tmp = tempfile::tempdir().unwrap();
    let registry = Registry::builtin();
    let yaml = format!(
        "name: floor\n{}preprocess: {{ stride: 2 }}\nmodels:\n  - name: persistence\n  - name: drift\n    options: {{ k: 3 }}\n  - name: ridge\n  - name: mlp\n  - name: mlp\n    options: {{ residual: true }}\n\
         training: {{ epochs: 2 }}\nevaluation: {{ ssim: false }}\nslip: {{ forest: {{ trees: 5 }} }}\nseeds: [1]\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec, &registry, &RunOptions::default()).unwrap();
    let manifest = Manifest::read(&out.dir).unwrap();
    assert_eq!(manifest.models, ["persistence", "drift", "ridge", "mlp", "mlp+residual"]);
    let record = |stem: &str| ResultRecord::read(&out.dir.join(format!("records/{stem}.json"))).unwrap();
    let (plain, residual) = (record("mlp-seed1"), record("mlp+residual-seed1"));
    assert!(residual.model.residual && !plain.model.residual);
    assert_ne!(plain.provenance.cell_key, residual.provenance.cell_key);
    let ridge = record("ridge-seed1");
    let Some(Training::ClosedForm(fit)) = &ridge.training else {
        panic!("ridge reports its fit: {:?}", ridge.training)
    };
    assert_eq!(fit.method, "closed-form ridge regression");
    let detail = |k: &str| fit.details[k].as_f64().unwrap();
    assert!(detail("lambda") > 0.0 && detail("val_windows") > 0.0, "{fit:?}");
    let ridge_weights = common::weights_of(&out.dir.parent().unwrap().join("weights"), "ridge-seed1");
    assert!(
        ridge_weights.len() == 1 && ridge_weights[0].join("best.safetensors").is_file(),
        "the fitted ridge in the weight store: {ridge_weights:?}"
    );

    let table1 = out.tables.split("Table 2").next().unwrap();
    for name in ["Drift", "Ridge", "MLP (residual)"] {
        assert!(table1.contains(name), "{name} missing from table 1:\n{table1}");
    }
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(out.dir.join("tables.json")).unwrap()).unwrap();
    let table3 = json.as_array().unwrap().iter().find(|t| t["id"] == "3").unwrap();
    let header: Vec<&str> = table3["header"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    let (diff, beats) = (header.len() - 2, header.len() - 1);
    assert_eq!(header[beats], "Beats Persistence? (Wilcoxon p)", "{header:?}");
    let rows = table3["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 5);
    for row in rows {
        let cells: Vec<&str> = row.as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        if cells[0] == "Persistence" {
            assert_eq!((cells[diff], cells[beats]), ("—", "(reference)"));
            continue;
        }
        assert!(cells[diff].contains('[') && cells[diff].starts_with(['+', '-']), "{cells:?}");
        assert!(["✓ (p ", "× (p ", "~ (p "].iter().any(|m| cells[beats].starts_with(m)), "{cells:?}");
        // The column agrees with `compare`.
        let name = manifest.models[rows.iter().position(|r| r == row).unwrap()].clone();
        let c = tactile_bench::report::compare::compare_dir(
            &out.dir,
            &tactile_bench::report::compare::CompareOptions {
                a: name.clone(),
                b: "persistence".into(),
                metric: tactile_bench::report::Metric::Mae,
                space: tactile_bench::report::Space::Taxels,
                split: tactile_bench::report::compare::Split::Test,
                step: None,
                resamples: 10_000,
                seed: 0,
            },
        )
        .unwrap();
        assert!(
            cells[diff].starts_with(&format!("{:+.3} [", 100.0 * c.mean_diff)),
            "{name}: {cells:?} vs {}",
            c.mean_diff
        );
    }

    // `report` writes the same bytes.
    let before = common::table_files(&out.dir);
    for f in before.keys() {
        std::fs::remove_file(out.dir.join(f)).unwrap();
    }
    tactile_bench::report::report(&out.dir, &tactile_bench::spec::OutputSpec::default().formats, None).unwrap();
    assert_eq!(common::table_files(&out.dir), before);

    // The streaming predictor serves the fitted and the residual cells.
    let served =
        tactile_bench::stream::StreamPredictor::load(&out.dir, Some("mlp+residual"), &registry, &Default::default())
            .unwrap();
    assert!(served.model().info().residual);
    let served =
        tactile_bench::stream::StreamPredictor::load(&out.dir, Some("ridge"), &registry, &Default::default()).unwrap();
    let cfg = ModelConfig::study();
    let batch = common::random_batch(served.model(), &cfg, 2, 3);
    let unfitted = build("ridge", &cfg).forward(&batch, Mode::Eval).unwrap();
    assert_ne!(
        values(&served.model().forward(&batch, Mode::Eval).unwrap()),
        values(&unfitted),
        "the fitted weights were loaded"
    );

    // A model may appear once in each form.
    let twice = yaml.replace("  - name: drift\n", "  - name: mlp\n    options: { residual: true }\n  - name: drift\n");
    let err = run(&common::write_spec(tmp.path(), &twice), &registry, &RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("models[5]") && err.contains("mlp+residual"), "{err}");
}
