//! The convolution op: its CPU kernels forward and backward, and the dispatch between them
//! and the composed path.

use super::channels::{Channels, ConvLstmState};
use super::composed;
use super::kernels::{
    col2im_rows, constant_planes_weight_grad, gates_backward, gates_forward, im2col_rows, init_planes, row_chunks,
    zeroed,
};
use super::weights::ConvWeights;
use super::winograd::{self, choose as winograd_for, InputGradient, Kernels, Transform};
use crate::ops::fastmath;
use crate::ops::gemm::{gemm_into, gemm_with, sum_blocks_in_order, with_scratch, Mat};
use crate::ops::path;
use crate::ops::storage::{cpu_f32, storage_f32, values};
use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;
use std::mem::MaybeUninit;
use std::sync::OnceLock;

/// A group of input channels as the op sees it.
#[derive(Debug, Clone)]
enum Group {
    /// Channels `first .. first + count` of tensor argument `arg`, which has `total`.
    Planes { arg: usize, first: usize, count: usize, total: usize },
    /// `count` constant planes; image b's values are `values[b·count ..][..count]`.
    Constant { count: usize, values: Vec<f32> },
}

impl Group {
    /// Channels in the group.
    fn count(&self) -> usize {
        match self {
            Group::Planes { count, .. } | Group::Constant { count, .. } => *count,
        }
    }
}

/// What the op computes after the convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// The convolution, optionally followed by ReLU.
    Conv { relu: bool },
    /// A ConvLSTM step with `hidden` channels; `state` is the argument holding the old
    /// state `[B, 2·hidden, H, W]`, `None` for the zero state.
    Lstm { hidden: usize, state: Option<usize> },
}

/// Planes of fewer pixels than this are convolved several images to a patch matrix, so that
/// each matrix multiply has about this many columns (and a weight gradient this depth).
const BLOCK_PIXELS: usize = 64;
/// Kernel matrices of more values than this (1 MiB) are wide: they do not stay in a core's
/// cache, so each product streams them through memory once (the weights as gemm packs them,
/// the weight gradient as it adds to it). On planes of [`BLOCK_PIXELS`] or more their products
/// are made [`WIDE_COLUMNS`] wide (deep, for the weight gradient) to make up for it.
const WIDE_KERNEL: usize = 1 << 18;
/// The columns of a wide kernel's products: taller row chunks, or more images per block
/// (CDNA's 5×5 ConvLSTMs state3 .. state7 on 64×64 images). Planes under 64 pixels keep
/// blocks of [`BLOCK_PIXELS`] columns: 256 made CDNA's batch of 8 one block there, which
/// measured slower at 2 threads in two of three runs.
const WIDE_COLUMNS: usize = 256;
/// Patch-matrix values up to which images are put together in one block.
const BLOCK_BUDGET: usize = 1 << 21;
/// Tiles of a Winograd block's products, as many images as it takes to reach them.
const WINOGRAD_TILES: usize = 64;
/// Values of a Winograd block's transformed tiles (inputs and outputs) up to which images
/// are put together.
const WINOGRAD_BUDGET: usize = 1 << 22;
/// The backward pass adds the weight gradients of consecutive blocks into at most this many
/// partial sums, summed in order at the end: a fixed number, so that the result does not
/// depend on the thread count, and few, since each is as large as the weights (ACTVP's 32
/// blocks each wrote, zeroed and summed one of their own). The runs are the backward pass's
/// outer parallel loop: on more than four cores an im2col layer's backward uses four (the
/// Winograd path's products split over the tile positions inside each run), which was
/// not measured.
const PARTIALS: usize = 4;

/// The convolution (or ConvLSTM step) custom op: tensor arguments are the planes groups'
/// tensors, then (ConvLSTM) the old state, then the kernel-and-bias matrix `[cout, K + 1]`
/// (row o: the PyTorch kernel `[cin, k, k]` of output o flattened, then its bias) or, on the
/// Winograd path, that matrix's values followed by the transformed kernels `[s²][cout][cin]`
/// in one vector ([`ConvWeights`]).
struct ConvOp {
    groups: Vec<Group>,
    kind: Kind,
    k: usize,
    cout: usize,
    batch: usize,
    h: usize,
    w: usize,
    /// Kernel columns per output, K (ConvLSTM: including the hidden channels, even when the
    /// state is zero and they are skipped).
    k_full: usize,
    /// The ConvLSTM gate pre-activations `[B, 4·hidden, H·W]`, kept for the backward pass.
    gates: OnceLock<Vec<f32>>,
    /// The Winograd transform the planes are convolved with (the weights argument then
    /// holds the transformed kernels after the kernel matrix), or `None` for im2col.
    winograd: Option<&'static Transform>,
    /// Whether the forward pass keeps its transformed input tiles for the weight gradient:
    /// on F(4×4, 3×3) under tracked weights (its tiles hold 2.25 values per input value;
    /// F(4×4, 5×5)'s hold 4 and F(2×2, 5×5)'s 9, and CDNA's 5×5 ConvLSTMs compute theirs
    /// again: kept, CDNA's would take about 0.9 GB more, counted from its shapes, not measured).
    keep_tiles: bool,
    /// The kept tiles, `[image blocks][s²][plane channels][tiles]` ([`winograd::tiles_len`]).
    tiles: OnceLock<Vec<f32>>,
}

impl ConvOp {
    /// Pixels per image plane.
    fn pixels(&self) -> usize {
        self.h * self.w
    }

    /// Taps per kernel plane.
    fn kk(&self) -> usize {
        self.k * self.k
    }

    /// Kernel columns of the constant groups, which come first in a kernel row.
    fn constant_columns(&self) -> usize {
        self.groups.iter().filter(|g| matches!(g, Group::Constant { .. })).map(|g| g.count() * self.kk()).sum()
    }

    /// Values of the kept transformed tiles of `images` images.
    fn kept_len(&self, images: usize) -> usize {
        self.winograd.map_or(0, |t| winograd::tiles_len(t, (self.h, self.w), images, self.plane_channels()))
    }

    /// Per block of [`ConvOp::images_per_block`] images: its share of a buffer for the kept
    /// transformed tiles, `None` where none are kept.
    fn kept_blocks<'a>(&self, kept: &'a mut [f32]) -> Vec<Option<&'a mut [f32]>> {
        let (g, blocks) = (self.images_per_block(), self.batch.div_ceil(self.images_per_block()));
        let mut chunks: Vec<_> = kept.chunks_mut(self.kept_len(g).max(1)).map(Some).collect();
        chunks.resize_with(blocks, || None);
        chunks
    }

    /// Planes channels per image (rows of the patch matrix / kk).
    fn plane_channels(&self) -> usize {
        self.groups.iter().filter(|g| matches!(g, Group::Planes { .. })).map(Group::count).sum()
    }

    /// The output shape and its values per image.
    fn out_shape(&self) -> (Shape, usize) {
        let (b, h, w) = (self.batch, self.h, self.w);
        match self.kind {
            Kind::Conv { .. } => (Shape::from((b, self.cout, h, w)), self.cout * h * w),
            Kind::Lstm { hidden, .. } => (Shape::from((b, 2 * hidden, h, w)), 2 * hidden * h * w),
        }
    }

    /// Checks the arguments' sizes against the op.
    fn check(&self, dims: &[&[usize]]) -> Result<()> {
        let wb = dims.last().copied().unwrap_or(&[]);
        let expected = match self.winograd {
            Some(_) => vec![self.weights_len()],
            None => vec![self.cout, self.k_full + 1],
        };
        if wb != expected.as_slice() {
            candle_core::bail!("conv op: weights {wb:?}, expected {expected:?}");
        }
        for g in &self.groups {
            if let Group::Planes { arg, total, .. } = g {
                if dims[*arg] != [self.batch, *total, self.h, self.w] {
                    candle_core::bail!(
                        "conv op: input {:?}, expected [{}, {total}, {}, {}]",
                        dims[*arg],
                        self.batch,
                        self.h,
                        self.w
                    );
                }
            }
        }
        if let Kind::Lstm { hidden, state: Some(s) } = self.kind {
            if dims[s] != [self.batch, 2 * hidden, self.h, self.w] {
                candle_core::bail!("ConvLSTM: state {:?} does not fit", dims[s]);
            }
        }
        Ok(())
    }

    /// Image b's planes of every planes group, in order, with their channel counts.
    fn image_planes<'a>(&self, args: &[&'a [f32]], b: usize) -> Vec<(&'a [f32], usize)> {
        let hw = self.pixels();
        self.groups
            .iter()
            .filter_map(|g| match g {
                Group::Planes { arg, first, count, total } => {
                    Some((&args[*arg][(b * total + first) * hw..][..count * hw], *count))
                }
                Group::Constant { .. } => None,
            })
            .collect()
    }

    /// Writes the patches of rows `y0..y1` of one image's planes groups into the first
    /// `(y1−y0)·w` columns of `cols` (rows `ld` apart).
    fn image_cols(&self, planes: &[(&[f32], usize)], y0: usize, y1: usize, cols: &mut [f32], ld: usize) {
        let mut row = 0;
        for &(x, count) in planes {
            im2col_rows(x, count, self.h, self.w, self.k, y0, y1, &mut cols[row * ld..], ld);
            row += count * self.kk();
        }
    }

    /// Values of the weights argument: the kernel matrix, then (Winograd) `[s²][cout][in]`.
    fn weights_len(&self) -> usize {
        self.cout * (self.k_full + 1) + self.winograd.map_or(0, |t| t.positions() * self.cout * self.k_full / self.kk())
    }

    /// The transformed kernels in the weights argument `weights`, for a block's products.
    fn kernels<'a>(&self, weights: &'a [f32]) -> Kernels<'a> {
        let in_ch = self.k_full / self.kk();
        Kernels {
            u: &weights[self.cout * (self.k_full + 1)..],
            cout: self.cout,
            in_ch,
            c0: self.constant_columns() / self.kk(),
        }
    }

    /// Whether the kernel matrix is wide ([`WIDE_KERNEL`]).
    fn wide(&self) -> bool {
        self.cout * (self.k_full + 1) > WIDE_KERNEL
    }

    /// Consecutive images whose patches share one matrix, so that its products have about
    /// [`BLOCK_PIXELS`] columns on smaller planes, and [`WIDE_COLUMNS`] on larger ones under a
    /// wide kernel; within [`BLOCK_BUDGET`], else one image. It depends on the sizes only,
    /// never on the thread count.
    fn images_per_block(&self) -> usize {
        if let Some(t) = self.winograd {
            let per_image = (t.tiles(self.h) * t.tiles(self.w)).max(1);
            let per_tile = t.positions() * (self.plane_channels() + self.cout);
            let fit = WINOGRAD_BUDGET / (per_tile * per_image).max(1);
            return WINOGRAD_TILES.div_ceil(per_image).min(fit).clamp(1, self.batch.max(1));
        }
        let hw = self.pixels().max(1);
        let columns = if hw < BLOCK_PIXELS {
            BLOCK_PIXELS
        } else if self.wide() {
            WIDE_COLUMNS
        } else {
            return 1;
        };
        let fit = BLOCK_BUDGET / (self.plane_channels() * self.kk() * hw).max(1);
        columns.div_ceil(hw).min(fit).clamp(1, self.batch.max(1))
    }

    /// The image-row ranges of a block of `g` images whose patch matrix has `patch` rows:
    /// chunks of rows for one image (of [`WIDE_COLUMNS`] at least for a wide kernel), whole
    /// images for several.
    fn row_ranges(&self, g: usize, patch: usize) -> Vec<(usize, usize)> {
        if g == 1 {
            let min_rows = if self.wide() { WIDE_COLUMNS.div_ceil(self.w.max(1)) } else { 1 };
            row_chunks(self.h, self.w, patch, min_rows).collect()
        } else {
            vec![(0, self.h)]
        }
    }

    /// How a block of `g` images multiplies: on rayon's threads when the whole batch is one
    /// block of several images (nothing else then runs beside it), else on this one.
    fn parallelism(&self, g: usize) -> Parallelism {
        if g > 1 && self.batch <= g {
            Parallelism::Rayon(0)
        } else {
            Parallelism::None
        }
    }

    /// `dst` (the `g` images of a block, `per_image` values apart, each `m` planes of h·w)
    /// rows `y0..y1` += `lhs` (`[m, k]`) · `rhs` (`[k, g·(y1−y0)·w]`, image i's columns from
    /// i·(y1−y0)·w). One image is multiplied straight into `dst`, several through a scratch
    /// matrix.
    #[allow(clippy::too_many_arguments)]
    fn multiply_into_images(
        &self,
        g: usize,
        (m, k): (usize, usize),
        lhs: Mat,
        rhs: Mat,
        dst: &mut [f32],
        per_image: usize,
        (y0, y1): (usize, usize),
    ) {
        let (hw, w) = (self.pixels(), self.w);
        let span = (y1 - y0) * w;
        if g == 1 {
            gemm_into(m, span, k, &mut dst[y0 * w..], hw, true, lhs, rhs);
            return;
        }
        let n = g * span;
        with_scratch(m * n, |res| {
            gemm_with(m, n, k, res, n, false, lhs, rhs, self.parallelism(g));
            for i in 0..g {
                for r in 0..m {
                    let d = &mut dst[i * per_image + r * hw + y0 * w..][..span];
                    d.iter_mut().zip(&res[r * n + i * span..][..span]).for_each(|(d, &v)| *d += v);
                }
            }
        });
    }

    /// Runs `f` on rows `y0..y1` of the output gradients `dy` of `g` images (`[g, cout, h·w]`)
    /// as one matrix `[cout, g·(y1−y0)·w]` (image i's columns from i·(y1−y0)·w).
    fn dy_matrix<R>(&self, dy: &[f32], g: usize, (y0, y1): (usize, usize), f: impl FnOnce(Mat) -> R) -> R {
        let (hw, w) = (self.pixels(), self.w);
        if g == 1 {
            return f(Mat { data: &dy[y0 * w..], rs: hw, cs: 1 });
        }
        let span = (y1 - y0) * w;
        let n = g * span;
        with_scratch(self.cout * n, |m| {
            for i in 0..g {
                for o in 0..self.cout {
                    m[o * n + i * span..][..span].copy_from_slice(&dy[(i * self.cout + o) * hw + y0 * w..][..span]);
                }
            }
            f(Mat { data: m, rs: n, cs: 1 })
        })
    }

    /// The convolution of the `out.len() / (cout·h·w)` images from image `b0` into `out`
    /// (`[g, cout, h·w]`, uninitialised): bias and constant planes, then the patch-matrix
    /// multiply. Returns `out`, initialised.
    fn convolve_block<'o>(
        &self,
        args: &[&[f32]],
        wb: &[f32],
        b0: usize,
        out: &'o mut [MaybeUninit<f32>],
        kept: Option<&mut [f32]>,
    ) -> &'o mut [f32] {
        let (hw, kk, rs) = (self.pixels(), self.kk(), self.k_full + 1);
        let per_image = (self.cout * hw).max(1);
        let g = out.len() / per_image;
        for (i, out_i) in out.chunks_mut(per_image).enumerate() {
            let b = b0 + i;
            let mut constants = Vec::new();
            let mut col = 0;
            for group in &self.groups {
                if let Group::Constant { count, values } = group {
                    constants.push((&values[b * count..][..*count], col));
                    col += count * kk;
                }
            }
            init_planes(out_i, wb, rs, self.k_full, &constants, self.cout, self.h, self.w, self.k);
        }
        // SAFETY: `init_planes` wrote every value of every image above.
        let out = unsafe { &mut *(out as *mut [MaybeUninit<f32>] as *mut [f32]) };
        let patch = self.plane_channels() * kk;
        if patch == 0 {
            return out;
        }
        let planes: Vec<_> = (0..g).map(|i| self.image_planes(args, b0 + i)).collect();
        if let Some(t) = self.winograd {
            winograd::forward_block(t, &planes, (self.h, self.w), self.kernels(wb), out, kept);
            return out;
        }
        let lhs = Mat { data: &wb[self.constant_columns()..], rs, cs: 1 };
        for rows in self.row_ranges(g, patch) {
            let span = (rows.1 - rows.0) * self.w;
            let n = g * span;
            with_scratch(patch * n, |cols| {
                for (i, p) in planes.iter().enumerate() {
                    self.image_cols(p, rows.0, rows.1, &mut cols[i * span..], n);
                }
                let rhs = Mat { data: cols, rs: n, cs: 1 };
                self.multiply_into_images(g, (self.cout, patch), lhs, rhs, out, per_image, rows);
            });
        }
        out
    }

    fn forward(&self, args: &[&[f32]]) -> Result<(CpuStorage, Shape)> {
        let wb = args[args.len() - 1];
        let (shape, per_image) = self.out_shape();
        let total = self.batch * per_image;
        let g = self.images_per_block();
        let mut out: Vec<f32> = Vec::with_capacity(total);
        let mut kept = vec![0f32; if self.keep_tiles { self.kept_len(self.batch) } else { 0 }];
        let kept_blocks = self.kept_blocks(&mut kept).into_par_iter();
        let blocks =
            out.spare_capacity_mut()[..total].par_chunks_mut((g * per_image).max(1)).zip(kept_blocks).enumerate();
        match self.kind {
            Kind::Conv { relu } => blocks.for_each(|(blk, (out_b, kept))| {
                let out_b = self.convolve_block(args, wb, blk * g, out_b, kept);
                if relu {
                    out_b.iter_mut().for_each(|v| *v = v.max(0.0));
                }
            }),
            Kind::Lstm { hidden, state } => {
                let n = hidden * self.pixels();
                let mut gates: Vec<f32> = Vec::with_capacity(self.batch * 4 * n);
                let gate_blocks = gates.spare_capacity_mut()[..self.batch * 4 * n].par_chunks_mut((g * 4 * n).max(1));
                blocks.zip(gate_blocks).for_each(|((blk, (out_b, kept)), g_b)| {
                    let g_b = self.convolve_block(args, wb, blk * g, g_b, kept);
                    for (i, (out_i, g_i)) in out_b.chunks_mut(2 * n).zip(g_b.chunks(4 * n)).enumerate() {
                        let (h_new, c_new) = out_i.split_at_mut(n);
                        match state {
                            Some(s) => gates_forward(g_i, &args[s][(2 * (blk * g + i) + 1) * n..][..n], h_new, c_new),
                            None => with_scratch(n, |zeros| {
                                zeros.fill(0.0);
                                gates_forward(g_i, zeros, h_new, c_new)
                            }),
                        }
                    }
                });
                // SAFETY: every image's pre-activations were written by `convolve_block`.
                unsafe { gates.set_len(self.batch * 4 * n) };
                // An op instance runs forward once; the pre-activations serve its backward.
                let _ = self.gates.set(gates);
            }
        }
        // SAFETY: every image's output was written above (by `convolve_block`, or by
        // `gates_forward` for both halves of a ConvLSTM state).
        unsafe { out.set_len(total) };
        if self.keep_tiles {
            // An op instance runs forward once; the tiles serve its backward.
            let _ = self.tiles.set(kept);
        }
        Ok((CpuStorage::F32(out), shape))
    }

    /// The gradients of every tensor argument (`None` for untracked inputs).
    fn backward(&self, args: &[&Tensor], res: &Tensor, grad: &Tensor) -> Result<Vec<Option<Tensor>>> {
        let owned: Vec<Tensor> = args.iter().map(|t| t.contiguous()).collect::<Result<_>>()?;
        let guards: Vec<_> = owned.iter().map(|t| t.storage_and_layout()).collect();
        let data: Vec<&[f32]> = guards.iter().map(|(g, l)| storage_f32(g, l, "conv")).collect::<Result<_>>()?;
        values!(out = res, "conv");
        values!(dout = grad, "conv");
        let wb = data[data.len() - 1];
        let (hw, kk, rs) = (self.pixels(), self.kk(), self.k_full + 1);
        let (_, per_out) = self.out_shape();
        let state_arg = match self.kind {
            Kind::Lstm { state, .. } => state,
            Kind::Conv { .. } => None,
        };
        let gates = match self.kind {
            Kind::Lstm { .. } => Some(
                self.gates.get().ok_or_else(|| candle_core::Error::Msg("ConvLSTM backward before forward".into()))?,
            ),
            Kind::Conv { .. } => None,
        };

        // Which arguments need an input gradient, and how to compute it.
        let tensor_args = args.len() - 1;
        let wanted: Vec<bool> = (0..tensor_args).map(|a| args[a].track_op() || state_arg == Some(a)).collect();
        let mut groups = Vec::new();
        let mut col = self.constant_columns();
        for g in &self.groups {
            if let Group::Planes { arg, first, count, .. } = g {
                if wanted[*arg] {
                    groups.push((*arg, *first, *count, col));
                }
                col += count * kk;
            }
        }
        let wanted_channels: usize = groups.iter().map(|g| g.2).sum();
        let input_grad = if groups.is_empty() {
            InputGrad::None
        } else if self.winograd.is_some() {
            InputGrad::Winograd(
                groups.into_iter().map(|(arg, first, count, col)| (arg, first, count, col / kk)).collect(),
            )
        } else if wanted_channels < self.cout {
            InputGrad::Scatter(groups)
        } else {
            let flip = |count: usize, col: usize| {
                let mut f = vec![0f32; count * self.cout * kk];
                for c in 0..count {
                    for o in 0..self.cout {
                        let src = &wb[o * rs + col + c * kk..][..kk];
                        let dst = &mut f[(c * self.cout + o) * kk..][..kk];
                        src.iter().enumerate().for_each(|(t, &v)| dst[kk - 1 - t] = v);
                    }
                }
                f
            };
            InputGrad::Flipped(
                groups.into_iter().map(|(arg, first, count, col)| (arg, first, count, flip(count, col))).collect(),
            )
        };

        // Per run of blocks: kernel-matrix partials and input-gradient slices.
        let g = self.images_per_block();
        let blocks_count = self.batch.div_ceil(g);
        let per_run = blocks_count.div_ceil(PARTIALS).max(1);
        let runs = blocks_count.div_ceil(per_run);
        let partial_len = runs * self.cout * rs;
        let mut partial: Vec<f32> = Vec::with_capacity(partial_len);
        let u_len = self.weights_len() - self.cout * rs;
        let mut partial_u: Vec<f32> = Vec::with_capacity(runs * u_len);
        let mut u_chunks = partial_u.spare_capacity_mut()[..runs * u_len].chunks_mut(u_len.max(1));
        let mut dx: Vec<Option<Vec<f32>>> =
            (0..tensor_args).map(|a| wanted[a].then(|| Vec::with_capacity(args[a].elem_count()))).collect();
        let mut shares: Vec<Uninit> = partial.spare_capacity_mut()[..partial_len]
            .chunks_mut((self.cout * rs).max(1))
            .map(|p| Uninit { partial: p, partial_u: u_chunks.next().unwrap_or_default(), dx: Vec::new() })
            .collect();
        let per_image: Vec<usize> = (0..tensor_args).map(|a| args[a].elem_count() / self.batch.max(1)).collect();
        for (a, buf) in dx.iter_mut().enumerate() {
            match buf {
                Some(buf) => {
                    let len = args[a].elem_count();
                    shares
                        .iter_mut()
                        .zip(buf.spare_capacity_mut()[..len].chunks_mut((per_run * g * per_image[a]).max(1)))
                        .for_each(|(share, chunk)| share.dx.push(Some(chunk)));
                }
                None => shares.iter_mut().for_each(|share| share.dx.push(None)),
            }
        }

        let patch = self.plane_channels() * kk;
        let input_grad = &input_grad;
        shares.into_par_iter().enumerate().try_for_each(|(run, share)| -> Result<()> {
            let (partial, partial_u) = (zeroed(share.partial), zeroed(share.partial_u));
            let mut dx: Vec<Option<&mut [f32]>> = share.dx.into_iter().map(|d| d.map(zeroed)).collect();
            for blk in run * per_run..((run + 1) * per_run).min(blocks_count) {
                let (b0, dy_len) = (blk * g, self.cout * hw);
                let images = g.min(self.batch - b0);
                let local = (blk - run * per_run) * g;
                let dx = dx
                    .iter_mut()
                    .enumerate()
                    .map(|(a, d)| d.as_deref_mut().map(|d| &mut d[local * per_image[a]..][..images * per_image[a]]))
                    .collect();
                let mut im = Block { partial: &mut *partial, partial_u: &mut *partial_u, dx };
                with_scratch(images * dy_len, |dy_buf| -> Result<()> {
                    // The gradient of the convolution outputs of the block's images.
                    let dy: &[f32] = match self.kind {
                        Kind::Conv { relu: false } => &dout[b0 * per_out..][..images * dy_len],
                        Kind::Conv { relu: true } => {
                            let at = b0 * per_out..(b0 + images) * per_out;
                            let (o, d) = (&out[at.clone()], &dout[at]);
                            dy_buf
                                .iter_mut()
                                .zip(o.iter().zip(d))
                                .for_each(|(g, (&o, &d))| *g = if o > 0.0 { d } else { 0.0 });
                            dy_buf
                        }
                        Kind::Lstm { hidden, state } => {
                            let n = hidden * hw;
                            for (i, dy_i) in dy_buf.chunks_mut(dy_len).enumerate() {
                                let b = b0 + i;
                                let pre = &gates.expect("ConvLSTM pre-activations")[b * 4 * n..][..4 * n];
                                let (d_h, d_c) = dout[b * 2 * n..][..2 * n].split_at(n);
                                let c_new = &out[(2 * b + 1) * n..][..n];
                                match state {
                                    Some(s) => {
                                        let c_old = &data[s][(2 * b + 1) * n..][..n];
                                        let dstate = im.dx[s].as_deref_mut().expect("state gradient");
                                        let dc_old = &mut dstate[(2 * i + 1) * n..][..n];
                                        gates_backward(pre, c_old, c_new, d_h, d_c, dy_i, dc_old);
                                    }
                                    None => with_scratch(2 * n, |tmp| {
                                        let (zeros, dc) = tmp.split_at_mut(n);
                                        zeros.fill(0.0);
                                        gates_backward(pre, zeros, c_new, d_h, d_c, dy_i, dc);
                                    }),
                                }
                            }
                            dy_buf
                        }
                    };
                    let kept = self.tiles.get().map(|v| &v[self.kept_len(b0)..][..self.kept_len(images)]);
                    self.block_backward(&data, wb, (b0, images), dy, &mut im, patch, input_grad, kept);
                    Ok(())
                })?;
            }
            Ok(())
        })?;

        // SAFETY: every run of blocks zeroed its chunks of `partial` and of each `dx` buffer
        // (the chunks cover the buffers) before adding gradients to them.
        unsafe {
            partial.set_len(partial_len);
            partial_u.set_len(runs * u_len);
            for (a, d) in dx.iter_mut().enumerate() {
                if let Some(d) = d {
                    d.set_len(args[a].elem_count());
                }
            }
        }
        let dwb = sum_blocks_in_order(&partial, self.cout * rs);
        let mut grads: Vec<Option<Tensor>> = dx
            .into_iter()
            .enumerate()
            .map(|(a, d)| d.map(|d| Tensor::from_vec(d, args[a].shape(), args[a].device())).transpose())
            .collect::<Result<_>>()?;
        let device = args[tensor_args].device();
        grads.push(Some(if self.winograd.is_some() {
            let mut d = dwb;
            d.extend(sum_blocks_in_order(&partial_u, u_len));
            Tensor::from_vec(d, self.weights_len(), device)?
        } else {
            Tensor::from_vec(dwb, (self.cout, rs), device)?
        }));
        Ok(grads)
    }
}

/// How the input gradients of a convolution are computed; each entry is one wanted planes
/// group: (argument, first channel, channels, ...).
enum InputGrad {
    /// No input needs a gradient.
    None,
    /// Patch gradients W_gᵀ·dY scattered back onto the input (col2im), with the group's first
    /// kernel column: the cheaper way when the wanted input channels are fewer than the output
    /// channels.
    Scatter(Vec<(usize, usize, usize, usize)>),
    /// dY convolved with the group's flipped, transposed kernel (`[channels, cout·k·k]`).
    Flipped(Vec<(usize, usize, usize, Vec<f32>)>),
    /// Winograd's transposed products and input-tile adjoints, with the group's first channel
    /// in the transformed kernels.
    Winograd(Vec<(usize, usize, usize, usize)>),
}

/// One run of blocks' share of the backward pass before it is zeroed: its partial sums and
/// its images' input gradients.
struct Uninit<'a> {
    partial: &'a mut [MaybeUninit<f32>],
    partial_u: &'a mut [MaybeUninit<f32>],
    dx: Vec<Option<&'a mut [MaybeUninit<f32>]>>,
}

/// One block's share of the backward pass: its run's kernel-matrix partial (and on the
/// Winograd path the transformed kernels' partial) and its images' input gradients.
struct Block<'a> {
    partial: &'a mut [f32],
    partial_u: &'a mut [f32],
    dx: Vec<Option<&'a mut [f32]>>,
}

impl ConvOp {
    /// The backward pass of the `g` images from image `b0`, from the gradients `dy`
    /// (`[g, cout, h·w]`) of their convolution outputs: bias and kernel gradients added to
    /// `im.partial` and `im.partial_u` (in image order), input gradients into `im.dx`.
    #[allow(clippy::too_many_arguments)]
    fn block_backward(
        &self,
        data: &[&[f32]],
        wb: &[f32],
        (b0, g): (usize, usize),
        dy: &[f32],
        im: &mut Block,
        patch: usize,
        input_grad: &InputGrad,
        kept: Option<&[f32]>,
    ) {
        let (hw, kk, rs, w) = (self.pixels(), self.kk(), self.k_full + 1, self.w);
        let dy_len = self.cout * hw;
        for (i, dy_i) in dy.chunks(dy_len.max(1)).enumerate() {
            for (o, plane) in dy_i.chunks(hw).enumerate() {
                im.partial[o * rs + self.k_full] += fastmath::sum(plane);
            }
            let mut col = 0;
            for group in &self.groups {
                if let Group::Constant { count, values } = group {
                    let v = &values[(b0 + i) * count..][..*count];
                    constant_planes_weight_grad(&mut im.partial[col..], v, dy_i, rs, self.cout, self.h, w, self.k);
                    col += count * kk;
                }
            }
        }
        if let Some(t) = self.winograd {
            let planes: Vec<_> = (0..g).map(|i| self.image_planes(data, b0 + i)).collect();
            let mut targets = Vec::new();
            if let InputGrad::Winograd(groups) = input_grad {
                // Each planes group reads its own argument, so each buffer has one target.
                for &(arg, first, count, channel) in groups {
                    let dst = im.dx[arg].take().expect("input gradient buffer");
                    let per_image = dst.len() / g;
                    targets.push(InputGradient { channel, count, dst, per_image, first });
                }
            }
            let k = self.kernels(wb);
            winograd::backward_block(t, &planes, (self.h, w), k, dy, im.partial_u, &mut targets, kept);
            return;
        }
        let par = self.parallelism(g);
        if patch > 0 {
            let planes: Vec<_> = (0..g).map(|i| self.image_planes(data, b0 + i)).collect();
            for rows in self.row_ranges(g, patch) {
                let span = (rows.1 - rows.0) * w;
                let n = g * span;
                with_scratch(patch * n, |cols| {
                    for (i, p) in planes.iter().enumerate() {
                        self.image_cols(p, rows.0, rows.1, &mut cols[i * span..], n);
                    }
                    self.dy_matrix(dy, g, rows, |lhs| {
                        let rhs = Mat { data: cols, rs: 1, cs: n };
                        let dw = &mut im.partial[self.constant_columns()..];
                        gemm_with(self.cout, patch, n, dw, rs, true, lhs, rhs, par);
                    });
                });
            }
        }
        match input_grad {
            // (The Winograd path returned above.)
            InputGrad::None | InputGrad::Winograd(_) => {}
            InputGrad::Scatter(groups) => {
                // Per group: the patch gradients W_gᵀ·dY, scattered back onto the input planes.
                let dpatch = groups.iter().map(|g| g.2).max().unwrap_or(0) * kk;
                for rows in self.row_ranges(g, dpatch) {
                    let span = (rows.1 - rows.0) * w;
                    let n = g * span;
                    with_scratch(dpatch * n, |scratch| {
                        self.dy_matrix(dy, g, rows, |rhs| {
                            for &(arg, first, count, col) in groups {
                                let lhs = Mat { data: &wb[col..], rs: 1, cs: rs };
                                gemm_with(count * kk, n, self.cout, scratch, n, false, lhs, rhs, par);
                                let dst = im.dx[arg].as_deref_mut().expect("input gradient buffer");
                                let per_image = dst.len() / g;
                                for i in 0..g {
                                    let planes = &mut dst[i * per_image + first * hw..][..count * hw];
                                    col2im_rows(
                                        &scratch[i * span..],
                                        n,
                                        count,
                                        self.h,
                                        w,
                                        self.k,
                                        rows.0,
                                        rows.1,
                                        planes,
                                    );
                                }
                            }
                        });
                    });
                }
            }
            InputGrad::Flipped(groups) => {
                // dY convolved with each group's flipped, transposed kernel.
                let dpatch = self.cout * kk;
                for rows in self.row_ranges(g, dpatch) {
                    let span = (rows.1 - rows.0) * w;
                    let n = g * span;
                    with_scratch(dpatch * n, |scratch| {
                        for (i, dy_i) in dy.chunks(dy_len).enumerate() {
                            im2col_rows(
                                dy_i,
                                self.cout,
                                self.h,
                                w,
                                self.k,
                                rows.0,
                                rows.1,
                                &mut scratch[i * span..],
                                n,
                            );
                        }
                        for (arg, first, count, f) in groups {
                            let dst = im.dx[*arg].as_deref_mut().expect("input gradient buffer");
                            let per_image = dst.len() / g;
                            let lhs = Mat { data: f, rs: dpatch, cs: 1 };
                            let rhs = Mat { data: scratch, rs: n, cs: 1 };
                            let planes = &mut dst[first * hw..];
                            self.multiply_into_images(g, (*count, dpatch), lhs, rhs, planes, per_image, rows);
                        }
                    });
                }
            }
        }
    }

    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Conv { .. } => "conv2d-same",
            Kind::Lstm { .. } => "convlstm-step",
        }
    }
}

impl CustomOp1 for ConvOp {
    fn name(&self) -> &'static str {
        ConvOp::name(self)
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        self.check(&[l.dims()])?;
        self.forward(&[cpu_f32(s, l, "conv")?])
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(self.backward(&[arg], res, grad)?.pop().flatten())
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        ConvOp::name(self)
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        self.check(&[l1.dims(), l2.dims()])?;
        self.forward(&[cpu_f32(s1, l1, "conv")?, cpu_f32(s2, l2, "conv")?])
    }

    fn bwd(&self, a1: &Tensor, a2: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let mut g = self.backward(&[a1, a2], res, grad)?.into_iter();
        Ok((g.next().flatten(), g.next().flatten()))
    }
}

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        ConvOp::name(self)
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.check(&[l1.dims(), l2.dims(), l3.dims()])?;
        self.forward(&[cpu_f32(s1, l1, "conv")?, cpu_f32(s2, l2, "conv")?, cpu_f32(s3, l3, "conv")?])
    }

    fn bwd(
        &self,
        a1: &Tensor,
        a2: &Tensor,
        a3: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let mut g = self.backward(&[a1, a2, a3], res, grad)?.into_iter();
        Ok((g.next().flatten(), g.next().flatten(), g.next().flatten()))
    }
}

/// Runs a convolution (`lstm = None`) or a ConvLSTM step (`lstm = Some((hidden, state))`)
/// over the channel groups `inputs` with the kernel matrix `wb` (`[cout, in·k·k + 1]`).
fn run(
    weights: &ConvWeights,
    inputs: &[Channels],
    lstm: Option<(usize, &ConvLstmState)>,
    relu: bool,
) -> Result<Tensor> {
    let (wb, k, in_ch) = (weights.matrix(), weights.k(), weights.in_channels());
    if !path::fast(wb) {
        return composed::run(wb, k, in_ch, inputs, lstm, relu);
    }
    let mut args: Vec<Tensor> = Vec::new();
    let mut groups = Vec::new();
    let mut image: Option<(usize, usize, usize)> = None;
    let mut push_planes = |t: &Tensor, count: usize, args: &mut Vec<Tensor>, groups: &mut Vec<Group>| -> Result<()> {
        let (b, total, h, w) = t.dims4()?;
        match image {
            Some(i) if i != (b, h, w) => {
                candle_core::bail!("conv inputs of different sizes: {:?} and {:?}", i, (b, h, w))
            }
            _ => image = Some((b, h, w)),
        }
        groups.push(Group::Planes { arg: args.len(), first: 0, count, total });
        args.push(t.contiguous()?);
        Ok(())
    };
    let mut constants = Vec::new();
    for input in inputs {
        match input {
            Channels::All(t) => push_planes(t, t.dims4()?.1, &mut args, &mut groups)?,
            Channels::Hidden(s) => {
                let t =
                    s.0.as_ref()
                        .ok_or_else(|| candle_core::Error::Msg("Channels::Hidden of a zero ConvLSTM state".into()))?;
                push_planes(t, t.dims4()?.1 / 2, &mut args, &mut groups)?
            }
            Channels::Constant(v) => {
                if !groups.is_empty() {
                    candle_core::bail!("constant channel groups must come before the others");
                }
                let (b, count) = v.dims2()?;
                constants.push((b, count));
                groups.push(Group::Constant {
                    count,
                    values: v.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1()?,
                });
            }
        }
    }
    let kind = match lstm {
        None => Kind::Conv { relu },
        Some((hidden, ConvLstmState(Some(state)))) => {
            push_planes(state, hidden, &mut args, &mut groups)?;
            Kind::Lstm { hidden, state: Some(args.len() - 1) }
        }
        Some((hidden, ConvLstmState(None))) => Kind::Lstm { hidden, state: None },
    };
    let Some((batch, h, w)) = image else { candle_core::bail!("a convolution needs an image input") };
    if let Some(&(b, _)) = constants.iter().find(|(b, _)| *b != batch) {
        candle_core::bail!("constant planes for {b} images, the batch has {batch}");
    }
    let skipped = match kind {
        Kind::Lstm { hidden, state: None } => hidden,
        _ => 0,
    };
    let channels = groups.iter().map(Group::count).sum::<usize>() + skipped;
    if channels != in_ch {
        candle_core::bail!("the inputs have {channels} channels, the layer takes {in_ch}");
    }
    let cout = wb.dims2()?.0;
    let plane_channels = channels - skipped - constants.iter().map(|c| c.1).sum::<usize>();
    let transform = winograd_for(k, (h, w), plane_channels, cout);
    let wb = match transform {
        Some(t) => weights.winograd(t)?.clone(),
        None => wb.contiguous()?,
    };
    let op = ConvOp {
        groups,
        kind,
        k,
        cout,
        batch,
        h,
        w,
        k_full: in_ch * k * k,
        gates: OnceLock::new(),
        winograd: transform,
        keep_tiles: transform.is_some_and(|t| t.r == 3) && wb.track_op(),
        tiles: OnceLock::new(),
    };
    match args.as_slice() {
        [] => wb.apply_op1(op),
        [a] => a.apply_op2(&wb, op),
        [a, b] => a.apply_op3(b, &wb, op),
        _ => candle_core::bail!("a layer takes at most two tensor inputs besides its own state, got {}", args.len()),
    }
}

/// A stride-1 convolution with "same" zero padding (k/2) and a bias, PyTorch's
/// `F.conv2d(x, weight, bias, padding=k//2)`: `x` `[B, Cin, H, W]`, `weight`
/// `[Cout, Cin, k, k]` (k odd), `bias` `[Cout]` → `[B, Cout, H, W]`. Gradients flow to all
/// three arguments.
pub fn conv2d_same(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (cout, _, k, k2) = weight.dims4()?;
    if k != k2 || k % 2 == 0 || bias.dims() != [cout] {
        candle_core::bail!(
            "conv2d_same: weight {:?} and bias {:?} (odd square kernel, [out] bias)",
            weight.dims(),
            bias.dims()
        );
    }
    run(&ConvWeights::new(weight, bias)?, &[Channels::All(x)], None, false)
}

/// A convolution with `weights` over the concatenation of `inputs`, ReLU after it if `relu`:
/// `[B, in, H, W]` in all → `[B, out, H, W]`.
pub fn conv2d(weights: &ConvWeights, inputs: &[Channels], relu: bool) -> Result<Tensor> {
    run(weights, inputs, None, relu)
}

/// One ConvLSTM step: the convolution with `weights` (`4·hidden` outputs) over the
/// concatenation of `inputs` and h, then the gate update (gates i, f, o, g). Returns the new
/// state; its h is the step's output. Besides constant groups, `inputs` may hold one tensor
/// group (two from the zero state).
pub fn conv_lstm_step(
    weights: &ConvWeights,
    hidden: usize,
    inputs: &[Channels],
    state: &ConvLstmState,
) -> Result<ConvLstmState> {
    Ok(ConvLstmState(Some(run(weights, inputs, Some((hidden, state)), false)?)))
}
