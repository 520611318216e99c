//! `export`: a trained cell's weights as files other tools read, with PyTorch's parameter
//! names (those of the study's model classes): a PyTorch state dict (`.pt`, for
//! `model.load_state_dict(torch.load(path))`) and safetensors.
//!
//! The values are the cell's as trained here, in the harness's conventions (its image
//! orientation and, for CDNA, its own layout); the authors' conventions are not converted.

use crate::models::torch_export::save_state_dict;
use crate::models::Registry;
use crate::stream::TrainedCell;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Writes cell `model` (may be left out when the folder holds one cell) of the results
/// folder `dir` into the folder `out` as `<cell>.pt` and `<cell>.safetensors`, each
/// atomically; returns the two files. A cell without weights is an error naming it.
pub fn export(dir: &Path, model: Option<&str>, registry: &Registry, out: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let cell = TrainedCell::load(dir, model, registry)?;
    let stem = cell.record.cell.stem();
    let Some(varmap) = cell.model.varmap().or(cell.model.fitted_vars()) else {
        anyhow::bail!(
            "cell {stem} of {} has no weights to export (model {} has no parameters)",
            dir.display(),
            cell.record.cell.model
        )
    };
    let tensors = crate::train::checkpoint::named_weights(varmap);
    std::fs::create_dir_all(out).map_err(|e| anyhow::anyhow!("creating {}: {e}", out.display()))?;
    let pt = out.join(format!("{stem}.pt"));
    let safetensors = out.join(format!("{stem}.safetensors"));
    save_state_dict(&pt, &tensors)?;
    let metadata = HashMap::from([
        ("model".to_string(), cell.record.cell.model.clone()),
        ("cell".to_string(), stem.clone()),
        ("git_commit".to_string(), cell.record.provenance.git_commit.clone()),
    ]);
    crate::common::tensors::save_tensors(&safetensors, &tensors, metadata)?;
    Ok(vec![pt, safetensors])
}
