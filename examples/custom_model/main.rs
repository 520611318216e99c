//! Adding a model to tactile-bench from your own crate: register it beside the built-in
//! models and hand the registry to the same CLI.
//!
//!     cargo run --release --example custom_model -- run examples/custom_model/correction.yaml

mod correction;

use tactile_bench::plugin::{main_with, Registry};

fn main() -> std::process::ExitCode {
    let mut registry = Registry::builtin();
    registry.register("correction", |cfg| Ok(Box::new(correction::Correction::new(cfg)?)));
    main_with(registry)
}
