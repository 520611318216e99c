//! The ground floor: what every stage of the pipeline shares (hashing, atomic writes, the
//! damaged-file error, safetensors I/O, figure files, seeded normal draws). It uses no stage.

pub mod figure;
mod files;
pub mod random;
pub mod tensors;
pub mod threads;

pub use files::{damaged, hostname, is_damaged, sha256_hex, temp_path, write_atomic, DamagedFile};

/// Serde's default for a count that is 1 unless a record says otherwise.
pub fn one() -> usize {
    1
}

/// Whether a count is 1 (then left out when a record is written).
pub fn is_one(n: &usize) -> bool {
    *n == 1
}
