//! Named tensors in safetensors files (checkpoints, fitted weights, slip forests), written
//! atomically.

use anyhow::Context;
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::Path;

/// Writes `tensors` with string `metadata` as a safetensors file, atomically.
pub fn save_tensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
) -> anyhow::Result<()> {
    let bytes = safetensors::tensor::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(metadata))
        .with_context(|| format!("serialising {}", path.display()))?;
    crate::common::write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// Tensors and string metadata of a safetensors file.
pub type TensorFile = (HashMap<String, Tensor>, HashMap<String, String>);

/// Reads a safetensors file holding `what`: its tensors and its metadata. A file that cannot
/// be read or parsed is a [`DamagedFile`](super::DamagedFile) naming `what`.
pub fn load_tensors_of(path: &Path, device: &Device, what: &'static str) -> anyhow::Result<TensorFile> {
    let damaged = |e: &dyn std::fmt::Display| super::damaged(path, what, e);
    let bytes = std::fs::read(path).map_err(|e| damaged(&e))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| damaged(&e))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let tensors = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| damaged(&e))?;
    Ok((tensors, metadata))
}
