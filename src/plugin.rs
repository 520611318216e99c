//! Everything a model defined outside tactile-bench needs, in one import:
//! `use tactile_bench::plugin::*;` (candle's own `Tensor`, `Result` and `VarMap` come from
//! candle). A plugin implements [`Model`], registers it beside the built-in models and hands
//! the registry to [`main_with`], the same CLI as `tactile-bench`'s (README, "Adding a model").

pub use crate::cli::main_with;
pub use crate::data::{Batch, Representation, TACTILE_DIM};
pub use crate::models::layers::{parse_options, Linear, Lstm, LstmState, ParamStore};
pub use crate::models::rollout::{rollout, RecurrentCell};
pub use crate::models::{
    ClosedFormFit, Features, FitWindows, Mode, Model, ModelConfig, ModelInfo, Registry, TrainingDefaults,
};
pub use crate::spec::LossKind;
