//! The streaming predictor: the fast ACTP step against the candle forward, the causal
//! preprocessing against the batch pipeline, the streamed predictions and slip probabilities
//! against batch evaluation (real data when TACTILE_DATA is set, else synthetic), and a
//! results folder written by `run` served back.

mod common;

use candle_core::{Device, Tensor};
use tactile_bench::data::preprocess::prepare;
use tactile_bench::data::scaler::Scaler;
use tactile_bench::data::splits::Role;
use tactile_bench::data::{RawTrial, Trial, TACTILE_DIM};
use tactile_bench::eval::{score_trial, EvalSettings};
use tactile_bench::models::{Batch, Mode, Model, ModelConfig, Registry};
use tactile_bench::record::ResultRecord;
use tactile_bench::slip::pipeline::{frame, predicted_pair, Samples};
use tactile_bench::slip::{ForestSpec, SlipFeatures};
use tactile_bench::spec::{Angles, PreprocessSpec, WindowStarts};
use tactile_bench::stream::{EnginePath, StreamOptions, StreamPredictor, StreamPreprocessor};

/// Deterministic values in [0, 1).
fn values(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed.wrapping_mul(97)) % 10_000) as f32 / 10_000.0
        })
        .collect()
}

fn actp(context: usize, horizon: usize, pose_dim: usize) -> Box<dyn Model> {
    let cfg = ModelConfig { context, horizon, pose_dim, ..ModelConfig::study() };
    Registry::builtin().build("actp", &cfg).unwrap()
}

#[test]
fn fast_actp_step_matches_the_candle_forward() {
    let (b, c, h, p) = (3, 10, 10, 6);
    let model = actp(c, h, p);
    let frames = values(b * (c + h) * TACTILE_DIM, 1);
    let poses = values(b * (c + h) * p, 2);
    let batch = Batch {
        frames: Tensor::from_vec(frames.clone(), (b, c + h, TACTILE_DIM), &Device::Cpu).unwrap(),
        poses: Tensor::from_vec(poses.clone(), (b, c + h, p), &Device::Cpu).unwrap(),
        context: c,
        horizon: h,
    };
    let want = model.forward(&batch, Mode::Eval).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mut cell = model.fast_recurrent().expect("ACTP has a fast path").unwrap();
    let s = cell.state_len();
    let mut state = vec![0f32; b * s];
    let (mut x, mut action, mut state_pose, mut out) =
        (vec![0f32; b * TACTILE_DIM], vec![0f32; b * p], vec![0f32; b * p], vec![0f32; b * TACTILE_DIM]);
    for w in 0..b {
        state_pose[w * p..(w + 1) * p].copy_from_slice(&poses[w * (c + h) * p..w * (c + h) * p + p]);
    }
    let mut got = vec![0f32; b * h * TACTILE_DIM];
    for i in 0..c + h - 1 {
        for w in 0..b {
            if i < c {
                let at = (w * (c + h) + i) * TACTILE_DIM;
                x[w * TACTILE_DIM..(w + 1) * TACTILE_DIM].copy_from_slice(&frames[at..at + TACTILE_DIM]);
            }
            let at = (w * (c + h) + i + 1) * p;
            action[w * p..(w + 1) * p].copy_from_slice(&poses[at..at + p]);
        }
        cell.step(&x, &action, &state_pose, &mut state, &mut out);
        if i + 1 >= c {
            for w in 0..b {
                let at = (w * h + i + 1 - c) * TACTILE_DIM;
                got[at..at + TACTILE_DIM].copy_from_slice(&out[w * TACTILE_DIM..(w + 1) * TACTILE_DIM]);
            }
        }
        x.copy_from_slice(&out);
    }
    let diff = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(diff < 1e-5, "fast ACTP differs from candle by {diff}");
    assert!(want.iter().any(|v| v.abs() > 0.05), "a non-trivial prediction");
}

/// The trials of the test: real ones when TACTILE_DATA is set, else synthetic.
fn raw_trials() -> Vec<RawTrial> {
    match common::real_data() {
        Some(dir) => tactile_bench::data::flat::load_flat(&dir, 1).unwrap().0,
        None => {
            let spec = tactile_bench::spec::SyntheticSpec { train_trials: 4, test_trials: 3, frames: 160, seed: 5 };
            tactile_bench::data::synthetic::generate(&spec)
        }
    }
}

/// A train trial and a test trial of `raw` (the test one cut to at most 400 frames to keep
/// the test short), prepared with `pre`, and the scaler fitted on the train trials.
fn prepared(raw: &[RawTrial], pre: &PreprocessSpec) -> (Vec<Trial>, Scaler, RawTrial) {
    let trials: Vec<Trial> = raw.iter().map(|r| prepare(r, pre)).collect();
    let train: Vec<&Trial> = trials.iter().filter(|t| t.folder == "train").collect();
    let scaler = Scaler::fit(&train);
    let mut test = raw.iter().find(|r| r.folder == "test").expect("a test trial").clone();
    let n = (test.tactile.len() / TACTILE_DIM).min(400);
    test.tactile.truncate(n * TACTILE_DIM);
    test.ee.truncate(n);
    test.marker_z.truncate(n);
    (trials, scaler, test)
}

#[test]
fn streamed_preprocessing_equals_the_batch_pipeline() {
    let raw = raw_trials();
    for pre in [
        PreprocessSpec::default(),
        PreprocessSpec { smoothing: false, angles: Angles::Unwrapped, ..Default::default() },
        PreprocessSpec { offset: false, angles: Angles::Sincos, smoothing_window: 5, ..Default::default() },
    ] {
        let (_, scaler, test) = prepared(&raw, &pre);
        let want = scaler.apply(&prepare(&test, &pre));
        let mut sp = StreamPreprocessor::new(&pre, scaler).unwrap();
        let p = sp.pose_len();
        let (mut f, mut pose, mut planned) = (vec![0f32; TACTILE_DIM], vec![0f32; p], vec![0f32; 3 * p]);
        let mut emitted = 0;
        for (r, ee) in test.ee.iter().enumerate() {
            let row = &test.tactile[r * TACTILE_DIM..(r + 1) * TACTILE_DIM];
            if !sp.push(row, ee, &mut f, &mut pose).unwrap() {
                continue;
            }
            let i = sp.next_index() - 1;
            if i >= want.len() {
                break; // the batch trims the last lo frames, the stream emits what is complete
            }
            assert_eq!(f, frame(&want.tactile, i), "frame {i} ({pre:?})");
            assert_eq!(pose, want.pose[i * p..(i + 1) * p], "pose {i}");
            if i + 3 < want.len() {
                let ahead: Vec<[f64; 7]> = test.ee[r + 1..].iter().take(3).copied().collect();
                sp.planned(&ahead, 3, &mut planned).unwrap();
                assert_eq!(planned, want.pose[(i + 1) * p..(i + 4) * p], "planned poses after {i}");
            }
            emitted += 1;
        }
        assert_eq!(emitted, want.len(), "every batch frame streamed ({pre:?})");
    }
}

/// Streams `test` through `predictor` with the recorded poses as the plan; returns per
/// window start the predicted frames and slip probabilities.
fn stream_trial(predictor: &mut StreamPredictor, test: &RawTrial) -> Vec<(usize, Vec<f32>, Vec<f64>)> {
    let (c, h, delay) = (predictor.context(), predictor.horizon(), predictor.delay());
    let mut out = Vec::new();
    for (r, ee) in test.ee.iter().enumerate() {
        if r + h - delay >= test.ee.len() {
            break;
        }
        let planned: Vec<[f64; 7]> = test.ee[r + 1..=r + h - delay].to_vec();
        let row = &test.tactile[r * TACTILE_DIM..(r + 1) * TACTILE_DIM];
        if let Some(p) = predictor.push(row, ee, &planned).unwrap() {
            out.push((p.frame + 1 - c, p.normalised.to_vec(), p.slip_probability.to_vec()));
        }
    }
    out
}

#[test]
fn streaming_predictions_and_slip_equal_batch_evaluation() {
    let raw = raw_trials();
    let pre = PreprocessSpec::default();
    let (trials, scaler, test) = prepared(&raw, &pre);
    let (c, h, p) = (10, 10, 6);
    let scaled_train: Vec<_> = trials.iter().filter(|t| t.folder == "train").map(|t| scaler.apply(t)).collect();
    // A small forest on true train frames: any fitted forest shows the alignment.
    let mut samples = Samples::new(SlipFeatures::FrameAndDelta);
    for t in &scaled_train {
        for f in 1..t.len() {
            let z = frame(&t.tactile, f)[40];
            samples.push(frame(&t.tactile, f), Some(frame(&t.tactile, f - 1)), z > 0.5);
        }
    }
    let forest_spec = ForestSpec { trees: 10, ..Default::default() };
    let scaled_test = vec![scaler.apply(&prepare(&test, &pre))];
    let settings = EvalSettings {
        context: c,
        horizon: h,
        starts: WindowStarts::All,
        batch_size: 32,
        train_stride: 1,
        test_stride: 1,
        samples: 1,
        ssim: false,
        device: Device::Cpu,
    };
    let batch = score_trial(actp(c, h, p).as_ref(), &scaled_test, 0, Role::TestSeen, &settings).unwrap();
    assert!(batch.windows > 20, "enough windows: {}", batch.windows);
    let forest = samples.fit(&forest_spec).unwrap();
    for (engine, tolerance) in [(EnginePath::Auto, 1e-5), (EnginePath::Candle, 1e-5)] {
        let opts = StreamOptions { engine };
        let forests = vec![(h, samples.fit(&forest_spec).unwrap())];
        let mut predictor = StreamPredictor::new(
            actp(c, h, p),
            &pre,
            scaler.clone(),
            forests,
            SlipFeatures::FrameAndDelta,
            c,
            h,
            &opts,
        )
        .unwrap();
        assert_eq!(predictor.engine_name(), if engine == EnginePath::Auto { "fast" } else { "candle" });
        let streamed = stream_trial(&mut predictor, &test);
        let (mut worst, mut compared, mut flips) = (0f32, 0, 0);
        for (start, pred, prob) in &streamed {
            let Some(w) = batch.starts.iter().position(|s| s == start) else { continue };
            let want = &batch.predictions[w * h * TACTILE_DIM..(w + 1) * h * TACTILE_DIM];
            worst = pred.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(worst, f32::max);
            // The forest on the batch predictions, as the runner builds its samples.
            let last_context = frame(&scaled_test[0].tactile, start + c - 1);
            let mut row = Samples::new(SlipFeatures::FrameAndDelta);
            let (k_frame, k_prev) = predicted_pair(&batch.predictions, w, h, h, last_context);
            row.push(k_frame, Some(k_prev), false);
            let batch_p =
                forest.predict_proba(&ndarray::Array2::from_shape_vec((1, 96), row.features().to_vec()).unwrap())[0];
            if (prob[h - 1] > 0.5) != (batch_p > 0.5) {
                flips += 1;
            }
            assert!(
                (prob[h - 1] - batch_p).abs() <= 0.1 + 1e-12,
                "window {start}: slip probability {} against batch {batch_p}",
                prob[h - 1]
            );
            compared += 1;
        }
        assert_eq!(compared, batch.windows, "{engine:?}: every batch window streamed");
        assert!(worst < tolerance, "{engine:?}: streamed predictions differ from batch evaluation by {worst}");
        assert!(flips * 100 <= compared, "{engine:?}: {flips} of {compared} slip alarms differ");
        eprintln!("{engine:?}: {compared} windows, max |diff| {worst:e}, {flips} alarm flips");
    }
}

#[test]
fn a_results_folder_is_served_back() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: stream\n{}preprocess: {{ scaler_fit: train, stride: 2 }}\nmodels:\n  - name: actp\n    options: {{ hidden: 24 }}\n  - name: mlp\ntraining: {{ epochs: 1, threads: 1 }}\nslip: {{ forest: {{ trees: 10 }}, horizons: [5, 10] }}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec_path = common::write_spec(tmp.path(), &yaml);
    let registry = Registry::builtin();
    let out = tactile_bench::runner::run(&spec_path, &registry, &Default::default()).unwrap();
    let e = StreamPredictor::load(&out.dir, None, &registry, &StreamOptions::default()).unwrap_err();
    assert!(e.to_string().contains("--model"), "{e}");
    let e = StreamPredictor::load(&out.dir, Some("pmn"), &registry, &StreamOptions::default()).unwrap_err();
    assert!(e.to_string().contains("manifest.json") && e.to_string().contains("pmn"), "{e}");
    for model in ["actp", "mlp"] {
        let mut predictor = StreamPredictor::load(&out.dir, Some(model), &registry, &StreamOptions::default()).unwrap();
        assert_eq!(predictor.engine_name(), if model == "actp" { "fast" } else { "candle" });
        let record = ResultRecord::read(&out.dir.join(format!("records/{model}-seed42.json"))).unwrap();
        let trace = record.trace.as_ref().unwrap();
        let synthetic = tactile_bench::spec::SyntheticSpec { train_trials: 4, test_trials: 4, frames: 60, seed: 3 };
        let test =
            tactile_bench::data::synthetic::generate(&synthetic).into_iter().find(|t| t.name == trace.trial).unwrap();
        let streamed = stream_trial(&mut predictor, &test);
        let c = record.context;
        let mut compared = 0;
        for step in &trace.steps {
            for (start, pred, _) in &streamed {
                let target = start + c + step.step - 1;
                let Some(n) =
                    target.checked_sub(step.first_frame).filter(|n| (n + 1) * TACTILE_DIM <= step.values.len())
                else {
                    continue;
                };
                let want = &step.values[n * TACTILE_DIM..(n + 1) * TACTILE_DIM];
                let got = &pred[(step.step - 1) * TACTILE_DIM..step.step * TACTILE_DIM];
                let diff = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                assert!(diff < 1e-5, "{model}: window {start} step {}: {diff}", step.step);
                compared += 1;
            }
        }
        assert!(compared > 20, "{model}: {compared} traced predictions compared");
        // The run's slip alarms of the traced trial, at both horizons.
        for slip in &record.slip {
            let alarms = &slip.trace.as_ref().unwrap().alarms;
            let first_t = slip.trace.as_ref().unwrap().first_t;
            let mut agree = 0;
            for (start, _, prob) in &streamed {
                let t = start + c - 1;
                if let Some(&a) = t.checked_sub(first_t).and_then(|i| alarms.get(i)) {
                    agree += usize::from(a == (prob[slip.horizon - 1] > 0.5));
                }
            }
            assert!(
                agree + 1 >= alarms.len() && !alarms.is_empty(),
                "{model} h{}: {agree} of {} alarms agree",
                slip.horizon,
                alarms.len()
            );
        }
        assert!(predictor.has_slip() && predictor.delay() == 2);
    }
    // The saved forests predict what the refitted ones do, bit for bit, on every frame of
    // every test trial.
    let spec = tactile_bench::spec::load_spec(&spec_path).unwrap();
    let synthetic = tactile_bench::spec::SyntheticSpec { train_trials: 4, test_trials: 4, frames: 60, seed: 3 };
    for model in ["actp", "mlp"] {
        let record = ResultRecord::read(&out.dir.join(format!("records/{model}-seed42.json"))).unwrap();
        let scaler: Scaler = record.scaler.clone();
        let mut frames = Samples::new(SlipFeatures::FrameAndDelta);
        for raw in tactile_bench::data::synthetic::generate(&synthetic).iter().filter(|t| t.folder == "test") {
            let scaled = scaler.apply(&prepare(raw, &spec.preprocess));
            for f in 1..scaled.tactile.len() / TACTILE_DIM {
                frames.push(frame(&scaled.tactile, f), Some(frame(&scaled.tactile, f - 1)), false);
            }
        }
        let x = ndarray::Array2::from_shape_vec(
            (frames.len(), SlipFeatures::FrameAndDelta.dim()),
            frames.features().to_vec(),
        )
        .unwrap();
        for k in [5, 10] {
            let path = tactile_bench::slip::store::forest_path(&out.dir, &format!("{model}-seed42"), k);
            let (saved, _) = tactile_bench::slip::store::load_forest(&path).unwrap();
            let refitted = tactile_bench::slip::store::refit_forest(&path).unwrap();
            let bits = |f: &tactile_bench::slip::SlipForest| {
                f.predict_proba(&x).iter().map(|p| p.to_bits()).collect::<Vec<u64>>()
            };
            assert_eq!(bits(&saved), bits(&refitted), "{model} h{k}: {} test frames", frames.len());
        }
    }
    // replay: a bad trial folder is named; a real trial (any trial: the cell's scaler
    // applies) replays with latencies and alarms.
    let opts = tactile_bench::stream::replay::ReplayOptions { model: Some("actp".into()), realtime: false };
    let missing = tmp.path().join("no-such-trial");
    let e = tactile_bench::stream::replay::replay(&out.dir, &missing, &registry, &opts).unwrap_err();
    assert!(e.to_string().contains("no-such-trial"), "{e}");
    if let Some(data) = common::real_data() {
        let trial = std::fs::read_dir(data.join("test"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.is_dir())
            .min()
            .unwrap();
        let r = tactile_bench::stream::replay::replay(&out.dir, &trial, &registry, &opts).unwrap();
        assert!(r.report.contains("p50") && r.report.contains("slip at t+10"), "{}", r.report);
        assert_eq!(r.latencies.len(), r.alarms.len());
        assert!(r.alarms.len() > 100, "{}", r.report);
    }
    // A forest file missing: the error names it.
    std::fs::remove_file(tactile_bench::slip::store::forest_path(&out.dir, "mlp-seed42", 5)).unwrap();
    let e = StreamPredictor::load(&out.dir, Some("mlp"), &registry, &StreamOptions::default()).unwrap_err();
    assert!(e.to_string().contains("forests/mlp-seed42-h5.safetensors"), "{e}");
}
