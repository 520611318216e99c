//! CDNA's mask compositing as one CPU operation with a hand-written gradient:
//! `y = Σₘ softmaxₘ(logits) · candidateₘ`, the softmax over the masks at every pixel.
//!
//! From candle's operations this is a maximum and a sum over dim 1 (strided reductions),
//! five element-wise passes and a broadcast product summed over dim 1 forward, and more
//! strided reductions backward, which candle runs on one thread. At 64×64, with the kernel
//! application before it, that was 61 ms per rollout step on one thread (`cargo bench
//! --bench cdna`, "kernels + masks + compositing"), 1.2 s of a training step. Here it is one
//! pass forward and one backward per window, windows in parallel. Every sum runs over the
//! masks in order, so nothing depends on the thread count.

use super::storage::{cpu_f32, with_f32};
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// `Σₘ softmaxₘ(logits)[b, m, p] · candidates[b, m, c, p]`: `candidates` `[B, M, C, H, W]`,
/// `logits` `[B, M, H, W]` → `[B, C, H, W]`, gradients to both. CPU f32 only (see
/// [`super::path`]).
pub fn composite(candidates: &Tensor, logits: &Tensor) -> Result<Tensor> {
    candidates.contiguous()?.apply_op2(&logits.contiguous()?, Composite)
}

/// The operation behind [`composite`].
struct Composite;

/// (B, M, C, pixels) of `candidates` and `logits` that fit each other.
fn sizes(candidates: &Layout, logits: &Layout) -> Result<(usize, usize, usize, usize)> {
    match (candidates.dims(), logits.dims()) {
        (&[b, m, c, h, w], &[b2, m2, h2, w2]) if (b, m, h, w) == (b2, m2, h2, w2) => Ok((b, m, c, h * w)),
        (a, l) => candle_core::bail!("composite: candidates {a:?} and mask logits {l:?} do not fit"),
    }
}

/// The softmax over the `m` masks of one window's logits `[m, p]`, into `a` `[m, p]`.
fn softmax_masks(logits: &[f32], m: usize, p: usize, a: &mut [f32]) {
    let mut max = logits[..p].to_vec();
    for l in logits.chunks(p).skip(1) {
        max.iter_mut().zip(l).for_each(|(mx, &v)| *mx = mx.max(v));
    }
    let mut sum = vec![0f32; p];
    for (ak, l) in a.chunks_mut(p).zip(logits.chunks(p)).take(m) {
        for ((e, &v), (&mx, s)) in ak.iter_mut().zip(l).zip(max.iter().zip(sum.iter_mut())) {
            *e = (v - mx).exp();
            *s += *e;
        }
    }
    for ak in a.chunks_mut(p) {
        ak.iter_mut().zip(&sum).for_each(|(e, &s)| *e /= s);
    }
}

impl CustomOp2 for Composite {
    fn name(&self) -> &'static str {
        "cdna-composite"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, m, c, p) = sizes(l1, l2)?;
        let (cand, logits) = (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?);
        let mut y = vec![0f32; b * c * p];
        y.par_chunks_mut(c * p).enumerate().for_each(|(i, yi)| {
            let mut a = vec![0f32; m * p];
            softmax_masks(&logits[i * m * p..][..m * p], m, p, &mut a);
            for (k, ak) in a.chunks(p).enumerate() {
                let ck = &cand[(i * m + k) * c * p..][..c * p];
                for (yc, cc) in yi.chunks_mut(p).zip(ck.chunks(p)) {
                    yc.iter_mut().zip(ak.iter().zip(cc)).for_each(|(o, (&w, &v))| *o += w * v);
                }
            }
        });
        let (_, _, _, h, w) = l1.shape().dims5()?;
        Ok((CpuStorage::F32(y), Shape::from((b, c, h, w))))
    }

    fn bwd(
        &self,
        cand: &Tensor,
        logits: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, m, c, p) = sizes(cand.layout(), logits.layout())?;
        let (dcand, dlogits) = with_f32([cand, logits, grad], |[cand, logits, dy]| {
            let mut dcand = vec![0f32; b * m * c * p];
            let mut dlogits = vec![0f32; b * m * p];
            dcand.par_chunks_mut(m * c * p).zip(dlogits.par_chunks_mut(m * p)).enumerate().for_each(
                |(i, (dci, dli))| {
                    let mut a = vec![0f32; m * p];
                    softmax_masks(&logits[i * m * p..][..m * p], m, p, &mut a);
                    let dyi = &dy[i * c * p..][..c * p];
                    // da_k = Σ_c dy·candidate_k (into dli), dcandidate_k = a_k·dy.
                    for (k, (ak, dak)) in a.chunks(p).zip(dli.chunks_mut(p)).enumerate() {
                        let ck = &cand[(i * m + k) * c * p..][..c * p];
                        let dck = &mut dci[k * c * p..][..c * p];
                        for ((dc, cc), d) in dck.chunks_mut(p).zip(ck.chunks(p)).zip(dyi.chunks(p)) {
                            for (((o, &v), &g), (&w, da)) in
                                dc.iter_mut().zip(cc).zip(d).zip(ak.iter().zip(dak.iter_mut()))
                            {
                                *o = w * g;
                                *da += g * v;
                            }
                        }
                    }
                    // dlogit_k = a_k·(da_k − Σ_k' a_k'·da_k').
                    let mut dot = vec![0f32; p];
                    for (ak, dak) in a.chunks(p).zip(dli.chunks(p)) {
                        dot.iter_mut().zip(ak.iter().zip(dak)).for_each(|(s, (&w, &da))| *s += w * da);
                    }
                    for (ak, dak) in a.chunks(p).zip(dli.chunks_mut(p)) {
                        dak.iter_mut().zip(ak.iter().zip(&dot)).for_each(|(da, (&w, &s))| *da = w * (*da - s));
                    }
                },
            );
            (dcand, dlogits)
        })?;
        Ok((
            Some(Tensor::from_vec(dcand, cand.shape(), cand.device())?),
            Some(Tensor::from_vec(dlogits, logits.shape(), logits.device())?),
        ))
    }
}
