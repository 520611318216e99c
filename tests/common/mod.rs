//! Shared test helpers: where the data comes from, and temporary study folders.
#![allow(dead_code)]

use std::path::PathBuf;

/// The real dataset when `TACTILE_DATA` is set (it must then exist: a wrong path fails the
/// test, never skips it), else `None`: tests then use the built-in synthetic dataset.
pub fn real_data() -> Option<PathBuf> {
    let dir = PathBuf::from(std::env::var_os("TACTILE_DATA")?);
    assert!(
        dir.join("train").is_dir() && dir.join("test").is_dir(),
        "TACTILE_DATA is set to {} but that is not the flat dataset (no train/ and test/)",
        dir.display()
    );
    Some(dir)
}

/// The `data:` block of a spec on the synthetic dataset, with its cache in `root`.
pub fn synthetic_data_yaml(root: &std::path::Path) -> String {
    format!(
        "data:\n  source: synthetic\n  cache_dir: {}\n  synthetic: {{ train_trials: 4, test_trials: 4, frames: 60, seed: 3 }}\n",
        root.join("cache").display()
    )
}

/// The `data:` block of a spec on the real dataset at `dir`, with its cache in `root`.
pub fn flat_data_yaml(dir: &std::path::Path, root: &std::path::Path) -> String {
    format!("data:\n  source: flat\n  path: {}\n  cache_dir: {}\n", dir.display(), root.join("cache").display())
}

/// Writes `yaml` as `spec.yaml` in `root` and returns its path.
pub fn write_spec(root: &std::path::Path, yaml: &str) -> PathBuf {
    let path = root.join("spec.yaml");
    std::fs::write(&path, yaml).unwrap();
    path
}
