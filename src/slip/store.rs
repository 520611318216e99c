//! A cell's slip forests, kept in its results folder so that a trained predictor can be
//! served later ([`crate::stream`]).
//!
//! A forest file keeps the fitted trees ([`super::trees`]), which load in milliseconds and
//! predict bit for bit what the run scored with, and beside them the training samples (f64
//! features exactly as the forest saw them, and targets) and the forest settings, seed
//! included, from which the forest can be refitted ([`refit_forest`]; fitting is
//! deterministic for a given seed and data whatever the thread count, [`super::forest`]).
//! File: `forests/<cell>-h<k>.safetensors`: tensors `features` f64 `[n, dim]`, `targets` u8
//! `[n]`, `tree_feature` u32, `tree_value` f64 and `tree_right` u32 `[nodes]`, `tree_roots`
//! u32 `[trees]`; metadata `forest` and `features`, JSON. Files written before trees were
//! kept have only the samples: [`load_forest`] refits those (seconds).

use super::forest::SlipForest;
use super::pipeline::Samples;
use super::trees::{TreeArrays, Trees};
use crate::common::tensors::{load_tensors_of, save_tensors};
use crate::spec::{ForestSpec, SlipFeatures};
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

/// Writes `forest`, fitted on `samples` with `spec`, to `path`, atomically.
pub fn save_forest(path: &Path, samples: &Samples, spec: &ForestSpec, forest: &SlipForest) -> anyhow::Result<()> {
    write(path, samples, spec, Some(forest))
}

/// Writes the samples and settings, and the trees when given.
fn write(path: &Path, samples: &Samples, spec: &ForestSpec, forest: Option<&SlipForest>) -> anyhow::Result<()> {
    let n = samples.len();
    let dim = samples.kind().dim();
    let cpu = &Device::Cpu;
    let mut tensors = vec![
        ("features".to_string(), Tensor::from_vec(samples.features().to_vec(), (n, dim), cpu)?),
        (
            "targets".to_string(),
            Tensor::from_vec(samples.targets().iter().map(|&t| t as u8).collect::<Vec<u8>>(), n, cpu)?,
        ),
    ];
    if let Some(forest) = forest {
        let a = forest.trees().to_arrays();
        let nodes = a.feature.len();
        tensors.push(("tree_feature".to_string(), Tensor::from_vec(a.feature, nodes, cpu)?));
        tensors.push(("tree_value".to_string(), Tensor::from_vec(a.value, nodes, cpu)?));
        tensors.push(("tree_right".to_string(), Tensor::from_vec(a.right, nodes, cpu)?));
        tensors.push(("tree_roots".to_string(), Tensor::from_vec(a.roots.clone(), a.roots.len(), cpu)?));
    }
    let metadata = HashMap::from([
        ("forest".to_string(), serde_json::to_string(spec)?),
        ("features".to_string(), serde_json::to_string(&samples.kind())?),
    ]);
    save_tensors(path, &tensors, metadata)
}

/// What a forest file holds.
struct Contents {
    samples: Samples,
    spec: ForestSpec,
    trees: Option<Trees>,
}

fn read(path: &Path) -> anyhow::Result<Contents> {
    let (tensors, meta) = load_tensors_of(path, &Device::Cpu, "slip forest file")?;
    let field = |name: &str| {
        meta.get(name).with_context(|| format!("{}: no `{name}` metadata (not a slip forest file)", path.display()))
    };
    let spec: ForestSpec =
        serde_json::from_str(field("forest")?).with_context(|| format!("{}: metadata `forest`", path.display()))?;
    let kind: SlipFeatures =
        serde_json::from_str(field("features")?).with_context(|| format!("{}: metadata `features`", path.display()))?;
    let tensor = |name: &str| tensors.get(name).with_context(|| format!("{}: no tensor `{name}`", path.display()));
    let features = tensor("features")?
        .flatten_all()?
        .to_vec1::<f64>()
        .with_context(|| format!("{}: `features` must be f64", path.display()))?;
    let targets =
        tensor("targets")?.to_vec1::<u8>().with_context(|| format!("{}: `targets` must be u8 [n]", path.display()))?;
    let samples = Samples::from_parts(kind, features, targets.into_iter().map(|t| t != 0).collect())
        .with_context(|| format!("{}", path.display()))?;
    let trees = if tensors.contains_key("tree_feature") {
        let u32s = |name: &str| -> anyhow::Result<Vec<u32>> {
            tensor(name)?.to_vec1::<u32>().with_context(|| format!("{}: `{name}` must be u32 [n]", path.display()))
        };
        let value = tensor("tree_value")?
            .to_vec1::<f64>()
            .with_context(|| format!("{}: `tree_value` must be f64 [nodes]", path.display()))?;
        let arrays = TreeArrays {
            feature: u32s("tree_feature")?,
            value,
            right: u32s("tree_right")?,
            roots: u32s("tree_roots")?,
        };
        let trees = Trees::from_arrays(arrays, kind.dim())
            .map_err(|e| anyhow::anyhow!("{}: the trees do not fit together: {e}", path.display()))?;
        Some(trees)
    } else {
        None
    };
    Ok(Contents { samples, spec, trees })
}

/// The forest saved at `path` (its trees; a refit for a file without them) and its feature
/// kind.
pub fn load_forest(path: &Path) -> anyhow::Result<(SlipForest, SlipFeatures)> {
    let c = read(path)?;
    let kind = c.samples.kind();
    match c.trees {
        Some(trees) => Ok((SlipForest::from_trees(trees, kind.dim()), kind)),
        None => Ok((refit(path, &c.samples, &c.spec)?, kind)),
    }
}

/// The forest refitted from the samples and settings saved at `path` (seconds on the full
/// train split), as the run fitted it.
pub fn refit_forest(path: &Path) -> anyhow::Result<SlipForest> {
    let c = read(path)?;
    refit(path, &c.samples, &c.spec)
}

fn refit(path: &Path, samples: &Samples, spec: &ForestSpec) -> anyhow::Result<SlipForest> {
    samples.fit(spec).with_context(|| format!("{}: refitting the forest", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples() -> Samples {
        let mut s = Samples::new(SlipFeatures::FrameAndDelta);
        for i in 0..200 {
            let frame: Vec<f32> = (0..48).map(|j| ((i * 7 + j * 13) % 17) as f32 / 17.0).collect();
            s.push(&frame, None, i % 5 == 0 || frame[3] > 0.8);
        }
        s
    }

    #[test]
    fn a_saved_forest_loads_its_trees_and_an_old_file_is_refitted() {
        let dir = tempfile::tempdir().unwrap();
        let (s, spec) = (samples(), ForestSpec { trees: 20, ..ForestSpec::default() });
        let forest = s.fit(&spec).unwrap();
        let (new, old) = (dir.path().join("new.safetensors"), dir.path().join("old.safetensors"));
        save_forest(&new, &s, &spec, &forest).unwrap();
        write(&old, &s, &spec, None).unwrap();
        assert_eq!(load_forest(&new).unwrap().0, forest);
        assert_eq!(load_forest(&old).unwrap().0, forest);
        assert_eq!(refit_forest(&new).unwrap(), forest);
    }
}
