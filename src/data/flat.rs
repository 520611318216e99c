//! The public flat dataset (STUDY §1): one folder per trial under `train/` and `test/`,
//! each with the tactile, robot-state, marker and metadata CSV files.
//!
//! Parsing is strict: every problem is an error that names the file, the 1-based line and
//! what was expected. Only the columns the harness uses are parsed (all 48 tactile columns,
//! the 7 end-effector columns of `robot_state.csv`, the 7 marker-1 columns of `marker.csv`),
//! but every row must have the file's full column count.

use super::{RawTrial, TrialMeta, Truncation, TACTILE_DIM, TAXELS};
use anyhow::{anyhow, bail, Context, Result};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Where the dataset is published.
pub const DATASET_URL: &str = "https://github.com/imanlab/tactile_prediction_flat_dataset";
/// The data hash ([`hash_flat`], sensor 1) of the public dataset the study used: captions
/// and summaries compare with the study's numbers only on this data.
pub const STUDY_DATA_HASH: &str = "7c1b8733a11928cf02d3fe0ff5334fec9a1782004bf6cf8ac1c6422d12328075";
/// The dataset's split folders, in load order.
pub const FOLDERS: [&str; 2] = ["train", "test"];
/// Value of every marker field in a row where that marker was not seen.
pub const MARKER_SENTINEL: f64 = 10.0;

const ROBOT_COLUMNS: usize = 22;
const MARKER_COLUMNS: usize = 14;
const EE_NAMES: [&str; 7] = [
    "ee_state_position_x",
    "ee_state_position_y",
    "ee_state_position_z",
    "ee_state_orientation_x",
    "ee_state_orientation_y",
    "ee_state_orientation_z",
    "ee_state_orientation_w",
];
const MARKER1_NAMES: [&str; 7] = [
    "marker1_position_x",
    "marker1_position_y",
    "marker1_position_z",
    "marker1_quaternion_x",
    "marker1_quaternion_y",
    "marker1_quaternion_z",
    "marker1_quaternion_w",
];
/// Index of `marker1_position_z` in [`MARKER1_NAMES`].
const MARKER1_Z: usize = 2;

/// One file of a trial: its path relative to the dataset folder and on disk.
#[derive(Debug, Clone)]
struct TrialFile {
    rel: String,
    path: PathBuf,
}

/// The four files of one trial, in read (and hash) order.
#[derive(Debug, Clone)]
struct TrialFiles {
    folder: String,
    name: String,
    meta: TrialFile,
    tactile: TrialFile,
    robot: TrialFile,
    marker: TrialFile,
}

impl TrialFiles {
    fn in_order(&self) -> [&TrialFile; 4] {
        [&self.meta, &self.tactile, &self.robot, &self.marker]
    }
}

/// [`load_flat_aligned`] with the default bound, [`crate::spec::DEFAULT_MAX_MISALIGNMENT`].
pub fn load_flat(dir: &Path, sensor: u8) -> Result<(Vec<RawTrial>, String, Vec<String>)> {
    load_flat_aligned(dir, sensor, crate::spec::DEFAULT_MAX_MISALIGNMENT)
}

/// Loads every trial of the flat dataset in `dir`, reading `xela_sensor{sensor}.csv`.
///
/// Returns the trials (`train/` then `test/`, each sorted by folder name, streams aligned
/// to the shortest), the data hash (see [`hash_flat`]) and one note per truncated trial.
/// A trial whose streams differ by more than `max_misalignment` rows is an error
/// ([`check_alignment`]).
pub fn load_flat_aligned(
    dir: &Path,
    sensor: u8,
    max_misalignment: usize,
) -> Result<(Vec<RawTrial>, String, Vec<String>)> {
    let trials = list_trials(dir, sensor)?;
    let mut hasher = Sha256::new();
    let mut raw = Vec::with_capacity(trials.len());
    let mut notes = Vec::new();
    for files in &trials {
        let trial = read_trial(files, &mut hasher)?;
        if let Some(rows) = &trial.truncation {
            check_alignment(dir, sensor, (&trial.folder, &trial.name), rows, max_misalignment)?;
        }
        if let Some(note) = truncation_note(&trial) {
            notes.push(note);
        }
        raw.push(trial);
    }
    Ok((raw, hex(hasher.finalize().as_slice()), notes))
}

/// The data hash of the flat dataset in `dir` without parsing it: SHA-256 (hex) over, for
/// every file [`load_flat`] reads and in the same order, its path relative to `dir`
/// (`/`-separated), a NUL byte, its length as 8 little-endian bytes, then its bytes.
pub fn hash_flat(dir: &Path, sensor: u8) -> Result<String> {
    let mut hasher = Sha256::new();
    for files in list_trials(dir, sensor)? {
        for file in files.in_order() {
            read_hashed(file, &mut hasher)?;
        }
    }
    Ok(hex(hasher.finalize().as_slice()))
}

/// The log line for a trial whose streams had different lengths, if it had.
pub fn truncation_note(trial: &RawTrial) -> Option<String> {
    trial.truncation.map(|t| t.note(&trial.folder, &trial.name))
}

/// Checks that the streams of trial `folder/name` of the dataset in `dir` differ by at most
/// `max` rows (`data.max_misalignment`); otherwise the error names the trial, its three
/// files and their row counts. A larger mismatch is damage (a partial copy, a full disk),
/// not the dataset's off-by-one.
pub fn check_alignment(
    dir: &Path,
    sensor: u8,
    (folder, name): (&str, &str),
    rows: &Truncation,
    max: usize,
) -> Result<()> {
    if rows.dropped() <= max {
        return Ok(());
    }
    let trial = dir.join(folder).join(name);
    bail!(
        "{folder}/{name}: its streams differ by {} rows, more than data.max_misalignment = {max}: \
         {} has {} rows, {} {}, {} {} (a partial copy or a damaged file? fetch the trial again; \
         to align it by dropping {} frames, raise data.max_misalignment in the spec)",
        rows.dropped(),
        trial.join(format!("xela_sensor{sensor}.csv")).display(),
        rows.tactile_rows,
        trial.join("robot_state.csv").display(),
        rows.robot_rows,
        trial.join("marker.csv").display(),
        rows.marker_rows,
        rows.dropped()
    )
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn missing_dataset(dir: &Path) -> anyhow::Error {
    anyhow!(
        "dataset folder {} not found: run `tactile-bench data fetch`, or \
         `git clone {DATASET_URL} {}`, or set `data.path` / TACTILE_DATA",
        dir.display(),
        dir.display()
    )
}

/// Every trial folder of the dataset with its files, checked to exist.
fn list_trials(dir: &Path, sensor: u8) -> Result<Vec<TrialFiles>> {
    if !dir.is_dir() {
        return Err(missing_dataset(dir));
    }
    let mut out = Vec::new();
    for folder in FOLDERS {
        let split = dir.join(folder);
        if !split.is_dir() {
            bail!(
                "{}: missing `{folder}/` folder: this is not the flat dataset \
                 (expected `train/` and `test/`; get it with `git clone {DATASET_URL}`)",
                dir.display()
            );
        }
        for name in trial_names(&split)? {
            out.push(trial_files(dir, folder, &name, sensor)?);
        }
    }
    Ok(out)
}

/// The trial folder names in `split`, sorted.
fn trial_names(split: &Path) -> Result<Vec<String>> {
    let entries = std::fs::read_dir(split).with_context(|| format!("{}: cannot list", split.display()))?;
    let mut names = Vec::new();
    for entry in entries {
        let entry = entry.with_context(|| format!("{}: cannot list", split.display()))?;
        if !entry.path().is_dir() {
            continue;
        }
        let name = entry
            .file_name()
            .into_string()
            .map_err(|n| anyhow!("{}: trial folder name {n:?} is not valid UTF-8", split.display()))?;
        if !name.starts_with('.') {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

fn trial_files(dir: &Path, folder: &str, name: &str, sensor: u8) -> Result<TrialFiles> {
    let file = |file_name: &str| -> Result<TrialFile> {
        let rel = format!("{folder}/{name}/{file_name}");
        let path = dir.join(folder).join(name).join(file_name);
        if !path.is_file() {
            bail!("{}: missing file (every trial folder needs it)", path.display());
        }
        Ok(TrialFile { rel, path })
    };
    Ok(TrialFiles {
        folder: folder.to_string(),
        name: name.to_string(),
        meta: file("meta_data.csv")?,
        tactile: file(&format!("xela_sensor{sensor}.csv"))?,
        robot: file("robot_state.csv")?,
        marker: file("marker.csv")?,
    })
}

/// Reads one trial folder of the flat dataset (`<dataset>/<train|test>/<trial>`), streams
/// aligned as in [`load_flat`]; errors name the folder or file.
pub fn read_trial_folder(path: &Path, sensor: u8) -> Result<RawTrial> {
    if !path.is_dir() {
        bail!("{}: not a trial folder (expected <dataset>/train/<trial> or <dataset>/test/<trial>)", path.display());
    }
    let path = path.canonicalize().with_context(|| format!("{}: cannot resolve", path.display()))?;
    let name = path.file_name().and_then(|n| n.to_str());
    let folder_path = path.parent();
    let folder = folder_path.and_then(|p| p.file_name()).and_then(|n| n.to_str());
    let (Some(name), Some(folder), Some(dir)) = (name, folder, folder_path.and_then(|p| p.parent())) else {
        bail!("{}: not a trial folder (expected <dataset>/train/<trial> or <dataset>/test/<trial>)", path.display());
    };
    let files = trial_files(dir, folder, name, sensor)?;
    read_trial(&files, &mut Sha256::new())
}

/// Reads a file's bytes and feeds them to the data hash.
fn read_hashed(file: &TrialFile, hasher: &mut Sha256) -> Result<Vec<u8>> {
    let bytes = std::fs::read(&file.path).with_context(|| format!("{}: cannot read", file.path.display()))?;
    hasher.update(file.rel.as_bytes());
    hasher.update([0u8]);
    hasher.update((bytes.len() as u64).to_le_bytes());
    hasher.update(&bytes);
    Ok(bytes)
}

fn read_trial(files: &TrialFiles, hasher: &mut Sha256) -> Result<RawTrial> {
    let meta = parse_meta(&files.meta.path, &read_hashed(&files.meta, hasher)?)?;
    let mut tactile = parse_tactile(&files.tactile.path, &read_hashed(&files.tactile, hasher)?)?;
    let mut ee = parse_robot(&files.robot.path, &read_hashed(&files.robot, hasher)?)?;
    let mut marker_z = parse_marker(&files.marker.path, &read_hashed(&files.marker, hasher)?)?;
    let rows =
        Truncation { tactile_rows: tactile.len() / TACTILE_DIM, robot_rows: ee.len(), marker_rows: marker_z.len() };
    let n = rows.tactile_rows.min(rows.robot_rows).min(rows.marker_rows);
    let aligned = n == rows.tactile_rows && n == rows.robot_rows && n == rows.marker_rows;
    tactile.truncate(n * TACTILE_DIM);
    ee.truncate(n);
    marker_z.truncate(n);
    Ok(RawTrial {
        name: files.name.clone(),
        folder: files.folder.clone(),
        meta,
        tactile,
        ee,
        marker_z,
        truncation: if aligned { None } else { Some(rows) },
    })
}

/// A CSV file being parsed: its path (for messages), header and column lookup.
struct CsvFile<'a> {
    path: &'a Path,
    reader: csv::Reader<&'a [u8]>,
    header: Vec<String>,
}

impl<'a> CsvFile<'a> {
    /// Opens `bytes` as a CSV file with a header of exactly `columns` columns (any count
    /// when `None`).
    fn open(path: &'a Path, bytes: &'a [u8], columns: Option<usize>) -> Result<Self> {
        let mut reader = csv::ReaderBuilder::new().has_headers(false).flexible(true).from_reader(bytes);
        let mut record = csv::StringRecord::new();
        let got = reader.read_record(&mut record).map_err(|e| anyhow!("{}: {}", path.display(), csv_error(&e)))?;
        if !got {
            bail!("{}: empty file: expected a header line", path.display());
        }
        let header: Vec<String> = record.iter().map(|s| s.trim().to_string()).collect();
        let file = CsvFile { path, reader, header };
        if let Some(expected) = columns {
            file.check_columns(1, expected, file.header.len())?;
        }
        Ok(file)
    }

    fn check_columns(&self, line: u64, expected: usize, got: usize) -> Result<()> {
        if got != expected {
            bail!("{}: line {line}: expected {expected} columns, got {got}", self.path.display());
        }
        Ok(())
    }

    /// The index of each named column in the header.
    fn columns(&self, names: &[&str]) -> Result<Vec<usize>> {
        let index: HashMap<&str, usize> = self.header.iter().enumerate().map(|(i, h)| (h.as_str(), i)).collect();
        names
            .iter()
            .map(|name| {
                index
                    .get(name)
                    .copied()
                    .ok_or_else(|| anyhow!("{}: line 1: missing column `{name}` in the header", self.path.display()))
            })
            .collect()
    }

    /// Reads every data row, checks its column count, and parses the cells at `cols` as
    /// finite numbers, passing them to `row`. Returns the number of rows.
    fn for_each_row(&mut self, cols: &[usize], mut row: impl FnMut(&[f64])) -> Result<usize> {
        let expected = self.header.len();
        let mut record = csv::ByteRecord::new();
        let mut values = vec![0.0; cols.len()];
        let mut rows = 0;
        loop {
            let got = self
                .reader
                .read_byte_record(&mut record)
                .map_err(|e| anyhow!("{}: {}", self.path.display(), csv_error(&e)))?;
            if !got {
                break;
            }
            let line = record.position().map_or(0, |p| p.line());
            self.check_columns(line, expected, record.len())?;
            for (v, &c) in values.iter_mut().zip(cols) {
                *v = self.number(line, c, &record[c])?;
            }
            row(&values);
            rows += 1;
        }
        if rows == 0 {
            bail!("{}: no data rows (header only): expected at least one", self.path.display());
        }
        Ok(rows)
    }

    fn number(&self, line: u64, col: usize, cell: &[u8]) -> Result<f64> {
        let text = String::from_utf8_lossy(cell);
        let v: f64 = text.trim().parse().map_err(|_| {
            anyhow!(
                "{}: line {line}: column `{}`: expected a number, got `{text}`",
                self.path.display(),
                self.header[col]
            )
        })?;
        if !v.is_finite() {
            bail!(
                "{}: line {line}: column `{}`: expected a finite number, got `{text}`",
                self.path.display(),
                self.header[col]
            );
        }
        Ok(v)
    }
}

/// A csv-crate error without its own "CSV error" prefix, with the line where it has one.
fn csv_error(e: &csv::Error) -> String {
    match e.position() {
        Some(p) => format!("line {}: malformed CSV: {e}", p.line()),
        None => format!("malformed CSV: {e}"),
    }
}

/// Tactile rows, taxel-major as in the file: `txl1_x, txl1_y, txl1_z, txl2_x, ...`.
fn parse_tactile(path: &Path, bytes: &[u8]) -> Result<Vec<f32>> {
    let mut file = CsvFile::open(path, bytes, Some(TACTILE_DIM))?;
    let names: Vec<String> = (1..=TAXELS).flat_map(|k| ["x", "y", "z"].map(|a| format!("txl{k}_{a}"))).collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let cols = file.columns(&names)?;
    let mut out = Vec::new();
    file.for_each_row(&cols, |v| out.extend(v.iter().map(|&x| x as f32)))?;
    Ok(out)
}

/// End-effector position and quaternion (x, y, z, w) per row.
fn parse_robot(path: &Path, bytes: &[u8]) -> Result<Vec<[f64; 7]>> {
    let mut file = CsvFile::open(path, bytes, Some(ROBOT_COLUMNS))?;
    let cols = file.columns(&EE_NAMES)?;
    let mut out = Vec::new();
    file.for_each_row(&cols, |v| {
        let mut ee = [0.0; 7];
        ee.copy_from_slice(v);
        out.push(ee);
    })?;
    Ok(out)
}

/// Marker-1 position z per row; `None` where all 7 marker-1 fields are the sentinel.
fn parse_marker(path: &Path, bytes: &[u8]) -> Result<Vec<Option<f64>>> {
    let mut file = CsvFile::open(path, bytes, Some(MARKER_COLUMNS))?;
    let cols = file.columns(&MARKER1_NAMES)?;
    let mut out = Vec::new();
    file.for_each_row(&cols, |v| {
        let missing = v.iter().all(|&x| x == MARKER_SENTINEL);
        out.push(if missing { None } else { Some(v[MARKER1_Z]) });
    })?;
    Ok(out)
}

/// The metadata record. `notes` may be absent (most train trials) and then is empty.
fn parse_meta(path: &Path, bytes: &[u8]) -> Result<TrialMeta> {
    let mut reader = csv::ReaderBuilder::new().has_headers(true).flexible(true).from_reader(bytes);
    let header = reader.headers().map_err(|e| anyhow!("{}: {}", path.display(), csv_error(&e)))?.clone();
    if header.is_empty() {
        bail!("{}: empty file: expected a header line", path.display());
    }
    let mut records = reader.records();
    let record = match records.next() {
        Some(r) => r.map_err(|e| anyhow!("{}: {}", path.display(), csv_error(&e)))?,
        None => bail!("{}: no data record (header only): expected one", path.display()),
    };
    if let Some(extra) = records.next() {
        let line = extra.ok().and_then(|r| r.position().map(|p| p.line())).unwrap_or(0);
        bail!("{}: line {line}: expected one record after the header, found another", path.display());
    }
    let meta = MetaRecord { path, header: &header, record: &record };
    if record.len() != header.len() {
        bail!(
            "{}: line {}: expected {} fields (one per header column), got {}",
            path.display(),
            meta.line(),
            header.len(),
            record.len()
        );
    }
    Ok(TrialMeta {
        object_id: meta.parse("object_name", "a non-negative integer object id")?,
        object_class: meta.text("object_class")?.to_string(),
        seen: meta.flag("seen")?,
        dropped: meta.flag("dropped")?,
        notes: meta.optional_text("notes").to_string(),
        frequency_hz: meta.frequency()?,
    })
}

/// The header and record of a `meta_data.csv`, looked up by column name.
struct MetaRecord<'a> {
    path: &'a Path,
    header: &'a csv::StringRecord,
    record: &'a csv::StringRecord,
}

impl MetaRecord<'_> {
    fn line(&self) -> u64 {
        self.record.position().map_or(2, |p| p.line())
    }

    fn optional_text(&self, name: &str) -> &str {
        let col = self.header.iter().position(|h| h.trim() == name);
        col.and_then(|c| self.record.get(c)).unwrap_or("")
    }

    fn text(&self, name: &str) -> Result<&str> {
        let col = self
            .header
            .iter()
            .position(|h| h.trim() == name)
            .ok_or_else(|| anyhow!("{}: line 1: missing column `{name}` in the header", self.path.display()))?;
        Ok(self.record.get(col).unwrap_or(""))
    }

    fn invalid(&self, name: &str, expected: &str, got: &str) -> anyhow::Error {
        anyhow!("{}: line {}: field `{name}`: expected {expected}, got `{got}`", self.path.display(), self.line())
    }

    fn parse<T: std::str::FromStr>(&self, name: &str, expected: &str) -> Result<T> {
        let text = self.text(name)?;
        text.trim().parse().map_err(|_| self.invalid(name, expected, text))
    }

    fn flag(&self, name: &str) -> Result<bool> {
        match self.text(name)?.trim() {
            "0" => Ok(false),
            "1" => Ok(true),
            other => Err(self.invalid(name, "0 or 1", other)),
        }
    }

    fn frequency(&self) -> Result<f64> {
        let expected = "a positive number of Hz";
        let f: f64 = self.parse("frequency_hz", expected)?;
        if !(f.is_finite() && f > 0.0) {
            return Err(self.invalid("frequency_hz", expected, self.text("frequency_hz")?));
        }
        Ok(f)
    }
}
