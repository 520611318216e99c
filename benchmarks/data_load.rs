//! Loading the full flat dataset (`TACTILE_DATA`, 75 trials): parsing every CSV and
//! preprocessing (what a first run does), and reading the preprocessed-trial cache (what every
//! later run does). Without `TACTILE_DATA`: generating and preprocessing the synthetic dataset.
//!
//!     TACTILE_DATA=/path/to/tactile_prediction_flat_dataset cargo bench --bench data_load

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use std::time::Duration;
use tactile_bench::data::preprocess::prepare;
use tactile_bench::data::source::load_dataset;
use tactile_bench::spec::{DataSource, DataSpec, PreprocessSpec};

fn data_load(c: &mut Criterion) {
    let mut g = c.benchmark_group("data_load");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(10));
    let pre = PreprocessSpec::default();
    match std::env::var_os("TACTILE_DATA") {
        Some(dir) => {
            let dir = std::path::PathBuf::from(dir);
            g.bench_function("flat_parse_and_preprocess", |b| {
                b.iter(|| {
                    let (raw, _, _) = tactile_bench::data::flat::load_flat(&dir, 1).unwrap();
                    black_box(raw.iter().map(|r| prepare(r, &pre)).collect::<Vec<_>>())
                })
            });
            let cache = tempfile::tempdir().unwrap();
            let spec = DataSpec { path: Some(dir), cache_dir: cache.path().to_path_buf(), ..Default::default() };
            load_dataset(&spec, &pre).unwrap();
            g.bench_function("flat_from_cache", |b| b.iter(|| black_box(load_dataset(&spec, &pre).unwrap())));
        }
        None => {
            let spec = DataSpec { source: DataSource::Synthetic, ..Default::default() };
            g.bench_function("synthetic_generate_and_preprocess", |b| {
                b.iter(|| black_box(load_dataset(&spec, &pre).unwrap()))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, data_load);
criterion_main!(benches);
