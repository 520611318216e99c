//! Matrix products on the CPU: strided views into f32 slices multiplied by the `gemm` crate
//! (the one candle itself uses, built with AVX-512), per-thread scratch buffers, and sums of
//! per-block partial results in a fixed order.

use gemm::Parallelism;
use rayon::prelude::*;
use std::cell::RefCell;

/// A strided read-only matrix view: element (i, j) at `data[i·rs + j·cs]`.
#[derive(Clone, Copy)]
pub struct Mat<'a> {
    /// The values.
    pub data: &'a [f32],
    /// Row stride.
    pub rs: usize,
    /// Column stride.
    pub cs: usize,
}

/// `dst[m×n] (row stride dst_rs) = [dst +] lhs[m×k] · rhs[k×n]`, bounds checked, on the
/// calling thread.
#[allow(clippy::too_many_arguments)]
pub fn gemm_into(m: usize, n: usize, k: usize, dst: &mut [f32], dst_rs: usize, accumulate: bool, lhs: Mat, rhs: Mat) {
    gemm_with(m, n, k, dst, dst_rs, accumulate, lhs, rhs, Parallelism::None)
}

/// [`gemm_into`] with gemm's `parallelism`. On rayon's threads gemm splits the output into
/// blocks and sums each value in the same order as on one thread, so the bits do not depend
/// on the thread count.
#[allow(clippy::too_many_arguments)]
pub fn gemm_with(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: Mat,
    rhs: Mat,
    parallelism: Parallelism,
) {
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
            parallelism,
        )
    }
}

thread_local! {
    /// Per-thread working buffers of the kernels, lent out by [`with_scratch`].
    static SCRATCH: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on a scratch buffer of `len` values (contents unspecified) lent by this thread's
/// pool; calls may nest, and a thread may run other work meanwhile (rayon work stealing
/// inside a parallel matrix multiply).
pub fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut buf = SCRATCH.with(|s| s.borrow_mut().pop()).unwrap_or_default();
    if buf.len() < len {
        buf.resize(len, 0.0);
    }
    let result = f(&mut buf[..len]);
    SCRATCH.with(|s| s.borrow_mut().push(buf));
    result
}

/// The element-wise sum of the consecutive blocks of `len` values in `blocks`, each element
/// summed first block to last (so the result does not depend on the thread count).
pub fn sum_blocks_in_order(blocks: &[f32], len: usize) -> Vec<f32> {
    const SPAN: usize = 4096;
    let count = blocks.len() / len.max(1);
    let mut out = vec![0f32; len];
    out.par_chunks_mut(SPAN).enumerate().for_each(|(i, span)| {
        let start = i * SPAN;
        span.copy_from_slice(&blocks[start..start + span.len()]);
        for block in 1..count {
            let src = &blocks[block * len + start..][..span.len()];
            span.iter_mut().zip(src).for_each(|(a, &b)| *a += b);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// gemm splits a product over threads by output blocks only: the same bits as on one.
    #[test]
    fn parallel_products_equal_the_serial_bits() {
        // (m, n, k): CDNA's 2×2 ConvLSTM over a batch of 8 (forward, weight gradient).
        for (m, n, k) in [(512, 32, 4800), (512, 4800, 32), (300, 200, 1000)] {
            let lhs: Vec<f32> = (0..m * k).map(|i| ((i * 7919 % 1000) as f32 - 500.0) * 1e-3).collect();
            let rhs: Vec<f32> = (0..k * n).map(|i| ((i * 104_729 % 997) as f32 - 498.0) * 1e-3).collect();
            let product = |threads: usize, parallel: bool| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let mut dst = vec![0.5f32; m * n];
                let (l, r) = (Mat { data: &lhs, rs: k, cs: 1 }, Mat { data: &rhs, rs: n, cs: 1 });
                let par = if parallel { Parallelism::Rayon(0) } else { Parallelism::None };
                pool.install(|| gemm_with(m, n, k, &mut dst, n, true, l, r, par));
                dst.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            };
            let serial = product(1, false);
            assert!(serial.iter().any(|&b| b != 0.5f32.to_bits()));
            for threads in [1, 2, 3] {
                assert!(product(threads, true) == serial, "{m}×{n}×{k} at {threads} threads");
            }
        }
    }
}
