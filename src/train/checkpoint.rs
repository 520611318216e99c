//! Checkpoint files, each written atomically (temporary file, fsync, rename, fsync of the
//! folder), so an interruption leaves either the old file or the new one.
//!
//! - `best.safetensors`: the weights of the best-validation epoch (PyTorch names; loadable by
//!   [`crate::models::torch_import::load_state_dict`]).
//! - `last.safetensors`: the weights after the last finished epoch and Adam's moments.
//! - `state.json`: [`TrainState`], written last: it is what a resume trusts.

use crate::common::tensors::TensorFile;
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

/// Writes `bytes` to `path` atomically ([`crate::common::write_atomic`]), naming the file in
/// errors.
fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    crate::common::write_atomic(path, bytes).with_context(|| format!("writing {}", path.display()))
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

/// Reads a checkpoint's safetensors file: its tensors and its metadata. A file that cannot
/// be read or parsed is a [`crate::common::DamagedFile`].
pub fn load_tensors(path: &Path, device: &Device) -> anyhow::Result<TensorFile> {
    crate::common::tensors::load_tensors_of(path, device, "checkpoint")
}

/// Loads the weights of the safetensors file `path` into `varmap` (a training's best
/// weights, or the ones the streaming predictor serves).
pub fn load_weights(varmap: &VarMap, path: &Path, device: &Device) -> anyhow::Result<()> {
    let (tensors, _) = load_tensors(path, device)?;
    set_weights(varmap, &tensors, path)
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
    let damaged = |e: &dyn std::fmt::Display| crate::common::damaged(&path, "training state", e);
    let text = std::fs::read_to_string(&path).map_err(|e| damaged(&e))?;
    let state = serde_json::from_str(&text).map_err(|e| damaged(&e))?;
    Ok(Some(state))
}

/// Reads every checkpoint file of `dir` that exists (state, last and best weights): an error
/// ([`crate::common::DamagedFile`]) when one does not parse.
pub fn probe(dir: &Path) -> anyhow::Result<()> {
    read_state(dir)?;
    for name in [LAST, BEST] {
        let path = dir.join(name);
        if path.exists() {
            load_tensors(&path, &Device::Cpu)?;
        }
    }
    Ok(())
}

/// Removes the checkpoint files of `dir` (state, best and last weights), so that training
/// starts afresh.
pub fn discard(dir: &Path) -> anyhow::Result<()> {
    for name in [STATE, BEST, LAST] {
        let path = dir.join(name);
        if path.exists() {
            std::fs::remove_file(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    Ok(())
}

/// Writes `state.json` to `dir`, atomically.
pub fn write_state(dir: &Path, state: &TrainState) -> anyhow::Result<()> {
    write_atomic(&dir.join(STATE), serde_json::to_string_pretty(state)?.as_bytes())
}
