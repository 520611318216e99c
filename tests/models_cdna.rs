//! CDNA (Finn et al. 2016 as the study configured it): size, shapes, the normalised kernels and
//! masks, the depthwise kernel application against plain loops, scheduled sampling.

use candle_core::{Device, Tensor, Var};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tactile_bench::models::cdna::{ground_truth_probability, normalised_kernels, softmax_channels};
use tactile_bench::models::{Batch, Mode, Model, ModelConfig, Registry, Representation};
use tactile_bench::nn::apply_kernels;

fn uniform(n: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

fn cdna(cfg: &ModelConfig, options: &str) -> Box<dyn Model> {
    let cfg = ModelConfig { options: serde_yaml_ng::from_str(options).unwrap(), ..cfg.clone() };
    Registry::builtin().build("cdna", &cfg).unwrap()
}

fn stored_parameters(model: &dyn Model) -> usize {
    model.varmap().unwrap().data().lock().unwrap().values().map(|v| v.elem_count()).sum()
}

/// `b` windows of 64×64 images and poses, values in [0, 1).
fn batch(b: usize, cfg: &ModelConfig, size: usize, seed: u64) -> Batch {
    let t = cfg.context + cfg.horizon;
    Batch {
        frames: Tensor::from_vec(uniform(b * t * 3 * size * size, seed, 0.0, 1.0), (b, t, 3, size, size), &Device::Cpu)
            .unwrap(),
        poses: Tensor::from_vec(uniform(b * t * cfg.pose_dim, seed + 1, 0.0, 1.0), (b, t, cfg.pose_dim), &Device::Cpu)
            .unwrap(),
        context: cfg.context,
        horizon: cfg.horizon,
    }
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

/// Counted layer by layer in the module doc of `models/cdna.rs`: the seven 5×5 ConvLSTMs
/// 5,940,864; the strided and 1×1 convolutions 53,536; the transposed convolutions 267,552;
/// the 1×1 image and mask layers 910 (715 for 11 masks); nine per-channel layer norms 1,024;
/// `cdna_params` 8192·90 + 90 = 737,370 (3×3 kernels); `state_pred` 78. The study's ≈ 7.9 M
/// (7,901,430) needs per-element layer-norm parameters (PyTorch's `nn.LayerNorm([C, H, W])`).
#[test]
fn parameter_count() {
    let cfg = ModelConfig::study();
    let m = cdna(&cfg, "{}");
    assert_eq!(m.info().parameters, 7_001_334);
    assert_eq!(stored_parameters(m.as_ref()), 7_001_334);
    assert_eq!(m.info().display_name, "CDNA");
    assert_eq!(m.info().representation, Representation::Image { size: 64 });
    let t = m.info().training;
    assert_eq!((t.batch_size, t.learning_rate), (8, 1e-3));
    // Finn's 5×5 kernels: 8192·250 + 250 for cdna_params.
    assert_eq!(cdna(&cfg, "kernel_size: 5").info().parameters, 7_001_334 - 737_370 + 2_048_250);
    // One more mask (64 weights + 1 bias) when every transformed image is composited.
    assert_eq!(cdna(&cfg, "compositing: all").info().parameters, 7_001_334 + 65);
    let err = Registry::builtin()
        .build("cdna", &ModelConfig { options: serde_yaml_ng::from_str("image_size: 60").unwrap(), ..cfg.clone() })
        .err()
        .unwrap();
    assert!(err.to_string().contains("image_size"), "{err}");
}

#[test]
fn the_forget_gate_bias_starts_one_higher() {
    let m = cdna(&ModelConfig::study(), "{}");
    let data = m.varmap().unwrap().data().lock().unwrap();
    let bias = data["state1.conv.bias"].as_tensor().to_vec1::<f32>().unwrap();
    // [4·32]: gates i, f, o, g; PyTorch's bound 1/√(64·25) = 0.025.
    let bound = 1.0 / (64.0f32 * 25.0).sqrt();
    for (c, v) in bias.iter().enumerate() {
        let centre = if (32..64).contains(&c) { 1.0 } else { 0.0 };
        assert!((v - centre).abs() <= bound, "channel {c}: {v}");
    }
}

#[test]
fn shapes_at_64_and_closed_loop_evaluation() {
    let cfg = ModelConfig { context: 2, horizon: 3, ..ModelConfig::study() };
    let m = cdna(&cfg, "{}");
    let b = batch(2, &cfg, 64, 5);
    let pred = m.forward(&b, Mode::Eval).unwrap();
    assert_eq!(pred.dims(), [2, 3, 3, 64, 64]);
    // Convex combinations of images in [0, 1) (previous, σ(·), kernels summing to 1) stay there.
    let v = pred.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(v.iter().all(|x| (0.0..=1.0).contains(x)), "predictions leave [0, 1]");
    // Evaluation never reads the horizon frames.
    let poison = (b.target().unwrap().ones_like().unwrap() * f64::NAN).unwrap();
    let poisoned = Batch { frames: Tensor::cat(&[b.context_frames().unwrap(), poison], 1).unwrap(), ..b.clone() };
    assert_eq!(max_abs_diff(&m.forward(&poisoned, Mode::Eval).unwrap(), &pred), 0.0);
}

#[test]
fn scheduled_sampling_probability() {
    assert!((ground_truth_probability(900.0, 0) - 900.0 / 901.0).abs() < 1e-12);
    let half = (900.0 * 900f64.ln()).round() as u64; // 6122
    assert!((ground_truth_probability(900.0, half) - 0.5).abs() < 1e-3);
    assert!(ground_truth_probability(900.0, 100_000) < 1e-40);
    assert_eq!(ground_truth_probability(900.0, u64::MAX), 0.0);
    assert_eq!(ground_truth_probability(0.0, 0), 0.0);
}

/// Early in training every window sees its ground truth (round(2·900/901) = 2); late, none
/// does and the training forward pass is the closed-loop one; the draws depend only on
/// (seed, step).
#[test]
fn scheduled_sampling_follows_the_training_step() {
    let cfg = ModelConfig { context: 2, horizon: 3, ..ModelConfig::study() };
    let m = cdna(&cfg, "image_size: 16");
    let b = batch(2, &cfg, 16, 9);
    let closed = m.forward(&b, Mode::Eval).unwrap();
    m.set_training_step(1_000_000);
    assert_eq!(max_abs_diff(&m.forward(&b, Mode::Train).unwrap(), &closed), 0.0);
    m.set_training_step(0);
    let teacher = m.forward(&b, Mode::Train).unwrap();
    // The first prediction only sees context frames; later ones see the true horizon frames.
    assert_eq!(max_abs_diff(&teacher.narrow(1, 0, 1).unwrap(), &closed.narrow(1, 0, 1).unwrap()), 0.0);
    assert!(max_abs_diff(&teacher.narrow(1, 1, 2).unwrap(), &closed.narrow(1, 1, 2).unwrap()) > 0.0);
    // A batch of 8 at p = 0.5: 4 windows fed ground truth; the same step draws the same windows.
    let b8 = batch(8, &cfg, 16, 11);
    let closed8 = m.forward(&b8, Mode::Eval).unwrap();
    m.set_training_step(6122);
    let mixed = m.forward(&b8, Mode::Train).unwrap();
    assert_eq!(max_abs_diff(&m.forward(&b8, Mode::Train).unwrap(), &mixed), 0.0);
    // Step c (prediction 2) takes x_c: ground truth for 4 windows, the own prediction for 4.
    let second = |t: &Tensor, w: usize| t.get(w).unwrap().get(1).unwrap();
    let fed = (0..8).filter(|&w| max_abs_diff(&second(&mixed, w), &second(&closed8, w)) > 0.0).count();
    assert_eq!(fed, 4);
}

#[test]
fn kernels_are_normalised_and_masks_sum_to_one() {
    let raw = Tensor::from_vec(uniform(2 * 10 * 9, 3, -1.0, 1.0), (2, 90), &Device::Cpu).unwrap();
    let k = normalised_kernels(&raw, 10, 3).unwrap();
    assert_eq!(k.dims(), [2, 10, 3, 3]);
    let v = k.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(v.iter().all(|&x| x > 0.0));
    for kernel in v.chunks(9) {
        assert!((kernel.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
    let logits = Tensor::from_vec(uniform(2 * 11 * 4 * 4, 4, -20.0, 20.0), (2, 11, 4, 4), &Device::Cpu).unwrap();
    let masks = softmax_channels(&logits).unwrap();
    let sums = masks.sum(1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5), "{sums:?}");
    // Against exp(x)/Σexp(x) per pixel, and with a gradient.
    let lv = logits.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mv = masks.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for b in 0..2 {
        for p in 0..16 {
            let z: f64 = (0..11).map(|c| (lv[(b * 11 + c) * 16 + p] as f64).exp()).sum();
            for c in 0..11 {
                let want = (lv[(b * 11 + c) * 16 + p] as f64).exp() / z;
                assert!((mv[(b * 11 + c) * 16 + p] as f64 - want).abs() < 1e-5);
            }
        }
    }
    let var = Var::from_tensor(&logits).unwrap();
    let weights = Tensor::from_vec(uniform(2 * 11 * 16, 5, 0.0, 1.0), (2, 11, 4, 4), &Device::Cpu).unwrap();
    let g = softmax_channels(var.as_tensor()).unwrap().mul(&weights).unwrap().sum_all().unwrap().backward().unwrap();
    assert!(g.get(var.as_tensor()).is_some());
}

/// `apply_kernels` against plain loops, values and gradients (image and kernels).
#[test]
fn depthwise_kernel_application_matches_plain_loops() {
    let (b, c, h, w, n, k) = (2, 3, 5, 6, 4, 3);
    let img = uniform(b * c * h * w, 1, -1.0, 1.0);
    let ker = uniform(b * n * k * k, 2, -1.0, 1.0);
    let gout = uniform(b * n * c * h * w, 3, -1.0, 1.0);
    let image = Var::from_vec(img.clone(), (b, c, h, w), &Device::Cpu).unwrap();
    let kernels = Var::from_vec(ker.clone(), (b, n, k, k), &Device::Cpu).unwrap();
    let out = apply_kernels(image.as_tensor(), kernels.as_tensor()).unwrap();
    assert_eq!(out.dims(), [b, n, c, h, w]);
    let got = out.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let r = (k / 2) as i64;
    let mut want = vec![0f32; got.len()];
    let mut dimg = vec![0f32; img.len()];
    let mut dker = vec![0f32; ker.len()];
    for bi in 0..b {
        for ni in 0..n {
            for ci in 0..c {
                for y in 0..h {
                    for x in 0..w {
                        let o = (((bi * n + ni) * c + ci) * h + y) * w + x;
                        for i in 0..k {
                            for j in 0..k {
                                let (sy, sx) = (y as i64 + i as i64 - r, x as i64 + j as i64 - r);
                                if sy < 0 || sx < 0 || sy >= h as i64 || sx >= w as i64 {
                                    continue;
                                }
                                let p = ((bi * c + ci) * h + sy as usize) * w + sx as usize;
                                let kk = ((bi * n + ni) * k + i) * k + j;
                                want[o] += ker[kk] * img[p];
                                dimg[p] += ker[kk] * gout[o];
                                dker[kk] += img[p] * gout[o];
                            }
                        }
                    }
                }
            }
        }
    }
    for (g, e) in got.iter().zip(&want) {
        assert!((g - e).abs() < 1e-5, "{g} vs {e}");
    }
    let g = Tensor::from_vec(gout, out.dims(), &Device::Cpu).unwrap();
    let grads = out.mul(&g).unwrap().sum_all().unwrap().backward().unwrap();
    let gi = grads.get(image.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let gk = grads.get(kernels.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for (g, e) in gi.iter().zip(&dimg).chain(gk.iter().zip(&dker)) {
        assert!((g - e).abs() < 1e-4, "{g} vs {e}");
    }
    assert!(apply_kernels(
        image.as_tensor(),
        &Tensor::zeros((b, n, 2, 2), candle_core::DType::F32, &Device::Cpu).unwrap()
    )
    .is_err());
}

/// The training loss is the frame MSE plus 1e-4 · the state MSE (of states near [0, 1]: a
/// positive term below 1e-4).
#[test]
fn the_training_loss_adds_the_state_term() {
    let cfg = ModelConfig { context: 2, horizon: 2, ..ModelConfig::study() };
    let m = cdna(&cfg, "image_size: 16");
    let b = batch(2, &cfg, 16, 21);
    m.set_training_step(1_000_000); // closed loop: the train pass equals the eval pass
    let frames = m.forward(&b, Mode::Eval).unwrap();
    let frame_mse =
        (frames - b.target().unwrap()).unwrap().sqr().unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap();
    let loss = m.training_loss(&b, tactile_bench::spec::LossKind::Mse).unwrap().to_scalar::<f32>().unwrap();
    let state_term = loss - frame_mse;
    assert!(state_term > 0.0 && state_term < 1e-4, "state term {state_term}");
}

/// CDNA's 5×5 ConvLSTMs run on planes smaller than the kernel (its 8×8 bottleneck of 64×64
/// images is 1×1 at `image_size: 8`): the shared convolution against a plain loop there.
#[test]
fn five_by_five_convolution_on_planes_smaller_than_the_kernel() {
    for (h, w) in [(1, 1), (1, 2), (2, 3), (3, 1)] {
        let (cin, cout, k) = (2, 3, 5);
        let x = uniform(cin * h * w, 31, -1.0, 1.0);
        let wt = uniform(cout * cin * k * k, 32, -1.0, 1.0);
        let bias = uniform(cout, 33, -1.0, 1.0);
        let xt = Var::from_vec(x.clone(), (1, cin, h, w), &Device::Cpu).unwrap();
        let wv = Tensor::from_vec(wt.clone(), (cout, cin, k, k), &Device::Cpu).unwrap();
        let bv = Tensor::from_vec(bias.clone(), cout, &Device::Cpu).unwrap();
        let y = tactile_bench::ops::conv::conv2d_same(xt.as_tensor(), &wv, &bv).unwrap();
        let got = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let r = (k / 2) as i64;
        for o in 0..cout {
            for yy in 0..h {
                for xx in 0..w {
                    let mut want = bias[o];
                    for c in 0..cin {
                        for i in 0..k {
                            for j in 0..k {
                                let (sy, sx) = (yy as i64 + i as i64 - r, xx as i64 + j as i64 - r);
                                if sy >= 0 && sx >= 0 && sy < h as i64 && sx < w as i64 {
                                    want += wt[((o * cin + c) * k + i) * k + j]
                                        * x[(c * h + sy as usize) * w + sx as usize];
                                }
                            }
                        }
                    }
                    let g = got[(o * h + yy) * w + xx];
                    assert!((g - want).abs() < 1e-4, "{h}x{w}: {g} vs {want}");
                }
            }
        }
        let grads = y.sum_all().unwrap().backward().unwrap();
        assert!(grads.get(xt.as_tensor()).is_some());
    }
    let cfg = ModelConfig { context: 2, horizon: 2, ..ModelConfig::study() };
    let m = cdna(&cfg, "image_size: 8");
    assert_eq!(m.forward(&batch(2, &cfg, 8, 3), Mode::Eval).unwrap().dims(), [2, 2, 3, 8, 8]);
}
