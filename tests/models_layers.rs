//! Shared layers of the encoder-decoder models: seeded normal initialisation, buffers, batch
//! and layer normalisation, strided and transposed convolutions, each against values computed
//! by hand or by plain loops, and with gradients reaching every parameter.

use candle_core::{Device, Tensor};
use tactile_bench::models::Mode;
use tactile_bench::nn::{BatchNorm, BatchStats, LayerNorm};
use tactile_bench::nn::{ConvShape, ConvTranspose2d, StridedConv2d};
use tactile_bench::nn::{Init, ParamStore};

fn store() -> ParamStore {
    ParamStore::new(3, &Device::Cpu)
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "value {i}: {x} vs {y}");
    }
}

/// Deterministic test input with distinct values.
fn ramp(shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|i| ((i * 7919 % 97) as f32 / 97.0) - 0.4).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

#[test]
fn normal_init_is_seeded_and_has_the_asked_moments() {
    let draw = |seed| values(&ParamStore::new(seed, &Device::Cpu).normal("w", &[20_000], 0.5, 0.02).unwrap());
    let a = draw(1);
    assert_eq!(a, draw(1));
    assert_ne!(a, draw(2));
    let mean = a.iter().map(|&x| x as f64).sum::<f64>() / a.len() as f64;
    let std = (a.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / a.len() as f64).sqrt();
    assert!((mean - 0.5).abs() < 0.001, "mean {mean}");
    assert!((std - 0.02).abs() < 0.0005, "std {std}");
}

#[test]
fn buffers_are_not_parameters() {
    let mut p = store();
    BatchNorm::new(&mut p, "bn", 4, Init::PyTorch).unwrap();
    assert_eq!(p.parameter_count(), 8, "γ and β count, the running statistics do not");
    let err = p.buffer("bn.scale", &[1], 0.0).unwrap_err().to_string();
    assert!(err.contains("running_mean"), "{err}");
    assert!(p.uniform("x.running_var", &[1], 1.0).is_err());
}

#[test]
fn batch_norm_uses_batch_statistics_then_running_ones() {
    let mut p = store();
    let bn = BatchNorm::new(&mut p, "bn", 2, Init::PyTorch).unwrap();
    // Channel 0 holds 1, 2, 3, 4; channel 1 holds 10, 10, 10, 14 ([B = 2, C = 2, 2]).
    let x = Tensor::from_vec(vec![1f32, 2., 10., 10., 3., 4., 10., 14.], (2, 2, 2), &Device::Cpu).unwrap();
    let y = values(&bn.forward(&x, BatchStats::Batch, Mode::Train).unwrap());
    let (m0, v0) = (2.5f32, 1.25f32);
    let (m1, v1) = (11.0f32, 3.0f32);
    let n = |v: f32, m: f32, var: f32| (v - m) / (var + 1e-5).sqrt();
    close(
        &y,
        &[
            n(1., m0, v0),
            n(2., m0, v0),
            n(10., m1, v1),
            n(10., m1, v1),
            n(3., m0, v0),
            n(4., m0, v0),
            n(10., m1, v1),
            n(14., m1, v1),
        ],
        1e-5,
    );
    // Running statistics moved by momentum 0.1 towards the mean and the unbiased variance.
    let y = values(&bn.forward(&x, BatchStats::Running, Mode::Eval).unwrap());
    let (rm0, rv0) = (0.1 * m0, 0.9 + 0.1 * v0 * 4.0 / 3.0);
    close(&y[..2], &[(1.0 - rm0) / (rv0 + 1e-5).sqrt(), (2.0 - rm0) / (rv0 + 1e-5).sqrt()], 1e-5);
}

#[test]
fn layer_norm_normalises_each_item() {
    let mut p = store();
    let ln = LayerNorm::new(&mut p, "ln", 2, 1e-12).unwrap();
    let x = Tensor::from_vec(vec![1f32, 3., 5., 7., 0., 0., 0., 4.], (2, 2, 2, 1), &Device::Cpu).unwrap();
    let y = values(&ln.forward(&x, Mode::Eval).unwrap());
    let s0 = 5f32.sqrt();
    let s1 = 3f32.sqrt();
    close(&y, &[-3. / s0, -1. / s0, 1. / s0, 3. / s0, -1. / s1, -1. / s1, -1. / s1, 3. / s1], 1e-5);
}

#[test]
fn normalisation_parameters_get_gradients() {
    let mut p = store();
    let bn = BatchNorm::new(&mut p, "bn", 3, Init::Normal { std: 0.02 }).unwrap();
    let ln = LayerNorm::new(&mut p, "ln", 3, 1e-5).unwrap();
    let x = ramp(&[2, 3, 4, 4]);
    let w = ramp(&[2, 3, 4, 4]).affine(1.3, 0.2).unwrap();
    let y = ln.forward(&bn.forward(&x, BatchStats::Batch, Mode::Train).unwrap(), Mode::Train).unwrap();
    let grads = (y * w).unwrap().sum_all().unwrap().backward().unwrap();
    for (name, var) in p.into_varmap().data().lock().unwrap().iter() {
        let g = grads.get(var.as_tensor());
        if name.contains("running") {
            assert!(g.is_none(), "{name} is a buffer and must get no gradient");
        } else {
            let g = g.unwrap_or_else(|| panic!("{name} has no gradient"));
            assert!(values(g).iter().any(|v| v.abs() > 0.0), "{name}: zero gradient");
        }
    }
}

/// A convolution shape without output padding.
fn shape(in_ch: usize, out_ch: usize, k: usize, stride: usize, padding: usize) -> ConvShape {
    ConvShape { in_ch, out_ch, k, stride, padding, output_padding: 0 }
}

/// A plain-loop `nn.Conv2d` (transposed = false) or `nn.ConvTranspose2d` (true).
fn reference(x: &[f32], w: &[f32], b: &[f32], (n, h): (usize, usize), s: ConvShape, transposed: bool) -> Vec<f32> {
    let ConvShape { in_ch, out_ch, k, stride, padding, output_padding } = s;
    let oh = if transposed {
        (h - 1) * stride + k + output_padding - 2 * padding
    } else {
        (h + 2 * padding - k) / stride + 1
    };
    let mut y = vec![0f32; n * out_ch * oh * oh];
    for img in 0..n {
        for o in 0..out_ch {
            for i in 0..oh {
                for j in 0..oh {
                    y[((img * out_ch + o) * oh + i) * oh + j] = b[o];
                }
            }
        }
        for c in 0..in_ch {
            for ki in 0..k {
                for kj in 0..k {
                    for o in 0..out_ch {
                        let wv = if transposed {
                            w[((c * out_ch + o) * k + ki) * k + kj]
                        } else {
                            w[((o * in_ch + c) * k + ki) * k + kj]
                        };
                        if transposed {
                            // Input pixel (i, j) adds to output (i·stride + ki − padding, ...).
                            for i in 0..h {
                                for j in 0..h {
                                    let (oi, oj) = (
                                        (i * stride + ki) as isize - padding as isize,
                                        (j * stride + kj) as isize - padding as isize,
                                    );
                                    if oi >= 0 && oj >= 0 && (oi as usize) < oh && (oj as usize) < oh {
                                        y[((img * out_ch + o) * oh + oi as usize) * oh + oj as usize] +=
                                            wv * x[((img * in_ch + c) * h + i) * h + j];
                                    }
                                }
                            }
                        } else {
                            for i in 0..oh {
                                for j in 0..oh {
                                    let (xi, xj) = (
                                        (i * stride + ki) as isize - padding as isize,
                                        (j * stride + kj) as isize - padding as isize,
                                    );
                                    if xi >= 0 && xj >= 0 && (xi as usize) < h && (xj as usize) < h {
                                        y[((img * out_ch + o) * oh + i) * oh + j] +=
                                            wv * x[((img * in_ch + c) * h + xi as usize) * h + xj as usize];
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    y
}

#[test]
fn strided_and_transposed_convolutions_match_plain_loops() {
    // DCGAN's down (4×4, stride 2, padding 1: 8 → 4) and up (4 → 8) layers, and the 1×1 ↔ 4×4
    // bottleneck layers (4×4, stride 1, padding 0).
    for (s, h) in [(shape(3, 5, 4, 2, 1), 8), (shape(4, 6, 4, 1, 0), 4), (shape(3, 2, 5, 2, 2), 9)] {
        let mut p = store();
        let conv = StridedConv2d::new(&mut p, "c", s, Init::PyTorch).unwrap();
        let x = ramp(&[2, s.in_ch, h, h]);
        let y = conv.forward(&x, Mode::Eval).unwrap();
        let vm = p.into_varmap();
        let data = vm.data().lock().unwrap();
        let (w, b) = (values(data["c.weight"].as_tensor()), values(data["c.bias"].as_tensor()));
        close(&values(&y), &reference(&values(&x), &w, &b, (2, h), s, false), 1e-5);
    }
    // ... and CDNA's 3×3 stride 2 upsampling, without (8 → 15) and with output padding (8 → 16).
    let padded = ConvShape { output_padding: 1, ..shape(3, 2, 3, 2, 1) };
    for (s, h) in [
        (shape(5, 3, 4, 2, 1), 4),
        (shape(6, 4, 4, 1, 0), 1),
        (shape(3, 2, 3, 2, 1), 8),
        (padded, 8),
        (shape(3, 4, 1, 1, 0), 5),
    ] {
        let mut p = store();
        let conv = ConvTranspose2d::new(&mut p, "t", s, Init::Normal { std: 0.02 }).unwrap();
        let x = ramp(&[2, s.in_ch, h, h]);
        let y = conv.forward(&x, Mode::Eval).unwrap();
        let vm = p.into_varmap();
        let data = vm.data().lock().unwrap();
        let (w, b) = (values(data["t.weight"].as_tensor()), values(data["t.bias"].as_tensor()));
        assert_eq!(data["t.weight"].dims(), [s.in_ch, s.out_ch, s.k, s.k], "PyTorch's transposed-kernel layout");
        assert_eq!(y.dims()[2], s.transposed_side(h).unwrap());
        assert!(b.iter().all(|&v| v == 0.0), "Init::Normal zeroes the bias");
        close(&values(&y), &reference(&values(&x), &w, &b, (2, h), s, true), 1e-5);
    }
}

#[test]
fn strided_convolutions_pass_gradients() {
    let mut p = store();
    let down = StridedConv2d::new(&mut p, "down", shape(3, 4, 4, 2, 1), Init::PyTorch).unwrap();
    let up = ConvTranspose2d::new(&mut p, "up", shape(4, 3, 4, 2, 1), Init::PyTorch).unwrap();
    let x = candle_core::Var::from_tensor(&ramp(&[2, 3, 8, 8])).unwrap();
    let y = up.forward(&down.forward(x.as_tensor(), Mode::Train).unwrap(), Mode::Train).unwrap();
    assert_eq!(y.dims(), [2, 3, 8, 8]);
    let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
    assert!(grads.get(x.as_tensor()).is_some());
    for (name, var) in p.into_varmap().data().lock().unwrap().iter() {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name} has no gradient"));
        assert!(values(g).iter().any(|v| v.abs() > 0.0), "{name}: zero gradient");
    }
}

/// The layer's output and the gradients of Σ y·r (r a fixed ramp) with respect to (input,
/// weight, bias), computed by the layer (`ours`) or by candle's own `conv2d` /
/// `conv_transpose2d` on the same values.
fn layer_grads(s: ConvShape, batch: usize, h: usize, transposed: bool, ours: bool) -> [Vec<f32>; 4] {
    let mut p = store();
    let x = candle_core::Var::from_tensor(&ramp(&[batch, s.in_ch, h, h])).unwrap();
    let y = if transposed {
        let conv = ConvTranspose2d::new(&mut p, "c", s, Init::PyTorch).unwrap();
        ours.then(|| conv.forward(x.as_tensor(), Mode::Train).unwrap())
    } else {
        let conv = StridedConv2d::new(&mut p, "c", s, Init::PyTorch).unwrap();
        ours.then(|| conv.forward(x.as_tensor(), Mode::Train).unwrap())
    };
    let vm = p.into_varmap();
    let data = vm.data().lock().unwrap();
    let (w, b) = (data["c.weight"].as_tensor().clone(), data["c.bias"].as_tensor().clone());
    let y = y.unwrap_or_else(|| {
        let xt = x.as_tensor();
        let y = if transposed {
            xt.conv_transpose2d(&w, s.padding, s.output_padding, s.stride, 1).unwrap()
        } else {
            xt.conv2d(&w, s.padding, s.stride, 1, 1).unwrap()
        };
        y.broadcast_add(&b.reshape((1, s.out_ch, 1, 1)).unwrap()).unwrap()
    });
    let r = ramp(y.dims()).affine(1.7, 0.1).unwrap();
    let grads = (&y * r).unwrap().sum_all().unwrap().backward().unwrap();
    let g = |t: &Tensor| values(grads.get(t).expect("a gradient"));
    [values(&y), g(x.as_tensor()), g(&w), g(&b)]
}

/// The SVG (DCGAN-32) and CDNA layer shapes, with the input side.
fn layer_shapes() -> Vec<(ConvShape, usize, bool)> {
    vec![
        (shape(5, 3, 4, 2, 1), 4, true),                                    // DCGAN up: 4 → 8
        (shape(6, 4, 4, 1, 0), 1, true),                                    // DCGAN bottleneck up: 1 → 4
        (shape(4, 3, 3, 2, 1), 8, true),                                    // 8 → 15
        (ConvShape { output_padding: 1, ..shape(4, 3, 3, 2, 1) }, 8, true), // CDNA: 8 → 16
        (shape(4, 5, 1, 1, 0), 6, true),                                    // 1×1
        (shape(3, 5, 4, 2, 1), 8, false),                                   // DCGAN down: 8 → 4
        (shape(4, 6, 4, 1, 0), 4, false),                                   // DCGAN bottleneck down: 4 → 1
        (shape(3, 4, 3, 2, 1), 16, false),                                  // 16 → 8
        (shape(3, 2, 5, 2, 2), 9, false),                                   // 9 → 5
        (shape(4, 5, 1, 1, 0), 6, false),                                   // 1×1
    ]
}

#[test]
fn strided_and_transposed_gradients_match_candle() {
    assert_eq!(shape(4, 3, 3, 2, 1).transposed_side(8).unwrap(), 15);
    assert_eq!(ConvShape { output_padding: 1, ..shape(4, 3, 3, 2, 1) }.transposed_side(8).unwrap(), 16);
    for (s, h, transposed) in layer_shapes() {
        let ours = layer_grads(s, 3, h, transposed, true);
        let candle = layer_grads(s, 3, h, transposed, false);
        for (what, (a, b)) in
            ["output", "input gradient", "weight gradient", "bias gradient"].iter().zip(ours.iter().zip(&candle))
        {
            assert_eq!(a.len(), b.len(), "{s:?} transposed {transposed}: {what} sizes");
            let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
            for (i, (x, y)) in a.iter().zip(b).enumerate() {
                assert!((x - y).abs() <= 1e-5 * scale, "{s:?} transposed {transposed}: {what} {i}: {x} vs candle {y}");
            }
        }
    }
}

#[test]
fn strided_and_transposed_results_do_not_depend_on_the_thread_count() {
    // A batch large enough for several image chunks and weight-gradient groups.
    let run = |threads: usize, s: ConvShape, h: usize, transposed: bool| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| layer_grads(s, 37, h, transposed, true))
    };
    for (s, h, transposed) in
        [(shape(16, 8, 4, 2, 1), 4, true), (shape(8, 16, 4, 1, 0), 1, true), (shape(8, 16, 4, 2, 1), 8, false)]
    {
        assert_eq!(run(1, s, h, transposed), run(3, s, h, transposed), "{s:?} transposed {transposed}");
    }
}

#[test]
fn bad_convolution_shapes_are_errors() {
    let mut p = store();
    let err = ConvTranspose2d::new(&mut p, "t", ConvShape { output_padding: 2, ..shape(2, 2, 3, 2, 1) }, Init::PyTorch)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("output_padding") && err.contains('t'), "{err}");
    assert!(StridedConv2d::new(&mut p, "s", ConvShape { output_padding: 1, ..shape(2, 2, 3, 2, 1) }, Init::PyTorch)
        .is_err());
    let conv = StridedConv2d::new(&mut p, "c", shape(2, 2, 5, 1, 0), Init::PyTorch).unwrap();
    assert!(conv.forward(&ramp(&[1, 2, 3, 3]), Mode::Eval).is_err(), "3×3 input, 5×5 kernel, no padding");
    assert!(conv.forward(&ramp(&[1, 3, 8, 8]), Mode::Eval).is_err(), "wrong channel count");
}
