//! Speed of SVG: one training step (teacher-forced loss, backward, Adam) on the study's batch
//! of 16 windows of 10 + 10 frames 32×32×3, inference at batch 1 and 16, an ACTVP training
//! step at batch 32 in the same process as the baseline (the figure of
//! `results/conv_performance.md`), and a profile of SVG's convolutions at their training
//! shapes: every encoder and decoder layer on the 16·20 = 320 (encoder) or 16·19 = 304
//! (decoder) images one batched call sees, forward and forward + backward, tactile-bench's
//! layers against candle's own `conv2d` / `conv_transpose2d`.
//!
//!     RAYON_NUM_THREADS=1 cargo bench --bench svg

use candle_core::{Device, Tensor, Var};
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::time::Duration;
use tactile_bench::common::threads::on_pool;
use tactile_bench::models::{Batch, Mode, Model, ModelConfig, Registry};
use tactile_bench::nn::{ConvShape, ConvTranspose2d, StridedConv2d};
use tactile_bench::nn::{Init, ParamStore};
use tactile_bench::train::adam::Adam;

fn threads() -> String {
    format!("{}t", rayon::current_num_threads())
}

/// A random tensor; candle's generator is unseeded, which does not matter for timing.
fn rand(dims: &[usize]) -> Tensor {
    Tensor::rand(0f32, 1f32, dims, &Device::Cpu).unwrap()
}

fn batch(b: usize) -> Batch {
    Batch { frames: rand(&[b, 20, 3, 32, 32]), poses: rand(&[b, 20, 6]), context: 10, horizon: 10 }
}

fn train_step(c: &mut Criterion, name: &str, b: usize) {
    tactile_bench::allocator::keep_freed_memory(); // as the CLI runs (TACTILE_MALLOC=default: off)
    let model: Box<dyn Model> = Registry::builtin().build(name, &ModelConfig::study()).unwrap();
    let mut g = c.benchmark_group(name);
    g.sample_size(10).warm_up_time(Duration::from_secs(3)).measurement_time(Duration::from_secs(20));
    let train = batch(b);
    let info = model.info().clone();
    let mut adam = Adam::new(model.varmap().unwrap(), info.training.learning_rate).unwrap();
    g.bench_function(format!("train step b{b} {}", threads()), |bench| {
        bench.iter(|| {
            black_box(on_pool(|| {
                let loss = model.training_loss(&train, info.training.loss).unwrap();
                adam.step(&loss.backward().unwrap()).unwrap();
                loss
            }))
        })
    });
    if name == "svg" {
        g.measurement_time(Duration::from_secs(8));
        for b in [1, 16] {
            let data = batch(b);
            g.bench_function(format!("inference b{b} {}", threads()), |bench| {
                bench.iter(|| black_box(on_pool(|| model.forward(&data, Mode::Eval).unwrap())))
            });
        }
    }
    g.finish();
}

fn svg(c: &mut Criterion) {
    train_step(c, "svg", 16);
}

fn actvp(c: &mut Criterion) {
    train_step(c, "actvp", 32);
}

/// SVG's layers (study sizes) on the images of one training batch: tactile-bench's layers
/// (`ours`) against candle's own `conv2d` / `conv_transpose2d` + bias on the same values.
fn layers(c: &mut Criterion) {
    let mut g = c.benchmark_group("svg_layers");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(4));
    let k4 = |in_ch, out_ch, stride, padding| ConvShape { in_ch, out_ch, k: 4, stride, padding, output_padding: 0 };
    let down = [
        ("encoder c1", k4(3, 32, 2, 1), 32),
        ("encoder c2", k4(32, 64, 2, 1), 16),
        ("encoder c3", k4(64, 128, 2, 1), 8),
        ("encoder c4", k4(128, 256, 1, 0), 4),
    ];
    let up = [
        ("decoder upc1", k4(256, 256, 1, 0), 1),
        ("decoder upc2", k4(384, 64, 2, 1), 4),
        ("decoder upc3", k4(128, 32, 2, 1), 8),
        ("decoder upc4", k4(64, 3, 2, 1), 16),
    ];
    let all = down.iter().map(|&(l, s, h)| (l, s, h, false)).chain(up.iter().map(|&(l, s, h)| (l, s, h, true)));
    for (label, shape, side, transposed) in all {
        let n = if transposed { 16 * 19 } else { 16 * 20 };
        let mut p = ParamStore::new(1, &Device::Cpu);
        let x = Var::from_tensor(&rand(&[n, shape.in_ch, side, side])).unwrap();
        let ours: Box<dyn Fn(Mode) -> Tensor> = if transposed {
            let conv = ConvTranspose2d::new(&mut p, "c", shape, Init::Normal { std: 0.02 }).unwrap();
            let x = x.clone();
            Box::new(move |m| conv.forward(x.as_tensor(), m).unwrap())
        } else {
            let conv = StridedConv2d::new(&mut p, "c", shape, Init::Normal { std: 0.02 }).unwrap();
            let x = x.clone();
            Box::new(move |m| conv.forward(x.as_tensor(), m).unwrap())
        };
        let vm = p.into_varmap();
        let (w, b) = {
            let data = vm.data().lock().unwrap();
            (data["c.weight"].as_tensor().clone(), data["c.bias"].as_tensor().clone())
        };
        let candle = |m: Mode| {
            let (w, b) = match m {
                Mode::Train => (w.clone(), b.clone()),
                Mode::Eval => (w.detach(), b.detach()),
            };
            let s = shape;
            let y = if transposed {
                x.as_tensor().conv_transpose2d(&w, s.padding, s.output_padding, s.stride, 1).unwrap()
            } else {
                x.as_tensor().conv2d(&w, s.padding, s.stride, 1, 1).unwrap()
            };
            y.broadcast_add(&b.reshape((1, s.out_ch, 1, 1)).unwrap()).unwrap()
        };
        let impls: [(&str, &dyn Fn(Mode) -> Tensor); 2] = [("ours", &*ours), ("candle", &candle)];
        for (which, run) in impls {
            g.bench_function(format!("{label} forward {which} {}", threads()), |bench| {
                bench.iter(|| black_box(run(Mode::Eval)))
            });
            g.bench_function(format!("{label} forward+backward {which} {}", threads()), |bench| {
                bench.iter(|| black_box(run(Mode::Train).sum_all().unwrap().backward().unwrap()))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, svg, actvp, layers);
criterion_main!(benches);
