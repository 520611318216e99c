//! A cell's slip forests, kept in its results folder so that a trained predictor can be
//! served later ([`crate::stream`]).
//!
//! biosphere's fitted forest is not serialisable (its trees are private), so what is kept is
//! what rebuilds it bit for bit: the training samples (f64 features exactly as the forest saw
//! them, and targets) and the forest settings, seed included. Fitting is deterministic for a
//! given seed and data whatever the thread count ([`super::forest`]), so [`load_forest`]
//! returns the forest the run scored with. File: `forests/<cell>-h<k>.safetensors` (tensors
//! `features` f64 `[n, dim]` and `targets` u8 `[n]`; metadata `forest` and `features`, JSON).

use super::pipeline::Samples;
use super::{ForestSpec, SlipFeatures, SlipForest};
use crate::train::checkpoint::{load_tensors_of, save_tensors};
use anyhow::Context;
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Folder of the forest files inside a results folder.
pub const FOREST_DIR: &str = "forests";

/// The forest file of cell `stem` (e.g. `actp-seed42`) at slip horizon `horizon`.
pub fn forest_path(results: &Path, stem: &str, horizon: usize) -> PathBuf {
    results.join(FOREST_DIR).join(format!("{stem}-h{horizon}.safetensors"))
}

/// Writes the training samples and settings of a forest to `path`, atomically.
pub fn save_samples(path: &Path, samples: &Samples, spec: &ForestSpec) -> anyhow::Result<()> {
    let n = samples.len();
    let dim = samples.kind().dim();
    let features = Tensor::from_vec(samples.features().to_vec(), (n, dim), &Device::Cpu)?;
    let targets = Tensor::from_vec(samples.targets().iter().map(|&t| t as u8).collect::<Vec<u8>>(), n, &Device::Cpu)?;
    let metadata = HashMap::from([
        ("forest".to_string(), serde_json::to_string(spec)?),
        ("features".to_string(), serde_json::to_string(&samples.kind())?),
    ]);
    save_tensors(path, &[("features".to_string(), features), ("targets".to_string(), targets)], metadata)
}

/// Reads the samples and settings saved at `path`.
pub fn load_samples(path: &Path) -> anyhow::Result<(Samples, ForestSpec)> {
    let (tensors, meta) = load_tensors_of(path, &Device::Cpu, "slip forest file")?;
    let field = |name: &str| meta.get(name).with_context(|| format!("{}: no `{name}` metadata (not a slip forest file)", path.display()));
    let spec: ForestSpec = serde_json::from_str(field("forest")?).with_context(|| format!("{}: metadata `forest`", path.display()))?;
    let kind: SlipFeatures = serde_json::from_str(field("features")?).with_context(|| format!("{}: metadata `features`", path.display()))?;
    let tensor = |name: &str| tensors.get(name).with_context(|| format!("{}: no tensor `{name}`", path.display()));
    let features = tensor("features")?.flatten_all()?.to_vec1::<f64>().with_context(|| format!("{}: `features` must be f64", path.display()))?;
    let targets = tensor("targets")?.to_vec1::<u8>().with_context(|| format!("{}: `targets` must be u8 [n]", path.display()))?;
    let samples = Samples::from_parts(kind, features, targets.into_iter().map(|t| t != 0).collect())
        .with_context(|| format!("{}", path.display()))?;
    Ok((samples, spec))
}

/// Rebuilds the forest saved at `path` (a fit: seconds on the full train split) and its
/// feature kind.
pub fn load_forest(path: &Path) -> anyhow::Result<(SlipForest, SlipFeatures)> {
    let (samples, spec) = load_samples(path)?;
    let forest = samples.fit(&spec).with_context(|| format!("{}: refitting the forest", path.display()))?;
    Ok((forest, samples.kind()))
}
