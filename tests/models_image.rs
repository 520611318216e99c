//! The image models (ACTVP, PMN, PMN-AC, PMN-AC-NA) and their building blocks: the fast
//! convolution and the fused ConvLSTM gates against candle's own ops, a ConvLSTM step and
//! whole rollouts against plain-f32 implementations written from STUDY §4 and the study's
//! PyTorch code, sizes, shapes, seeded determinism and learning.

use candle_core::{Device, Tensor, Var};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
use tactile_bench::models::{Batch, Mode, Model, ModelConfig, Registry, Representation};
use tactile_bench::nn::ParamStore;
use tactile_bench::nn::{max_pool2, upsample_nearest2, Channels, Conv2d, ConvLstmCell, ConvLstmState};
use tactile_bench::ops::conv::conv2d_same;
use tactile_bench::spec::LossKind;
use tactile_bench::train::adam::Adam;

// ---- Helpers --------------------------------------------------------------------------------

fn uniform(rng: &mut ChaCha8Rng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

fn tensor(rng: &mut ChaCha8Rng, dims: &[usize], lo: f32, hi: f32) -> Tensor {
    Tensor::from_vec(uniform(rng, dims.iter().product(), lo, hi), dims, &Device::Cpu).unwrap()
}

fn var(rng: &mut ChaCha8Rng, dims: &[usize], lo: f32, hi: f32) -> Var {
    Var::from_tensor(&tensor(rng, dims, lo, hi)).unwrap()
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims());
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (k, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{what}: value {k}: {x} vs {y}");
    }
}

/// A batch of `b` random windows of `s`×`s` images, values in [0, 1).
fn image_batch(b: usize, s: usize, cfg: &ModelConfig, seed: u64) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let t = cfg.context + cfg.horizon;
    Batch {
        frames: tensor(&mut rng, &[b, t, 3, s, s], 0.0, 1.0),
        poses: tensor(&mut rng, &[b, t, cfg.pose_dim], 0.0, 1.0),
        context: cfg.context,
        horizon: cfg.horizon,
    }
}

fn build(name: &str, cfg: &ModelConfig) -> Box<dyn Model> {
    Registry::builtin().build(name, cfg).unwrap()
}

fn weights(model: &dyn Model) -> Vec<(String, Vec<f32>)> {
    let data = model.varmap().unwrap().data().lock().unwrap();
    let mut v: Vec<_> = data.iter().map(|(k, var)| (k.clone(), flat(var.as_tensor()))).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// The variables of `varmap` by name.
fn params(varmap: &candle_nn::VarMap) -> HashMap<String, Vec<f32>> {
    varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), flat(v.as_tensor()))).collect()
}

fn param<'a>(p: &'a HashMap<String, Vec<f32>>, name: &str) -> &'a [f32] {
    p.get(name).unwrap_or_else(|| panic!("no parameter {name}"))
}

const IMAGE_MODELS: [(&str, &str, usize); 4] = [
    ("actvp", "ACTVP", 66_123),
    ("pmn", "PMN", 232_547),
    ("pmn_ac", "PMN-AC", 246_371),
    ("pmn_ac_na", "PMN-AC-NA", 246_371),
];

// ---- Plain-f32 reference implementations ----------------------------------------------------

/// A stride-1 "same" convolution of one image `x` (`[cin, h, w]`) with a PyTorch kernel
/// `[cout, cin, k, k]`, by direct summation.
fn conv_ref(x: &[f32], cin: usize, h: usize, w: usize, weight: &[f32], bias: &[f32], k: usize) -> Vec<f32> {
    let cout = bias.len();
    let pad = (k / 2) as isize;
    let mut out = vec![0f32; cout * h * w];
    for o in 0..cout {
        for y in 0..h {
            for xx in 0..w {
                let mut acc = bias[o] as f64;
                for c in 0..cin {
                    for ky in 0..k {
                        for kx in 0..k {
                            let (sy, sx) = (y as isize + ky as isize - pad, xx as isize + kx as isize - pad);
                            if sy >= 0 && sy < h as isize && sx >= 0 && sx < w as isize {
                                let v = x[(c * h + sy as usize) * w + sx as usize];
                                acc += (weight[((o * cin + c) * k + ky) * k + kx] * v) as f64;
                            }
                        }
                    }
                }
                out[(o * h + y) * w + xx] = acc as f32;
            }
        }
    }
    out
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// One ConvLSTM step on one image, from the PyTorch `ConvLSTMCell.forward`: returns (h, c).
fn convlstm_ref(
    p: &HashMap<String, Vec<f32>>,
    name: &str,
    x: &[f32],
    cin: usize,
    hd: usize,
    hw: (usize, usize),
    state: &(Vec<f32>, Vec<f32>),
) -> (Vec<f32>, Vec<f32>) {
    let (h, w) = hw;
    let combined: Vec<f32> = x.iter().chain(&state.0).copied().collect();
    let g = conv_ref(
        &combined,
        cin + hd,
        h,
        w,
        param(p, &format!("{name}.conv.weight")),
        param(p, &format!("{name}.conv.bias")),
        3,
    );
    gates_ref(&g, &state.1)
}

/// The gate update on `[4·hd, n]` pre-activations (i, f, o, g) and a cell `[hd, n]`.
fn gates_ref(g: &[f32], c: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let n = c.len();
    let (mut h_new, mut c_new) = (vec![0f32; n], vec![0f32; n]);
    for j in 0..n {
        let (i, f, o, gg) = (sigmoid(g[j]), sigmoid(g[n + j]), sigmoid(g[2 * n + j]), g[3 * n + j].tanh());
        c_new[j] = f * c[j] + i * gg;
        h_new[j] = o * c_new[j].tanh();
    }
    (h_new, c_new)
}

/// `n` constant planes of `hw` pixels holding `values`.
fn planes_ref(values: &[f32], hw: usize) -> Vec<f32> {
    values.iter().flat_map(|&v| std::iter::repeat_n(v, hw)).collect()
}

/// ACTVP on one window of `s`×`s` images, written from the study's PyTorch forward.
fn actvp_ref(
    model: &HashMap<String, Vec<f32>>,
    frames: &[Vec<f32>],
    poses: &[Vec<f32>],
    c: usize,
    s: usize,
) -> Vec<Vec<f32>> {
    let hw = s * s;
    let mut s1 = (vec![0f32; 12 * hw], vec![0f32; 12 * hw]);
    let mut s2 = (vec![0f32; 24 * hw], vec![0f32; 24 * hw]);
    let (mut outs, mut prev) = (Vec::new(), Vec::new());
    let p = poses[0].len();
    for i in 0..frames.len() - 1 {
        let x = if i < c { frames[i].clone() } else { prev.clone() };
        s1 = convlstm_ref(model, "convlstm1", &x, 3, 12, (s, s), &s1);
        let tile: Vec<f32> = poses[0].iter().chain(&poses[i + 1]).copied().collect();
        let in2: Vec<f32> = planes_ref(&tile, hw).into_iter().chain(s1.0.iter().copied()).collect();
        s2 = convlstm_ref(model, "convlstm2", &in2, 2 * p + 12, 24, (s, s), &s2);
        let skip: Vec<f32> = s2.0.iter().chain(&x).copied().collect();
        let y1 = conv_ref(&skip, 27, s, s, param(model, "conv1.weight"), param(model, "conv1.bias"), 5);
        let y = conv_ref(&y1, 24, s, s, param(model, "conv2.weight"), param(model, "conv2.bias"), 5);
        if i + 1 >= c {
            outs.push(y.clone());
        }
        prev = y;
    }
    outs
}

/// ReLU of a plain vector.
fn relu(v: Vec<f32>) -> Vec<f32> {
    v.into_iter().map(|x| x.max(0.0)).collect()
}

/// 2×2 max-pooling of `c` planes `h`×`w`.
fn pool_ref(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = Vec::new();
    for p in 0..c {
        for y in 0..h / 2 {
            for xx in 0..w / 2 {
                let at = |dy: usize, dx: usize| x[(p * h + 2 * y + dy) * w + 2 * xx + dx];
                out.push(at(0, 0).max(at(0, 1)).max(at(1, 0)).max(at(1, 1)));
            }
        }
    }
    out
}

/// Nearest ×2 upsampling of `c` planes `h`×`w`.
fn up_ref(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = Vec::new();
    for p in 0..c {
        for y in 0..2 * h {
            for xx in 0..2 * w {
                out.push(x[(p * h + y / 2) * w + xx / 2]);
            }
        }
    }
    out
}

/// A PMN-family model on one window of `s`×`s` images, written from the study's PyTorch
/// forward (`AC_PMN.py`): `ac` feeds the [state, action] planes to ConvLSTM2, `add` adds the
/// motion map to the input frame.
fn pmn_ref(
    p: &HashMap<String, Vec<f32>>,
    frames: &[Vec<f32>],
    poses: &[Vec<f32>],
    c: usize,
    s: usize,
    ac: bool,
    add: bool,
) -> Vec<Vec<f32>> {
    let conv = |name: &str, x: &[f32], cin: usize, side: usize| {
        conv_ref(x, cin, side, side, param(p, &format!("{name}.weight")), param(p, &format!("{name}.bias")), 3)
    };
    let q = s / 4;
    let mut s1 = (vec![0f32; 32 * q * q], vec![0f32; 32 * q * q]);
    let mut s2 = (vec![0f32; 32 * q * q], vec![0f32; 32 * q * q]);
    let (mut outs, mut prev) = (Vec::new(), Vec::new());
    let np = poses[0].len();
    for i in 0..frames.len() - 1 {
        let x = if i < c { frames[i].clone() } else { prev.clone() };
        let out1 = pool_ref(&relu(conv("conv1", &x, 3, s)), 32, s, s);
        let out2 = pool_ref(&relu(conv("conv2", &out1, 32, s / 2)), 64, s / 2, s / 2);
        s1 = convlstm_ref(p, "convlstm1", &out2, 64, 32, (q, q), &s1);
        let in2: Vec<f32> = if ac {
            let tile: Vec<f32> = poses[0].iter().chain(&poses[i + 1]).copied().collect();
            planes_ref(&tile, q * q).into_iter().chain(s1.0.iter().copied()).collect()
        } else {
            s1.0.clone()
        };
        s2 = convlstm_ref(p, "convlstm2", &in2, if ac { 2 * np + 32 } else { 32 }, 32, (q, q), &s2);
        let out3 = up_ref(&relu(conv("upconv1", &s2.0, 32, q)), 32, q, q);
        let skip: Vec<f32> = out1.iter().chain(&out3).copied().collect();
        let out4 = up_ref(&relu(conv("upconv2", &skip, 64, s / 2)), 32, s / 2, s / 2);
        let motion: Vec<f32> = conv("outconv", &out4, 32, s).into_iter().map(f32::tanh).collect();
        let y: Vec<f32> = if add { motion.iter().zip(&x).map(|(m, v)| m + v).collect() } else { motion };
        if i + 1 >= c {
            outs.push(y.clone());
        }
        prev = y;
    }
    outs
}

/// Window `w` of a batch as flat frames and poses.
fn window(batch: &Batch, w: usize) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let frames = batch.frames.get(w).unwrap();
    let t = frames.dims()[0];
    let f = (0..t).map(|i| flat(&frames.get(i).unwrap())).collect();
    let p = batch.poses.get(w).unwrap().to_vec2::<f32>().unwrap();
    (f, p)
}

// ---- Building blocks ------------------------------------------------------------------------

/// candle's `conv2d` plus the bias: the reference for [`conv2d_same`].
fn candle_conv(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
    let k = w.dims()[2];
    x.conv2d(w, k / 2, 1, 1, 1).unwrap().broadcast_add(&b.reshape((1, (), 1, 1)).unwrap()).unwrap()
}

#[test]
fn conv_matches_candle_forward_and_gradients() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // (batch, cin, cout, h, w, k): one image, row chunking (48 channels × 32 columns), 5×5
    // kernels, non-square images, one-channel output; planes under 64 pixels, whose images
    // share patch matrices: the whole batch as one block (2×2, and 4×4 for 3 images), blocks
    // of 4 or 5 images with a shorter last one, with input gradients through the scattered
    // patch gradients (cin < cout) and the flipped kernel (cin ≥ cout); wide kernels (more
    // than 2^18 values), whose products get 256 columns: blocks of 4 + 2 images at 8×8, two
    // chunks of 10 rows where the cache budget alone would make four of 5, blocks of 2 + 1
    // images at 12×12 through the flipped kernel.
    for (b, cin, cout, h, w, k) in [
        (1, 3, 8, 6, 7, 3),
        (3, 15, 48, 8, 8, 3),
        (2, 48, 8, 32, 32, 3),
        (2, 27, 24, 9, 5, 5),
        (3, 4, 1, 4, 4, 5),
        (5, 6, 10, 4, 4, 3),
        (9, 12, 4, 4, 4, 3),
        (6, 5, 7, 3, 5, 3),
        (5, 12, 4, 2, 2, 3),
        (6, 40, 264, 8, 8, 5),
        (1, 64, 170, 20, 16, 5),
        (3, 104, 104, 12, 12, 5),
    ] {
        let x = var(&mut rng, &[b, cin, h, w], -1.0, 1.0);
        let bound = 1.0 / ((cin * k * k) as f32).sqrt();
        let wt = var(&mut rng, &[cout, cin, k, k], -bound, bound);
        let bias = var(&mut rng, &[cout], -bound, bound);
        let probe = tensor(&mut rng, &[b, cout, h, w], -1.0, 1.0);
        let ours = conv2d_same(x.as_tensor(), wt.as_tensor(), bias.as_tensor()).unwrap();
        let theirs = candle_conv(x.as_tensor(), wt.as_tensor(), bias.as_tensor());
        let what = format!("b{b} {cin}→{cout} {h}×{w} k{k}");
        assert!(max_abs_diff(&ours, &theirs) < 1e-4, "{what}: forward");
        let g_ours = (ours * &probe).unwrap().sum_all().unwrap().backward().unwrap();
        let g_theirs = (theirs * &probe).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in [("input", &x), ("weight", &wt), ("bias", &bias)] {
            let (a, c) = (g_ours.get(v.as_tensor()).unwrap(), g_theirs.get(v.as_tensor()).unwrap());
            assert!(
                max_abs_diff(a, c) < 1e-4 * (1.0 + flat(c).iter().fold(0f32, |m, x| m.max(x.abs()))),
                "{what}: d{name}"
            );
        }
    }
}

#[test]
fn conv_matches_direct_summation() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let (cin, cout, h, w, k) = (5, 6, 7, 9, 5);
    let x = tensor(&mut rng, &[2, cin, h, w], -1.0, 1.0);
    let wt = tensor(&mut rng, &[cout, cin, k, k], -0.2, 0.2);
    let bias = tensor(&mut rng, &[cout], -0.2, 0.2);
    let ours = conv2d_same(&x, &wt, &bias).unwrap();
    for i in 0..2 {
        let want = conv_ref(&flat(&x.get(i).unwrap()), cin, h, w, &flat(&wt), &flat(&bias), k);
        assert_close(&flat(&ours.get(i).unwrap()), &want, 1e-5, "direct conv");
    }
}

#[test]
fn conv_rejects_bad_shapes() {
    let x = Tensor::zeros((1, 3, 4, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
    let even = Tensor::zeros((2, 3, 2, 2), candle_core::DType::F32, &Device::Cpu).unwrap();
    let wrong_in = Tensor::zeros((2, 4, 3, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
    let bias = Tensor::zeros(2, candle_core::DType::F32, &Device::Cpu).unwrap();
    assert!(conv2d_same(&x, &even, &bias).is_err());
    assert!(conv2d_same(&x, &wrong_in, &bias).is_err());
}

/// `n` constant `h`×`w` planes per image holding `values` (`[B, n]`), with candle ops.
fn candle_planes(values: &Tensor, h: usize, w: usize) -> Tensor {
    let (b, n) = values.dims2().unwrap();
    values.reshape((b, n, 1, 1)).unwrap().broadcast_as((b, n, h, w)).unwrap().contiguous().unwrap()
}

/// The gradients of `Σ probe·out` with respect to `vars`.
fn grads_of(out: &Tensor, probe: &Tensor, vars: &[&Tensor]) -> Vec<Tensor> {
    let g = (out * probe).unwrap().sum_all().unwrap().backward().unwrap();
    vars.iter().map(|v| g.get(v).cloned().unwrap_or_else(|| v.zeros_like().unwrap())).collect()
}

fn assert_grads_close(a: &[Tensor], b: &[Tensor], tol: f32, what: &str) {
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let scale = 1.0 + flat(y).iter().fold(0f32, |m, v| m.max(v.abs()));
        let d = max_abs_diff(x, y);
        assert!(d <= tol * scale, "{what}: gradient {i} differs by {d} (scale {scale})");
    }
}

/// A layer over channel groups (constant planes first, then two tensors) with fused ReLU,
/// against candle's conv2d of the materialised concatenation, values and gradients.
#[test]
fn multi_group_conv_with_relu_matches_candle() {
    let mut rng = ChaCha8Rng::seed_from_u64(16);
    let (b, h, w) = (3, 7, 6);
    let mut p = ParamStore::new(9, &Device::Cpu);
    let layer = Conv2d::new(&mut p, "layer", 4 + 2 + 5, 8, 3).unwrap();
    let vm = p.into_varmap();
    let (weight, bias) = {
        let d = vm.data().lock().unwrap();
        (d["layer.weight"].as_tensor().clone(), d["layer.bias"].as_tensor().clone())
    };
    let tile = tensor(&mut rng, &[b, 4], -1.0, 1.0);
    let a = var(&mut rng, &[b, 2, h, w], -1.0, 1.0);
    let c = var(&mut rng, &[b, 5, h, w], -1.0, 1.0);
    let probe = tensor(&mut rng, &[b, 8, h, w], -1.0, 1.0);
    let bound = layer.bind(Mode::Train).unwrap();
    let ours = bound
        .forward_relu(&[Channels::Constant(&tile), Channels::All(a.as_tensor()), Channels::All(c.as_tensor())])
        .unwrap();
    let input = Tensor::cat(&[&candle_planes(&tile, h, w), a.as_tensor(), c.as_tensor()], 1).unwrap();
    let theirs = candle_conv(&input, &weight, &bias).relu().unwrap();
    assert!(max_abs_diff(&ours, &theirs) < 1e-5, "forward");
    let vars = [a.as_tensor(), c.as_tensor(), &weight, &bias];
    assert_grads_close(&grads_of(&ours, &probe, &vars), &grads_of(&theirs, &probe, &vars), 1e-5, "multi-group conv");
    let plain = bound
        .forward(&[Channels::Constant(&tile), Channels::All(a.as_tensor()), Channels::All(c.as_tensor())])
        .unwrap();
    assert!(max_abs_diff(&plain, &candle_conv(&input, &weight, &bias)) < 1e-5, "without ReLU");
    // Constant groups must come first, and the channels must add up.
    assert!(bound
        .forward(&[Channels::All(a.as_tensor()), Channels::Constant(&tile), Channels::All(c.as_tensor())])
        .is_err());
    assert!(bound.forward(&[Channels::Constant(&tile), Channels::All(c.as_tensor())]).is_err());
}

/// Two stacked ConvLSTM cells over three steps (the second fed constant planes and the
/// first's h, as in ACTVP) against the same cells composed of candle ops (conv2d, cat,
/// narrow, sigmoid, tanh): states, and gradients of the inputs and every weight.
#[test]
fn convlstm_steps_match_composed_candle_ops() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let (b, h, w, cin, h1, h2, nt) = (2, 5, 6, 3, 4, 5, 3);
    let mut p = ParamStore::new(8, &Device::Cpu);
    let cell1 = ConvLstmCell::new(&mut p, "a", cin, h1, 3).unwrap();
    let cell2 = ConvLstmCell::new(&mut p, "b", nt + h1, h2, 3).unwrap();
    let vm = p.into_varmap();
    let get = |n: &str| vm.data().lock().unwrap()[n].as_tensor().clone();
    let (wa, ba, wbk, bb) = (get("a.conv.weight"), get("a.conv.bias"), get("b.conv.weight"), get("b.conv.bias"));
    let xs: Vec<Var> = (0..3).map(|_| var(&mut rng, &[b, cin, h, w], -1.0, 1.0)).collect();
    let tiles: Vec<Tensor> = (0..3).map(|_| tensor(&mut rng, &[b, nt], -1.0, 1.0)).collect();
    let probe_h = tensor(&mut rng, &[b, h2, h, w], -1.0, 1.0);
    let probe_c = tensor(&mut rng, &[b, h2, h, w], -1.0, 1.0);

    let (c1, c2) = (cell1.bind(Mode::Train).unwrap(), cell2.bind(Mode::Train).unwrap());
    let (mut s1, mut s2) = (ConvLstmState::zero(), ConvLstmState::zero());
    for (x, tile) in xs.iter().zip(&tiles) {
        s1 = c1.step(&[Channels::All(x.as_tensor())], &s1).unwrap();
        s2 = c2.step(&[Channels::Constant(tile), Channels::Hidden(&s1)], &s2).unwrap();
    }
    let (ours_h, ours_c) = (s2.h().unwrap().unwrap(), s2.c().unwrap().unwrap());

    let cell =
        |x: &Tensor, state: Option<(Tensor, Tensor)>, wt: &Tensor, bias: &Tensor, hd: usize| -> (Tensor, Tensor) {
            let (hh, cc) = state.unwrap_or_else(|| {
                let z = Tensor::zeros((b, hd, h, w), candle_core::DType::F32, &Device::Cpu).unwrap();
                (z.clone(), z)
            });
            let g = candle_conv(&Tensor::cat(&[x, &hh], 1).unwrap(), wt, bias);
            let part = |k: usize| g.narrow(1, k * hd, hd).unwrap();
            let sig = |t: Tensor| candle_nn::ops::sigmoid(&t).unwrap();
            let c_new = ((sig(part(1)) * cc).unwrap() + (sig(part(0)) * part(3).tanh().unwrap()).unwrap()).unwrap();
            let h_new = (sig(part(2)) * c_new.tanh().unwrap()).unwrap();
            (h_new, c_new)
        };
    let (mut r1, mut r2) = (None::<(Tensor, Tensor)>, None::<(Tensor, Tensor)>);
    for (x, tile) in xs.iter().zip(&tiles) {
        let n1 = cell(x.as_tensor(), r1.take(), &wa, &ba, h1);
        let in2 = Tensor::cat(&[&candle_planes(tile, h, w), &n1.0], 1).unwrap();
        r2 = Some(cell(&in2, r2.take(), &wbk, &bb, h2));
        r1 = Some(n1);
    }
    let (ref_h, ref_c) = r2.unwrap();
    assert!(max_abs_diff(&ours_h, &ref_h) < 1e-5 && max_abs_diff(&ours_c, &ref_c) < 1e-5, "states");

    let mut vars: Vec<&Tensor> = xs.iter().map(|v| v.as_tensor()).collect();
    vars.extend([&wa, &ba, &wbk, &bb]);
    let loss = |hh: &Tensor, cc: &Tensor| {
        ((hh * &probe_h).unwrap().sum_all().unwrap() + (cc * &probe_c).unwrap().sum_all().unwrap()).unwrap()
    };
    let ga = loss(&ours_h, &ours_c).backward().unwrap();
    let gb = loss(&ref_h, &ref_c).backward().unwrap();
    let pick =
        |g: &candle_core::backprop::GradStore| vars.iter().map(|v| g.get(v).unwrap().clone()).collect::<Vec<_>>();
    assert_grads_close(&pick(&ga), &pick(&gb), 1e-5, "ConvLSTM");
}

/// Max-pooling and upsampling against candle's forward ops; gradients against the
/// definition (candle's own max-pool gradient is scaled by the window's fraction of maxima,
/// a quarter for a unique maximum, so it is not a reference).
#[test]
fn pooling_and_upsampling_match_candle_and_their_definitions() {
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let (b, c, h, w) = (2, 3, 6, 8);
    let x = var(&mut rng, &[b, c, h, w], -1.0, 1.0);
    let probe_pool = tensor(&mut rng, &[b, c, h / 2, w / 2], -1.0, 1.0);
    let probe_up = tensor(&mut rng, &[b, c, 2 * h, 2 * w], -1.0, 1.0);
    let pooled = max_pool2(x.as_tensor()).unwrap();
    assert_eq!(max_abs_diff(&pooled, &x.as_tensor().max_pool2d(2).unwrap()), 0.0);
    let grads = (pooled * &probe_pool).unwrap().sum_all().unwrap().backward().unwrap();
    let (xs, pp) = (flat(x.as_tensor()), flat(&probe_pool));
    let mut want = vec![0f32; xs.len()];
    for plane in 0..b * c {
        for oy in 0..h / 2 {
            for ox in 0..w / 2 {
                let cells =
                    [(0, 0), (0, 1), (1, 0), (1, 1)].map(|(dy, dx)| (plane * h + 2 * oy + dy) * w + 2 * ox + dx);
                let best = cells.into_iter().fold(cells[0], |m, i| if xs[i] > xs[m] { i } else { m });
                want[best] = pp[(plane * (h / 2) + oy) * (w / 2) + ox];
            }
        }
    }
    assert_eq!(flat(grads.get(x.as_tensor()).unwrap()), want, "max-pool gradient");

    let up = upsample_nearest2(x.as_tensor()).unwrap();
    assert_eq!(max_abs_diff(&up, &x.as_tensor().upsample_nearest2d(2 * h, 2 * w).unwrap()), 0.0);
    let grads = (up * &probe_up).unwrap().sum_all().unwrap().backward().unwrap();
    let pu = flat(&probe_up);
    let want: Vec<f32> = (0..xs.len())
        .map(|i| {
            let (plane, y, xx) = (i / (h * w), (i / w) % h, i % w);
            [(0, 0), (0, 1), (1, 0), (1, 1)]
                .iter()
                .map(|(dy, dx)| pu[(plane * 2 * h + 2 * y + dy) * 2 * w + 2 * xx + dx])
                .sum()
        })
        .collect();
    assert_close(&flat(grads.get(x.as_tensor()).unwrap()), &want, 1e-6, "upsampling gradient");
}

/// Ties and NaN as PyTorch's max-pooling: a window's gradient goes to its first maximum
/// (order top-left, top-right, bottom-left, bottom-right); a NaN counts as the maximum, the
/// last NaN taking the gradient. The four windows side by side (pooled four at a time) and
/// each alone.
#[test]
fn max_pooling_breaks_ties_and_nans_as_pytorch() {
    let nan = f32::NAN;
    // Windows: all equal; top-right = bottom-left; NaN top-left and bottom-left; NaN top-right.
    let top = [1., 1., 0., 2., nan, 5., 3., nan];
    let bottom = [1., 1., 2., 1., nan, 1., 0., 0.];
    let pooled_want = [1., 2., nan, nan];
    let grad_want = [[1., 0., 0., 2., 0., 0., 0., 4.], [0., 0., 0., 0., 3., 0., 0., 0.]];
    let windows = |r: std::ops::Range<usize>| (r.start / 2..r.end / 2, r);
    for (pooled_at, at) in std::iter::once(windows(0..8)).chain((0..8).step_by(2).map(|j| windows(j..j + 2))) {
        let (t, b) = (&top[at.clone()], &bottom[at.clone()]);
        let x = Var::from_vec([t, b].concat(), (1, 1, 2, at.len()), &Device::Cpu).unwrap();
        let pooled = max_pool2(x.as_tensor()).unwrap();
        let p = flat(&pooled);
        let same = |a: f32, b: f32| a == b || (a.is_nan() && b.is_nan());
        assert!(p.iter().zip(&pooled_want[pooled_at.clone()]).all(|(&a, &b)| same(a, b)), "{at:?}: {p:?}");
        let probe: Vec<f32> = pooled_at.clone().map(|j| j as f32 + 1.0).collect();
        let probe = Tensor::from_vec(probe, (1, 1, 1, pooled_at.len()), &Device::Cpu).unwrap();
        let grads = (pooled * probe).unwrap().sum_all().unwrap().backward().unwrap();
        let want = [&grad_want[0][at.clone()], &grad_want[1][at.clone()]].concat();
        assert_eq!(flat(grads.get(x.as_tensor()).unwrap()), want, "{at:?}");
    }
}

/// On odd sizes the last row and column are dropped, as PyTorch's `MaxPool2d(2)`: values as
/// candle's, and no gradient reaches the dropped edges.
#[test]
fn max_pooling_drops_odd_edges() {
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    let (h, w) = (5, 7);
    let x = var(&mut rng, &[2, 3, h, w], -1.0, 1.0);
    let pooled = max_pool2(x.as_tensor()).unwrap();
    assert_eq!(pooled.dims(), &[2, 3, 2, 3]);
    assert_eq!(max_abs_diff(&pooled, &x.as_tensor().max_pool2d(2).unwrap()), 0.0);
    let grads = pooled.sum_all().unwrap().backward().unwrap();
    let g = flat(grads.get(x.as_tensor()).unwrap());
    for (i, &v) in g.iter().enumerate() {
        let (y, xx) = ((i / w) % h, i % w);
        if y == h - 1 || xx == w - 1 {
            assert_eq!(v, 0.0, "gradient at dropped ({y}, {xx})");
        }
    }
    assert_eq!(g.iter().sum::<f32>(), (2 * 3 * 2 * 3) as f32, "one unit of gradient per window");
}

/// Two ConvLSTM steps (from the zero state, then from the state it produced) against the
/// plain-f32 cell.
#[test]
fn convlstm_steps_match_a_plain_cell() {
    let (cin, hd, h, w) = (4, 6, 5, 7);
    let mut p = ParamStore::new(5, &Device::Cpu);
    let cell = ConvLstmCell::new(&mut p, "cell", cin, hd, 3).unwrap();
    assert_eq!(p.parameter_count(), 4 * hd * (cin + hd) * 9 + 4 * hd);
    let weights = params(&p.into_varmap());
    let mut rng = ChaCha8Rng::seed_from_u64(15);
    let bound = cell.bind(Mode::Eval).unwrap();
    let mut state = ConvLstmState::zero();
    let mut reference = vec![(vec![0f32; hd * h * w], vec![0f32; hd * h * w]); 2];
    for step in 0..2 {
        let x = tensor(&mut rng, &[2, cin, h, w], -1.0, 1.0);
        state = bound.step(&[Channels::All(&x)], &state).unwrap();
        let out = state.h().unwrap().unwrap();
        assert_eq!(out.dims(), &[2, hd, h, w]);
        for (i, r) in reference.iter_mut().enumerate() {
            *r = convlstm_ref(&weights, "cell", &flat(&x.get(i).unwrap()), cin, hd, (h, w), r);
            assert_close(&flat(&out.get(i).unwrap()), &r.0, 1e-5, &format!("step {step} h"));
            assert_close(&flat(&state.c().unwrap().unwrap().get(i).unwrap()), &r.1, 1e-5, &format!("step {step} c"));
        }
    }
    assert!(
        bound.step(&[Channels::All(&tensor(&mut rng, &[2, cin + 1, h, w], 0.0, 1.0))], &state).is_err(),
        "wrong input channels"
    );
}

// ---- Models ---------------------------------------------------------------------------------

#[test]
fn parameter_counts_names_and_flags() {
    let cfg = ModelConfig::study();
    let registry = Registry::builtin();
    for (name, display, count) in IMAGE_MODELS {
        assert!(registry.names().contains(&name), "{name} is registered (so the generic registry tests cover it)");
        assert!(registry.planned_reason(name).is_none());
        let model = build(name, &cfg);
        let info = model.info();
        assert_eq!(info.parameters, count, "{name}");
        assert_eq!(weights(model.as_ref()).iter().map(|(_, w)| w.len()).sum::<usize>(), count, "{name} varmap");
        assert_eq!(info.display_name, display);
        assert_eq!(info.representation, Representation::Image { size: 32 });
        assert!(info.extends_horizon && info.features.image && !info.features.linear && !info.features.stochastic);
        assert!(!info.features.encoder_decoder);
        assert_eq!((info.training.learning_rate, info.training.batch_size), (1e-3, 32));
    }
    let actvp = build("actvp", &cfg);
    assert_eq!(actvp.info().training.loss, LossKind::WeightedL1);
    assert_eq!(actvp.info().training.epochs, 50);
    assert!(actvp.info().features.action_conditioned && !actvp.info().features.optical_flow);
    let names: Vec<String> = weights(actvp.as_ref()).into_iter().map(|(k, _)| k).collect();
    assert_eq!(
        names,
        [
            "conv1.bias",
            "conv1.weight",
            "conv2.bias",
            "conv2.weight",
            "convlstm1.conv.bias",
            "convlstm1.conv.weight",
            "convlstm2.conv.bias",
            "convlstm2.conv.weight"
        ]
    );
    // PyTorch's default bounds, 1/√(in·k·k).
    let p = params(actvp.varmap().unwrap());
    for (name, fan_in) in
        [("convlstm1.conv", 15 * 9), ("convlstm2.conv", 48 * 9), ("conv1", 27 * 25), ("conv2", 24 * 25)]
    {
        let bound = 1.0 / (fan_in as f32).sqrt();
        for part in ["weight", "bias"] {
            let w = param(&p, &format!("{name}.{part}"));
            let max = w.iter().fold(0f32, |m, x| m.max(x.abs()));
            assert!(max <= bound && max > 0.5 * bound, "{name}.{part}: max |w| {max}, bound {bound}");
        }
    }
}

#[test]
fn sizes_follow_the_pose_dimension_and_options_are_checked() {
    let cfg = ModelConfig { pose_dim: 9, ..ModelConfig::study() };
    // ConvLSTM2 sees 18 tile planes: (18 + 12 + 24)·96·9 + 96.
    let convlstm2 = 54 * 96 * 9 + 96;
    assert_eq!(build("actvp", &cfg).info().parameters, 6_528 + convlstm2 + 16_224 + 1_803);
    let bad = ModelConfig { options: serde_yaml_ng::from_str("hidden: 3").unwrap(), ..ModelConfig::study() };
    let err = Registry::builtin().build("actvp", &bad).err().unwrap().to_string();
    assert!(err.contains("actvp") && err.contains("hidden"), "{err}");
}

#[test]
fn outputs_have_the_horizon_shape() {
    let cfg = ModelConfig { context: 3, horizon: 2, ..ModelConfig::study() };
    for (name, _, _) in IMAGE_MODELS {
        let model = build(name, &cfg);
        let batch = image_batch(2, 32, &cfg, 1);
        for mode in [Mode::Eval, Mode::Train] {
            assert_eq!(model.forward(&batch, mode).unwrap().dims(), &[2, 2, 3, 32, 32], "{name}");
        }
    }
}

#[test]
fn actvp_forward_matches_a_plain_implementation() {
    let cfg = ModelConfig { context: 3, horizon: 3, ..ModelConfig::study() };
    let model = build("actvp", &cfg);
    let s = 6;
    let batch = image_batch(2, s, &cfg, 3);
    let eval = model.forward(&batch, Mode::Eval).unwrap();
    let train = model.forward(&batch, Mode::Train).unwrap();
    for w in 0..2 {
        let (frames, poses) = window(&batch, w);
        let want = actvp_ref(&params(model.varmap().unwrap()), &frames, &poses, cfg.context, s);
        for (t, want_t) in want.iter().enumerate() {
            assert_close(&flat(&eval.get(w).unwrap().get(t).unwrap()), want_t, 1e-4, "actvp eval");
            assert_close(&flat(&train.get(w).unwrap().get(t).unwrap()), want_t, 1e-4, "actvp train");
        }
    }
}

#[test]
fn pmn_family_flags_and_defaults() {
    let cfg = ModelConfig::study();
    for (name, ac, of) in [("pmn", false, true), ("pmn_ac", true, true), ("pmn_ac_na", true, false)] {
        let info = build(name, &cfg).info().clone();
        assert_eq!((info.features.action_conditioned, info.features.optical_flow), (ac, of), "{name}");
        assert_eq!((info.training.loss, info.training.epochs), (LossKind::L1, 25), "{name}");
        let names: Vec<String> = weights(build(name, &cfg).as_ref()).into_iter().map(|(k, _)| k).collect();
        for layer in ["conv1", "conv2", "convlstm1.conv", "convlstm2.conv", "upconv1", "upconv2", "outconv"] {
            for part in ["weight", "bias"] {
                assert!(names.contains(&format!("{layer}.{part}")), "{name}: {layer}.{part}");
            }
        }
        assert_eq!(names.len(), 14, "{name}");
    }
    // PMN-AC's ConvLSTM2 sees 2·P tile planes: 9-D poses add 6·(4·32·9) weights.
    let sincos = ModelConfig { pose_dim: 9, ..ModelConfig::study() };
    assert_eq!(build("pmn_ac", &sincos).info().parameters, 246_371 + 6 * 4 * 32 * 9);
    assert_eq!(build("pmn", &sincos).info().parameters, 232_547);
    let odd = image_batch(1, 6, &ModelConfig { context: 1, horizon: 1, ..cfg.clone() }, 2);
    assert!(build("pmn", &cfg).forward(&odd, Mode::Eval).is_err(), "6×6 images cannot be pooled twice");
}

#[test]
fn pmn_family_forward_matches_a_plain_implementation() {
    let cfg = ModelConfig { context: 2, horizon: 2, ..ModelConfig::study() };
    let s = 8;
    let batch = image_batch(2, s, &cfg, 6);
    for (name, ac, add) in [("pmn", false, true), ("pmn_ac", true, true), ("pmn_ac_na", true, false)] {
        let model = build(name, &cfg);
        let eval = model.forward(&batch, Mode::Eval).unwrap();
        let train = model.forward(&batch, Mode::Train).unwrap();
        let p = params(model.varmap().unwrap());
        for w in 0..2 {
            let (frames, poses) = window(&batch, w);
            let want = pmn_ref(&p, &frames, &poses, cfg.context, s, ac, add);
            for (t, want_t) in want.iter().enumerate() {
                assert_close(&flat(&eval.get(w).unwrap().get(t).unwrap()), want_t, 1e-4, &format!("{name} eval"));
                assert_close(&flat(&train.get(w).unwrap().get(t).unwrap()), want_t, 1e-4, &format!("{name} train"));
            }
        }
    }
}

/// The conv ops give bit-identical values and gradients whatever the number of threads
/// (blocks of images fixed by the sizes, reductions over images in image order).
#[test]
fn conv_ops_do_not_depend_on_the_thread_count() {
    let cfg = ModelConfig { context: 2, horizon: 2, ..ModelConfig::study() };
    let batch = image_batch(5, 8, &cfg, 8);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            IMAGE_MODELS
                .iter()
                .map(|(name, _, _)| {
                    let model = build(name, &cfg);
                    let loss = model.training_loss(&batch, LossKind::L1).unwrap();
                    let grads = loss.backward().unwrap();
                    let data = model.varmap().unwrap().data().lock().unwrap();
                    let mut g: Vec<(String, Vec<f32>)> =
                        data.iter().map(|(k, v)| (k.clone(), flat(grads.get(v.as_tensor()).unwrap()))).collect();
                    g.sort_by(|a, b| a.0.cmp(&b.0));
                    (flat(&model.forward(&batch, Mode::Eval).unwrap()), g)
                })
                .collect::<Vec<_>>()
        })
    };
    assert!(run(1) == run(3), "results differ between 1 and 3 threads");
}

/// Runs `steps` Adam updates of `name` on one fixed batch; returns the losses.
fn train_losses(
    name: &str,
    cfg: &ModelConfig,
    batch: &Batch,
    steps: usize,
    lr: f64,
) -> (Vec<f32>, Vec<(String, Vec<f32>)>) {
    let model = build(name, cfg);
    let mut adam = Adam::new(model.varmap().unwrap(), lr).unwrap();
    let kind = model.info().training.loss;
    let losses = (0..steps)
        .map(|_| {
            let loss = model.training_loss(batch, kind).unwrap();
            adam.step(&loss.backward().unwrap()).unwrap();
            loss.to_scalar::<f32>().unwrap()
        })
        .collect();
    (losses, weights(model.as_ref()))
}

#[test]
fn seeded_init_forward_and_training_are_deterministic() {
    let cfg = ModelConfig { context: 2, horizon: 2, ..ModelConfig::study() };
    let batch = image_batch(2, 8, &cfg, 4);
    for (name, _, _) in IMAGE_MODELS {
        let (a, b) = (build(name, &cfg), build(name, &cfg));
        assert_eq!(weights(a.as_ref()), weights(b.as_ref()), "{name}: same seed, same weights");
        let other = build(name, &ModelConfig { seed: 43, ..cfg.clone() });
        assert_ne!(weights(a.as_ref()), weights(other.as_ref()), "{name}: another seed");
        let (ya, yb) = (a.forward(&batch, Mode::Eval).unwrap(), b.forward(&batch, Mode::Eval).unwrap());
        assert_eq!(flat(&ya), flat(&yb), "{name}: forward");
        let (la, wa) = train_losses(name, &cfg, &batch, 2, 1e-3);
        let (lb, wb) = train_losses(name, &cfg, &batch, 2, 1e-3);
        assert_eq!(la, lb, "{name}: losses");
        assert_eq!(wa, wb, "{name}: trained weights");
    }
}

/// A learnable tiny problem: every window shows one still image (the next frame is the
/// current one).
#[test]
fn training_on_a_tiny_problem_lowers_the_loss() {
    let cfg = ModelConfig { context: 2, horizon: 3, ..ModelConfig::study() };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (b, s, t) = (2, 8, 5);
    let still =
        tensor(&mut rng, &[b, 1, 3, s, s], 0.2, 0.8).broadcast_as((b, t, 3, s, s)).unwrap().contiguous().unwrap();
    let batch =
        Batch { frames: still, poses: tensor(&mut rng, &[b, t, cfg.pose_dim], 0.0, 1.0), context: 2, horizon: 3 };
    for (name, _, _) in IMAGE_MODELS {
        let (losses, _) = train_losses(name, &cfg, &batch, 40, 3e-3);
        let (first, last) = (losses[0], *losses.last().unwrap());
        assert!(last < 0.5 * first, "{name}: loss {first} → {last}");
    }
}

// ---- Against PyTorch ------------------------------------------------------------------------

/// The configuration and window of the PyTorch fixture.
fn fixture_case() -> (ModelConfig, Batch) {
    let cfg = ModelConfig { context: 3, horizon: 2, ..ModelConfig::study() };
    let batch = image_batch(1, 32, &cfg, 2024);
    (cfg, batch)
}

fn fixture_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/image_models_torch")
}

/// Writes the seeded weights of every image model and the fixture window, as little-endian
/// f32 files, to `$TACTILE_FIXTURE_DIR` for `tests/fixtures/make_image_fixture.py`.
#[test]
#[ignore = "tooling: writes the inputs of the PyTorch fixture"]
fn dump_inputs_for_the_pytorch_fixture() {
    let dir = std::path::PathBuf::from(std::env::var("TACTILE_FIXTURE_DIR").expect("set TACTILE_FIXTURE_DIR"));
    let write = |name: &str, t: &Tensor| {
        let bytes: Vec<u8> = flat(t).iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(dir.join(name), bytes).unwrap();
    };
    let (cfg, batch) = fixture_case();
    write("frames", &batch.frames);
    write("poses", &batch.poses);
    for (name, _, _) in IMAGE_MODELS {
        let model = build(name, &cfg);
        let data = model.varmap().unwrap().data().lock().unwrap();
        let mut names = Vec::new();
        for (key, var) in data.iter() {
            write(&format!("{name}.{key}"), var.as_tensor());
            names.push(format!("{key} {}", var.dims().iter().map(|d| d.to_string()).collect::<Vec<_>>().join(" ")));
        }
        std::fs::write(dir.join(format!("{name}.names")), names.join("\n")).unwrap();
    }
}

/// Every image model, with its seeded weights, predicts what the study's architecture in
/// PyTorch predicts from the same weights (loaded by name with `strict=True`) on a fixed
/// window (`tests/fixtures/make_image_fixture.py`).
#[test]
fn image_models_match_pytorch() {
    let (cfg, batch) = fixture_case();
    for (name, _, _) in IMAGE_MODELS {
        let bytes = std::fs::read(fixture_dir().join(format!("{name}.f32"))).unwrap();
        let want: Vec<f32> = bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        let got = flat(&build(name, &cfg).forward(&batch, Mode::Eval).unwrap());
        assert_close(&got, &want, 1e-5, &format!("{name} against PyTorch"));
    }
}
