//! Golden values of the bicubic resize against OpenCV's `cv2.resize(..., INTER_CUBIC)`
//! (opencv-python-headless 5.1.0, numpy 2.4), computed once with this script:
//!
//! ```python
//! import numpy as np, cv2
//! # grid[c, r, col] = ((c*16 + r*4 + col) * 7 % 11) / 10
//! grid = np.array([[[((c*16 + r*4 + k) * 7 % 11) / 10 for k in range(4)] for r in range(4)]
//!                  for c in range(3)], dtype=np.float32)
//! hwc = grid.transpose(1, 2, 0)
//! def f(a): return ", ".join(f"{v:.7}" for v in np.asarray(a).ravel())
//! for s in (32, 64):
//!     up = cv2.resize(hwc, (s, s), interpolation=cv2.INTER_CUBIC).transpose(2, 0, 1)  # CHW
//!     idx = list(range(0, 3*s*s, (3*s*s)//24 + 1))
//!     print(f"UP{s}_IDX", idx)
//!     print(f"UP{s}_VAL", f(up.ravel()[idx]))
//!     print(f"UP{s}_SUM", float(up.astype(np.float64).sum()),
//!           "SQ", float((up.astype(np.float64)**2).sum()))
//!     back = cv2.resize(up.transpose(1, 2, 0), (4, 4),
//!                       interpolation=cv2.INTER_CUBIC).transpose(2, 0, 1)
//!     print(f"BACK{s}", f(back))
//!     # independent image: img[c, y, x] = 0.5 + 0.5*sin(0.3*x + 0.7*y + c)
//!     y, x = np.mgrid[0:s, 0:s]
//!     img = np.stack([0.5 + 0.5*np.sin(0.3*x + 0.7*y + c) for c in range(3)]).astype(np.float32)
//!     down = cv2.resize(img.transpose(1, 2, 0), (4, 4),
//!                       interpolation=cv2.INTER_CUBIC).transpose(2, 0, 1)
//!     print(f"DOWN{s}", f(down))
//! ```

use tactile_bench::data::image::{image_to_taxels, taxels_to_image, Bicubic};

const TOL: f32 = 2e-6;

/// The fixed 4×4×3 grid as 48 axis-major taxels (channel-major = CHW).
fn grid() -> Vec<f32> {
    (0..48).map(|i| ((i * 7 % 11) as f32) / 10.0).collect()
}

/// `0.5 + 0.5·sin(0.3x + 0.7y + c)`, CHW.
fn sine_image(s: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(3 * s * s);
    for c in 0..3 {
        for y in 0..s {
            for x in 0..s {
                v.push((0.5 + 0.5 * (0.3 * x as f64 + 0.7 * y as f64 + c as f64).sin()) as f32);
            }
        }
    }
    v
}

fn assert_close(got: &[f32], want: &[f32], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!((g - w).abs() <= TOL * w.abs().max(1.0), "{what}[{i}]: {g} vs {w}");
    }
}

struct Golden {
    size: usize,
    step: usize,
    up: [f32; 24],
    sum: f64,
    sq: f64,
    back: [f32; 48],
    down: [f32; 48],
}

const G32: Golden = Golden {
    size: 32,
    step: 129,
    up: [
        -0.1468237,
        -0.03997345,
        0.3978691,
        0.6142006,
        0.313481,
        0.2306394,
        0.4420207,
        0.4731329,
        0.6434865,
        0.7300323,
        0.5965251,
        0.4463223,
        0.7440529,
        1.006887,
        0.6573464,
        0.2010594,
        0.4230434,
        0.5035019,
        0.3191272,
        0.2004057,
        0.5664117,
        0.8000449,
        0.621716,
        0.5535124,
    ],
    sum: 1536.0000111218542,
    sq: 982.3474685566973,
    back: [
        -0.002432002,
        0.7030681,
        0.2968095,
        1.001893,
        0.6029078,
        0.1961136,
        0.9039215,
        0.4993155,
        0.09672373,
        0.8035838,
        0.397734,
        -0.002066934,
        0.7020634,
        0.2970458,
        1.003074,
        0.6002448,
        0.1975688,
        0.9026477,
        0.5007678,
        0.09835275,
        0.8024908,
        0.3983041,
        -0.00357579,
        0.7032747,
        0.2967252,
        1.003576,
        0.6016959,
        0.1975091,
        0.9016472,
        0.4992321,
        0.0973522,
        0.8024311,
        0.3997551,
        -0.003074396,
        0.7029542,
        0.2979365,
        1.002067,
        0.602266,
        0.1964162,
        0.9032762,
        0.5006845,
        0.0960785,
        0.8038864,
        0.3970923,
        -0.00189308,
        0.7031905,
        0.2969318,
        1.002432,
    ],
    down: [
        0.3197569,
        0.3078908,
        0.9635633,
        0.008451863,
        0.6639625,
        0.05016608,
        0.999447,
        0.2132558,
        0.9345704,
        -0.005642499,
        0.8111448,
        0.5467701,
        1.010114,
        0.1655158,
        0.4831796,
        0.8592908,
        -0.002284674,
        0.7972199,
        0.5639485,
        0.1084697,
        0.1788197,
        0.4659218,
        0.8714384,
        -0.01371448,
        0.5040917,
        0.1499203,
        1.012201,
        0.09469146,
        0.827527,
        -0.008941554,
        0.9230535,
        0.3850276,
        0.137472,
        1.013286,
        0.1055397,
        0.5684587,
        -0.01103134,
        0.9130089,
        0.401931,
        0.231622,
        0.06985111,
        0.6273447,
        0.7423424,
        0.01525166,
        0.3438137,
        0.2845196,
        0.973974,
        0.01646947,
    ],
};

const G64: Golden = Golden {
    size: 64,
    step: 513,
    up: [
        -0.1398155,
        -0.05740456,
        0.3704501,
        0.6439387,
        0.3052489,
        0.04529397,
        0.36532,
        0.7225277,
        0.1602962,
        0.2686896,
        0.5771688,
        0.734637,
        0.5946976,
        0.5542723,
        0.6887174,
        0.7510253,
        0.04612812,
        0.1005727,
        0.5009006,
        0.747797,
        0.4043877,
        0.09518072,
        0.3508893,
        0.705035,
    ],
    sum: 6144.000033424236,
    sq: 3929.0620394446414,
    back: [
        -0.0007433258,
        0.7009417,
        0.2990246,
        1.000557,
        0.6008942,
        0.198828,
        0.9011856,
        0.4997956,
        0.09900478,
        0.801061,
        0.3992959,
        -0.0005879883,
        0.7006422,
        0.2991,
        1.000933,
        0.6000674,
        0.1992568,
        0.9007885,
        0.5002241,
        0.09951039,
        0.8007415,
        0.3995044,
        -0.001060174,
        0.700995,
        0.2990049,
        1.00106,
        0.6004957,
        0.1992586,
        0.9004896,
        0.4997759,
        0.09921137,
        0.8007433,
        0.3999328,
        -0.0009334907,
        0.7009001,
        0.2993577,
        1.000588,
        0.6007042,
        0.1989391,
        0.9009951,
        0.5002044,
        0.09881437,
        0.801172,
        0.3991058,
        -0.0005569544,
        0.7009754,
        0.2990583,
        1.000743,
    ],
    down: [
        0.9819729,
        0.3647435,
        -0.005642499,
        0.5467701,
        0.4234398,
        -0.01284487,
        0.4868134,
        1.010537,
        -0.01305709,
        0.4270365,
        1.000289,
        0.660513,
        0.3682541,
        0.9832209,
        0.7163086,
        0.05463259,
        0.9102869,
        0.8440453,
        0.1499203,
        0.09469146,
        0.8861812,
        0.1961426,
        0.0606443,
        0.7269711,
        0.2465064,
        0.03258561,
        0.671697,
        0.997461,
        0.01089788,
        0.6140827,
        1.009066,
        0.4750029,
        0.4613851,
        1.007033,
        0.6273447,
        0.01525166,
        0.9938694,
        0.684495,
        0.03841679,
        0.2347288,
        0.7391307,
        0.06787339,
        0.185248,
        0.8770458,
        0.1032199,
        0.1400573,
        0.8337909,
        0.9183554,
    ],
};

fn check(g: &Golden) {
    let s = g.size;
    let mut img = vec![0.0; 3 * s * s];
    taxels_to_image(&grid(), s, &mut img);
    let sampled: Vec<f32> = (0..24).map(|i| img[i * g.step]).collect();
    assert_close(&sampled, &g.up, &format!("up{s}"));
    let sum: f64 = img.iter().map(|&v| v as f64).sum();
    let sq: f64 = img.iter().map(|&v| (v as f64).powi(2)).sum();
    assert!((sum - g.sum).abs() < 1e-3, "up{s} sum {sum} vs {}", g.sum);
    assert!((sq - g.sq).abs() < 1e-3, "up{s} sum of squares {sq} vs {}", g.sq);

    let mut back = [0.0; 48];
    image_to_taxels(&img, s, &mut back);
    assert_close(&back, &g.back, &format!("round trip {s}"));

    let mut down = [0.0; 48];
    image_to_taxels(&sine_image(s), s, &mut down);
    assert_close(&down, &g.down, &format!("down{s}"));
}

#[test]
fn upsample_32_matches_opencv() {
    check(&G32);
}

#[test]
fn upsample_64_matches_opencv() {
    check(&G64);
}

#[test]
fn identity_size_is_identity() {
    let mut img = vec![0.0; 48];
    taxels_to_image(&grid(), 4, &mut img);
    assert_close(&img, &grid(), "4→4");
}

#[test]
fn cached_weights_equal_fresh_ones() {
    assert_eq!(Bicubic::cached(32), &Bicubic::new(32));
    assert!(std::ptr::eq(Bicubic::cached(32), Bicubic::cached(32)));
}

/// Frames per second of the upsample alone (one thread). Run with
/// `cargo test --release --test image_golden -- --ignored --nocapture`.
#[test]
#[ignore]
fn upsample_speed() {
    for s in [32, 64] {
        let mut img = vec![0.0; 3 * s * s];
        let g = grid();
        let n = 200_000;
        let t = std::time::Instant::now();
        for i in 0..n {
            taxels_to_image(&g, s, &mut img);
            std::hint::black_box(&img[i % 10]);
        }
        println!("{s}: {:.0} frames/s", n as f64 / t.elapsed().as_secs_f64());
    }
}
