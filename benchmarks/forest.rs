//! Slip forest: fit on a fixed synthetic set (2,000 × 96, 100 trees) and single-frame
//! predict latency, the call the control step makes once per predicted frame.
//!
//! `cargo bench --bench forest`

use criterion::{criterion_group, criterion_main, Criterion};
use linfa::prelude::Fit;
use linfa::Dataset;
use std::hint::black_box;
use tactile_bench::slip::synthetic::synthetic_problem;
use tactile_bench::slip::{ForestSpec, SlipForestParams};

fn forest(c: &mut Criterion) {
    let (x, y) = synthetic_problem(2000, 1);
    let data = Dataset::new(x, y);
    let params = SlipForestParams(ForestSpec::default());
    let mut group = c.benchmark_group("slip_forest");
    group.sample_size(10);
    group.bench_function("fit_2000x96_100_trees", |b| b.iter(|| params.fit(black_box(&data)).unwrap()));
    group.finish();

    let fitted = params.fit(&data).unwrap();
    let (probe, _) = synthetic_problem(256, 2);
    let rows: Vec<Vec<f64>> = probe.outer_iter().map(|r| r.to_vec()).collect();
    let mut i = 0;
    c.bench_function("slip_forest/predict_one_frame", |b| {
        b.iter(|| {
            i = (i + 1) % rows.len();
            fitted.proba_one(black_box(&rows[i]))
        })
    });
}

criterion_group!(benches, forest);
criterion_main!(benches);
