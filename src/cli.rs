//! The command line: `run`, `plan`, `report`, `check`, `baseline`, `compare`, `replay`,
//! `throughput`, `list`, `data inspect`, `data labels`, `data fetch`.

use crate::models::{ModelConfig, Registry};
use crate::runner::{self, RunOptions};
use crate::spec::{Axis, DataSpec, Format, PreprocessSpec};
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// tactile-bench: reproducible benchmarks of action-conditioned tactile prediction.
#[derive(Debug, Parser)]
#[command(name = "tactile-bench", version, about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
    /// Never fetch the dataset: a missing default data folder is an error (also
    /// `TACTILE_OFFLINE=1`).
    #[arg(long, global = true)]
    pub offline: bool,
    /// Say more: one line per trial whose streams were aligned, and the like.
    #[arg(short, long, global = true)]
    pub verbose: bool,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run every cell of a spec, write result records and tables.
    Run {
        /// The experiment spec (YAML).
        spec: PathBuf,
        /// Recompute cells that already have a record.
        #[arg(long)]
        force: bool,
        /// List the cells and which are cached; compute nothing.
        #[arg(long)]
        dry_run: bool,
        /// Write results under this folder instead of the spec's `output.dir`.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Compute only this cell (0-based, as `plan` numbers them): records, no tables.
        #[arg(long, conflicts_with = "shard")]
        cell: Option<usize>,
        /// Compute only the cells whose index is k modulo n (`k/n`): records, no tables.
        #[arg(long)]
        shard: Option<String>,
        /// Train and predict on this device instead of the spec's `device:` (`cpu`, `cuda:N`).
        #[arg(long)]
        device: Option<String>,
        /// Compute up to N cells at once, each with its share of the cores.
        #[arg(long, default_value_t = 1)]
        jobs: usize,
    },
    /// List a spec's cells with their indices, or write a Slurm job array for them.
    Plan {
        /// The experiment spec (YAML).
        spec: PathBuf,
        /// Write an sbatch script: one array task per cell and a merge job.
        #[arg(long)]
        slurm: bool,
        /// Where the script goes (default: stdout).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Shared results root the tasks write to (default: the spec's `output.dir`).
        #[arg(long)]
        results: Option<PathBuf>,
    },
    /// Re-render the tables of a results folder from its saved records.
    Report {
        /// A results folder written by `run` (e.g. results/quick).
        dir: PathBuf,
        /// Formats to write (default: the spec's `output.formats`).
        #[arg(long, value_enum, value_delimiter = ',')]
        format: Vec<FormatArg>,
        /// Taxel (1..=16) drawn in the prediction figures (default: the spec's).
        #[arg(long, value_parser = clap::value_parser!(u8).range(1..=16))]
        taxel: Option<u8>,
        /// Force axis drawn in the prediction figures (default: the spec's).
        #[arg(long, value_enum)]
        axis: Option<AxisArg>,
    },
    /// Compare a run's metrics with a baseline; exits non-zero on a regression.
    Check {
        /// A results folder written by `run`.
        dir: PathBuf,
        /// The baseline file (e.g. results/ci/baseline.json).
        #[arg(long)]
        baseline: PathBuf,
        /// Multiply the spec's tolerances (`check:`) by this factor, for a run on arithmetic
        /// that rounds differently (a GPU: see results/gpu.md).
        #[arg(long, default_value_t = 1.0)]
        tolerance_scale: f64,
    },
    /// Make a run's metrics the new baseline, saying why.
    Baseline {
        /// A results folder written by `run`.
        dir: PathBuf,
        /// Where the baseline goes (default: `<dir>/baseline.json`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Why the baseline changes (recorded in the file).
        #[arg(long)]
        reason: String,
    },
    /// Does model A beat model B? Paired bootstrap and Wilcoxon signed-rank test over
    /// (seed, fold, test trial) pairs.
    Compare {
        /// A results folder written by `run`.
        dir: PathBuf,
        /// Model A (registered name).
        #[arg(long)]
        a: String,
        /// Model B (registered name).
        #[arg(long)]
        b: String,
        /// mae, mae_x, mae_y, mae_z, psnr, psnr_study, ssim or ssim_study.
        #[arg(long, default_value = "mae")]
        metric: String,
        /// Scores on the taxels (every model) or on the models' own images.
        #[arg(long, value_enum, default_value = "taxels")]
        space: SpaceArg,
        /// Which test trials are paired.
        #[arg(long, value_enum, default_value = "test")]
        split: SplitArg,
        /// One horizon step (1-based) instead of the mean over the trained horizon.
        #[arg(long)]
        step: Option<usize>,
        /// Bootstrap resamples.
        #[arg(long, default_value_t = 10_000)]
        resamples: usize,
        /// Bootstrap seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output: text or json.
        #[arg(long, value_enum, default_value = "text")]
        format: CompareFormat,
    },
    /// Write a trained cell's weights as a PyTorch state dict (`<cell>.pt`) and safetensors
    /// (`<cell>.safetensors`), with PyTorch's parameter names, in the study's authors'
    /// conventions (so that their code runs them) or as the cell holds them.
    Export {
        /// A results folder written by `run` (its weight store beside it).
        results: PathBuf,
        /// The cell's model (needed when the results hold several).
        #[arg(long)]
        model: Option<String>,
        /// The folder the two files go to.
        #[arg(long, default_value = ".")]
        out: PathBuf,
        /// `authors`: as the authors' classes take them (image kernels mirrored to their
        /// orientation); `harness`: as the cell holds them.
        #[arg(long, value_enum, default_value = "authors")]
        conventions: ConventionsArg,
    },
    /// Replay a recorded trial through the streaming predictor: control-step latency
    /// percentiles and the slip alarms against the labels.
    Replay {
        /// A results folder written by `run` (with its checkpoints and forests).
        results: PathBuf,
        /// A trial folder of the flat dataset (`<dataset>/test/<trial>`).
        #[arg(long)]
        trial: PathBuf,
        /// The cell's model (needed when the results hold several).
        #[arg(long)]
        model: Option<String>,
        /// Feed frames at the trial's recorded rate (default: as fast as possible).
        #[arg(long)]
        realtime: bool,
    },
    /// Time every model of a spec at its settings (training steps and evaluation batches on
    /// the real windows, nothing trained to the end); writes `<results>/throughput.json`,
    /// from which `run --dry-run` estimates cells not measured otherwise.
    Throughput {
        /// The experiment spec (YAML).
        spec: PathBuf,
        /// Timed training steps per model.
        #[arg(long, default_value_t = 200)]
        steps: usize,
        /// Untimed steps before them.
        #[arg(long, default_value_t = 3)]
        warmup: usize,
        /// Stop timing a model after this many seconds, even if fewer steps ran.
        #[arg(long, default_value_t = 60.0)]
        max_seconds: f64,
        /// Run on this device instead of the spec's `device:` (`cpu`, `cuda:N`).
        #[arg(long)]
        device: Option<String>,
        /// Results root instead of the spec's `output.dir`.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// List the registered models with their features and parameter counts.
    List,
    /// Inspect or fetch the dataset.
    Data {
        /// What to do with the data.
        #[command(subcommand)]
        command: DataCommand,
    },
}

/// `data` subcommands.
#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Trials, frames, windows, missing marker frames and truncated streams per split and object.
    Inspect {
        /// Take the dataset and preprocessing options from this spec.
        #[arg(long)]
        spec: Option<PathBuf>,
    },
    /// Slip labels (STUDY §3): slip fraction overall, per split, object and trial, and a plot
    /// per trial of marker z, the CUSUM statistic and the labels.
    Labels {
        /// Take the dataset, preprocessing and slip options from this spec.
        #[arg(long)]
        spec: Option<PathBuf>,
        /// Folder for the per-trial plots.
        #[arg(long, default_value = "results/labels")]
        out: PathBuf,
    },
    /// Clone the public dataset into the configured folder.
    Fetch {
        /// Take the dataset folder from this spec.
        #[arg(long)]
        spec: Option<PathBuf>,
    },
}

/// Force axes on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum AxisArg {
    /// Shear x.
    X,
    /// Shear y.
    Y,
    /// Normal force.
    Z,
}

/// Whose conventions `export` writes.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ConventionsArg {
    /// The study's authors' code's.
    Authors,
    /// The harness's: the weights as the cell holds them.
    Harness,
}

/// Score spaces of `compare`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SpaceArg {
    /// The 48 taxels.
    Taxels,
    /// The models' own images.
    Image,
}

/// Trial sets of `compare`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SplitArg {
    /// Every test trial.
    Test,
    /// Test trials of seen objects.
    Seen,
    /// Test trials of novel objects.
    Novel,
}

/// Output of `compare`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum CompareFormat {
    /// Lines of text.
    Text,
    /// One JSON object.
    Json,
}

/// Output formats on the command line.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum FormatArg {
    /// Box-drawn text.
    Terminal,
    /// Markdown.
    Markdown,
    /// CSV, one file per table.
    Csv,
    /// LaTeX.
    Latex,
    /// JSON.
    Json,
}

impl From<FormatArg> for Format {
    fn from(f: FormatArg) -> Self {
        match f {
            FormatArg::Terminal => Format::Terminal,
            FormatArg::Markdown => Format::Markdown,
            FormatArg::Csv => Format::Csv,
            FormatArg::Latex => Format::Latex,
            FormatArg::Json => Format::Json,
        }
    }
}

impl From<SpaceArg> for crate::report::Space {
    fn from(s: SpaceArg) -> Self {
        match s {
            SpaceArg::Taxels => crate::report::Space::Taxels,
            SpaceArg::Image => crate::report::Space::Image,
        }
    }
}

impl From<SplitArg> for crate::report::compare::Split {
    fn from(s: SplitArg) -> Self {
        match s {
            SplitArg::Test => crate::report::compare::Split::Test,
            SplitArg::Seen => crate::report::compare::Split::Seen,
            SplitArg::Novel => crate::report::compare::Split::Novel,
        }
    }
}

/// Runs the CLI with `registry`: the binary passes the built-in one; a library user passes
/// their own, extended with [`Registry::register`].
pub fn main_with(registry: Registry) -> ExitCode {
    crate::allocator::keep_freed_memory();
    crate::report::set_terminal_width(Some(crate::report::printed_width()));
    match execute(Cli::parse(), &registry) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Executes one parsed command.
pub fn execute(cli: Cli, registry: &Registry) -> anyhow::Result<()> {
    if cli.offline {
        crate::data::fetch::set_offline(true);
    }
    let verbose = cli.verbose;
    match cli.command {
        Command::Run { spec, force, dry_run, out, cell, shard, device, jobs } => {
            let select = match (cell, shard) {
                (Some(i), _) => runner::Selection::Cell(i),
                (None, Some(s)) => runner::Selection::parse_shard(&s)?,
                (None, None) => runner::Selection::All,
            };
            let out = runner::run(&spec, registry, &RunOptions { force, dry_run, out, select, device, jobs, verbose })?;
            print!("{}", out.tables);
            if !dry_run {
                eprintln!("results: {}", out.dir.display());
            }
        }
        Command::Throughput { spec, steps, warmup, max_seconds, device, out } => {
            let opts = runner::throughput::ThroughputOptions { steps, warmup, max_seconds, device, out };
            print!("{}", runner::throughput::measure(&spec, registry, &opts)?);
        }
        Command::Report { dir, format, taxel, axis } => report(&dir, format, taxel, axis)?,
        Command::Plan { spec, slurm, out, results } => plan(&spec, slurm, out, results, registry)?,
        Command::Check { dir, baseline, tolerance_scale } => check(&dir, &baseline, tolerance_scale)?,
        Command::Baseline { dir, out, reason } => {
            let path = out.unwrap_or_else(|| dir.join("baseline.json"));
            let b = crate::check::update_baseline(&dir, &path, &reason)?;
            println!("wrote {} ({} models) for spec {}: {reason}", path.display(), b.metrics.len(), b.spec_name);
        }
        Command::Compare { dir, a, b, metric, space, split, step, resamples, seed, format } => {
            let opts = crate::report::compare::CompareOptions {
                a,
                b,
                metric: crate::report::compare::parse_metric(&metric)?,
                space: space.into(),
                split: split.into(),
                step,
                resamples,
                seed,
            };
            compare(&dir, &opts, format)?;
        }
        Command::Export { results, model, out, conventions } => {
            let conventions = match conventions {
                ConventionsArg::Authors => crate::models::Conventions::Authors,
                ConventionsArg::Harness => crate::models::Conventions::Harness,
            };
            for file in crate::export::export(&results, model.as_deref(), registry, &out, conventions)? {
                println!("wrote {}", file.display());
            }
        }
        Command::Replay { results, trial, model, realtime } => {
            let opts = crate::stream::replay::ReplayOptions { model, realtime };
            print!("{}", crate::stream::replay::replay(&results, &trial, registry, &opts)?.report);
        }
        Command::List => print!("{}", list(registry)?),
        Command::Data { command } => match command {
            DataCommand::Inspect { spec } => data_inspect(spec, registry)?,
            DataCommand::Labels { spec, out } => data_labels(spec, &out, registry)?,
            DataCommand::Fetch { spec } => {
                let (data, _) = data_options(spec, registry)?;
                crate::data::fetch::fetch(&crate::data::source::fetch_target(&data))?;
            }
        },
    }
    Ok(())
}

/// `report DIR`: re-renders the tables (in `format`, else the spec's formats) and figures
/// (of `taxel` / `axis`, else the spec's choice).
fn report(dir: &Path, format: Vec<FormatArg>, taxel: Option<u8>, axis: Option<AxisArg>) -> anyhow::Result<()> {
    let formats: Vec<Format> = if format.is_empty() {
        crate::report::spec_formats(dir)?
    } else {
        format.into_iter().map(Format::from).collect()
    };
    let figure = (taxel.is_some() || axis.is_some()).then(|| {
        let default = crate::spec::FigureSpec::default();
        crate::spec::FigureSpec {
            taxel: taxel.map_or(default.taxel, usize::from),
            axis: match axis {
                Some(AxisArg::X) => Axis::X,
                Some(AxisArg::Y) => Axis::Y,
                Some(AxisArg::Z) | None => default.axis,
            },
        }
    });
    print!("{}", crate::report::report(dir, &formats, figure.as_ref())?);
    Ok(())
}

/// `plan SPEC`: lists the cells, or with `slurm` writes the sbatch script (to `out`, else
/// stdout) whose results go under `results` (else the spec's `output.dir`).
fn plan(
    path: &Path,
    slurm: bool,
    out: Option<PathBuf>,
    results: Option<PathBuf>,
    registry: &Registry,
) -> anyhow::Result<()> {
    let (spec, _) = runner::load_validated(path, registry)?;
    anyhow::ensure!(
        spec.slip.sweep.is_none(),
        "{}: slip.sweep: a label-sensitivity study runs as one `run` (its settings share the cells' training); `plan` is for studies without a sweep",
        path.display()
    );
    if !slurm {
        let cells = runner::cell_ids(&spec, registry);
        println!("{} cells for spec {} ({}):", cells.len(), spec.name, path.display());
        for (i, c) in cells.iter().enumerate() {
            println!("  {i:>4}  {}", c.stem());
        }
        return Ok(());
    }
    let cwd = std::env::current_dir()?;
    let absolute = |p: &Path| if p.is_absolute() { p.to_path_buf() } else { cwd.join(p) };
    let root = absolute(&results.unwrap_or_else(|| spec.output.dir.clone()));
    let exe = std::env::current_exe()?;
    let script = crate::slurm::sbatch_script(&absolute(path), &spec, registry, &root, &exe, &cwd)?;
    // Slurm opens the tasks' log files before they start: the folder must exist.
    std::fs::create_dir_all(root.join(&spec.name).join("slurm"))?;
    match out {
        Some(file) => {
            crate::common::write_atomic(&file, script.as_bytes())
                .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", file.display()))?;
            eprintln!("wrote {}: `sbatch {0}` (array only) or `bash {0}` (array and merge)", file.display());
        }
        None => print!("{script}"),
    }
    Ok(())
}

/// `check DIR --baseline FILE`: the regression gate; an error when a metric regressed.
fn check(dir: &Path, baseline: &Path, tolerance_scale: f64) -> anyhow::Result<()> {
    anyhow::ensure!(
        tolerance_scale >= 1.0,
        "--tolerance-scale must be >= 1 (the spec's tolerances or looser), got {tolerance_scale}"
    );
    let (report, passed) = crate::check::check(dir, baseline, tolerance_scale)?;
    print!("{report}");
    anyhow::ensure!(passed, "metrics regressed against {}", baseline.display());
    println!("check passed against {}", baseline.display());
    Ok(())
}

/// `compare DIR A B`: the paired comparison of two models, as text or JSON.
fn compare(dir: &Path, opts: &crate::report::compare::CompareOptions, format: CompareFormat) -> anyhow::Result<()> {
    let c = crate::report::compare::compare_dir(dir, opts)?;
    match format {
        CompareFormat::Text => print!("{}", crate::report::compare::render(&c)),
        CompareFormat::Json => println!("{}", serde_json::to_string_pretty(&c)?),
    }
    Ok(())
}

/// `data inspect [SPEC]`: trials, frames and windows of the dataset the spec (else the
/// defaults) loads.
fn data_inspect(spec: Option<PathBuf>, registry: &Registry) -> anyhow::Result<()> {
    let (data, pre) = data_options(spec, registry)?;
    let ds = crate::data::source::load_dataset(&data, &pre)?;
    let inspection = crate::data::inspect::inspect(&ds, true, pre.context, pre.horizon, pre.stride, pre.window_starts);
    println!("{} ({} trials)", ds.source, ds.trials.len());
    for line in ds.load_messages(true) {
        println!("note: {line}");
    }
    print!("{}", inspection.render());
    Ok(())
}

/// `data labels [SPEC] --out DIR`: the slip labels of every trial, summarised, with a plot
/// per trial in `out`.
fn data_labels(spec: Option<PathBuf>, out: &Path, registry: &Registry) -> anyhow::Result<()> {
    let (data, pre, slip) = match spec {
        Some(path) => {
            let (spec, _) = runner::load_validated(&path, registry)?;
            (spec.data, spec.preprocess, spec.slip)
        }
        None => (DataSpec::default(), PreprocessSpec::default(), crate::slip::SlipSpec::default()),
    };
    let ds = crate::data::source::load_dataset(&data, &pre)?;
    let labels: Vec<_> = ds.trials.iter().map(|t| crate::slip::slip_labels(&t.marker_z, &slip)).collect();
    for (t, l) in ds.trials.iter().zip(&labels) {
        let path = out.join(format!("{}-{}.png", t.folder, t.name));
        let title = format!("{}/{} (object {})", t.folder, t.name, t.meta.object_id);
        crate::slip::plots::plot_labels(&path, &title, &l.z_filled, &l.statistic, &l.labels)?;
    }
    let info: Vec<_> = ds
        .trials
        .iter()
        .zip(&labels)
        .map(|(t, l)| crate::slip::TrialLabelInfo {
            name: &t.name,
            split: &t.folder,
            object: t.meta.object_id,
            dropped: t.meta.dropped,
            labels: l,
        })
        .collect();
    print!("{}", crate::slip::summarize(&info).render());
    if ds.hash == crate::data::flat::STUDY_DATA_HASH {
        println!("study: {:.1} % of frames labelled slip", crate::slip::labels::STUDY_SLIP_PERCENT);
    }
    println!("plots per trial in {}", out.display());
    Ok(())
}

/// The data and preprocessing options of a spec, or the defaults.
fn data_options(spec: Option<PathBuf>, registry: &Registry) -> anyhow::Result<(DataSpec, PreprocessSpec)> {
    match spec {
        Some(path) => {
            let (spec, _) = runner::load_validated(&path, registry)?;
            Ok((spec.data, spec.preprocess))
        }
        None => Ok((DataSpec::default(), PreprocessSpec::default())),
    }
}

/// The registered models as a table, and the study models this build lacks.
pub fn list(registry: &Registry) -> anyhow::Result<String> {
    let mut table = comfy_table::Table::new();
    table.load_style(comfy_table::presets::UTF8_FULL).set_header(vec![
        "name", "model", "input", "AC", "OF", "St", "Image", "Linear", "E-D", "params", "loss", "epochs",
    ]);
    let mark = |b: bool| if b { "✓" } else { "×" };
    for name in registry.names() {
        let model = registry.build(name, &ModelConfig::study())?;
        let (i, f) = (model.info(), model.info().features);
        table.add_row(vec![
            name.to_string(),
            i.display_name.clone(),
            i.representation.label(),
            mark(f.action_conditioned).into(),
            mark(f.optical_flow).into(),
            mark(f.stochastic).into(),
            mark(f.image).into(),
            mark(f.linear).into(),
            mark(f.encoder_decoder).into(),
            i.parameters.to_string(),
            format!("{:?}", i.training.loss),
            i.training.epochs.to_string(),
        ]);
    }
    let mut out = format!("{table}\n");
    for (name, reason) in registry.planned() {
        out += &format!("not registered: {name} ({reason})\n");
    }
    Ok(out)
}
