//! The image representation (STUDY §2.6): the 48 taxels as a 4×4×3 grid, resized
//! bicubically with OpenCV's `INTER_CUBIC` convention, and back.
//!
//! Taxel k (0-based) sits at row k/4, column k%4; channels are [x, y, z], so an axis-major
//! 48-vector (x1..x16, y1..y16, z1..z16) is already the grid in CHW order. The resize is
//! OpenCV's: kernel a = -0.75, half-pixel centres `src = (dst + 0.5)·n_in/n_out − 0.5`,
//! four taps at `floor(src) − 1 ..= floor(src) + 2`, out-of-range taps replicated from the
//! edge, no clamping of values. OpenCV uses the same plain 4-tap kernel when shrinking (no
//! anti-aliasing): checked against `cv2.resize` 5.1 for 32→4 and 64→4 (see
//! `tests/image_golden.rs`). Results agree with OpenCV to float rounding (≈1e-7). Upsampling
//! widens rows first, then mixes them down the columns, as OpenCV does.

use crate::data::{TACTILE_DIM, TAXELS};
use std::cell::RefCell;
use std::sync::{OnceLock, RwLock};

/// Side of the taxel grid.
pub const GRID: usize = 4;
/// Channels of a tactile image: shear x, shear y, normal z.
pub const CHANNELS: usize = 3;
/// OpenCV's bicubic kernel parameter.
const CUBIC_A: f32 = -0.75;

/// The four taps of one output sample: source indices (edge-replicated) and weights.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Taps {
    index: [usize; 4],
    weight: [f32; 4],
}

/// The 1-D taps of an `n_in` → `n_out` resize, one per output sample.
fn taps(n_in: usize, n_out: usize) -> Vec<Taps> {
    (0..n_out)
        .map(|d| {
            let src = (d as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5;
            let base = src.floor();
            let t = (src - base) as f32;
            let base = base as i64;
            let mut index = [0; 4];
            let mut weight = [0.0; 4];
            for j in 0..4 {
                index[j] = (base + j as i64 - 1).clamp(0, n_in as i64 - 1) as usize;
                weight[j] = cubic(t - (j as f32 - 1.0));
            }
            Taps { index, weight }
        })
        .collect()
}

/// The cubic convolution kernel with a = -0.75.
fn cubic(x: f32) -> f32 {
    let x = x.abs();
    let a = CUBIC_A;
    if x <= 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    } else {
        0.0
    }
}

thread_local! {
    /// The widened grid rows of [`Bicubic::upsample`], kept per thread to avoid allocating.
    static ROWS: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Precomputed resize weights between the 4×4 taxel grid and `size`×`size` images.
#[derive(Debug, Clone, PartialEq)]
pub struct Bicubic {
    size: usize,
    up: Vec<Taps>,
    down: Vec<Taps>,
}

impl Bicubic {
    /// The weights for images of side `size`.
    ///
    /// # Panics
    /// If `size` is zero.
    pub fn new(size: usize) -> Self {
        assert!(size > 0, "image size must be positive");
        Bicubic { size, up: taps(GRID, size), down: taps(size, GRID) }
    }

    /// The shared weights for `size`, built on first use and kept for the process.
    pub fn cached(size: usize) -> &'static Bicubic {
        static CACHE: OnceLock<RwLock<Vec<&'static Bicubic>>> = OnceLock::new();
        let cache = CACHE.get_or_init(Default::default);
        if let Some(b) = cache.read().expect("bicubic cache").iter().find(|b| b.size == size) {
            return b;
        }
        let mut w = cache.write().expect("bicubic cache");
        if let Some(b) = w.iter().find(|b| b.size == size) {
            return b;
        }
        let b: &'static Bicubic = Box::leak(Box::new(Bicubic::new(size)));
        w.push(b);
        b
    }

    /// Side of the images.
    pub fn size(&self) -> usize {
        self.size
    }

    /// Upsamples 48 axis-major taxels into a CHW image of `3 × size × size` values.
    pub fn upsample(&self, taxels: &[f32], out: &mut [f32]) {
        let plane = self.size * self.size;
        assert_eq!(taxels.len(), TACTILE_DIM, "taxels: expected {TACTILE_DIM} values");
        assert_eq!(out.len(), CHANNELS * plane, "image: expected 3×{0}×{0} values", self.size);
        ROWS.with(|rows| {
            let mut rows = rows.borrow_mut();
            rows.resize(GRID * self.size, 0.0);
            for c in 0..CHANNELS {
                let grid = &taxels[c * TAXELS..(c + 1) * TAXELS];
                self.upsample_plane(grid, &mut out[c * plane..(c + 1) * plane], &mut rows);
            }
        });
    }

    /// Upsamples one 4×4 plane into `out`: the row taps widen each grid row into `rows`
    /// (`4 × size`), then each output row mixes four of them with its column taps.
    fn upsample_plane(&self, grid: &[f32], out: &mut [f32], rows: &mut [f32]) {
        let n = self.size;
        for (r, wide) in rows.chunks_exact_mut(n).enumerate() {
            let g = &grid[r * GRID..(r + 1) * GRID];
            for (o, tx) in wide.iter_mut().zip(&self.up) {
                *o = (0..4).map(|j| tx.weight[j] * g[tx.index[j]]).sum();
            }
        }
        for (line, ty) in out.chunks_exact_mut(n).zip(&self.up) {
            let row = |i: usize| &rows[ty.index[i] * n..(ty.index[i] + 1) * n];
            let (r0, r1, r2, r3) = (row(0), row(1), row(2), row(3));
            let [w0, w1, w2, w3] = ty.weight;
            for (x, o) in line.iter_mut().enumerate() {
                *o = w0 * r0[x] + w1 * r1[x] + w2 * r2[x] + w3 * r3[x];
            }
        }
    }

    /// Downsamples a CHW image of `3 × size × size` values to 48 axis-major taxels.
    pub fn downsample(&self, image: &[f32], out: &mut [f32]) {
        let plane = self.size * self.size;
        assert_eq!(image.len(), CHANNELS * plane, "image: expected 3×{0}×{0} values", self.size);
        assert_eq!(out.len(), TACTILE_DIM, "taxels: expected {TACTILE_DIM} values");
        for c in 0..CHANNELS {
            let src = &image[c * plane..(c + 1) * plane];
            let dst = &mut out[c * TAXELS..(c + 1) * TAXELS];
            for (r, tr) in self.down.iter().enumerate() {
                for (x, tc) in self.down.iter().enumerate() {
                    dst[r * GRID + x] = self.down_sample_at(src, tr, tc);
                }
            }
        }
    }

    /// One output taxel of the downsample: the row taps of each tapped row, then the
    /// column taps (OpenCV's order).
    fn down_sample_at(&self, src: &[f32], rows: &Taps, cols: &Taps) -> f32 {
        let mut acc = 0.0f32;
        for i in 0..4 {
            let row = &src[rows.index[i] * self.size..(rows.index[i] + 1) * self.size];
            let h: f32 = (0..4).map(|j| cols.weight[j] * row[cols.index[j]]).sum();
            acc += rows.weight[i] * h;
        }
        acc
    }
}

/// Upsamples one frame's 48 axis-major taxels to a CHW `3 × size × size` image in `out`
/// (STUDY §2.6), with weights cached per size.
pub fn taxels_to_image(taxels: &[f32], size: usize, out: &mut [f32]) {
    Bicubic::cached(size).upsample(taxels, out);
}

/// Downsamples a CHW `3 × size × size` image to 48 axis-major taxels in `out`, the
/// bicubic 4-tap resize OpenCV's `INTER_CUBIC` applies when shrinking.
pub fn image_to_taxels(image: &[f32], size: usize, out: &mut [f32]) {
    Bicubic::cached(size).downsample(image, out);
}

/// `t` mirrored along its last axis (an image's width, or a convolution kernel's): value j
/// of that axis moves to n − 1 − j. The study's authors' images are the harness's mirrored
/// so (their frames are `np.rot90` of the resized grid, permuted (1, 0, 4, 3, 2) by their
/// trainers: taxel column k%4 lands at 3 − k%4); mirroring twice gives `t` back.
pub fn mirror_width(t: &candle_core::Tensor) -> candle_core::Result<candle_core::Tensor> {
    let last = t.rank().checked_sub(1).ok_or_else(|| candle_core::Error::Msg("mirror_width: a scalar".into()))?;
    let n = t.dims()[last] as u32;
    let reversed = candle_core::Tensor::from_vec((0..n).rev().collect::<Vec<u32>>(), n as usize, t.device())?;
    t.index_select(&reversed, last)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one() {
        for (a, b) in [(4, 32), (4, 64), (32, 4), (64, 4), (4, 7)] {
            for t in taps(a, b) {
                assert!((t.weight.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn constant_grid_stays_constant() {
        let taxels = [0.25f32; TACTILE_DIM];
        let mut img = vec![0.0; 3 * 32 * 32];
        taxels_to_image(&taxels, 32, &mut img);
        assert!(img.iter().all(|v| (v - 0.25).abs() < 1e-6));
    }

    #[test]
    fn a_mirrored_image_is_the_image_of_the_grid_with_its_columns_reversed() {
        let taxels: Vec<f32> = (0..TACTILE_DIM).map(|i| ((i * 37) % 48) as f32 / 48.0).collect();
        // Taxel k moves to the column 3 − k%4 of its row.
        let reversed: Vec<f32> = (0..TACTILE_DIM).map(|i| taxels[i - i % GRID + (GRID - 1 - i % GRID)]).collect();
        for size in [32, 64] {
            let (mut ours, mut theirs) = (vec![0.0; 3 * size * size], vec![0.0; 3 * size * size]);
            taxels_to_image(&taxels, size, &mut ours);
            taxels_to_image(&reversed, size, &mut theirs);
            let image = candle_core::Tensor::from_vec(ours, (3, size, size), &candle_core::Device::Cpu).unwrap();
            let mirrored: Vec<f32> = mirror_width(&image).unwrap().flatten_all().unwrap().to_vec1().unwrap();
            let worst = mirrored.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(worst < 1e-6, "size {size}: {worst}");
            let back = mirror_width(&mirror_width(&image).unwrap()).unwrap();
            assert_eq!(back.to_vec3::<f32>().unwrap(), image.to_vec3::<f32>().unwrap());
        }
    }
}
