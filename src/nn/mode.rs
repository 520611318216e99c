//! Whether a forward pass trains or evaluates, and what that means for a parameter.
//!
//! A layer holds its parameters; its `bind` gives the form used in one forward pass. Binding
//! in [`Mode::Eval`] detaches the weights ([`weight_for`]), so evaluation builds no gradient
//! graph; binding also does once per forward pass the work every step would otherwise
//! repeat (transposed weight views, the two LSTM biases summed).

use candle_core::Tensor;

/// Whether a forward pass is for training or evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Training: stochastic models may use the posterior, normalisation uses batch statistics.
    Train,
    /// Evaluation: only the context frames and the poses may be used.
    Eval,
}

/// The tensor a forward pass uses for a parameter: tracked in training, detached in evaluation.
pub fn weight_for(t: &Tensor, mode: Mode) -> Tensor {
    match mode {
        Mode::Train => t.clone(),
        Mode::Eval => t.detach(),
    }
}
