//! Result records: one JSON file per cell with its scores and provenance, written atomically.

use crate::common::write_atomic;
use crate::data::scaler::Scaler;
use crate::eval::TrialScore;
use crate::models::{ClosedFormFit, Conventions, ModelInfo};
use crate::slip::SlipResult;
use crate::spec::Spec;
use crate::train::TrainReport;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// Version of the record layout; bumped when fields change meaning.
pub const RECORD_SCHEMA: u32 = 1;

/// Predictions at a few horizon steps over one whole test trial, for the figures.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Trace {
    /// Trial folder name.
    pub trial: String,
    /// Ground-truth taxels of every frame (normalised), `frames × 48`.
    pub truth: Vec<f32>,
    /// One series per traced horizon step.
    pub steps: Vec<TraceStep>,
}

/// The predictions of one horizon step over a trial.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TraceStep {
    /// Horizon step, 1-based (t+k).
    pub step: usize,
    /// Frame predicted by the first window.
    pub first_frame: usize,
    /// Frames between the predicted frames (`evaluation.test_stride`; 1 is left out).
    #[serde(default = "crate::common::one", skip_serializing_if = "crate::common::is_one")]
    pub stride: usize,
    /// Predicted taxels of the frames `first_frame`, `first_frame + stride`, ..., `n × 48`.
    pub values: Vec<f32>,
}

/// The forest on ground-truth tactile frames, for one fold: the slip reference row.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct GroundTruthRecord {
    /// [`RECORD_SCHEMA`].
    pub schema: u32,
    /// Hash of its inputs (data, preprocessing, splits, slip settings, fold).
    pub key: String,
    /// Held-out object of the fold, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fold: Option<u32>,
    /// Context frames of the test times.
    pub context: usize,
    /// Slip results per horizon.
    pub slip: Vec<SlipResult>,
    /// Slip-labelled fraction of the fold's train frames.
    pub train_slip_fraction: f64,
}

impl GroundTruthRecord {
    /// Reads a record, naming the file in errors.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text =
            std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", path.display()))?;
        serde_json::from_str(&text).map_err(|e| crate::common::damaged(path, "ground-truth slip record", e))
    }
}

/// Which cell of a study a record is.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct CellId {
    /// Registered model name.
    pub model: String,
    /// Seed.
    pub seed: u64,
    /// Held-out object of a leave-one-object-out fold.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fold: Option<u32>,
}

impl CellId {
    /// File stem of the cell's record, e.g. `actp-seed42` or `actp-seed42-fold7`.
    pub fn stem(&self) -> String {
        match self.fold {
            Some(f) => format!("{}-seed{}-fold{f}", self.model, self.seed),
            None => format!("{}-seed{}", self.model, self.seed),
        }
    }
}

/// The machine a record was produced on.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Machine {
    /// CPU model name.
    pub cpu: String,
    /// Logical cores available.
    pub cores: usize,
    /// Threads the cell computed on: its thread pool's size (`training.threads` with 0
    /// resolved to the cores, or the cell's share under `run --jobs`).
    pub threads: usize,
    /// Operating system and architecture.
    pub os: String,
    /// Where the cell computed, when not on the CPU kernels: `cuda:0`, or
    /// `cpu (composed ops)` with the composed path forced on the CPU.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
}

impl Machine {
    /// Reads this machine's facts, and the size of the thread pool the caller runs on.
    pub fn current() -> Self {
        let cpu = std::fs::read_to_string("/proc/cpuinfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("model name"))
                    .and_then(|l| l.split(':').nth(1))
                    .map(|m| m.trim().to_string())
            })
            .unwrap_or_else(|| "unknown".into());
        Machine {
            cpu,
            cores: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
            threads: rayon::current_num_threads(),
            os: format!("{}-{}", std::env::consts::OS, std::env::consts::ARCH),
            device: None,
        }
    }
}

/// Where a record's numbers came from.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Provenance {
    /// Hash of the normalised spec.
    pub spec_hash: String,
    /// The scoring key: hash of every input of the record (the training key's inputs, and the
    /// evaluation and slip settings); a record is reused when it matches.
    pub cell_key: String,
    /// The training key: hash of what the cell's trained weights depend on (data,
    /// preprocessing, splits, model and its options, training settings, seed, fold, device).
    /// Absent in records written before the weight store.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training_key: Option<String>,
    /// The weights the record was scored with (a folder of the weight store, relative to the
    /// results folder when it lies beside it); absent for a model without trained weights
    /// and in records written before the weight store (`checkpoints/<cell>/`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<String>,
    /// Hash of the source data.
    pub data_hash: String,
    /// The data source, e.g. a folder or `synthetic(seed=7)`.
    pub data_source: String,
    /// `git rev-parse HEAD` of the working directory (`-dirty` when it had changes).
    pub git_commit: String,
    /// tactile-bench version.
    pub crate_version: String,
    /// Versions of the crates that compute the numbers.
    pub crates: BTreeMap<String, String>,
    /// The machine.
    pub machine: Machine,
    /// Seconds since the Unix epoch when the record was written.
    pub created_unix: u64,
    /// Frames dropped to align the trials' streams, when any were.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alignment: Option<AlignmentDrop>,
    /// Whose conventions the model followed (`models[].conventions`): absent for the
    /// harness's own, `authors` for those of the study's code.
    #[serde(default, skip_serializing_if = "Conventions::is_harness")]
    pub conventions: Conventions,
}

/// Frames the loader dropped to align the trials' streams (each cut to the shortest).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
pub struct AlignmentDrop {
    /// Trials whose streams had different lengths.
    pub trials: usize,
    /// Frames dropped over those trials (per trial, the longest stream minus the shortest).
    pub frames_dropped: usize,
    /// The bound they were within (`data.max_misalignment`).
    pub max_misalignment: usize,
}

impl AlignmentDrop {
    /// What the loading of `ds` dropped under the bound `max_misalignment`; `None` when nothing.
    pub fn of(ds: &crate::data::Dataset, max_misalignment: usize) -> Option<Self> {
        let (trials, frames_dropped) = ds.alignment_counts();
        (trials > 0).then_some(AlignmentDrop { trials, frames_dropped, max_misalignment })
    }
}

/// Wall-clock times of a cell.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
pub struct Timings {
    /// Training, seconds.
    pub train_s: f64,
    /// Evaluation, seconds.
    pub eval_s: f64,
}

/// Everything one cell produced.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ResultRecord {
    /// [`RECORD_SCHEMA`].
    pub schema: u32,
    /// The spec's name.
    pub spec_name: String,
    /// The cell.
    pub cell: CellId,
    /// The model, as built for the cell.
    pub model: ModelInfo,
    /// Context frames.
    pub context: usize,
    /// Predicted frames (the trained horizon).
    pub horizon: usize,
    /// Horizon steps scored when the model was rolled out past `horizon` at evaluation
    /// (`evaluation.horizon`); absent: scored at `horizon`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub evaluated_horizon: Option<usize>,
    /// Where the numbers came from.
    pub provenance: Provenance,
    /// Wall times.
    pub timings: Timings,
    /// The min-max scaler the cell's data was normalised with.
    pub scaler: Scaler,
    /// How the model got its weights; absent for a model without any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<Training>,
    /// Per-trial scores.
    pub trials: Vec<TrialScore>,
    /// Predictions over one test trial, for the figures.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trace: Option<Trace>,
    /// Slip prediction from this model's predicted frames, per slip horizon.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub slip: Vec<SlipResult>,
}

/// How a cell's model got its weights, as its record tells it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Training {
    /// Trained by gradient steps: the report of the run that trained the weights.
    Trained {
        /// Epochs, loss curves, stop reason, wall time and throughput of that run.
        #[serde(flatten)]
        report: TrainReport,
        /// The weights were taken from the weight store, trained by an earlier run.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        weights_reused: bool,
    },
    /// Loaded from a PyTorch checkpoint (`checkpoint:` in the spec), not trained.
    Imported {
        /// The checkpoint file.
        checkpoint: std::path::PathBuf,
        /// Its entries the model has no variable for that are known to be unused (the
        /// study's PMN `encoder`, batch norm's `num_batches_tracked`), ignored.
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        ignored: Vec<String>,
    },
    /// Fitted in closed form ([`crate::models::Model::fit_closed_form`]).
    ClosedForm(ClosedFormFit),
}

impl Training {
    /// The training run's report, for a model trained by gradient steps.
    pub fn report(&self) -> Option<&TrainReport> {
        match self {
            Training::Trained { report, .. } => Some(report),
            _ => None,
        }
    }
}

impl ResultRecord {
    /// Horizon steps the record's scores cover.
    pub fn scored_horizon(&self) -> usize {
        self.evaluated_horizon.unwrap_or(self.horizon)
    }

    /// Reads a record, naming the file in errors.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("{}: cannot read result record: {e}", path.display()))?;
        let rec: ResultRecord =
            serde_json::from_str(&text).map_err(|e| crate::common::damaged(path, "result record", e))?;
        if rec.schema != RECORD_SCHEMA {
            anyhow::bail!("{}: record schema {} (this build reads {RECORD_SCHEMA})", path.display(), rec.schema);
        }
        Ok(rec)
    }

    /// Writes the record atomically as pretty JSON.
    pub fn write(&self, path: &Path) -> anyhow::Result<()> {
        let json = serde_json::to_vec_pretty(self)?;
        write_atomic(path, &json).map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", path.display()))
    }
}

/// `git rev-parse HEAD` of the current folder, with `-dirty` when tracked files changed;
/// `unknown` outside a checkout.
pub fn git_commit() -> String {
    let run = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match run(&["rev-parse", "HEAD"]) {
        Some(head) => {
            let dirty = run(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{head}-dirty")
            } else {
                head
            }
        }
        None => "unknown".into(),
    }
}

/// Versions of the crates behind the numbers, read from Cargo.lock at build time.
pub fn crate_versions() -> BTreeMap<String, String> {
    let mut map = BTreeMap::new();
    map.insert("tactile-bench".to_string(), env!("CARGO_PKG_VERSION").to_string());
    for line in env!("TACTILE_LOCKED_VERSIONS").split(',').filter(|s| !s.is_empty()) {
        if let Some((name, version)) = line.split_once('=') {
            map.insert(name.to_string(), version.to_string());
        }
    }
    map
}

/// What a run produced: the spec, its cells' record files, and what was left out. The report
/// is rendered from this and the records alone.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    /// [`RECORD_SCHEMA`].
    pub schema: u32,
    /// The spec's name.
    pub spec_name: String,
    /// The spec's description.
    pub description: String,
    /// Hash of the normalised spec.
    pub spec_hash: String,
    /// The normalised spec itself (a manifest whose spec does not read as one is damaged).
    pub spec: Spec,
    /// Models in table order (registered ones).
    pub models: Vec<String>,
    /// Models of the spec not registered in the build that ran it, with the reason.
    pub not_registered: Vec<(String, String)>,
    /// Record files (relative to the results folder), in cell order.
    pub records: Vec<String>,
    /// Ground-truth slip records (relative to the results folder), one per fold.
    #[serde(default)]
    pub ground_truth: Vec<String>,
    /// Horizon steps of table 4.
    pub table_steps: Vec<usize>,
}

impl Manifest {
    /// File name of the manifest inside a results folder.
    pub const FILE: &'static str = "manifest.json";

    /// Reads `dir/manifest.json`, naming the file in errors.
    pub fn read(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(Self::FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            anyhow::anyhow!(
                "{}: cannot read the run manifest ({e}); is {} a results folder written by `run`?",
                path.display(),
                dir.display()
            )
        })?;
        serde_json::from_str(&text).map_err(|e| crate::common::damaged(&path, "run manifest", e))
    }
}

/// What a label-sensitivity run (`slip.sweep`) produced: one results folder per label
/// setting inside its own folder, each a study of its own; `report` renders the sweep's
/// tables from this and those folders alone.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SweepManifest {
    /// [`RECORD_SCHEMA`].
    pub schema: u32,
    /// The spec's name.
    pub spec_name: String,
    /// The spec's description.
    pub description: String,
    /// Hash of the normalised spec (with its sweep).
    pub spec_hash: String,
    /// The normalised spec itself.
    pub spec: Spec,
    /// The settings in sweep order.
    pub settings: Vec<SweepSetting>,
}

/// One label setting of a sweep and where its study lies.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SweepSetting {
    /// Its results folder, relative to the sweep's folder (the setting's label).
    pub dir: String,
    /// CUSUM drift k (metres per frame).
    pub drift_k: f64,
    /// CUSUM threshold h (metres).
    pub threshold_h: f64,
    /// Reset level (metres).
    pub reset_level: f64,
    /// Whether these are the settings of the spec outside its sweep (the defaults).
    pub is_default: bool,
}

impl SweepManifest {
    /// File name of the sweep manifest inside a sweep's folder.
    pub const FILE: &'static str = "sweep.json";

    /// Reads `dir/sweep.json`, naming the file in errors.
    pub fn read(dir: &Path) -> anyhow::Result<Self> {
        let path = dir.join(Self::FILE);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| anyhow::anyhow!("{}: cannot read the sweep manifest: {e}", path.display()))?;
        serde_json::from_str(&text).map_err(|e| crate::common::damaged(&path, "sweep manifest", e))
    }
}

#[cfg(test)]
mod tests {
    use super::Training;

    fn parse(json: &str) -> serde_json::Result<Training> {
        serde_json::from_str(json)
    }

    #[test]
    fn each_way_to_weights_reads_as_its_own_variant() {
        let trained = r#"{"epochs_run": 3, "best_epoch": 2, "train_loss": [0.3, 0.2, 0.1], "val_loss": [],
            "stop_reason": "max epochs", "resumed_from": null, "wall_s": 1.5, "windows_per_s": 40.0,
            "weights_reused": true}"#;
        let Training::Trained { report, weights_reused } = parse(trained).unwrap() else { panic!() };
        assert!(weights_reused && report.epochs_run == 3 && report.train_loss.len() == 3);
        let imported = parse(r#"{"checkpoint": "actp_h8.pt"}"#).unwrap();
        assert_eq!(imported, Training::Imported { checkpoint: "actp_h8.pt".into(), ignored: vec![] });
        let with_ignored = parse(r#"{"checkpoint": "pmn.pt", "ignored": ["encoder.0.bias"]}"#).unwrap();
        let Training::Imported { ignored, .. } = &with_ignored else { panic!("{with_ignored:?}") };
        assert_eq!(ignored, &["encoder.0.bias"]);
        let Training::ClosedForm(fit) = parse(r#"{"method": "ridge", "lambda": 1e-6}"#).unwrap() else { panic!() };
        assert_eq!((fit.method.as_str(), fit.details["lambda"].as_f64()), ("ridge", Some(1e-6)));
        // A report from before the throughput was recorded reads with none (0).
        let older = trained.replace(r#""windows_per_s": 40.0,"#, "");
        assert_eq!(parse(&older).unwrap().report().map(|r| r.windows_per_s), Some(0.0));
        // Written and read back, each is the same.
        for t in [parse(trained).unwrap(), imported, with_ignored, Training::ClosedForm(fit)] {
            assert_eq!(parse(&serde_json::to_string(&t).unwrap()).unwrap(), t);
        }
    }

    #[test]
    fn a_report_that_fits_no_way_is_an_error_not_a_default() {
        // A trained report whose epochs are text, and one with no fields at all.
        assert!(parse(
            r#"{"epochs_run": "three", "best_epoch": 2, "train_loss": [], "val_loss": [],
            "stop_reason": "max epochs", "wall_s": 1.5}"#
        )
        .is_err());
        assert!(parse("{}").is_err());
    }
}
