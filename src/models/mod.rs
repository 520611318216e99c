//! Every predictor behind one trait, [`Model`], and one [`Registry`] that maps spec names to
//! constructors. Each model lives in its own file and is registered in [`registry`]; nothing
//! else in the crate names a concrete model. Models are written in the layers of
//! [`crate::nn`]; the kernels they run on are in [`crate::ops`].

pub mod actp;
pub mod actvp;
pub mod cdna;
mod drift;
mod mirrored;
pub mod mlp;
pub mod mlp_ac;
pub mod model;
pub mod npy;
mod persistence;
pub mod pickle;
pub mod pmn;
pub mod registry;
mod residual;
mod ridge;
pub mod svg;
pub mod torch_export;
pub mod torch_import;

pub use crate::data::{Batch, Representation};
pub use crate::nn::Mode;
pub use model::{
    parse_options, AuthorsFormat, ClosedFormFit, Conventions, Features, FitWindows, Model, ModelConfig, ModelInfo,
    TrainingDefaults,
};
pub use registry::{Constructor, Registry};
