//! The control step at batch 1: one raw sensor frame and pose in, ACTP's 10 predicted frames
//! and the slip forest's probability for each out ([`StreamPredictor::push`]: causal
//! preprocessing, model, forest), on the fast path and on the candle path side by side.
//!
//!     RAYON_NUM_THREADS=1 cargo bench --bench control_step
//!
//! Group `fast_actp_step`: one step of the fast ACTP cell alone (1 or 9 windows, hidden size
//! 100 or 200). Criterion gives mean and median; the bench first prints p50 / p90 / p99 / max of its own
//! timing loop (every step timed) for both paths. What it serves:
//!
//! - `TACTILE_STREAM_RESULTS=<results folder>` (e.g. `results/stream`, written by `run` with
//!   an `actp` cell): that trained ACTP and its forests (the time to load them is printed
//!   first); the frames of a test trial of `TACTILE_DATA` (which must then be set);
//! - otherwise ACTP at the study size (seeded weights) with a 100-tree forest fitted on the
//!   built-in synthetic dataset, fed a synthetic trial. Tree depth, hence forest time, depends
//!   on the data: the first is the figure to report.

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::time::{Duration, Instant};
use tactile_bench::data::preprocess::prepare;
use tactile_bench::data::scaler::Scaler;
use tactile_bench::data::{RawTrial, TACTILE_DIM};
use tactile_bench::models::{ModelConfig, Registry};
use tactile_bench::slip::pipeline::{frame, Samples};
use tactile_bench::slip::{ForestSpec, SlipFeatures, SlipSpec};
use tactile_bench::spec::{PreprocessSpec, SyntheticSpec};
use tactile_bench::stream::replay::quantile;
use tactile_bench::stream::{EnginePath, StreamOptions, StreamPredictor};

/// The predictor for `engine` and the raw trial to feed it.
fn setup(engine: EnginePath) -> (StreamPredictor, RawTrial, &'static str) {
    let opts = StreamOptions { engine };
    let registry = Registry::builtin();
    if let Some(dir) = std::env::var_os("TACTILE_STREAM_RESULTS") {
        let data =
            std::env::var_os("TACTILE_DATA").expect("TACTILE_STREAM_RESULTS needs TACTILE_DATA for the trial's frames");
        let t0 = Instant::now();
        let predictor = StreamPredictor::load(dir.as_ref(), Some("actp"), &registry, &opts).unwrap();
        // A cell's model, scaler and forests (their saved trees) load before the first step.
        println!("{engine:?}: loaded the ACTP cell with its slip forests in {:.3} s", t0.elapsed().as_secs_f64());
        let (raw, _, _) = tactile_bench::data::flat::load_flat(data.as_ref(), 1).unwrap();
        let trial = raw.into_iter().filter(|t| t.folder == "test").max_by_key(|t| t.ee.len()).unwrap();
        return (predictor, trial, "trained ACTP and forest from TACTILE_STREAM_RESULTS, real test trial");
    }
    let raw = tactile_bench::data::synthetic::generate(&SyntheticSpec {
        train_trials: 8,
        test_trials: 1,
        frames: 600,
        seed: 7,
    });
    let pre = PreprocessSpec::default();
    let trials: Vec<_> = raw.iter().map(|r| prepare(r, &pre)).collect();
    let train: Vec<_> = trials.iter().filter(|t| t.folder == "train").collect();
    let scaler = Scaler::fit(&train);
    let slip = SlipSpec::default();
    let mut samples = Samples::new(SlipFeatures::FrameAndDelta);
    for t in &train {
        let labels = tactile_bench::slip::slip_labels(&t.marker_z, &slip).labels;
        let s = scaler.apply(t);
        for (f, &slip) in labels.iter().enumerate().skip(1) {
            samples.push(frame(&s.tactile, f), Some(frame(&s.tactile, f - 1)), slip);
        }
    }
    let forest = samples.fit(&ForestSpec::default()).unwrap();
    let model = registry.build("actp", &ModelConfig::study()).unwrap();
    let predictor =
        StreamPredictor::new(model, &pre, scaler, vec![(10, forest)], SlipFeatures::FrameAndDelta, 10, 10, &opts)
            .unwrap();
    let trial = raw.into_iter().find(|t| t.folder == "test").unwrap();
    (predictor, trial, "seeded ACTP, forest on synthetic data, synthetic trial")
}

/// Feeds the trial's frames in a loop (the stream is not reset at the wrap: the cost of a
/// step does not depend on the values).
struct Feeder {
    trial: RawTrial,
    next: usize,
    ahead: usize,
}

impl Feeder {
    fn step(&mut self, p: &mut StreamPredictor) -> bool {
        let n = self.trial.ee.len() - self.ahead - 1;
        let r = self.next % n;
        self.next += 1;
        let raw = &self.trial.tactile[r * TACTILE_DIM..(r + 1) * TACTILE_DIM];
        let out = p.push(raw, &self.trial.ee[r], &self.trial.ee[r + 1..=r + self.ahead]).unwrap();
        black_box(out).is_some()
    }
}

/// This thread's time on a CPU and waiting in the run queue so far, nanoseconds (Linux
/// `/proc/thread-self/schedstat`; zeros elsewhere): on a shared machine the wall time of a
/// step includes the time other processes held the core.
fn schedstat() -> (u64, u64) {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").unwrap_or_default();
    let mut v = text.split_whitespace().map(|x| x.parse::<u64>().unwrap_or(0));
    (v.next().unwrap_or(0), v.next().unwrap_or(0))
}

fn control_step(c: &mut Criterion) {
    let mut g = c.benchmark_group(format!("control_step_{}t", rayon::current_num_threads()));
    g.sample_size(50).warm_up_time(Duration::from_secs(2)).measurement_time(Duration::from_secs(6));
    for (engine, label) in [(EnginePath::Auto, "actp_forest_fast"), (EnginePath::Candle, "actp_forest_candle")] {
        let (mut predictor, trial, what) = setup(engine);
        let ahead = predictor.horizon() - predictor.delay();
        let mut feeder = Feeder { trial, next: 0, ahead };
        while !feeder.step(&mut predictor) {}
        let steps = if engine == EnginePath::Auto { 20_000 } else { 3_000 };
        let mut times = Vec::with_capacity(steps);
        let (cpu0, wait0) = schedstat();
        let start = Instant::now();
        for _ in 0..steps {
            let t0 = Instant::now();
            feeder.step(&mut predictor);
            times.push(t0.elapsed());
        }
        let wall = start.elapsed().as_secs_f64() * 1e6 / steps as f64;
        let (cpu1, wait1) = schedstat();
        times.sort();
        let us = |q: f64| quantile(&times, q).as_secs_f64() * 1e6;
        println!(
            "{label} ({what}; {} path): {steps} steps, p50 {:.0} µs, p90 {:.0} µs, p99 {:.0} µs, max {:.0} µs; mean wall {wall:.0} µs = on CPU {:.0} µs + waiting for a CPU {:.0} µs",
            predictor.engine_name(),
            us(0.5),
            us(0.9),
            us(0.99),
            us(1.0),
            (cpu1 - cpu0) as f64 / 1e3 / steps as f64,
            (wait1 - wait0) as f64 / 1e3 / steps as f64,
        );
        g.bench_function(label, |b| b.iter(|| feeder.step(&mut predictor)));
    }
    g.finish();
}

/// One step of the fast ACTP cell for one window and for 9 (the batched context step), at
/// hidden sizes 100 and 200: how the time grows with the weights (0.6 MB and 2.46 MB).
fn fast_steps(c: &mut Criterion) {
    let mut g = c.benchmark_group(format!("fast_actp_step_{}t", rayon::current_num_threads()));
    g.sample_size(30).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(3));
    for hidden in [100u64, 200] {
        let mut cfg = ModelConfig::study();
        cfg.options.insert("hidden".into(), hidden.into());
        let model = Registry::builtin().build("actp", &cfg).unwrap();
        let mut cell = model.fast_recurrent().unwrap().unwrap();
        for rows in [1usize, 9] {
            cell.reserve(rows);
            let x = vec![0.3f32; rows * TACTILE_DIM];
            let a = vec![0.5f32; rows * cell.pose_len()];
            let mut s = vec![0f32; rows * cell.state_len()];
            let mut o = vec![0f32; rows * TACTILE_DIM];
            g.bench_function(format!("hidden{hidden}_windows{rows}"), |b| {
                b.iter(|| cell.step(&x, &a, &a, &mut s, black_box(&mut o)))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, control_step, fast_steps);
criterion_main!(benches);
