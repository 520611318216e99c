//! Convolution layers with parameters: PyTorch's `nn.Conv2d` (stride 1, "same" padding) and
//! the study's ConvLSTM cell, on the operations of [`crate::ops::conv`]. Weights use
//! PyTorch's layout, default initialisation (drawn from the seeded [`ParamStore`]) and
//! parameter names.

use super::mode::{weight_for, Mode};
use super::param::ParamStore;
use crate::ops::conv::{conv2d, conv_lstm_step, Channels, ConvLstmState, ConvWeights};
use candle_core::{Result, Tensor};

/// A 2-D convolution, stride 1, "same" padding, with bias: PyTorch's
/// `nn.Conv2d(in, out, k, padding=k//2)` (weight `[out, in, k, k]`).
pub struct Conv2d {
    weight: Tensor,
    bias: Tensor,
}

impl Conv2d {
    /// Registers `<name>.weight` `[out, in, k, k]` and `<name>.bias` `[out]`, both
    /// U(−1/√fan_in, 1/√fan_in) with fan_in = in·k·k (PyTorch's default).
    pub fn new(p: &mut ParamStore, name: &str, in_ch: usize, out_ch: usize, k: usize) -> Result<Self> {
        if k.is_multiple_of(2) {
            candle_core::bail!("conv {name}: the kernel size {k} must be odd for \"same\" padding");
        }
        let bound = 1.0 / ((in_ch * k * k) as f64).sqrt();
        let weight = p.uniform(&format!("{name}.weight"), &[out_ch, in_ch, k, k], bound)?;
        let bias = p.uniform(&format!("{name}.bias"), &[out_ch], bound)?;
        Ok(Conv2d { weight, bias })
    }

    /// The layer as used in one forward pass (weight and bias packed into one matrix once,
    /// and transformed once where its calls take the Winograd path).
    pub fn bind(&self, mode: Mode) -> Result<BoundConv2d> {
        Ok(BoundConv2d { weights: ConvWeights::new(&weight_for(&self.weight, mode), &weight_for(&self.bias, mode))? })
    }
}

/// A [`Conv2d`] bound for one forward pass.
pub struct BoundConv2d {
    weights: ConvWeights,
}

impl BoundConv2d {
    /// Applies the layer to the concatenation of `inputs` (`[B, in, H, W]` in all) →
    /// `[B, out, H, W]`.
    pub fn forward(&self, inputs: &[Channels]) -> Result<Tensor> {
        conv2d(&self.weights, inputs, false)
    }

    /// ReLU of [`BoundConv2d::forward`], fused.
    pub fn forward_relu(&self, inputs: &[Channels]) -> Result<Tensor> {
        conv2d(&self.weights, inputs, true)
    }
}

/// A ConvLSTM cell (STUDY §4): one convolution over concat(input, h) to 4·hidden channels,
/// "same" padding, with bias; gates split i, f, o, g (PyTorch's `torch.split` order); σ on
/// i, f, o, tanh on g; c' = f·c + i·g; h' = o·tanh(c'). Its convolution is `<name>.conv`, as
/// in the study's PyTorch `ConvLSTMCell`.
pub struct ConvLstmCell {
    conv: Conv2d,
    hidden: usize,
}

impl ConvLstmCell {
    /// Registers `<name>.conv.weight` `[4·hidden, input + hidden, k, k]` and
    /// `<name>.conv.bias` `[4·hidden]` (PyTorch's default initialisation).
    pub fn new(p: &mut ParamStore, name: &str, input: usize, hidden: usize, k: usize) -> Result<Self> {
        Ok(ConvLstmCell { conv: Conv2d::new(p, &format!("{name}.conv"), input + hidden, 4 * hidden, k)?, hidden })
    }

    /// [`ConvLstmCell::new`] with `forget_bias` added to the initial bias of the forget gate
    /// (output channels `hidden .. 2·hidden`): TensorFlow's `BasicConvLSTMCell` adds a
    /// constant forget bias (1.0) to f at every step, which with a trainable bias is the same
    /// function and the same Adam trajectory as starting that bias slice `forget_bias` higher.
    pub fn with_forget_bias(
        p: &mut ParamStore,
        name: &str,
        input: usize,
        hidden: usize,
        k: usize,
        forget_bias: f64,
    ) -> Result<Self> {
        let cell = ConvLstmCell::new(p, name, input, hidden, k)?;
        p.shift(&format!("{name}.conv.bias"), hidden..2 * hidden, forget_bias)?;
        Ok(cell)
    }

    /// The cell as used in one forward pass.
    pub fn bind(&self, mode: Mode) -> Result<BoundConvLstmCell> {
        Ok(BoundConvLstmCell { conv: self.conv.bind(mode)?, hidden: self.hidden })
    }
}

/// A [`ConvLstmCell`] bound for one forward pass.
pub struct BoundConvLstmCell {
    conv: BoundConv2d,
    hidden: usize,
}

impl BoundConvLstmCell {
    /// One step on the concatenation of `inputs` (the cell's input channels in all): returns
    /// the new state; its h is the step's output. Besides constant groups, `inputs` may hold
    /// one tensor group (two from the zero state).
    pub fn step(&self, inputs: &[Channels], state: &ConvLstmState) -> Result<ConvLstmState> {
        conv_lstm_step(&self.conv.weights, self.hidden, inputs, state)
    }
}
