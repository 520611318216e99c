//! The experiment spec: what a study runs, read from YAML.
//!
//! Every choice STUDY.md marks as ours is a field here with a default that reproduces the
//! study or, where the study leaked test data, the honest setting. Unknown keys are rejected;
//! [`validate`] checks values and names the key path of anything wrong.

mod load;
mod schema;
mod slip;
mod validate;

pub use load::{load_spec, parse_spec, SpecError};
pub use schema::*;
pub use slip::{
    ClassWeight, FeaturesPerSplit, ForestSpec, Sided, SlipDuration, SlipFeatures, SlipGrid, SlipSpec, SlipSweep,
};
pub use validate::{not_registered_reason, residual_option, validate, STUDY_MODELS};
