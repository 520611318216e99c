//! Convolutional building blocks of the image models (ACTVP and the PMN family, STUDY §4).
//!
//! Everything here works on `[B, C, H, W]` f32 tensors on the CPU and has its own backward
//! pass, because candle's CPU convolution backward (a direct `conv_transpose2d` for the input
//! gradient) is far too slow for a 19-step recurrent rollout:
//!
//! - [`conv2d_same`]: stride-1 convolution with "same" zero padding and a bias, as im2col +
//!   one matrix multiply per image (the `gemm` crate candle itself uses). The backward pass is
//!   the same kernel: the input gradient is the convolution of the output gradient with the
//!   flipped, transposed kernel, and the weight gradient is `dY · im2col(x)ᵀ` per image,
//!   summed over the images in order. The patches are built a few image rows at a time so
//!   they stay in cache, and recomputed in the backward pass instead of being kept.
//! - [`convlstm_gates`]: the ConvLSTM gate nonlinearities and state update fused into one
//!   pass (forward and backward), with a vectorised exponential.
//! - [`max_pool2`], [`upsample_nearest2`]: 2×2 max-pooling and nearest ×2 upsampling.
//! - [`constant_planes`]: values tiled as constant planes (the [state, action] tile).
//! - the layers [`Conv2d`] and [`ConvLstm`], with PyTorch's default initialisation drawn from
//!   the seeded [`ParamStore`] and PyTorch's parameter names.
//!
//! Work is split over the images of a batch with rayon (`RAYON_NUM_THREADS` threads); a batch
//! with fewer images than threads lets the matrix multiply use the threads instead. Every
//! reduction over images runs in image order, so results depend on the data, the seed and the
//! thread count only.

use super::layers::{weight_for, ParamStore};
use super::Mode;
use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;
use std::cell::RefCell;

/// Patch-matrix size (f32 values) above which im2col works in chunks of image rows.
const COLS_BUDGET: usize = 1 << 17;

// ---- Raw data access ------------------------------------------------------------------------

/// The values of a contiguous f32 CPU storage under `layout`.
fn cpu_values<'a>(s: &'a CpuStorage, layout: &Layout) -> Result<&'a [f32]> {
    let (start, end) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("conv ops take contiguous tensors".into()))?;
    Ok(&s.as_slice::<f32>()?[start..end])
}

/// The values of a contiguous f32 tensor's storage (see [`cpu_values`]).
fn storage_values<'a>(s: &'a Storage, layout: &Layout) -> Result<&'a [f32]> {
    match s {
        Storage::Cpu(cpu) => cpu_values(cpu, layout),
        _ => candle_core::bail!("the image-model ops run on the CPU only"),
    }
}

/// Borrows the values of `$t` (made contiguous first) as `$name: &[f32]`.
macro_rules! values {
    ($name:ident = $t:expr) => {
        let owned = $t.contiguous()?;
        let (guard, layout) = owned.storage_and_layout();
        let $name = storage_values(&guard, layout)?;
    };
}

/// A strided read-only matrix view: element (i, j) at `data[i·rs + j·cs]`.
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

/// `dst[m×n] (row stride dst_rs) = [dst +] lhs[m×k] · rhs[k×n]`, bounds checked.
#[allow(clippy::too_many_arguments)]
fn gemm_into(m: usize, n: usize, k: usize, dst: &mut [f32], dst_rs: usize, accumulate: bool, lhs: Mat, rhs: Mat, par: Parallelism) {
    if m == 0 || n == 0 {
        return;
    }
    assert!((m - 1) * dst_rs + n <= dst.len(), "gemm: destination too small");
    if k == 0 {
        if !accumulate {
            (0..m).for_each(|i| dst[i * dst_rs..i * dst_rs + n].fill(0.0));
        }
        return;
    }
    assert!((m - 1) * lhs.rs + (k - 1) * lhs.cs < lhs.data.len(), "gemm: lhs too small");
    assert!((k - 1) * rhs.rs + (n - 1) * rhs.cs < rhs.data.len(), "gemm: rhs too small");
    // SAFETY: every index the multiply touches lies inside the slices (checked above), and
    // `dst` is borrowed mutably, so nothing else reads or writes it meanwhile.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

thread_local! {
    /// Per-thread buffer for patch matrices.
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's scratch buffer, at least `len` values long.
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        if s.len() < len {
            s.resize(len, 0.0);
        }
        f(&mut s[..len])
    })
}

// ---- Convolution ----------------------------------------------------------------------------

/// The sizes of a stride-1, "same"-padded convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct ConvShape {
    batch: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
}

impl ConvShape {
    /// Checks input `[B, Cin, H, W]`, weight `[Cout, Cin, k, k]` (k odd) and bias `[Cout]`.
    fn new(x: &[usize], weight: &[usize], bias: &[usize]) -> Result<Self> {
        let (&[batch, cin, h, w], &[cout, wcin, k, k2]) = (x, weight) else {
            candle_core::bail!("conv2d_same: input {x:?} and weight {weight:?} must be 4-D");
        };
        if wcin != cin || k != k2 || k % 2 == 0 || bias != [cout] {
            candle_core::bail!("conv2d_same: input {x:?}, weight {weight:?}, bias {bias:?} do not fit (odd square kernel, [out] bias)");
        }
        Ok(ConvShape { batch, cin, cout, h, w, k })
    }

    /// Values per patch: cin·k·k.
    fn patch(&self) -> usize {
        self.cin * self.k * self.k
    }

    /// Pixels per image.
    fn pixels(&self) -> usize {
        self.h * self.w
    }

    /// The shape of the input-gradient convolution (channels swapped).
    fn transposed(&self) -> Self {
        ConvShape { cin: self.cout, cout: self.cin, ..*self }
    }

    /// Image-row ranges whose patch matrices fit [`COLS_BUDGET`], of near-equal height.
    fn row_chunks(&self) -> impl Iterator<Item = (usize, usize)> {
        let rows = (COLS_BUDGET / (self.patch() * self.w).max(1)).clamp(1, self.h.max(1));
        let chunks = self.h.div_ceil(rows).max(1);
        let rows = self.h.div_ceil(chunks);
        let h = self.h;
        (0..chunks).map(move |i| (i * rows, ((i + 1) * rows).min(h)))
    }

    /// How the matrix multiply of one image may use threads: all of them when there are
    /// fewer images than threads, none otherwise (the images are spread over the threads).
    fn inner_parallelism(&self) -> Parallelism {
        let threads = rayon::current_num_threads();
        if self.batch < threads {
            Parallelism::Rayon(threads)
        } else {
            Parallelism::None
        }
    }
}

/// Writes the patches of output rows `y0..y1` of the image `x` (`[cin, h, w]`) into `cols`
/// (`[cin·k·k, (y1−y0)·w]`, rows ordered (channel, ky, kx) like a PyTorch kernel), zero
/// outside the image.
fn im2col_rows(x: &[f32], s: &ConvShape, y0: usize, y1: usize, cols: &mut [f32]) {
    let (h, w, k) = (s.h, s.w, s.k);
    let pad = k / 2;
    let n = (y1 - y0) * w;
    for c in 0..s.cin {
        let plane = &x[c * h * w..(c + 1) * h * w];
        for ky in 0..k {
            for kx in 0..k {
                let row = &mut cols[((c * k + ky) * k + kx) * n..][..n];
                // Output column x reads source column x + kx − pad.
                let lo = pad.saturating_sub(kx).min(w);
                let hi = (w + pad).saturating_sub(kx).min(w).max(lo);
                for y in y0..y1 {
                    let dst = &mut row[(y - y0) * w..][..w];
                    let sy = y + ky;
                    if sy < pad || sy - pad >= h {
                        dst.fill(0.0);
                        continue;
                    }
                    let src = &plane[(sy - pad) * w..][..w];
                    dst[..lo].fill(0.0);
                    dst[lo..hi].copy_from_slice(&src[lo + kx - pad..hi + kx - pad]);
                    dst[hi..].fill(0.0);
                }
            }
        }
    }
}

/// `out[b] = weight · im2col(x[b]) (+ bias)` for every image: `x` `[B, cin, h, w]`,
/// `weight` `[cout, cin·k·k]`, `out` `[B, cout, h, w]`.
fn conv_forward(x: &[f32], weight: &[f32], bias: Option<&[f32]>, s: &ConvShape, out: &mut [f32]) {
    let (hw, patch) = (s.pixels(), s.patch());
    let par = s.inner_parallelism();
    out.par_chunks_mut(s.cout * hw).enumerate().for_each(|(b, out_b)| {
        let x_b = &x[b * s.cin * hw..][..s.cin * hw];
        if let Some(bias) = bias {
            for (plane, &v) in out_b.chunks_mut(hw).zip(bias) {
                plane.fill(v);
            }
        }
        for (y0, y1) in s.row_chunks() {
            let n = (y1 - y0) * s.w;
            with_scratch(patch * n, |cols| {
                im2col_rows(x_b, s, y0, y1, cols);
                let lhs = Mat { data: weight, rs: patch, cs: 1 };
                let rhs = Mat { data: cols, rs: n, cs: 1 };
                gemm_into(s.cout, n, patch, &mut out_b[y0 * s.w..], hw, bias.is_some(), lhs, rhs, par);
            });
        }
    });
}

/// `Σ_b dy[b] · im2col(x[b])ᵀ`: the weight gradient `[cout, cin·k·k]`, images summed in order.
fn conv_weight_grad(x: &[f32], dy: &[f32], s: &ConvShape) -> Vec<f32> {
    let (hw, patch) = (s.pixels(), s.patch());
    let len = s.cout * patch;
    let par = s.inner_parallelism();
    let mut partial = vec![0f32; s.batch * len];
    partial.par_chunks_mut(len).enumerate().for_each(|(b, dw)| {
        let x_b = &x[b * s.cin * hw..][..s.cin * hw];
        let dy_b = &dy[b * s.cout * hw..][..s.cout * hw];
        for (i, (y0, y1)) in s.row_chunks().enumerate() {
            let n = (y1 - y0) * s.w;
            with_scratch(patch * n, |cols| {
                im2col_rows(x_b, s, y0, y1, cols);
                let lhs = Mat { data: &dy_b[y0 * s.w..], rs: hw, cs: 1 };
                let rhs = Mat { data: cols, rs: 1, cs: n };
                gemm_into(s.cout, patch, n, dw, patch, i > 0, lhs, rhs, par);
            });
        }
    });
    sum_rows_in_order(partial, len)
}

/// Sums consecutive blocks of `len` values, first to last.
fn sum_rows_in_order(mut blocks: Vec<f32>, len: usize) -> Vec<f32> {
    let (first, rest) = blocks.split_at_mut(len);
    for block in rest.chunks(len) {
        first.iter_mut().zip(block).for_each(|(a, b)| *a += b);
    }
    blocks.truncate(len);
    blocks
}

/// The bias gradient: `dy` `[B, cout, hw]` summed over images (in order) and pixels.
fn bias_grad(dy: &[f32], s: &ConvShape) -> Vec<f32> {
    let hw = s.pixels();
    let mut partial = vec![0f32; s.batch * s.cout];
    partial.par_chunks_mut(s.cout).enumerate().for_each(|(b, db)| {
        for (o, plane) in dy[b * s.cout * hw..][..s.cout * hw].chunks(hw).enumerate() {
            db[o] = plane.iter().sum();
        }
    });
    sum_rows_in_order(partial, s.cout)
}

/// The kernel of the input-gradient convolution: `[cin, cout, k, k]` with
/// `out[c, o, ky, kx] = w[o, c, k−1−ky, k−1−kx]`.
fn flip_transpose(w: &[f32], s: &ConvShape) -> Vec<f32> {
    let kk = s.k * s.k;
    let mut out = vec![0f32; w.len()];
    for o in 0..s.cout {
        for c in 0..s.cin {
            let src = &w[(o * s.cin + c) * kk..][..kk];
            let dst = &mut out[(c * s.cout + o) * kk..][..kk];
            for (t, &v) in src.iter().enumerate() {
                dst[kk - 1 - t] = v;
            }
        }
    }
    out
}

/// The custom op behind [`conv2d_same`]: (input, weight, bias) → output.
struct SameConv2d;

impl CustomOp3 for SameConv2d {
    fn name(&self) -> &'static str {
        "conv2d-same"
    }

    fn cpu_fwd(&self, xs: &CpuStorage, xl: &Layout, ws: &CpuStorage, wl: &Layout, bs: &CpuStorage, bl: &Layout) -> Result<(CpuStorage, Shape)> {
        let s = ConvShape::new(xl.dims(), wl.dims(), bl.dims())?;
        let (x, w, b) = (cpu_values(xs, xl)?, cpu_values(ws, wl)?, cpu_values(bs, bl)?);
        let mut out = vec![0f32; s.batch * s.cout * s.pixels()];
        conv_forward(x, w, Some(b), &s, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((s.batch, s.cout, s.h, s.w))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let s = ConvShape::new(x.dims(), w.dims(), b.dims())?;
        values!(xv = x);
        values!(wv = w);
        values!(dy = grad);
        let dev = x.device();
        let dx = if x.track_op() {
            let mut dx = vec![0f32; xv.len()];
            conv_forward(dy, &flip_transpose(wv, &s), None, &s.transposed(), &mut dx);
            Some(Tensor::from_vec(dx, x.shape(), dev)?)
        } else {
            None
        };
        let dw = Tensor::from_vec(conv_weight_grad(xv, dy, &s), w.shape(), dev)?;
        let db = Tensor::from_vec(bias_grad(dy, &s), b.shape(), dev)?;
        Ok((dx, Some(dw), Some(db)))
    }
}

/// A stride-1 convolution with "same" zero padding (k/2) and a bias, PyTorch's
/// `F.conv2d(x, weight, bias, padding=k//2)`: `x` `[B, Cin, H, W]`, `weight`
/// `[Cout, Cin, k, k]` (k odd), `bias` `[Cout]` → `[B, Cout, H, W]`. f32 on the CPU; gradients
/// flow to all three arguments.
pub fn conv2d_same(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, SameConv2d)
}

// ---- Vectorised elementwise math ------------------------------------------------------------

/// Defines `$name` as `$kernel` compiled for the widest vector unit the CPU offers (AVX-512,
/// else AVX2, else the build's baseline), chosen at run time. `$kernel` must be
/// `#[inline(always)]` so that it is compiled anew inside each variant.
macro_rules! multiversion {
    ($(#[$meta:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) => $kernel:ident) => {
        $(#[$meta])*
        #[allow(clippy::too_many_arguments)]
        fn $name($($arg: $ty),*) {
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

/// eˣ in f32, branch-free so that loops over it vectorise: Cephes' `expf` (range reduction by
/// ln 2, degree-5 polynomial; ≈1 ulp), inputs clamped to [−87, 88].
#[inline(always)]
fn exp(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5·2²³: adding and removing it rounds to an integer.
    let x = x.max(-87.0).min(88.0);
    let n = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let mut p = 1.987_569_1e-4;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 0.166_666_65;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    e * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

/// The logistic function 1 / (1 + e⁻ˣ).
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh x = 2·σ(2x) − 1 (absolute error ≈ 1e-7).
#[inline(always)]
fn tanh(x: f32) -> f32 {
    2.0 / (1.0 + exp(-2.0 * x)) - 1.0
}

// ---- ConvLSTM gates -------------------------------------------------------------------------

/// One image's gate update: pre-activations `g` (`[4, n]`: i, f, o, g), cell `c` (`[n]`) →
/// `h'`, `c'`.
#[inline(always)]
fn gates_forward_kernel(g: &[f32], c: &[f32], h_out: &mut [f32], c_out: &mut [f32]) {
    let n = c.len();
    let (gi, rest) = g.split_at(n);
    let (gf, rest) = rest.split_at(n);
    let (go, gg) = rest.split_at(n);
    let (gg, h_out, c_out) = (&gg[..n], &mut h_out[..n], &mut c_out[..n]);
    for j in 0..n {
        let cn = sigmoid(gf[j]) * c[j] + sigmoid(gi[j]) * tanh(gg[j]);
        c_out[j] = cn;
        h_out[j] = sigmoid(go[j]) * tanh(cn);
    }
}

/// One image's gate backward pass: from the pre-activations `g`, the old and new cells and
/// the gradients of `h'` and `c'` to the gradients of `g` (`[4, n]`) and of the old cell.
#[inline(always)]
fn gates_backward_kernel(g: &[f32], c: &[f32], c_new: &[f32], dh: &[f32], dc_new: &[f32], dg: &mut [f32], dc: &mut [f32]) {
    let n = c.len();
    let (gi, rest) = g.split_at(n);
    let (gf, rest) = rest.split_at(n);
    let (go, gg) = rest.split_at(n);
    let (dgi, rest) = dg.split_at_mut(n);
    let (dgf, rest) = rest.split_at_mut(n);
    let (dgo, dgg) = rest.split_at_mut(n);
    let (gg, c_new, dh, dc_new, dgg, dc) = (&gg[..n], &c_new[..n], &dh[..n], &dc_new[..n], &mut dgg[..n], &mut dc[..n]);
    for j in 0..n {
        let (i, f, o, u) = (sigmoid(gi[j]), sigmoid(gf[j]), sigmoid(go[j]), tanh(gg[j]));
        let t = tanh(c_new[j]);
        let dcn = dc_new[j] + dh[j] * o * (1.0 - t * t);
        dgi[j] = dcn * u * i * (1.0 - i);
        dgf[j] = dcn * c[j] * f * (1.0 - f);
        dgo[j] = dh[j] * t * o * (1.0 - o);
        dgg[j] = dcn * i * (1.0 - u * u);
        dc[j] = dcn * f;
    }
}

multiversion! {
    /// [`gates_forward_kernel`], vectorised for this CPU.
    fn gates_forward(g: &[f32], c: &[f32], h_out: &mut [f32], c_out: &mut [f32]) => gates_forward_kernel
}

multiversion! {
    /// [`gates_backward_kernel`], vectorised for this CPU.
    fn gates_backward(g: &[f32], c: &[f32], c_new: &[f32], dh: &[f32], dc_new: &[f32], dg: &mut [f32], dc: &mut [f32]) => gates_backward_kernel
}

/// The custom op behind [`convlstm_gates`]: (gates `[B, 4H, ..]`, cell `[B, H, ..]`) →
/// `[2, B, H, ..]` holding h' then c'.
struct LstmGates;

impl LstmGates {
    /// Images and values per image of the cell, checking the gates against it.
    fn sizes(gates: &[usize], c: &[usize]) -> Result<(usize, usize)> {
        if gates.len() < 2 || gates.len() != c.len() || gates[0] != c[0] || gates[1] != 4 * c[1] || gates[2..] != c[2..] {
            candle_core::bail!("convlstm_gates: gates {gates:?} must be [B, 4H, ...] for a cell {c:?}");
        }
        Ok((c[0], c[1..].iter().product()))
    }
}

impl CustomOp2 for LstmGates {
    fn name(&self) -> &'static str {
        "convlstm-gates"
    }

    fn cpu_fwd(&self, gs: &CpuStorage, gl: &Layout, cs: &CpuStorage, cl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (batch, n) = Self::sizes(gl.dims(), cl.dims())?;
        let (g, c) = (cpu_values(gs, gl)?, cpu_values(cs, cl)?);
        let mut out = vec![0f32; 2 * batch * n];
        let (h_out, c_out) = out.split_at_mut(batch * n);
        h_out.par_chunks_mut(n.max(1)).zip(c_out.par_chunks_mut(n.max(1))).enumerate().for_each(|(b, (h_b, c_b))| {
            gates_forward(&g[4 * b * n..][..4 * n], &c[b * n..][..n], h_b, c_b);
        });
        let mut dims = vec![2];
        dims.extend_from_slice(cl.dims());
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }

    fn bwd(&self, gates: &Tensor, c: &Tensor, res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (batch, n) = Self::sizes(gates.dims(), c.dims())?;
        values!(g = gates);
        values!(cv = c);
        values!(out = res);
        values!(d = grad);
        let (c_new, (dh, dc_new)) = (&out[batch * n..], d.split_at(batch * n));
        let mut dg = vec![0f32; 4 * batch * n];
        let mut dc = vec![0f32; batch * n];
        dg.par_chunks_mut(4 * n.max(1)).zip(dc.par_chunks_mut(n.max(1))).enumerate().for_each(|(b, (dg_b, dc_b))| {
            let r = b * n..(b + 1) * n;
            gates_backward(&g[4 * b * n..][..4 * n], &cv[r.clone()], &c_new[r.clone()], &dh[r.clone()], &dc_new[r], dg_b, dc_b);
        });
        let dg = Tensor::from_vec(dg, gates.shape(), gates.device())?;
        let dc = if c.track_op() { Some(Tensor::from_vec(dc, c.shape(), c.device())?) } else { None };
        Ok((Some(dg), dc))
    }
}

/// The ConvLSTM state update (STUDY §4) on the convolution output `gates` (`[B, 4H, ...]`,
/// gates in the order i, f, o, g as PyTorch's `torch.split`) and the cell `c` (`[B, H, ...]`):
/// i, f, o = σ(·), g = tanh(·), c' = f·c + i·g, h' = o·tanh(c'). Returns (h', c'), both
/// contiguous. One fused pass forward and one backward.
pub fn convlstm_gates(gates: &Tensor, c: &Tensor) -> Result<(Tensor, Tensor)> {
    let out = gates.contiguous()?.apply_op2(&c.contiguous()?, LstmGates)?;
    Ok((out.get(0)?, out.get(1)?))
}

// ---- Pooling, upsampling, tiling ------------------------------------------------------------

/// The planes `[B·C, H, W]` of a 4-D tensor's dims.
fn planes(dims: &[usize], what: &str) -> Result<(usize, usize, usize)> {
    match dims {
        &[b, c, h, w] => Ok((b * c, h, w)),
        _ => candle_core::bail!("{what}: expected [B, C, H, W], got {dims:?}"),
    }
}

/// 2×2 max-pooling with stride 2 (PyTorch's `nn.MaxPool2d(2, stride=2)`, odd edges dropped);
/// the gradient goes to the first maximum of each window, as in PyTorch.
struct MaxPool2;

impl MaxPool2 {
    /// Index within `plane` (`h×w`) of the first maximum of output cell (oy, ox).
    #[inline]
    fn argmax(plane: &[f32], w: usize, oy: usize, ox: usize) -> usize {
        let base = 2 * oy * w + 2 * ox;
        let mut best = base;
        for idx in [base + 1, base + w, base + w + 1] {
            if plane[idx] > plane[best] || plane[idx].is_nan() {
                best = idx;
            }
        }
        best
    }
}

impl CustomOp1 for MaxPool2 {
    fn name(&self) -> &'static str {
        "max-pool2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h, w) = planes(l.dims(), "max_pool2")?;
        let (oh, ow) = (h / 2, w / 2);
        let x = cpu_values(s, l)?;
        let mut out = vec![0f32; n * oh * ow];
        out.par_chunks_mut((oh * ow).max(1)).enumerate().for_each(|(p, out_p)| {
            let plane = &x[p * h * w..][..h * w];
            for oy in 0..oh {
                for ox in 0..ow {
                    out_p[oy * ow + ox] = plane[Self::argmax(plane, w, oy, ox)];
                }
            }
        });
        let d = l.dims();
        Ok((CpuStorage::F32(out), Shape::from((d[0], d[1], oh, ow))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (n, h, w) = planes(arg.dims(), "max_pool2")?;
        let (oh, ow) = (h / 2, w / 2);
        values!(x = arg);
        values!(dy = grad);
        let mut dx = vec![0f32; n * h * w];
        dx.par_chunks_mut((h * w).max(1)).enumerate().for_each(|(p, dx_p)| {
            let plane = &x[p * h * w..][..h * w];
            let dy_p = &dy[p * oh * ow..][..oh * ow];
            for oy in 0..oh {
                for ox in 0..ow {
                    dx_p[Self::argmax(plane, w, oy, ox)] = dy_p[oy * ow + ox];
                }
            }
        });
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// 2×2 max-pooling with stride 2 of `[B, C, H, W]` → `[B, C, H/2, W/2]`, PyTorch's
/// `nn.MaxPool2d(2, stride=2)`.
pub fn max_pool2(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(MaxPool2)
}

/// Nearest-neighbour ×2 upsampling (PyTorch's `nn.Upsample(scale_factor=2)`).
struct UpsampleNearest2;

impl CustomOp1 for UpsampleNearest2 {
    fn name(&self) -> &'static str {
        "upsample-nearest2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h, w) = planes(l.dims(), "upsample_nearest2")?;
        let x = cpu_values(s, l)?;
        let mut out = vec![0f32; n * 4 * h * w];
        out.par_chunks_mut((4 * h * w).max(1)).enumerate().for_each(|(p, out_p)| {
            let plane = &x[p * h * w..][..h * w];
            for (y, row) in plane.chunks(w.max(1)).enumerate().take(h) {
                let (top, bottom) = out_p[2 * y * 2 * w..][..4 * w].split_at_mut(2 * w);
                for (x, &v) in row.iter().enumerate() {
                    top[2 * x] = v;
                    top[2 * x + 1] = v;
                }
                bottom.copy_from_slice(top);
            }
        });
        let d = l.dims();
        Ok((CpuStorage::F32(out), Shape::from((d[0], d[1], 2 * h, 2 * w))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (n, h, w) = planes(arg.dims(), "upsample_nearest2")?;
        values!(dy = grad);
        let mut dx = vec![0f32; n * h * w];
        dx.par_chunks_mut((h * w).max(1)).enumerate().for_each(|(p, dx_p)| {
            let dy_p = &dy[p * 4 * h * w..][..4 * h * w];
            for y in 0..h {
                let (top, bottom) = (&dy_p[2 * y * 2 * w..][..2 * w], &dy_p[(2 * y + 1) * 2 * w..][..2 * w]);
                for x in 0..w {
                    dx_p[y * w + x] = top[2 * x] + top[2 * x + 1] + bottom[2 * x] + bottom[2 * x + 1];
                }
            }
        });
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// Nearest-neighbour ×2 upsampling of `[B, C, H, W]` → `[B, C, 2H, 2W]`, PyTorch's
/// `nn.Upsample(scale_factor=2)`.
pub fn upsample_nearest2(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(UpsampleNearest2)
}

/// Tiles `values` (`[B, N]`) as N constant `h`×`w` planes: `[B, N, h, w]`, contiguous (the
/// study's `torch.cat(h*[torch.cat(w*[v.unsqueeze(2)], 2).unsqueeze(3)], 3)`).
pub fn constant_planes(values: &Tensor, h: usize, w: usize) -> Result<Tensor> {
    let (b, n) = values.dims2()?;
    values.reshape((b, n, 1, 1))?.broadcast_as((b, n, h, w))?.contiguous()
}

// ---- Layers ---------------------------------------------------------------------------------

/// A 2-D convolution, stride 1, "same" padding, with bias: PyTorch's
/// `nn.Conv2d(in, out, k, padding=k//2)` (weight `[out, in, k, k]`).
pub struct Conv2d {
    weight: Tensor,
    bias: Tensor,
}

impl Conv2d {
    /// Registers `<name>.weight` `[out, in, k, k]` and `<name>.bias` `[out]`, both
    /// U(−1/√fan_in, 1/√fan_in) with fan_in = in·k·k (PyTorch's default).
    pub fn new(p: &mut ParamStore, name: &str, in_ch: usize, out_ch: usize, k: usize) -> Result<Self> {
        if k % 2 == 0 {
            candle_core::bail!("conv {name}: the kernel size {k} must be odd for \"same\" padding");
        }
        let bound = 1.0 / ((in_ch * k * k) as f64).sqrt();
        let weight = p.uniform(&format!("{name}.weight"), &[out_ch, in_ch, k, k], bound)?;
        let bias = p.uniform(&format!("{name}.bias"), &[out_ch], bound)?;
        Ok(Conv2d { weight, bias })
    }

    /// The layer as used in one forward pass.
    pub fn bind(&self, mode: Mode) -> BoundConv2d {
        BoundConv2d { weight: weight_for(&self.weight, mode), bias: weight_for(&self.bias, mode) }
    }
}

/// A [`Conv2d`] bound for one forward pass.
pub struct BoundConv2d {
    weight: Tensor,
    bias: Tensor,
}

impl BoundConv2d {
    /// Applies the layer: `[B, in, H, W]` → `[B, out, H, W]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        conv2d_same(x, &self.weight, &self.bias)
    }
}

/// A ConvLSTM cell (STUDY §4): one convolution over concat(input, h) to 4·hidden channels,
/// "same" padding, with bias, then [`convlstm_gates`]. Its convolution is named
/// `<name>.conv` as in the study's PyTorch `ConvLSTMCell`.
pub struct ConvLstm {
    conv: Conv2d,
    input: usize,
    hidden: usize,
}

impl ConvLstm {
    /// Registers `<name>.conv.weight` `[4·hidden, input + hidden, k, k]` and
    /// `<name>.conv.bias` `[4·hidden]` (PyTorch's default initialisation).
    pub fn new(p: &mut ParamStore, name: &str, input: usize, hidden: usize, k: usize) -> Result<Self> {
        Ok(ConvLstm { conv: Conv2d::new(p, &format!("{name}.conv"), input + hidden, 4 * hidden, k)?, input, hidden })
    }

    /// The cell as used in one forward pass (also keeps the input-channel part of the kernel
    /// for the first step, whose h is zero).
    pub fn bind(&self, mode: Mode) -> Result<BoundConvLstm> {
        let conv = self.conv.bind(mode);
        let input_weight = conv.weight.narrow(1, 0, self.input)?.contiguous()?;
        Ok(BoundConvLstm { conv, input_weight, input: self.input, hidden: self.hidden })
    }
}

/// The hidden and cell state of a ConvLSTM; [`ConvLstmState::zero`] is the all-zero state,
/// kept symbolic so that the first step convolves the input channels only.
#[derive(Clone)]
pub struct ConvLstmState(Option<(Tensor, Tensor)>);

impl ConvLstmState {
    /// The zero state, for any batch and image size.
    pub fn zero() -> Self {
        ConvLstmState(None)
    }

    /// The hidden state h, unless the state is zero.
    pub fn hidden(&self) -> Option<&Tensor> {
        self.0.as_ref().map(|(h, _)| h)
    }

    /// The cell state c, unless the state is zero.
    pub fn cell(&self) -> Option<&Tensor> {
        self.0.as_ref().map(|(_, c)| c)
    }
}

/// A [`ConvLstm`] bound for one forward pass.
pub struct BoundConvLstm {
    conv: BoundConv2d,
    input_weight: Tensor,
    input: usize,
    hidden: usize,
}

impl BoundConvLstm {
    /// One step on the input given as channel groups (`[B, Cᵢ, H, W]` each, concatenated in
    /// order, ΣCᵢ = the cell's input channels): returns h' (`[B, hidden, H, W]`) and the new
    /// state.
    pub fn step(&self, inputs: &[&Tensor], state: &ConvLstmState) -> Result<(Tensor, ConvLstmState)> {
        let channels: usize = inputs.iter().map(|t| t.dims().get(1).copied().unwrap_or(0)).sum();
        if channels != self.input {
            candle_core::bail!("ConvLSTM step: {channels} input channels, the cell takes {}", self.input);
        }
        let (gates, c) = match &state.0 {
            None => {
                let x = Tensor::cat(inputs, 1)?;
                let gates = conv2d_same(&x, &self.input_weight, &self.conv.bias)?;
                let (b, _, h, w) = x.dims4()?;
                (gates, Tensor::zeros((b, self.hidden, h, w), x.dtype(), x.device())?)
            }
            Some((h, c)) => {
                let mut parts = inputs.to_vec();
                parts.push(h);
                (self.conv.forward(&Tensor::cat(&parts, 1)?)?, c.clone())
            }
        };
        let (h, c) = convlstm_gates(&gates, &c)?;
        Ok((h.clone(), ConvLstmState(Some((h, c)))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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

    #[test]
    fn row_chunks_cover_the_image() {
        let s = ConvShape { batch: 1, cin: 48, cout: 96, h: 32, w: 32, k: 3 };
        let chunks: Vec<_> = s.row_chunks().collect();
        assert!(chunks.len() > 1);
        assert_eq!(chunks.first().unwrap().0, 0);
        assert_eq!(chunks.last().unwrap().1, 32);
        assert!(chunks.windows(2).all(|p| p[0].1 == p[1].0));
        assert!(chunks.iter().all(|(a, b)| (b - a) * 32 * s.patch() <= COLS_BUDGET));
    }
}
