//! Winograd's minimal filtering (Lavin & Gray 2016, "Fast Algorithms for Convolutional Neural
//! Networks") for the stride-1 "same" convolutions: F(4×4, 3×3) and F(2×2, 5×5) on 6×6
//! tiles, and F(4×4, 5×5) on 8×8 tiles for 5×5 kernels on planes of 8×8 and more.
//!
//! A convolution Y = X ⋆ g becomes, per output tile of m×m pixels and its input tile d of
//! s×s, s = m + r − 1 (the tile's pixels and the kernel's reach around them, zero outside
//! the image), `Y = Aᵀ [(G g Gᵀ) ⊙ (Bᵀ d B)] A`. Summed over input channels, the element-wise
//! product is s² independent matrix products, one per tile position ξ: `M_ξ = U_ξ · V_ξ`
//! with `U_ξ [out, in]` the transformed kernels and `V_ξ [in, tiles]` the transformed input
//! tiles. That is 4× fewer multiplies than the direct 3×3 convolution, and 2.78× (6×6
//! tiles) or 6.25× (8×8 tiles) fewer than 5×5.
//!
//! The matrices come from the interpolation points 0, 1, −1, 2, −2 and ∞, with ½ and −½ on
//! 8×8 tiles (the Toom-Cook construction, scaled so that Bᵀ's entries are exact in f32 and
//! the fractions sit in G, which is applied to the kernels once per forward pass). Larger
//! tiles lose fp32 accuracy: on the 8×8 tiles the study's 5×5 layers stay within 1.5e-5 of
//! im2col (`results/winograd.md`), as F(4×4, 3×3) does on 6×6. Buffers of transformed tiles
//! are laid out `[s²][rows][tiles]`: position ξ's matrix is `rows × tiles`, row-major.
//!
//! The backward pass uses the adjoints of the same maps: the output gradient's tiles go
//! through `A dY Aᵀ` (dM), the weight gradient is `dU_ξ = dM_ξ · V_ξᵀ` (taken back to the
//! kernel by `Gᵀ dU G`) and the input gradient `dV_ξ = U_ξᵀ · dM_ξ`, whose tiles `B dV Bᵀ`
//! are added back onto the overlapping input windows.

use crate::ops::gemm::{gemm_into, with_scratch, Mat};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

/// The finite interpolation points of 6×6 tiles (the sixth is ∞).
const POINTS6: [f64; 5] = [0.0, 1.0, -1.0, 2.0, -2.0];
/// The finite interpolation points of 8×8 tiles (the eighth is ∞).
const POINTS8: [f64; 7] = [0.0, 1.0, -1.0, 2.0, -2.0, 0.5, -0.5];

/// Bᵀ of 6×6 tiles (it depends on the points only), Lavin & Gray's for F(4, 3).
const BT6: [[f32; 6]; 6] = [
    [4., 0., -5., 0., 1., 0.],
    [0., -4., -4., 1., 1., 0.],
    [0., 4., -4., -1., 1., 0.],
    [0., -2., -1., 2., 1., 0.],
    [0., 2., -1., -2., 1., 0.],
    [0., 4., 0., -5., 0., 1.],
];
/// Bᵀ of 8×8 tiles (every entry a multiple of 1/4, so exact in f32).
const BT8: [[f32; 8]; 8] = [
    [-1., 0., 5.25, 0., -5.25, 0., 1., 0.],
    [0., 1., 1., -4.25, -4.25, 1., 1., 0.],
    [0., -1., 1., 4.25, -4.25, -1., 1., 0.],
    [0., 0.5, 0.25, -2.5, -1.25, 2., 1., 0.],
    [0., -0.5, 0.25, 2.5, -1.25, -2., 1., 0.],
    [0., 2., 4., -2.5, -5., 0.5, 1., 0.],
    [0., -2., 4., 2.5, -5., -0.5, 1., 0.],
    [0., -1., 0., 5.25, 0., -5.25, 0., 1.],
];
/// Aᵀ of F(4×4, 3×3): row i holds the points' i-th powers (and ∞'s column).
const AT43: [[f32; 6]; 4] =
    [[1., 1., 1., 1., 1., 0.], [0., 1., -1., 2., -2., 0.], [0., 1., 1., 4., 4., 0.], [0., 1., -1., 8., -8., 1.]];
/// Aᵀ of F(2×2, 5×5).
const AT25: [[f32; 6]; 2] = [[1., 1., 1., 1., 1., 0.], [0., 1., -1., 2., -2., 1.]];
/// Aᵀ of F(4×4, 5×5).
const AT45: [[f32; 8]; 4] = [
    [1., 1., 1., 1., 1., 1., 1., 0.],
    [0., 1., -1., 2., -2., 0.5, -0.5, 0.],
    [0., 1., 1., 4., 4., 0.25, 0.25, 0.],
    [0., 1., -1., 8., -8., 0.125, -0.125, 1.],
];

/// The transpose of a matrix.
const fn transpose<const R: usize, const C: usize>(m: &[[f32; C]; R]) -> [[f32; R]; C] {
    let mut t = [[0f32; R]; C];
    let mut i = 0;
    while i < R {
        let mut j = 0;
        while j < C {
            t[j][i] = m[i][j];
            j += 1;
        }
        i += 1;
    }
    t
}

/// `dst_r[x] = Σ_k mat[r][k] · src_k[x]` for x < n, with `src_k` at `src[k·ss ..]` and `dst_r`
/// at `dst[r·ds ..]`: a small constant matrix on C vectors at once (each read once, its
/// zeros and ±1 folded by the compiler).
#[inline(always)]
fn apply<const R: usize, const C: usize>(
    mat: &[[f32; C]; R],
    src: &[f32],
    ss: usize,
    dst: &mut [f32],
    ds: usize,
    n: usize,
) {
    let srcs: [&[f32]; C] = std::array::from_fn(|k| &src[k * ss..][..n]);
    let mut rows = dst.chunks_mut(ds.max(1));
    let mut dsts: [&mut [f32]; R] = std::array::from_fn(|_| &mut rows.next().expect("destination rows")[..n]);
    for x in 0..n {
        let d: [f32; C] = std::array::from_fn(|k| srcs[k][x]);
        for (r, row) in dsts.iter_mut().enumerate() {
            row[x] = (0..C).fold(0.0, |acc, k| acc + mat[r][k] * d[k]);
        }
    }
}

/// Declares `$name(src, ss, dst, ds, n)`: [`apply`] of the constant `$mat`, compiled for this
/// CPU's vector units.
macro_rules! matrix_kernel {
    ($(#[$meta:meta])* $name:ident, $kernel:ident, $mat:expr) => {
        fn $kernel(src: &[f32], ss: usize, dst: &mut [f32], ds: usize, n: usize) {
            apply(&$mat, src, ss, dst, ds, n)
        }
        crate::ops::fastmath::multiversion! {
            $(#[$meta])*
            fn $name(src: &[f32], ss: usize, dst: &mut [f32], ds: usize, n: usize) => $kernel
        }
    };
}

matrix_kernel!(
    /// Bᵀ on six vectors.
    by_bt6, by_bt6_kernel, BT6
);
matrix_kernel!(
    /// B on six vectors.
    by_b6, by_b6_kernel, transpose(&BT6)
);
matrix_kernel!(
    /// Bᵀ on eight vectors.
    by_bt8, by_bt8_kernel, BT8
);
matrix_kernel!(
    /// B on eight vectors.
    by_b8, by_b8_kernel, transpose(&BT8)
);
matrix_kernel!(
    /// F(4, 3)'s Aᵀ on six vectors.
    by_at43, by_at43_kernel, AT43
);
matrix_kernel!(
    /// F(4, 3)'s A on four vectors.
    by_a43, by_a43_kernel, transpose(&AT43)
);
matrix_kernel!(
    /// F(2, 5)'s Aᵀ on six vectors.
    by_at25, by_at25_kernel, AT25
);
matrix_kernel!(
    /// F(2, 5)'s A on two vectors.
    by_a25, by_a25_kernel, transpose(&AT25)
);
matrix_kernel!(
    /// F(4, 5)'s Aᵀ on eight vectors.
    by_at45, by_at45_kernel, AT45
);
matrix_kernel!(
    /// F(4, 5)'s A on four vectors.
    by_a45, by_a45_kernel, transpose(&AT45)
);

/// `dst = Σ_k coefficients[k] · rows(k)` (vectors of `dst.len()`).
fn linear_combination<'a>(coefficients: &[f32], rows: impl Fn(usize) -> &'a [f32], dst: &mut [f32]) {
    let n = dst.len();
    dst.fill(0.0);
    for (k, &a) in coefficients.iter().enumerate().filter(|(_, &a)| a != 0.0) {
        dst.iter_mut().zip(&rows(k)[..n]).for_each(|(d, &v)| *d += a * v);
    }
}

/// A small matrix applied to vectors: `(src, ss, dst, ds, n)` as [`apply`].
type MatrixKernel = fn(&[f32], usize, &mut [f32], usize, usize);

/// The tiles of one side: their interpolation points and the input transforms.
struct Tile {
    /// The finite points (the last one is ∞).
    points: &'static [f64],
    /// Bᵀ on `side` vectors.
    by_bt: MatrixKernel,
    /// B on `side` vectors.
    by_b: MatrixKernel,
}

/// 6×6 tiles.
const TILE6: Tile = Tile { points: &POINTS6, by_bt: by_bt6, by_b: by_b6 };
/// 8×8 tiles.
const TILE8: Tile = Tile { points: &POINTS8, by_bt: by_bt8, by_b: by_b8 };

/// The transform matrices of F(m×m, r×r) on tiles of side m + r − 1.
pub(super) struct Transform {
    /// Output tile side.
    pub m: usize,
    /// Kernel side.
    pub r: usize,
    /// The tiles' points and input transforms.
    tile: &'static Tile,
    /// Aᵀ on `side` vectors.
    by_at: MatrixKernel,
    /// A on m vectors.
    by_a: MatrixKernel,
    /// G, `[side, r]`.
    g: Vec<f32>,
    /// The index tables of each block shape met so far (they depend on the sizes only).
    tables: Mutex<Vec<SizedTables>>,
}

/// A block shape (h, w, images) and its index tables.
type SizedTables = ((usize, usize, usize), Arc<Tables>);

/// The index tables of a tile grid on a block of images of one size.
struct Tables {
    /// `[side²][tiles of the block]`: the index in the block's padded planes (image i's from
    /// i·ph·pw) of each tile's window value d[k][l] (k·side + l); empty where the windows are
    /// copied from phases ([`GATHER_FROM`]).
    window: Indices,
}

impl Transform {
    /// The Toom-Cook matrices of F(m×m, r×r) on `tile` (see the module doc): G's row for
    /// point a is (1, a, a², …) / Π_{b ≠ a} (a − b), ∞'s row picks the last tap.
    fn new(m: usize, r: usize, tile: &'static Tile, by_at: MatrixKernel, by_a: MatrixKernel) -> Transform {
        let (side, points) = (m + r - 1, tile.points);
        assert_eq!(points.len() + 1, side, "Winograd: F({m}, {r}) is not on tiles of {} points", points.len() + 1);
        let mut g = vec![0f32; side * r];
        for (j, &a) in points.iter().enumerate() {
            let scale: f64 = points.iter().enumerate().filter(|&(l, _)| l != j).map(|(_, &b)| a - b).product();
            for i in 0..r {
                g[j * r + i] = (a.powi(i as i32) / scale) as f32;
            }
        }
        g[(side - 1) * r + r - 1] = 1.0;
        Transform { m, r, tile, by_at, by_a, g, tables: Mutex::new(Vec::new()) }
    }

    /// Tile side, m + r − 1.
    pub fn side(&self) -> usize {
        self.m + self.r - 1
    }

    /// Positions in a tile (side²): the number of independent products.
    pub fn positions(&self) -> usize {
        self.side() * self.side()
    }

    /// Tiles along a side of `size` pixels (edge tiles are cut off at the image border).
    pub fn tiles(&self, size: usize) -> usize {
        size.div_ceil(self.m)
    }

    /// The transformed kernels `u` (`[s²][cout][cin]`) of the PyTorch kernels in the rows of
    /// `wb` (row o, `rs` apart: `[cin, r, r]` from column 0): `U = G g Gᵀ`, on vectors over
    /// all (o, c) pairs.
    pub fn kernels(&self, wb: &[f32], rs: usize, cout: usize, cin: usize, u: &mut [f32]) {
        let side = self.side();
        let (r, n) = (self.r, cout * cin);
        with_scratch(r * r * n + side * r * n, |buf| {
            let (taps, tmp) = buf.split_at_mut(r * r * n);
            // taps[a·r + b][o·cin + c] = g[o][c][a][b].
            for o in 0..cout {
                for (c, kernel) in wb[o * rs..][..cin * r * r].chunks(r * r).enumerate() {
                    kernel.iter().enumerate().for_each(|(t, &v)| taps[t * n + o * cin + c] = v);
                }
            }
            // tmp[i][b] = Σ_a G[i][a] g[a][b], then U[i][j] = Σ_b G[j][b] tmp[i][b].
            for i in 0..side {
                for b in 0..r {
                    let rows = |a: usize| &taps[(a * r + b) * n..][..n];
                    linear_combination(&self.g[i * r..][..r], rows, &mut tmp[(i * r + b) * n..][..n]);
                }
            }
            for i in 0..side {
                for j in 0..side {
                    let rows = |b: usize| &tmp[(i * r + b) * n..][..n];
                    linear_combination(&self.g[j * r..][..r], rows, &mut u[(i * side + j) * n..][..n]);
                }
            }
        })
    }

    /// The adjoint of [`Transform::kernels`]: adds `Gᵀ dU G` of `du` (`[s²][cout][cin]`) to
    /// the kernels in the rows of `dwb` (row o `rs` apart, `[cin, r, r]` from column 0).
    pub fn kernels_adjoint(&self, du: &[f32], cout: usize, cin: usize, dwb: &mut [f32], rs: usize) {
        let side = self.side();
        let (r, n) = (self.r, cout * cin);
        let g_col = |a: usize| -> Vec<f32> { (0..side).map(|i| self.g[i * r + a]).collect() };
        with_scratch(r * side * n + r * r * n, |buf| {
            let (tmp, taps) = buf.split_at_mut(r * side * n);
            // tmp[a][j] = Σ_i G[i][a] dU[i][j], then dg[a][b] = Σ_j G[j][b] tmp[a][j].
            for a in 0..r {
                let col = g_col(a);
                for j in 0..side {
                    let rows = |i: usize| &du[(i * side + j) * n..][..n];
                    linear_combination(&col, rows, &mut tmp[(a * side + j) * n..][..n]);
                }
            }
            for b in 0..r {
                let col = g_col(b);
                for a in 0..r {
                    let rows = |j: usize| &tmp[(a * side + j) * n..][..n];
                    linear_combination(&col, rows, &mut taps[(a * r + b) * n..][..n]);
                }
            }
            for o in 0..cout {
                for (c, kernel) in dwb[o * rs..][..cin * r * r].chunks_mut(r * r).enumerate() {
                    kernel.iter_mut().enumerate().for_each(|(t, v)| *v += taps[t * n + o * cin + c]);
                }
            }
        })
    }

    /// The tile grid of a block of `images` images of `h×w`.
    pub fn grid(&self, (h, w): (usize, usize), images: usize) -> Grid {
        let side = self.side();
        let (nty, ntx, m) = (self.tiles(h), self.tiles(w), self.m);
        // Padded rows are whole phases of m columns: the last tile's window fits in.
        let phase = ntx + (side - m).div_ceil(m);
        let (ph, pw) = (nty * m + side - m, phase * m);
        let mut cache = self.tables.lock().unwrap_or_else(|e| e.into_inner());
        let tables = match cache.iter().find(|(shape, _)| *shape == (h, w, images)) {
            Some((_, tables)) => tables.clone(),
            None => {
                let tables = Arc::new(self.build_tables((nty, ntx), (ph, pw), images));
                cache.push(((h, w, images), tables.clone()));
                tables
            }
        };
        Grid { h, w, m, side, nty, ntx, images, ph, pw, phase, tables }
    }

    /// The [`Tables`] of a block of `images` images with `nty × ntx` tiles each and padded
    /// planes of `ph × pw`.
    fn build_tables(&self, (nty, ntx): (usize, usize), (ph, pw): (usize, usize), images: usize) -> Tables {
        let side = self.side();
        let m = self.m;
        let tiles = (0..nty).flat_map(|ty| (0..ntx).map(move |tx| (ty * m, tx * m)));
        let block = |kl: usize| {
            let tiles = tiles.clone();
            (0..images)
                .flat_map(move |i| tiles.clone().map(move |(y, x)| i * ph * pw + (y + kl / side) * pw + x + kl % side))
        };
        let window = Indices::new(match m >= GATHER_FROM {
            true => (0..self.positions()).flat_map(block).collect(),
            false => Vec::new(),
        });
        Tables { window }
    }

    /// Copies `plane` (`h×w`) into the middle of `padded` (`ph×pw`, whose border is zero
    /// and stays so): pixel (y, x) at (y + pad, x + pad).
    fn pad(&self, g: &Grid, plane: &[f32], padded: &mut [f32]) {
        let pad = self.r / 2;
        for (y, row) in plane.chunks(g.w).take(g.h).enumerate() {
            copy_row(row, &mut padded[(y + pad) * g.pw + pad..][..g.w]);
        }
    }

    /// The transformed input tiles `Bᵀ d B` of a block's images (`planes[i]`: image i's plane
    /// groups with their channel counts, `channels` in all) into `v` (`[s²][channels][tiles]`).
    ///
    /// Each image plane is padded and its tiles' windows gathered ([`Grid::gather`]); the two
    /// passes then run on vectors over all tiles of the block.
    pub fn inputs(&self, g: &Grid, planes: &[Vec<(&[f32], usize)>], channels: usize, v: &mut [f32]) {
        let side = self.side();
        let (tiles, plane_len, padded_len) = (g.tiles(), g.h * g.w, g.ph * g.pw);
        with_scratch((g.images + 1) * padded_len + 2 * self.positions() * tiles, |buf| {
            let (padded, rest) = buf.split_at_mut(g.images * padded_len);
            let (phases, rest) = rest.split_at_mut(padded_len);
            let (d, tmp) = rest.split_at_mut(self.positions() * tiles);
            padded.fill(0.0);
            let mut c = 0;
            for group in 0..planes.first().map_or(0, Vec::len) {
                for cc in 0..planes[0][group].1 {
                    for (groups, slot) in planes.iter().zip(padded.chunks_mut(padded_len)) {
                        self.pad(g, &groups[group].0[cc * plane_len..][..plane_len], slot);
                    }
                    g.gather(padded, phases, d);
                    // tmp = Bᵀ d (over the tiles' rows), then V = tmp B (over their columns).
                    for l in 0..side {
                        (self.tile.by_bt)(&d[l * tiles..], side * tiles, &mut tmp[l * tiles..], side * tiles, tiles);
                    }
                    for i in 0..side {
                        let dst = &mut v[(i * side * channels + c) * tiles..];
                        (self.tile.by_bt)(&tmp[i * side * tiles..], tiles, dst, channels * tiles, tiles);
                    }
                    c += 1;
                }
            }
            debug_assert_eq!(c, channels);
        })
    }

    /// The adjoint of [`Transform::inputs`] for channels `channel .. channel + count` of
    /// `dv` (`[s²][count][tiles]`): adds `B dV Bᵀ` back onto the overlapping input windows of
    /// each image's planes in `target`.
    pub fn inputs_adjoint(&self, g: &Grid, dv: &[f32], target: &mut InputGradient) {
        let side = self.side();
        let (tiles, plane_len, pad, count) = (g.tiles(), g.h * g.w, self.r / 2, target.count);
        let padded_len = g.ph * g.pw;
        with_scratch((g.images + 1) * padded_len + 2 * self.positions() * tiles, |buf| {
            let (padded, rest) = buf.split_at_mut(g.images * padded_len);
            let (phases, rest) = rest.split_at_mut(padded_len);
            let (dd, tmp) = rest.split_at_mut(self.positions() * tiles);
            for c in 0..count {
                // tmp = B dV, then dD = tmp Bᵀ.
                for j in 0..side {
                    let src = &dv[(j * count + c) * tiles..];
                    (self.tile.by_b)(src, side * count * tiles, &mut tmp[j * tiles..], side * tiles, tiles);
                }
                for k in 0..side {
                    (self.tile.by_b)(&tmp[k * side * tiles..], tiles, &mut dd[k * side * tiles..], tiles, tiles);
                }
                g.scatter_add(dd, phases, padded);
                for (img, slot) in padded.chunks(padded_len).enumerate() {
                    let plane = &mut target.dst[img * target.per_image + (target.first + c) * plane_len..][..plane_len];
                    for (y, row) in plane.chunks_mut(g.w).enumerate() {
                        let src = &slot[(y + pad) * g.pw + pad..][..g.w];
                        row.iter_mut().zip(src).for_each(|(d, &v)| *d += v);
                    }
                }
            }
        })
    }

    /// Adds the output tiles `Aᵀ M A` of `mm` (`[s²][cout][tiles]`) to the block's output
    /// planes `out` (`[images, cout, h, w]`), cut off at the image border.
    pub fn outputs(&self, g: &Grid, mm: &[f32], cout: usize, out: &mut [f32]) {
        let side = self.side();
        let (tiles, m, plane_len, per_image) = (g.tiles(), self.m, g.h * g.w, g.per_image());
        with_scratch(2 * m * side * tiles, |buf| {
            let (tmp, y) = buf.split_at_mut(m * side * tiles);
            for o in 0..cout {
                // tmp = Aᵀ M ([m, side]), then Y = tmp A ([m, m]).
                for l in 0..side {
                    (self.by_at)(
                        &mm[(l * cout + o) * tiles..],
                        side * cout * tiles,
                        &mut tmp[l * tiles..],
                        side * tiles,
                        tiles,
                    );
                }
                for i in 0..m {
                    (self.by_at)(&tmp[i * side * tiles..], tiles, &mut y[i * m * tiles..], tiles, tiles);
                }
                for img in 0..g.images {
                    let plane = &mut out[(img * cout + o) * plane_len..][..plane_len];
                    g.add_tiles(&y[img * per_image..], tiles, plane);
                }
            }
        })
    }

    /// The adjoint of [`Transform::outputs`]: writes `A dY Aᵀ` of the output gradient `dy`
    /// (`[images, cout, h, w]`, zero beyond the border) into `dm` (`[s²][cout][tiles]`).
    pub fn outputs_adjoint(&self, g: &Grid, dy: &[f32], cout: usize, dm: &mut [f32]) {
        let side = self.side();
        let (tiles, m, plane_len, per_image) = (g.tiles(), self.m, g.h * g.w, g.per_image());
        with_scratch(2 * self.positions() * tiles, |buf| {
            let (s, tmp) = buf.split_at_mut(self.positions() * tiles);
            for o in 0..cout {
                for img in 0..g.images {
                    let plane = &dy[(img * cout + o) * plane_len..][..plane_len];
                    g.tiles_of(plane, &mut s[img * per_image..], tiles);
                }
                // tmp = A dY ([side, m]), then dM = tmp Aᵀ ([side, side]).
                for j in 0..m {
                    (self.by_a)(&s[j * tiles..], m * tiles, &mut tmp[j * tiles..], m * tiles, tiles);
                }
                for k in 0..side {
                    let dst = &mut dm[(k * side * cout + o) * tiles..];
                    (self.by_a)(&tmp[k * m * tiles..], tiles, dst, cout * tiles, tiles);
                }
            }
        })
    }
}

/// The tile grid of a block of images (see [`Transform::grid`]).
pub(super) struct Grid {
    h: usize,
    w: usize,
    /// Output tile side.
    m: usize,
    /// Tile side.
    side: usize,
    nty: usize,
    ntx: usize,
    images: usize,
    /// Padded plane: rows.
    ph: usize,
    /// Padded plane: columns (`phase · m`).
    pw: usize,
    /// Columns of a padded row in each of its m phases.
    phase: usize,
    /// The index tables of the image size.
    tables: Arc<Tables>,
}

/// Output tiles of at least this side gather their input windows through a table of
/// indices ([`Tables::window`]). F(4×4, 3×3)'s windows read each input value 2.25 times
/// (F(4×4, 5×5)'s 4 times), and on small planes (the PMN family's 8×8 and 16×16) copying rows
/// of column phases was mostly calls to `memcpy` for one or two values; F(2×2, 5×5)'s read
/// each value 9 times, so their contiguous phase rows stay (`results/performance-log.md`,
/// 2026-12-24).
const GATHER_FROM: usize = 4;

/// `dst.copy_from_slice(src)` in blocks of four values, so that the short rows of small
/// planes (4–16 values) need no call to `memcpy`.
#[inline(always)]
fn copy_row(src: &[f32], dst: &mut [f32]) {
    let mut d = dst.chunks_exact_mut(4);
    let mut s = src.chunks_exact(4);
    (&mut d).zip(&mut s).for_each(|(d, s)| d.copy_from_slice(s));
    d.into_remainder().iter_mut().zip(s.remainder()).for_each(|(d, &v)| *d = v);
}

/// A table of indices, each below `end` and 2³¹ (known when it is built, so that the
/// vector gathers through it need no check per value).
struct Indices {
    at: Vec<u32>,
    end: usize,
}

impl Indices {
    /// The table of `at`.
    fn new(at: Vec<usize>) -> Indices {
        let end = at.iter().max().map_or(0, |&i| i + 1);
        assert!(end <= 1 << 31, "Winograd: a block of {end} padded values is too large");
        Indices { at: at.into_iter().map(|i| i as u32).collect(), end }
    }

    /// `dst[j] = src[at[from + j]]` for every j < `dst.len()`: with AVX-512's gathers where the
    /// CPU has them, 16 values at a time.
    fn gather(&self, from: usize, src: &[f32], dst: &mut [f32]) {
        assert!(self.end <= src.len(), "Winograd: gather out of bounds");
        let at = &self.at[from..][..dst.len()];
        let mut j = 0;
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            #[target_feature(enable = "avx512f")]
            fn sixteens(src: &[f32], at: &[u32], dst: &mut [f32]) -> usize {
                use std::arch::x86_64::*;
                let mut j = 0;
                while j + 16 <= dst.len() {
                    // SAFETY: j + 16 ≤ dst.len() = at.len(); every index is below src.len()
                    // and 2³¹ (`Indices::new`, and the assertion above).
                    unsafe {
                        let idx = _mm512_loadu_si512(at.as_ptr().add(j).cast());
                        _mm512_storeu_ps(dst.as_mut_ptr().add(j), _mm512_i32gather_ps::<4>(idx, src.as_ptr()));
                    }
                    j += 16;
                }
                j
            }
            // SAFETY: the CPU has AVX-512F.
            j = unsafe { sixteens(src, at, dst) };
        }
        dst[j..].iter_mut().zip(&at[j..]).for_each(|(d, &i)| *d = src[i as usize]);
    }

    /// `dst[at[from + j]] += src[j]` for every j < `src.len()`, in order (one by one: AVX-512's
    /// scatters measured slower here, `results/performance-log.md`, 2026-12-25).
    fn scatter_add(&self, from: usize, src: &[f32], dst: &mut [f32]) {
        let at = &self.at[from..][..src.len()];
        at.iter().zip(src).for_each(|(&i, &v)| dst[i as usize] += v);
    }
}

impl Grid {
    /// Tiles per image.
    fn per_image(&self) -> usize {
        self.nty * self.ntx
    }

    /// Tiles of the block.
    pub fn tiles(&self) -> usize {
        self.images * self.per_image()
    }

    /// Adds one image's output tiles to its `plane` (`h×w`), cut off at the border: output
    /// (i, j) of tile (ty, tx) is `y[(i·m + j)·tiles + ty·ntx + tx]`.
    fn add_tiles(&self, y: &[f32], tiles: usize, plane: &mut [f32]) {
        match self.m {
            4 => self.add_tiles_sized::<4>(y, tiles, plane),
            _ => self.add_tiles_sized::<2>(y, tiles, plane),
        }
    }

    /// [`Grid::add_tiles`] for output tiles of side `M`: each plane row from the `M` rows of
    /// `y` that hold its columns, `M` values at a time.
    fn add_tiles_sized<const M: usize>(&self, y: &[f32], tiles: usize, plane: &mut [f32]) {
        let (full, ntx) = (self.w / M, self.ntx);
        for (r, row) in plane.chunks_exact_mut(self.w).enumerate() {
            let first = (r % M * M) * tiles + r / M * ntx;
            let src: [&[f32]; M] = std::array::from_fn(|j| &y[first + j * tiles..][..ntx]);
            let (body, tail) = row.split_at_mut(full * M);
            for (tx, out) in body.chunks_exact_mut(M).enumerate() {
                (0..M).for_each(|j| out[j] += src[j][tx]);
            }
            tail.iter_mut().enumerate().for_each(|(j, v)| *v += src[j][full]);
        }
    }

    /// The adjoint of [`Grid::add_tiles`]: writes one image's `plane` into its output tiles'
    /// places in `s`, zero past the border.
    fn tiles_of(&self, plane: &[f32], s: &mut [f32], tiles: usize) {
        match self.m {
            4 => self.tiles_of_sized::<4>(plane, s, tiles),
            _ => self.tiles_of_sized::<2>(plane, s, tiles),
        }
    }

    /// [`Grid::tiles_of`] for output tiles of side `M`.
    fn tiles_of_sized<const M: usize>(&self, plane: &[f32], s: &mut [f32], tiles: usize) {
        let (w, full, ntx) = (self.w, self.w / M, self.ntx);
        for r in 0..self.nty * M {
            let mut rows = s[(r % M * M) * tiles + r / M * ntx..].chunks_mut(tiles);
            let mut dst: [&mut [f32]; M] = std::array::from_fn(|_| &mut rows.next().expect("tile rows")[..ntx]);
            if r >= self.h {
                dst.iter_mut().for_each(|d| d.fill(0.0));
                continue;
            }
            let row = &plane[r * w..][..w];
            for (tx, inp) in row.chunks_exact(M).enumerate() {
                (0..M).for_each(|j| dst[j][tx] = inp[j]);
            }
            if full < ntx {
                (0..M).for_each(|j| dst[j][full] = row.get(full * M + j).copied().unwrap_or(0.0));
            }
        }
    }

    /// Writes window value kl of each tile t of the block's `padded` planes (image i's from
    /// i·ph·pw) to `d[kl·tiles + t]`: through [`Tables::window`], or by splitting each plane
    /// into its m column phases (`phases`), where the windows' values d[k][l] of one tile row
    /// are contiguous.
    fn gather(&self, padded: &[f32], phases: &mut [f32], d: &mut [f32]) {
        let tiles = self.tiles();
        if self.m >= GATHER_FROM {
            for (kl, dst) in d.chunks_mut(tiles).enumerate() {
                self.tables.window.gather(kl * tiles, padded, dst);
            }
            return;
        }
        let (m, plane) = (self.m, self.ph * self.phase);
        for (img, padded) in padded.chunks(self.ph * self.pw).enumerate() {
            for (y, row) in padded.chunks(self.pw).enumerate() {
                for q in 0..m {
                    let dst = &mut phases[q * plane + y * self.phase..][..self.phase];
                    dst.iter_mut().zip(row[q..].iter().step_by(m)).for_each(|(d, &v)| *d = v);
                }
            }
            for kl in 0..self.side * self.side {
                let src = &phases[(kl % self.side % m) * plane + kl % self.side / m..];
                let dst = &mut d[kl * tiles + img * self.per_image()..][..self.per_image()];
                for (ty, dst) in dst.chunks_mut(self.ntx).enumerate() {
                    copy_row(&src[(ty * m + kl / self.side) * self.phase..][..self.ntx], dst);
                }
            }
        }
    }

    /// The adjoint of [`Grid::gather`]: sets the block's `padded` planes to the sum of each
    /// tile t's window values `dd[kl·tiles + t]` at their pixels, kl by kl, each in tile order.
    fn scatter_add(&self, dd: &[f32], phases: &mut [f32], padded: &mut [f32]) {
        let tiles = self.tiles();
        if self.m >= GATHER_FROM {
            padded.fill(0.0);
            for (kl, src) in dd.chunks(tiles).enumerate() {
                self.tables.window.scatter_add(kl * tiles, src, padded);
            }
            return;
        }
        let (m, plane) = (self.m, self.ph * self.phase);
        for (img, padded) in padded.chunks_mut(self.ph * self.pw).enumerate() {
            phases.fill(0.0);
            for kl in 0..self.side * self.side {
                let dst = &mut phases[(kl % self.side % m) * plane + kl % self.side / m..];
                let src = &dd[kl * tiles + img * self.per_image()..][..self.per_image()];
                for (ty, src) in src.chunks(self.ntx).enumerate() {
                    let d = &mut dst[(ty * m + kl / self.side) * self.phase..][..self.ntx];
                    d.iter_mut().zip(src).for_each(|(d, &v)| *d += v);
                }
            }
            for (y, row) in padded.chunks_mut(self.pw).enumerate() {
                for q in 0..m {
                    let src = &phases[q * plane + y * self.phase..][..self.phase];
                    row[q..].iter_mut().step_by(m).zip(src).for_each(|(d, &v)| *d = v);
                }
            }
        }
    }
}

/// The transformed kernels of one layer as a block's products read them: `u`
/// (`[s²][cout][in_ch]`) and the first channel `c0` of the block's planes in it.
#[derive(Clone, Copy)]
pub(super) struct Kernels<'a> {
    /// `[s²][cout][in_ch]`.
    pub u: &'a [f32],
    /// Output channels.
    pub cout: usize,
    /// The layer's input channels (row length of `u`).
    pub in_ch: usize,
    /// The channel of `u` that the first plane of each image belongs to.
    pub c0: usize,
}

/// One input-gradient target of a block: the planes of channels `channel .. channel + count`
/// of `u`, written (added) at plane `first` of each image of `dst` (`per_image` values apart).
pub(super) struct InputGradient<'a> {
    /// First channel in the transformed kernels.
    pub channel: usize,
    /// Channels.
    pub count: usize,
    /// The block's gradient buffer.
    pub dst: &'a mut [f32],
    /// Values per image in `dst`.
    pub per_image: usize,
    /// The first plane of the group in an image of `dst`.
    pub first: usize,
}

/// The `positions` products `dst_ξ = lhs(ξ) · rhs(ξ)` (`[m, k]` times `[k, n]`, `dst_ξ` the ξ-th
/// `m·n` values of `dst`), on rayon's threads: they are independent, so the bits do not
/// depend on the thread count.
fn products<'a>(
    positions: usize,
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    lhs: impl Fn(usize) -> Mat<'a> + Sync,
    rhs: impl Fn(usize) -> Mat<'a> + Sync,
) {
    dst[..positions * m * n]
        .par_chunks_mut((m * n).max(1))
        .enumerate()
        .for_each(|(xi, d)| gemm_into(m, n, k, d, n, false, lhs(xi), rhs(xi)));
}

/// Input planes per image of a block (`planes[i]`: image i's plane groups, with their
/// channel counts).
fn channels(planes: &[Vec<(&[f32], usize)>]) -> usize {
    planes.first().map_or(0, |p| p.iter().map(|g| g.1).sum())
}

/// Values of a block's transformed input tiles (`[s²][channels][tiles]`): what
/// [`forward_block`] can keep for [`backward_block`].
pub(super) fn tiles_len(t: &Transform, (h, w): (usize, usize), images: usize, channels: usize) -> usize {
    t.positions() * channels * images * t.tiles(h) * t.tiles(w)
}

/// The Winograd convolution of a block of images: adds to `out` (`[g, cout, h, w]`, holding
/// the bias already) the convolution of each image's `planes` with the kernels `k`. The
/// transformed input tiles are left in `kept` ([`tiles_len`] values) if it is given.
pub(super) fn forward_block(
    t: &Transform,
    planes: &[Vec<(&[f32], usize)>],
    hw: (usize, usize),
    k: Kernels,
    out: &mut [f32],
    kept: Option<&mut [f32]>,
) {
    let (grid, channels) = (t.grid(hw, planes.len()), channels(planes));
    let tiles = grid.tiles();
    let mut convolve = |v: &mut [f32]| {
        t.inputs(&grid, planes, channels, v);
        with_scratch(t.positions() * k.cout * tiles, |mm| {
            let lhs = |xi: usize| Mat { data: &k.u[xi * k.cout * k.in_ch + k.c0..], rs: k.in_ch, cs: 1 };
            let v = &*v;
            let rhs = |xi: usize| Mat { data: &v[xi * channels * tiles..], rs: tiles, cs: 1 };
            products(t.positions(), (k.cout, tiles, channels), mm, lhs, rhs);
            t.outputs(&grid, mm, k.cout, out);
        })
    };
    match kept {
        Some(v) => convolve(&mut v[..t.positions() * channels * tiles]),
        None => with_scratch(t.positions() * channels * tiles, convolve),
    }
}

/// The backward pass of [`forward_block`] from the gradient `dy` of its output
/// (`[g, cout, h, w]`): adds the kernels' gradient `[s²][cout][in_ch]` to `du` (the block's
/// channels; the others are left as they are) and the input gradients to `targets`. `kept`: the transformed input tiles the forward pass kept, else they are
/// computed again.
#[allow(clippy::too_many_arguments)]
pub(super) fn backward_block(
    t: &Transform,
    planes: &[Vec<(&[f32], usize)>],
    hw: (usize, usize),
    k: Kernels,
    dy: &[f32],
    du: &mut [f32],
    targets: &mut [InputGradient],
    kept: Option<&[f32]>,
) {
    let (grid, channels) = (t.grid(hw, planes.len()), channels(planes));
    let tiles = grid.tiles();
    with_scratch(t.positions() * k.cout * tiles, |dm| {
        t.outputs_adjoint(&grid, dy, k.cout, dm);
        let dm = &*dm;
        let mut weight_gradient = |v: &[f32]| {
            du.par_chunks_mut((k.cout * k.in_ch).max(1)).enumerate().for_each(|(xi, d)| {
                let lhs = Mat { data: &dm[xi * k.cout * tiles..], rs: tiles, cs: 1 };
                let rhs = Mat { data: &v[xi * channels * tiles..], rs: 1, cs: tiles };
                gemm_into(k.cout, channels, tiles, &mut d[k.c0..], k.in_ch, true, lhs, rhs);
            })
        };
        match kept {
            _ if channels == 0 => {}
            Some(v) => weight_gradient(&v[..t.positions() * channels * tiles]),
            None => with_scratch(t.positions() * channels * tiles, |v| {
                t.inputs(&grid, planes, channels, v);
                weight_gradient(v)
            }),
        }
        for target in targets.iter_mut() {
            with_scratch(t.positions() * target.count * tiles, |dv| {
                let lhs = |xi: usize| Mat { data: &k.u[xi * k.cout * k.in_ch + target.channel..], rs: 1, cs: k.in_ch };
                let rhs = |xi: usize| Mat { data: &dm[xi * k.cout * tiles..], rs: tiles, cs: 1 };
                products(t.positions(), (target.count, tiles, k.cout), dv, lhs, rhs);
                t.inputs_adjoint(&grid, dv, target);
            });
        }
    })
}

/// The environment variable that turns the Winograd path off when it is `0`.
pub const ENV: &str = "TACTILE_WINOGRAD";

/// When the stride-1 3×3 and 5×5 convolutions take the Winograd path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Choice {
    /// Never: im2col everywhere (`TACTILE_WINOGRAD=0`).
    Off,
    /// Where it measured faster for the layer's shape ([`measured_faster`]; the default).
    Measured,
    /// Always (for tests and benchmarks).
    Always,
}

/// The process-wide choice: 0 = not decided yet (read the environment), else 1 + the
/// [`Choice`]'s index.
static CHOICE: AtomicU8 = AtomicU8::new(0);

/// Sets when the Winograd path is taken, for the whole process.
pub fn set_choice(choice: Choice) {
    CHOICE.store(1 + choice as u8, Ordering::SeqCst);
}

/// When the Winograd path is taken: [`Choice::Measured`] unless [`ENV`] is `0` or
/// [`set_choice`] said otherwise.
pub fn choice() -> Choice {
    if CHOICE.load(Ordering::SeqCst) == 0 {
        let off = std::env::var(ENV).is_ok_and(|v| v == "0");
        let initial = 1 + if off { Choice::Off } else { Choice::Measured } as u8;
        let _ = CHOICE.compare_exchange(0, initial, Ordering::SeqCst, Ordering::SeqCst);
    }
    match CHOICE.load(Ordering::SeqCst) {
        1 => Choice::Off,
        2 => Choice::Measured,
        _ => Choice::Always,
    }
}

/// The transform a k×k convolution of `channels` input planes (those read from tensors;
/// constant planes need none) to `cout` outputs on `h×w` images takes, or `None` for im2col.
pub(super) fn choose(k: usize, (h, w): (usize, usize), channels: usize, cout: usize) -> Option<&'static Transform> {
    let take = match choice() {
        Choice::Off => false,
        Choice::Always => true,
        Choice::Measured => measured_faster(k, (h, w), channels, cout),
    };
    take.then(|| for_kernel(k, (h, w))).flatten()
}

/// Whether the Winograd path measured faster than im2col for the shape: `cargo bench --bench
/// winograd` on every layer of the study's image models (`results/winograd.md`, one thread,
/// 19 steps a binding) found it slower for few input planes (3) and few outputs (3: the
/// transforms then cost more than the products save), and faster for every other layer
/// (0.55–0.91 of im2col's time; PMN's upconv1, 32 → 32 on 8×8, at 0.68–0.74 since the
/// windows go through index tables).
pub fn measured_faster(_k: usize, _hw: (usize, usize), channels: usize, cout: usize) -> bool {
    channels >= 8 && cout >= 8
}

/// F(4×4, 3×3) on 6×6 tiles.
fn f43() -> &'static Transform {
    static F: OnceLock<Transform> = OnceLock::new();
    F.get_or_init(|| Transform::new(4, 3, &TILE6, by_at43, by_a43))
}

/// F(2×2, 5×5) on 6×6 tiles.
fn f25() -> &'static Transform {
    static F: OnceLock<Transform> = OnceLock::new();
    F.get_or_init(|| Transform::new(2, 5, &TILE6, by_at25, by_a25))
}

/// F(4×4, 5×5) on 8×8 tiles.
fn f45() -> &'static Transform {
    static F: OnceLock<Transform> = OnceLock::new();
    F.get_or_init(|| Transform::new(4, 5, &TILE8, by_at45, by_a45))
}

/// Planes of 5×5 kernels at least this many pixels high and wide take F(4×4, 5×5), smaller
/// ones F(2×2, 5×5) (only the quick configurations' 16×16 images have such planes). On
/// CDNA's 8×8 state5 (4 tiles an image, 32 in its batch of 8) F(4×4, 5×5) measured 0.60–0.65×
/// im2col's time against F(2×2, 5×5)'s 0.78–0.79×, its 16×16 and 32×32 layers 0.34–0.44×
/// (`results/winograd.md`, 2026-12-25).
const LARGE_TILES_FROM: usize = 8;

/// The transform for a k×k kernel on `h×w` planes: F(4×4, 3×3) for k = 3; for k = 5
/// F(4×4, 5×5) from [`LARGE_TILES_FROM`] pixels a side, else F(2×2, 5×5); none else.
pub(super) fn for_kernel(k: usize, (h, w): (usize, usize)) -> Option<&'static Transform> {
    match k {
        3 => Some(f43()),
        5 if h.min(w) >= LARGE_TILES_FROM => Some(f45()),
        5 => Some(f25()),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The coefficients (lowest power first) of Π (x − a) over `roots`.
    fn poly_from_roots(roots: impl Iterator<Item = f64>) -> Vec<f64> {
        let mut p = vec![1.0];
        for a in roots {
            let mut next = vec![0.0; p.len() + 1];
            for (i, &c) in p.iter().enumerate() {
                next[i + 1] += c;
                next[i] -= a * c;
            }
            p = next;
        }
        p
    }

    /// The constant Bᵀ and Aᵀ are the Toom-Cook matrices of their points: Bᵀ's row for a
    /// point the coefficients of Π (x − b) over the other finite points (∞'s: over all of
    /// them), Aᵀ's column for a point its powers; and G is Lavin & Gray's for F(4, 3).
    #[test]
    fn matrices_are_toom_cooks() {
        fn check<const S: usize, const M: usize>(points: &[f64], bt: &[[f32; S]; S], at: &[[f32; S]; M]) {
            assert_eq!(points.len() + 1, S);
            for (j, &a) in points.iter().enumerate() {
                let others = points.iter().enumerate().filter(|&(l, _)| l != j).map(|(_, &b)| b);
                let row: Vec<f32> = poly_from_roots(others).into_iter().map(|c| c as f32).collect();
                assert_eq!(&bt[j][..S - 1], &row[..], "Bᵀ row {j} of {S}×{S} tiles");
                assert_eq!(bt[j][S - 1], 0.0, "Bᵀ row {j}: a finite point's row has no ∞ term");
                for (i, at_row) in at.iter().enumerate() {
                    assert_eq!(at_row[j], a.powi(i as i32) as f32);
                }
            }
            let last: Vec<f32> = poly_from_roots(points.iter().copied()).into_iter().map(|c| c as f32).collect();
            assert_eq!(&bt[S - 1][..], &last[..]);
            assert_eq!(at[M - 1][S - 1], 1.0);
            assert!(at[..M - 1].iter().all(|row| row[S - 1] == 0.0));
        }
        check(&POINTS6, &BT6, &AT43);
        check(&POINTS6, &BT6, &AT25);
        check(&POINTS8, &BT8, &AT45);
        let g = [
            [0.25, 0., 0.],
            [-1. / 6., -1. / 6., -1. / 6.],
            [-1. / 6., 1. / 6., -1. / 6.],
            [1. / 24., 1. / 12., 1. / 6.],
            [1. / 24., -1. / 12., 1. / 6.],
            [0., 0., 1.],
        ];
        let t = f43();
        t.g.iter().zip(g.concat()).for_each(|(&a, b)| assert_eq!(a, b as f32));
    }

    fn values(n: usize, seed: u64) -> Vec<f32> {
        (0..n).map(|i| (((i as u64 * 2654435761 + seed * 97) % 2001) as f32 - 1000.0) / 1000.0).collect()
    }

    /// The direct "same" correlation in f64: `[cout, h, w]` of `x` `[cin, h, w]`, kernels
    /// `[cout, cin, k, k]`.
    fn direct(x: &[f32], k: &[f32], (cin, cout, h, w, r): (usize, usize, usize, usize, usize)) -> Vec<f64> {
        let pad = r as isize / 2;
        let mut y = vec![0f64; cout * h * w];
        for o in 0..cout {
            for c in 0..cin {
                for yy in 0..h as isize {
                    for xx in 0..w as isize {
                        for a in 0..r as isize {
                            for b in 0..r as isize {
                                let (sy, sx) = (yy + a - pad, xx + b - pad);
                                if sy >= 0 && sx >= 0 && sy < h as isize && sx < w as isize {
                                    y[(o * h + yy as usize) * w + xx as usize] +=
                                        x[(c * h + sy as usize) * w + sx as usize] as f64
                                            * k[((o * cin + c) * r + a as usize) * r + b as usize] as f64;
                                }
                            }
                        }
                    }
                }
            }
        }
        y
    }

    /// Forward pass, input and weight gradients of a block of two images (the planes in two
    /// groups) against the direct convolution and its exact gradients.
    #[test]
    fn blocks_give_the_convolution_and_its_gradients() {
        let shapes = [(2, 3, 8, 8), (3, 2, 7, 5), (1, 1, 1, 1), (2, 3, 6, 9), (3, 2, 3, 2), (1, 2, 1, 4)];
        for (t, (cin, cout, h, w)) in [f43(), f25(), f45()].into_iter().flat_map(|t| shapes.map(|s| (t, s))) {
            let r = t.r;
            let images = 2;
            let (hw, kk) = (h * w, r * r);
            let (x, k, dy) = (values(images * cin * hw, 1), values(cout * cin * kk, 2), values(images * cout * hw, 3));
            let mut u = vec![0f32; t.positions() * cout * cin];
            t.kernels(&k, cin * kk, cout, cin, &mut u);
            let kernels = Kernels { u: &u, cout, in_ch: cin, c0: 0 };
            // Image i's planes as two groups: channel 0, then the rest.
            let planes: Vec<Vec<(&[f32], usize)>> = (0..images)
                .map(|i| {
                    let img = &x[i * cin * hw..][..cin * hw];
                    let (a, b) = img.split_at(hw);
                    if cin > 1 {
                        vec![(a, 1), (b, cin - 1)]
                    } else {
                        vec![(a, 1)]
                    }
                })
                .collect();
            let (mut y, mut kept) = (vec![0f32; images * cout * hw], vec![0f32; tiles_len(t, (h, w), images, cin)]);
            forward_block(t, &planes, (h, w), kernels, &mut y, Some(&mut kept));
            let mut y_again = vec![0f32; images * cout * hw];
            forward_block(t, &planes, (h, w), kernels, &mut y_again, None);
            assert_eq!(y, y_again, "keeping the tiles changes nothing");
            let (mut du, mut dx) = (vec![0f32; t.positions() * cout * cin], vec![0f32; images * cin * hw]);
            let mut targets = [InputGradient { channel: 0, count: cin, dst: &mut dx, per_image: cin * hw, first: 0 }];
            backward_block(t, &planes, (h, w), kernels, &dy, &mut du, &mut targets, None);
            let mut du_kept = vec![0f32; t.positions() * cout * cin];
            backward_block(t, &planes, (h, w), kernels, &dy, &mut du_kept, &mut [], Some(&kept));
            assert_eq!(du, du_kept, "the kept tiles give the same weight gradient");
            let mut dk = vec![0f32; cout * cin * kk];
            t.kernels_adjoint(&du, cout, cin, &mut dk, cin * kk);

            let close = |got: &[f32], want: &[f64], what: &str| {
                let scale = want.iter().fold(1e-30f64, |m, v| m.max(v.abs()));
                let worst = got.iter().zip(want).map(|(&g, &w)| (g as f64 - w).abs()).fold(0.0, f64::max);
                assert!(worst <= 1e-5 * scale, "F({}, {r}) {cin}→{cout} {h}×{w} {what}: {worst:e} of {scale:e}", t.m);
            };
            // The exact gradients of Σ dy·y: dx = correlation of dy with the flipped,
            // transposed kernels; dk[o][c][a][b] = Σ dy[o][y][x] · x[c][y + a − pad][x + b − pad].
            let mut flipped = vec![0f32; cin * cout * kk];
            for o in 0..cout {
                for c in 0..cin {
                    for a in 0..kk {
                        flipped[(c * cout + o) * kk + kk - 1 - a] = k[(o * cin + c) * kk + a];
                    }
                }
            }
            let (mut want_y, mut want_dx, mut want_dk) = (Vec::new(), Vec::new(), vec![0f64; cout * cin * kk]);
            let pad = r / 2;
            for i in 0..images {
                let (xi, dyi) = (&x[i * cin * hw..][..cin * hw], &dy[i * cout * hw..][..cout * hw]);
                want_y.extend(direct(xi, &k, (cin, cout, h, w, r)));
                want_dx.extend(direct(dyi, &flipped, (cout, cin, h, w, r)));
                for o in 0..cout {
                    for c in 0..cin {
                        for a in 0..r {
                            for b in 0..r {
                                for yy in 0..h {
                                    for xx in 0..w {
                                        let (sy, sx) = ((yy + a).wrapping_sub(pad), (xx + b).wrapping_sub(pad));
                                        if sy < h && sx < w {
                                            want_dk[((o * cin + c) * r + a) * r + b] +=
                                                dyi[(o * h + yy) * w + xx] as f64 * xi[(c * h + sy) * w + sx] as f64;
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
            close(&y, &want_y, "forward");
            close(&dx, &want_dx, "input gradient");
            close(&dk, &want_dk, "weight gradient");
        }
    }
}
