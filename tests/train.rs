//! The trainer: losses, learning, determinism, resume, early stopping, validation splits.

use candle_core::{Device, Tensor};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use tactile_bench::data::WindowRef;
use tactile_bench::models::{Batch, Model, ModelConfig, Registry, TrainingDefaults};
use tactile_bench::nn::horizon_loss;
use tactile_bench::spec::{LossKind, TrainingOverrides, TrainingSpec, Validation};
use tactile_bench::train::{fit, split_validation, validation_loss, Progress, TrainReport, TrainSettings};

const C: usize = 3;
const H: usize = 2;
const P: usize = 6;

/// Trials whose frames follow from their poses by a fixed relation (a learnable problem).
struct Toy {
    trials: Vec<(Vec<f32>, Vec<f32>)>,
}

impl Toy {
    /// `trials` trials of `len` frames; `flip` mirrors the relation (frame → 1 − frame).
    fn new(trials: usize, len: usize, seed: u64, flip: bool) -> Self {
        let mut relation = ChaCha8Rng::seed_from_u64(99);
        let a: Vec<f32> = (0..48 * P).map(|_| relation.random_range(-2.0..2.0)).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let trials = (0..trials)
            .map(|_| {
                let mut pose = vec![0.5f32; P];
                let (mut frames, mut poses) = (Vec::new(), Vec::new());
                for _ in 0..len {
                    for p in pose.iter_mut() {
                        *p = (*p + rng.random_range(-0.1..0.1)).clamp(0.0, 1.0);
                    }
                    for k in 0..48 {
                        let s: f32 = (0..P).map(|j| a[k * P + j] * (pose[j] - 0.5)).sum();
                        let v = 0.5 + 0.4 * s.tanh();
                        frames.push(if flip { 1.0 - v } else { v });
                    }
                    poses.extend(&pose);
                }
                (frames, poses)
            })
            .collect();
        Toy { trials }
    }

    fn windows(&self) -> Vec<WindowRef> {
        let mut out = Vec::new();
        for (trial, (frames, _)) in self.trials.iter().enumerate() {
            for start in 0..=frames.len() / 48 - (C + H) {
                out.push(WindowRef { trial, start });
            }
        }
        out
    }

    fn batch(&self, windows: &[WindowRef]) -> candle_core::Result<Batch> {
        let t = C + H;
        let (mut frames, mut poses) = (Vec::<f32>::new(), Vec::<f32>::new());
        for w in windows {
            let (f, p) = &self.trials[w.trial];
            frames.extend(&f[w.start * 48..(w.start + t) * 48]);
            poses.extend(&p[w.start * P..(w.start + t) * P]);
        }
        let b = windows.len();
        Ok(Batch {
            frames: Tensor::from_vec(frames, (b, t, 48), &Device::Cpu)?,
            poses: Tensor::from_vec(poses, (b, t, P), &Device::Cpu)?,
            context: C,
            horizon: H,
        })
    }
}

/// A batch maker over `toy` that fails (as a killed process would stop) once it has made
/// `calls` batches, train and validation together.
fn failing_after(toy: &Toy, calls: usize) -> impl Fn(&[WindowRef]) -> candle_core::Result<Batch> + '_ {
    let made = std::cell::Cell::new(0usize);
    move |w: &[WindowRef]| {
        made.set(made.get() + 1);
        if made.get() > calls {
            candle_core::bail!("killed")
        }
        toy.batch(w)
    }
}

fn model(name: &str, options: &str) -> Box<dyn Model> {
    let cfg = ModelConfig {
        context: C,
        horizon: H,
        options: serde_yaml_ng::from_str(options).unwrap(),
        ..ModelConfig::study()
    };
    Registry::builtin().build(name, &cfg).unwrap()
}

fn settings(dir: &Path, loss: LossKind, epochs: usize, lr: f64) -> TrainSettings {
    TrainSettings {
        loss,
        epochs,
        learning_rate: lr,
        batch_size: 16,
        patience: 4,
        seed: 42,
        time_budget_s: 0.0,
        checkpoint_every_s: 0.0,
        checkpoint_dir: dir.to_path_buf(),
        tag: "test".into(),
    }
}

fn weights(model: &dyn Model) -> Vec<(String, Vec<f32>)> {
    let data = model.varmap().unwrap().data().lock().unwrap();
    let mut v: Vec<_> = data
        .iter()
        .map(|(k, var)| (k.clone(), var.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

fn scalar(t: Tensor) -> f32 {
    t.to_scalar::<f32>().unwrap()
}

#[test]
fn losses_on_hand_made_tensors() {
    let dev = Device::Cpu;
    // [B = 1, h = 3, 2]: errors per step 1, 2, 3 (absolute), uniform within a step.
    let pred = Tensor::new(&[[[1f32, 1.0], [2.0, 2.0], [3.0, 3.0]]], &dev).unwrap();
    let gt = Tensor::zeros((1, 3, 2), candle_core::DType::F32, &dev).unwrap();
    assert_eq!(scalar(horizon_loss(LossKind::L1, &pred, &gt).unwrap()), 2.0);
    assert!((scalar(horizon_loss(LossKind::Mse, &pred, &gt).unwrap()) - 14.0 / 3.0).abs() < 1e-6);
    // γ = [0, 0.5, 1]: (0·1 + 0.5·2 + 1·3) / 3 = 4/3.
    assert!((scalar(horizon_loss(LossKind::WeightedL1, &pred, &gt).unwrap()) - 4.0 / 3.0).abs() < 1e-6);
    // An error on the first step only weighs nothing.
    let first = Tensor::new(&[[[5f32, -5.0], [0.0, 0.0], [0.0, 0.0]]], &dev).unwrap();
    assert_eq!(scalar(horizon_loss(LossKind::WeightedL1, &first, &gt).unwrap()), 0.0);
    assert!((scalar(horizon_loss(LossKind::L1, &first, &gt).unwrap()) - 10.0 / 6.0).abs() < 1e-6);
    // Per-step L1 is a mean over batch and frame: two windows, image-shaped frames.
    let p4 = Tensor::ones((2, 2, 3, 2, 2), candle_core::DType::F32, &dev).unwrap();
    let g4 = p4.zeros_like().unwrap();
    assert_eq!(scalar(horizon_loss(LossKind::WeightedL1, &p4, &g4).unwrap()), 0.5);
    assert!(horizon_loss(LossKind::L1, &p4, &gt).is_err());
}

#[test]
fn settings_resolve_by_precedence() {
    let defaults = TrainingDefaults { loss: LossKind::Mse, epochs: 50, learning_rate: 1e-3, batch_size: 32 };
    let spec = TrainingSpec {
        epochs: Some(7),
        batch_size: Some(8),
        patience: 3,
        time_budget_s: 60.0,
        ..TrainingSpec::default()
    };
    let none = TrainingOverrides::default();
    let s = TrainSettings::resolve(&defaults, &spec, &none, 5, "ck".into(), "t".into());
    assert_eq!((s.loss, s.epochs, s.learning_rate, s.batch_size, s.patience), (LossKind::Mse, 7, 1e-3, 8, 3));
    assert_eq!((s.seed, s.time_budget_s, s.tag.as_str()), (5, 60.0, "t"));
    let own = TrainingOverrides {
        epochs: Some(2),
        learning_rate: Some(0.1),
        batch_size: Some(4),
        loss: Some(LossKind::L1),
        stride: None,
        time_budget_s: None,
    };
    let s = TrainSettings::resolve(&defaults, &spec, &own, 5, "ck".into(), "t".into());
    assert_eq!((s.loss, s.epochs, s.learning_rate, s.batch_size), (LossKind::L1, 2, 0.1, 4));
    let s = TrainSettings::resolve(&defaults, &TrainingSpec::default(), &none, 5, "ck".into(), "t".into());
    assert_eq!((s.epochs, s.batch_size, s.patience), (50, 32, 4));
}

#[test]
fn the_loss_decreases_on_a_learnable_problem() {
    let toy = Toy::new(3, 60, 1, false);
    let windows = toy.windows();
    let (train, val) = split_validation(&windows, &TrainingSpec::default(), &|_| 0, 42);
    for (name, options, loss) in [("mlp_ac", "{}", LossKind::L1), ("actp", "hidden: 16", LossKind::Mse)] {
        let dir = tempfile::tempdir().unwrap();
        let m = model(name, options);
        let mut s = settings(dir.path(), loss, 8, 3e-3);
        s.patience = 0;
        let r = fit(m.as_ref(), &s, &train, &val, &|w| toy.batch(w), &Progress::quiet()).unwrap();
        assert_eq!(r.epochs_run, 8, "{name}");
        assert_eq!(r.train_loss.len(), 8);
        assert_eq!(r.val_loss.len(), 8);
        let (first, last) = (r.train_loss[0], *r.train_loss.last().unwrap());
        assert!(last < 0.6 * first, "{name}: train loss {first} → {last}");
        assert!(r.val_loss.last().unwrap() < &r.val_loss[0], "{name}: val loss {:?}", r.val_loss);
        assert!(r.stop_reason.contains("maximum"), "{}", r.stop_reason);
        assert!(r.windows_per_s > 0.0 && r.wall_s > 0.0);
        // The model ends on its best epoch, whose validation loss it reproduces.
        let best = r.val_loss[r.best_epoch - 1];
        assert_eq!(r.best_epoch, 1 + (0..8).min_by(|&a, &b| r.val_loss[a].total_cmp(&r.val_loss[b])).unwrap());
        let again = validation_loss(m.as_ref(), &val, 16, loss, &|w| toy.batch(w)).unwrap();
        assert_eq!(again, best, "{name}");
    }
}

#[test]
fn the_same_seed_gives_bit_identical_curves() {
    let toy = Toy::new(2, 40, 2, false);
    let windows = toy.windows();
    let (train, val) = split_validation(&windows, &TrainingSpec::default(), &|_| 0, 42);
    let run = |seed: u64| {
        let dir = tempfile::tempdir().unwrap();
        let m = model("actp", "hidden: 8");
        let mut s = settings(dir.path(), LossKind::Mse, 3, 1e-3);
        s.seed = seed;
        let r = fit(m.as_ref(), &s, &train, &val, &|w| toy.batch(w), &Progress::quiet()).unwrap();
        (r.train_loss, r.val_loss, weights(m.as_ref()))
    };
    let a = run(42);
    assert_eq!(a, run(42));
    assert_ne!(a.0, run(43).0, "another shuffle seed, another curve");
}

/// What the interrupted-run tests compare with: a toy (two trials of 50 frames), its train and
/// validation windows, and an uninterrupted ACTP run of `epochs` on it.
struct Uninterrupted {
    toy: Toy,
    train: Vec<WindowRef>,
    val: Vec<WindowRef>,
    epochs: usize,
    report: TrainReport,
    weights: Vec<(String, Vec<f32>)>,
}

impl Uninterrupted {
    fn new(epochs: usize) -> Self {
        let toy = Toy::new(2, 50, 3, false);
        let (train, val) = split_validation(&toy.windows(), &TrainingSpec::default(), &|_| 0, 42);
        let dir = tempfile::tempdir().unwrap();
        let m = model("actp", "hidden: 8");
        let s = settings(dir.path(), LossKind::Mse, epochs, 2e-3);
        let report = fit(m.as_ref(), &s, &train, &val, &|w| toy.batch(w), &Progress::quiet()).unwrap();
        assert_eq!(report.resumed_from, None);
        Uninterrupted { weights: weights(m.as_ref()), toy, train, val, epochs, report }
    }

    /// Settings like the uninterrupted run's, checkpointing into `dir`.
    fn settings(&self, dir: &Path) -> TrainSettings {
        settings(dir, LossKind::Mse, self.epochs, 2e-3)
    }

    /// Batches per epoch, train and validation (the batch maker is called once for each).
    fn batches_per_epoch(&self, s: &TrainSettings) -> usize {
        self.train.len().div_ceil(s.batch_size) + self.val.len().div_ceil(s.batch_size)
    }

    /// Trains a freshly built model with `s`, resuming from its checkpoint, and checks that it
    /// resumed after `from` epochs and ended exactly where the uninterrupted run did.
    fn assert_resumes(&self, s: &TrainSettings, from: usize) {
        let m = model("actp", "hidden: 8");
        let resumed = fit(m.as_ref(), s, &self.train, &self.val, &|w| self.toy.batch(w), &Progress::quiet()).unwrap();
        assert_eq!(resumed.resumed_from, Some(from));
        assert_eq!(resumed.train_loss, self.report.train_loss);
        assert_eq!(resumed.val_loss, self.report.val_loss);
        assert_eq!((resumed.best_epoch, resumed.epochs_run), (self.report.best_epoch, self.report.epochs_run));
        assert_eq!(weights(m.as_ref()), self.weights);
    }
}

#[test]
fn a_resumed_run_equals_an_uninterrupted_one() {
    let whole = Uninterrupted::new(5);
    let (toy, train, val) = (&whole.toy, &whole.train, &whole.val);

    // Interrupt a second run in the middle of epoch 3 (the batch maker fails).
    let dir = tempfile::tempdir().unwrap();
    let s = whole.settings(dir.path());
    let failing = failing_after(toy, 2 * whole.batches_per_epoch(&s) + 2);
    assert!(fit(model("actp", "hidden: 8").as_ref(), &s, train, val, &failing, &Progress::quiet()).is_err());

    // A fresh process: the model rebuilt from its seed, training resumed from the checkpoint.
    whole.assert_resumes(&s, 2);

    // Calling it again returns the finished run with its best weights, training nothing.
    whole.assert_resumes(&s, 5);

    // Another tag discards the checkpoint and trains from scratch.
    let mut other = s.clone();
    other.tag = "another".into();
    other.epochs = 1;
    let fresh =
        fit(model("actp", "hidden: 8").as_ref(), &other, train, val, &|w| toy.batch(w), &Progress::quiet()).unwrap();
    assert_eq!((fresh.resumed_from, fresh.epochs_run), (None, 1));
    assert_eq!(fresh.train_loss[0], whole.report.train_loss[0]);
}

/// With mid-epoch checkpoints (here after every batch), a run killed inside an epoch resumes
/// from the batch it reached and ends bit-identical to an uninterrupted run.
#[test]
fn a_run_interrupted_mid_epoch_resumes_from_its_last_batch() {
    let whole = Uninterrupted::new(4);
    let dir = tempfile::tempdir().unwrap();
    let mut s = whole.settings(dir.path());
    s.checkpoint_every_s = 1e-9;
    let batches = whole.train.len().div_ceil(s.batch_size);
    assert!(batches >= 4, "the toy needs a few batches per epoch, has {batches}");
    let failing = failing_after(&whole.toy, 2 * whole.batches_per_epoch(&s) + 2);
    assert!(
        fit(model("actp", "hidden: 8").as_ref(), &s, &whole.train, &whole.val, &failing, &Progress::quiet()).is_err()
    );
    let state = tactile_bench::train::checkpoint::read_state(dir.path()).unwrap().unwrap();
    assert_eq!((state.epochs_done, state.partial.map(|p| p.batches_done)), (2, Some(2)));

    whole.assert_resumes(&s, 2);
}

#[test]
fn early_stopping_triggers_and_keeps_the_best_epoch() {
    // Validation windows follow the mirrored relation: the better the fit, the worse they do.
    let toy = Toy::new(2, 50, 4, false);
    let mirror = Toy::new(2, 50, 5, true);
    let mut both = Toy { trials: toy.trials.clone() };
    both.trials.extend(mirror.trials.clone());
    let windows = both.windows();
    let (train, val) = split_validation(
        &windows,
        &TrainingSpec { validation: Validation::Objects(vec![1]), ..TrainingSpec::default() },
        &|trial| if trial >= 2 { 1 } else { 0 },
        42,
    );
    let dir = tempfile::tempdir().unwrap();
    let m = model("mlp_ac", "{}");
    let mut s = settings(dir.path(), LossKind::L1, 40, 3e-3);
    s.patience = 2;
    let r = fit(m.as_ref(), &s, &train, &val, &|w| both.batch(w), &Progress::quiet()).unwrap();
    assert!(r.stop_reason.starts_with("early stopping"), "{}: {:?}", r.stop_reason, r.val_loss);
    assert!(r.epochs_run < 40);
    let n = r.val_loss.len();
    assert!(r.val_loss[n - 1] > r.val_loss[n - 2] && r.val_loss[n - 2] > r.val_loss[n - 3], "{:?}", r.val_loss);
    let best = (0..n).min_by(|&a, &b| r.val_loss[a].total_cmp(&r.val_loss[b])).unwrap();
    assert_eq!(r.best_epoch, best + 1);
    let now = validation_loss(m.as_ref(), &val, 16, LossKind::L1, &|w| both.batch(w)).unwrap();
    assert_eq!(now, r.val_loss[best]);
}

#[test]
fn validation_splits() {
    // Three trials of 10 windows each, given out of trial order.
    let mut windows: Vec<WindowRef> =
        (0..3).flat_map(|trial| (0..10).map(move |start| WindowRef { trial, start })).collect();
    windows.reverse();
    let objects = |trial: usize| [4u32, 5, 4][trial];

    let spec = TrainingSpec { validation_fraction: 0.1, ..TrainingSpec::default() };
    let (train, val) = split_validation(&windows, &spec, &objects, 1);
    assert_eq!(
        val,
        vec![WindowRef { trial: 2, start: 9 }, WindowRef { trial: 2, start: 8 }, WindowRef { trial: 2, start: 7 }]
    );
    assert_eq!(train.len(), 27);
    assert_eq!(train[0], windows[3], "train keeps the given order");

    let spec = TrainingSpec { validation: Validation::Random, validation_fraction: 0.2, ..TrainingSpec::default() };
    let (train, val) = split_validation(&windows, &spec, &objects, 1);
    assert_eq!((train.len(), val.len()), (24, 6));
    assert_eq!(split_validation(&windows, &spec, &objects, 1).1, val, "same seed, same split");
    assert_ne!(split_validation(&windows, &spec, &objects, 2).1, val, "another seed, another split");
    let mut all: Vec<WindowRef> = train.iter().chain(&val).copied().collect();
    all.sort();
    let mut expected = windows.clone();
    expected.sort();
    assert_eq!(all, expected);

    let spec = TrainingSpec { validation: Validation::Objects(vec![4]), ..TrainingSpec::default() };
    let (train, val) = split_validation(&windows, &spec, &objects, 1);
    assert_eq!(val.len(), 20);
    assert!(val.iter().all(|w| w.trial != 1) && train.iter().all(|w| w.trial == 1));

    let spec = TrainingSpec { validation_fraction: 0.0, ..TrainingSpec::default() };
    assert!(split_validation(&windows, &spec, &objects, 1).1.is_empty());
}

#[test]
fn without_validation_windows_the_train_loss_selects() {
    let toy = Toy::new(1, 30, 6, false);
    let dir = tempfile::tempdir().unwrap();
    let m = model("mlp", "{}");
    let r = fit(
        m.as_ref(),
        &settings(dir.path(), LossKind::L1, 3, 1e-3),
        &toy.windows(),
        &[],
        &|w| toy.batch(w),
        &Progress::quiet(),
    )
    .unwrap();
    assert!(r.val_loss.is_empty());
    assert_eq!(r.train_loss.len(), 3);
    assert!(r.best_epoch >= 1);
    let mut budget = settings(dir.path(), LossKind::L1, 3, 1e-3);
    budget.time_budget_s = 1e-9;
    budget.tag = "budget".into();
    let r = fit(m.as_ref(), &budget, &toy.windows(), &[], &|w| toy.batch(w), &Progress::quiet()).unwrap();
    assert_eq!(r.epochs_run, 1);
    assert!(r.stop_reason.contains("time budget"), "{}", r.stop_reason);
    let untrained = fit(
        Registry::builtin().build("persistence", &ModelConfig::study()).unwrap().as_ref(),
        &settings(dir.path(), LossKind::L1, 3, 1e-3),
        &toy.windows(),
        &[],
        &|w| toy.batch(w),
        &Progress::quiet(),
    )
    .unwrap();
    assert_eq!(untrained.epochs_run, 0);
}

#[test]
fn a_run_killed_between_the_weights_and_the_state_resumes_exactly() {
    // `last.safetensors` is written before `state.json`: a kill between the two leaves the
    // weights one epoch ahead of the state. Simulated: state.json of epoch 2 put back beside
    // the weights of epoch 3.
    let whole = Uninterrupted::new(5);
    let (toy, train, val) = (&whole.toy, &whole.train, &whole.val);
    let dir = tempfile::tempdir().unwrap();
    let s = whole.settings(dir.path());
    let failing_in_epoch = |epochs: usize| failing_after(toy, epochs * whole.batches_per_epoch(&s) + 2);
    assert!(fit(model("actp", "hidden: 8").as_ref(), &s, train, val, &failing_in_epoch(2), &Progress::quiet()).is_err());
    let state2 = std::fs::read(dir.path().join("state.json")).unwrap();
    assert!(fit(model("actp", "hidden: 8").as_ref(), &s, train, val, &failing_in_epoch(1), &Progress::quiet()).is_err());
    std::fs::write(dir.path().join("state.json"), state2).unwrap();

    whole.assert_resumes(&s, 3);
}

/// A model that records the training steps the trainer announces (ACTP inside).
struct StepRecorder {
    inner: Box<dyn Model>,
    steps: std::sync::Mutex<Vec<u64>>,
}

impl Model for StepRecorder {
    fn info(&self) -> &tactile_bench::models::ModelInfo {
        self.inner.info()
    }
    fn forward(&self, batch: &Batch, mode: tactile_bench::models::Mode) -> candle_core::Result<Tensor> {
        self.inner.forward(batch, mode)
    }
    fn varmap(&self) -> Option<&candle_nn::VarMap> {
        self.inner.varmap()
    }
    fn set_training_step(&self, step: u64) {
        self.steps.lock().unwrap().push(step);
    }
}

#[test]
fn the_trainer_announces_the_step_before_every_batch_and_resumes_the_count() {
    let toy = Toy::new(2, 40, 3, false);
    let windows = toy.windows();
    let (train, val) = split_validation(&windows, &TrainingSpec::default(), &|_| 0, 42);
    let dir = tempfile::tempdir().unwrap();
    let s = settings(dir.path(), LossKind::Mse, 3, 1e-3);
    let per_epoch = train.len().div_ceil(s.batch_size) as u64;
    assert!(per_epoch >= 2);
    let recorder = || StepRecorder { inner: model("actp", "hidden: 8"), steps: Default::default() };
    // Killed in the third epoch (after its first batch): steps 0 .. 2·per_epoch + 1 announced.
    let calls_per_epoch = per_epoch as usize + val.len().div_ceil(s.batch_size);
    let failing = failing_after(&toy, 2 * calls_per_epoch + 1);
    let first = recorder();
    assert!(fit(&first, &s, &train, &val, &failing, &Progress::quiet()).is_err());
    let announced = first.steps.lock().unwrap().clone();
    assert_eq!(announced[..2 * per_epoch as usize], (0..2 * per_epoch).collect::<Vec<_>>());
    // Resumed in a fresh process after epoch 2: the count continues from the restored steps.
    let second = recorder();
    let r = fit(&second, &s, &train, &val, &|w| toy.batch(w), &Progress::quiet()).unwrap();
    assert_eq!(r.resumed_from, Some(2));
    assert_eq!(*second.steps.lock().unwrap(), (2 * per_epoch..3 * per_epoch).collect::<Vec<_>>());
}
