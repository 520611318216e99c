//! Loading PyTorch state dicts: a fixture in torch.save's on-disk layout
//! (tests/fixtures/make_torch_fixture.py writes it without PyTorch), safetensors, and the
//! errors for files that do not fit.

use candle_core::{Device, Tensor};
use std::path::{Path, PathBuf};
use tactile_bench::models::torch_import::load_state_dict;
use tactile_bench::models::{Batch, Mode, Model, ModelConfig, Registry};

/// The fixture's parameters in state_dict order (as in the generating script).
const PARAMS: [&str; 12] = [
    "lstm1.weight_ih_l0",
    "lstm1.weight_hh_l0",
    "lstm1.bias_ih_l0",
    "lstm1.bias_hh_l0",
    "lstm2.weight_ih_l0",
    "lstm2.weight_hh_l0",
    "lstm2.bias_ih_l0",
    "lstm2.bias_hh_l0",
    "fc1.weight",
    "fc1.bias",
    "fc2.weight",
    "fc2.bias",
];

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/actp_h8.pt")
}

/// Element k of parameter p, as the script writes it.
fn value(p: usize, k: usize) -> f32 {
    (((37 * k + 11 * p) % 101) as f64 - 50.0) as f32 / 250.0
}

fn actp(hidden: usize, seed: u64) -> Box<dyn Model> {
    let cfg = ModelConfig {
        seed,
        options: serde_yaml_ng::from_str(&format!("hidden: {hidden}")).unwrap(),
        ..ModelConfig::study()
    };
    Registry::builtin().build("actp", &cfg).unwrap()
}

fn batch() -> Batch {
    let frames: Vec<f32> = (0..2 * 20 * 48).map(|i| ((i * 7) % 13) as f32 / 13.0).collect();
    let poses: Vec<f32> = (0..2 * 20 * 6).map(|i| ((i * 5) % 11) as f32 / 11.0).collect();
    Batch {
        frames: Tensor::from_vec(frames, (2, 20, 48), &Device::Cpu).unwrap(),
        poses: Tensor::from_vec(poses, (2, 20, 6), &Device::Cpu).unwrap(),
        context: 10,
        horizon: 10,
    }
}

fn output(model: &dyn Model) -> Vec<f32> {
    model.forward(&batch(), Mode::Eval).unwrap().flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn a_torch_state_dict_loads_name_for_name() {
    let loaded = actp(8, 1);
    load_state_dict(loaded.as_ref(), &fixture()).unwrap();

    // The same weights set directly.
    let direct = actp(8, 2);
    assert_ne!(output(loaded.as_ref()), output(direct.as_ref()));
    {
        let data = direct.varmap().unwrap().data().lock().unwrap();
        for (p, name) in PARAMS.iter().enumerate() {
            let var = &data[*name];
            let values: Vec<f32> = (0..var.elem_count()).map(|k| value(p, k)).collect();
            var.set(&Tensor::from_vec(values, var.shape().clone(), &Device::Cpu).unwrap()).unwrap();
        }
    }
    assert_eq!(output(loaded.as_ref()), output(direct.as_ref()));
    let w = loaded.varmap().unwrap().data().lock().unwrap()["fc1.weight"].as_tensor().to_vec2::<f32>().unwrap();
    assert_eq!(w[1][2], value(8, 56 + 2), "row-major layout");
}

#[test]
fn safetensors_files_load_too() {
    let source = actp(8, 3);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("weights.safetensors");
    source.varmap().unwrap().save(&path).unwrap();
    let target = actp(8, 4);
    load_state_dict(target.as_ref(), &path).unwrap();
    assert_eq!(output(target.as_ref()), output(source.as_ref()));
}

#[test]
fn files_that_do_not_fit_are_refused_with_names() {
    // Shape mismatch: hidden 16 against the fixture's 8; the model is left unchanged.
    let wide = actp(16, 5);
    let before = output(wide.as_ref());
    let err = load_state_dict(wide.as_ref(), &fixture()).unwrap_err().to_string();
    assert!(err.contains("lstm1.weight_ih_l0: the model has [64, 48], the file [32, 48]"), "{err}");
    assert!(err.contains("fc2.weight: the model has [48, 16], the file [48, 8]"), "{err}");
    assert_eq!(output(wide.as_ref()), before);

    // Missing and unexpected names.
    let mlp = Registry::builtin().build("mlp", &ModelConfig::study()).unwrap();
    let err = load_state_dict(mlp.as_ref(), &fixture()).unwrap_err().to_string();
    assert!(err.contains("unexpected") && err.contains("lstm1.weight_ih_l0"), "{err}");
    let source = actp(8, 6);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("partial.safetensors");
    let tensors: std::collections::HashMap<String, Tensor> = source
        .varmap()
        .unwrap()
        .data()
        .lock()
        .unwrap()
        .iter()
        .filter(|(k, _)| k.as_str() != "fc2.bias")
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let err = load_state_dict(actp(8, 7).as_ref(), &path).unwrap_err().to_string();
    assert!(err.contains("missing fc2.bias") && err.contains("unexpected none"), "{err}");

    // A model without parameters, and a file that is not there.
    let persistence = Registry::builtin().build("persistence", &ModelConfig::study()).unwrap();
    assert!(load_state_dict(persistence.as_ref(), &fixture()).is_err());
    let err = load_state_dict(actp(8, 8).as_ref(), Path::new("no/such/file.pt")).unwrap_err();
    assert!(format!("{err:#}").contains("no/such/file.pt"), "{err:#}");
}
