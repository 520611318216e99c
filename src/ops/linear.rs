//! A fully connected layer, y = x·Wᵀ + b, as one CPU operation with a hand-written gradient.
//!
//! Composed from candle's operations (as [`BoundLinear`](crate::nn::BoundLinear) runs it on other
//! devices), the layer is a product with the transposed view Wᵀ and a broadcast addition.
//! Its backward pass then computes the input's gradient even when the input is data (the
//! MLPs' context frames: a product as large as the forward one, for nothing), and gets W's
//! gradient as (xᵀ·g)ᵀ, which the gradient store copies element by element into W's
//! layout. Here the gradient of x is computed only when x needs one, and W's directly as
//! gᵀ·x.
//!
//! The operation serves products small enough that candle runs them as one gemm call on
//! the calling thread ([`WHOLE_PRODUCT`]), and makes the same calls: the forward values, the
//! input gradient and the bias gradient (summed over the batch in order) are those of the
//! composed layer, and W's gradient sums the same products in the same order.

use super::gemm::{gemm_into, Mat};
use super::storage::{cpu_f32, with_f32};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

/// The most multiply-adds (batch · in · out) for which the layer runs as this operation:
/// below the vendored candle's split threshold (`MIN_SPLIT_MAT_MUL`, 2^24), under which a
/// product is one single-threaded gemm call. Larger products stay candle's, split over
/// rayon's threads.
pub const WHOLE_PRODUCT: usize = (1 << 24) - 1;

/// y = x·Wᵀ + b for `x` `[B, in]`, `weight` `[out, in]` and `bias` `[out]` (f32, CPU).
pub fn linear(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op3(&weight.contiguous()?, &bias.contiguous()?, LinearOp)
}

/// The operation behind [`linear`].
struct LinearOp;

/// (B, in, out) of a layer, checked.
fn dims(x: &Layout, w: &Layout, b: &Layout) -> Result<(usize, usize, usize)> {
    match (x.dims(), w.dims(), b.dims()) {
        (&[n, i], &[o, i2], &[o2]) if i == i2 && o == o2 => Ok((n, i, o)),
        (x, w, b) => candle_core::bail!("linear: input {x:?}, weight {w:?} and bias {b:?} do not fit"),
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "linear"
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
        let (n, i, o) = dims(l1, l2, l3)?;
        let (x, w, b) = (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?, cpu_f32(s3, l3, self.name())?);
        let mut y = vec![0f32; n * o];
        // x [n×i] · Wᵀ [i×o]: Wᵀ read in place (element (k, j) at w[j·i + k]).
        gemm_into(n, o, i, &mut y, o, false, Mat { data: x, rs: i, cs: 1 }, Mat { data: w, rs: 1, cs: i });
        for row in y.chunks_exact_mut(o.max(1)) {
            row.iter_mut().zip(b).for_each(|(v, b)| *v += b);
        }
        Ok((CpuStorage::F32(y), Shape::from((n, o))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, i, o) = dims(x.layout(), weight.layout(), bias.layout())?;
        let wants_dx = x.track_op();
        let (dx, dw, db) = with_f32([x, weight, grad], |[x, w, g]| {
            let dx = wants_dx.then(|| {
                let mut dx = vec![0f32; n * i];
                gemm_into(n, i, o, &mut dx, i, false, Mat { data: g, rs: o, cs: 1 }, Mat { data: w, rs: i, cs: 1 });
                dx
            });
            // gᵀ [o×n] · x [n×i], gᵀ read in place.
            let mut dw = vec![0f32; o * i];
            gemm_into(o, i, n, &mut dw, i, false, Mat { data: g, rs: 1, cs: o }, Mat { data: x, rs: i, cs: 1 });
            let mut db = vec![0f32; o];
            for row in g.chunks_exact(o.max(1)) {
                db.iter_mut().zip(row).for_each(|(s, v)| *s += v);
            }
            (dx, dw, db)
        })?;
        let dev = x.device();
        Ok((
            dx.map(|dx| Tensor::from_vec(dx, (n, i), dev)).transpose()?,
            Some(Tensor::from_vec(dw, (o, i), dev)?),
            Some(Tensor::from_vec(db, o, dev)?),
        ))
    }
}
