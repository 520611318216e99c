//! 2×2 max-pooling and nearest ×2 upsampling with their backward passes (PMN family): own
//! CPU kernels, and compositions of candle's reshape, broadcast and max off the fast path
//! ([`crate::ops::path`]).

use super::storage::{cpu_f32, values};
use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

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

/// PyTorch's running maximum over a window: `x` replaces `best` if it is larger or NaN (a
/// NaN counts as the maximum). A select, so that the row loops below vectorise.
#[inline(always)]
fn running_max(best: f32, x: f32) -> f32 {
    if x > best || x.is_nan() {
        x
    } else {
        best
    }
}

/// The windows' maxima of one output row: `top` and `bottom` hold the window rows' first
/// 2·`out.len()` values.
#[inline(always)]
fn pool_row_kernel(top: &[f32], bottom: &[f32], out: &mut [f32]) {
    let n = out.len();
    let (top, bottom) = (&top[..2 * n], &bottom[..2 * n]);
    for (j, o) in out.iter_mut().enumerate() {
        let best = running_max(running_max(top[2 * j], top[2 * j + 1]), bottom[2 * j]);
        *o = running_max(best, bottom[2 * j + 1]);
    }
}

/// The gradient of one output row's windows: `dy`'s value goes to the window's first
/// maximum in the order top-left, top-right, bottom-left, bottom-right (the one
/// [`running_max`] keeps: the first value equal to the window's maximum `max`, or where the
/// maximum is NaN, the last NaN), 0 to the others; `dtop` and `dbottom` are the window rows.
/// Four windows at a time on x86_64 ([`pool_backward_four`]).
fn pool_row_backward(top: &[f32], bottom: &[f32], max: &[f32], dy: &[f32], dtop: &mut [f32], dbottom: &mut [f32]) {
    let n = dy.len();
    let (top, bottom, max) = (&top[..2 * n], &bottom[..2 * n], &max[..n]);
    let (dtop, dbottom) = (&mut dtop[..2 * n], &mut dbottom[..2 * n]);
    let mut j = 0;
    #[cfg(target_arch = "x86_64")]
    while j + 4 <= n {
        let (w, at) = (j..j + 4, 2 * j..2 * j + 8);
        pool_backward_four(
            &top[at.clone()],
            &bottom[at.clone()],
            &max[w.clone()],
            &dy[w],
            &mut dtop[at.clone()],
            &mut dbottom[at],
        );
        j += 4;
    }
    for j in j..n {
        let (a, b, c, d, m) = (top[2 * j], top[2 * j + 1], bottom[2 * j], bottom[2 * j + 1], max[j]);
        // A corner takes the gradient if it equals the maximum (or is NaN, where the maximum is):
        // the first such corner, or with a NaN maximum the last.
        let hits = [a, b, c, d].map(|x| x == m || x.is_nan());
        let k = match m.is_nan() {
            false => hits.iter().position(|&h| h).unwrap_or(3),
            true => hits.iter().rposition(|&h| h).unwrap_or(0),
        };
        let mut g = [0f32; 4];
        g[k] = dy[j];
        (dtop[2 * j], dtop[2 * j + 1], dbottom[2 * j], dbottom[2 * j + 1]) = (g[0], g[1], g[2], g[3]);
    }
}

/// [`pool_row_backward`] for four windows (slices of 8, 8, 4, 4, 8 and 8 values): the
/// corners split apart with two shuffles a row, the choice made with masks, the gradients
/// interleaved back.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn pool_backward_four(top: &[f32], bottom: &[f32], max: &[f32], dy: &[f32], dtop: &mut [f32], dbottom: &mut [f32]) {
    use std::arch::x86_64::*;
    assert!(top.len() == 8 && bottom.len() == 8 && max.len() == 4 && dy.len() == 4);
    assert!(dtop.len() == 8 && dbottom.len() == 8);
    // SAFETY: SSE is part of x86_64; every load and store is of 4 values inside a slice whose
    // length was asserted above.
    unsafe {
        let load = |s: &[f32], at: usize| _mm_loadu_ps(s.as_ptr().add(at));
        let (t0, t1, b0, b1) = (load(top, 0), load(top, 4), load(bottom, 0), load(bottom, 4));
        let (m, d) = (load(max, 0), load(dy, 0));
        let corners = [
            _mm_shuffle_ps::<0b10_00_10_00>(t0, t1),
            _mm_shuffle_ps::<0b11_01_11_01>(t0, t1),
            _mm_shuffle_ps::<0b10_00_10_00>(b0, b1),
            _mm_shuffle_ps::<0b11_01_11_01>(b0, b1),
        ];
        let hit = corners.map(|x| _mm_or_ps(_mm_cmpeq_ps(x, m), _mm_cmpunord_ps(x, x)));
        let nan = _mm_cmpunord_ps(m, m);
        // First hit (the maximum is a number) or last hit (it is NaN), as masks; the last
        // corner (the first, for NaN) takes what no other did.
        let all = _mm_castsi128_ps(_mm_set1_epi32(-1));
        let (mut first, mut last) = ([_mm_setzero_ps(); 4], [_mm_setzero_ps(); 4]);
        let (mut seen_first, mut seen_last) = (_mm_setzero_ps(), _mm_setzero_ps());
        for k in 0..4 {
            first[k] = _mm_andnot_ps(seen_first, if k == 3 { all } else { hit[k] });
            seen_first = _mm_or_ps(seen_first, first[k]);
            let r = 3 - k;
            last[r] = _mm_andnot_ps(seen_last, if r == 0 { all } else { hit[r] });
            seen_last = _mm_or_ps(seen_last, last[r]);
        }
        let g: [__m128; 4] =
            std::array::from_fn(|k| _mm_and_ps(d, _mm_or_ps(_mm_and_ps(nan, last[k]), _mm_andnot_ps(nan, first[k]))));
        let store = |s: &mut [f32], at: usize, v: __m128| _mm_storeu_ps(s.as_mut_ptr().add(at), v);
        store(dtop, 0, _mm_unpacklo_ps(g[0], g[1]));
        store(dtop, 4, _mm_unpackhi_ps(g[0], g[1]));
        store(dbottom, 0, _mm_unpacklo_ps(g[2], g[3]));
        store(dbottom, 4, _mm_unpackhi_ps(g[2], g[3]));
    }
}

crate::ops::fastmath::multiversion! {
    /// [`pool_row_kernel`] with the widest vectors the CPU has.
    fn pool_row(top: &[f32], bottom: &[f32], out: &mut [f32]) => pool_row_kernel
}

impl CustomOp1 for MaxPool2 {
    fn name(&self) -> &'static str {
        "max-pool2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h, w) = planes(l.dims(), "max_pool2")?;
        let (oh, ow) = (h / 2, w / 2);
        let x = cpu_f32(s, l, "pool")?;
        let mut out = vec![0f32; n * oh * ow];
        out.par_chunks_mut((oh * ow).max(1)).enumerate().for_each(|(p, out_p)| {
            let plane = &x[p * h * w..][..h * w];
            for (oy, row) in out_p.chunks_mut(ow.max(1)).enumerate().take(oh) {
                pool_row(&plane[2 * oy * w..], &plane[(2 * oy + 1) * w..], row);
            }
        });
        let d = l.dims();
        Ok((CpuStorage::F32(out), Shape::from((d[0], d[1], oh, ow))))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (n, h, w) = planes(arg.dims(), "max_pool2")?;
        let (oh, ow) = (h / 2, w / 2);
        values!(x = arg, "pool");
        values!(y = res, "pool");
        values!(dy = grad, "pool");
        let mut dx = vec![0f32; n * h * w];
        dx.par_chunks_mut((h * w).max(1)).enumerate().for_each(|(p, dx_p)| {
            let plane = &x[p * h * w..][..h * w];
            let (dy_p, y_p) = (&dy[p * oh * ow..][..oh * ow], &y[p * oh * ow..][..oh * ow]);
            for oy in 0..oh {
                let (dtop, dbottom) = dx_p[2 * oy * w..][..2 * w].split_at_mut(w);
                let (top, bottom) = (&plane[2 * oy * w..], &plane[(2 * oy + 1) * w..]);
                let row = oy * ow..(oy + 1) * ow;
                pool_row_backward(top, bottom, &y_p[row.clone()], &dy_p[row], dtop, dbottom);
            }
        });
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// 2×2 max-pooling with stride 2 of `[B, C, H, W]` → `[B, C, H/2, W/2]`, PyTorch's
/// `nn.MaxPool2d(2, stride=2)`.
pub fn max_pool2(x: &Tensor) -> Result<Tensor> {
    if super::path::fast(x) {
        return x.contiguous()?.apply_op1(MaxPool2);
    }
    // The maximum of each 2×2 window as two reductions over a [B, C, H/2, 2, W/2, 2] view; a
    // tie passes the gradient to every maximum of the window (the kernel: to the first).
    let (b, c, h, w) = x.dims4()?;
    let (oh, ow) = (h / 2, w / 2);
    x.narrow(2, 0, 2 * oh)?.narrow(3, 0, 2 * ow)?.contiguous()?.reshape((b, c, oh, 2, ow, 2))?.max(5)?.max(3)
}

/// Nearest-neighbour ×2 upsampling (PyTorch's `nn.Upsample(scale_factor=2)`).
struct UpsampleNearest2;

impl CustomOp1 for UpsampleNearest2 {
    fn name(&self) -> &'static str {
        "upsample-nearest2"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, h, w) = planes(l.dims(), "upsample_nearest2")?;
        let x = cpu_f32(s, l, "pool")?;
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
        values!(dy = grad, "pool");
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
    if super::path::fast(x) {
        return x.contiguous()?.apply_op1(UpsampleNearest2);
    }
    // Each value broadcast over a 2×2 block: [B, C, H, 1, W, 1] → [B, C, H, 2, W, 2].
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h, 1, w, 1))?.broadcast_as((b, c, h, 2, w, 2))?.contiguous()?.reshape((b, c, 2 * h, 2 * w))
}
