//! A fresh machine in one command: where the default data folder is missing, every command
//! that needs the data fetches it first. A local bare git repository stands in for the
//! public one (`TACTILE_DATA_URL`), so these tests need no network.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A bare git repository holding a small flat dataset; returns its URL.
fn public_repo(root: &Path) -> String {
    let work = root.join("dataset-work");
    common::write_fake_dataset(&work, 40);
    let git = |dir: &Path, args: &[&str]| {
        let ok = Command::new("git")
            .args(["-c", "user.name=t", "-c", "user.email=t@example.com"])
            .args(args)
            .current_dir(dir)
            .status()
            .expect("git runs");
        assert!(ok.success(), "git {args:?}");
    };
    git(&work, &["init", "-q"]);
    git(&work, &["add", "-A"]);
    git(&work, &["commit", "-qm", "the dataset"]);
    git(root, &["clone", "-q", "--bare", "dataset-work", "public.git"]);
    format!("file://{}", root.join("public.git").display())
}

/// A folder like a fresh clone of the harness: the configs, no data, no cache.
fn fresh_clone(root: &Path) -> PathBuf {
    let dir = root.join("clone");
    std::fs::create_dir_all(dir.join("configs")).unwrap();
    for spec in ["quick.yaml", "synthetic.yaml"] {
        std::fs::copy(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(spec), dir.join("configs").join(spec))
            .unwrap();
    }
    dir
}

/// The binary in `dir` with the data left to its default folder, fetched from `url`.
fn tactile_bench(dir: &Path, url: &str, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tactile-bench"))
        .args(args)
        .current_dir(dir)
        .env_remove("TACTILE_DATA")
        .env_remove("TACTILE_OFFLINE")
        .env("TACTILE_DATA_URL", url)
        .output()
        .expect("the binary runs")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn run_quick_on_a_fresh_clone_starts_by_fetching_the_data() {
    let root = tempfile::tempdir().unwrap();
    let url = public_repo(root.path());
    let dir = fresh_clone(root.path());
    let first = tactile_bench(&dir, &url, &["run", "configs/quick.yaml", "--dry-run"]);
    let err = stderr(&first);
    assert!(first.status.success(), "{err}");
    assert!(err.contains("data/tactile_prediction_flat_dataset not found: fetching the public dataset"), "{err}");
    assert!(err.contains(&url) && err.contains("--offline"), "{err}");
    assert!(err.contains("data: 3 trials from data/tactile_prediction_flat_dataset"), "{err}");
    let data = dir.join("data/tactile_prediction_flat_dataset");
    assert!(data.join("train").is_dir() && data.join("test").is_dir());
    let leftovers: Vec<_> = std::fs::read_dir(dir.join("data")).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(leftovers.len(), 1, "only the dataset folder, no partial clone: {leftovers:?}");
    // The second time the data is there: nothing is fetched.
    let second = tactile_bench(&dir, &url, &["run", "configs/quick.yaml", "--dry-run"]);
    assert!(second.status.success(), "{}", stderr(&second));
    assert!(!stderr(&second).contains("fetching"), "{}", stderr(&second));
}

#[test]
fn data_fetch_clones_the_dataset_into_the_default_folder() {
    let root = tempfile::tempdir().unwrap();
    let url = public_repo(root.path());
    let dir = fresh_clone(root.path());
    // The README's command, `cargo run --release -- data fetch`.
    let fetch = tactile_bench(&dir, &url, &["data", "fetch"]);
    assert!(fetch.status.success(), "{}", stderr(&fetch));
    let data = dir.join("data/tactile_prediction_flat_dataset");
    assert!(data.join("train").is_dir() && data.join("test").is_dir());
}

#[test]
fn the_synthetic_study_needs_no_data_and_fetches_nothing() {
    let root = tempfile::tempdir().unwrap();
    let dir = fresh_clone(root.path());
    let out = tactile_bench(&dir, "file:///no/such/repo.git", &["run", "configs/synthetic.yaml", "--dry-run"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(!stderr(&out).contains("fetching") && !dir.join("data").exists(), "{}", stderr(&out));
}

#[test]
fn offline_turns_the_fetch_off() {
    let root = tempfile::tempdir().unwrap();
    let url = public_repo(root.path());
    let dir = fresh_clone(root.path());
    let flag = tactile_bench(&dir, &url, &["data", "inspect", "--offline"]);
    assert!(!flag.status.success());
    assert!(stderr(&flag).contains("fetching is off (--offline / TACTILE_OFFLINE)"), "{}", stderr(&flag));
    let env = Command::new(env!("CARGO_BIN_EXE_tactile-bench"))
        .args(["run", "configs/quick.yaml"])
        .current_dir(&dir)
        .env_remove("TACTILE_DATA")
        .env("TACTILE_OFFLINE", "1")
        .env("TACTILE_DATA_URL", &url)
        .output()
        .unwrap();
    assert!(!env.status.success() && stderr(&env).contains("fetching is off"), "{}", stderr(&env));
    assert!(!dir.join("data").exists(), "nothing fetched");
}

#[test]
fn a_folder_the_user_named_is_never_fetched_into() {
    let root = tempfile::tempdir().unwrap();
    let url = public_repo(root.path());
    let dir = fresh_clone(root.path());
    let named = root.path().join("my-data");
    std::fs::write(
        dir.join("spec.yaml"),
        format!("name: mine\ndata:\n  source: flat\n  path: {}\nmodels:\n  - name: persistence\n", named.display()),
    )
    .unwrap();
    let out = tactile_bench(&dir, &url, &["run", "spec.yaml", "--dry-run"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains(&format!("dataset folder {} not found", named.display())), "{}", stderr(&out));
    let env = Command::new(env!("CARGO_BIN_EXE_tactile-bench"))
        .args(["data", "inspect"])
        .current_dir(&dir)
        .env("TACTILE_DATA", &named)
        .env("TACTILE_DATA_URL", &url)
        .output()
        .unwrap();
    assert!(!env.status.success() && stderr(&env).contains("TACTILE_DATA is set to"), "{}", stderr(&env));
    assert!(!named.exists() && !dir.join("data").exists(), "nothing cloned");
}
