//! The raw f32 kernels behind the convolution ops: patch matrices (im2col), constant planes
//! and the ConvLSTM gates.

use crate::ops::fastmath::{self, sigmoid, tanh};
use std::mem::MaybeUninit;

/// Patch-matrix size (f32 values) above which im2col works in chunks of image rows.
pub(super) const COLS_BUDGET: usize = 1 << 17;

/// Image-row ranges `[y0, y1)` of near-equal height: as many ranges as chunks of
/// `min_rows` rows need, or more where the patch matrices (`patch` values per pixel, `w`
/// pixels per row) would not fit [`COLS_BUDGET`].
pub(super) fn row_chunks(h: usize, w: usize, patch: usize, min_rows: usize) -> impl Iterator<Item = (usize, usize)> {
    let rows = (COLS_BUDGET / (patch * w).max(1)).max(min_rows).clamp(1, h.max(1));
    let chunks = h.div_ceil(rows).max(1);
    let rows = h.div_ceil(chunks);
    (0..chunks).map(move |i| (i * rows, ((i + 1) * rows).min(h)))
}

/// The kernel taps `[lo, hi)` along one axis ("same" padding k/2) that land inside an image
/// of `size` pixels from output position `pos`.
#[inline]
pub(super) fn valid_taps(pos: usize, size: usize, k: usize) -> (usize, usize) {
    let pad = k / 2;
    let lo = pad.saturating_sub(pos).min(k);
    (lo, (size + pad).saturating_sub(pos).min(k).max(lo))
}

/// The output positions `[lo, hi)` along one axis at which kernel tap `tap` lands inside an
/// image of `size` pixels.
#[inline]
pub(super) fn valid_outputs(tap: usize, size: usize, k: usize) -> (usize, usize) {
    let pad = k / 2;
    let lo = pad.saturating_sub(tap).min(size);
    (lo, (size + pad).saturating_sub(tap).min(size).max(lo))
}

/// Writes the patches of output rows `y0..y1` of the `cin` planes `x` (`[cin, h, w]`) into
/// the first `(y1−y0)·w` columns of `cols` (`cin·k·k` rows `ld` apart, ordered (channel, ky,
/// kx) like a PyTorch kernel), zero outside the image.
///
/// A patch row is its source plane shifted by (ky − pad, kx − pad): it is copied as one
/// block, and the few values that the shift wraps around a row edge are zeroed afterwards.
#[allow(clippy::too_many_arguments)]
pub(super) fn im2col_rows(
    x: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    k: usize,
    y0: usize,
    y1: usize,
    cols: &mut [f32],
    ld: usize,
) {
    let pad = k / 2;
    let n = (y1 - y0) * w;
    for c in 0..cin {
        let plane = &x[c * h * w..(c + 1) * h * w];
        for ky in 0..k {
            // Output rows whose source row lies inside the image.
            let (ylo, yhi) = valid_outputs(ky, h, k);
            let (ya, yb) = (ylo.clamp(y0, y1), yhi.clamp(y0, y1).max(ylo.clamp(y0, y1)));
            for kx in 0..k {
                let row = &mut cols[((c * k + ky) * k + kx) * ld..][..n];
                row[..(ya - y0) * w].fill(0.0);
                row[(yb - y0) * w..].fill(0.0);
                if ya == yb {
                    continue;
                }
                // dst[(y − y0)·w + x] = src[(y + ky − pad)·w + x + kx − pad] for y in ya..yb.
                let dst = &mut row[(ya - y0) * w..(yb - y0) * w];
                let start = ((ya + ky - pad) * w + kx) as isize - pad as isize;
                let len = dst.len() as isize;
                // Clamped: on planes narrower than the kernel radius the shift can exceed the
                // block; every value left unwritten lies in a column zeroed below.
                let skip_front = ((-start).max(0) as usize).min(dst.len());
                let skip_back = ((start + len - plane.len() as isize).max(0) as usize).min(dst.len() - skip_front);
                let copy = dst.len() - skip_front - skip_back;
                if copy > 0 {
                    let src_start = (start + skip_front as isize) as usize;
                    dst[skip_front..skip_front + copy].copy_from_slice(&plane[src_start..src_start + copy]);
                }
                // The columns [0, lo) and [hi, w) of every row, at most k/2 each: written
                // column by column, as a `fill` per row costs a call to memset for one or
                // two values (4 % of a PMN training step).
                let (lo, hi) = valid_outputs(kx, w, k);
                for col in (0..lo).chain(hi..w) {
                    dst.iter_mut().skip(col).step_by(w).for_each(|v| *v = 0.0);
                }
            }
        }
    }
}

/// The adjoint of [`im2col_rows`]: adds the patch gradients in the first `(y1−y0)·w` columns
/// of `cols` (`cin·k·k` rows `ld` apart) of output rows `y0..y1` back onto the input planes
/// `x` (`[cin, h, w]`), skipping the kernel taps that fall outside the image.
#[allow(clippy::too_many_arguments)]
pub(super) fn col2im_rows(
    cols: &[f32],
    ld: usize,
    cin: usize,
    h: usize,
    w: usize,
    k: usize,
    y0: usize,
    y1: usize,
    x: &mut [f32],
) {
    let pad = k / 2;
    let n = (y1 - y0) * w;
    for c in 0..cin {
        let plane = &mut x[c * h * w..(c + 1) * h * w];
        for ky in 0..k {
            let (ylo, yhi) = valid_outputs(ky, h, k);
            for kx in 0..k {
                let row = &cols[((c * k + ky) * k + kx) * ld..][..n];
                let (lo, hi) = valid_outputs(kx, w, k);
                if lo == hi {
                    continue; // the tap never lands inside the plane
                }
                for y in ylo.max(y0)..yhi.min(y1) {
                    let src = &row[(y - y0) * w + lo..(y - y0) * w + hi];
                    let dst = &mut plane[(y + ky - pad) * w + lo + kx - pad..][..hi - lo];
                    dst.iter_mut().zip(src).for_each(|(d, &s)| *d += s);
                }
            }
        }
    }
}

/// Zeroes an uninitialised slice and returns it initialised.
pub(super) fn zeroed(s: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    s.iter_mut().for_each(|v| {
        v.write(0.0);
    });
    // SAFETY: every element was written just above.
    unsafe { &mut *(s as *mut [MaybeUninit<f32>] as *mut [f32]) }
}

/// Initialises every plane o of `out` (`[cout, h·w]`, uninitialised) with its bias
/// `wb[o·rs + bias_col]` plus the response of the constant input planes `constants`
/// ((values, first kernel column) pairs: plane c of a group holds `values[c]` everywhere and
/// its taps are `wb[o·rs + col + c·k·k + t]`). A constant plane's response only depends on
/// which kernel taps fall inside the image, so this is one write pass, no patch matrix.
#[allow(clippy::too_many_arguments)]
pub(super) fn init_planes<'a>(
    out: &'a mut [MaybeUninit<f32>],
    wb: &[f32],
    rs: usize,
    bias_col: usize,
    constants: &[(&[f32], usize)],
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
) -> &'a mut [f32] {
    let (kk, hw, pad) = (k * k, h * w, k / 2);
    assert_eq!(out.len(), cout * hw, "init_planes: output size");
    let mut taps = vec![0f32; kk];
    let mut per_kx = vec![0f32; k];
    for (o, plane) in out.chunks_mut(hw.max(1)).enumerate() {
        let bias = wb[o * rs + bias_col];
        if constants.is_empty() {
            plane.iter_mut().for_each(|v| {
                v.write(bias);
            });
            continue;
        }
        // The taps of output channel o weighted by the plane values.
        taps.fill(0.0);
        for &(values, col) in constants {
            for (c, &v) in values.iter().enumerate() {
                let wc = &wb[o * rs + col + c * kk..][..kk];
                taps.iter_mut().zip(wc).for_each(|(t, &x)| *t += v * x);
            }
        }
        for (y, row) in plane.chunks_mut(w).enumerate() {
            let (ky0, ky1) = valid_taps(y, h, k);
            per_kx.fill(0.0);
            for ky in ky0..ky1 {
                per_kx.iter_mut().zip(&taps[ky * k..][..k]).for_each(|(a, &b)| *a += b);
            }
            let value = |x: usize| {
                let (kx0, kx1) = valid_taps(x, w, k);
                bias + per_kx[kx0..kx1].iter().sum::<f32>()
            };
            // Border columns see fewer taps; the interior sees them all.
            let (left, right) = (pad.min(w), w.saturating_sub(pad).max(pad.min(w)));
            for (x, v) in row.iter_mut().enumerate().take(left) {
                v.write(value(x));
            }
            if left < right {
                let inner = value(left);
                row[left..right].iter_mut().for_each(|v| {
                    v.write(inner);
                });
            }
            for (x, v) in row.iter_mut().enumerate().skip(right) {
                v.write(value(x));
            }
        }
    }
    // SAFETY: every element of `out` was written above (each plane entirely, row by row).
    unsafe { &mut *(out as *mut [MaybeUninit<f32>] as *mut [f32]) }
}

/// The gradient of the constant-plane response of [`init_planes`] with respect to the kernel
/// taps: adds
/// `values[c] · Σ_{pixels where tap t lands inside} dy[o, pixel]` to `dw[o·rs + c·k·k + t]`.
#[allow(clippy::too_many_arguments)]
pub(super) fn constant_planes_weight_grad(
    dw: &mut [f32],
    values: &[f32],
    dy: &[f32],
    rs: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
) {
    let kk = k * k;
    let mut q = vec![0f32; kk];
    let mut per_kx = vec![0f32; k];
    for o in 0..cout {
        // q[t] = Σ of dy[o] over the pixels where tap t lands inside the image.
        q.fill(0.0);
        let plane = &dy[o * h * w..][..h * w];
        for y in 0..h {
            let row = &plane[y * w..][..w];
            for (kx, s) in per_kx.iter_mut().enumerate() {
                let (lo, hi) = valid_outputs(kx, w, k);
                *s = fastmath::sum(&row[lo..hi]);
            }
            let (ky0, ky1) = valid_taps(y, h, k);
            for ky in ky0..ky1 {
                q[ky * k..][..k].iter_mut().zip(&per_kx).for_each(|(a, &b)| *a += b);
            }
        }
        for (c, &v) in values.iter().enumerate() {
            dw[o * rs + c * kk..][..kk].iter_mut().zip(&q).for_each(|(d, &x)| *d += v * x);
        }
    }
}

/// One image's gate update: pre-activations `g` (`[4, n]`: i, f, o, g), cell `c` (`[n]`) →
/// `h'`, `c'` (every value written).
#[inline(always)]
fn gates_forward_kernel(g: &[f32], c: &[f32], h_out: &mut [MaybeUninit<f32>], c_out: &mut [MaybeUninit<f32>]) {
    let n = c.len();
    let (gi, rest) = g.split_at(n);
    let (gf, rest) = rest.split_at(n);
    let (go, gg) = rest.split_at(n);
    let (gg, h_out, c_out) = (&gg[..n], &mut h_out[..n], &mut c_out[..n]);
    for j in 0..n {
        let cn = sigmoid(gf[j]) * c[j] + sigmoid(gi[j]) * tanh(gg[j]);
        c_out[j] = MaybeUninit::new(cn);
        h_out[j] = MaybeUninit::new(sigmoid(go[j]) * tanh(cn));
    }
}

/// One image's gate backward pass: from the pre-activations `g`, the old and new cells and
/// the gradients of `h'` and `c'` to the gradients of `g` (`[4, n]`) and of the old cell.
#[inline(always)]
fn gates_backward_kernel(
    g: &[f32],
    c: &[f32],
    c_new: &[f32],
    dh: &[f32],
    dc_new: &[f32],
    dg: &mut [f32],
    dc: &mut [f32],
) {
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

crate::ops::fastmath::multiversion! {
    /// The ConvLSTM update of one image (i, f, o = σ, g = tanh, c' = f·c + i·g,
    /// h' = o·tanh c'), vectorised for this CPU.
    pub(super) fn gates_forward(g: &[f32], c: &[f32], h_out: &mut [MaybeUninit<f32>], c_out: &mut [MaybeUninit<f32>]) => gates_forward_kernel
}

crate::ops::fastmath::multiversion! {
    /// The backward pass of [`gates_forward`], vectorised for this CPU.
    pub(super) fn gates_backward(g: &[f32], c: &[f32], c_new: &[f32], dh: &[f32], dc_new: &[f32], dg: &mut [f32], dc: &mut [f32]) => gates_backward_kernel
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_chunks_cover_the_image() {
        let patch = 48 * 9;
        let chunks: Vec<_> = row_chunks(32, 32, patch, 1).collect();
        assert!(chunks.len() > 1);
        assert_eq!(chunks.first().unwrap().0, 0);
        assert_eq!(chunks.last().unwrap().1, 32);
        assert!(chunks.windows(2).all(|p| p[0].1 == p[1].0));
        assert!(chunks.iter().all(|(a, b)| (b - a) * 32 * patch <= COLS_BUDGET));
        // A minimum height wins over the budget: 8 rows of a 3200-value patch are 3.3 MB.
        let tall: Vec<_> = row_chunks(32, 32, 3200, 8).collect();
        assert_eq!(tall, [(0, 8), (8, 16), (16, 24), (24, 32)]);
    }

    #[test]
    fn taps_and_outputs_agree() {
        for (size, k) in [(1, 3), (2, 5), (7, 3), (6, 5)] {
            for pos in 0..size {
                let (lo, hi) = valid_taps(pos, size, k);
                for tap in 0..k {
                    let inside = (pos + tap).checked_sub(k / 2).is_some_and(|s| s < size);
                    assert_eq!(inside, (lo..hi).contains(&tap), "size {size} k {k} pos {pos} tap {tap}");
                    let (olo, ohi) = valid_outputs(tap, size, k);
                    assert_eq!(inside, (olo..ohi).contains(&pos));
                }
            }
        }
    }
}
