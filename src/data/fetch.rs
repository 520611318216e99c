//! Getting the flat dataset: a `git clone` of the public repository.

use super::flat::DATASET_URL;
use anyhow::{bail, Context, Result};
use std::path::Path;
use std::process::Command;

/// Whether `dir` looks like the flat dataset (has `train/` and `test/`).
pub fn is_dataset(dir: &Path) -> bool {
    dir.join("train").is_dir() && dir.join("test").is_dir()
}

/// Makes sure `dir` holds the flat dataset: says so if it already does, otherwise runs
/// `git clone https://github.com/imanlab/tactile_prediction_flat_dataset <dir>`. On failure
/// the error gives the command to run by hand and how to point the harness at a copy.
pub fn fetch(dir: &Path) -> Result<()> {
    if is_dataset(dir) {
        println!("{} already holds the dataset: nothing to fetch", dir.display());
        return Ok(());
    }
    let manual = format!("git clone {DATASET_URL} {}", dir.display());
    let advice = format!(
        "run `{manual}` by hand, or put a copy anywhere and set `data.path` in the spec or \
         the TACTILE_DATA environment variable to its folder"
    );
    if dir.exists() && !is_empty_dir(dir) {
        bail!(
            "{} exists but is not the flat dataset (no train/ and test/): {advice}",
            dir.display()
        );
    }
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("{}: cannot create folder", parent.display()))?;
    }
    println!("fetching the dataset: {manual}");
    let status = Command::new("git").arg("clone").arg(DATASET_URL).arg(dir).status();
    match status {
        Ok(s) if s.success() && is_dataset(dir) => Ok(()),
        Ok(s) if s.success() => {
            bail!("`{manual}` succeeded but {} has no train/ and test/: {advice}", dir.display())
        }
        Ok(s) => bail!("the clone failed ({s}; no network?): {advice}"),
        Err(e) => bail!("could not run git ({e}; is git installed?): {advice}"),
    }
}

fn is_empty_dir(dir: &Path) -> bool {
    std::fs::read_dir(dir).map(|mut d| d.next().is_none()).unwrap_or(false)
}
