//! Adding models to tactile-bench from your own crate: register them beside the built-in
//! models and hand the registry to the same CLI. Two plugins, each one file written with
//! `tactile_bench::plugin::*` alone: a taxel model (`correction.rs`) and an image model
//! (`early_fusion.rs`).
//!
//!     cargo run --release --example custom_model -- run examples/custom_model/correction.yaml
//!     cargo run --release --example custom_model -- run examples/custom_model/early_fusion.yaml

mod correction;
mod early_fusion;

use tactile_bench::plugin::{main_with, Registry};

fn main() -> std::process::ExitCode {
    let mut registry = Registry::builtin();
    registry.register("correction", |cfg| Ok(Box::new(correction::Correction::new(cfg)?)));
    registry.register("early_fusion", |cfg| Ok(Box::new(early_fusion::EarlyFusion::new(cfg)?)));
    main_with(registry)
}
