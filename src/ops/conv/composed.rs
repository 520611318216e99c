//! The convolution and ConvLSTM step of [`super::run`] as candle operations, for devices
//! without the CPU kernels (a GPU) and for the CPU when the composed path is forced
//! ([`crate::ops::path`]). Same function, same gradients: the channel groups are
//! concatenated (constant planes broadcast, without gradient), the kernel matrix is unpacked
//! into PyTorch's weight and bias, and candle's `conv2d` does the convolution.

use super::channels::{Channels, ConvLstmState};
use candle_core::{Result, Tensor};

/// [`super::run`] on candle operations: `wb` is the kernel matrix `[cout, in_ch·k·k + 1]`.
pub(super) fn run(
    wb: &Tensor,
    k: usize,
    in_ch: usize,
    inputs: &[Channels],
    lstm: Option<(usize, &ConvLstmState)>,
    relu: bool,
) -> Result<Tensor> {
    let state = lstm.and_then(|(_, s)| s.0.as_ref());
    let Some((batch, h, w)) = image_size(inputs, state)? else {
        candle_core::bail!("a convolution needs an image input")
    };
    let mut parts = Vec::with_capacity(inputs.len() + 1);
    for input in inputs {
        parts.push(match input {
            Channels::All(t) => (*t).clone(),
            Channels::Hidden(s) => {
                s.h()?.ok_or_else(|| candle_core::Error::Msg("Channels::Hidden of a zero ConvLSTM state".into()))?
            }
            Channels::Constant(v) => {
                let (b, count) = v.dims2()?;
                if b != batch {
                    candle_core::bail!("constant planes for {b} images, the batch has {batch}");
                }
                v.detach().to_dtype(wb.dtype())?.reshape((b, count, 1, 1))?.broadcast_as((b, count, h, w))?
            }
        });
    }
    // A zero ConvLSTM state contributes nothing: its kernel columns are dropped instead.
    let skipped = match lstm {
        Some((hidden, ConvLstmState(None))) => hidden,
        _ => 0,
    };
    if let Some((hidden, ConvLstmState(Some(s)))) = lstm {
        parts.push(s.narrow(1, 0, hidden)?);
    }
    let x = if parts.len() == 1 { parts.remove(0) } else { Tensor::cat(&parts, 1)? };
    let channels = x.dims4()?.1 + skipped;
    if channels != in_ch {
        candle_core::bail!("the inputs have {channels} channels, the layer takes {in_ch}");
    }
    let cout = wb.dims2()?.0;
    let weight =
        wb.narrow(1, 0, in_ch * k * k)?.reshape((cout, in_ch, k, k))?.narrow(1, 0, in_ch - skipped)?.contiguous()?;
    let bias = wb.narrow(1, in_ch * k * k, 1)?.reshape((1, cout, 1, 1))?;
    let y = x.contiguous()?.conv2d(&weight, k / 2, 1, 1, 1)?.broadcast_add(&bias)?;
    match lstm {
        None if relu => y.relu(),
        None => Ok(y),
        Some((hidden, state)) => lstm_gates(&y, state.c()?.as_ref(), hidden),
    }
}

/// The (batch, height, width) of the first image input, or of the ConvLSTM state.
fn image_size(inputs: &[Channels], state: Option<&Tensor>) -> Result<Option<(usize, usize, usize)>> {
    let mut size = None;
    for t in inputs.iter().filter_map(|i| match i {
        Channels::All(t) => Some(*t),
        Channels::Hidden(s) => s.0.as_ref(),
        Channels::Constant(_) => None,
    }) {
        let (b, _, h, w) = t.dims4()?;
        match size {
            Some(s) if s != (b, h, w) => {
                candle_core::bail!("conv inputs of different sizes: {:?} and {:?}", s, (b, h, w))
            }
            _ => size = Some((b, h, w)),
        }
    }
    if let (None, Some(s)) = (size, state) {
        let (b, _, h, w) = s.dims4()?;
        size = Some((b, h, w));
    }
    Ok(size)
}

/// The ConvLSTM gate update on the pre-activations `[B, 4·hidden, H, W]` (i, f, o, g):
/// c' = σ(f)·c + σ(i)·tanh(g), h' = σ(o)·tanh(c'); returns the state `[B, 2·hidden, H, W]`
/// (h' then c'). `c = None` is the zero cell.
fn lstm_gates(gates: &Tensor, c: Option<&Tensor>, hidden: usize) -> Result<Tensor> {
    let sig = candle_nn::ops::sigmoid(&gates.narrow(1, 0, 3 * hidden)?)?;
    let (i, f, o) = (sig.narrow(1, 0, hidden)?, sig.narrow(1, hidden, hidden)?, sig.narrow(1, 2 * hidden, hidden)?);
    let ig = (i * gates.narrow(1, 3 * hidden, hidden)?.tanh()?)?;
    let c_new = match c {
        Some(c) => ((f * c)? + ig)?,
        None => ig,
    };
    let h_new = (o * c_new.tanh()?)?;
    Tensor::cat(&[h_new, c_new], 1)
}
