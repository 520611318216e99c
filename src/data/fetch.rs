//! Getting the flat dataset: a `git clone` of the public repository, by hand (`data fetch`)
//! or, when the default folder is missing, by every command that needs the data.
//!
//! The clone goes to a temporary folder beside the target and is renamed into place when
//! complete, so an interrupted fetch never leaves half a dataset where the harness looks.
//! `TACTILE_DATA_URL` clones from another repository (a mirror, or a local bare repository
//! in the tests); `--offline` or `TACTILE_OFFLINE=1` turns the automatic fetch off.

use super::flat::DATASET_URL;
use anyhow::{bail, Context, Result};
use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Environment variable naming the repository to clone instead of [`DATASET_URL`].
pub const DATA_URL_ENV: &str = "TACTILE_DATA_URL";
/// Environment variable that, set to anything but `0` or nothing, turns the automatic fetch off.
pub const OFFLINE_ENV: &str = "TACTILE_OFFLINE";

static OFFLINE: AtomicBool = AtomicBool::new(false);

/// Turns the automatic fetch off for this process (`--offline`).
pub fn set_offline(offline: bool) {
    OFFLINE.store(offline, Ordering::Relaxed);
}

/// Whether the automatic fetch is off: `--offline`, or [`OFFLINE_ENV`] set (not to `0`).
pub fn offline() -> bool {
    OFFLINE.load(Ordering::Relaxed) || std::env::var_os(OFFLINE_ENV).is_some_and(|v| !v.is_empty() && v != "0")
}

/// The repository the dataset is cloned from: [`DATA_URL_ENV`] if set, else [`DATASET_URL`].
pub fn dataset_url() -> String {
    std::env::var(DATA_URL_ENV).ok().filter(|u| !u.is_empty()).unwrap_or_else(|| DATASET_URL.to_string())
}

/// Whether `dir` looks like the flat dataset (has `train/` and `test/`).
pub fn is_dataset(dir: &Path) -> bool {
    dir.join("train").is_dir() && dir.join("test").is_dir()
}

/// Makes sure `dir` holds the flat dataset: says so if it already does, otherwise clones
/// [`dataset_url`] into it. On failure the error gives the command to run by hand and how
/// to point the harness at a copy.
pub fn fetch(dir: &Path) -> Result<()> {
    if is_dataset(dir) {
        println!("{} already holds the dataset: nothing to fetch", dir.display());
        return Ok(());
    }
    if dir.exists() && !is_empty_dir(dir) {
        bail!("{} exists but is not the flat dataset (no train/ and test/): {}", dir.display(), advice(dir));
    }
    println!("fetching the dataset: git clone {} {}", dataset_url(), dir.display());
    clone(dir)
}

/// The automatic fetch of the default dataset folder `dir`, which is missing: says so on
/// stderr, clones (git shows its progress on a terminal) and reports the time taken; an
/// error when fetching is off ([`offline`]).
pub fn fetch_missing_default(dir: &Path) -> Result<()> {
    if offline() {
        bail!(
            "dataset folder {} not found, and fetching is off (--offline / {OFFLINE_ENV}): run \
             `tactile-bench data fetch` where there is network access, or {}",
            dir.display(),
            advice(dir)
        );
    }
    eprintln!(
        "data: {} not found: fetching the public dataset (75 trials, about 66 MB) from {} \
         (--offline or {OFFLINE_ENV}=1 turns this off)",
        dir.display(),
        dataset_url()
    );
    let t0 = Instant::now();
    clone(dir)?;
    eprintln!("data: fetched into {} in {:.1} s", dir.display(), t0.elapsed().as_secs_f64());
    Ok(())
}

fn advice(dir: &Path) -> String {
    format!(
        "run `git clone {} {}` by hand, or put a copy anywhere and set `data.path` in the spec \
         or the TACTILE_DATA environment variable to its folder",
        dataset_url(),
        dir.display()
    )
}

/// Clones into a temporary folder beside `dir`, then renames it into place.
fn clone(dir: &Path) -> Result<()> {
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("{}: cannot create folder", parent.display()))?;
    let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("dataset");
    let partial = parent.join(format!(".{name}.fetching-{}", std::process::id()));
    let result = clone_to(&partial, dir);
    let result = result.and_then(|()| {
        if dir.exists() {
            // An empty folder the user made for it: replace it.
            std::fs::remove_dir(dir).with_context(|| format!("{}: cannot replace", dir.display()))?;
        }
        std::fs::rename(&partial, dir).with_context(|| format!("{}: cannot move the clone into place", dir.display()))
    });
    if result.is_err() && partial.exists() {
        let _ = std::fs::remove_dir_all(&partial);
    }
    result
}

fn clone_to(partial: &Path, dir: &Path) -> Result<()> {
    let url = dataset_url();
    let status = Command::new("git").arg("clone").arg(&url).arg(partial).status();
    match status {
        Ok(s) if s.success() && is_dataset(partial) => Ok(()),
        Ok(s) if s.success() => {
            bail!("`git clone {url}` succeeded but the clone has no train/ and test/: {}", advice(dir))
        }
        Ok(s) => bail!("`git clone {url}` failed ({s}; no network?): {}", advice(dir)),
        Err(e) => bail!("could not run git ({e}; is git installed?): {}", advice(dir)),
    }
}

fn is_empty_dir(dir: &Path) -> bool {
    std::fs::read_dir(dir).map(|mut d| d.next().is_none()).unwrap_or(false)
}
