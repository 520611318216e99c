//! Slip forest: fit on a fixed synthetic set (2,000 × 96, 100 trees) and single-frame
//! predict latency, the call the control step makes once per predicted frame. With
//! `TACTILE_DATA` set, also the fit on the train split of the real data (100 trees, the true
//! frames of every 4th train window start: the size of the quick protocol's model forests,
//! about 10,000 × 96).
//!
//! `cargo bench --bench forest`

use criterion::{criterion_group, criterion_main, Criterion};
use linfa::prelude::Fit;
use linfa::Dataset;
use std::hint::black_box;
use tactile_bench::slip::pipeline::{frame, Samples};
use tactile_bench::slip::synthetic::synthetic_problem;
use tactile_bench::slip::{ForestSpec, SlipFeatures, SlipForestParams};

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

fn train_split(c: &mut Criterion) {
    let Some(dir) = std::env::var_os("TACTILE_DATA") else { return };
    let pre = tactile_bench::spec::PreprocessSpec::default();
    let (raw, _, _) = tactile_bench::data::flat::load_flat(dir.as_ref(), 1).unwrap();
    let trials: Vec<_> =
        raw.iter().filter(|r| r.folder == "train").map(|r| tactile_bench::data::preprocess::prepare(r, &pre)).collect();
    let refs: Vec<_> = trials.iter().collect();
    let scaler = tactile_bench::data::scaler::Scaler::fit(&refs);
    let slip = tactile_bench::slip::SlipSpec::default();
    let mut samples = Samples::new(SlipFeatures::FrameAndDelta);
    for t in &trials {
        let labels = tactile_bench::slip::slip_labels(&t.marker_z, &slip).labels;
        let s = scaler.apply(t);
        for f in (1..s.len()).step_by(4) {
            samples.push(frame(&s.tactile, f), Some(frame(&s.tactile, f - 1)), labels[f]);
        }
    }
    let mut group = c.benchmark_group("slip_forest");
    group.sample_size(10).warm_up_time(std::time::Duration::from_secs(1));
    let spec = ForestSpec::default();
    group.bench_function(format!("fit_train_split_{}x96_100_trees", samples.len()), |b| {
        b.iter(|| black_box(samples.fit(&spec).unwrap()))
    });
    group.finish();
}

criterion_group!(benches, forest, train_split);
criterion_main!(benches);
