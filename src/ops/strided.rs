//! Strided and transposed convolutions ([`conv2d_strided`], [`conv_transpose2d`]): on f32 CPU
//! tensors one custom op with its own backward pass (candle's CPU `conv_transpose2d` is slow,
//! and its `conv2d` backward uses it for the input gradient), elsewhere candle's own.
//!
//! Both layers are one linear map between a "large" side L (`cl` channels, `hl × wl`) and a
//! "small" side S (`cs` channels, `hs × ws`) with the kernel matrix `Wm` `[cs, cl·k·k]`:
//! `S = Wm · im2col(L)`, where `im2col(L)[(c, ky, kx), (i, j)] = L[c, i·s + ky − p, j·s + kx − p]`
//! (zero outside the image). Call that map "down" and its adjoint `col2im(Wmᵀ · S)` "up".
//! Then, with the weight gradient `G(S, L) = S · im2col(L)ᵀ`:
//!
//! - strided conv (weight `[out, in, k, k]` = `Wm`, L = input): y = down(x) + b,
//!   dx = up(dy), dW = G(dy, x);
//! - transposed conv (weight `[in, out, k, k]` = `Wm`, S = input): y = up(x) + b,
//!   dx = down(dy), dW = G(x, dy);
//!
//! and d bias = Σ dy. Images are processed in chunks of consecutive images (one matrix
//! multiply per chunk, its columns the chunk's pixels), chunks in parallel with rayon. The
//! weight and bias gradients are summed in a fixed order that depends only on the batch and
//! the layer's sizes (fixed groups of consecutive images, each summed in image order, then the
//! groups in order), never on the thread count. A layer that is a fully connected map (a
//! one-pixel small side, such as DCGAN's 4×4 bottleneck) is instead one product over the whole
//! batch, split over output blocks. im2col and col2im go through zero-bordered copies of
//! each channel plane, so that their inner loops are regular strided copies with no border
//! tests (stride-2 rows four values at a time).

use super::gemm::{gemm_into, gemm_with, sum_blocks_in_order, with_scratch, Mat};
use super::path;
use super::storage::{cpu_f32, values};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;

/// The size arguments of a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ConvShape {
    /// Input channels.
    pub in_ch: usize,
    /// Output channels.
    pub out_ch: usize,
    /// Square kernel side.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
    /// Transposed convolutions only: extra output rows and columns at the bottom and right
    /// (PyTorch's `output_padding`, less than the stride); 0 for a strided convolution.
    pub output_padding: usize,
}

impl ConvShape {
    /// The output side of a strided convolution on an input side `h`:
    /// `(h + 2·padding − k) / stride + 1`.
    pub fn strided_side(&self, h: usize) -> Result<usize> {
        if self.stride == 0 || h + 2 * self.padding < self.k {
            candle_core::bail!("conv {self:?}: input side {h} (with padding) is smaller than the kernel, or stride 0");
        }
        Ok((h + 2 * self.padding - self.k) / self.stride + 1)
    }

    /// The output side of a transposed convolution on an input side `h`:
    /// `(h − 1)·stride − 2·padding + k + output_padding`.
    pub fn transposed_side(&self, h: usize) -> Result<usize> {
        let full = h.saturating_sub(1) * self.stride + self.k + self.output_padding;
        if h == 0 || self.stride == 0 || full <= 2 * self.padding {
            candle_core::bail!("transposed conv {self:?}: no output for input side {h}");
        }
        Ok(full - 2 * self.padding)
    }
}

/// Patch-matrix values (per thread) up to which consecutive images share one multiply.
const CHUNK_BUDGET: usize = 1 << 20;
/// A batch is split into at least this many chunks (when it has that many images).
const MIN_CHUNKS: usize = 16;
/// Values of the per-group weight-gradient partials, all groups together, to aim for.
const PARTIAL_BUDGET: usize = 1 << 22;

/// The sizes of a strided convolution between the large side L and the small side S.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Geometry {
    cs: usize,
    cl: usize,
    k: usize,
    stride: usize,
    pad: usize,
    hs: usize,
    ws: usize,
    hl: usize,
    wl: usize,
}

impl Geometry {
    /// Pixels of a small-side plane.
    fn ps(&self) -> usize {
        self.hs * self.ws
    }

    /// Pixels of a large-side plane.
    fn pl(&self) -> usize {
        self.hl * self.wl
    }

    /// Rows of the patch matrix, cl·k·k.
    fn patch(&self) -> usize {
        self.cl * self.k * self.k
    }

    /// Writes the patch matrix of the `g` large-side images `l` (`[g, cl, hl·wl]`) into `cols`
    /// (`[cl·k·k, g·hs·ws]`, image b's columns from b·hs·ws), zeros where it reads padding.
    fn im2col(&self, l: &[f32], g: usize, cols: &mut [f32]) {
        let (hp, wp) = self.padded();
        // The slack lets the last plane's row gathers read past its end.
        with_scratch(g * hp * wp + GATHER_SLACK, |planes| im2col_padded(self, l, g, planes, cols));
    }

    /// The sides of a large-side plane with its padding: every tap of every small-side
    /// position reads inside it.
    fn padded(&self) -> (usize, usize) {
        let side = |n: usize, size: usize| (size + 2 * self.pad).max((n - 1) * self.stride + self.k);
        (side(self.hs, self.hl), side(self.ws, self.wl))
    }

    /// The adjoint of [`Geometry::im2col`]: the `g` large-side images `l` (`[g, cl, hl·wl]`,
    /// overwritten) whose values are the sums of the entries of `cols` (`[cl·k·k, g·hs·ws]`)
    /// that im2col reads from them.
    fn col2im(&self, cols: &[f32], g: usize, l: &mut [f32]) {
        let (hp, wp) = self.padded();
        with_scratch(g * hp * wp + GATHER_SLACK, |planes| col2im_padded(self, cols, g, planes, l));
    }

    /// Lays `g` small-side images (`[g, cs, ps]`) out as the matrix `[cs, g·ps]` into `dst`.
    fn gather(&self, src: &[f32], g: usize, dst: &mut [f32]) {
        let (c, p) = (self.cs, self.ps());
        for b in 0..g {
            for ch in 0..c {
                dst[(ch * g + b) * p..][..p].copy_from_slice(&src[(b * c + ch) * p..][..p]);
            }
        }
    }

    /// Runs `f` on the small-side images `s` (`[g, cs, ps]`) as the matrix `[cs, g·ps]`.
    fn as_matrix<R>(&self, s: &[f32], g: usize, f: impl FnOnce(&[f32]) -> R) -> R {
        if g == 1 {
            return f(s);
        }
        with_scratch(self.cs * g * self.ps(), |m| {
            self.gather(s, g, m);
            f(m)
        })
    }

    /// down: the small-side images `out` (`[g, cs, ps]`, overwritten) of the `g` large-side
    /// images `l`.
    fn down(&self, wm: &[f32], l: &[f32], g: usize, out: &mut [f32]) {
        let (ps, patch, n) = (self.ps(), self.patch(), g * self.ps());
        with_scratch(patch * n, |cols| {
            self.im2col(l, g, cols);
            let (lhs, rhs) = (Mat { data: wm, rs: patch, cs: 1 }, Mat { data: cols, rs: n, cs: 1 });
            if g == 1 {
                gemm_into(self.cs, n, patch, out, n, false, lhs, rhs);
                return;
            }
            with_scratch(self.cs * n, |res| {
                gemm_into(self.cs, n, patch, res, n, false, lhs, rhs);
                for b in 0..g {
                    for ch in 0..self.cs {
                        out[(b * self.cs + ch) * ps..][..ps].copy_from_slice(&res[(ch * g + b) * ps..][..ps]);
                    }
                }
            });
        });
    }

    /// up: the large-side images `out` (`[g, cl, pl]`, overwritten) of the `g` small-side
    /// images `s`.
    fn up(&self, wm: &[f32], s: &[f32], g: usize, out: &mut [f32]) {
        let (patch, n) = (self.patch(), g * self.ps());
        with_scratch(patch * n, |cols| {
            self.as_matrix(s, g, |sm| {
                let lhs = Mat { data: wm, rs: 1, cs: patch };
                gemm_into(patch, n, self.cs, cols, n, false, lhs, Mat { data: sm, rs: n, cs: 1 });
            });
            self.col2im(cols, g, out);
        });
    }

    /// Adds G(s, l)ᵀ = im2col(L) · Sᵀ of `g` image pairs to `dwmt` (`[cl·k·k, cs]`, the
    /// kernel-matrix gradient transposed: gemm then packs the small side S, not the patches).
    fn weight_grad_transposed(&self, s: &[f32], l: &[f32], g: usize, dwmt: &mut [f32]) {
        let (patch, n) = (self.patch(), g * self.ps());
        with_scratch(patch * n, |cols| {
            self.im2col(l, g, cols);
            self.as_matrix(s, g, |sm| {
                let (lhs, rhs) = (Mat { data: cols, rs: n, cs: 1 }, Mat { data: sm, rs: 1, cs: n });
                gemm_into(patch, self.cs, n, dwmt, self.cs, true, lhs, rhs);
            });
        });
    }

    /// Whether the layer is a fully connected map: a one-pixel small side whose one patch is
    /// the whole large-side image, unpadded (DCGAN's 4×4 bottleneck, both ways). Then
    /// im2col(L) is the large-side images as columns, and the batch is one matrix product.
    fn is_dense(&self) -> bool {
        (self.hs, self.ws, self.pad) == (1, 1, 0) && (self.hl, self.wl) == (self.k, self.k)
    }

    /// Images per patch matrix: as many as fit [`CHUNK_BUDGET`], at most `limit`.
    fn images_per_matrix(&self, limit: usize) -> usize {
        (CHUNK_BUDGET / (self.patch() * self.ps()).max(1)).clamp(1, limit.max(1))
    }
}

/// A strided (`transposed = false`) or transposed convolution of a batch, on (input, weight,
/// bias).
struct StridedOp {
    geo: Geometry,
    transposed: bool,
    batch: usize,
}

impl StridedOp {
    /// (channels, pixels) of an input image and of an output image.
    fn sides(&self) -> ((usize, usize), (usize, usize)) {
        let (s, l) = ((self.geo.cs, self.geo.ps()), (self.geo.cl, self.geo.pl()));
        if self.transposed {
            (s, l)
        } else {
            (l, s)
        }
    }

    /// The output's shape.
    fn out_shape(&self) -> Shape {
        let g = self.geo;
        if self.transposed {
            Shape::from((self.batch, g.cl, g.hl, g.wl))
        } else {
            Shape::from((self.batch, g.cs, g.hs, g.ws))
        }
    }

    /// Images per parallel chunk.
    fn chunk(&self) -> usize {
        self.geo.images_per_matrix(self.batch.div_ceil(MIN_CHUNKS))
    }

    /// Applies the layer's linear map forwards (`adjoint = false`: down for a strided conv,
    /// up for a transposed one) or its adjoint to every image of `x` (`[batch, ...]`).
    fn apply(&self, wm: &[f32], x: &[f32], adjoint: bool) -> Vec<f32> {
        let ((ci, pi), (co, po)) = if adjoint { (self.sides().1, self.sides().0) } else { self.sides() };
        let mut out = vec![0f32; self.batch * co * po];
        let up = self.transposed != adjoint;
        if self.geo.is_dense() {
            self.dense_apply(wm, x, up, &mut out);
            return out;
        }
        let g = self.chunk();
        out.par_chunks_mut((g * co * po).max(1)).zip(x.par_chunks((g * ci * pi).max(1))).for_each(|(o, xi)| {
            let n = xi.len() / (ci * pi).max(1);
            if up {
                self.geo.up(wm, xi, n, o)
            } else {
                self.geo.down(wm, xi, n, o)
            }
        });
        out
    }

    /// [`StridedOp::apply`] of a dense layer ([`Geometry::is_dense`]): with the small side S
    /// `[batch, cs]` and the large side L `[batch, cl·k·k]` as matrices, `up` is L = S · Wm and
    /// down is S = L · Wmᵀ, one product over the batch split over output blocks by gemm.
    fn dense_apply(&self, wm: &[f32], x: &[f32], up: bool, out: &mut [f32]) {
        let (b, cs, patch) = (self.batch, self.geo.cs, self.geo.patch());
        let par = Parallelism::Rayon(0);
        if up {
            let (lhs, rhs) = (Mat { data: x, rs: cs, cs: 1 }, Mat { data: wm, rs: patch, cs: 1 });
            gemm_with(b, patch, cs, out, patch, false, lhs, rhs, par);
        } else {
            let (lhs, rhs) = (Mat { data: x, rs: patch, cs: 1 }, Mat { data: wm, rs: 1, cs: patch });
            gemm_with(b, cs, patch, out, cs, false, lhs, rhs, par);
        }
    }

    /// [`StridedOp::param_grads`] of a dense layer: the kernel-matrix gradient Sᵀ · L, one
    /// product over the whole batch split over output blocks by gemm, and the bias gradient
    /// summed in image order.
    fn dense_param_grads(&self, x: &[f32], dy: &[f32]) -> Vec<f32> {
        let (cs, patch) = (self.geo.cs, self.geo.patch());
        let (s, l) = if self.transposed { (x, dy) } else { (dy, x) };
        let (co, po) = self.sides().1;
        let mut all = vec![0f32; cs * patch + co];
        let (dw, db) = all.split_at_mut(cs * patch);
        let (lhs, rhs) = (Mat { data: s, rs: 1, cs }, Mat { data: l, rs: patch, cs: 1 });
        gemm_with(cs, patch, self.batch, dw, patch, false, lhs, rhs, Parallelism::Rayon(0));
        for (plane, d) in dy.chunks(po.max(1)).zip((0..co).cycle()) {
            db[d] += plane.iter().sum::<f32>();
        }
        all
    }

    /// The kernel-matrix and bias gradients `[cs·cl·k·k + out]` from the input `x` and the
    /// output gradient `dy`, summed over fixed groups of consecutive images in image order,
    /// then over the groups in order (the kernel matrix transposed until the end).
    fn param_grads(&self, x: &[f32], dy: &[f32]) -> Vec<f32> {
        if self.geo.is_dense() {
            return self.dense_param_grads(x, dy);
        }
        let geo = self.geo;
        let ((ci, pi), (co, po)) = self.sides();
        let wlen = geo.cs * geo.patch();
        let len = wlen + co;
        let groups = (PARTIAL_BUDGET / len).clamp(1, MIN_CHUNKS).min(self.batch.max(1));
        let per_group = self.batch.div_ceil(groups).max(1);
        let step = geo.images_per_matrix(per_group);
        let mut partials = vec![0f32; groups * len];
        partials.par_chunks_mut(len).enumerate().for_each(|(grp, part)| {
            let (dw, db) = part.split_at_mut(wlen);
            let end = ((grp + 1) * per_group).min(self.batch);
            let mut b0 = grp * per_group;
            while b0 < end {
                let n = step.min(end - b0);
                let xs = &x[b0 * ci * pi..][..n * ci * pi];
                let dys = &dy[b0 * co * po..][..n * co * po];
                if self.transposed {
                    geo.weight_grad_transposed(xs, dys, n, dw)
                } else {
                    geo.weight_grad_transposed(dys, xs, n, dw)
                }
                for (plane, d) in dys.chunks(po.max(1)).zip((0..co).cycle()) {
                    db[d] += plane.iter().sum::<f32>();
                }
                b0 += n;
            }
        });
        let mut sums = sum_blocks_in_order(&partials, len);
        let dwmt = sums[..wlen].to_vec();
        for (r, row) in sums[..wlen].chunks_mut(geo.patch()).enumerate() {
            row.iter_mut().zip(dwmt[r..].iter().step_by(geo.cs)).for_each(|(v, &t)| *v = t);
        }
        sums
    }

    /// Checks the three arguments' dimensions.
    fn check(&self, x: &[usize], w: &[usize], b: &[usize]) -> Result<()> {
        let g = self.geo;
        let ((ci, _), (co, _)) = self.sides();
        let (hi, wi) = if self.transposed { (g.hs, g.ws) } else { (g.hl, g.wl) };
        if x != [self.batch, ci, hi, wi] || w != [g.cs, g.cl, g.k, g.k] || b != [co] {
            candle_core::bail!("{}: input {x:?}, weight {w:?}, bias {b:?} do not fit the layer", self.name());
        }
        Ok(())
    }

    fn name(&self) -> &'static str {
        if self.transposed {
            "conv-transpose2d"
        } else {
            "conv2d-strided"
        }
    }
}

impl CustomOp3 for StridedOp {
    fn name(&self) -> &'static str {
        StridedOp::name(self)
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
        self.check(l1.dims(), l2.dims(), l3.dims())?;
        let (x, wm, bias) =
            (cpu_f32(s1, l1, "strided conv")?, cpu_f32(s2, l2, "strided conv")?, cpu_f32(s3, l3, "strided conv")?);
        let mut y = self.apply(wm, x, false);
        let po = self.sides().1 .1.max(1);
        // One task per output image: planes can be as small as one pixel.
        y.par_chunks_mut(po * bias.len()).for_each(|image| {
            for (plane, &b) in image.chunks_mut(po).zip(bias) {
                plane.iter_mut().for_each(|v| *v += b);
            }
        });
        Ok((CpuStorage::F32(y), self.out_shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        values!(dy = grad, "strided conv");
        values!(wm = w, "strided conv");
        values!(xv = x, "strided conv");
        let dx =
            if x.track_op() { Some(Tensor::from_vec(self.apply(wm, dy, true), x.shape(), x.device())?) } else { None };
        let (dw, db) = if w.track_op() || b.track_op() {
            let mut all = self.param_grads(xv, dy);
            let db = all.split_off(w.elem_count());
            (Some(Tensor::from_vec(all, w.shape(), w.device())?), Some(Tensor::from_vec(db, b.shape(), b.device())?))
        } else {
            (None, None)
        };
        Ok((dx, dw, db))
    }
}

/// PyTorch's `F.conv2d(x, weight, bias, stride, padding)`: `x` `[B, in, H, W]`, `weight`
/// `[out, in, k, k]`, `bias` `[out]` → `[B, out, H', W']` with H' = (H + 2·padding − k) /
/// stride + 1. The custom op on f32 CPU tensors ([`path::fast`]), candle's `conv2d` elsewhere.
pub fn conv2d_strided(x: &Tensor, weight: &Tensor, bias: &Tensor, shape: ConvShape) -> Result<Tensor> {
    if path::fast(x) {
        return run(x, weight, bias, shape, false);
    }
    add_channel_bias(x.conv2d(weight, shape.padding, shape.stride, 1, 1)?, bias)
}

/// PyTorch's `F.conv_transpose2d(x, weight, bias, stride, padding, output_padding)`: `x`
/// `[B, in, H, W]`, `weight` `[in, out, k, k]`, `bias` `[out]` → `[B, out, H', W']` with
/// H' = (H − 1)·stride − 2·padding + k + output_padding. The custom op on f32 CPU tensors,
/// candle's `conv_transpose2d` elsewhere.
pub fn conv_transpose2d(x: &Tensor, weight: &Tensor, bias: &Tensor, shape: ConvShape) -> Result<Tensor> {
    if path::fast(x) {
        return run(x, weight, bias, shape, true);
    }
    let s = shape;
    add_channel_bias(x.conv_transpose2d(weight, s.padding, s.output_padding, s.stride, 1)?, bias)
}

/// Adds a per-channel bias `[C]` to `[B, C, H, W]`.
fn add_channel_bias(y: Tensor, bias: &Tensor) -> Result<Tensor> {
    let c = bias.dims1()?;
    y.broadcast_add(&bias.reshape((1, c, 1, 1))?)
}

/// Runs the op on (x, weight, bias) of a layer with sizes `shape` (`transposed`: PyTorch's
/// `conv_transpose2d`, else `conv2d`), f32 CPU tensors.
fn run(x: &Tensor, weight: &Tensor, bias: &Tensor, shape: ConvShape, transposed: bool) -> Result<Tensor> {
    let (batch, _, h, w) = x.dims4()?;
    let ConvShape { in_ch, out_ch, k, stride, padding, .. } = shape;
    let geo = if transposed {
        let (hl, wl) = (shape.transposed_side(h)?, shape.transposed_side(w)?);
        Geometry { cs: in_ch, cl: out_ch, k, stride, pad: padding, hs: h, ws: w, hl, wl }
    } else {
        let (hs, ws) = (shape.strided_side(h)?, shape.strided_side(w)?);
        Geometry { cs: out_ch, cl: in_ch, k, stride, pad: padding, hs, ws, hl: h, wl: w }
    };
    let op = StridedOp { geo, transposed, batch };
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, op)
}

/// Values past the last padded plane that the last rows' gathers and scatters may touch
/// (their stride-2 rows span 2·ws values from the tap's column).
const GATHER_SLACK: usize = 16;

crate::ops::fastmath::multiversion! {
    /// [`Geometry::im2col`] of `g` images through `planes` (`g·hp·wp + GATHER_SLACK` values,
    /// hp × wp from [`Geometry::padded`]): channel by channel, each image's plane is copied
    /// into the middle of a zero-bordered plane, then each patch row is written from left to
    /// right by regular strided gathers from those planes, with no border tests.
    fn im2col_padded(geo: &Geometry, l: &[f32], g: usize, planes: &mut [f32], cols: &mut [f32]) => im2col_padded_kernel
}

#[inline(always)]
fn im2col_padded_kernel(geo: &Geometry, l: &[f32], g: usize, planes: &mut [f32], cols: &mut [f32]) {
    let (s, p, ws, pl) = (geo.stride, geo.pad, geo.ws, geo.pl());
    let (hp, wp) = geo.padded();
    let image = geo.cl * pl;
    planes.fill(0.0);
    for c in 0..geo.cl {
        for b in 0..g {
            let (src, plane) = (&l[b * image + c * pl..][..pl], &mut planes[b * hp * wp..]);
            for (y, row) in src.chunks_exact(geo.wl).enumerate() {
                plane[(y + p) * wp + p..][..geo.wl].copy_from_slice(row);
            }
        }
        for_each_patch_row(geo, g, c, |col, at| gather_row(&planes[at..], &mut cols[col..][..ws], s));
    }
}

crate::ops::fastmath::multiversion! {
    /// [`Geometry::col2im`] of `g` images through `planes` (as for [`im2col_padded`]):
    /// channel by channel, each patch row is added onto zeroed padded planes by regular
    /// strided scatters, in the order of the rows, then the planes' middles are copied out.
    fn col2im_padded(geo: &Geometry, cols: &[f32], g: usize, planes: &mut [f32], l: &mut [f32]) => col2im_padded_kernel
}

#[inline(always)]
fn col2im_padded_kernel(geo: &Geometry, cols: &[f32], g: usize, planes: &mut [f32], l: &mut [f32]) {
    let (s, p, ws, pl) = (geo.stride, geo.pad, geo.ws, geo.pl());
    let (hp, wp) = geo.padded();
    let image = geo.cl * pl;
    for c in 0..geo.cl {
        planes.fill(0.0);
        for_each_patch_row(geo, g, c, |col, at| scatter_add_row(&cols[col..][..ws], &mut planes[at..], s));
        for b in 0..g {
            let (dst, plane) = (&mut l[b * image + c * pl..][..pl], &planes[b * hp * wp..]);
            for (y, row) in dst.chunks_exact_mut(geo.wl).enumerate() {
                row.copy_from_slice(&plane[(y + p) * wp + p..][..geo.wl]);
            }
        }
    }
}

/// Calls `f(col, at)` for every small-side image row of every patch row of channel `c`, for
/// the `g` images of a chunk: `col` is the row's first index in the patch matrix
/// (`[cl·k·k, g·hs·ws]`), `at` the index in the chunk's padded planes of the value its first
/// column reads (its others follow `stride` apart).
#[inline(always)]
fn for_each_patch_row(geo: &Geometry, g: usize, c: usize, mut f: impl FnMut(usize, usize)) {
    let (k, s, hs, ws) = (geo.k, geo.stride, geo.hs, geo.ws);
    let ((hp, wp), n) = (geo.padded(), g * geo.ps());
    for ky in 0..k {
        for kx in 0..k {
            let row = ((c * k + ky) * k + kx) * n;
            for b in 0..g {
                for i in 0..hs {
                    f(row + (b * hs + i) * ws, b * hp * wp + (i * s + ky) * wp + kx);
                }
            }
        }
    }
}

/// `dst[j] = src[j·step]` for every j.
#[inline(always)]
fn gather_row(src: &[f32], dst: &mut [f32], step: usize) {
    match step {
        1 => dst.copy_from_slice(&src[..dst.len()]),
        2 => gather_every_second(&src[..2 * dst.len()], dst),
        _ => dst.iter_mut().zip(src.iter().step_by(step)).for_each(|(d, &v)| *d = v),
    }
}

/// `dst[j] = src[2j]` for every j (`src` holds 2·`dst.len()` values): four at a time from
/// two vector loads and one shuffle.
#[inline(always)]
fn gather_every_second(src: &[f32], dst: &mut [f32]) {
    assert!(src.len() >= 2 * dst.len());
    let mut j = 0;
    #[cfg(target_arch = "x86_64")]
    while j + 4 <= dst.len() {
        use std::arch::x86_64::{_mm_loadu_ps, _mm_shuffle_ps, _mm_storeu_ps};
        // SAFETY: SSE is part of x86_64; the loads read src[2j .. 2j + 8) and the store writes
        // dst[j .. j + 4), inside the slices since j + 4 ≤ dst.len() and src.len() ≥ 2·dst.len().
        unsafe {
            let (a, b) = (_mm_loadu_ps(src.as_ptr().add(2 * j)), _mm_loadu_ps(src.as_ptr().add(2 * j + 4)));
            _mm_storeu_ps(dst.as_mut_ptr().add(j), _mm_shuffle_ps::<0b10_00_10_00>(a, b));
        }
        j += 4;
    }
    for (d, &v) in dst[j..].iter_mut().zip(src[2 * j..].iter().step_by(2)) {
        *d = v;
    }
}

/// `dst[j·step] += src[j]` for every j.
#[inline(always)]
fn scatter_add_row(src: &[f32], dst: &mut [f32], step: usize) {
    match step {
        1 => dst[..src.len()].iter_mut().zip(src).for_each(|(d, &v)| *d += v),
        2 => scatter_add_every_second(src, &mut dst[..2 * src.len()]),
        _ => dst.iter_mut().step_by(step).zip(src).for_each(|(d, &v)| *d += v),
    }
}

/// `dst[2j] += src[j]` for every j (`dst` holds 2·`src.len()` values): four at a time, the
/// values interleaved with zeros and added to two vectors (which leaves the odd entries as
/// they are).
#[inline(always)]
fn scatter_add_every_second(src: &[f32], dst: &mut [f32]) {
    assert!(dst.len() >= 2 * src.len());
    let mut j = 0;
    #[cfg(target_arch = "x86_64")]
    while j + 4 <= src.len() {
        use std::arch::x86_64::{
            _mm_add_ps, _mm_loadu_ps, _mm_setzero_ps, _mm_storeu_ps, _mm_unpackhi_ps, _mm_unpacklo_ps,
        };
        // SAFETY: SSE is part of x86_64; the load reads src[j .. j + 4) and the loads and
        // stores of dst touch dst[2j .. 2j + 8), inside the slices since j + 4 ≤ src.len() and
        // dst.len() ≥ 2·src.len().
        unsafe {
            let (v, zero) = (_mm_loadu_ps(src.as_ptr().add(j)), _mm_setzero_ps());
            let (lo, hi) = (dst.as_mut_ptr().add(2 * j), dst.as_mut_ptr().add(2 * j + 4));
            _mm_storeu_ps(lo, _mm_add_ps(_mm_loadu_ps(lo), _mm_unpacklo_ps(v, zero)));
            _mm_storeu_ps(hi, _mm_add_ps(_mm_loadu_ps(hi), _mm_unpackhi_ps(v, zero)));
        }
        j += 4;
    }
    for (d, &v) in dst[2 * j..].iter_mut().step_by(2).zip(&src[j..]) {
        *d += v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_second_value_is_gathered_and_scattered() {
        for n in 0..11 {
            let src: Vec<f32> = (0..2 * n).map(|v| v as f32 + 0.5).collect();
            let mut dst = vec![-1f32; n];
            gather_every_second(&src, &mut dst);
            assert!((0..n).all(|j| dst[j] == src[2 * j]), "gather of {n}");
            let mut acc: Vec<f32> = (0..2 * n).map(|v| -(v as f32)).collect();
            scatter_add_every_second(&dst, &mut acc);
            let want = |v: usize| if v.is_multiple_of(2) { src[v] - v as f32 } else { -(v as f32) };
            assert!((0..2 * n).all(|v| acc[v] == want(v)), "scatter of {n}");
        }
    }

    #[test]
    fn padded_planes_hold_every_tap() {
        // DCGAN down (16 → 8) or up, a 3×3 stride-2 upsampling (8 → 15), a 5×5 stride-2 layer
        // (9 → 5) and DCGAN's bottleneck (4 → 1).
        for (k, stride, pad, n, size) in [(4, 2, 1, 8, 16), (3, 2, 1, 8, 15), (5, 2, 2, 5, 9), (4, 1, 0, 1, 4)] {
            let g = Geometry { cs: 1, cl: 1, k, stride, pad, hs: n, ws: n, hl: size, wl: size };
            let (hp, wp) = g.padded();
            assert!(hp >= size + 2 * pad && (n - 1) * stride + k <= hp && hp == wp, "{k} {stride} {pad}");
        }
    }
}
