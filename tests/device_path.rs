//! The composed path — the candle operations a GPU runs (`ops::path`) — forced on the
//! CPU and compared with the CPU kernels: for every registered model, the evaluation forward
//! pass, the training loss and every parameter's gradient agree within a stated tolerance;
//! Adam's device update gives the host loop's weights; and a small study trains, checkpoints
//! and scores on the composed path end to end.
//!
//! Tolerances (relative to the largest magnitude of the compared values): 1e-4 for
//! predictions and losses, 2e-3 for gradients, whose sums run in another order in candle's
//! `conv2d` than in the kernels' im2col products and accumulate over the recurrent steps;
//! 1e-6 for Adam's update from the same gradients; 1e-3 for test MAE after two epochs.

mod common;

use candle_core::Tensor;
use std::sync::Mutex;
use tactile_bench::models::{Conventions, Mode, ModelConfig, Registry};
use tactile_bench::ops::path::set_composed_on_cpu;
use tactile_bench::spec::LossKind;
use tactile_bench::train::adam::Adam;

/// The path switch is process-wide: tests that set it take this lock.
static PATH: Mutex<()> = Mutex::new(());

/// Runs `f` with the composed path forced (`composed`) or not, then releases it.
fn on_path<R>(composed: bool, f: impl FnOnce() -> R) -> R {
    let _guard = PATH.lock().unwrap_or_else(|e| e.into_inner());
    set_composed_on_cpu(composed);
    let r = f();
    set_composed_on_cpu(false);
    r
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Asserts `|a − b| ≤ tol · max(1, max |b|)` element-wise.
fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
    let (k, worst) =
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .enumerate()
            .fold((0, 0f32), |w, (k, d)| if d > w.1 { (k, d) } else { w });
    assert!(worst <= tol * scale, "{what}: value {k} differs by {worst} (allowed {})", tol * scale);
}

/// A small configuration of `name`: 3 context and 2 predicted frames, CDNA on 16×16 images.
fn config(name: &str) -> ModelConfig {
    let options = if name == "cdna" { "{ image_size: 16, schedsamp_k: 5 }" } else { "{}" };
    ModelConfig {
        context: 3,
        horizon: 2,
        seed: 7,
        options: serde_yaml_ng::from_str(options).unwrap(),
        ..ModelConfig::study()
    }
}

/// What one path computes for a model: evaluation predictions, the training loss and the
/// gradient of every parameter (by name; `None` where a parameter gets none).
struct Pass {
    prediction: Vec<f32>,
    loss: f32,
    grads: Vec<(String, Option<Vec<f32>>)>,
}

fn pass(name: &str, cfg: &ModelConfig, composed: bool) -> Pass {
    on_path(composed, || {
        let model = Registry::builtin().build(name, cfg).unwrap();
        let batch = common::random_batch(model.as_ref(), cfg, 3, 11);
        let prediction = flat(&model.forward(&batch, Mode::Eval).unwrap());
        let Some(varmap) = model.varmap() else { return Pass { prediction, loss: 0.0, grads: Vec::new() } };
        let loss = model.training_loss(&batch, LossKind::L1).unwrap();
        let store = loss.backward().unwrap();
        let mut grads: Vec<_> = varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), store.get(v.as_tensor()).map(flat)))
            .collect();
        grads.sort_by(|a, b| a.0.cmp(&b.0));
        Pass { prediction, loss: loss.to_scalar::<f32>().unwrap(), grads }
    })
}

/// Asserts that `name` built from `cfg` computes the same on both paths.
fn agrees_on_both_paths(name: &str, cfg: &ModelConfig) {
    let (fast, composed) = (pass(name, cfg, false), pass(name, cfg, true));
    assert_close(&composed.prediction, &fast.prediction, 1e-4, &format!("{name}: prediction"));
    assert_close(&[composed.loss], &[fast.loss], 1e-4, &format!("{name}: training loss"));
    assert_eq!(composed.grads.len(), fast.grads.len(), "{name}: parameters");
    for ((n, c), (_, f)) in composed.grads.iter().zip(&fast.grads) {
        match (c, f) {
            (Some(c), Some(f)) => assert_close(c, f, 2e-3, &format!("{name}: gradient of {n}")),
            // Buffers (batch-norm running statistics) are never trained, on either path.
            (None, None) => assert!(n.contains("running_"), "{name}: parameter {n} gets no gradient"),
            _ => panic!("{name}: {n} gets a gradient on one path only"),
        }
    }
}

#[test]
fn every_model_agrees_on_both_paths() {
    for name in Registry::builtin().names() {
        agrees_on_both_paths(name, &config(name));
    }
}

#[test]
fn cdna_in_the_authors_layout_agrees_on_both_paths() {
    let cfg = ModelConfig { conventions: Conventions::Authors, ..config("cdna") };
    agrees_on_both_paths("cdna", &cfg);
}

#[test]
fn adams_device_update_matches_the_host_loop() {
    let _guard = PATH.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = config("actp");
    let model = Registry::builtin().build("actp", &cfg).unwrap();
    let varmap = model.varmap().unwrap();
    let batch = common::random_batch(model.as_ref(), &cfg, 3, 11);
    let vars: Vec<_> = {
        let mut v: Vec<_> = varmap.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let start: Vec<Tensor> = vars.iter().map(|(_, v)| v.as_tensor().copy().unwrap()).collect();
    let grads = model.training_loss(&batch, LossKind::L1).unwrap().backward().unwrap();
    let mut after = Vec::new();
    for composed in [false, true] {
        set_composed_on_cpu(composed);
        for ((_, v), s) in vars.iter().zip(&start) {
            v.set(s).unwrap();
        }
        let mut adam = Adam::new(varmap, 1e-3).unwrap();
        for _ in 0..3 {
            adam.step(&grads).unwrap();
        }
        let moments: Vec<Vec<f32>> = adam.state_tensors().unwrap().iter().map(|(_, t)| flat(t)).collect();
        after.push((vars.iter().map(|(_, v)| flat(v.as_tensor())).collect::<Vec<_>>(), moments));
        set_composed_on_cpu(false);
    }
    let ((w_fast, m_fast), (w_comp, m_comp)) = (&after[0], &after[1]);
    for (((name, _), a), b) in vars.iter().zip(w_comp).zip(w_fast) {
        assert_close(a, b, 1e-6, &format!("weights of {name} after 3 steps"));
    }
    for (k, (a, b)) in m_comp.iter().zip(m_fast).enumerate() {
        assert_close(a, b, 1e-6, &format!("Adam moment tensor {k}"));
    }
}

#[test]
fn a_study_trains_checkpoints_and_scores_on_the_composed_path() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: composed\n{}models: [{{name: actp}}, {{name: pmn, training: {{ stride: 64 }}}}]\ntraining: {{ epochs: 2 }}\nevaluation: {{ ssim: false, test_stride: 8, train_stride: 64 }}\nslip: {{ enabled: false }}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let registry = Registry::builtin();
    let run =
        |composed| on_path(composed, || tactile_bench::runner::run(&spec, &registry, &Default::default()).unwrap());
    let record = |dir: &std::path::Path, stem: &str| {
        tactile_bench::record::ResultRecord::read(&dir.join("records").join(format!("{stem}.json"))).unwrap()
    };
    let composed = run(true);
    assert!(composed.tables.contains("PMN"), "{}", composed.tables);
    let on_composed = record(&composed.dir, "pmn-seed42");
    assert_eq!(on_composed.provenance.machine.device.as_deref(), Some("cpu (composed ops)"));
    // The composed path is another cell (its last digits differ from the kernels'): the
    // fast run beside it trains again instead of taking the composed records as its own.
    let fast = run(false);
    let on_kernels = record(&fast.dir, "pmn-seed42");
    assert_eq!(on_kernels.provenance.machine.device, None);
    assert_ne!(on_kernels.provenance.cell_key, on_composed.provenance.cell_key);
    // Trained for two epochs on either path, the scores still agree closely.
    for (a, b) in on_composed.trials.iter().zip(&on_kernels.trials) {
        assert_eq!((&a.trial, a.windows), (&b.trial, b.windows));
        let (ma, mb): (Vec<f32>, Vec<f32>) =
            (a.taxels.mae.iter().map(|&v| v as f32).collect(), b.taxels.mae.iter().map(|&v| v as f32).collect());
        assert_close(&ma, &mb, 1e-3, &format!("PMN test MAE of {}", a.trial));
    }
}
