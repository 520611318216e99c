//! A plugin pays nothing for living outside the crate: the image plugin of the
//! `custom_model` example (`examples/custom_model/early_fusion.rs`, written with
//! `tactile_bench::plugin::*` alone) against the built-in PMN-AC, whose layers it shares
//! (the tile of actions enters one ConvLSTM earlier), one training step each (the trainer's
//! `train_step`: forward, backward and Adam) on a batch of 32 windows of 10 + 10 frames
//! 32×32×3. The two alternate, several rounds, so that drift of the machine's speed reaches
//! both.
//!
//!     RAYON_NUM_THREADS=1 cargo bench --bench plugin

#[path = "../examples/custom_model/early_fusion.rs"]
mod early_fusion;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, Criterion};
use std::time::Duration;
use tactile_bench::models::{Batch, Model, ModelConfig, Registry};
use tactile_bench::train::{adam::Adam, train_step};

/// Rounds of the two benchmarks, alternating.
const ROUNDS: usize = 3;

fn plugin(c: &mut Criterion) {
    tactile_bench::allocator::keep_freed_memory(); // as the CLI runs (TACTILE_MALLOC=default: off)
    let threads = rayon::current_num_threads();
    let frames = Tensor::rand(0f32, 1.0, (32, 20, 3, 32, 32), &Device::Cpu).unwrap();
    let poses = Tensor::rand(0f32, 1.0, (32, 20, 6), &Device::Cpu).unwrap();
    let batch = Batch { frames, poses, context: 10, horizon: 10 };
    let mut registry = Registry::builtin();
    registry.register("early_fusion", |cfg| Ok(Box::new(early_fusion::EarlyFusion::new(cfg)?)));
    let models: Vec<Box<dyn Model>> =
        ["pmn_ac", "early_fusion"].map(|name| registry.build(name, &ModelConfig::study()).unwrap()).into();
    let mut g = c.benchmark_group(format!("plugin_threads_{threads}"));
    g.sample_size(10).warm_up_time(Duration::from_secs(2)).measurement_time(Duration::from_secs(12));
    for round in 1..=ROUNDS {
        for model in &models {
            let mut adam = Adam::new(model.varmap().unwrap(), 1e-3).unwrap();
            let kind = model.info().training.loss;
            g.bench_function(format!("{} train step b32 round {round}", model.info().name), |b| {
                b.iter(|| train_step(model.as_ref(), &mut adam, &batch, kind).unwrap())
            });
        }
    }
    g.finish();
}

criterion_group!(benches, plugin);
criterion_main!(benches);
