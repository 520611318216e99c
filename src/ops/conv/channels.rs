//! The inputs of a convolution or ConvLSTM step: groups of channels read in place, and a
//! ConvLSTM's state as one tensor.

use candle_core::{Result, Tensor};

/// One group of input channels of a convolution or ConvLSTM step; a layer's input is its
/// groups concatenated in order, as `torch.cat(groups, 1)` would be. A layer reads at most
/// two tensors (a ConvLSTM's own state counts as one) and any number of constant groups.
#[derive(Clone, Copy)]
pub enum Channels<'a> {
    /// Every channel of a `[B, C, H, W]` tensor.
    All(&'a Tensor),
    /// The hidden state h of a (non-zero) ConvLSTM state.
    Hidden(&'a ConvLstmState),
    /// One constant plane per value of a `[B, N]` tensor, which gets no gradient (the
    /// study's tiled [state, action]). Constant groups must come first.
    Constant(&'a Tensor),
}

/// The state (h, c) of a ConvLSTM as one `[B, 2·hidden, H, W]` tensor (h's channels first);
/// [`ConvLstmState::zero`] is the all-zero state, kept symbolic so that the first step
/// convolves the input channels only.
#[derive(Clone)]
pub struct ConvLstmState(pub(super) Option<Tensor>);

impl ConvLstmState {
    /// The zero state, for any batch and image size.
    pub fn zero() -> Self {
        ConvLstmState(None)
    }

    /// The hidden state h `[B, hidden, H, W]` (a view), unless the state is zero.
    pub fn h(&self) -> Result<Option<Tensor>> {
        self.half(0)
    }

    /// The cell state c `[B, hidden, H, W]` (a view), unless the state is zero.
    pub fn c(&self) -> Result<Option<Tensor>> {
        self.half(1)
    }

    fn half(&self, which: usize) -> Result<Option<Tensor>> {
        self.0
            .as_ref()
            .map(|t| {
                let hidden = t.dims4()?.1 / 2;
                t.narrow(1, which * hidden, hidden)
            })
            .transpose()
    }
}
