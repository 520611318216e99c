//! The thread count does not change a single bit: a few Adam steps of each model family at 1
//! and at 2 threads give identical weights. The kernels split their work over the images of
//! a batch and reduce in image order; candle's matrix products run on one thread below 2^27
//! multiply-adds and split over output blocks above (checked on a 512³ product).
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

/// The bits of a 512 × 512 by 512 × 512 product (2^27 multiply-adds, the smallest that
/// candle's gemm splits over threads) on `threads` threads.
fn large_product(threads: usize) -> Vec<u32> {
    std::env::set_var("RAYON_NUM_THREADS", threads.to_string());
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let values = |seed: u32| -> Vec<f32> {
            (0..512 * 512u32).map(|i| ((i.wrapping_mul(2_654_435_761) ^ seed) % 1000) as f32 / 999.0 - 0.5).collect()
        };
        let dev = &candle_core::Device::Cpu;
        let a = candle_core::Tensor::from_vec(values(1), (512, 512), dev).unwrap();
        let b = candle_core::Tensor::from_vec(values(2), (512, 512), dev).unwrap();
        a.matmul(&b).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()
    })
}

#[test]
fn one_and_two_threads_train_the_same_bits() {
    assert!(large_product(1) == large_product(2), "a 512³ product differs between 1 and 2 threads");
    for name in ["mlp", "mlp_ac", "actp", "actvp", "pmn_ac", "svg", "cdna"] {
        let (one, two) = (weights_after_steps(name, 1), weights_after_steps(name, 2));
        for ((n, a), (_, b)) in one.iter().zip(&two) {
            let differ = a.iter().zip(b).filter(|(x, y)| x != y).count();
            assert_eq!(differ, 0, "{name}: {differ} of {} values of {n} differ between 1 and 2 threads", a.len());
        }
    }
}
