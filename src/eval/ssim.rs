//! SSIM (STUDY §6) in the study's convention and the standard one, on CHW images.
//!
//! Both conventions correlate the image, its square and the product of the two images with a
//! normalised Gaussian window (σ = 1.5), which is separable: one pass along rows, one along
//! columns, computed in f64. The SSIM map
//! `((2μxμy + C1)(2σxy + C2)) / ((μx² + μy² + C1)(σx² + σy² + C2))` with C1 = 0.01²,
//! C2 = 0.03² (data range 1) is averaged over the map, then over the three channels.
//!
//! - [`SsimConvention::Study`] (the study's pytorch-ssim code): a window of
//!   [`STUDY_WINDOW`] = 32 taps `exp(−(x − 16)²/(2σ²))`, x = 0..32, zero padding of 16 on
//!   each side, so an S×S image gives an (S+1)×(S+1) map (33×33 on 32×32). The window stays
//!   32 wide for every image size, as in the study's code.
//! - [`SsimConvention::Standard`] (Wang et al. 2004, equal to scikit-image's
//!   `structural_similarity(gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
//!   data_range=1.0, channel_axis=0)`): an [`STANDARD_WINDOW`] = 11-tap window, valid region
//!   only, an (S−10)×(S−10) map.
//!
//! Speed (one thread, release, a 2-core machine shared with other builds, best of 3 in
//! `cargo test --release --test metrics_golden -- --ignored --nocapture`): study ≈ 3,000
//! frames/s at 32×32 and ≈ 500 at 64×64; standard ≈ 17,500 at 32×32 and ≈ 2,000 at 64×64.
//! [`Ssim`] is `Sync` and [`Ssim::frame`] keeps its scratch per thread, so callers may score
//! frames in parallel.

use std::cell::RefCell;

/// Width of the study's Gaussian window.
pub const STUDY_WINDOW: usize = 32;
/// Width of the standard Gaussian window.
pub const STANDARD_WINDOW: usize = 11;
/// Standard deviation of both Gaussian windows, in pixels.
pub const SIGMA: f64 = 1.5;
/// Luminance constant (0.01 · data range)².
pub const C1: f64 = 0.01 * 0.01;
/// Contrast constant (0.03 · data range)².
pub const C2: f64 = 0.03 * 0.03;
/// Channels of a tactile image.
const CHANNELS: usize = 3;
/// Correlated maps: x, y, x², y², xy.
const MAPS: usize = 5;

/// Which SSIM definition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SsimConvention {
    /// The study's: 32-tap window, zero padding 16, (S+1)² map.
    Study,
    /// Wang et al. 2004 / scikit-image: 11-tap window, valid region.
    Standard,
}

/// Outputs computed together in the inner loops (kept in registers).
const BLOCK: usize = 4;

/// An SSIM evaluator for 3×`size`×`size` CHW images, with its window precomputed.
#[derive(Debug, Clone, PartialEq)]
pub struct Ssim {
    conv: SsimConvention,
    size: usize,
    window: Vec<f64>,
    pad: usize,
    map: usize,
    /// `map` rounded up to a multiple of [`BLOCK`]: the row length of the buffers.
    stride: usize,
}

/// Reusable buffers for [`Ssim::frame_with`]; grows to the largest image seen.
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    /// One zero-padded input row of each map: `MAPS × line_len`.
    line: Vec<f64>,
    /// The row-pass result of each map: `MAPS × size × stride`.
    rows: Vec<f64>,
    /// One output row of each map: `MAPS × stride`.
    out: Vec<f64>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// A normalised Gaussian of `width` taps centred at `width / 2` (integer division).
fn gaussian(width: usize, sigma: f64) -> Vec<f64> {
    let centre = (width / 2) as f64;
    let g: Vec<f64> = (0..width).map(|x| (-(x as f64 - centre).powi(2) / (2.0 * sigma * sigma)).exp()).collect();
    let sum: f64 = g.iter().sum();
    g.into_iter().map(|v| v / sum).collect()
}

/// `dst[o] = Σ_k w[k] · src[o + k]`, [`BLOCK`] outputs at a time.
/// Needs `dst.len() % BLOCK == 0` and `src.len() ≥ dst.len() + w.len() − 1`.
fn correlate(w: &[f64], src: &[f64], dst: &mut [f64]) {
    for (b, chunk) in dst.chunks_exact_mut(BLOCK).enumerate() {
        let mut acc = [0.0f64; BLOCK];
        for (k, &wk) in w.iter().enumerate() {
            let s = &src[b * BLOCK + k..b * BLOCK + k + BLOCK];
            for j in 0..BLOCK {
                acc[j] += wk * s[j];
            }
        }
        chunk.copy_from_slice(&acc);
    }
}

impl Ssim {
    /// The evaluator of `conv` for images of side `size`.
    ///
    /// # Panics
    /// If `size` is zero, or smaller than the 11-pixel window in the standard convention.
    pub fn new(conv: SsimConvention, size: usize) -> Self {
        assert!(size > 0, "SSIM of an empty image");
        let (width, pad) = match conv {
            SsimConvention::Study => (STUDY_WINDOW, STUDY_WINDOW / 2),
            SsimConvention::Standard => {
                assert!(size >= STANDARD_WINDOW, "standard SSIM needs images of at least 11×11");
                (STANDARD_WINDOW, 0)
            }
        };
        let map = size + 2 * pad + 1 - width;
        let stride = map.div_ceil(BLOCK) * BLOCK;
        Ssim { conv, size, window: gaussian(width, SIGMA), pad, map, stride }
    }

    /// The convention.
    pub fn convention(&self) -> SsimConvention {
        self.conv
    }

    /// Side of the images.
    pub fn size(&self) -> usize {
        self.size
    }

    /// Side of the SSIM map.
    pub fn map_size(&self) -> usize {
        self.map
    }

    /// SSIM of one CHW image pair, the mean over the map and the three channels. Uses a
    /// per-thread scratch, so it allocates only on a thread's first call.
    ///
    /// # Panics
    /// If either slice is not `3 × size × size` long.
    pub fn frame(&self, pred: &[f32], gt: &[f32]) -> f64 {
        SCRATCH.with(|s| self.frame_with(&mut s.borrow_mut(), pred, gt))
    }

    /// [`Ssim::frame`] with caller-owned buffers.
    ///
    /// # Panics
    /// If either slice is not `3 × size × size` long.
    pub fn frame_with(&self, scratch: &mut Scratch, pred: &[f32], gt: &[f32]) -> f64 {
        let plane = self.size * self.size;
        assert_eq!(pred.len(), CHANNELS * plane, "prediction: expected 3×{0}×{0}", self.size);
        assert_eq!(gt.len(), CHANNELS * plane, "ground truth: expected 3×{0}×{0}", self.size);
        self.reserve(scratch);
        let total: f64 = (0..CHANNELS)
            .map(|c| {
                let range = c * plane..(c + 1) * plane;
                self.channel(scratch, &pred[range.clone()], &gt[range])
            })
            .sum();
        total / CHANNELS as f64
    }

    /// Length of a zero-padded input row: room for every tap of every (padded) output.
    fn line_len(&self) -> usize {
        self.stride + self.window.len() - 1
    }

    /// Sizes the scratch buffers for this evaluator and zeroes the row padding.
    fn reserve(&self, s: &mut Scratch) {
        s.line.clear();
        s.line.resize(MAPS * self.line_len(), 0.0);
        s.rows.resize(MAPS * self.size * self.stride, 0.0);
        s.out.resize(MAPS * self.stride, 0.0);
    }

    /// Mean SSIM map of one channel.
    fn channel(&self, s: &mut Scratch, a: &[f32], b: &[f32]) -> f64 {
        let (n, st, len) = (self.size, self.stride, self.line_len());
        for y in 0..n {
            self.products(&mut s.line, &a[y * n..(y + 1) * n], &b[y * n..(y + 1) * n]);
            for q in 0..MAPS {
                let dst = &mut s.rows[(q * n + y) * st..(q * n + y + 1) * st];
                correlate(&self.window, &s.line[q * len..(q + 1) * len], dst);
            }
        }
        let mut sum = 0.0;
        for y in 0..self.map {
            self.correlate_column(&s.rows, y, &mut s.out);
            sum += ssim_row(&s.out, st, self.map);
        }
        sum / (self.map * self.map) as f64
    }

    /// Writes the five map inputs of one image row (x, y, x², y², xy) into the padded lines,
    /// at offset `pad`; the padding stays zero.
    fn products(&self, line: &mut [f64], a: &[f32], b: &[f32]) {
        let (n, len, pad) = (self.size, self.line_len(), self.pad);
        let (xa, rest) = line.split_at_mut(len);
        let (xb, rest) = rest.split_at_mut(len);
        let (aa, rest) = rest.split_at_mut(len);
        let (bb, ab) = rest.split_at_mut(len);
        for i in 0..n {
            let (p, g) = (a[i] as f64, b[i] as f64);
            xa[pad + i] = p;
            xb[pad + i] = g;
            aa[pad + i] = p * p;
            bb[pad + i] = g * g;
            ab[pad + i] = p * g;
        }
    }

    /// Output row `y` of the column pass, for all five maps, into `out` (`MAPS × stride`),
    /// [`BLOCK`] columns at a time: taps outside the image hit zero padding and are skipped.
    fn correlate_column(&self, rows: &[f64], y: usize, out: &mut [f64]) {
        let (n, st) = (self.size, self.stride);
        let k_lo = self.pad.saturating_sub(y);
        let k_hi = (n + self.pad).saturating_sub(y).min(self.window.len());
        for q in 0..MAPS {
            let map = &rows[q * n * st..(q + 1) * n * st];
            for (b, chunk) in out[q * st..(q + 1) * st].chunks_exact_mut(BLOCK).enumerate() {
                let mut acc = [0.0f64; BLOCK];
                for k in k_lo..k_hi {
                    let wk = self.window[k];
                    let at = (y + k - self.pad) * st + b * BLOCK;
                    let s = &map[at..at + BLOCK];
                    for j in 0..BLOCK {
                        acc[j] += wk * s[j];
                    }
                }
                chunk.copy_from_slice(&acc);
            }
        }
    }
}

/// Sum of the SSIM map over one output row of `m` values, from the five filtered maps
/// laid out `stride` apart.
fn ssim_row(maps: &[f64], stride: usize, m: usize) -> f64 {
    let map = |q: usize| &maps[q * stride..q * stride + m];
    let (mx, my, mxx, myy, mxy) = (map(0), map(1), map(2), map(3), map(4));
    (0..m)
        .map(|i| {
            let (ux, uy) = (mx[i], my[i]);
            let vx = mxx[i] - ux * ux;
            let vy = myy[i] - uy * uy;
            let vxy = mxy[i] - ux * uy;
            ((2.0 * ux * uy + C1) * (2.0 * vxy + C2)) / ((ux * ux + uy * uy + C1) * (vx + vy + C2))
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_sizes() {
        assert_eq!(Ssim::new(SsimConvention::Study, 32).map_size(), 33);
        assert_eq!(Ssim::new(SsimConvention::Study, 64).map_size(), 65);
        assert_eq!(Ssim::new(SsimConvention::Standard, 32).map_size(), 22);
    }

    #[test]
    fn windows_are_normalised_gaussians() {
        for w in [STUDY_WINDOW, STANDARD_WINDOW] {
            let g = gaussian(w, SIGMA);
            assert!((g.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            let peak = g.iter().cloned().fold(0.0, f64::max);
            assert_eq!(g[w / 2], peak);
        }
    }
}
