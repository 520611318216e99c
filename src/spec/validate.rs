//! Value checks on a parsed spec; each error names the key path and what was expected.

use super::load::SpecError;
use super::schema::{DataSource, Spec, TrainingOverrides};

/// The spec names of the study's nine models (STUDY §4). A spec naming one that a build does
/// not register (a plugin build that registers only some) runs the others and says so.
pub const STUDY_MODELS: [&str; 9] = ["mlp", "mlp_ac", "actp", "actvp", "pmn", "pmn_ac", "pmn_ac_na", "svg", "cdna"];

/// Why `name` is missing from a build that registers `registered`, when it is a study model
/// ([`STUDY_MODELS`]) the build lacks.
pub fn not_registered_reason(name: &str, registered: &[&str]) -> Option<&'static str> {
    (STUDY_MODELS.contains(&name) && !registered.contains(&name))
        .then_some("a model of the study not registered in this build")
}

/// The `residual` option of a model's options (default `false`), and the options without it.
pub fn residual_option(name: &str, options: &serde_yaml_ng::Mapping) -> anyhow::Result<(bool, serde_yaml_ng::Mapping)> {
    let mut rest = options.clone();
    match rest.remove("residual") {
        None => Ok((false, rest)),
        Some(serde_yaml_ng::Value::Bool(b)) => Ok((b, rest)),
        Some(other) => anyhow::bail!("options of model {name}: residual: expected true or false, got {other:?}"),
    }
}

/// Checks every value of `spec` that can be checked without the data; `registered` are the
/// model names of this build ([`crate::models::Registry::names`]).
///
/// Returns the warnings (models of the study not registered in this build) or every error
/// found, each naming its key path. Checks that need the data (a split that selects no
/// trial, an object id that does not exist) happen when the data is loaded.
pub fn validate(spec: &Spec, registered: &[&str], file: &str) -> Result<Vec<String>, Vec<SpecError>> {
    let mut f = Findings { file, errors: Vec::new(), warnings: Vec::new() };
    check_name(spec, &mut f);
    check_data(spec, &mut f);
    check_training(spec, &mut f);
    check_models(spec, registered, &mut f);
    check_evaluation(spec, &mut f);
    check_device_and_output(spec, &mut f);
    if f.errors.is_empty() {
        Ok(f.warnings)
    } else {
        Err(f.errors)
    }
}

/// What [`validate`] found so far: errors, each naming the key path, and warnings.
struct Findings<'a> {
    file: &'a str,
    errors: Vec<SpecError>,
    warnings: Vec<String>,
}

impl Findings<'_> {
    /// An error at the key path `path`.
    fn err(&mut self, path: &str, message: String) {
        self.errors.push(SpecError { file: self.file.to_string(), path: path.to_string(), message });
    }
}

/// The study's name: a folder name, not the weight store's.
fn check_name(spec: &Spec, f: &mut Findings) {
    if spec.name.is_empty() || !spec.name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)) {
        f.err("name", format!("must be a non-empty name of letters, digits, '-', '_' or '.', got {:?}", spec.name));
    }
    if spec.name == super::schema::WEIGHTS_DIR && spec.output.weights.is_none() {
        f.err(
            "name",
            format!(
                "{:?} is the weight store's folder under output.dir; choose another name (or set output.weights)",
                spec.name
            ),
        );
    }
}

/// The data, its preprocessing and splits, and that there are models.
fn check_data(spec: &Spec, f: &mut Findings) {
    let p = &spec.preprocess;
    for (key, v) in [("context", p.context), ("horizon", p.horizon), ("stride", p.stride)] {
        if v < 1 {
            f.err(&format!("preprocess.{key}"), format!("must be >= 1, got {v}"));
        }
    }
    if p.smoothing && p.smoothing_window < 2 {
        f.err("preprocess.smoothing_window", format!("must be >= 2 when smoothing is on, got {}", p.smoothing_window));
    }
    if !(1..=2).contains(&spec.data.sensor) {
        f.err("data.sensor", format!("must be 1 or 2, got {}", spec.data.sensor));
    }
    if spec.data.source == DataSource::Synthetic {
        let s = &spec.data.synthetic;
        let eval_h = spec.evaluation.horizon.unwrap_or(0);
        let longest = spec
            .models
            .iter()
            .map(|m| {
                let (c, h) = m.window(p);
                c + h.max(eval_h)
            })
            .max()
            .unwrap_or(0);
        let need = longest + if p.smoothing { p.smoothing_window } else { 0 };
        if s.frames < need {
            f.err("data.synthetic.frames", format!("must be >= {need} (one window after smoothing), got {}", s.frames));
        }
        if s.train_trials < 1 {
            f.err("data.synthetic.train_trials", format!("must be >= 1, got {}", s.train_trials));
        }
        if s.test_trials < 1 {
            f.err("data.synthetic.test_trials", format!("must be >= 1, got {}", s.test_trials));
        }
    }
    if let Some(folds) = &spec.splits.folds {
        if folds.holdout.is_empty() {
            f.err("splits.folds.holdout", "must list at least one object id".into());
        }
    }
    if spec.models.is_empty() {
        f.err("models", "must list at least one model".into());
    }
}

/// The training settings (and the warning of a wall-clock budget).
fn check_training(spec: &Spec, f: &mut Findings) {
    let t = &spec.training;
    if !(0.0..1.0).contains(&t.validation_fraction) {
        f.err("training.validation_fraction", format!("must be in [0, 1), got {}", t.validation_fraction));
    }
    if t.time_budget_s < 0.0 {
        f.err("training.time_budget_s", format!("must be >= 0, got {}", t.time_budget_s));
    }
    check_overrides(&mut |path, message| f.err(path, message), "training", &t.overrides());
    let budgets = std::iter::once(t.time_budget_s).chain(spec.models.iter().filter_map(|m| m.training.time_budget_s));
    if budgets.into_iter().any(|b| b > 0.0) {
        f.warnings.push(
            "training.time_budget_s: training stops on wall-clock time, so how many epochs a budget-limited \
             model trains depends on the machine's speed and load; for numbers that repeat to the bit, \
             bound training by epochs (the records give each cell's epochs_run)"
                .to_string(),
        );
    }
}

/// Every model: registered (a study model this build lacks is a warning), its window, its
/// training overrides and options, each form once; and the seeds.
fn check_models(spec: &Spec, registered: &[&str], f: &mut Findings) {
    for (i, m) in spec.models.iter().enumerate() {
        let path = format!("models[{i}]");
        if !registered.contains(&m.name.as_str()) {
            match not_registered_reason(&m.name, registered) {
                Some(reason) => f.warnings.push(format!(
                    "{path}: model {:?} is not registered in this build ({reason}); its row is left out",
                    m.name
                )),
                None => f.err(
                    &format!("{path}.name"),
                    format!("model {:?} is not registered; registered models: {}", m.name, registered.join(", ")),
                ),
            }
        }
        for (key, v) in [("context", m.context), ("horizon", m.horizon)] {
            if let Some(v) = v.filter(|v| *v < 1) {
                f.err(&format!("{path}.{key}"), format!("must be >= 1, got {v}"));
            }
        }
        check_overrides(&mut |path, message| f.err(path, message), &format!("{path}.training"), &m.training);
        if let Err(e) = residual_option(&m.name, &m.options) {
            f.err(&format!("{path}.options.residual"), format!("{e:#}"));
        }
        if let Some(j) = spec.models[..i].iter().position(|o| o.cell_name() == m.cell_name()) {
            f.err(
                &path,
                format!(
                    "models[{j}] is already {:?}; a model may appear once in each form (plain, residual)",
                    m.cell_name()
                ),
            );
        }
        if !m.conventions.is_harness() {
            let at = format!("{path}.conventions");
            if !STUDY_MODELS.contains(&m.name.as_str()) {
                f.err(
                    &at,
                    format!(
                        "authors: model {:?} is not one of the study's, so it has no authors' conventions; \
                         the study's models are {}",
                        m.name,
                        STUDY_MODELS.join(", ")
                    ),
                );
            } else if m.residual() {
                f.err(&at, "authors: the authors' models are not residual; drop options.residual or this key".into());
            }
        }
        if let Some(ckpt) = &m.checkpoint {
            if !ckpt.exists() {
                f.err(&format!("{path}.checkpoint"), format!("file {} does not exist", ckpt.display()));
            }
        }
    }
    if spec.seeds.is_empty() {
        f.err("seeds", "must list at least one seed".into());
    }
}

/// The evaluation horizon and steps, strides, samples and figure; the slip settings and
/// horizons.
fn check_evaluation(spec: &Spec, f: &mut Findings) {
    let p = &spec.preprocess;
    let shortest = spec.models.iter().map(|m| m.window(p).1).min().unwrap_or(p.horizon);
    if let Some(n) = spec.evaluation.horizon {
        for (i, m) in spec.models.iter().enumerate() {
            let h = m.window(p).1;
            if n < h {
                f.err(
                    "evaluation.horizon",
                    format!(
                        "must be >= every model's trained horizon; models[{i}] ({}) has horizon {h}, got {n}",
                        m.name
                    ),
                );
            }
        }
    }
    let (max_step, what) = match spec.evaluation.horizon {
        Some(n) => (n, "evaluation.horizon"),
        None => (shortest, "the shortest model horizon"),
    };
    for (i, s) in spec.evaluation.table_steps.iter().enumerate() {
        if *s < 1 || *s > max_step {
            f.err(&format!("evaluation.table_steps[{i}]"), format!("must be in 1..={max_step} ({what}), got {s}"));
        }
    }
    if spec.evaluation.train_stride < 1 {
        f.err("evaluation.train_stride", "must be >= 1, got 0".into());
    }
    if spec.evaluation.test_stride < 1 {
        f.err("evaluation.test_stride", "must be >= 1, got 0".into());
    }
    if spec.evaluation.samples < 1 {
        f.err("evaluation.samples", "must be >= 1 (samples per window for stochastic models), got 0".into());
    }
    if spec.evaluation.batch_size < 1 {
        f.err("evaluation.batch_size", "must be >= 1, got 0".into());
    }
    let taxel = spec.evaluation.figure.taxel;
    if !(1..=16).contains(&taxel) {
        f.err("evaluation.figure.taxel", format!("must be in 1..=16, got {taxel}"));
    }
    for message in spec.slip.validate("slip") {
        let (path, message) = message.split_once(": ").unwrap_or(("slip", &message));
        f.err(path, message.to_string());
    }
    if spec.slip.enabled {
        for (i, &k) in spec.slip.horizons.iter().enumerate() {
            if k > shortest {
                f.err(
                    &format!("slip.horizons[{i}]"),
                    format!("must be <= {shortest} (the shortest model horizon), got {k}"),
                );
            }
        }
    }
}

/// The device, the Slurm settings and the output formats.
fn check_device_and_output(spec: &Spec, f: &mut Findings) {
    if let Some(device) = &spec.device {
        match super::schema::parse_device(device) {
            Err(message) => f.err("device", message),
            Ok(Some(n)) if !cfg!(feature = "cuda") => f.err(
                "device",
                format!("cuda:{n} needs a build with the `cuda` feature (cargo build --release --features cuda); this build runs on the CPU only"),
            ),
            Ok(_) => {}
        }
    }
    if let Some(slurm) = &spec.slurm {
        if slurm.cpus_per_task < 1 {
            f.err("slurm.cpus_per_task", "must be >= 1, got 0".into());
        }
        for (key, v) in [("mem", &slurm.mem), ("time", &slurm.time)] {
            if v.trim().is_empty() || v.contains(char::is_whitespace) {
                f.err(&format!("slurm.{key}"), format!("must be one word (e.g. 8G, 04:00:00), got {v:?}"));
            }
        }
        for (i, line) in slurm.extra.iter().enumerate() {
            if !line.starts_with("--") || line.contains('\n') {
                f.err(
                    &format!("slurm.extra[{i}]"),
                    format!("must be one sbatch option starting with --, got {line:?}"),
                );
            }
        }
    }
    if spec.output.formats.is_empty() {
        f.err("output.formats", "must list at least one format".into());
    }
}

/// Training overrides at `path` (`training` or a model's `training`).
fn check_overrides(err: &mut impl FnMut(&str, String), path: &str, o: &TrainingOverrides) {
    if let Some(e) = o.epochs {
        if e < 1 {
            err(&format!("{path}.epochs"), format!("must be >= 1, got {e}"));
        }
    }
    if let Some(s) = o.stride.filter(|s| *s < 1) {
        err(&format!("{path}.stride"), format!("must be >= 1, got {s}"));
    }
    if let Some(t) = o.time_budget_s.filter(|t| !(*t >= 0.0 && t.is_finite())) {
        err(&format!("{path}.time_budget_s"), format!("must be a number of seconds >= 0, got {t}"));
    }
    if let Some(b) = o.batch_size {
        if b < 1 {
            err(&format!("{path}.batch_size"), format!("must be >= 1, got {b}"));
        }
    }
    if let Some(lr) = o.learning_rate {
        if !(lr > 0.0 && lr.is_finite()) {
            err(&format!("{path}.learning_rate"), format!("must be a positive number, got {lr}"));
        }
    }
}
