//! A trained cell of a results folder, rebuilt: the model with its weights, and its record.

use crate::models::{Model, ModelConfig, Registry};
use crate::record::{Manifest, ResultRecord};
use anyhow::Context;
use candle_core::Device;
use std::path::Path;

/// One cell of a results folder written by `run`, its model rebuilt with its trained weights.
pub struct TrainedCell {
    /// The model, with the weights the cell trained (or fitted, or imported).
    pub model: Box<dyn Model>,
    /// The cell's result record.
    pub record: ResultRecord,
    /// The folder's manifest (its spec among it).
    pub manifest: Manifest,
    /// The record's index in the manifest.
    pub index: usize,
}

impl TrainedCell {
    /// Loads cell `model` (a registered model name; may be left out when the folder holds
    /// one cell) of the results folder `dir`: the model rebuilt through `registry` from the
    /// record and the spec, its weights from the weight store's `best.safetensors` the record
    /// names (or the spec's `checkpoint`). An error names the file and what is missing.
    pub fn load(dir: &Path, model: Option<&str>, registry: &Registry) -> anyhow::Result<Self> {
        let manifest = crate::recovery::read_manifest(dir)?;
        let manifest_path = dir.join(Manifest::FILE);
        let spec = &manifest.spec;
        let candidates: Vec<&String> = manifest
            .records
            .iter()
            .filter(|r| {
                model.is_none_or(|m| {
                    Path::new(r)
                        .file_stem()
                        .and_then(|s| s.to_str())
                        .is_some_and(|s| s.starts_with(&format!("{m}-seed")))
                })
            })
            .collect();
        let record_file = match (candidates.as_slice(), model) {
            ([one], _) => *one,
            ([], Some(m)) => anyhow::bail!(
                "{}: no cell of model {m:?}; the models are {}",
                manifest_path.display(),
                manifest.models.join(", ")
            ),
            ([], None) => anyhow::bail!("{}: the run has no cells", manifest_path.display()),
            (many, _) => anyhow::bail!(
                "{}: {} cells to choose from ({}); name one with --model",
                manifest_path.display(),
                many.len(),
                many.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
            ),
        };
        let index = manifest.records.iter().position(|r| r == record_file).unwrap_or(0);
        let recover = |e| crate::recovery::cell_recovery(e, dir, &manifest, index);
        let record = ResultRecord::read(&dir.join(record_file)).map_err(recover)?;
        let name = &record.cell.model;
        let model_spec = spec
            .models
            .iter()
            .find(|m| &m.cell_name() == name)
            .with_context(|| format!("{}: the spec has no model {name:?}", manifest_path.display()))?;
        let cfg = ModelConfig {
            context: record.context,
            horizon: record.horizon,
            pose_dim: crate::data::preprocess::pose_dim(spec.preprocess.angles),
            seed: record.cell.seed,
            device: Device::Cpu,
            options: model_spec.options.clone(),
            conventions: model_spec.conventions,
        };
        let built = registry.build(&model_spec.name, &cfg)?;
        let stem = record.cell.stem();
        // Trained weights, or the values of a closed-form fit, saved alike.
        if let Some(varmap) = built.varmap().or(built.fitted_vars()) {
            match &model_spec.checkpoint {
                Some(path) => {
                    crate::models::torch_import::load_state_dict(built.as_ref(), path)?;
                }
                None => {
                    // The weight store's folder the record names, else (a record written
                    // before the store) the results folder's own checkpoints.
                    let weights = record
                        .provenance
                        .weights
                        .as_ref()
                        .map_or_else(|| dir.join("checkpoints").join(&stem), |w| dir.join(w));
                    let path = weights.join(crate::train::checkpoint::BEST);
                    anyhow::ensure!(
                        path.is_file(),
                        "{}: missing: the trained weights of cell {stem} (the weight store is not committed; re-run `run` on the spec to train them)",
                        path.display()
                    );
                    crate::train::checkpoint::load_weights(varmap, &path, &Device::Cpu).map_err(recover)?;
                }
            }
        }
        Ok(TrainedCell { model: built, record, manifest, index })
    }
}
