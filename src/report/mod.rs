//! Report (in progress)
