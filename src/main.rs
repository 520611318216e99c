//! The `tactile-bench` command: the CLI with the built-in model registry.

fn main() -> std::process::ExitCode {
    tactile_bench::cli::main_with(tactile_bench::models::Registry::builtin())
}
