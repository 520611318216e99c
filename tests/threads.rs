//! The thread count does not change a single bit: a few Adam steps of each model family at 1
//! and at 2 threads give identical weights. The kernels split their work over the images of
//! a batch and reduce in image order; candle's matrix products run on one thread below 2^24
//! multiply-adds, as fixed blocks of 64 rows or columns from 2^24 to 2^27, and split over
//! output blocks above (checked on products of each kind, beside a plain f64 product).
//!
//! One test, since it sets `RAYON_NUM_THREADS` (candle's matrix products read it) for the
//! whole process.

mod common;

use tactile_bench::models::{ModelConfig, Registry};
use tactile_bench::train::{adam::Adam, train_step};

/// The weights after three training steps of `name` on `threads` threads.
fn weights_after_steps(name: &str, threads: usize) -> Vec<(String, Vec<u32>)> {
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let options = if name == "cdna" { "{ image_size: 16, schedsamp_k: 5 }" } else { "{}" };
        let cfg = ModelConfig {
            context: 4,
            horizon: 3,
            options: serde_yaml_ng::from_str(options).unwrap(),
            ..ModelConfig::study()
        };
        let model = Registry::builtin().build(name, &cfg).unwrap();
        let batch = common::random_batch(model.as_ref(), &cfg, 6, 5);
        let varmap = model.varmap().unwrap();
        let mut adam = Adam::new(varmap, 1e-3).unwrap();
        for _ in 0..3 {
            train_step(model.as_ref(), &mut adam, &batch, model.info().training.loss).unwrap();
        }
        let mut w: Vec<_> = varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    v.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap()
                        .iter()
                        .map(|x| x.to_bits())
                        .collect(),
                )
            })
            .collect();
        w.sort_by(|a, b| a.0.cmp(&b.0));
        w
    })
}

/// The values of an `m × k` by `k × n` product on `threads` threads (`lhs_t`: the left
/// factor as a transposed view), and the same product summed in f64.
fn product(threads: usize, (m, k, n): (usize, usize, usize), lhs_t: bool) -> (Vec<f32>, Vec<f64>) {
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let values = |len: usize, seed: u32| -> Vec<f32> {
            (0..len as u32).map(|i| ((i.wrapping_mul(2_654_435_761) ^ seed) % 1000) as f32 / 999.0 - 0.5).collect()
        };
        let (va, vb) = (values(m * k, 1), values(k * n, 2));
        let dev = &candle_core::Device::Cpu;
        let a = if lhs_t {
            candle_core::Tensor::from_vec(va.clone(), (k, m), dev).unwrap().t().unwrap()
        } else {
            candle_core::Tensor::from_vec(va.clone(), (m, k), dev).unwrap()
        };
        let b = candle_core::Tensor::from_vec(vb.clone(), (k, n), dev).unwrap();
        let got = a.matmul(&b).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let at = |i: usize, p: usize| f64::from(if lhs_t { va[p * m + i] } else { va[i * k + p] });
        let exact = (0..m * n).map(|o| (0..k).map(|p| at(o / n, p) * f64::from(vb[p * n + o % n])).sum()).collect();
        (got, exact)
    })
}

/// Matrix products of each kind give the same bits at 1 and 2 threads, close to the f64 sums.
fn check_matrix_products() {
    // Whole (below 2^24), split by rows, split by columns (2^24 .. 2^27), gemm's own split.
    let shapes =
        [((32, 600, 480), false), ((1024, 256, 304), false), ((304, 256, 1024), true), ((512, 512, 512), false)];
    for ((m, k, n), lhs_t) in shapes {
        let ((one, exact), (two, _)) = (product(1, (m, k, n), lhs_t), product(2, (m, k, n), lhs_t));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert!(bits(&one) == bits(&two), "{m}×{k}·{k}×{n}: 1 and 2 threads differ");
        let worst = one.iter().zip(&exact).map(|(&g, e)| (f64::from(g) - e).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-3, "{m}×{k}·{k}×{n}: off the f64 product by {worst}");
    }
}

#[test]
fn one_and_two_threads_train_the_same_bits() {
    check_matrix_products();
    for name in ["mlp", "mlp_ac", "actp", "actvp", "pmn_ac", "svg", "cdna"] {
        let (one, two) = (weights_after_steps(name, 1), weights_after_steps(name, 2));
        for ((n, a), (_, b)) in one.iter().zip(&two) {
            let differ = a.iter().zip(b).filter(|(x, y)| x != y).count();
            assert_eq!(differ, 0, "{name}: {differ} of {} values of {n} differ between 1 and 2 threads", a.len());
        }
    }
}
