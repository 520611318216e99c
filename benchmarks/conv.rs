//! Speed of the image models' convolution and of ACTVP / PMN training steps.
//!
//! Threads are process-wide: run once per thread count,
//! `RAYON_NUM_THREADS=1 cargo bench --bench conv` and `RAYON_NUM_THREADS=2 cargo bench --bench conv`
//! (the thread count is part of every benchmark's name). Groups:
//!
//! - `conv`: one convolution forward, and forward + backward (gradients of input, weight and
//!   bias), at ACTVP's two largest shapes with batch 32 on 32×32 images: ConvLSTM2's
//!   48 → 96 channels 3×3, and conv1's 27 → 24 channels 5×5; tactile-bench's `conv2d_same`
//!   against candle's `conv2d` (+ bias).
//! - `actvp`, `pmn`, `pmn_ac`, `pmn_ac_na`: one training step (forward, backward, Adam) on a batch of 32 windows of
//!   20 frames 32×32×3 (10 context + 10 predicted), and inference at batch 1 and 32.

use candle_core::{Device, Tensor, Var};
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::time::Duration;
use tactile_bench::common::threads::on_pool;
use tactile_bench::models::{Batch, Mode, Model, ModelConfig, Registry};
use tactile_bench::ops::conv::conv2d_same;
use tactile_bench::train::adam::Adam;

fn threads() -> String {
    format!("{}t", rayon::current_num_threads())
}

/// A random tensor; candle's generator is unseeded, which does not matter for timing.
fn rand(dims: &[usize]) -> Tensor {
    Tensor::rand(-1f32, 1f32, dims, &Device::Cpu).unwrap()
}

fn conv(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv");
    g.sample_size(10).warm_up_time(Duration::from_secs(2)).measurement_time(Duration::from_secs(8));
    for (label, cin, cout, k) in [("convlstm2 48-96 3x3", 48, 96, 3), ("conv1 27-24 5x5", 27, 24, 5)] {
        let x = Var::from_tensor(&rand(&[32, cin, 32, 32])).unwrap();
        let w = Var::from_tensor(&(rand(&[cout, cin, k, k]) * 0.1).unwrap()).unwrap();
        let b = Var::from_tensor(&(rand(&[cout]) * 0.1).unwrap()).unwrap();
        let ours = || conv2d_same(x.as_tensor(), w.as_tensor(), b.as_tensor()).unwrap();
        let candle = || {
            let y = x.as_tensor().conv2d(w.as_tensor(), k / 2, 1, 1, 1).unwrap();
            y.broadcast_add(&b.as_tensor().reshape((1, cout, 1, 1)).unwrap()).unwrap()
        };
        g.bench_function(format!("{label} forward ours {}", threads()), |bench| bench.iter(|| black_box(ours())));
        g.bench_function(format!("{label} forward candle {}", threads()), |bench| bench.iter(|| black_box(candle())));
        g.bench_function(format!("{label} forward+backward ours {}", threads()), |bench| {
            bench.iter(|| black_box(ours().sum_all().unwrap().backward().unwrap()))
        });
        g.bench_function(format!("{label} forward+backward candle {}", threads()), |bench| {
            bench.iter(|| black_box(candle().sum_all().unwrap().backward().unwrap()))
        });
    }
    g.finish();
}

/// A batch of `b` random windows of 10 + 10 frames 32×32×3 and 6-D poses.
fn batch(b: usize) -> Batch {
    let frames = rand(&[b, 20, 3, 32, 32]).affine(0.5, 0.5).unwrap();
    Batch { frames, poses: rand(&[b, 20, 6]), context: 10, horizon: 10 }
}

/// Training step and inference benchmarks of the registered model `name`.
fn model_steps(c: &mut Criterion, name: &str) {
    tactile_bench::allocator::keep_freed_memory(); // as the CLI runs (TACTILE_MALLOC=default: off)
    let model: Box<dyn Model> = Registry::builtin().build(name, &ModelConfig::study()).unwrap();
    let mut g = c.benchmark_group(name);
    g.sample_size(10).warm_up_time(Duration::from_secs(3)).measurement_time(Duration::from_secs(25));
    let train = batch(32);
    let mut adam = Adam::new(model.varmap().unwrap(), 1e-3).unwrap();
    let kind = model.info().training.loss;
    g.bench_function(format!("train step b32 {}", threads()), |bench| {
        bench.iter(|| {
            black_box(on_pool(|| {
                let loss = model.training_loss(&train, kind).unwrap();
                adam.step(&loss.backward().unwrap()).unwrap();
                loss
            }))
        })
    });
    g.measurement_time(Duration::from_secs(8));
    for b in [1, 32] {
        let data = batch(b);
        g.bench_function(format!("inference b{b} {}", threads()), |bench| {
            bench.iter(|| black_box(on_pool(|| model.forward(&data, Mode::Eval).unwrap())))
        });
    }
    g.finish();
}

fn actvp(c: &mut Criterion) {
    model_steps(c, "actvp");
}

fn pmn(c: &mut Criterion) {
    model_steps(c, "pmn");
}

fn pmn_ac(c: &mut Criterion) {
    model_steps(c, "pmn_ac");
}

fn pmn_ac_na(c: &mut Criterion) {
    model_steps(c, "pmn_ac_na");
}

criterion_group!(benches, conv, actvp, pmn, pmn_ac, pmn_ac_na);
criterion_main!(benches);
