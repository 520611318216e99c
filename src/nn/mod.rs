//! The layers floor: a small PyTorch-like vocabulary with parameters, on the operations of
//! [`crate::ops`]. Every layer takes PyTorch's parameter names and default initialisation,
//! drawn from a seeded [`ParamStore`], so a `state_dict` of a PyTorch model maps onto it name
//! for name. A layer holds its parameters; its `bind(mode)` gives the form used in one
//! forward pass ([`Mode`]).
//!
//! - Parameters: [`ParamStore`], [`Init`], [`Mode`].
//! - Dense and recurrent: [`Linear`], [`HorizonHead`], [`Lstm`] (step by step or over a known
//!   sequence), [`RecurrentCell`] and the shared closed-loop [`rollout`].
//! - Images: [`Conv2d`] (stride 1, "same" padding, with fused ReLU), [`ConvLstmCell`],
//!   [`StridedConv2d`], [`ConvTranspose2d`], [`BatchNorm`], [`LayerNorm`], [`max_pool2`],
//!   [`upsample_nearest2`], [`apply_kernels`] and [`leaky_relu`].
//! - Losses: [`horizon_loss`].
//! - Inference on plain buffers for the streaming predictor: [`fast`].

pub mod conv;
pub mod fast;
pub mod linear;
pub mod loss;
pub mod lstm;
pub mod mode;
pub mod norm;
pub mod param;
pub mod rollout;
pub mod strided;

pub use crate::ops::conv::{Channels, ConvLstmState};
pub use crate::ops::depthwise::apply_kernels;
pub use crate::ops::norm::leaky_relu;
pub use crate::ops::pool::{max_pool2, upsample_nearest2};
pub use crate::ops::strided::ConvShape;
pub use conv::{BoundConv2d, BoundConvLstmCell, Conv2d, ConvLstmCell, GateOrder};
pub use linear::{BoundLinear, HorizonHead, Linear};
pub use loss::horizon_loss;
pub use lstm::{BoundLstm, Lstm, LstmState};
pub use mode::{weight_for, Mode};
pub use norm::{BatchNorm, BatchStats, LayerNorm};
pub use param::{is_buffer, Init, ParamStore, BUFFER_SUFFIXES};
pub use rollout::{rollout, rollout_scheduled, RecurrentCell};
pub use strided::{ConvTranspose2d, StridedConv2d};
