//! The slip forest behind linfa's traits: fit / predict, determinism, class weights, errors,
//! the features; and (ignored, on request) the backend comparison of
//! `results/forest_backends.md`.

mod slip_data;

use linfa::prelude::{Fit, Predict};
use linfa::Dataset;
use ndarray::{s, Array1, Array2, Axis};
use tactile_bench::slip::synthetic::synthetic_problem;
use tactile_bench::slip::{
    frame_features, ClassWeight, FeaturesPerSplit, ForestSpec, SlipFeatures, SlipForest, SlipForestError,
    SlipForestParams,
};

fn small_spec(seed: u64) -> ForestSpec {
    ForestSpec { trees: 20, seed, ..ForestSpec::default() }
}

fn fit(spec: ForestSpec, x: &Array2<f64>, y: &Array1<bool>) -> SlipForest {
    SlipForestParams(spec).fit(&Dataset::new(x.clone(), y.clone())).unwrap()
}

fn accuracy_f1(pred: &Array1<bool>, y: &Array1<bool>) -> (f64, f64) {
    let mut counts = tactile_bench::slip::SlipCounts::default();
    for (&p, &t) in pred.iter().zip(y) {
        counts.add_pair(p, t);
    }
    ((counts.tp + counts.tn) as f64 / y.len() as f64, counts.f1())
}

#[test]
fn fits_and_predicts_held_out_samples() {
    let (x, y) = synthetic_problem(3000, 1);
    let (xt, yt) = synthetic_problem(1000, 2);
    let forest = fit(small_spec(7), &x, &y);
    assert_eq!(forest.n_features(), 96);
    let pred: Array1<bool> = forest.predict(&xt);
    let (acc, f1) = accuracy_f1(&pred, &yt);
    // 5 % of labels are flipped, so about 0.95 is the ceiling.
    assert!(acc > 0.9, "held-out accuracy {acc}");
    assert!(f1 > 0.6, "held-out f1 {f1}");
    let proba = forest.predict_proba(&xt);
    assert!(proba.iter().all(|p| (0.0..=1.0).contains(p)));
    for i in 0..50 {
        let row = xt.row(i).to_vec();
        assert_eq!(forest.proba_one(&row), proba[i]);
        assert_eq!(forest.predict_one(&row), pred[i]);
    }
}

#[test]
fn same_seed_same_forest_other_seed_other_forest() {
    let (x, y) = synthetic_problem(1500, 3);
    let (xt, _) = synthetic_problem(500, 4);
    let a = fit(small_spec(11), &x, &y).predict_proba(&xt);
    let b = fit(small_spec(11), &x, &y).predict_proba(&xt);
    assert_eq!(a, b);
    let c = fit(small_spec(12), &x, &y).predict_proba(&xt);
    assert_ne!(a, c);
}

#[test]
fn balanced_class_weight_raises_recall_of_the_rare_class() {
    let (x, y) = synthetic_problem(3000, 5);
    let (xt, yt) = synthetic_problem(2000, 6);
    let spec = ForestSpec { max_depth: Some(2), ..small_spec(1) };
    let recall = |pred: Array1<bool>| {
        let tp = pred.iter().zip(&yt).filter(|(&p, &t)| p && t).count();
        tp as f64 / yt.iter().filter(|&&t| t).count() as f64
    };
    let plain = recall(fit(spec.clone(), &x, &y).predict(&xt));
    let balanced = recall(fit(ForestSpec { class_weight: ClassWeight::Balanced, ..spec }, &x, &y).predict(&xt));
    assert!(balanced > plain + 0.05, "recall plain {plain}, balanced {balanced}");
}

#[test]
fn features_per_split_and_depth_change_the_forest() {
    let (x, y) = synthetic_problem(1500, 7);
    let (xt, _) = synthetic_problem(300, 8);
    let base = fit(small_spec(3), &x, &y).predict_proba(&xt);
    let all = fit(ForestSpec { features_per_split: FeaturesPerSplit::All, ..small_spec(3) }, &x, &y).predict_proba(&xt);
    let stump = fit(ForestSpec { max_depth: Some(1), ..small_spec(3) }, &x, &y).predict_proba(&xt);
    assert_ne!(base, all);
    assert_ne!(base, stump);
}

#[test]
fn bad_training_sets_are_errors() {
    let params = SlipForestParams(small_spec(0));
    let empty = Dataset::new(Array2::<f64>::zeros((0, 96)), Array1::<bool>::from_elem(0, false));
    assert!(matches!(params.fit(&empty), Err(SlipForestError::Empty)));
    let mut x = Array2::<f64>::zeros((4, 96));
    x[[2, 5]] = f64::NAN;
    let nan = Dataset::new(x, Array1::from_elem(4, true));
    assert!(matches!(params.fit(&nan), Err(SlipForestError::NonFinite(2))));
}

#[test]
fn frame_features_append_the_change_from_the_previous_frame() {
    let frames: Vec<f32> = (0..3 * 48).map(|i| i as f32).collect();
    let f = frame_features(&frames, SlipFeatures::FrameAndDelta);
    assert_eq!(f.dim(), (3, 96));
    assert_eq!(f.slice(s![0, 48..]).sum(), 0.0);
    assert!(f.slice(s![1.., 48..]).iter().all(|&d| d == 48.0));
    assert_eq!(f[[2, 0]], 96.0);
    let g = frame_features(&frames, SlipFeatures::Frame);
    assert_eq!(g, f.slice(s![.., ..48]).to_owned());
}

// ---- the backend comparison (cargo test --release --test slip_forest -- --ignored) ----

/// Raw tactile frames and default slip labels of each trial of a split.
fn real_split(dir: &std::path::Path, split: &'static str) -> (Vec<Vec<f64>>, Vec<Vec<bool>>) {
    let spec = tactile_bench::slip::SlipSpec::default();
    slip_data::read_trials(dir, split)
        .iter()
        .map(|t| (slip_data::read_tactile(t), tactile_bench::slip::slip_labels(&t.marker_z, &spec).labels))
        .unzip()
}

/// Min-max scales frames with the train `range` and stacks their features.
fn scale_and_stack(frames: &[Vec<f64>], range: &(Vec<f64>, Vec<f64>)) -> Array2<f64> {
    let parts: Vec<Array2<f64>> = frames
        .iter()
        .map(|f| {
            let scaled: Vec<f64> = f
                .iter()
                .enumerate()
                .map(|(i, &v)| (v - range.0[i % 48]) / (range.1[i % 48] - range.0[i % 48]).max(1e-9))
                .collect();
            frame_features(&scaled, SlipFeatures::FrameAndDelta)
        })
        .collect();
    let views: Vec<_> = parts.iter().map(|p| p.view()).collect();
    ndarray::concatenate(Axis(0), &views).unwrap()
}

/// Fits each backend on (x, y), scores it on (xt, yt), prints a markdown table and returns
/// the accuracies (biosphere, smartcore, linfa-ensemble).
fn compare(
    problem: &str,
    x: &Array2<f64>,
    y: &Array1<bool>,
    xt: &Array2<f64>,
    yt: &Array1<bool>,
    capped: usize,
) -> [f64; 3] {
    use std::time::Instant;
    let share = |v: &Array1<bool>| 100.0 * v.iter().filter(|&&b| b).count() as f64 / v.len() as f64;
    eprintln!("{problem}: train {:?} ({:.1} % slip), test {:?} ({:.1} % slip)", x.dim(), share(y), xt.dim(), share(yt));
    let mut rows = Vec::new();
    let mut accs = [0.0; 3];

    // biosphere behind SlipForest, the full 100 trees.
    let t0 = Instant::now();
    let forest = fit(ForestSpec::default(), x, y);
    let fit_s = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let pred: Array1<bool> = forest.predict(xt);
    let predict_s = t0.elapsed().as_secs_f64();
    let reps = 2000.min(xt.nrows());
    let t0 = Instant::now();
    let singles: Vec<bool> = (0..reps).map(|i| forest.predict_one(xt.row(i).as_slice().unwrap())).collect();
    let one_us = t0.elapsed().as_secs_f64() / reps as f64 * 1e6;
    assert_eq!(singles, pred.slice(s![..reps]).to_vec());
    let (acc, f1) = accuracy_f1(&pred, yt);
    accs[0] = acc;
    rows.push(format!("| biosphere 0.4 (SlipForest) | 100 | {fit_s:.1} | {fit_s:.1} | {predict_s:.2} | {one_us:.0} µs | {acc:.3} | {f1:.3} |"));
    eprintln!("{}", rows.last().unwrap());

    // smartcore, capped trees, 9 = floor(√96) features per split.
    let xs =
        smartcore::linalg::basic::matrix::DenseMatrix::new(x.nrows(), x.ncols(), x.iter().copied().collect(), false)
            .unwrap();
    let xts =
        smartcore::linalg::basic::matrix::DenseMatrix::new(xt.nrows(), xt.ncols(), xt.iter().copied().collect(), false)
            .unwrap();
    let ys: Vec<u32> = y.iter().map(|&v| u32::from(v)).collect();
    let params = smartcore::ensemble::random_forest_classifier::RandomForestClassifierParameters::default()
        .with_n_trees(capped as u16)
        .with_m(9)
        .with_seed(42);
    let t0 = Instant::now();
    let sc = smartcore::ensemble::random_forest_classifier::RandomForestClassifier::fit(&xs, &ys, params).unwrap();
    let fit_s = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let p: Vec<u32> = sc.predict(&xts).unwrap();
    let predict_s = t0.elapsed().as_secs_f64();
    let (acc, f1) = accuracy_f1(&Array1::from_iter(p.iter().map(|&v| v == 1)), yt);
    accs[1] = acc;
    let scale = 100.0 / capped as f64;
    rows.push(format!(
        "| smartcore 0.4 | {capped} | {fit_s:.1} | ≈ {:.0} | {predict_s:.2} | | {acc:.3} | {f1:.3} |",
        fit_s * scale
    ));
    eprintln!("{}", rows.last().unwrap());

    // linfa-ensemble, capped trees, 9/96 of the features drawn once per tree.
    let yl: Array1<usize> = y.mapv(usize::from);
    let t0 = Instant::now();
    let le = linfa_ensemble::RandomForestParams::new(linfa_trees::DecisionTree::params())
        .ensemble_size(capped)
        .bootstrap_proportion(1.0)
        .feature_proportion(9.0 / 96.0)
        .fit(&Dataset::new(x.clone(), yl))
        .unwrap();
    let fit_s = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let p: Array1<usize> = le.predict(xt);
    let predict_s = t0.elapsed().as_secs_f64();
    let (acc, f1) = accuracy_f1(&p.mapv(|v| v == 1), yt);
    accs[2] = acc;
    rows.push(format!(
        "| linfa-ensemble 0.8 | {capped} | {fit_s:.1} | ≈ {:.0} | {predict_s:.2} | | {acc:.3} | {f1:.3} |",
        fit_s * scale
    ));
    eprintln!("{}", rows.last().unwrap());

    let majority = 1.0 - share(yt) / 100.0;
    println!("\n{problem} (always-no-slip accuracy {majority:.3})\n");
    println!("| backend | trees fitted | fit s | fit s, 100 trees | predict s ({} rows) | predict 1 row | accuracy | F1 (slip) |", xt.nrows());
    println!("|---|---|---|---|---|---|---|---|");
    for r in &rows {
        println!("{r}");
    }
    accs
}

#[test]
#[ignore = "minutes: run with -- --ignored to regenerate results/forest_backends.md"]
fn compare_backends() {
    let Some(dir) = slip_data::data_dir() else { panic!("the comparison needs TACTILE_DATA") };
    let capped: usize = std::env::var("SLIP_COMPARE_TREES").ok().and_then(|v| v.parse().ok()).unwrap_or(20);

    let (x, y) = synthetic_problem(40_000, 1);
    let (xt, yt) = synthetic_problem(10_000, 2);
    let [ours, sc, le] = compare("synthetic, synthetic_problem(40000, 1) / (10000, 2)", &x, &y, &xt, &yt, capped);
    assert!(ours + 0.01 >= sc.max(le), "synthetic: biosphere {ours}, smartcore {sc}, linfa-ensemble {le}");

    let (train_frames, train_labels) = real_split(&dir, "train");
    let (test_frames, test_labels) = real_split(&dir, "test");
    let mut range = (vec![f64::INFINITY; 48], vec![f64::NEG_INFINITY; 48]);
    for f in &train_frames {
        for (i, &v) in f.iter().enumerate() {
            range.0[i % 48] = range.0[i % 48].min(v);
            range.1[i % 48] = range.1[i % 48].max(v);
        }
    }
    let x = scale_and_stack(&train_frames, &range);
    let xt = scale_and_stack(&test_frames, &range);
    let y = Array1::from_iter(train_labels.concat());
    let yt = Array1::from_iter(test_labels.concat());
    let [ours, sc, le] = compare(
        "real: train split → test split, raw xela_sensor1 min-max scaled on train, default labels",
        &x,
        &y,
        &xt,
        &yt,
        capped,
    );
    assert!(ours + 0.01 >= sc.max(le), "real: biosphere {ours}, smartcore {sc}, linfa-ensemble {le}");
}
