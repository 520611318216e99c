//! `compare`: the Wilcoxon signed-rank test against values computed independently, the
//! paired bootstrap's determinism, and the command on a real (synthetic-data) run.
//!
//! Golden values: the exact p-values are the permutation distribution of W+ enumerated over
//! all 2^n sign assignments (here in `brute_force`, and once in Python with `itertools`);
//! the normal-approximation values were computed in Python 3.11 with `math.erfc`:
//! z = (W+ − n(n+1)/4 ∓ 0.5) / sqrt(n(n+1)(2n+1)/24 − Σ(t³−t)/48), p = erfc(|z|/√2).

mod common;

use tactile_bench::models::Registry;
use tactile_bench::report::compare::{erfc, paired_bootstrap, wilcoxon_signed_rank};
use tactile_bench::runner::{run, RunOptions};

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * b.abs().max(1e-300)
}

/// Exact two-sided p of W+ by enumerating every sign assignment of the average ranks.
fn brute_force(d: &[f64]) -> (f64, f64) {
    let d: Vec<f64> = d.iter().copied().filter(|x| *x != 0.0).collect();
    let n = d.len();
    let rank = |i: usize| {
        let less = d.iter().filter(|x| x.abs() < d[i].abs()).count();
        let equal = d.iter().filter(|x| x.abs() == d[i].abs()).count();
        less as f64 + (equal as f64 + 1.0) / 2.0
    };
    let ranks: Vec<f64> = (0..n).map(rank).collect();
    let w: f64 = (0..n).filter(|&i| d[i] > 0.0).map(|i| ranks[i]).sum();
    let (mut lo, mut hi) = (0u64, 0u64);
    for mask in 0u64..(1 << n) {
        let s: f64 = (0..n).filter(|&i| mask >> i & 1 == 1).map(|i| ranks[i]).sum();
        lo += u64::from(s <= w + 1e-9);
        hi += u64::from(s >= w - 1e-9);
    }
    (w, (2.0 * lo.min(hi) as f64 / (1u64 << n) as f64).min(1.0))
}

#[test]
fn wilcoxon_exact_matches_the_critical_value_table() {
    // n = 10, W+ = 8 (ranks 1 and 7 positive): 25 of the 1024 sign assignments have W+ <= 8,
    // so p = 50/1024; the tables' two-sided 5 % critical value for n = 10 is T = 8.
    let w = wilcoxon_signed_rank(&[1.0, -2.0, -3.0, -4.0, -5.0, -6.0, 7.0, -8.0, -9.0, -10.0]);
    assert_eq!((w.n, w.w_plus, w.method), (10, 8.0, "exact"));
    assert_eq!(w.p, 0.048828125);
    // T = 9 is no longer significant: 33 assignments, p = 66/1024.
    let w = wilcoxon_signed_rank(&[2.0, -1.0, -3.0, -4.0, -5.0, -6.0, 7.0, -8.0, -9.0, -10.0]);
    assert_eq!((w.w_plus, w.p), (9.0, 66.0 / 1024.0));
}

#[test]
fn wilcoxon_exact_with_ties_and_a_zero() {
    // Wikipedia's worked example (after − before of 10 pairs): one zero dropped, |5| tied.
    let d = [15.0, -7.0, 5.0, 20.0, 0.0, -9.0, 17.0, -12.0, 5.0, -10.0];
    let w = wilcoxon_signed_rank(&d);
    assert_eq!((w.n, w.zeros, w.w_plus), (9, 1, 27.0));
    assert_eq!(w.p, 0.6328125, "Python enumeration: 0.6328125");
    assert_eq!(brute_force(&d), (27.0, 0.6328125));
}

#[test]
fn wilcoxon_exact_equals_enumeration_on_many_small_samples() {
    let mut state = 12345u64;
    let mut next = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 33) as i64 % 9 - 4
    };
    for n in 1..=14 {
        let d: Vec<f64> = (0..n).map(|_| next() as f64 * 0.25).collect();
        let w = wilcoxon_signed_rank(&d);
        let (w_plus, p) = if d.iter().all(|x| *x == 0.0) { (0.0, 1.0) } else { brute_force(&d) };
        assert_eq!(w.w_plus, w_plus, "{d:?}");
        assert!(close(w.p, p, 1e-12), "{d:?}: {} vs {p}", w.p);
    }
}

#[test]
fn wilcoxon_normal_approximation_golden_values() {
    // n = 30, ranks 1..10 negative: W+ = 410, z = 3.6405960658162564.
    let d: Vec<f64> = (1..=30).map(|i| if i <= 10 { -(i as f64) } else { i as f64 }).collect();
    let w = wilcoxon_signed_rank(&d);
    assert_eq!((w.method, w.n, w.w_plus), ("normal", 30, 410.0));
    assert!(close(w.z.unwrap(), 3.6405960658162564, 1e-12), "{:?}", w.z);
    assert!(close(w.p, 0.00027200759312066754, 1e-9), "{}", w.p);
    // 40 values with 6 zeros and heavy ties: the tie correction matters.
    let d: Vec<f64> = (1..=40).map(|i: i64| (((i % 7) - 2) * if i % 3 != 0 { 1 } else { -1 }) as f64).collect();
    let w = wilcoxon_signed_rank(&d);
    assert_eq!((w.n, w.zeros, w.w_plus), (34, 6, 331.0));
    assert!(close(w.z.unwrap(), 0.570057450316693, 1e-12), "{:?}", w.z);
    assert!(close(w.p, 0.5686387331322761, 1e-9), "{}", w.p);
}

#[test]
fn erfc_matches_python() {
    for (x, v) in [
        (0.1, 0.8875370839817152),
        (0.5, 0.4795001221869535),
        (1.0, 0.15729920705028513),
        (2.0, 0.004677734981047265),
        (2.4, 0.0006885138966450789),
        (2.6, 0.00023603441652934908),
        (3.0, 2.2090496998585438e-05),
        (5.0, 1.5374597944280351e-12),
    ] {
        assert!(close(erfc(x), v, 1e-12), "erfc({x}) = {} vs {v}", erfc(x));
    }
    assert!(close(erfc(-1.0), 2.0 - 0.15729920705028513, 1e-14));
}

#[test]
fn bootstrap_is_deterministic_and_sane() {
    let d: Vec<f64> = (0..50).map(|i| 0.1 + ((i * 37) % 11) as f64 * 0.01 - 0.05).collect();
    let a = paired_bootstrap(&d, 2000, 7);
    assert_eq!(a, paired_bootstrap(&d, 2000, 7), "same seed, same interval");
    assert_ne!(a.ci_low, paired_bootstrap(&d, 2000, 8).ci_low, "the seed matters");
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    assert!(a.ci_low < mean && mean < a.ci_high, "{a:?} vs {mean}");
    assert_eq!(a.p, 1.0 / 2001.0, "every difference positive and far from 0");
    let c = paired_bootstrap(&[0.5; 9], 100, 1);
    assert_eq!((c.ci_low, c.ci_high), (0.5, 0.5));
    // Symmetric noise around 0: no evidence.
    let n: Vec<f64> = (0..40).map(|i| if i % 2 == 0 { 1.0 } else { -1.0 } * (1 + i % 5) as f64).collect();
    let b = paired_bootstrap(&n, 2000, 3);
    assert!(b.ci_low < 0.0 && b.ci_high > 0.0 && b.p > 0.3, "{b:?}");
}

#[test]
fn compare_command_on_a_synthetic_run() {
    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: cmp\n{}preprocess: {{ stride: 4 }}\nmodels: [{{name: persistence}}, {{name: mlp}}]\ntraining: {{ epochs: 2 }}\nevaluation: {{ ssim: false }}\nseeds: [1, 2]\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    let bin = env!("CARGO_BIN_EXE_tactile-bench");
    let compare =
        |args: &[&str]| std::process::Command::new(bin).arg("compare").arg(&out.dir).args(args).output().unwrap();
    let o = compare(&["--a", "persistence", "--b", "mlp", "--format", "json", "--resamples", "500"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // 4 test trials × 2 seeds.
    assert_eq!(j["pairs"], 8, "{j}");
    assert_eq!(j["seeds"], serde_json::json!([1, 2]));
    let (ma, mb, md) = (j["mean_a"].as_f64().unwrap(), j["mean_b"].as_f64().unwrap(), j["mean_diff"].as_f64().unwrap());
    assert!((ma - mb - md).abs() < 1e-12);
    assert_eq!(j["wilcoxon"]["method"], "exact");
    assert_eq!(j["lower_is_better"], true);
    let again = compare(&["--a", "persistence", "--b", "mlp", "--format", "json", "--resamples", "500"]);
    assert_eq!(again.stdout, o.stdout, "deterministic");
    let text = compare(&["--a", "mlp", "--b", "persistence", "--split", "novel"]);
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("verdict") && text.contains("95 % CI"), "{text}");

    let missing = compare(&["--a", "actp", "--b", "mlp"]);
    assert!(!missing.status.success());
    let err = String::from_utf8_lossy(&missing.stderr);
    assert!(err.contains("model \"actp\" is not in these results; they hold: mlp, persistence"), "{err}");
    let psnr = compare(&["--a", "persistence", "--b", "mlp", "--metric", "psnr", "--format", "json"]);
    let j: serde_json::Value = serde_json::from_slice(&psnr.stdout).unwrap();
    assert_eq!(j["lower_is_better"], false);
}
