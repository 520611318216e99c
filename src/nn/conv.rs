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
    /// The weight is stored `[in, out, 1, 1]` ([`Conv2d::transposed_1x1`]).
    transposed: bool,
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
        Ok(Conv2d { weight, bias, transposed: false })
    }

    /// A 1×1 convolution whose weight is stored as a transposed convolution's, `[in, out, 1,
    /// 1]`: PyTorch's `nn.ConvTranspose2d(in, out, 1)` and Chainer's `Deconvolution2D(in, out,
    /// 1)`, which with stride 1 are this convolution. Registers `<name>.weight` and
    /// `<name>.bias` `[out]` with PyTorch's transposed fan_in (out).
    pub fn transposed_1x1(p: &mut ParamStore, name: &str, in_ch: usize, out_ch: usize) -> Result<Self> {
        let bound = 1.0 / (out_ch as f64).sqrt();
        let weight = p.uniform(&format!("{name}.weight"), &[in_ch, out_ch, 1, 1], bound)?;
        let bias = p.uniform(&format!("{name}.bias"), &[out_ch], bound)?;
        Ok(Conv2d { weight, bias, transposed: true })
    }

    /// The weight `[out, in, k, k]` as used in `mode`.
    fn weight(&self, mode: Mode) -> Result<Tensor> {
        let w = weight_for(&self.weight, mode);
        if self.transposed {
            w.transpose(0, 1)?.contiguous()
        } else {
            Ok(w)
        }
    }

    /// The layer as used in one forward pass (weight and bias packed into one matrix once,
    /// and transformed once where its calls take the Winograd path).
    pub fn bind(&self, mode: Mode) -> Result<BoundConv2d> {
        Ok(BoundConv2d { weights: ConvWeights::new(&self.weight(mode)?, &weight_for(&self.bias, mode))? })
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

/// The order of a ConvLSTM's gates in its convolution's output channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateOrder {
    /// i, f, o, g: the study's PyTorch `ConvLSTMCell` (`torch.split` order).
    Ifog,
    /// j, i, f, o (j = g): TensorFlow's `BasicConvLSTMCell` and its Chainer port in the
    /// study's CDNA.
    Jifo,
}

/// A ConvLSTM cell (STUDY §4): one convolution over concat(input, h) to 4·hidden channels,
/// "same" padding, with bias; gates split i, f, o, g (PyTorch's `torch.split` order); σ on
/// i, f, o, tanh on g; c' = f·c + i·g; h' = o·tanh(c'). Its convolution is `<name>.conv`, as
/// in the study's PyTorch `ConvLSTMCell`. [`ConvLstmCell::with_gates`] takes the gates in
/// another order and adds a constant forget bias in the forward pass.
pub struct ConvLstmCell {
    conv: Conv2d,
    hidden: usize,
    gates: GateOrder,
    /// Added to the forget gate's pre-activation at every step.
    forget_bias: f64,
}

impl ConvLstmCell {
    /// Registers `<name>.conv.weight` `[4·hidden, input + hidden, k, k]` and
    /// `<name>.conv.bias` `[4·hidden]` (PyTorch's default initialisation).
    pub fn new(p: &mut ParamStore, name: &str, input: usize, hidden: usize, k: usize) -> Result<Self> {
        ConvLstmCell::with_gates(p, name, input, hidden, k, GateOrder::Ifog, 0.0)
    }

    /// [`ConvLstmCell::new`] with its gates in the convolution's outputs in `gates` order and
    /// `forget_bias` added to f at every step, in the forward pass, as TensorFlow's
    /// `BasicConvLSTMCell` and the study's Chainer port do (c' = c·σ(f + forget_bias) + ...):
    /// their trained weights then give their function.
    pub fn with_gates(
        p: &mut ParamStore,
        name: &str,
        input: usize,
        hidden: usize,
        k: usize,
        gates: GateOrder,
        forget_bias: f64,
    ) -> Result<Self> {
        let conv = Conv2d::new(p, &format!("{name}.conv"), input + hidden, 4 * hidden, k)?;
        Ok(ConvLstmCell { conv, hidden, gates, forget_bias })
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

    /// The cell as used in one forward pass: its convolution with the gates in i, f, o, g
    /// order and the forget bias added to f's bias.
    pub fn bind(&self, mode: Mode) -> Result<BoundConvLstmCell> {
        if self.gates == GateOrder::Ifog && self.forget_bias == 0.0 {
            return Ok(BoundConvLstmCell { conv: self.conv.bind(mode)?, hidden: self.hidden });
        }
        let h = self.hidden;
        let (mut w, mut b) = (self.conv.weight(mode)?, weight_for(&self.conv.bias, mode));
        if self.gates == GateOrder::Jifo {
            // [j, i, f, o] → [i, f, o, j]: the last three blocks, then the first.
            w = Tensor::cat(&[&w.narrow(0, h, 3 * h)?, &w.narrow(0, 0, h)?], 0)?;
            b = Tensor::cat(&[&b.narrow(0, h, 3 * h)?, &b.narrow(0, 0, h)?], 0)?;
        }
        let shift: Vec<f32> =
            (0..4 * h).map(|i| if (h..2 * h).contains(&i) { self.forget_bias as f32 } else { 0.0 }).collect();
        let shift = Tensor::from_vec(shift, 4 * h, b.device())?;
        let b = (b + shift)?;
        let conv = BoundConv2d { weights: ConvWeights::new(&w, &b)? };
        Ok(BoundConvLstmCell { conv, hidden: h })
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

#[cfg(test)]
mod tests {
    use super::{Conv2d, ConvLstmCell, GateOrder};
    use crate::nn::mode::Mode;
    use crate::nn::param::{Init, ParamStore};
    use crate::nn::strided::ConvTranspose2d;
    use crate::ops::conv::{Channels, ConvLstmState};
    use crate::ops::strided::ConvShape;
    use candle_core::{Device, Tensor};

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    /// Sets the variable `name` of `vars` to `value`.
    fn set(vars: &candle_nn::VarMap, name: &str, value: &Tensor) {
        vars.data().lock().unwrap()[name].set(value).unwrap();
    }

    /// A standard normal input of `shape`.
    fn normal(shape: &[usize]) -> Tensor {
        ParamStore::new(9, &Device::Cpu).normal("x", shape, 0.0, 1.0).unwrap()
    }

    #[test]
    fn jifo_gates_with_the_forget_bias_in_forward_are_the_ifog_cell_permuted() {
        let (input, h) = (2, 3);
        let mut p = ParamStore::new(3, &Device::Cpu);
        let jifo = ConvLstmCell::with_gates(&mut p, "a", input, h, 3, GateOrder::Jifo, 1.0).unwrap();
        let ifog = ConvLstmCell::new(&mut p, "b", input, h, 3).unwrap();
        let p = p.into_varmap();
        // b's gates [i, f, o, g] from a's [j, i, f, o], the forget bias moved into b's bias.
        let (w, b) = (jifo.conv.weight.clone(), jifo.conv.bias.clone());
        let reorder = |t: &Tensor| Tensor::cat(&[&t.narrow(0, h, 3 * h).unwrap(), &t.narrow(0, 0, h).unwrap()], 0);
        set(&p, "b.conv.weight", &reorder(&w).unwrap());
        let shifted = (reorder(&b).unwrap()
            + Tensor::new(&[0f32, 0., 0., 1., 1., 1., 0., 0., 0., 0., 0., 0.], &Device::Cpu))
        .unwrap();
        set(&p, "b.conv.bias", &shifted);
        let x = normal(&[2, input, 5, 4]);
        let (mut sa, mut sb) = (ConvLstmState::zero(), ConvLstmState::zero());
        let (ba, bb) = (jifo.bind(Mode::Eval).unwrap(), ifog.bind(Mode::Eval).unwrap());
        for _ in 0..2 {
            sa = ba.step(&[Channels::All(&x)], &sa).unwrap();
            sb = bb.step(&[Channels::All(&x)], &sb).unwrap();
        }
        let (ha, hb) = (sa.h().unwrap().unwrap(), sb.h().unwrap().unwrap());
        assert!(max_diff(&ha, &hb) < 1e-6, "{}", max_diff(&ha, &hb));
        // Without the permutation the cells differ.
        set(&p, "b.conv.weight", &w);
        let hc = ifog.bind(Mode::Eval).unwrap().step(&[Channels::All(&x)], &ConvLstmState::zero()).unwrap();
        let ha1 = ba.step(&[Channels::All(&x)], &ConvLstmState::zero()).unwrap();
        assert!(max_diff(&ha1.h().unwrap().unwrap(), &hc.h().unwrap().unwrap()) > 1e-3);
    }

    #[test]
    fn a_transposed_1x1_convolution_is_the_transposed_convolution() {
        let mut p = ParamStore::new(5, &Device::Cpu);
        let conv = Conv2d::transposed_1x1(&mut p, "a", 4, 3).unwrap();
        let shape = ConvShape { in_ch: 4, out_ch: 3, k: 1, stride: 1, padding: 0, output_padding: 0 };
        let reference = ConvTranspose2d::new(&mut p, "b", shape, Init::PyTorch).unwrap();
        let p = p.into_varmap();
        set(&p, "b.weight", &conv.weight);
        set(&p, "b.bias", &conv.bias);
        assert_eq!(conv.weight.dims(), [4, 3, 1, 1]);
        let x = normal(&[2, 4, 3, 5]);
        let got = conv.bind(Mode::Eval).unwrap().forward(&[Channels::All(&x)]).unwrap();
        let want = reference.forward(&x, Mode::Eval).unwrap();
        assert!(max_diff(&got, &want) < 1e-6, "{}", max_diff(&got, &want));
    }
}
