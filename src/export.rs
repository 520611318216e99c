//! `export`: a trained cell's weights as files other tools read, with PyTorch's parameter
//! names (those of the study's model classes): a PyTorch state dict (`.pt`, for
//! `model.load_state_dict(torch.load(path))`) and safetensors.
//!
//! In the authors' conventions ([`Conventions::Authors`], the default of the command) the
//! weights are what the study's classes take, so that a model trained here runs in their
//! code ([`crate::models::Model::authors_weights`]: an image model trained in the harness's
//! orientation has its kernels mirrored to theirs; ACTVP with STUDY's two output
//! convolutions is refused), with the entries their classes hold and never use (the PMN
//! family's `encoder`) written as zeros so that `load_state_dict(strict=True)` takes the file.
//! In the harness's ([`Conventions::Harness`]) they are the cell's as it holds them, which
//! `checkpoint:` under the cell's own conventions reads back bit for bit.

use crate::models::npy::save_npz;
use crate::models::torch_export::save_state_dict;
use crate::models::{AuthorsFormat, Conventions, Model, Registry};
use crate::stream::TrainedCell;
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Writes cell `model` (may be left out when the folder holds one cell) of the results
/// folder `dir` into the folder `out` as `<cell>.pt` (`<cell>.npz` for a model the authors
/// kept in Chainer's npz, [`Model::authors_format`], in their conventions) and
/// `<cell>.safetensors` in `conventions`, each atomically; returns the two files. A cell without weights, or one
/// whose weights have no form in the authors' conventions, is an error naming it.
pub fn export(
    dir: &Path,
    model: Option<&str>,
    registry: &Registry,
    out: &Path,
    conventions: Conventions,
) -> anyhow::Result<Vec<PathBuf>> {
    let cell = TrainedCell::load(dir, model, registry)?;
    let stem = cell.record.cell.stem();
    let Some(varmap) = cell.model.varmap().or(cell.model.fitted_vars()) else {
        anyhow::bail!(
            "cell {stem} of {} has no weights to export (model {} has no parameters)",
            dir.display(),
            cell.record.cell.model
        )
    };
    let tensors = weights_in(cell.model.as_ref(), varmap, conventions)
        .map_err(|e| anyhow::anyhow!("cell {stem} of {}: {e:#}", dir.display()))?;
    std::fs::create_dir_all(out).map_err(|e| anyhow::anyhow!("creating {}: {e}", out.display()))?;
    let safetensors = out.join(format!("{stem}.safetensors"));
    let first = if conventions == Conventions::Authors && cell.model.authors_format() == AuthorsFormat::ChainerNpz {
        let npz = out.join(format!("{stem}.npz"));
        save_npz(&npz, &tensors)?;
        npz
    } else {
        let pt = out.join(format!("{stem}.pt"));
        save_state_dict(&pt, &tensors)?;
        pt
    };
    let metadata = HashMap::from([
        ("model".to_string(), cell.record.cell.model.clone()),
        ("cell".to_string(), stem.clone()),
        ("git_commit".to_string(), cell.record.provenance.git_commit.clone()),
        ("conventions".to_string(), format!("{conventions:?}").to_lowercase()),
    ]);
    crate::common::tensors::save_tensors(&safetensors, &tensors, metadata)?;
    Ok(vec![first, safetensors])
}

/// The weights `varmap` of `model` by name, in `conventions`: as held (the harness's), or as
/// the authors' classes take them ([`Model::authors_weights`], and the entries those classes
/// hold and never use, [`Model::unused_checkpoint_entries`], as zeros).
pub fn weights_in(
    model: &dyn Model,
    varmap: &candle_nn::VarMap,
    conventions: Conventions,
) -> anyhow::Result<Vec<(String, Tensor)>> {
    let named = crate::train::checkpoint::named_weights(varmap);
    if conventions == Conventions::Harness {
        return Ok(named);
    }
    let mut named = model.authors_weights(named)?;
    for (name, shape) in model.unused_checkpoint_entries() {
        named.push((name, Tensor::zeros(shape, DType::F32, &Device::Cpu)?));
    }
    Ok(named)
}
