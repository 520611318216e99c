//! ACTP at the study size: one training step (the trainer's `train_step`: forward, backward
//! and Adam) on a batch of 32 windows of 20 frames, and inference of a 10 + 10 window at batch
//! 1 and 32 — the figures of the PyTorch peer (`shared/peer/pytorch_models_bench.py`). Group
//! `linear`: the same training step for the other taxel models (MLP, MLP-AC; their peer is
//! `benchmarks/peer/pytorch_mlp_bench.py`); the image models are in `conv.rs`.
//!
//! candle's thread count is process-wide and read from `RAYON_NUM_THREADS`, so run the bench
//! once per thread count; the count is part of each benchmark's name:
//!
//!     RAYON_NUM_THREADS=1 cargo bench --bench train_step
//!     RAYON_NUM_THREADS=2 cargo bench --bench train_step

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::time::Duration;
use tactile_bench::models::{Batch, Mode, ModelConfig, Registry};
use tactile_bench::spec::LossKind;
use tactile_bench::train::{adam::Adam, train_step};

fn batch(b: usize) -> Batch {
    Batch {
        frames: Tensor::rand(0f32, 1.0, (b, 20, 48), &Device::Cpu).unwrap(),
        poses: Tensor::rand(0f32, 1.0, (b, 20, 6), &Device::Cpu).unwrap(),
        context: 10,
        horizon: 10,
    }
}

fn actp(c: &mut Criterion) {
    tactile_bench::allocator::keep_freed_memory(); // as the CLI runs (TACTILE_MALLOC=default: off)
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    let model = Registry::builtin().build("actp", &ModelConfig::study()).unwrap();
    let mut adam = Adam::new(model.varmap().unwrap(), 1e-3).unwrap();
    let (b32, b1) = (batch(32), batch(1));
    let mut group = c.benchmark_group(format!("actp_threads_{threads}"));
    group.sample_size(20).warm_up_time(Duration::from_secs(2)).measurement_time(Duration::from_secs(6));
    group.bench_function("train_step_b32", |b| {
        b.iter(|| train_step(model.as_ref(), &mut adam, &b32, LossKind::Mse).unwrap())
    });
    group.bench_function("inference_b1", |b| b.iter(|| black_box(model.forward(&b1, Mode::Eval).unwrap())));
    group.bench_function("inference_b32", |b| b.iter(|| black_box(model.forward(&b32, Mode::Eval).unwrap())));
    group.finish();
}

fn linear(c: &mut Criterion) {
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    let b32 = batch(32);
    let mut group = c.benchmark_group(format!("linear_threads_{threads}"));
    group.sample_size(20).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(4));
    for name in ["mlp", "mlp_ac"] {
        let model = Registry::builtin().build(name, &ModelConfig::study()).unwrap();
        let mut adam = Adam::new(model.varmap().unwrap(), 1e-3).unwrap();
        let kind = model.info().training.loss;
        group.bench_function(format!("{name}_train_step_b32"), |b| {
            b.iter(|| train_step(model.as_ref(), &mut adam, &b32, kind).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, actp, linear);
criterion_main!(benches);
