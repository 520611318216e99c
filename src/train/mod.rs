//! Training (in progress)
