//! tactile-bench: a benchmark harness for action-conditioned tactile prediction.
//!
//! The pipeline runs in the order data flows: [`spec`] (the experiment, from YAML) →
//! [`data`] (the flat dataset or the synthetic one, preprocessed and windowed) → [`ops`] (the
//! CPU kernels and custom operations) → [`nn`] (layers with parameters) → [`models`] (every
//! predictor behind one trait, registered in one place) → [`train`] → [`eval`]
//! (metrics per trial and horizon step) → [`report`] (the study's tables), tied together by
//! [`runner`] and driven from [`cli`].

#![warn(missing_docs)]

pub mod allocator;
pub mod check;
pub mod cli;
pub mod common;
pub mod data;
pub mod eval;
pub mod export;
pub mod models;
pub mod nn;
pub mod ops;
pub mod plugin;
pub mod record;
pub mod recovery;
pub mod report;
pub mod runner;
pub mod slip;
pub mod slurm;
pub mod spec;
pub mod stream;
pub mod train;
