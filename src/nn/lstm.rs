//! PyTorch's single-layer `nn.LSTM` (and `nn.LSTMCell`'s names): step by step, or over a
//! whole sequence known in advance.

use super::mode::{weight_for, Mode};
use super::param::ParamStore;
use crate::ops::lstm_gates::{lstm_activations, lstm_cell_state, lstm_gates_composed, lstm_hidden};
use crate::ops::{lstm_sequence, path};
use candle_core::{Result, Tensor};

/// One LSTM layer, PyTorch's single-layer `nn.LSTM`: two bias vectors, gates ordered
/// i, f, g, o in the `4·hidden` rows of each weight.
pub struct Lstm {
    weight_ih: Tensor,
    weight_hh: Tensor,
    bias_ih: Tensor,
    bias_hh: Tensor,
    hidden: usize,
}

impl Lstm {
    /// Registers `<name>.weight_ih_l0` `[4H, in]`, `<name>.weight_hh_l0` `[4H, H]`,
    /// `<name>.bias_ih_l0` and `<name>.bias_hh_l0` `[4H]`, all U(-1/√H, 1/√H) (PyTorch's default).
    pub fn new(p: &mut ParamStore, name: &str, in_dim: usize, hidden: usize) -> Result<Self> {
        Lstm::with_suffix(p, name, "_l0", in_dim, hidden)
    }

    /// The same layer under `nn.LSTMCell`'s parameter names (`<name>.weight_ih`,
    /// `<name>.weight_hh`, `<name>.bias_ih`, `<name>.bias_hh`), with the same initialisation.
    pub fn cell(p: &mut ParamStore, name: &str, in_dim: usize, hidden: usize) -> Result<Self> {
        Lstm::with_suffix(p, name, "", in_dim, hidden)
    }

    /// Registers the four tensors as `<name>.<tensor><suffix>`.
    fn with_suffix(p: &mut ParamStore, name: &str, suffix: &str, in_dim: usize, hidden: usize) -> Result<Self> {
        let bound = 1.0 / (hidden as f64).sqrt();
        Ok(Lstm {
            weight_ih: p.uniform(&format!("{name}.weight_ih{suffix}"), &[4 * hidden, in_dim], bound)?,
            weight_hh: p.uniform(&format!("{name}.weight_hh{suffix}"), &[4 * hidden, hidden], bound)?,
            bias_ih: p.uniform(&format!("{name}.bias_ih{suffix}"), &[4 * hidden], bound)?,
            bias_hh: p.uniform(&format!("{name}.bias_hh{suffix}"), &[4 * hidden], bound)?,
            hidden,
        })
    }

    /// weight_ih, weight_hh, bias_ih and bias_hh, as registered.
    pub fn parameters(&self) -> [&Tensor; 4] {
        [&self.weight_ih, &self.weight_hh, &self.bias_ih, &self.bias_hh]
    }

    /// The layer as used in one forward pass.
    pub fn bind(&self, mode: Mode) -> Result<BoundLstm> {
        let w_hh = weight_for(&self.weight_hh, mode);
        Ok(BoundLstm {
            w_ih_t: weight_for(&self.weight_ih, mode).t()?,
            w_hh_t: w_hh.t()?,
            w_hh,
            bias: (weight_for(&self.bias_ih, mode) + weight_for(&self.bias_hh, mode))?,
            hidden: self.hidden,
        })
    }
}

/// The hidden and cell state of an LSTM layer; [`LstmState::zero`] is the all-zero state
/// (kept symbolic so the first step skips the recurrent matmul).
#[derive(Clone)]
pub struct LstmState(Option<(Tensor, Tensor)>);

impl LstmState {
    /// The zero state, for any batch size.
    pub fn zero() -> Self {
        LstmState(None)
    }
}

/// An [`Lstm`] bound for one forward pass: transposed weight views and the two biases summed.
pub struct BoundLstm {
    w_ih_t: Tensor,
    w_hh_t: Tensor,
    /// W_hh as registered, for the sequence operation (its gradient then needs no transposed
    /// copies on the way back).
    w_hh: Tensor,
    bias: Tensor,
    hidden: usize,
}

impl BoundLstm {
    /// The whole sequence `xs` (`[T, B, in]`, every input known in advance) from the zero
    /// state: the outputs h `[T, B, H]`. On the CPU the input projection is one product over
    /// all rows and the recurrence one operation ([`lstm_sequence`]); elsewhere it is
    /// [`BoundLstm::step`] T times.
    pub fn sequence(&self, xs: &Tensor) -> Result<Tensor> {
        let (t, b, input) = xs.dims3()?;
        if path::fast(xs) {
            let pre = xs.reshape((t * b, input))?.matmul(&self.w_ih_t)?.reshape((t, b, 4 * self.hidden))?;
            return lstm_sequence::lstm_sequence(&pre, &self.w_hh, &self.bias);
        }
        let mut state = LstmState::zero();
        let mut hs = Vec::with_capacity(t);
        for i in 0..t {
            let (h, next) = self.step(&xs.get(i)?, &state)?;
            hs.push(h);
            state = next;
        }
        Tensor::stack(&hs, 0)
    }

    /// One time step on `x` (`[B, in]`): returns the output h (`[B, H]`) and the new state.
    ///
    /// On the CPU the gate arithmetic runs as three fused operations with hand-written
    /// gradients ([`lstm_activations`], [`lstm_cell_state`], [`lstm_hidden`]); on other
    /// devices (or with the composed path forced, [`path`]) as composed tensor
    /// operations ([`lstm_gates_composed`]).
    pub fn step(&self, x: &Tensor, state: &LstmState) -> Result<(Tensor, LstmState)> {
        let mut pre = x.matmul(&self.w_ih_t)?;
        if let Some((h, _)) = &state.0 {
            pre = (pre + h.matmul(&self.w_hh_t)?)?;
        }
        let (h, c) = if path::fast(&pre) {
            let act = lstm_activations(&pre, &self.bias)?;
            let c_prev = match &state.0 {
                Some((_, c)) => c.clone(),
                None => Tensor::zeros((x.dims()[0], self.hidden), pre.dtype(), pre.device())?,
            };
            let c = lstm_cell_state(&act, &c_prev)?;
            (lstm_hidden(&act, &c)?, c)
        } else {
            lstm_gates_composed(&pre.broadcast_add(&self.bias)?, state.0.as_ref().map(|(_, c)| c), self.hidden)?
        };
        Ok((h.clone(), LstmState(Some((h, c)))))
    }
}

#[cfg(test)]
mod tests {
    use super::{Lstm, LstmState};
    use crate::nn::mode::Mode;
    use crate::nn::param::ParamStore;
    use candle_core::{Device, Tensor, Var};

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        values(a).iter().zip(values(b)).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    /// The sequence operation against T steps of the layer's step-by-step form (candle's
    /// matmuls and the fused gate operations): outputs and every gradient.
    #[test]
    fn the_sequence_equals_the_steps_values_and_gradients() {
        let (t, b, input, hidden) = (5, 3, 7, 6);
        let mut p = ParamStore::new(11, &Device::Cpu);
        let lstm = Lstm::cell(&mut p, "l", input, hidden).unwrap();
        let vars = p.into_varmap();
        let mut q = ParamStore::new(12, &Device::Cpu);
        let xs = Var::from_tensor(&q.normal("x", &[t, b, input], 0.0, 1.0).unwrap()).unwrap();
        let weights = q.normal("w", &[t, b, hidden], 0.0, 1.0).unwrap(); // loss Σ w·h
        let bound = lstm.bind(Mode::Train).unwrap();
        let fast = bound.sequence(xs.as_tensor()).unwrap();
        let mut state = LstmState::zero();
        let mut hs = Vec::new();
        for i in 0..t {
            let (h, next) = bound.step(&xs.as_tensor().get(i).unwrap(), &state).unwrap();
            hs.push(h);
            state = next;
        }
        let steps = Tensor::stack(&hs, 0).unwrap();
        assert!(max_diff(&fast, &steps) < 1e-6, "outputs differ by {}", max_diff(&fast, &steps));
        let g1 = (&fast * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (&steps * &weights).unwrap().sum_all().unwrap().backward().unwrap();
        let data = vars.data().lock().unwrap();
        let mut checked = 0;
        for v in data.values().chain([&xs]) {
            let (a, b) = (g1.get(v.as_tensor()).expect("gradient"), g2.get(v.as_tensor()).expect("gradient"));
            assert!(max_diff(a, b) < 1e-5, "gradient differs by {}", max_diff(a, b));
            checked += 1;
        }
        assert_eq!(checked, 5, "four parameters and the input");
    }
}
