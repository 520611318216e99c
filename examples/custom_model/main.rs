//! Adding a model to tactile-bench from your own crate: register it beside the built-in
//! models and hand the registry to the same CLI.
//!
//!     cargo run --release --example custom_model -- run examples/custom_model/drift.yaml

mod drift;

fn main() -> std::process::ExitCode {
    let mut registry = tactile_bench::models::Registry::builtin();
    registry.register("drift", |cfg| Ok(Box::new(drift::Drift::new(cfg)?)));
    tactile_bench::cli::main_with(registry)
}
