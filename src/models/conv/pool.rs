//! 2×2 max-pooling and nearest ×2 upsampling with their backward passes (PMN family): own
//! CPU kernels, and compositions of candle's reshape, broadcast and max off the fast path
//! ([`crate::models::op_path`]).

use super::{cpu_values, storage_values};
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
    if crate::models::op_path::fast(x) {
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
    if crate::models::op_path::fast(x) {
        return x.contiguous()?.apply_op1(UpsampleNearest2);
    }
    // Each value broadcast over a 2×2 block: [B, C, H, 1, W, 1] → [B, C, H, 2, W, 2].
    let (b, c, h, w) = x.dims4()?;
    x.reshape((b, c, h, 1, w, 1))?.broadcast_as((b, c, h, 2, w, 2))?.contiguous()?.reshape((b, c, 2 * h, 2 * w))
}
