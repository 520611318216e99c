//! SVG-LP: the study's parameter count and names, shapes, Denton's initialisation, the KL
//! term against hand-computed values, prior in evaluation and posterior in training, the
//! horizon frames never read in evaluation, seeded and batch-independent noise, and the
//! batch-norm option.

use candle_core::{Device, Tensor};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tactile_bench::models::svg::{gaussian_kl, Svg};
use tactile_bench::models::{Batch, Mode, Model, ModelConfig, Registry};
use tactile_bench::nn::is_buffer;
use tactile_bench::spec::LossKind;

/// A batch of `b` random 32×32 image windows, values in [0, 1).
fn batch(b: usize, cfg: &ModelConfig, seed: u64) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let t = cfg.context + cfg.horizon;
    let n = b * t * 3 * 32 * 32;
    let frames: Vec<f32> = (0..n).map(|_| rng.random::<f32>()).collect();
    let poses: Vec<f32> = (0..b * t * cfg.pose_dim).map(|_| rng.random::<f32>()).collect();
    Batch {
        frames: Tensor::from_vec(frames, (b, t, 3, 32, 32), &Device::Cpu).unwrap(),
        poses: Tensor::from_vec(poses, (b, t, cfg.pose_dim), &Device::Cpu).unwrap(),
        context: cfg.context,
        horizon: cfg.horizon,
    }
}

fn small() -> ModelConfig {
    ModelConfig { context: 3, horizon: 2, ..ModelConfig::study() }
}

fn with_options(cfg: &ModelConfig, yaml: &str) -> ModelConfig {
    ModelConfig { options: serde_yaml_ng::from_str(yaml).unwrap(), ..cfg.clone() }
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn var(model: &dyn Model, name: &str) -> candle_core::Var {
    model.varmap().unwrap().data().lock().unwrap().get(name).unwrap_or_else(|| panic!("no variable {name}")).clone()
}

/// Adds `delta` to every value of variable `name`.
fn shift(model: &dyn Model, name: &str, delta: f64) {
    let v = var(model, name);
    v.set(&(v.as_tensor() + delta).unwrap()).unwrap();
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    values(a).iter().zip(values(b)).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn parameter_count_and_names_follow_the_study() {
    let model = Registry::builtin().build("svg", &ModelConfig::study()).unwrap();
    assert_eq!(model.info().parameters, 7_745_003);
    assert_eq!(model.info().display_name, "SVG");
    let data = model.varmap().unwrap().data().lock().unwrap();
    let counted: usize = data.iter().filter(|(n, _)| !is_buffer(n)).map(|(_, v)| v.elem_count()).sum();
    assert_eq!(counted, 7_745_003);
    for (name, dims) in [
        ("encoder.c1.main.0.weight", vec![32, 3, 4, 4]),
        ("encoder.c1.main.1.running_var", vec![32]),
        ("encoder.c3.main.0.weight", vec![128, 64, 4, 4]),
        ("encoder.c4.0.weight", vec![256, 128, 4, 4]),
        ("encoder.c4.1.weight", vec![256]),
        ("decoder.upc1.0.weight", vec![256, 256, 4, 4]),
        ("decoder.upc2.main.0.weight", vec![384, 64, 4, 4]),
        ("decoder.upc3.main.1.bias", vec![32]),
        ("decoder.upc4.0.weight", vec![64, 3, 4, 4]),
        ("frame_predictor.embed.weight", vec![256, 256 + 10 + 12]),
        ("frame_predictor.lstm.3.weight_hh", vec![1024, 256]),
        ("frame_predictor.output.0.bias", vec![256]),
        ("posterior.lstm.2.bias_ih", vec![1024]),
        ("prior.mu_net.weight", vec![10, 256]),
        ("prior.logvar_net.bias", vec![10]),
    ] {
        assert_eq!(data.get(name).unwrap_or_else(|| panic!("missing {name}")).dims(), dims.as_slice(), "{name}");
    }
    assert!(!data.contains_key("frame_predictor.lstm.4.weight_ih") && !data.contains_key("prior.lstm.3.weight_ih"));
    // 9 = P + P + ... with angles: sincos the action input grows to 2·9.
    drop(data);
    let sincos = Svg::new(&ModelConfig { pose_dim: 9, ..ModelConfig::study() }).unwrap();
    assert_eq!(sincos.info().parameters, 7_745_003 + 6 * 256);
}

#[test]
fn initialisation_is_dentons() {
    let model = Svg::new(&ModelConfig::study()).unwrap();
    let stats = |name: &str| {
        let v = values(var(&model, name).as_tensor());
        let mean = v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
        let std = (v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        let max = v.iter().fold(0f32, |m, &x| m.max(x.abs()));
        (mean, std, max)
    };
    for w in ["encoder.c4.0.weight", "decoder.upc1.0.weight", "frame_predictor.embed.weight", "prior.mu_net.weight"] {
        let (mean, std, _) = stats(w);
        assert!(mean.abs() < 1e-3 && (std - 0.02).abs() < 1e-3, "{w}: N(0, 0.02) expected, mean {mean} std {std}");
    }
    for b in ["encoder.c1.main.0.bias", "decoder.upc4.0.bias", "posterior.logvar_net.bias", "encoder.c2.main.1.bias"] {
        assert_eq!(stats(b).2, 0.0, "{b} starts at 0");
    }
    let (mean, std, _) = stats("encoder.c4.1.weight");
    assert!((mean - 1.0).abs() < 5e-3 && (std - 0.02).abs() < 5e-3, "BN γ ~ N(1, 0.02): {mean} {std}");
    // LSTM cells keep PyTorch's default U(-1/√256, 1/√256).
    let (_, std, max) = stats("frame_predictor.lstm.0.weight_ih");
    assert!(max <= 1.0 / 16.0 && (std - (1.0 / 16.0) / 3f64.sqrt()).abs() < 1e-3, "LSTM init: max {max} std {std}");
    let again = Svg::new(&ModelConfig::study()).unwrap();
    assert_eq!(
        values(var(&model, "decoder.upc2.main.0.weight").as_tensor()),
        values(var(&again, "decoder.upc2.main.0.weight").as_tensor())
    );
}

#[test]
fn kl_matches_hand_computed_values() {
    let t = |v: &[f32]| Tensor::from_slice(v, v.len(), &Device::Cpu).unwrap();
    // KL(N(μ1, σ1²) ‖ N(μ2, σ2²)) = ln(σ2/σ1) + (σ1² + (μ1 − μ2)²)/(2σ2²) − ½.
    // (0, 1) ‖ (0, 1) = 0; (1, 1) ‖ (0, 4) = ln 2 + 2/8 − ½; (0, 4) ‖ (1, 1) = −ln 2 + 5/2 − ½.
    let kl = values(
        &gaussian_kl(&t(&[0., 1., 0.]), &t(&[0., 0., 4f32.ln()]), &t(&[0., 0., 1.]), &t(&[0., 4f32.ln(), 0.])).unwrap(),
    );
    let want = [0.0, 2f32.ln() + 0.25 - 0.5, -(2f32.ln()) + 2.5 - 0.5];
    for (g, w) in kl.iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{kl:?} vs {want:?}");
    }
}

#[test]
fn shapes_and_output_range() {
    let cfg = small();
    let model = Svg::new(&cfg).unwrap();
    let b = batch(2, &cfg, 1);
    let pred = model.forward(&b, Mode::Eval).unwrap();
    assert_eq!(pred.dims(), [2, 2, 3, 32, 32]);
    assert!(values(&pred).iter().all(|&v| (0.0..=1.0).contains(&v)), "sigmoid output");
    let (tf, kl) = model.teacher_forced(&b).unwrap();
    assert_eq!(tf.dims(), [2, 4, 3, 32, 32], "c+h−1 teacher-forced predictions");
    assert!(kl.to_scalar::<f32>().unwrap() >= 0.0);
    let loss = model.training_loss(&b, LossKind::L1).unwrap().to_scalar::<f32>().unwrap();
    assert!(loss.is_finite() && loss > 0.0);
    assert!(model.training_loss(&b, LossKind::WeightedL1).unwrap_err().to_string().contains("weighted_l1"));
    // Past the built horizon (extends_horizon).
    let long = ModelConfig { horizon: 4, ..cfg.clone() };
    assert_eq!(model.forward(&batch(1, &long, 2), Mode::Eval).unwrap().dims(), [1, 4, 3, 32, 32]);
}

#[test]
fn loss_is_every_step_l1_plus_weighted_kl() {
    let cfg = small();
    let model = Svg::new(&cfg).unwrap();
    let b = batch(3, &cfg, 4);
    // Two teacher-forced passes of the same batch draw the same noise.
    let (pred, kl) = model.teacher_forced(&b).unwrap();
    let target = values(&b.frames.narrow(1, 1, 4).unwrap());
    let l1: f64 =
        values(&pred).iter().zip(&target).map(|(p, t)| (p - t).abs() as f64).sum::<f64>() / target.len() as f64;
    let want = 4.0 * l1 + 0.1 * kl.to_scalar::<f32>().unwrap() as f64 / 3.0;
    let got = model.training_loss(&b, LossKind::L1).unwrap().to_scalar::<f32>().unwrap() as f64;
    assert!((got - want).abs() < 1e-4 * want, "{got} vs {want}");
}

#[test]
fn evaluation_never_reads_the_horizon_frames() {
    let cfg = small();
    for opts in ["{}", "{ batch_norm_at_test: batch }", "{ action: current }"] {
        let model = Svg::new(&with_options(&cfg, opts)).unwrap();
        let b = batch(3, &cfg, 5);
        let pred = model.forward(&b, Mode::Eval).unwrap();
        let noise = Tensor::full(9.0f32, (3, 2, 3, 32, 32), &Device::Cpu).unwrap();
        let poisoned = Batch { frames: Tensor::cat(&[&b.context_frames().unwrap(), &noise], 1).unwrap(), ..b.clone() };
        assert_eq!(max_diff(&pred, &model.forward(&poisoned, Mode::Eval).unwrap()), 0.0, "{opts}");
        assert_eq!(
            max_diff(
                &model.forward_sample(&b, Mode::Eval, 3).unwrap(),
                &model.forward_sample(&poisoned, Mode::Eval, 3).unwrap()
            ),
            0.0
        );
    }
}

#[test]
fn evaluation_samples_the_prior_and_training_the_posterior() {
    let cfg = small();
    let model = Svg::new(&cfg).unwrap();
    let b = batch(2, &cfg, 6);
    // (A teacher-forced pass moves the running batch-norm statistics, so every evaluation
    // compared below follows the same number of them.)
    let (train, kl) = model.teacher_forced(&b).unwrap();
    let eval = model.forward(&b, Mode::Eval).unwrap();
    // The posterior does not enter evaluation; it sets z in training.
    shift(&model, "posterior.mu_net.bias", 0.5);
    assert_eq!(max_diff(&eval, &model.forward(&b, Mode::Eval).unwrap()), 0.0, "eval must not use the posterior");
    let (train2, _) = model.teacher_forced(&b).unwrap();
    assert!(max_diff(&train, &train2) > 0.0, "training z comes from the posterior");
    shift(&model, "posterior.mu_net.bias", -0.5);
    // The prior sets z in evaluation; in training it enters only the KL term.
    let eval = model.forward(&b, Mode::Eval).unwrap();
    shift(&model, "prior.mu_net.bias", 0.5);
    assert!(max_diff(&eval, &model.forward(&b, Mode::Eval).unwrap()) > 0.0, "eval z comes from the prior");
    let (train3, kl3) = model.teacher_forced(&b).unwrap();
    assert!(max_diff(&train, &train3) < 1e-6, "the prior must not change training predictions");
    assert!((kl.to_scalar::<f32>().unwrap() - kl3.to_scalar::<f32>().unwrap()).abs() > 1e-3, "the prior enters the KL");
}

#[test]
fn noise_is_seeded_per_window_and_per_sample() {
    let cfg = small();
    let model = Svg::new(&cfg).unwrap();
    let b = batch(3, &cfg, 7);
    let s0 = model.forward_sample(&b, Mode::Eval, 0).unwrap();
    assert_eq!(max_diff(&s0, &model.forward(&b, Mode::Eval).unwrap()), 0.0, "forward is sample 0");
    assert_eq!(
        max_diff(&s0, &Svg::new(&cfg).unwrap().forward_sample(&b, Mode::Eval, 0).unwrap()),
        0.0,
        "same seed, same values"
    );
    let s1 = model.forward_sample(&b, Mode::Eval, 1).unwrap();
    assert!(max_diff(&s0, &s1) > 0.0, "samples differ");
    let other_seed = Svg::new(&ModelConfig { seed: 43, ..cfg.clone() }).unwrap();
    let eps = |m: &Svg, bb: &Batch, s| values(&m.eval_noise(bb, 4, s).unwrap());
    assert_ne!(eps(&model, &b, 0), eps(&other_seed, &b, 0));
    // Window 1 alone gets the noise, and (running statistics) the predictions, it gets in the batch.
    let one = Batch { frames: b.frames.narrow(0, 1, 1).unwrap(), poses: b.poses.narrow(0, 1, 1).unwrap(), ..b.clone() };
    let alone = eps(&model, &one, 1);
    let in_batch = model.eval_noise(&b, 4, 1).unwrap().narrow(1, 1, 1).unwrap();
    assert_eq!(alone, values(&in_batch));
    let pred_alone = model.forward_sample(&one, Mode::Eval, 1).unwrap();
    assert!(max_diff(&pred_alone, &s1.narrow(0, 1, 1).unwrap()) < 1e-6);
    // ε is standard normal.
    let big = eps(&model, &batch(16, &cfg, 8), 0);
    let mean = big.iter().sum::<f32>() / big.len() as f32;
    let var = big.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / big.len() as f32;
    assert!(mean.abs() < 0.15 && (var - 1.0).abs() < 0.2, "mean {mean} var {var}");
}

#[test]
fn batch_norm_mode_at_test() {
    let cfg = small();
    let running = Svg::new(&cfg).unwrap();
    let batch_mode = Svg::new(&with_options(&cfg, "{ batch_norm_at_test: batch }")).unwrap();
    let b = batch(3, &cfg, 9);
    let before = values(var(&batch_mode, "encoder.c2.main.1.running_mean").as_tensor());
    let p_run = running.forward(&b, Mode::Eval).unwrap();
    let p_batch = batch_mode.forward(&b, Mode::Eval).unwrap();
    assert!(max_diff(&p_run, &p_batch) > 1e-4, "batch statistics differ from the initial running ones");
    assert_eq!(
        before,
        values(var(&batch_mode, "encoder.c2.main.1.running_mean").as_tensor()),
        "evaluation leaves the running statistics"
    );
    // With batch statistics a window's prediction depends on its batch; with running ones not.
    let first_two =
        Batch { frames: b.frames.narrow(0, 0, 2).unwrap(), poses: b.poses.narrow(0, 0, 2).unwrap(), ..b.clone() };
    let head = |t: &Tensor| t.narrow(0, 0, 2).unwrap();
    assert!(max_diff(&head(&p_batch), &batch_mode.forward(&first_two, Mode::Eval).unwrap()) > 0.0);
    assert!(max_diff(&head(&p_run), &running.forward(&first_two, Mode::Eval).unwrap()) < 1e-6);
    // Training moves the running statistics, which evaluation then uses.
    running.training_loss(&b, LossKind::L1).unwrap();
    assert!(max_diff(&p_run, &running.forward(&b, Mode::Eval).unwrap()) > 0.0);
    let err = Svg::new(&with_options(&cfg, "{ batch_norm_at_test: train }")).err().unwrap().to_string();
    assert!(err.contains("svg") && err.contains("running"), "{err}");
}

#[test]
fn action_option_picks_the_pose() {
    let cfg = small();
    let next = Svg::new(&cfg).unwrap();
    let current = Svg::new(&with_options(&cfg, "{ action: current }")).unwrap();
    let b = batch(2, &cfg, 10);
    // The last pose p_{c+h−1} is an action only under `next`.
    let t = cfg.context + cfg.horizon;
    let mut poses = values(&b.poses);
    for w in 0..2 {
        for k in 0..cfg.pose_dim {
            poses[(w * t + t - 1) * cfg.pose_dim + k] += 0.7;
        }
    }
    let moved = Batch { poses: Tensor::from_vec(poses, b.poses.dims(), &Device::Cpu).unwrap(), ..b.clone() };
    // The eval noise hashes only the context poses, so the last pose changes a prediction
    // only as an action: under `next` (step c+h−2's action), never under `current`.
    let last = |m: &Svg, bb: &Batch| m.forward(bb, Mode::Eval).unwrap();
    assert!(max_diff(&last(&next, &b), &last(&next, &moved)) > 0.0);
    assert_eq!(max_diff(&last(&current, &b), &last(&current, &moved)), 0.0);
    assert!(max_diff(&last(&next, &b), &last(&current, &b)) > 0.0);
}

mod common;

/// A tiny synthetic study of SVG alone (4 + 3 frames, one epoch, 3 samples per window).
fn svg_spec(root: &std::path::Path) -> std::path::PathBuf {
    let yaml = format!(
        "name: svg\n{}preprocess: {{ scaler_fit: train, stride: 8 }}\nmodels:\n  - name: svg\n    context: 4\n    horizon: 3\n    training: {{ epochs: 1 }}\ntraining: {{ threads: 1 }}\nevaluation: {{ samples: 3, table_steps: [1, 3], train_stride: 8, threads: 2 }}\nslip: {{ enabled: false }}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(root),
        root.join("results").display()
    );
    common::write_spec(root, &yaml)
}

#[test]
fn a_seeded_svg_run_is_reproducible_and_reports_the_best_of_n() {
    use tactile_bench::record::ResultRecord;
    use tactile_bench::runner::{run, RunOptions};
    let registry = Registry::builtin();
    let runs: Vec<(ResultRecord, String)> = (0..2)
        .map(|_| {
            let tmp = tempfile::tempdir().unwrap();
            let out = run(&svg_spec(tmp.path()), &registry, &RunOptions::default()).unwrap();
            (ResultRecord::read(&out.dir.join("records/svg-seed42.json")).unwrap(), out.tables)
        })
        .collect();
    let (a, b) = (&runs[0].0, &runs[1].0);
    assert_eq!(a.trials, b.trials, "two seeded runs must score identically");
    let curve = |r: &ResultRecord| r.training.as_ref().and_then(|t| t.report()).map(|t| t.train_loss.clone());
    assert!(curve(a).is_some());
    assert_eq!(curve(a), curve(b));
    assert_eq!(runs[0].1, runs[1].1, "same tables");
    assert!(runs[0].1.contains("SVG (best of 3)"), "{}", runs[0].1);
    for t in a.trials.iter().filter(|t| t.role.is_test()) {
        let best = t.best_of.as_ref().expect("best of N on every trial");
        assert_eq!(best.samples, 3);
        let mean: f64 = t.taxels.mae.iter().sum();
        let top: f64 = best.taxels.mae.iter().sum();
        assert!(top <= mean + 1e-12, "{}: best of 3 ({top}) must not be worse than the mean ({mean})", t.trial);
        assert!(top < mean, "{}: samples should differ", t.trial);
        assert!(best.image.is_some() && best.taxels.ssim_study.is_some());
    }
}
