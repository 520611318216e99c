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

impl MaxPool2 {
    /// Which of a window's values `[top-left, top-right, bottom-left, bottom-right]` is its
    /// first maximum (a NaN counts as the maximum, as in PyTorch), and its value.
    #[inline(always)]
    fn first_max(v: [f32; 4]) -> (usize, f32) {
        let (mut k, mut best) = (0, v[0]);
        for (i, &x) in v.iter().enumerate().skip(1) {
            if x > best || x.is_nan() {
                (k, best) = (i, x);
            }
        }
        (k, best)
    }

    /// The windows of output row `oy` of `plane` (`h×w`, `ow` windows a row), as
    /// (top row pair, bottom row pair).
    fn windows(plane: &[f32], w: usize, ow: usize, oy: usize) -> impl Iterator<Item = [f32; 4]> + '_ {
        let top = plane[2 * oy * w..][..2 * ow].chunks_exact(2);
        let bottom = plane[(2 * oy + 1) * w..][..2 * ow].chunks_exact(2);
        top.zip(bottom).map(|(a, b)| [a[0], a[1], b[0], b[1]])
    }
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
                row.iter_mut().zip(Self::windows(plane, w, ow, oy)).for_each(|(o, v)| *o = Self::first_max(v).1);
            }
        });
        let d = l.dims();
        Ok((CpuStorage::F32(out), Shape::from((d[0], d[1], oh, ow))))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (n, h, w) = planes(arg.dims(), "max_pool2")?;
        let (oh, ow) = (h / 2, w / 2);
        values!(x = arg, "pool");
        values!(dy = grad, "pool");
        let mut dx = vec![0f32; n * h * w];
        dx.par_chunks_mut((h * w).max(1)).enumerate().for_each(|(p, dx_p)| {
            let plane = &x[p * h * w..][..h * w];
            let dy_p = &dy[p * oh * ow..][..oh * ow];
            for oy in 0..oh {
                let (top, bottom) = dx_p[2 * oy * w..][..2 * w].split_at_mut(w);
                let windows = Self::windows(plane, w, ow, oy).zip(&dy_p[oy * ow..][..ow]);
                for ((v, &d), (t, b)) in windows.zip(top.chunks_exact_mut(2).zip(bottom.chunks_exact_mut(2))) {
                    let k = Self::first_max(v).0;
                    (t[0], t[1], b[0], b[1]) = (sel(k == 0, d), sel(k == 1, d), sel(k == 2, d), sel(k == 3, d));
                }
            }
        });
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// `d` where `on`, else 0.
#[inline(always)]
fn sel(on: bool, d: f32) -> f32 {
    if on {
        d
    } else {
        0.0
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
