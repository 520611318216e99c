//! Products of a few rows by a transposed weight matrix with the accumulators in registers,
//! for the streaming predictor's steps over plain f32 buffers (a control step multiplies one
//! to a few rows, where a general matrix product's packing costs more than the product).

/// `[out, in]` row-major → `[in, out]` row-major.
pub fn transpose(w: &[f32], out_dim: usize, in_dim: usize) -> Vec<f32> {
    let mut t = vec![0f32; w.len()];
    for o in 0..out_dim {
        for i in 0..in_dim {
            t[i * out_dim + o] = w[o * in_dim + i];
        }
    }
    t
}

/// `out[R rows, cols cb..cb+B] += x[R rows, k] · wt[k, cb..cb+B]`, accumulators in registers.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn panel<const R: usize, const B: usize, const FMA: bool>(
    x: &[f32],
    x_stride: usize,
    row0: usize,
    k: usize,
    wt: &[f32],
    m: usize,
    out: &mut [f32],
    cb: usize,
) {
    let mut acc = [[0f32; B]; R];
    let xs: [&[f32]; R] = std::array::from_fn(|r| &x[(row0 + r) * x_stride..(row0 + r) * x_stride + k]);
    for (r, a) in acc.iter_mut().enumerate() {
        a.copy_from_slice(&out[(row0 + r) * m + cb..(row0 + r) * m + cb + B]);
    }
    for (i, wrow) in wt.chunks_exact(m).take(k).enumerate() {
        let w: &[f32; B] = wrow[cb..cb + B].try_into().expect("B columns");
        for r in 0..R {
            let xv = xs[r][i];
            for j in 0..B {
                acc[r][j] = if FMA { xv.mul_add(w[j], acc[r][j]) } else { acc[r][j] + xv * w[j] };
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        out[(row0 + r) * m + cb..(row0 + r) * m + cb + B].copy_from_slice(a);
    }
}

/// Every column of R rows, in panels of `W` columns then narrower ones; the panels in
/// reverse order when `reverse` (the order of the columns does not change any sum).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn panels<const R: usize, const W: usize, const FMA: bool>(
    x: &[f32],
    x_stride: usize,
    row0: usize,
    k: usize,
    wt: &[f32],
    m: usize,
    out: &mut [f32],
    reverse: bool,
) {
    let (wide, sixteens) = (m / W, (m % W) / 16);
    let ones = m - wide * W - sixteens * 16;
    let n = wide + sixteens + ones;
    for i in 0..n {
        let b = if reverse { n - 1 - i } else { i };
        if b < wide {
            panel::<R, W, FMA>(x, x_stride, row0, k, wt, m, out, b * W);
        } else if b < wide + sixteens {
            panel::<R, 16, FMA>(x, x_stride, row0, k, wt, m, out, wide * W + (b - wide) * 16);
        } else {
            panel::<R, 1, FMA>(x, x_stride, row0, k, wt, m, out, wide * W + sixteens * 16 + (b - wide - sixteens));
        }
    }
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn matmul_acc_kernel<const FMA: bool>(
    x: &[f32],
    x_stride: usize,
    rows: usize,
    k: usize,
    wt: &[f32],
    m: usize,
    out: &mut [f32],
    reverse: bool,
) {
    // Each block of rows sweeps the columns the other way from the block before (see Sweep).
    let (mut r, mut reverse) = (0, reverse);
    while r + 4 <= rows {
        panels::<4, 64, FMA>(x, x_stride, r, k, wt, m, out, reverse);
        (r, reverse) = (r + 4, !reverse);
    }
    while r + 2 <= rows {
        panels::<2, 64, FMA>(x, x_stride, r, k, wt, m, out, reverse);
        (r, reverse) = (r + 2, !reverse);
    }
    while r < rows {
        panels::<1, 128, FMA>(x, x_stride, r, k, wt, m, out, reverse);
        (r, reverse) = (r + 1, !reverse);
    }
}

/// `out[rows, m] += x[rows, k] · wt[k, m]` (row r of `x` at `r·x_stride`, `out` and `wt`
/// row-major), each output summed in input order, vectorised for this CPU: with fused
/// multiply-adds where the CPU has them (AVX-512 or AVX2 + FMA), else multiply then add.
///
/// # Panics
/// When a slice is too short for the sizes.
#[allow(clippy::too_many_arguments)]
pub fn matmul_acc(
    x: &[f32],
    x_stride: usize,
    rows: usize,
    k: usize,
    wt: &[f32],
    m: usize,
    out: &mut [f32],
    reverse: bool,
) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f,fma")]
        #[allow(clippy::too_many_arguments)]
        fn wide(
            x: &[f32],
            x_stride: usize,
            rows: usize,
            k: usize,
            wt: &[f32],
            m: usize,
            out: &mut [f32],
            reverse: bool,
        ) {
            matmul_acc_kernel::<true>(x, x_stride, rows, k, wt, m, out, reverse)
        }
        #[target_feature(enable = "avx2,fma")]
        #[allow(clippy::too_many_arguments)]
        fn narrow(
            x: &[f32],
            x_stride: usize,
            rows: usize,
            k: usize,
            wt: &[f32],
            m: usize,
            out: &mut [f32],
            reverse: bool,
        ) {
            matmul_acc_kernel::<true>(x, x_stride, rows, k, wt, m, out, reverse)
        }
        if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX-512F and FMA.
            return unsafe { wide(x, x_stride, rows, k, wt, m, out, reverse) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { narrow(x, x_stride, rows, k, wt, m, out, reverse) };
        }
    }
    matmul_acc_kernel::<false>(x, x_stride, rows, k, wt, m, out, reverse)
}

/// Whether [`matmul_acc`] uses fused multiply-adds on this CPU.
pub fn fused_multiply_add() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("fma")
            && (std::arch::is_x86_feature_detected!("avx512f") || std::arch::is_x86_feature_detected!("avx2"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matmul_acc_matches_a_plain_loop() {
        for (rows, k, m) in [(1, 248, 800), (9, 200, 800), (3, 248, 200), (5, 200, 48), (2, 7, 13), (1, 1, 1)] {
            let stride = k + 3;
            let x: Vec<f32> = (0..rows * stride).map(|i| ((i * 37 % 101) as f32 - 50.0) / 50.0).collect();
            let wt: Vec<f32> = (0..k * m).map(|i| ((i * 53 % 97) as f32 - 48.0) / 97.0).collect();
            let mut out: Vec<f32> = (0..rows * m).map(|i| (i % 5) as f32).collect();
            let mut want = out.clone();
            let fma = fused_multiply_add();
            for r in 0..rows {
                for j in 0..m {
                    for i in 0..k {
                        let (a, b, acc) = (x[r * stride + i], wt[i * m + j], want[r * m + j]);
                        want[r * m + j] = if fma { a.mul_add(b, acc) } else { acc + a * b };
                    }
                }
            }
            let mut backward = out.clone();
            matmul_acc(&x, stride, rows, k, &wt, m, &mut out, false);
            matmul_acc(&x, stride, rows, k, &wt, m, &mut backward, true);
            assert_eq!(out, want, "rows {rows} k {k} m {m}: same sums in the same order");
            assert_eq!(backward, want, "rows {rows} k {k} m {m}: the backward sweep too");
        }
    }
}
