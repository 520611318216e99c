//! Speed of a CDNA training step (batch 8, 10 + 10 frames of 64×64×3, the study's setting)
//! and where its time goes, with ACTVP's training step (batch 32, 32×32) measured in the same
//! run as the baseline.
//!
//! Threads are process-wide: `RAYON_NUM_THREADS=1 cargo bench --bench cdna` (the thread count
//! is part of every benchmark's name). Groups:
//!
//! - `cdna`: one training step (forward, backward, Adam) on 8 windows, scheduled sampling at
//!   step 0 (every window fed ground truth; the choice costs nothing measurable), and
//!   closed-loop inference at batch 1 and 8.
//! - `cdna-parts`: forward + backward of each layer kind at its CDNA shape for 8 images, one
//!   rollout step's worth (a training step runs 19 of them): the seven 5×5 ConvLSTMs
//!   (our custom op), the three strided and three transposed convolutions (our strided
//!   op), and the kernel application (candle's ops) + the masks' softmax and compositing
//!   (one op, `src/ops/composite.rs`).
//! - `cdna-16`: the training step at 16×16 (`configs/quick.yaml`'s CDNA cell), batch 8.
//! - `actvp`: ACTVP's training step at batch 32, the baseline.

use candle_core::{Device, Tensor, Var};
use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::time::Duration;
use tactile_bench::common::threads::on_pool;
use tactile_bench::models::cdna::normalised_kernels;
use tactile_bench::models::{Batch, Mode, Model, ModelConfig, Registry};
use tactile_bench::nn::{
    apply_kernels, Channels, ConvLstmCell, ConvLstmState, ConvShape, ConvTranspose2d, StridedConv2d,
};
use tactile_bench::nn::{Init, ParamStore};
use tactile_bench::ops::composite::composite;
use tactile_bench::train::adam::Adam;

fn threads() -> String {
    format!("{}t", rayon::current_num_threads())
}

/// A random tensor; candle's generator is unseeded, which does not matter for timing.
fn rand(dims: &[usize]) -> Tensor {
    Tensor::rand(-1f32, 1f32, dims, &Device::Cpu).unwrap()
}

/// `b` random windows of 10 + 10 frames `size`×`size`×3 and 6-D poses.
fn batch(b: usize, size: usize) -> Batch {
    let frames = rand(&[b, 20, 3, size, size]).affine(0.5, 0.5).unwrap();
    Batch { frames, poses: rand(&[b, 20, 6]).affine(0.5, 0.5).unwrap(), context: 10, horizon: 10 }
}

/// One training step of the registered model `name`, built with `cfg`, on `train`, in the
/// benchmark group `group`.
fn train_step(c: &mut Criterion, group: &str, name: &str, cfg: &ModelConfig, train: &Batch, seconds: u64) {
    tactile_bench::allocator::keep_freed_memory(); // as the CLI runs (TACTILE_MALLOC=default: off)
    let model: Box<dyn Model> = Registry::builtin().build(name, cfg).unwrap();
    let mut g = c.benchmark_group(group);
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(seconds));
    let mut adam = Adam::new(model.varmap().unwrap(), 1e-3).unwrap();
    let kind = model.info().training.loss;
    model.set_training_step(0);
    g.bench_function(format!("train step b{} {}", train.len(), threads()), |bench| {
        bench.iter(|| {
            black_box(on_pool(|| {
                let loss = model.training_loss(train, kind).unwrap();
                adam.step(&loss.backward().unwrap()).unwrap();
                loss
            }))
        })
    });
    if group == "cdna" {
        g.measurement_time(Duration::from_secs(10));
        for b in [1, 8] {
            let data = batch(b, 64);
            g.bench_function(format!("inference b{b} {}", threads()), |bench| {
                bench.iter(|| black_box(on_pool(|| model.forward(&data, Mode::Eval).unwrap())))
            });
        }
    }
    g.finish();
}

fn cdna(c: &mut Criterion) {
    train_step(c, "cdna", "cdna", &ModelConfig::study(), &batch(8, 64), 60);
}

/// CDNA as `configs/quick.yaml` trains it: 16×16 images (planes down to 2×2).
fn cdna16(c: &mut Criterion) {
    let mut cfg = ModelConfig::study();
    cfg.options.insert("image_size".into(), 16u64.into());
    train_step(c, "cdna-16", "cdna", &cfg, &batch(8, 16), 20);
}

fn actvp(c: &mut Criterion) {
    train_step(c, "actvp", "actvp", &ModelConfig::study(), &batch(32, 32), 25);
}

/// Forward + backward of one layer call, the gradient of every input and parameter kept.
fn fwd_bwd(out: Tensor) -> candle_core::backprop::GradStore {
    out.sum_all().unwrap().backward().unwrap()
}

fn parts(c: &mut Criterion) {
    let mut g = c.benchmark_group("cdna-parts");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(3));
    let mut p = ParamStore::new(1, &Device::Cpu);
    let b = 8;
    // ConvLSTMs: (input channels, hidden, side), Finn's state1 .. state7 on 64×64 images.
    let lstms = [(32, 32, 32), (32, 32, 32), (32, 64, 16), (64, 64, 16), (64, 128, 8), (128, 64, 16), (96, 32, 32)];
    for (i, &(cin, hidden, side)) in lstms.iter().enumerate() {
        let cell =
            ConvLstmCell::new(&mut p, &format!("state{}", i + 1), cin, hidden, 5).unwrap().bind(Mode::Train).unwrap();
        let x = Var::from_tensor(&rand(&[b, cin, side, side])).unwrap();
        let s0 = cell.step(&[Channels::All(&rand(&[b, cin, side, side]))], &ConvLstmState::zero()).unwrap();
        g.bench_function(
            format!("state{} convlstm {cin}+{hidden}->{hidden} 5x5 {side}x{side} {}", i + 1, threads()),
            |bench| {
                bench.iter(|| {
                    let s = cell.step(&[Channels::All(x.as_tensor())], &s0).unwrap();
                    black_box(fwd_bwd(s.h().unwrap().unwrap()))
                })
            },
        );
    }
    // Strided convolutions (the input padded as TensorFlow's SAME).
    for (name, cin, cout, k, side) in
        [("scale1_conv1", 3, 32, 5, 64), ("conv2", 32, 32, 3, 32), ("conv3", 64, 64, 3, 16)]
    {
        let conv = StridedConv2d::new(
            &mut p,
            name,
            ConvShape { in_ch: cin, out_ch: cout, k, stride: 2, padding: 0, output_padding: 0 },
            Init::PyTorch,
        )
        .unwrap();
        let x = Var::from_tensor(&rand(&[b, cin, side + k - 2, side + k - 2])).unwrap();
        g.bench_function(format!("{name} conv {cin}->{cout} {k}x{k}/2 from {side}x{side} {}", threads()), |bench| {
            bench.iter(|| black_box(fwd_bwd(conv.forward(x.as_tensor(), Mode::Train).unwrap())))
        });
    }
    for (name, ch, side) in [("convt1", 128, 8), ("convt2", 96, 16), ("convt3", 64, 32)] {
        let conv = ConvTranspose2d::new(
            &mut p,
            name,
            ConvShape { in_ch: ch, out_ch: ch, k: 3, stride: 2, padding: 0, output_padding: 0 },
            Init::PyTorch,
        )
        .unwrap();
        let x = Var::from_tensor(&rand(&[b, ch, side, side])).unwrap();
        g.bench_function(format!("{name} transposed {ch}->{ch} 3x3/2 from {side}x{side} {}", threads()), |bench| {
            bench.iter(|| black_box(fwd_bwd(conv.forward(x.as_tensor(), Mode::Train).unwrap())))
        });
    }
    let image = Var::from_tensor(&rand(&[b, 3, 64, 64])).unwrap();
    let raw = Var::from_tensor(&rand(&[b, 90])).unwrap();
    let logits = Var::from_tensor(&rand(&[b, 11, 64, 64])).unwrap();
    let generated = Var::from_tensor(&rand(&[b, 1, 3, 64, 64])).unwrap();
    g.bench_function(format!("kernels + masks + compositing 64x64 {}", threads()), |bench| {
        bench.iter(|| {
            let kernels = normalised_kernels(raw.as_tensor(), 10, 3).unwrap();
            let transformed = apply_kernels(image.as_tensor(), &kernels.narrow(1, 0, 9).unwrap()).unwrap();
            let candidates =
                Tensor::cat(&[&image.as_tensor().unsqueeze(1).unwrap(), generated.as_tensor(), &transformed], 1)
                    .unwrap();
            black_box(fwd_bwd(composite(&candidates, logits.as_tensor()).unwrap()))
        })
    });
    g.finish();
}

criterion_group!(benches, parts, cdna, cdna16, actvp);
criterion_main!(benches);
