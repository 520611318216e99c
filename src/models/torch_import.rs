//! Loading weights saved by PyTorch into a model, name for name.
//!
//! Accepts what `torch.save(model.state_dict(), path)` writes (a zip holding
//! `<archive>/data.pkl` and `<archive>/data/<n>` storages, read with [`candle_core::pickle`]),
//! and `.safetensors` files (such as this crate's own `best.safetensors`). Parameter names are
//! PyTorch's (`lstm1.weight_ih_l0`, `fc1.bias`, ...); a `module.` prefix on every name (a model
//! saved from `nn.DataParallel`) is dropped.

use super::model::Model;
use anyhow::Context;
use candle_core::Tensor;
use std::collections::BTreeMap;
use std::path::Path;

/// Copies the tensors of the state dict at `path` into `model`'s variables.
///
/// Every variable must be present with the same shape, and the file must hold nothing else;
/// otherwise the error lists the missing and unexpected names, or each parameter whose shape
/// differs with both shapes, and the model is left unchanged. Tensors are converted to the variables'
/// dtype and device.
pub fn load_state_dict(model: &dyn Model, path: &Path) -> anyhow::Result<()> {
    let name = &model.info().name;
    let varmap = model.varmap().with_context(|| format!("model {name} has no parameters to load"))?;
    let tensors = read_state_dict(path)?;
    let data = varmap.data().lock().expect("varmap lock");

    let missing: Vec<&str> = data.keys().filter(|k| !tensors.contains_key(*k)).map(|k| k.as_str()).collect();
    let extra: Vec<&str> = tensors.keys().filter(|k| !data.contains_key(*k)).map(|k| k.as_str()).collect();
    if !missing.is_empty() || !extra.is_empty() {
        let mut missing = missing;
        missing.sort();
        anyhow::bail!(
            "{} does not fit model {name}: missing {}; unexpected {}",
            path.display(),
            list(&missing),
            list(&extra)
        );
    }
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    let mismatched: Vec<String> = names
        .iter()
        .filter(|n| tensors[n.as_str()].dims() != data[n.as_str()].dims())
        .map(|n| format!("{n}: the model has {:?}, the file {:?}", data[n.as_str()].dims(), tensors[n.as_str()].dims()))
        .collect();
    anyhow::ensure!(
        mismatched.is_empty(),
        "{} does not fit model {name}: shapes differ for {}",
        path.display(),
        mismatched.join("; ")
    );
    let mut converted = Vec::with_capacity(data.len());
    for pname in names {
        let (t, var) = (&tensors[pname], &data[pname]);
        anyhow::ensure!(
            t.dtype().is_float(),
            "parameter {pname} in {} is {:?}, not a float",
            path.display(),
            t.dtype()
        );
        converted.push((var, t.to_dtype(var.dtype())?.to_device(var.device())?));
    }
    for (var, t) in converted {
        var.set(&t)?;
    }
    Ok(())
}

/// The named tensors of a PyTorch or safetensors file, by name.
fn read_state_dict(path: &Path) -> anyhow::Result<BTreeMap<String, Tensor>> {
    let is_safetensors = path.extension().is_some_and(|e| e == "safetensors");
    let tensors: Vec<(String, Tensor)> = if is_safetensors {
        candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .with_context(|| format!("reading safetensors file {}", path.display()))?
            .into_iter()
            .collect()
    } else {
        candle_core::pickle::read_all(path).with_context(|| format!("reading PyTorch file {}", path.display()))?
    };
    anyhow::ensure!(!tensors.is_empty(), "{} holds no tensor", path.display());
    let strip = tensors.iter().all(|(k, _)| k.starts_with("module."));
    Ok(tensors.into_iter().map(|(k, t)| (if strip { k["module.".len()..].to_string() } else { k }, t)).collect())
}

fn list(names: &[&str]) -> String {
    if names.is_empty() {
        "none".into()
    } else {
        names.join(", ")
    }
}
