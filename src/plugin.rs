//! Everything a model defined outside tactile-bench needs, in one import:
//! `use tactile_bench::plugin::*;` (candle's own `Tensor`, `Result` and `VarMap` come from
//! candle). A plugin implements [`Model`], writes its layers with the [`crate::nn`]
//! vocabulary re-exported here (dense, recurrent and image layers, the shared rollout, the
//! losses), registers it beside the built-in models and hands the registry to [`main_with`],
//! the same CLI as `tactile-bench`'s (README, "Adding a model").

pub use crate::cli::main_with;
pub use crate::data::image::CHANNELS;
pub use crate::data::{Batch, Representation, TACTILE_DIM};
pub use crate::models::{
    parse_options, ClosedFormFit, Features, FitWindows, Model, ModelConfig, ModelInfo, Registry, TrainingDefaults,
};
pub use crate::nn::{
    apply_kernels, horizon_loss, leaky_relu, max_pool2, rollout, rollout_scheduled, upsample_nearest2, weight_for,
    BatchNorm, BatchStats, BoundConv2d, BoundConvLstmCell, BoundLinear, BoundLstm, Channels, Conv2d, ConvLstmCell,
    ConvLstmState, ConvShape, ConvTranspose2d, HorizonHead, Init, LayerNorm, Linear, Lstm, LstmState, Mode, ParamStore,
    RecurrentCell, StridedConv2d,
};
pub use crate::spec::LossKind;
