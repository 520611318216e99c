//! A fixed synthetic slip problem for forest tests and benchmarks: no dataset needed.

use ndarray::{Array1, Array2};

use crate::spec::SlipFeatures;

/// xorshift64* uniform numbers in [0, 1): deterministic on every platform.
struct Uniform(u64);

impl Uniform {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// `n` samples of `frame_and_delta` features (96 values): 10 % of samples slip; taxels are
/// uniform in [0, 1], deltas uniform in [-0.05, 0.05], except that slipping samples get a
/// shear burst on 8 random x-taxel deltas and a lower normal (z) force. 5 % of labels are
/// then flipped, so about 14 % of labels are slip and 0.95 is the best possible accuracy.
pub fn synthetic_problem(n: usize, seed: u64) -> (Array2<f64>, Array1<bool>) {
    let mut u = Uniform(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let d = SlipFeatures::FrameAndDelta.dim();
    let mut x = Array2::zeros((n, d));
    let mut y = Array1::from_elem(n, false);
    for i in 0..n {
        let slip = u.next() < 0.1;
        for j in 0..48 {
            let base = u.next();
            x[[i, j]] = if slip && j >= 32 { 0.6 * base } else { base };
            x[[i, 48 + j]] = 0.1 * u.next() - 0.05;
        }
        if slip {
            for _ in 0..8 {
                let j = (u.next() * 16.0) as usize;
                x[[i, 48 + j]] += 0.05 + 0.1 * u.next();
            }
        }
        y[i] = slip != (u.next() < 0.05);
    }
    (x, y)
}
