//! The keys of a cell. The scoring key hashes everything its record depends on; the training
//! key, what its trained weights depend on, and names its folder in the weight store. A
//! record or a training is reused only under the same key, so what each key hashes stays as
//! it is: records and weights written earlier keep being found.

use crate::common::sha256_hex;
use crate::data::Dataset;
use crate::ops::path::composed_on_cpu;
use crate::record::{self, CellId};
use crate::spec::{ModelSpec, Spec};

/// The scoring key: hash of everything that affects a cell's record, the inputs of its
/// training key and the evaluation and slip settings. Its inputs are those of the cell key
/// before the weight store, so records written then are still reused; `training.threads`
/// enters as 1 whatever the spec says (the thread count changes no number, and records
/// written when the key took it as given, at the default of 1, keep their key).
pub(super) fn cell_key(spec: &Spec, ds: &Dataset, model: &ModelSpec, id: &CellId) -> String {
    let mut inputs = key_inputs(spec, ds, model, id);
    inputs["training"] = serde_json::to_value(&spec.training).expect("the training settings serialise");
    inputs["training"]["threads"] = 1.into();
    inputs["evaluation"] = evaluation_key(spec);
    inputs["slip"] = serde_json::to_value(&spec.slip).expect("the slip settings serialise");
    sha256_hex(inputs.to_string().as_bytes())
}

/// The training key: hash of what a cell's trained weights depend on — the data, its
/// preprocessing and splits, the model with its options and training overrides, the
/// training settings (without `threads` and `checkpoint_every_s`, which change no number),
/// the seed, the fold and the device — and nothing of evaluation or slip. It names the
/// cell's folder in the weight store, so every spec with the same training inputs reuses
/// the weights.
pub(super) fn training_key(spec: &Spec, ds: &Dataset, model: &ModelSpec, id: &CellId) -> String {
    let mut training = serde_json::to_value(&spec.training).expect("the training settings serialise");
    if let Some(t) = training.as_object_mut() {
        t.remove("threads");
        t.remove("checkpoint_every_s");
    }
    let mut inputs = key_inputs(spec, ds, model, id);
    inputs["training"] = training;
    inputs["key"] = "training".into();
    sha256_hex(inputs.to_string().as_bytes())
}

/// What both keys hash: the data, its preprocessing and splits, the model with its options,
/// the seed, the fold, the code and record versions, and where the cell computes
/// ([`add_device`]). The object's keys are sorted when it is written, so the order of
/// insertion changes no key.
fn key_inputs(spec: &Spec, ds: &Dataset, model: &ModelSpec, id: &CellId) -> serde_json::Value {
    let mut inputs = serde_json::json!({
        "data_hash": ds.hash,
        "sensor": spec.data.sensor,
        "preprocess": spec.preprocess,
        "splits": spec.splits,
        "model": model,
        "seed": id.seed,
        "fold": id.fold,
        "code": env!("CARGO_PKG_VERSION"),
        "schema": record::RECORD_SCHEMA,
    });
    add_device(spec, &mut inputs);
    inputs
}

/// Adds where the cell computes to a key's inputs: a device other than the CPU, or the
/// composed operations forced on the CPU (they give other last digits than its kernels).
fn add_device(spec: &Spec, inputs: &mut serde_json::Value) {
    if let Some(device) = spec.device.as_deref().filter(|d| *d != "cpu") {
        inputs["device"] = device.into();
    }
    if spec.device.as_deref().is_none_or(|d| d == "cpu") && composed_on_cpu() {
        inputs["ops"] = "composed".into();
    }
}

/// The evaluation settings that change a cell's numbers, for its key (`samples` only when
/// not 1 and `horizon` only when set, so that the keys of runs without them stay as they were).
pub(super) fn evaluation_key(spec: &Spec) -> serde_json::Value {
    let e = &spec.evaluation;
    let mut key = serde_json::json!({
        "ssim": e.ssim,
        "train_stride": e.train_stride,
        "test_stride": e.test_stride,
        "table_steps": e.table_steps,
        "trace_trial": e.trace_trial,
    });
    if e.samples != 1 {
        key["samples"] = spec.evaluation.samples.into();
    }
    if let Some(n) = e.horizon {
        key["horizon"] = n.into();
    }
    key
}
