//! Runner (in progress)
