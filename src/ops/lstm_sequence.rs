//! An LSTM layer run over a whole sequence at once, as one CPU operation with a hand-written
//! gradient (backpropagation through time).
//!
//! Where every input of a layer is known before the recurrence starts (SVG's teacher-forced
//! training: the frame encodings, z from the posterior, the poses), the input projection
//! x·W_ihᵀ is one matrix product over all T·B rows, and only h·W_hhᵀ stays step by step. Step
//! by step in candle, each of T steps also adds its own weight gradients into the running sums
//! (a new tensor per step and weight); here the gradient of W_hh is one product over all steps,
//! and the input projection's is left to candle's matmul over all rows.
//!
//! The output packs, per row of `[T, B, ·]`, the activated gates (i, f, g, o: 4H), the cell
//! state c (H) and the output h (H); [`lstm_sequence`] returns the h part. The work is split
//! over the four gates (forward) and their weight rows (backward), never inside a sum, so the
//! values do not depend on the thread count.

use super::fastmath::{sigmoid_in_place, tanh_in_place};
use super::gemm::{gemm_into, Mat};
use super::storage::{cpu_f32, with_f32};
use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The outputs h `[T, B, H]` of an LSTM layer from the zero state, given the input projections
/// `pre` `[T, B, 4H]` (x·W_ihᵀ, gates ordered i, f, g, o), the recurrent weight `w_hh`
/// `[4H, H]` and the summed biases `bias` `[4H]`. CPU f32 only (see [`super::path`]).
pub fn lstm_sequence(pre: &Tensor, w_hh: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let hd = w_hh.dims2()?.1;
    let packed = pre.contiguous()?.apply_op3(&w_hh.contiguous()?, &bias.contiguous()?, Sequence)?;
    packed.narrow(2, 5 * hd, hd)
}

/// (T, B, H) of the operation's inputs, checked.
fn dims(pre: &Layout, w_hh: &Layout, bias: &Layout) -> Result<(usize, usize, usize)> {
    match (pre.dims(), w_hh.dims(), bias.dims()) {
        (&[t, b, g], &[g2, hd], &[g3]) if g == 4 * hd && g2 == g && g3 == g => Ok((t, b, hd)),
        (p, w, bi) => candle_core::bail!("lstm sequence: inputs {p:?}, W_hh {w:?} and bias {bi:?} do not fit"),
    }
}

/// The operation behind [`lstm_sequence`].
struct Sequence;

impl CustomOp3 for Sequence {
    fn name(&self) -> &'static str {
        "lstm-sequence"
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
        let (t, b, hd) = dims(l1, l2, l3)?;
        let (pre, w_hh, bias) =
            (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?, cpu_f32(s3, l3, self.name())?);
        let (g4, row) = (4 * hd, 6 * hd);
        let mut out = vec![0f32; t * b * row];
        let mut gates = vec![vec![0f32; b * hd]; 4]; // gate q of row r at [q][r·H ..]

        // Each gate's block of W_hh transposed once, so that the step products read it in the
        // layout gemm multiplies from (read as it is, gemm would repack it every step).
        let mut w_t = vec![0f32; g4 * hd];
        for (q, block) in w_t.chunks_mut(hd * hd).enumerate() {
            for (j, row) in block.chunks_mut(hd).enumerate() {
                row.iter_mut().enumerate().for_each(|(i, v)| *v = w_hh[(q * hd + i) * hd + j]);
            }
        }
        for step in 0..t {
            let (done, rest) = out.split_at_mut(step * b * row);
            let prev = (step > 0).then(|| &done[(step - 1) * b * row..]);
            gates.par_iter_mut().enumerate().for_each(|(q, gate)| {
                for r in 0..b {
                    let src = &pre[(step * b + r) * g4 + q * hd..][..hd];
                    for ((o, &p), &bk) in
                        gate[r * hd..(r + 1) * hd].iter_mut().zip(src).zip(&bias[q * hd..(q + 1) * hd])
                    {
                        *o = p + bk;
                    }
                }
                if let Some(prev) = prev {
                    // gate += h_prev [B, H] · W_hh[q·H .. (q+1)·H]ᵀ [H, H]
                    let h_prev = Mat { data: &prev[5 * hd..], rs: row, cs: 1 };
                    let w = Mat { data: &w_t[q * hd * hd..], rs: hd, cs: 1 };
                    gemm_into(b, hd, hd, gate, hd, true, h_prev, w);
                }
                if q == 2 {
                    tanh_in_place(gate);
                } else {
                    sigmoid_in_place(gate);
                }
            });
            for r in 0..b {
                let cur = &mut rest[r * row..(r + 1) * row];
                for q in 0..4 {
                    cur[q * hd..(q + 1) * hd].copy_from_slice(&gates[q][r * hd..(r + 1) * hd]);
                }
                let c_prev = prev.map(|p| &p[r * row + 4 * hd..r * row + 5 * hd]);
                for k in 0..hd {
                    let (i, f, g) = (cur[k], cur[hd + k], cur[2 * hd + k]);
                    cur[4 * hd + k] = match c_prev {
                        Some(c) => f * c[k] + i * g,
                        None => i * g,
                    };
                }
                let (head, h) = cur.split_at_mut(5 * hd);
                h.copy_from_slice(&head[4 * hd..]);
                tanh_in_place(h);
                for (hk, &o) in h.iter_mut().zip(&head[3 * hd..4 * hd]) {
                    *hk *= o;
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((t, b, row))))
    }

    fn bwd(
        &self,
        pre: &Tensor,
        w_hh: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (t, b, hd) = dims(pre.layout(), w_hh.layout(), bias.layout())?;
        let (g4, row) = (4 * hd, 6 * hd);
        let (dpre, dw, dbias) = with_f32([w_hh, res, grad], |[w_hh, res, grad]| {
            let mut dpre = vec![0f32; t * b * g4];
            let (mut dh_next, mut dc_next) = (vec![0f32; b * hd], vec![0f32; b * hd]);
            let mut tc = vec![0f32; hd];
            for step in (0..t).rev() {
                for r in 0..b {
                    let at = (step * b + r) * row;
                    let (cur, g) = (&res[at..at + row], &grad[at..at + row]);
                    let c_prev = (step > 0).then(|| &res[at - b * row + 4 * hd..at - b * row + 5 * hd]);
                    tc.copy_from_slice(&cur[4 * hd..5 * hd]);
                    tanh_in_place(&mut tc);
                    let d = &mut dpre[(step * b + r) * g4..(step * b + r + 1) * g4];
                    for k in 0..hd {
                        let (i, f, gg, o) = (cur[k], cur[hd + k], cur[2 * hd + k], cur[3 * hd + k]);
                        let dh = g[5 * hd + k] + dh_next[r * hd + k];
                        let dc = dh * o * (1.0 - tc[k] * tc[k]) + dc_next[r * hd + k] + g[4 * hd + k];
                        dc_next[r * hd + k] = dc * f;
                        let df = c_prev.map_or(0.0, |c| dc * c[k]) + g[hd + k];
                        let (di, dg, do_) = (dc * gg + g[k], dc * i + g[2 * hd + k], dh * tc[k] + g[3 * hd + k]);
                        d[k] = di * i * (1.0 - i);
                        d[hd + k] = df * f * (1.0 - f);
                        d[2 * hd + k] = dg * (1.0 - gg * gg);
                        d[3 * hd + k] = do_ * o * (1.0 - o);
                    }
                }
                if step > 0 {
                    // dh_{t−1} = dpre_t [B, 4H] · W_hh [4H, H]
                    let d = Mat { data: &dpre[step * b * g4..], rs: g4, cs: 1 };
                    gemm_into(b, hd, g4, &mut dh_next, hd, false, d, Mat { data: w_hh, rs: hd, cs: 1 });
                }
            }
            // dW_hh = Σ_{t ≥ 1} dpre_tᵀ · h_{t−1}: one product over (T−1)·B rows, by gate rows.
            let mut dw = vec![0f32; g4 * hd];
            if t > 1 {
                dw.par_chunks_mut(hd * hd).enumerate().for_each(|(q, block)| {
                    let d = Mat { data: &dpre[b * g4 + q * hd..], rs: 1, cs: g4 };
                    let h = Mat { data: &res[5 * hd..], rs: row, cs: 1 };
                    gemm_into(hd, hd, (t - 1) * b, block, hd, false, d, h);
                });
            }
            let mut dbias = vec![0f32; g4];
            for d in dpre.chunks_exact(g4) {
                for (s, &v) in dbias.iter_mut().zip(d) {
                    *s += v;
                }
            }
            (dpre, dw, dbias)
        })?;
        let dev = pre.device();
        Ok((
            Some(Tensor::from_vec(dpre, (t, b, g4), dev)?),
            Some(Tensor::from_vec(dw, (g4, hd), dev)?),
            Some(Tensor::from_vec(dbias, g4, dev)?),
        ))
    }
}
