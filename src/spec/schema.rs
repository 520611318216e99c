//! The spec's fields: every key a study's YAML may hold, with its default.

use super::slip::SlipSpec;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// A whole experiment: data, preprocessing, splits, models, training, evaluation, output.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    /// Name of the study; results go to `<output.dir>/<name>/`.
    pub name: String,
    /// Free text shown in the report.
    #[serde(default)]
    pub description: String,
    /// Where the trials come from.
    #[serde(default)]
    pub data: DataSpec,
    /// STUDY §2 preprocessing options.
    #[serde(default)]
    pub preprocess: PreprocessSpec,
    /// Which trials train, which test.
    #[serde(default)]
    pub splits: SplitsSpec,
    /// The models to run, in table order.
    pub models: Vec<ModelSpec>,
    /// Training defaults for every model (each model may override them).
    #[serde(default)]
    pub training: TrainingSpec,
    /// Metrics and conventions.
    #[serde(default)]
    pub evaluation: EvaluationSpec,
    /// One cell per seed and model.
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// Where and how results are written.
    #[serde(default)]
    pub output: OutputSpec,
    /// Tolerances of the metric-regression check (`check`).
    #[serde(default)]
    pub check: CheckSpec,
    /// Slip labels, forests and the slip score (STUDY §3, §7).
    #[serde(default)]
    pub slip: SlipSpec,
    /// Where models train and predict: `cpu` (default) or `cuda:N` (GPU N; needs a build
    /// with the `cuda` feature).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
    /// Resources of the Slurm job array that `plan --slurm` writes (not part of the spec
    /// hash: they do not change any number).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slurm: Option<SlurmSpec>,
}

/// Resources of each Slurm array task (one cell) and of the merge job.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SlurmSpec {
    /// `--partition` (default: the cluster's default partition).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub partition: Option<String>,
    /// `--cpus-per-task` (default: 2).
    #[serde(default = "default_cpus")]
    pub cpus_per_task: usize,
    /// `--mem`, e.g. `8G` (default).
    #[serde(default = "default_mem")]
    pub mem: String,
    /// `--time` limit per task, e.g. `04:00:00` (default).
    #[serde(default = "default_time")]
    pub time: String,
    /// Further `#SBATCH` lines, written as given (e.g. `--gres=gpu:1`, `--account=lab`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub extra: Vec<String>,
}

fn default_cpus() -> usize {
    2
}
fn default_mem() -> String {
    "8G".into()
}
fn default_time() -> String {
    "04:00:00".into()
}

impl Default for SlurmSpec {
    fn default() -> Self {
        SlurmSpec {
            partition: None,
            cpus_per_task: default_cpus(),
            mem: default_mem(),
            time: default_time(),
            extra: Vec::new(),
        }
    }
}

/// How far a metric may move against a baseline before `check` calls it a regression.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Tolerance {
    /// Allowed change in the worse direction, in the metric's units.
    #[serde(default)]
    pub abs: f64,
    /// Allowed change in the worse direction, as a fraction of the baseline value.
    #[serde(default)]
    pub rel: f64,
}

/// Tolerances per metric family; a metric takes the family its name starts with
/// (`mae` covers `mae`, `mae_seen`, `mae_t10`, ...).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CheckSpec {
    /// MAE (lower is better).
    #[serde(default = "default_mae_tol")]
    pub mae: Tolerance,
    /// PSNR in dB (higher is better).
    #[serde(default = "default_psnr_tol")]
    pub psnr: Tolerance,
    /// SSIM (higher is better).
    #[serde(default = "default_ssim_tol")]
    pub ssim: Tolerance,
}

fn default_mae_tol() -> Tolerance {
    Tolerance { abs: 1e-5, rel: 0.01 }
}
fn default_psnr_tol() -> Tolerance {
    Tolerance { abs: 0.05, rel: 0.0 }
}
fn default_ssim_tol() -> Tolerance {
    Tolerance { abs: 0.002, rel: 0.0 }
}

impl Default for CheckSpec {
    fn default() -> Self {
        CheckSpec { mae: default_mae_tol(), psnr: default_psnr_tol(), ssim: default_ssim_tol() }
    }
}

fn default_seeds() -> Vec<u64> {
    vec![42]
}

/// Dataset source.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub struct DataSpec {
    /// `flat` (the public dataset) or `synthetic` (built in, generated from a seed).
    #[serde(default)]
    pub source: DataSource,
    /// Folder of the flat dataset; when absent, `$TACTILE_DATA`, else
    /// `data/tactile_prediction_flat_dataset`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub path: Option<PathBuf>,
    /// Which finger's sensor: 1 (the study) or 2.
    #[serde(default = "default_sensor")]
    pub sensor: u8,
    /// Settings of the synthetic dataset (used when `source: synthetic`).
    #[serde(default)]
    pub synthetic: SyntheticSpec,
    /// Folder for the preprocessed-data cache.
    #[serde(default = "default_cache_dir")]
    pub cache_dir: PathBuf,
    /// Most rows by which a trial's streams (tactile, robot state, marker) may differ; they
    /// are aligned by cutting every stream to the shortest. A larger mismatch is an error
    /// naming the trial (default 2: the dataset's own off-by-one fits). Left out of the
    /// normalised spec at its default, so that the spec hash of older runs stays as it was.
    #[serde(default = "default_max_misalignment", skip_serializing_if = "is_default_max_misalignment")]
    pub max_misalignment: usize,
}

/// The default of `data.max_misalignment`: the public dataset's streams differ by one row
/// in 19 trials.
pub const DEFAULT_MAX_MISALIGNMENT: usize = 2;

fn default_sensor() -> u8 {
    1
}
fn default_max_misalignment() -> usize {
    DEFAULT_MAX_MISALIGNMENT
}
fn is_default_max_misalignment(n: &usize) -> bool {
    *n == default_max_misalignment()
}
fn default_cache_dir() -> PathBuf {
    PathBuf::from(".tactile-cache")
}

impl Default for DataSpec {
    fn default() -> Self {
        DataSpec {
            source: DataSource::Flat,
            path: None,
            sensor: 1,
            synthetic: SyntheticSpec::default(),
            cache_dir: default_cache_dir(),
            max_misalignment: default_max_misalignment(),
        }
    }
}

/// Where trials come from.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum DataSource {
    /// The public flat dataset on disk.
    #[default]
    Flat,
    /// The built-in synthetic dataset.
    Synthetic,
}

/// Size and seed of the synthetic dataset.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SyntheticSpec {
    /// Trials in the train folder.
    #[serde(default = "default_syn_train")]
    pub train_trials: usize,
    /// Trials in the test folder.
    #[serde(default = "default_syn_test")]
    pub test_trials: usize,
    /// Frames per trial.
    #[serde(default = "default_syn_frames")]
    pub frames: usize,
    /// Generator seed.
    #[serde(default = "default_syn_seed")]
    pub seed: u64,
}

fn default_syn_train() -> usize {
    8
}
fn default_syn_test() -> usize {
    4
}
fn default_syn_frames() -> usize {
    200
}
fn default_syn_seed() -> u64 {
    7
}

impl Default for SyntheticSpec {
    fn default() -> Self {
        SyntheticSpec {
            train_trials: default_syn_train(),
            test_trials: default_syn_test(),
            frames: default_syn_frames(),
            seed: default_syn_seed(),
        }
    }
}

/// How the Euler angles of the pose are presented (STUDY §2.2).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Angles {
    /// Degrees in (-180, 180], jumps left in (the study).
    #[default]
    Wrapped,
    /// Degrees unwrapped along each trial.
    Unwrapped,
    /// sin and cos of each angle: 9 pose values instead of 6.
    Sincos,
}

/// Which trials the min-max scaler is fitted on (STUDY §2.4).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum ScalerFit {
    /// Train trials only (honest).
    #[default]
    Train,
    /// Train and test trials together (the study; leaks test ranges).
    All,
}

/// Where windows start (STUDY §2.5).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum WindowStarts {
    /// Every start 0 ..= N - (c+h): N - c - h + 1 windows per trial.
    #[default]
    All,
    /// The study's code: one window fewer per trial.
    Study,
}

/// STUDY §2 preprocessing.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PreprocessSpec {
    /// Remove the taxel-to-taxel rest bias (STUDY §2.1).
    #[serde(default = "yes")]
    pub offset: bool,
    /// Euler-angle presentation.
    #[serde(default)]
    pub angles: Angles,
    /// Moving average over the tactile channels, trimming the trial ends (STUDY §2.3).
    #[serde(default = "yes")]
    pub smoothing: bool,
    /// Taps of the moving average.
    #[serde(default = "default_smoothing_window")]
    pub smoothing_window: usize,
    /// Which trials the scaler is fitted on.
    #[serde(default)]
    pub scaler_fit: ScalerFit,
    /// Context frames c.
    #[serde(default = "default_ten")]
    pub context: usize,
    /// Predicted frames h.
    #[serde(default = "default_ten")]
    pub horizon: usize,
    /// Step between the starts of training windows (evaluation always scores every window).
    #[serde(default = "default_one")]
    pub stride: usize,
    /// Where windows start.
    #[serde(default)]
    pub window_starts: WindowStarts,
}

fn yes() -> bool {
    true
}
fn default_smoothing_window() -> usize {
    6
}
fn default_ten() -> usize {
    10
}
fn is_one(n: &usize) -> bool {
    *n == 1
}

fn default_one() -> usize {
    1
}

impl Default for PreprocessSpec {
    fn default() -> Self {
        PreprocessSpec {
            offset: true,
            angles: Angles::Wrapped,
            smoothing: true,
            smoothing_window: 6,
            scaler_fit: ScalerFit::Train,
            context: 10,
            horizon: 10,
            stride: 1,
            window_starts: WindowStarts::All,
        }
    }
}

/// A rule that selects trials. Every given field must match.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct TrialSelector {
    /// Dataset folder: `train` or `test`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub folder: Option<String>,
    /// The `seen` flag of the trial's metadata.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seen: Option<bool>,
    /// Object ids.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objects: Option<Vec<u32>>,
}

/// Which trials train and which test.
///
/// Either the three named splits, or `folds` (leave one object out: each listed object is
/// held out once, trained on every other trial).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SplitsSpec {
    /// Training trials.
    #[serde(default = "default_train_sel")]
    pub train: TrialSelector,
    /// Test trials of objects also in train.
    #[serde(default = "default_seen_sel")]
    pub test_seen: TrialSelector,
    /// Test trials of objects not in train.
    #[serde(default = "default_novel_sel")]
    pub test_novel: TrialSelector,
    /// Leave-one-object-out folds; replaces the three splits when given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub folds: Option<FoldsSpec>,
}

/// Leave-one-object-out folds.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FoldsSpec {
    /// The objects to hold out, one fold each.
    pub holdout: Vec<u32>,
}

fn default_train_sel() -> TrialSelector {
    TrialSelector { folder: Some("train".into()), ..Default::default() }
}
fn default_seen_sel() -> TrialSelector {
    TrialSelector { folder: Some("test".into()), seen: Some(true), objects: None }
}
fn default_novel_sel() -> TrialSelector {
    TrialSelector { folder: Some("test".into()), seen: Some(false), objects: None }
}

impl Default for SplitsSpec {
    fn default() -> Self {
        SplitsSpec {
            train: default_train_sel(),
            test_seen: default_seen_sel(),
            test_novel: default_novel_sel(),
            folds: None,
        }
    }
}

/// One model of the study, with its overrides.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// Registered model name (`tactile-bench list`).
    pub name: String,
    /// Context frames for this model (else `preprocess.context`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub context: Option<usize>,
    /// Predicted frames for this model (else `preprocess.horizon`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub horizon: Option<usize>,
    /// Training overrides for this model.
    #[serde(default)]
    pub training: TrainingOverrides,
    /// Trained weights to evaluate instead of training: a PyTorch file (a state dict, a whole
    /// module or a dict of modules, as the study's trainers save them), a numpy npz or a
    /// safetensors file ([`crate::models`]' `torch_import` reads them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<PathBuf>,
    /// Whose conventions the model follows: `harness` (the default) or `authors`, those of the
    /// study's code (its image orientation, its ACTVP class, SVG's test-time batch norm), so
    /// that the authors' trained weights give their predictions (docs/checkpoints.md).
    #[serde(default, skip_serializing_if = "Conventions::is_harness")]
    pub conventions: Conventions,
    /// Model-specific options, passed to its constructor.
    #[serde(default, skip_serializing_if = "serde_yaml_ng::Mapping::is_empty")]
    pub options: serde_yaml_ng::Mapping,
}

/// Whose conventions a model follows (`models[].conventions`): the harness's own (the
/// default) or the study's authors' code, so that their trained weights give their
/// predictions (docs/checkpoints.md). Models read it from their `ModelConfig`; records keep
/// it in their provenance.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Conventions {
    /// The harness's own.
    #[default]
    Harness,
    /// Those of the study's authors' code.
    Authors,
}

impl Conventions {
    /// Whether these are the harness's (the default, left out of a written spec or record).
    pub fn is_harness(&self) -> bool {
        *self == Conventions::Harness
    }
}

/// Validation split of the train windows (STUDY §5).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Validation {
    /// The last fraction of train windows in trial order (the study).
    #[default]
    Tail,
    /// A random fraction of train windows.
    Random,
    /// Whole trials of these objects.
    Objects(Vec<u32>),
}

/// Training settings shared by every model unless overridden.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrainingSpec {
    /// Fraction of train windows held out for validation.
    #[serde(default = "default_val_fraction")]
    pub validation_fraction: f64,
    /// How validation windows are chosen.
    #[serde(default)]
    pub validation: Validation,
    /// Epochs of rising validation loss before stopping.
    #[serde(default = "default_patience")]
    pub patience: usize,
    /// CPU threads for training and evaluation (0, the default: all cores). The thread count
    /// changes no number: every kernel splits its work the same way at any count.
    #[serde(default)]
    pub threads: usize,
    /// Wall-clock budget per model in seconds (0: none). Training stops after the epoch that
    /// crosses it, and the record says so.
    #[serde(default)]
    pub time_budget_s: f64,
    /// Maximum epochs for every model (else each model's study setting).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<usize>,
    /// Windows per batch for every model (else each model's study setting).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batch_size: Option<usize>,
    /// Seconds between mid-epoch checkpoints (0: at epoch ends only). It does not change any
    /// result, so it is left out of the normalised spec (and the cell keys) at its default.
    #[serde(default = "default_checkpoint_every_s", skip_serializing_if = "is_default_checkpoint_every")]
    pub checkpoint_every_s: f64,
}

fn default_checkpoint_every_s() -> f64 {
    300.0
}

fn is_default_checkpoint_every(s: &f64) -> bool {
    *s == default_checkpoint_every_s()
}

impl TrainingSpec {
    /// The spec-wide overrides, as applied below each model's own.
    pub fn overrides(&self) -> TrainingOverrides {
        TrainingOverrides { epochs: self.epochs, batch_size: self.batch_size, ..Default::default() }
    }
}

fn default_val_fraction() -> f64 {
    0.1
}
fn default_patience() -> usize {
    4
}

impl Default for TrainingSpec {
    fn default() -> Self {
        TrainingSpec {
            validation_fraction: 0.1,
            validation: Validation::Tail,
            patience: 4,
            threads: 0,
            time_budget_s: 0.0,
            epochs: None,
            batch_size: None,
            checkpoint_every_s: default_checkpoint_every_s(),
        }
    }
}

/// Per-model training settings; anything left out takes the model's own study default.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct TrainingOverrides {
    /// Maximum epochs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<usize>,
    /// Adam learning rate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learning_rate: Option<f64>,
    /// Windows per batch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batch_size: Option<usize>,
    /// Loss function.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<LossKind>,
    /// Step between training windows for this model (else `preprocess.stride`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stride: Option<usize>,
    /// Training wall-clock budget for this model, seconds (else `training.time_budget_s`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_budget_s: Option<f64>,
}

/// Training losses of STUDY §5.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum LossKind {
    /// Mean squared error.
    Mse,
    /// Mean absolute error.
    L1,
    /// (1/h)·Σ γ_t·L1 with γ = linspace(0, 1, h) (ACTVP).
    WeightedL1,
}

/// Metrics and their conventions (STUDY §6).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EvaluationSpec {
    /// Compute SSIM (the costliest metric).
    #[serde(default = "yes")]
    pub ssim: bool,
    /// Horizon steps shown in table 4 (1-based); up to `horizon` when that is set.
    #[serde(default = "default_steps")]
    pub table_steps: Vec<usize>,
    /// Roll models that can extend ([`crate::models::ModelInfo::extends_horizon`]) out this
    /// many steps at evaluation (>= every model's trained horizon); their evaluation windows
    /// then span c + horizon frames. Models that cannot extend are scored at their trained
    /// horizon. Absent: every model is scored at its trained horizon.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub horizon: Option<usize>,
    /// Windows per evaluation batch.
    #[serde(default = "default_eval_batch")]
    pub batch_size: usize,
    /// Threads scoring trials in parallel (0: all cores); each runs the model's kernels at
    /// `training.threads`.
    #[serde(default)]
    pub threads: usize,
    /// Step between the scored windows of train trials (table 2's train columns and the slip
    /// forests' samples).
    #[serde(default = "default_one")]
    pub train_stride: usize,
    /// Step between the scored windows of test trials, and so between slip test times (1, the
    /// study's protocol: every window). Every model of a run is scored on the same windows.
    #[serde(default = "default_one", skip_serializing_if = "is_one")]
    pub test_stride: usize,
    /// Samples per window for stochastic models (SVG): scores are the mean over the samples,
    /// and with more than one, table 3 adds each stochastic model's best of N.
    #[serde(default = "default_one", skip_serializing_if = "is_one")]
    pub samples: usize,
    /// Test trial whose predictions are kept for the figures (default: the first test trial
    /// of a novel object, else the first test trial).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trace_trial: Option<String>,
    /// Which taxel signal the prediction figure draws.
    #[serde(default)]
    pub figure: FigureSpec,
}

/// The taxel signal drawn in the prediction figure.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FigureSpec {
    /// Taxel number, 1..=16.
    #[serde(default = "default_taxel")]
    pub taxel: usize,
    /// Force axis: x, y (shear) or z (normal).
    #[serde(default)]
    pub axis: Axis,
}

fn default_taxel() -> usize {
    1
}

impl Default for FigureSpec {
    fn default() -> Self {
        FigureSpec { taxel: 1, axis: Axis::Z }
    }
}

/// A force axis of a taxel.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Axis {
    /// Shear x.
    X,
    /// Shear y.
    Y,
    /// Normal force.
    #[default]
    Z,
}

impl Axis {
    /// 0, 1, 2 for x, y, z: the block of the axis-major 48-vector.
    pub fn index(self) -> usize {
        self as usize
    }
}

fn default_steps() -> Vec<usize> {
    vec![1, 5, 10]
}
fn default_eval_batch() -> usize {
    32
}

impl Default for EvaluationSpec {
    fn default() -> Self {
        EvaluationSpec {
            ssim: true,
            table_steps: default_steps(),
            horizon: None,
            batch_size: 32,
            threads: 0,
            train_stride: 1,
            test_stride: 1,
            samples: 1,
            trace_trial: None,
            figure: FigureSpec::default(),
        }
    }
}

/// Table output formats.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Format {
    /// Box-drawn tables on stdout and in `tables.txt`.
    Terminal,
    /// `tables.md`.
    Markdown,
    /// One `table<N>.csv` per table.
    Csv,
    /// `tables.tex`.
    Latex,
    /// `tables.json`.
    Json,
}

/// Output folder and formats.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OutputSpec {
    /// Results root; a study writes to `<dir>/<name>/`.
    #[serde(default = "default_out_dir")]
    pub dir: PathBuf,
    /// Table formats written.
    #[serde(default = "default_formats")]
    pub formats: Vec<Format>,
    /// The weight store: trained weights named by their cells' training keys, shared by
    /// every spec and results folder that uses it (default `<dir>/weights`, [`Spec::weights_dir`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<PathBuf>,
}

/// Folder of the weight store under `output.dir` when `output.weights` is not set; no study
/// may be named so.
pub const WEIGHTS_DIR: &str = "weights";

fn default_out_dir() -> PathBuf {
    PathBuf::from("results")
}
fn default_formats() -> Vec<Format> {
    vec![Format::Terminal, Format::Markdown, Format::Csv, Format::Latex, Format::Json]
}

impl Default for OutputSpec {
    fn default() -> Self {
        OutputSpec { dir: default_out_dir(), formats: default_formats(), weights: None }
    }
}

impl ModelSpec {
    /// Context and horizon of this model: its own, else the spec's.
    pub fn window(&self, p: &PreprocessSpec) -> (usize, usize) {
        (self.context.unwrap_or(p.context), self.horizon.unwrap_or(p.horizon))
    }

    /// Whether the spec asks for the model's residual form (`options: { residual: true }`).
    pub fn residual(&self) -> bool {
        self.options.get("residual") == Some(&serde_yaml_ng::Value::Bool(true))
    }

    /// The model's name in its cells (record files, tables, `compare`, `replay --model`): the
    /// registered name, with `+residual` for the residual form, so that a spec can run a
    /// model both ways.
    pub fn cell_name(&self) -> String {
        if self.residual() {
            format!("{}+residual", self.name)
        } else {
            self.name.clone()
        }
    }
}

impl Spec {
    /// SHA-256 of the normalised spec (defaults filled in, canonical JSON, without `slurm`), hex.
    pub fn hash(&self) -> String {
        let mut value = serde_json::to_value(self).expect("spec serialises");
        if let Some(m) = value.as_object_mut() {
            m.remove("slurm");
        }
        let json = serde_json::to_vec(&canonical(value)).expect("json");
        crate::common::sha256_hex(&json)
    }

    /// The device of `device:` (validated by [`validate`](super::validate)): CPU, or the CUDA GPU it names.
    pub fn device(&self) -> anyhow::Result<candle_core::Device> {
        match parse_device(self.device.as_deref().unwrap_or("cpu")) {
            Ok(None) => Ok(candle_core::Device::Cpu),
            Ok(Some(n)) => candle_core::Device::new_cuda(n).map_err(|e| {
                let e = match e {
                    candle_core::Error::WithBacktrace { inner, .. } => *inner,
                    e => e,
                };
                anyhow::anyhow!("device: cuda:{n} cannot be opened ({e}): is there an NVIDIA GPU {n} with its driver here? `nvidia-smi` lists them")
            }),
            Err(e) => anyhow::bail!("device: {e}"),
        }
    }

    /// The folder this study's results go to.
    pub fn results_dir(&self) -> PathBuf {
        self.output.dir.join(&self.name)
    }

    /// The weight store: `output.weights`, else `<output.dir>/weights`, beside the results
    /// folders of every study written there, so that they share trained weights.
    pub fn weights_dir(&self) -> PathBuf {
        self.output.weights.clone().unwrap_or_else(|| self.output.dir.join(WEIGHTS_DIR))
    }
}

/// Sorts object keys so equal specs hash equally.
fn canonical(v: serde_json::Value) -> serde_json::Value {
    use serde_json::Value;
    match v {
        Value::Object(m) => {
            let sorted: std::collections::BTreeMap<_, _> = m.into_iter().map(|(k, v)| (k, canonical(v))).collect();
            Value::Object(sorted.into_iter().collect())
        }
        Value::Array(a) => Value::Array(a.into_iter().map(canonical).collect()),
        other => other,
    }
}

/// Parses `cpu` (`None`) or `cuda:N` (`Some(N)`).
pub fn parse_device(text: &str) -> Result<Option<usize>, String> {
    match text {
        "cpu" => Ok(None),
        other => other
            .strip_prefix("cuda:")
            .and_then(|n| n.parse().ok())
            .map(Some)
            .ok_or_else(|| format!("must be cpu or cuda:N (e.g. cuda:0), got {other:?}")),
    }
}
