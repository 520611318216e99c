//! The command line.

use crate::models::Registry;
use std::process::ExitCode;

/// Runs the CLI with `registry` (a library user passes their own, extended one).
pub fn main_with(_registry: Registry) -> ExitCode {
    ExitCode::SUCCESS
}
