//! The numerical floor: CPU kernels and custom candle operations with hand-written
//! gradients, each beside the composition of candle's own operations that every other device
//! runs ([`path`] says which one an operation takes). Nothing here knows of parameters,
//! layers or models: operations take tensors and sizes.
//!
//! - Reading values: [`storage`]. Scalar maths: [`fastmath`] (eˣ, σ, tanh).
//! - Matrix products: [`gemm`] (the `gemm` crate on strided views, the one product kernel of
//!   this floor), [`linear`] (a fully connected layer as one op).
//! - Recurrences: [`lstm_gates`] (the LSTM gate arithmetic), [`lstm_sequence`] (an LSTM over a
//!   known sequence), [`actp_rollout`] (ACTP's closed-loop rollout as one op, and its step
//!   for the streaming predictor).
//! - Images: [`conv`] (stride-1 "same" convolutions and ConvLSTM steps), [`strided`] (strided
//!   and transposed convolutions), [`pool`] (2×2 max-pooling, ×2 upsampling), [`depthwise`]
//!   (per-image kernels), [`composite`] (softmax-masked compositing), [`norm`] (batch and layer
//!   normalisation, leaky ReLU).

pub mod actp_rollout;
pub mod composite;
pub mod conv;
pub mod depthwise;
pub mod fastmath;
pub mod gemm;
pub mod linear;
pub mod lstm_gates;
pub mod lstm_sequence;
pub mod norm;
pub mod path;
pub mod pool;
pub mod storage;
pub mod strided;
