//! The LSTM gate arithmetic (gates i, f, g, o, PyTorch's order): three CPU operations with
//! hand-written gradients, the same arithmetic on plain rows for the fused kernels, and the
//! composed form that every device runs.

use super::fastmath::{sigmoid_in_place, tanh_in_place};
use super::storage::{cpu_f32, with_f32};
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

/// The LSTM gate arithmetic as composed tensor operations: from pre-activation gates
/// `[B, 4H]` (i, f, g, o, bias included) and the previous cell state (`None`: zero) to (h, c).
pub fn lstm_gates_composed(gates: &Tensor, c_prev: Option<&Tensor>, hd: usize) -> Result<(Tensor, Tensor)> {
    let input_forget = candle_nn::ops::sigmoid(&gates.narrow(1, 0, 2 * hd)?)?;
    let i = input_forget.narrow(1, 0, hd)?;
    let g = gates.narrow(1, 2 * hd, hd)?.tanh()?;
    let o = candle_nn::ops::sigmoid(&gates.narrow(1, 3 * hd, hd)?)?;
    let c = match c_prev {
        Some(c) => ((input_forget.narrow(1, hd, hd)? * c)? + (i * g)?)?,
        None => (i * g)?,
    };
    let h = (o * c.tanh()?)?;
    Ok((h, c))
}

/// The activated gates `[B, 4H]`: σ(i), σ(f), tanh(g), σ(o) of `pre + bias` (pre `[B, 4H]`,
/// bias `[4H]`), as one CPU operation with a hand-written gradient (from its output, so the
/// backward pass evaluates no exponential).
pub fn lstm_activations(pre: &Tensor, bias: &Tensor) -> Result<Tensor> {
    pre.contiguous()?.apply_op2(&bias.contiguous()?, Activations)
}

/// c' = f·c + i·g from activated gates `[B, 4H]` and the cell state c `[B, H]`, as one CPU
/// operation with a hand-written gradient.
pub fn lstm_cell_state(act: &Tensor, c: &Tensor) -> Result<Tensor> {
    act.contiguous()?.apply_op2(&c.contiguous()?, CellState)
}

/// h = o·tanh(c') from activated gates `[B, 4H]` and the new cell state c' `[B, H]`, as one
/// CPU operation with a hand-written gradient.
pub fn lstm_hidden(act: &Tensor, c: &Tensor) -> Result<Tensor> {
    act.contiguous()?.apply_op2(&c.contiguous()?, Hidden)
}

/// One row of LSTM gates, in place: `row` (`[4H]` pre-activations, gates i, f, g, o) plus
/// `bias`, then σ(i), σ(f), tanh(g), σ(o).
#[inline(always)]
pub(crate) fn activate_gates(row: &mut [f32], bias: &[f32]) {
    let hd = row.len() / 4;
    row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    let (input_forget, rest) = row.split_at_mut(2 * hd);
    let (g, o) = rest.split_at_mut(hd);
    sigmoid_in_place(input_forget);
    tanh_in_place(g);
    sigmoid_in_place(o);
}

/// One row's LSTM state update from activated gates `act` (`[4H]`): `c` (the old cell
/// state; zeros for the zero state) becomes c' = f·c + i·g, and `h` becomes o·tanh(c')
/// (`tanh_c`: H values of scratch).
#[inline(always)]
pub(crate) fn update_cell(act: &[f32], c: &mut [f32], h: &mut [f32], tanh_c: &mut [f32]) {
    let hd = c.len();
    for k in 0..hd {
        c[k] = act[hd + k] * c[k] + act[k] * act[2 * hd + k];
    }
    tanh_c.copy_from_slice(c);
    tanh_in_place(tanh_c);
    for k in 0..hd {
        h[k] = tanh_c[k] * act[3 * hd + k];
    }
}

/// Gates `[B, 4H]` checked against a state `[B, H]` or a bias `[4H]`: (B, H).
fn gate_dims(gates: &Layout, other: &Layout, op: &str) -> Result<(usize, usize)> {
    match (gates.dims(), other.dims()) {
        (&[b, g], &[b2, hd]) if b == b2 && g == 4 * hd => Ok((b, hd)),
        (&[b, g], &[g2]) if g == g2 && g % 4 == 0 => Ok((b, g / 4)),
        (g, c) => candle_core::bail!("{op}: gates {g:?} and {c:?} do not fit"),
    }
}

/// The operation behind [`lstm_activations`].
struct Activations;

impl CustomOp2 for Activations {
    fn name(&self) -> &'static str {
        "lstm-activations"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, hd) = gate_dims(l1, l2, self.name())?;
        let (pre, bias) = (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?);
        let mut out = vec![0f32; b * 4 * hd];
        for (row, orow) in pre.chunks_exact(4 * hd).zip(out.chunks_exact_mut(4 * hd)) {
            orow.copy_from_slice(row);
            activate_gates(orow, bias);
        }
        Ok((CpuStorage::F32(out), Shape::from((b, 4 * hd))))
    }

    fn bwd(
        &self,
        pre: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, g4) = pre.dims2()?;
        let hd = g4 / 4;
        let (dpre, dbias) = with_f32([res, grad], |[act, d]| {
            let mut dpre = Vec::with_capacity(b * g4);
            let mut dbias = vec![0f32; g4];
            for (arow, drow) in act.chunks_exact(g4).zip(d.chunks_exact(g4)) {
                for (k, (&a, &dk)) in arow.iter().zip(drow).enumerate() {
                    let v = if (2 * hd..3 * hd).contains(&k) { dk * (1.0 - a * a) } else { dk * a * (1.0 - a) };
                    dpre.push(v);
                    dbias[k] += v;
                }
            }
            (dpre, dbias)
        })?;
        Ok((Some(Tensor::from_vec(dpre, (b, g4), pre.device())?), Some(Tensor::from_vec(dbias, g4, bias.device())?)))
    }
}

/// The operation behind [`lstm_cell_state`].
struct CellState;

impl CustomOp2 for CellState {
    fn name(&self) -> &'static str {
        "lstm-cell-state"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, hd) = gate_dims(l1, l2, self.name())?;
        let (act, c) = (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?);
        let mut out = Vec::with_capacity(b * hd);
        for (a, cr) in act.chunks_exact(4 * hd).zip(c.chunks_exact(hd)) {
            for k in 0..hd {
                out.push(a[hd + k] * cr[k] + a[k] * a[2 * hd + k]);
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, hd))))
    }

    fn bwd(&self, act: &Tensor, c: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, hd) = c.dims2()?;
        let (dact, dc) = with_f32([act, c, grad], |[act, c, dcn]| {
            let mut dact = vec![0f32; b * 4 * hd];
            let mut dc = Vec::with_capacity(b * hd);
            for r in 0..b {
                let a = &act[r * 4 * hd..(r + 1) * 4 * hd];
                let da = &mut dact[r * 4 * hd..(r + 1) * 4 * hd];
                for k in 0..hd {
                    let d = dcn[r * hd + k];
                    da[k] = d * a[2 * hd + k];
                    da[hd + k] = d * c[r * hd + k];
                    da[2 * hd + k] = d * a[k];
                    dc.push(d * a[hd + k]);
                }
            }
            (dact, dc)
        })?;
        Ok((Some(Tensor::from_vec(dact, (b, 4 * hd), act.device())?), Some(Tensor::from_vec(dc, (b, hd), c.device())?)))
    }
}

/// The operation behind [`lstm_hidden`].
struct Hidden;

impl CustomOp2 for Hidden {
    fn name(&self) -> &'static str {
        "lstm-hidden"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, hd) = gate_dims(l1, l2, self.name())?;
        let (act, c) = (cpu_f32(s1, l1, self.name())?, cpu_f32(s2, l2, self.name())?);
        let mut out = c.to_vec();
        tanh_in_place(&mut out);
        for (a, orow) in act.chunks_exact(4 * hd).zip(out.chunks_exact_mut(hd)) {
            for (o, &og) in orow.iter_mut().zip(&a[3 * hd..]) {
                *o *= og;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((b, hd))))
    }

    fn bwd(&self, act: &Tensor, c: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (b, hd) = c.dims2()?;
        let (dact, dc) = with_f32([act, c, grad], |[act, c, dh]| {
            let mut t = c.to_vec();
            tanh_in_place(&mut t);
            let mut dact = vec![0f32; b * 4 * hd];
            let mut dc = vec![0f32; b * hd];
            for r in 0..b {
                let o = &act[r * 4 * hd + 3 * hd..(r + 1) * 4 * hd];
                let do_ = &mut dact[r * 4 * hd + 3 * hd..(r + 1) * 4 * hd];
                let rows = r * hd..(r + 1) * hd;
                for k in 0..hd {
                    let (tk, d) = (t[rows.start + k], dh[rows.start + k]);
                    do_[k] = d * tk;
                    dc[rows.start + k] = d * o[k] * (1.0 - tk * tk);
                }
            }
            (dact, dc)
        })?;
        Ok((Some(Tensor::from_vec(dact, (b, 4 * hd), act.device())?), Some(Tensor::from_vec(dc, (b, hd), c.device())?)))
    }
}
