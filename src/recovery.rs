//! Damaged files in a results folder: a record, checkpoint, forest or manifest that does not
//! parse (a full disk, a partial copy) is an error that names the file and the command that
//! recovers it.
//!
//! Readers raise [`DamagedFile`](crate::common::DamagedFile); whoever knows the cell adds the
//! command ([`cell_recovery`], [`run_recovery`]). `run` never deletes a good file to recover: a
//! damaged checkpoint is discarded (and its cell retrained from scratch) only under `--force`,
//! and a damaged record or ground-truth record is simply recomputed, as a missing one would be.

use crate::record::Manifest;
use std::path::{Path, PathBuf};

/// The spec in a command when its file is not known.
const PLACEHOLDER: &str = "SPEC.yaml";

/// What `SPEC.yaml` stands for in a command, when [`spec_of`] could not name the file.
fn spec_note(spec: &str, name: &str) -> String {
    if spec == PLACEHOLDER {
        format!(" ({PLACEHOLDER}: the spec named `{name}`)")
    } else {
        String::new()
    }
}

/// `tactile-bench run SPEC [--out ROOT] [--cell I] [--force]`.
pub fn run_command(spec: &str, out: Option<&Path>, cell: Option<usize>, force: bool) -> String {
    let mut cmd = format!("tactile-bench run {spec}");
    if let Some(out) = out {
        cmd += &format!(" --out {}", out.display());
    }
    if let Some(i) = cell {
        cmd += &format!(" --cell {i}");
    }
    if force {
        cmd += " --force";
    }
    cmd
}

/// The spec file and `--out` that rewrite the results folder `dir` of the spec `name`, as
/// well as the folder tells: `configs/<name>.yaml` when that file exists (else `SPEC.yaml`,
/// see [`spec_note`]), and `--out` the folder's parent unless that is the spec's `output.dir`
/// (`output_dir`; `results` when unknown).
pub fn spec_of(dir: &Path, name: &str, output_dir: Option<&Path>) -> (String, Option<PathBuf>) {
    let guess = PathBuf::from("configs").join(format!("{name}.yaml"));
    let spec = if guess.is_file() { guess.display().to_string() } else { PLACEHOLDER.to_string() };
    let root = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let default = output_dir.unwrap_or(Path::new("results"));
    (spec, (root != default).then(|| root.to_path_buf()))
}

/// The error `e` about cell `index` of the results folder `dir` (with `manifest`), with the
/// command that recomputes the cell: `run SPEC --cell I --force`, then `report DIR`.
pub fn cell_recovery(e: anyhow::Error, dir: &Path, manifest: &Manifest, index: usize) -> anyhow::Error {
    let (spec, out) = spec_of(dir, &manifest.spec_name, Some(&manifest.spec.output.dir));
    let stem =
        manifest.records.get(index).and_then(|r| Path::new(r).file_stem()).and_then(|s| s.to_str()).unwrap_or("?");
    anyhow::anyhow!(
        "{e:#}\nto recover, recompute cell {index} ({stem}): `{}`, then `tactile-bench report {}`{}",
        run_command(&spec, out.as_deref(), Some(index), true),
        dir.display(),
        spec_note(&spec, &manifest.spec_name)
    )
}

/// The error `e` about a file of the results folder `dir` that a plain `run` of the spec
/// rewrites (the manifest, a ground-truth slip record): finished cells are reused.
pub fn run_recovery(e: anyhow::Error, dir: &Path, name: &str, output_dir: Option<&Path>) -> anyhow::Error {
    let (spec, out) = spec_of(dir, name, output_dir);
    anyhow::anyhow!(
        "{e:#}\nto recover, run the study again: `{}` rewrites it (finished cells are reused, nothing is retrained){}",
        run_command(&spec, out.as_deref(), None, false),
        spec_note(&spec, name)
    )
}

/// The error `e` of cell `index` during `run SPEC` (`spec`, with `--out` as given), with the
/// command that recovers when a file was damaged: `--force` for that cell, which discards a
/// damaged checkpoint and retrains the cell from scratch. Other errors pass unchanged.
pub fn during_run(e: anyhow::Error, spec: &Path, out: Option<&Path>, index: usize) -> anyhow::Error {
    if !crate::common::is_damaged(&e) {
        return e;
    }
    anyhow::anyhow!(
        "{e:#}\nto recover, `{}` recomputes the cell (a damaged checkpoint is discarded and the cell retrained from scratch)",
        run_command(&spec.display().to_string(), out, Some(index), true)
    )
}

/// Reads the manifest of the results folder `dir`; a damaged one is an error with the
/// command that rewrites it (the spec is guessed from the folder's name).
pub fn read_manifest(dir: &Path) -> anyhow::Result<Manifest> {
    Manifest::read(dir).map_err(|e| {
        if !crate::common::is_damaged(&e) {
            return e;
        }
        let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("SPEC");
        run_recovery(e, dir, name, None)
    })
}
