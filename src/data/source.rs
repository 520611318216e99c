//! Where a run's trials come from: the flat dataset (through the cache) or the synthetic one.

use super::{cache, fetch, flat, preprocess::prepare, synthetic, Dataset, RawTrial, Trial};
use crate::spec::{DataSource, DataSpec, PreprocessSpec};
use anyhow::{bail, Result};
use std::ffi::OsString;
use std::path::{Path, PathBuf};

/// Environment variable naming the flat dataset folder when the spec gives none.
pub const DATA_ENV: &str = "TACTILE_DATA";
/// Folder of the flat dataset when neither the spec nor [`DATA_ENV`] names one.
pub const DEFAULT_DATA_PATH: &str = "data/tactile_prediction_flat_dataset";

/// The flat dataset folder: `spec.path` if given; else `$TACTILE_DATA` if set (an error if
/// that folder does not exist or lacks `train/`); else [`DEFAULT_DATA_PATH`].
pub fn resolve_data_path(spec: &DataSpec) -> Result<PathBuf> {
    resolve_with_env(spec, std::env::var_os(DATA_ENV))
}

/// The folder `data fetch` fills: the one [`resolve_data_path`] reads, which need not exist yet.
pub fn fetch_target(spec: &DataSpec) -> PathBuf {
    locate(spec, std::env::var_os(DATA_ENV)).0
}

/// `spec.path`, else the folder of `env` (`$TACTILE_DATA`), else [`DEFAULT_DATA_PATH`]; and
/// whether it is the environment's.
fn locate(spec: &DataSpec, env: Option<OsString>) -> (PathBuf, bool) {
    match (&spec.path, env) {
        (Some(p), _) => (p.clone(), false),
        (None, Some(env)) => (PathBuf::from(env), true),
        (None, None) => (PathBuf::from(DEFAULT_DATA_PATH), false),
    }
}

fn resolve_with_env(spec: &DataSpec, env: Option<OsString>) -> Result<PathBuf> {
    let (dir, from_env) = locate(spec, env);
    if !from_env {
        return Ok(dir);
    }
    if !dir.is_dir() {
        bail!(
            "{DATA_ENV} is set to {}, which is not a folder: point it at the flat dataset or unset it",
            dir.display()
        );
    }
    if !dir.join("train").is_dir() {
        bail!(
            "{DATA_ENV} is set to {}, which has no `train/` folder: point it at the flat dataset or unset it",
            dir.display()
        );
    }
    Ok(dir)
}

/// [`resolve_data_path`], fetching the public dataset first ([`fetch::fetch_missing_default`])
/// when the folder is the default one and missing. A folder the user named (`data.path`,
/// [`DATA_ENV`]) is never fetched into: a missing one is the loader's error.
pub fn ensure_data_path(spec: &DataSpec) -> Result<PathBuf> {
    let dir = resolve_data_path(spec)?;
    let chosen = spec.path.is_some() || std::env::var_os(DATA_ENV).is_some();
    if !chosen && !dir.exists() {
        fetch::fetch_missing_default(&dir)?;
    }
    Ok(dir)
}

/// Loads and preprocesses every trial of the configured source.
///
/// Flat: resolves the folder (fetching the default one when missing), then returns the cached trials when the cache in
/// `data.cache_dir` holds them for this data hash and these options; otherwise parses the
/// CSVs, prepares every trial and writes the cache. A corrupt cache file, or a cache that
/// cannot be written, is reported in the notes, never an error. Synthetic: generates the
/// trials from `data.synthetic` (no cache); the hash is that of the serialised settings.
pub fn load_dataset(data: &DataSpec, pre: &PreprocessSpec) -> Result<Dataset> {
    match data.source {
        DataSource::Flat => load_flat_cached(&ensure_data_path(data)?, data, pre),
        DataSource::Synthetic => Ok(load_synthetic(data, pre)),
    }
}

fn prepare_all(raw: &[RawTrial], pre: &PreprocessSpec) -> Vec<Trial> {
    raw.iter().map(|r| prepare(r, pre)).collect()
}

fn load_flat_cached(dir: &Path, data: &DataSpec, pre: &PreprocessSpec) -> Result<Dataset> {
    let source = dir.display().to_string();
    let hash = flat::hash_flat(dir, data.sensor)?;
    let key = cache::cache_key(&hash, data.sensor, pre);
    let mut extra = Vec::new();
    match cache::read_cache(&cache::cache_path(&data.cache_dir, &key), &key) {
        Ok(Some((trials, notes))) => {
            // The bound is the spec's, not the cache's: check it again on cached trials.
            for t in &trials {
                if let Some(rows) = &t.truncation {
                    flat::check_alignment(dir, data.sensor, (&t.folder, &t.name), rows, data.max_misalignment)?;
                }
            }
            return Ok(Dataset { trials, hash, source, notes });
        }
        Ok(None) => {}
        Err(e) => extra.push(format!("{e:#}: rebuilt")),
    }
    // The hash of what was parsed keys the new file (the same unless the files changed).
    // The per-trial alignment lines are not kept: the trials carry their stream lengths.
    let (raw, hash, _) = flat::load_flat_aligned(dir, data.sensor, data.max_misalignment)?;
    let trials = prepare_all(&raw, pre);
    let key = cache::cache_key(&hash, data.sensor, pre);
    if let Err(e) = cache::write_cache(&cache::cache_path(&data.cache_dir, &key), &key, &trials, &[]) {
        extra.push(format!("{e:#} (continuing without a cache)"));
    }
    Ok(Dataset { trials, hash, source, notes: extra })
}

fn load_synthetic(data: &DataSpec, pre: &PreprocessSpec) -> Dataset {
    let raw = synthetic::generate(&data.synthetic);
    let settings = serde_json::to_vec(&data.synthetic).expect("synthetic settings serialise");
    Dataset {
        trials: prepare_all(&raw, pre),
        hash: crate::common::sha256_hex(&settings),
        source: format!("synthetic(seed={})", data.synthetic.seed),
        notes: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_path_wins() {
        let spec = DataSpec { path: Some("/x/y".into()), ..Default::default() };
        let got = resolve_with_env(&spec, Some("/nowhere".into())).expect("path");
        assert_eq!(got, PathBuf::from("/x/y"));
    }

    #[test]
    fn default_without_env() {
        let got = resolve_with_env(&DataSpec::default(), None).expect("path");
        assert_eq!(got, PathBuf::from(DEFAULT_DATA_PATH));
    }

    #[test]
    fn env_must_point_at_a_dataset() {
        let e = resolve_with_env(&DataSpec::default(), Some("/no/such/dir".into())).unwrap_err();
        assert!(e.to_string().contains("TACTILE_DATA"), "{e}");
        let dir = tempfile::tempdir().expect("tempdir");
        let e = resolve_with_env(&DataSpec::default(), Some(dir.path().into())).unwrap_err();
        assert!(e.to_string().contains("TACTILE_DATA") && e.to_string().contains("train/"), "{e}");
        std::fs::create_dir(dir.path().join("train")).expect("mkdir");
        let got = resolve_with_env(&DataSpec::default(), Some(dir.path().into())).expect("ok");
        assert_eq!(got, dir.path());
    }
}
