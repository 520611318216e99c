//! Golden values of MAE, PSNR and SSIM in both conventions, computed once in Python
//! (numpy 2.4, scipy 1.17, scikit-image 0.26) with this script. Standard SSIM is
//! scikit-image's; study SSIM is an independent numpy/scipy transcription of pytorch-ssim
//! (32-tap Gaussian window, σ = 1.5, zero padding 16).
//!
//! ```python
//! import numpy as np
//! from scipy.signal import correlate2d
//! from skimage.metrics import structural_similarity
//!
//! def smooth(s, fx, fy, ph):  # 0.5 + 0.4*sin(fx*x + fy*y + ph + 1.3*c), CHW
//!     y, x = np.mgrid[0:s, 0:s].astype(np.float64)
//!     return np.stack([0.5 + 0.4*np.sin(fx*x + fy*y + ph + 1.3*c) for c in range(3)])
//!
//! def noise(s):  # ((x*73856093) ^ (y*19349663) ^ (c*83492791)) % 1000 / 1000, CHW
//!     c, y, x = np.mgrid[0:3, 0:s, 0:s].astype(np.int64)
//!     return (((x*73856093) ^ (y*19349663) ^ (c*83492791)) % 1000) / 1000.0
//!
//! def f32(a): return a.astype(np.float32).astype(np.float64)
//!
//! def pairs():
//!     a32 = smooth(32, 0.21, 0.37, 0.0)
//!     yield "smooth_vs_shifted_32", f32(a32), f32(smooth(32, 0.19, 0.41, 0.3))
//!     yield "smooth_vs_noisy_32", f32(a32), f32(a32 + 0.1*noise(32) - 0.05)
//!     yield "smooth_vs_flat_32", f32(a32), f32(np.full_like(a32, 0.5))
//!     yield "noise_vs_smooth_64", f32(noise(64)), f32(smooth(64, 0.11, 0.07, 0.5))
//!
//! def study_ssim(a, b, w=32, sigma=1.5):  # pytorch-ssim, zero padding w//2
//!     g = np.exp(-(np.arange(w) - w//2)**2 / (2*sigma**2)); g /= g.sum()
//!     win = np.outer(g, g)
//!     vals = []
//!     for c in range(3):
//!         f = lambda img: correlate2d(np.pad(img, w//2), win, mode="valid")
//!         x, y = a[c], b[c]
//!         mu1, mu2 = f(x), f(y)
//!         s1, s2, s12 = f(x*x) - mu1**2, f(y*y) - mu2**2, f(x*y) - mu1*mu2
//!         C1, C2 = 0.01**2, 0.03**2
//!         m = ((2*mu1*mu2 + C1)*(2*s12 + C2)) / ((mu1**2 + mu2**2 + C1)*(s1 + s2 + C2))
//!         vals.append(m.mean())
//!     return np.mean(vals)
//!
//! for name, a, b in pairs():
//!     rmse = np.sqrt(np.mean((a - b)**2))
//!     std = structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
//!                                 use_sample_covariance=False, data_range=1.0, channel_axis=0)
//!     print(f'("{name}", {float(np.mean(np.abs(a-b)))!r}, {float(20*np.log10(1/rmse))!r}, '
//!           f'{float(20*np.log10(255/rmse))!r}, {float(std)!r}, {float(study_ssim(a, b))!r}),')
//! ```
//!
//! Output: (name, MAE, PSNR standard, PSNR study, SSIM standard, SSIM study), one line per pair.

use std::time::Instant;
use tactile_bench::eval::metrics::{mae, mse, psnr, PsnrConvention, RMSE_FLOOR};
use tactile_bench::eval::ssim::{Scratch, Ssim, SsimConvention};

/// `0.5 + 0.4·sin(fx·x + fy·y + ph + 1.3·c)`, CHW, as f64.
fn smooth(s: usize, fx: f64, fy: f64, ph: f64) -> Vec<f64> {
    image(s, |c, y, x| 0.5 + 0.4 * (fx * x as f64 + fy * y as f64 + ph + 1.3 * c as f64).sin())
}

/// `((x·73856093) ^ (y·19349663) ^ (c·83492791)) % 1000 / 1000`, CHW, as f64.
fn noise(s: usize) -> Vec<f64> {
    image(s, |c, y, x| {
        let h = ((x as i64 * 73856093) ^ (y as i64 * 19349663) ^ (c as i64 * 83492791)) % 1000;
        h as f64 / 1000.0
    })
}

fn image(s: usize, f: impl Fn(usize, usize, usize) -> f64) -> Vec<f64> {
    let mut v = Vec::with_capacity(3 * s * s);
    for c in 0..3 {
        for y in 0..s {
            for x in 0..s {
                v.push(f(c, y, x));
            }
        }
    }
    v
}

fn f32s(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// The script's pairs, in its order: (name, size, a, b).
fn pairs() -> Vec<(&'static str, usize, Vec<f32>, Vec<f32>)> {
    let a32 = smooth(32, 0.21, 0.37, 0.0);
    let noisy: Vec<f64> = a32.iter().zip(noise(32)).map(|(a, n)| a + 0.1 * n - 0.05).collect();
    vec![
        ("smooth_vs_shifted_32", 32, f32s(&a32), f32s(&smooth(32, 0.19, 0.41, 0.3))),
        ("smooth_vs_noisy_32", 32, f32s(&a32), f32s(&noisy)),
        ("smooth_vs_flat_32", 32, f32s(&a32), vec![0.5; 3 * 32 * 32]),
        ("noise_vs_smooth_64", 64, f32s(&noise(64)), f32s(&smooth(64, 0.11, 0.07, 0.5))),
    ]
}

/// (name, MAE, PSNR standard, PSNR study, SSIM standard, SSIM study), pasted from the script.
const GOLDEN: [(&str, f64, f64, f64, f64, f64); 4] = [
    (
        "smooth_vs_shifted_32",
        0.15413252511643805,
        14.008970212307965,
        62.139773820987074,
        0.6840736109218524,
        0.7118522474381365,
    ),
    (
        "smooth_vs_noisy_32",
        0.025023827828893747,
        30.798203240653997,
        78.9290068493331,
        0.9813615862455306,
        0.9846990784418815,
    ),
    (
        "smooth_vs_flat_32",
        0.2545976071899834,
        10.968502253461164,
        59.09930586214027,
        0.035790348953367294,
        0.2589571998255773,
    ),
    (
        "noise_vs_smooth_64",
        0.33232870353363825,
        7.82163173904329,
        55.9524353477224,
        0.0089678227667528,
        0.08367040944598038,
    ),
];

fn close(got: f64, want: f64, tol: f64, what: &str) {
    assert!((got - want).abs() <= tol, "{what}: {got} vs {want}");
}

#[test]
fn mae_and_psnr_match_numpy() {
    for ((name, _, a, b), g) in pairs().iter().zip(GOLDEN) {
        assert_eq!(*name, g.0);
        close(mae(a, b), g.1, 1e-12, &format!("{name} MAE"));
        close(psnr(a, b, PsnrConvention::Standard), g.2, 1e-9, &format!("{name} PSNR"));
        close(psnr(a, b, PsnrConvention::Study), g.3, 1e-9, &format!("{name} study PSNR"));
    }
}

#[test]
fn standard_ssim_matches_scikit_image() {
    for ((name, size, a, b), g) in pairs().iter().zip(GOLDEN) {
        let ssim = Ssim::new(SsimConvention::Standard, *size);
        close(ssim.frame(a, b), g.4, 1e-10, &format!("{name} standard SSIM"));
    }
}

#[test]
fn study_ssim_matches_pytorch_ssim_transcription() {
    for ((name, size, a, b), g) in pairs().iter().zip(GOLDEN) {
        let ssim = Ssim::new(SsimConvention::Study, *size);
        close(ssim.frame(a, b), g.5, 1e-10, &format!("{name} study SSIM"));
    }
}

#[test]
fn ssim_of_identical_images_is_one() {
    for (_, size, a, b) in pairs() {
        for conv in [SsimConvention::Study, SsimConvention::Standard] {
            let ssim = Ssim::new(conv, size);
            close(ssim.frame(&a, &a), 1.0, 1e-12, "SSIM(a, a)");
            close(ssim.frame(&b, &b), 1.0, 1e-12, "SSIM(b, b)");
        }
    }
}

#[test]
fn ssim_is_symmetric_and_scratch_reuse_is_exact() {
    let mut scratch = Scratch::default();
    for (_, size, a, b) in pairs() {
        for conv in [SsimConvention::Study, SsimConvention::Standard] {
            let ssim = Ssim::new(conv, size);
            let ab = ssim.frame(&a, &b);
            close(ssim.frame(&b, &a), ab, 1e-12, "symmetry");
            assert_eq!(ssim.frame_with(&mut scratch, &a, &b), ab);
        }
    }
}

#[test]
fn mae_mse_basics() {
    let a = [0.0f32, 0.5, 1.0, 0.25];
    let b = [0.5f32, 0.5, 0.0, 0.75];
    assert_eq!(mae(&a, &a), 0.0);
    assert_eq!(mae(&a, &b), 0.5);
    assert_eq!(mse(&a, &b), (0.25 + 1.0 + 0.25) / 4.0);
    assert_eq!(mae(&a, &b), mae(&b, &a));
}

#[test]
fn psnr_conventions_and_floor() {
    let a = [0.2f32; 48];
    let b = [0.3f32; 48];
    let gap = psnr(&a, &b, PsnrConvention::Study) - psnr(&a, &b, PsnrConvention::Standard);
    close(gap, 20.0 * 255f64.log10(), 1e-9, "study − standard");
    close(gap, 48.1308036, 1e-6, "48.13 dB");
    let same = psnr(&a, &a, PsnrConvention::Standard);
    close(same, -20.0 * RMSE_FLOOR.log10(), 1e-9, "identical frames");
    close(same, 160.0, 1e-9, "identical frames");
}

/// Frames per second of both SSIM conventions at 32 and 64 (one thread). Run with
/// `cargo test --release --test metrics_golden -- --ignored --nocapture`.
#[test]
#[ignore]
fn ssim_speed() {
    for size in [32, 64] {
        let a = f32s(&smooth(size, 0.21, 0.37, 0.0));
        let b = f32s(&noise(size));
        for conv in [SsimConvention::Study, SsimConvention::Standard] {
            let ssim = Ssim::new(conv, size);
            let frames = if size == 32 { 20_000 } else { 5_000 };
            let best = (0..3)
                .map(|_| {
                    let start = Instant::now();
                    let total: f64 = (0..frames).map(|_| ssim.frame(&a, &b)).sum();
                    assert!(total.is_finite());
                    start.elapsed().as_secs_f64()
                })
                .fold(f64::INFINITY, f64::min);
            println!("{conv:?} {size}: {:.0} frames/s (best of 3)", frames as f64 / best);
        }
    }
}
