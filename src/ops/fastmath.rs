//! Branch-free f32 maths that vectorises in loops over slices, shared by the fused LSTM and
//! convolution kernels: eˣ, the logistic function, tanh and sums.
//!
//! tanh has two forms here, each the one its kernels were measured and recorded with: the
//! ConvLSTM gates use 2·σ(2x) − 1 ([`tanh`]), the LSTM gates 1 − 2 / (1 + e^(2x))
//! ([`tanh_in_place`]). Both are within about 1e-7 of tanh; unifying them would change the
//! recorded numbers in their last bits.

/// eˣ in f32, branch-free so that loops over it vectorise: Cephes' `expf` (range reduction by
/// ln 2, degree-5 polynomial; ≈1 ulp), inputs clamped to [−87, 88].
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    // 1.5·2²³: adding it rounds to an integer n, held in the low mantissa bits of the sum, so
    // that 2ⁿ is built with integer operations only (a float → int cast does not vectorise).
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let pow2n = f32::from_bits(shifted.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23);
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    (p * r * r + r + 1.0) * pow2n
}

/// The logistic function 1 / (1 + e⁻ˣ).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh x = 2·σ(2x) − 1 (absolute error ≈ 1e-7).
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    2.0 / (1.0 + exp(-2.0 * x)) - 1.0
}

/// Σ v in 16 interleaved partial sums (lane i adds v[i], v[i + 16], …), then the lanes and
/// the tail in order: it vectorises, where a sum in order is one long chain of additions,
/// and it gives the same bits on every machine and thread count.
#[inline(always)]
pub fn sum(v: &[f32]) -> f32 {
    const LANES: usize = 16;
    let mut lanes = [0f32; LANES];
    let mut chunks = v.chunks_exact(LANES);
    for chunk in &mut chunks {
        lanes.iter_mut().zip(chunk).for_each(|(s, &x)| *s += x);
    }
    chunks.remainder().iter().fold(lanes.iter().sum(), |s, &x| s + x)
}

/// σ(x) = 1 / (1 + e^(−x)) for every element of `v`, in place.
#[inline(always)]
pub fn sigmoid_in_place(v: &mut [f32]) {
    for x in v {
        *x = 1.0 / (1.0 + exp(-*x));
    }
}

/// tanh(x) = 1 − 2 / (1 + e^(2x)) for every element of `v`, in place (absolute error about
/// 1e-7 near 0, exact ±1 in the tails).
#[inline(always)]
pub fn tanh_in_place(v: &mut [f32]) {
    for x in v {
        *x = 1.0 - 2.0 / (1.0 + exp(2.0 * *x));
    }
}

/// Defines `$name` as `$kernel` compiled for the widest vector unit the CPU offers (AVX-512,
/// else AVX2, else the build's baseline), chosen at run time. `$kernel` must be
/// `#[inline(always)]` so that it is compiled anew inside each variant.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) => $kernel:ident) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                #[allow(clippy::too_many_arguments)]
                fn wide($($arg: $ty),*) {
                    $kernel($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn narrow($($arg: $ty),*) {
                    $kernel($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has AVX-512F.
                    return unsafe { wide($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has AVX2 and FMA.
                    return unsafe { narrow($($arg),*) };
                }
            }
            $kernel($($arg),*)
        }
    };
}
pub(crate) use multiversion;

#[cfg(test)]
mod tests {
    use super::exp as exp_fast;
    use super::{exp, sigmoid, sum, tanh};

    /// The lanes' sum is the sum (exact on integers), the tail included, in the lanes' order.
    #[test]
    fn sums_add_every_value_in_sixteen_lanes() {
        for n in [0usize, 1, 15, 16, 17, 1000] {
            let v: Vec<f32> = (0..n).map(|i| i as f32).collect();
            assert_eq!(sum(&v), (n * n.saturating_sub(1) / 2) as f32, "{n} values");
        }
        // 1e8 + 1 + … : in order every 1 is lost; in lanes, lane 1 adds the seventeen ones.
        let mut v = vec![0f32; 17 * 16];
        v[0] = 1e8;
        v.iter_mut().skip(1).step_by(16).for_each(|x| *x = 1.0);
        assert_eq!(sum(&v), 1e8 + 16.0, "lane 1's ones are added before the large value");
    }

    #[test]
    fn exp_fast_is_within_two_ulp() {
        let mut x = -87.0f32;
        while x < 88.0 {
            let (got, want) = (exp_fast(x), x.exp());
            let ulp = (want.to_bits() as i64 - got.to_bits() as i64).abs();
            assert!(ulp <= 2, "exp({x}) = {got}, want {want} ({ulp} ulp)");
            x += 0.0137;
        }
        assert!(exp_fast(f32::NAN).is_nan());
        assert!(exp_fast(-1e4) > 0.0 && exp_fast(1e4).is_finite());
    }

    #[test]
    fn vector_math_matches_std() {
        let mut worst = (0f32, 0f32, 0f32);
        for i in -20_000..=20_000 {
            let x = i as f32 * 4.35e-3; // [−87, 87]: inside the clamp
            let e = (exp(x) - x.exp()).abs() / x.exp();
            let s = (sigmoid(x) - 1.0 / (1.0 + (-x).exp())).abs();
            let t = (tanh(x) - x.tanh()).abs();
            worst = (worst.0.max(e), worst.1.max(s), worst.2.max(t));
        }
        assert!(worst.0 < 3e-7, "exp relative error {}", worst.0);
        assert!(worst.1 < 2e-7 && worst.2 < 3e-7, "sigmoid {} tanh {}", worst.1, worst.2);
        assert_eq!(exp(-1000.0), exp(-87.0));
        assert!(exp(1000.0).is_finite());
        assert!(sigmoid(-1000.0) >= 0.0 && sigmoid(1000.0) == 1.0 && tanh(-1000.0) == -1.0);
    }
}
