//! The linear models (MLP, MLP-AC, ACTP): sizes, shapes, seeded init, gradients, and forward
//! passes against plain-f32 implementations written from STUDY §4 and the PyTorch peer.

use candle_core::{Device, Tensor};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tactile_bench::models::{Batch, Mode, Model, ModelConfig, Registry, Representation};
use tactile_bench::nn::is_buffer;
use tactile_bench::spec::LossKind;

/// A batch of `b` random windows in `representation`, values in [0, 1).
fn random_batch(representation: Representation, b: usize, cfg: &ModelConfig, seed: u64) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let t = cfg.context + cfg.horizon;
    let mut frame_dims = vec![b, t];
    match representation {
        Representation::Taxels => frame_dims.push(48),
        Representation::Image { size } => frame_dims.extend([3, size, size]),
    }
    let n: usize = frame_dims.iter().product();
    let frames: Vec<f32> = (0..n).map(|_| rng.random::<f32>()).collect();
    let poses: Vec<f32> = (0..b * t * cfg.pose_dim).map(|_| rng.random::<f32>()).collect();
    Batch {
        frames: Tensor::from_vec(frames, frame_dims, &Device::Cpu).unwrap(),
        poses: Tensor::from_vec(poses, (b, t, cfg.pose_dim), &Device::Cpu).unwrap(),
        context: cfg.context,
        horizon: cfg.horizon,
    }
}

fn build(name: &str, cfg: &ModelConfig) -> Box<dyn Model> {
    Registry::builtin().build(name, cfg).unwrap()
}

fn weights(model: &dyn Model) -> Vec<(String, Vec<f32>)> {
    let data = model.varmap().unwrap().data().lock().unwrap();
    let mut v: Vec<_> = data
        .iter()
        .map(|(k, var)| (k.clone(), var.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn param(model: &dyn Model, name: &str) -> Vec<f32> {
    weights(model).into_iter().find(|(k, _)| k == name).unwrap_or_else(|| panic!("no parameter {name}")).1
}

#[test]
fn parameter_counts_match_the_study() {
    let cfg = ModelConfig::study();
    for (name, display, count) in [("mlp", "MLP", 230_880), ("mlp_ac", "MLP-AC", 288_480), ("actp", "ACTP", 619_448)] {
        let model = build(name, &cfg);
        assert_eq!(model.info().parameters, count, "{name}");
        let stored: usize = weights(model.as_ref()).iter().map(|(_, w)| w.len()).sum();
        assert_eq!(stored, count, "{name} varmap");
        assert_eq!(model.info().display_name, display);
    }
}

#[test]
fn study_defaults_and_flags() {
    let cfg = ModelConfig::study();
    let actp = build("actp", &cfg);
    assert_eq!(actp.info().training.loss, LossKind::Mse);
    assert!(actp.info().features.action_conditioned && actp.info().features.linear && actp.info().extends_horizon);
    let mlp = build("mlp", &cfg);
    assert_eq!(mlp.info().training.loss, LossKind::L1);
    assert!(!mlp.info().features.action_conditioned && !mlp.info().extends_horizon);
    let mlp_ac = build("mlp_ac", &cfg);
    assert!(mlp_ac.info().features.action_conditioned && !mlp_ac.info().features.image);
    for m in [&actp, &mlp, &mlp_ac] {
        assert_eq!(m.info().training.epochs, 50);
        assert_eq!(m.info().training.batch_size, 32);
        assert_eq!(m.info().training.learning_rate, 1e-3);
    }
}

#[test]
fn sizes_follow_the_config() {
    let cfg = ModelConfig { context: 4, horizon: 3, pose_dim: 9, ..ModelConfig::study() };
    // ACTP: tile 8·9 = 72, LSTM2 input 272.
    let actp = build("actp", &cfg);
    let lstm2 = 4 * 200 * (200 + 72) + 4 * 200 * 200 + 8 * 200;
    assert_eq!(actp.info().parameters, 200_000 + lstm2 + 49_800 + 9_648);
    assert_eq!(build("mlp", &cfg).info().parameters, (4 * 48 + 1) * 3 * 48);
    assert_eq!(build("mlp_ac", &cfg).info().parameters, (7 * 9 + 4 * 48 + 1) * 3 * 48);
    let err = Registry::builtin()
        .build("actp", &ModelConfig { options: serde_yaml_ng::from_str("hiden: 3").unwrap(), ..ModelConfig::study() })
        .err()
        .unwrap();
    assert!(err.to_string().contains("actp") && err.to_string().contains("hiden"), "{err}");
}

#[test]
fn outputs_have_the_horizon_shape_and_ignore_the_horizon_frames_in_eval() {
    let cfg = ModelConfig { context: 5, horizon: 4, ..ModelConfig::study() };
    let registry = Registry::builtin();
    for name in registry.names() {
        let model = registry.build(name, &cfg).unwrap();
        let batch = random_batch(model.info().representation, 3, &cfg, 1);
        let pred = model.forward(&batch, Mode::Eval).unwrap();
        let target = batch.target().unwrap();
        assert_eq!(pred.dims(), target.dims(), "{name}");
        // Poison the horizon frames: evaluation must not see them.
        let context = batch.context_frames().unwrap();
        let poison = (target.ones_like().unwrap() * f64::NAN).unwrap();
        let poisoned = Batch { frames: Tensor::cat(&[context, poison], 1).unwrap(), ..batch.clone() };
        let again = model.forward(&poisoned, Mode::Eval).unwrap();
        let diff = (again - &pred).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff, 0.0, "{name} read the horizon frames in eval");
        let train = model.forward(&batch, Mode::Train).unwrap();
        assert_eq!(train.dims(), target.dims(), "{name} train");
    }
}

#[test]
fn init_is_determined_by_the_seed() {
    let cfg = ModelConfig::study();
    for name in ["mlp", "mlp_ac", "actp"] {
        let a = weights(build(name, &cfg).as_ref());
        let b = weights(build(name, &cfg).as_ref());
        assert_eq!(a, b, "{name}: same seed, same weights");
        let c = weights(build(name, &ModelConfig { seed: 43, ..ModelConfig::study() }).as_ref());
        assert_ne!(a, c, "{name}: another seed, other weights");
    }
    // PyTorch's default bounds: Linear U(±1/√in), LSTM U(±1/√hidden).
    let actp = build("actp", &cfg);
    for (name, w) in weights(actp.as_ref()) {
        let bound = if name.starts_with("lstm") {
            1.0 / 200f32.sqrt()
        } else if name.starts_with("fc1") {
            1.0 / 248f32.sqrt()
        } else {
            1.0 / 200f32.sqrt()
        };
        let max = w.iter().fold(0f32, |m, x| m.max(x.abs()));
        assert!(max <= bound && max > 0.9 * bound, "{name}: max |w| {max}, bound {bound}");
    }
    let names: Vec<String> = weights(actp.as_ref()).into_iter().map(|(k, _)| k).collect();
    for n in [
        "lstm1.weight_ih_l0",
        "lstm1.weight_hh_l0",
        "lstm1.bias_ih_l0",
        "lstm1.bias_hh_l0",
        "lstm2.weight_ih_l0",
        "fc1.weight",
        "fc2.bias",
    ] {
        assert!(names.iter().any(|k| k == n), "missing {n}");
    }
}

/// Every parameter (buffers such as batch-norm statistics aside) of every registered trainable
/// model gets a non-zero gradient from its training loss. Catches ops that silently drop gradients.
#[test]
fn every_parameter_receives_a_gradient() {
    let cfg = ModelConfig { context: 3, horizon: 3, ..ModelConfig::study() };
    let registry = Registry::builtin();
    let mut checked = 0;
    for name in registry.names() {
        let model = registry.build(name, &cfg).unwrap();
        let Some(varmap) = model.varmap() else { continue };
        let batch = random_batch(model.info().representation, 2, &cfg, 7);
        for kind in [model.info().training.loss, LossKind::Mse] {
            let loss = model.training_loss(&batch, kind).unwrap();
            let grads = loss.backward().unwrap();
            for (pname, var) in varmap.data().lock().unwrap().iter().filter(|(n, _)| !is_buffer(n)) {
                let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: {pname} has no gradient"));
                let max = g.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(max > 0.0, "{name}: gradient of {pname} is zero ({kind:?})");
            }
        }
        checked += 1;
    }
    assert!(checked >= 3, "only {checked} trainable models checked");
}

// ---- Plain-f32 reference implementations -------------------------------------------------

/// y = W·x + b for a row-major `[out, in]` weight.
fn affine(w: &[f32], b: &[f32], x: &[f32]) -> Vec<f32> {
    let n_in = x.len();
    b.iter().enumerate().map(|(o, bo)| bo + (0..n_in).map(|k| w[o * n_in + k] * x[k]).sum::<f32>()).collect()
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// One PyTorch LSTM step (gates i, f, g, o) on one window.
fn lstm_step(model: &dyn Model, layer: &str, x: &[f32], h: &mut [f32], c: &mut [f32]) {
    let hd = h.len();
    let gi = affine(&param(model, &format!("{layer}.weight_ih_l0")), &param(model, &format!("{layer}.bias_ih_l0")), x);
    let gh = affine(&param(model, &format!("{layer}.weight_hh_l0")), &param(model, &format!("{layer}.bias_hh_l0")), h);
    let g: Vec<f32> = gi.iter().zip(&gh).map(|(a, b)| a + b).collect();
    for k in 0..hd {
        let (i, f, gg, o) = (sigmoid(g[k]), sigmoid(g[hd + k]), g[2 * hd + k].tanh(), sigmoid(g[3 * hd + k]));
        c[k] = f * c[k] + i * gg;
        h[k] = o * c[k].tanh();
    }
}

/// ACTP on one window, written from the PyTorch peer's forward.
fn actp_reference(model: &dyn Model, frames: &[Vec<f32>], poses: &[Vec<f32>], c: usize, hd: usize) -> Vec<Vec<f32>> {
    let (mut h1, mut c1, mut h2, mut c2) = (vec![0.0; hd], vec![0.0; hd], vec![0.0; hd], vec![0.0; hd]);
    let mut outs = Vec::new();
    let mut prev: Vec<f32> = Vec::new();
    for i in 0..frames.len() - 1 {
        let x = if i < c { frames[i].clone() } else { prev.clone() };
        lstm_step(model, "lstm1", &x, &mut h1, &mut c1);
        let mut tile = Vec::new();
        for _ in 0..4 {
            tile.extend(&poses[i + 1]);
            tile.extend(&poses[0]);
        }
        let in2: Vec<f32> = h1.iter().chain(&tile).copied().collect();
        lstm_step(model, "lstm2", &in2, &mut h2, &mut c2);
        let skip: Vec<f32> = h2.iter().chain(&x).copied().collect();
        let f1: Vec<f32> =
            affine(&param(model, "fc1.weight"), &param(model, "fc1.bias"), &skip).iter().map(|v| v.tanh()).collect();
        let y: Vec<f32> =
            affine(&param(model, "fc2.weight"), &param(model, "fc2.bias"), &f1).iter().map(|v| v.tanh()).collect();
        if i + 1 >= c {
            outs.push(y.clone());
        }
        prev = y;
    }
    outs
}

/// Window `w` of a batch as per-frame vectors of frames and poses.
fn window(batch: &Batch, w: usize) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let f = batch.frames.get(w).unwrap().to_vec2::<f32>().unwrap();
    let p = batch.poses.get(w).unwrap().to_vec2::<f32>().unwrap();
    (f, p)
}

fn assert_close(got: &[Vec<f32>], want: &[Vec<f32>], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: steps");
    for (t, (g, w)) in got.iter().zip(want).enumerate() {
        for (k, (a, b)) in g.iter().zip(w).enumerate() {
            assert!((a - b).abs() <= tol, "{what}: step {t} value {k}: {a} vs {b}");
        }
    }
}

#[test]
fn actp_forward_matches_a_plain_implementation() {
    let cfg = ModelConfig::study();
    let model = build("actp", &cfg);
    let batch = random_batch(Representation::Taxels, 2, &cfg, 3);
    let pred = model.forward(&batch, Mode::Eval).unwrap();
    let train_pred = model.forward(&batch, Mode::Train).unwrap();
    for w in 0..2 {
        let (frames, poses) = window(&batch, w);
        let want = actp_reference(model.as_ref(), &frames, &poses, cfg.context, 200);
        assert_close(&pred.get(w).unwrap().to_vec2::<f32>().unwrap(), &want, 2e-5, "actp eval");
        assert_close(&train_pred.get(w).unwrap().to_vec2::<f32>().unwrap(), &want, 2e-5, "actp train");
    }
}

#[test]
fn mlp_ac_forward_matches_a_plain_implementation() {
    let cfg = ModelConfig { context: 3, horizon: 2, ..ModelConfig::study() };
    let batch = random_batch(Representation::Taxels, 2, &cfg, 5);
    for name in ["mlp", "mlp_ac"] {
        let model = build(name, &cfg);
        let pred = model.forward(&batch, Mode::Eval).unwrap();
        for w in 0..2 {
            let (frames, poses) = window(&batch, w);
            // STUDY §4: poses first (MLP-AC only), then the context frames, time-major.
            let mut input: Vec<f32> = if name == "mlp_ac" { poses.concat() } else { Vec::new() };
            input.extend(frames[..cfg.context].concat());
            let y: Vec<f32> = affine(&param(model.as_ref(), "fc1.weight"), &param(model.as_ref(), "fc1.bias"), &input)
                .iter()
                .map(|v| v.tanh())
                .collect();
            let want: Vec<Vec<f32>> = y.chunks(48).map(|c| c.to_vec()).collect();
            assert_close(&pred.get(w).unwrap().to_vec2::<f32>().unwrap(), &want, 1e-5, name);
        }
    }
}

/// The fused CPU gate operations agree with the composed tensor operations, values and
/// gradients.
#[test]
fn fused_lstm_gates_match_composed_operations() {
    use candle_core::Var;
    use tactile_bench::ops::lstm_gates::{lstm_activations, lstm_cell_state, lstm_gates_composed, lstm_hidden};
    let (b, hd) = (3, 5);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut draw = |n: usize, scale: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(-scale..scale)).collect() };
    let pre = Var::from_vec(draw(b * 4 * hd, 3.0), (b, 4 * hd), &Device::Cpu).unwrap();
    let bias = Var::from_vec(draw(4 * hd, 1.0), 4 * hd, &Device::Cpu).unwrap();
    let c0 = Var::from_vec(draw(b * hd, 2.0), (b, hd), &Device::Cpu).unwrap();
    let wh = Tensor::from_vec(draw(b * hd, 1.0), (b, hd), &Device::Cpu).unwrap();
    let wc = Tensor::from_vec(draw(b * hd, 1.0), (b, hd), &Device::Cpu).unwrap();
    let objective = |h: &Tensor, c: &Tensor| {
        ((h * &wh).unwrap().sum_all().unwrap() + (c * &wc).unwrap().sum_all().unwrap()).unwrap()
    };

    let act = lstm_activations(pre.as_tensor(), bias.as_tensor()).unwrap();
    let c_f = lstm_cell_state(&act, c0.as_tensor()).unwrap();
    let h_f = lstm_hidden(&act, &c_f).unwrap();
    let gates = pre.as_tensor().broadcast_add(bias.as_tensor()).unwrap();
    let (h_c, c_c) = lstm_gates_composed(&gates, Some(c0.as_tensor()), hd).unwrap();
    let close = |a: &Tensor, b: &Tensor, what: &str| {
        let d = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-6, "{what}: max difference {d}");
    };
    close(&h_f, &h_c, "h");
    close(&c_f, &c_c, "c");
    let g_f = objective(&h_f, &c_f).backward().unwrap();
    let g_c = objective(&h_c, &c_c).backward().unwrap();
    for (v, what) in [(&pre, "d pre"), (&bias, "d bias"), (&c0, "d c")] {
        close(g_f.get(v.as_tensor()).unwrap(), g_c.get(v.as_tensor()).unwrap(), what);
    }
}

/// The fully connected layer as one CPU operation gives the composed layer's values and
/// gradients bit for bit, at the MLPs' sizes and an odd one, and computes no gradient for an
/// input that is data.
#[test]
fn linear_op_matches_the_composed_layer_bit_for_bit() {
    use candle_core::Var;
    use tactile_bench::ops::linear::linear;
    let bits =
        |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    for (b, input, out) in [(32, 480, 480), (32, 600, 480), (3, 7, 5)] {
        let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect() };
        let x = Var::from_vec(draw(b * input), (b, input), &Device::Cpu).unwrap();
        let w = Var::from_vec(draw(out * input), (out, input), &Device::Cpu).unwrap();
        let bias = Var::from_vec(draw(out), out, &Device::Cpu).unwrap();
        let r = Tensor::from_vec(draw(b * out), (b, out), &Device::Cpu).unwrap();
        let what = format!("{b}x{input} -> {out}");
        let ours = linear(x.as_tensor(), w.as_tensor(), bias.as_tensor()).unwrap();
        let composed =
            x.as_tensor().matmul(&w.as_tensor().t().unwrap()).unwrap().broadcast_add(bias.as_tensor()).unwrap();
        assert_eq!(bits(&ours), bits(&composed), "{what}: forward");
        let g_ours = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_composed = (&composed * &r).unwrap().sum_all().unwrap().backward().unwrap();
        for (v, name) in [(&x, "d x"), (&w, "d weight"), (&bias, "d bias")] {
            assert_eq!(
                bits(g_ours.get(v.as_tensor()).unwrap()),
                bits(g_composed.get(v.as_tensor()).unwrap()),
                "{what}: {name}"
            );
        }
        let data = x.as_tensor().detach();
        let g_data = (linear(&data, w.as_tensor(), bias.as_tensor()).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(g_data.get(&data).is_none(), "{what}: a data input gets no gradient");
        assert_eq!(
            bits(g_data.get(w.as_tensor()).unwrap()),
            bits(g_composed.get(w.as_tensor()).unwrap()),
            "{what}: d weight, data input"
        );
    }
    let x = Tensor::zeros((2, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
    let w = Tensor::zeros((4, 5), candle_core::DType::F32, &Device::Cpu).unwrap();
    let err =
        linear(&x, &w, &Tensor::zeros(4, candle_core::DType::F32, &Device::Cpu).unwrap()).unwrap_err().to_string();
    assert!(err.contains("linear: input [2, 3], weight [4, 5] and bias [4] do not fit"), "{err}");
}

#[test]
fn a_model_without_options_rejects_one() {
    let mut cfg = ModelConfig::study();
    cfg.options.insert("hidden".into(), 64.into());
    let err = Registry::builtin().build("mlp", &cfg).err().expect("an unknown option").to_string();
    assert_eq!(err, "options of model mlp: unknown option `hidden`: mlp takes no options");
}
