//! Checkpoint files, each written atomically (temporary file, fsync, rename, fsync of the
//! folder), so an interruption leaves either the old file or the new one.
//!
//! - `best.safetensors`: the weights of the best-validation epoch (PyTorch names; loadable by
//!   [`crate::models::torch_import::load_state_dict`]).
//! - `last.safetensors`: the weights after the last finished epoch and Adam's moments.
//! - `state.json`: [`TrainState`], written last: it is what a resume trusts.

use anyhow::Context;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// File of the best weights.
pub const BEST: &str = "best.safetensors";
/// File of the last weights and optimiser state.
pub const LAST: &str = "last.safetensors";
/// File of the training state.
pub const STATE: &str = "state.json";

/// Where a training run stands after a finished epoch.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainState {
    /// Identifies the run (spec hash + cell); a resume requires the same tag.
    pub tag: String,
    /// Epochs finished.
    pub epochs_done: usize,
    /// Mean train loss per finished epoch.
    pub train_loss: Vec<f64>,
    /// Mean validation loss per finished epoch (empty without validation windows).
    pub val_loss: Vec<f64>,
    /// Best epoch so far (1-based), 0 before the first.
    pub best_epoch: usize,
    /// Its selection loss (validation, or train without validation windows).
    pub best_loss: Option<f64>,
    /// Consecutive epochs whose validation loss rose, up to the last.
    pub rises: usize,
    /// Adam updates taken.
    pub adam_steps: u64,
    /// Training wall time so far, all sessions together.
    pub wall_s: f64,
    /// Why training ended, once it has.
    pub stop_reason: Option<String>,
    /// How far the unfinished epoch `epochs_done + 1` got at the last mid-epoch checkpoint.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub partial: Option<PartialEpoch>,
}

/// An epoch interrupted after `batches_done` batches: enough to finish it exactly as an
/// uninterrupted run would (the epoch's shuffle follows from the seed and the epoch).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PartialEpoch {
    /// Batches of the epoch trained.
    pub batches_done: usize,
    /// Sum of the batch losses weighted by their windows.
    pub loss_sum: f64,
    /// Windows trained in the epoch.
    pub windows: usize,
}

/// Writes `bytes` to `path` atomically ([`crate::record::write_atomic`]), naming the file in
/// errors.
fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    crate::record::write_atomic(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// The variables of `varmap` as named tensors, in name order.
pub fn named_weights(varmap: &VarMap) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = varmap
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .map(|(k, var)| (k.clone(), var.as_tensor().detach()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Writes `tensors` with string `metadata` as a safetensors file, atomically.
pub fn save_tensors(
    path: &Path,
    tensors: &[(String, Tensor)],
    metadata: HashMap<String, String>,
) -> anyhow::Result<()> {
    let bytes = safetensors::tensor::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(metadata))
        .with_context(|| format!("serialising {}", path.display()))?;
    write_atomic(path, &bytes)
}

/// Reads a safetensors file: its tensors and its metadata.
pub fn load_tensors(
    path: &Path,
    device: &Device,
) -> anyhow::Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(&bytes).with_context(|| format!("reading {}", path.display()))?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let tensors =
        candle_core::safetensors::load_buffer(&bytes, device).with_context(|| format!("reading {}", path.display()))?;
    Ok((tensors, metadata))
}

/// Sets every variable of `varmap` from `tensors` (extra tensors, such as optimiser moments,
/// are ignored; a missing or misshapen variable is an error).
pub fn set_weights(varmap: &VarMap, tensors: &HashMap<String, Tensor>, source: &Path) -> anyhow::Result<()> {
    let data = varmap.data().lock().expect("varmap lock");
    for (name, var) in data.iter() {
        let t = tensors.get(name).with_context(|| format!("{} lacks parameter {name}", source.display()))?;
        var.set(t).with_context(|| format!("setting {name} from {}", source.display()))?;
    }
    Ok(())
}

/// Reads `state.json` from `dir`, if there is one.
pub fn read_state(dir: &Path) -> anyhow::Result<Option<TrainState>> {
    let path = dir.join(STATE);
    if !path.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let state = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    Ok(Some(state))
}

/// Writes `state.json` to `dir`, atomically.
pub fn write_state(dir: &Path, state: &TrainState) -> anyhow::Result<()> {
    write_atomic(&dir.join(STATE), serde_json::to_string_pretty(state)?.as_bytes())
}
