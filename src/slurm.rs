//! `plan SPEC --slurm`: the spec as a Slurm job array, one array task per cell.
//!
//! Task `i` runs `tactile-bench run SPEC --cell i --out RESULTS` (cells numbered as
//! [`crate::runner::cell_ids`] lists them), writing its record, and for the first cell of each
//! fold the fold's ground-truth slip forest, into the shared results folder; every task also
//! writes the same manifest. The merge is `tactile-bench report RESULTS/<name>`, which renders
//! the tables from the records: the same bytes as one local `run` of the whole spec.
//!
//! The script works two ways: `sbatch plan.sh` submits the array alone (merge by hand
//! afterwards), `bash plan.sh` submits the array and a merge job that waits for every task to
//! succeed (`--dependency=afterok`, cancelled if a task fails).

use crate::models::Registry;
use crate::spec::{SlurmSpec, Spec};
use std::path::Path;

/// Quotes `s` for a POSIX shell (single quotes).
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

/// The sbatch script of `spec` (read from `spec_path`): results under `results_root`
/// (absolute), the binary `exe`, working directory `workdir` (relative spec paths such as
/// `data.path` and `data.cache_dir` resolve there).
pub fn sbatch_script(
    spec_path: &Path,
    spec: &Spec,
    registry: &Registry,
    results_root: &Path,
    exe: &Path,
    workdir: &Path,
) -> anyhow::Result<String> {
    let cells = crate::runner::cell_ids(spec, registry);
    anyhow::ensure!(!cells.is_empty(), "{}: the spec has no cell to run (no registered model)", spec_path.display());
    let slurm = spec.slurm.clone().unwrap_or_default();
    let dir = results_root.join(&spec.name);
    let logs = dir.join("slurm");
    let name = format!("tb-{}", spec.name);
    let shared = |lines: &mut Vec<String>, s: &SlurmSpec| {
        if let Some(p) = &s.partition {
            lines.push(format!("--partition={p}"));
        }
        lines.push(format!("--mem={}", s.mem));
        lines.push(format!("--time={}", s.time));
        lines.push(format!("--chdir={}", workdir.display()));
    };
    let mut array = vec![format!("--job-name={name}"), format!("--array=0-{}", cells.len() - 1)];
    array.push(format!("--cpus-per-task={}", slurm.cpus_per_task));
    shared(&mut array, &slurm);
    array.push(format!("--output={}/%A_%a.out", logs.display()));
    array.extend(slurm.extra.iter().cloned());
    let mut merge = vec![format!("--job-name={name}-merge"), "--cpus-per-task=1".to_string()];
    shared(&mut merge, &slurm);
    merge.push(format!("--output={}/merge_%j.out", logs.display()));
    merge.push("--kill-on-invalid-dep=yes".into());

    let mut out = String::from("#!/bin/bash\n");
    out += &format!(
        "# tactile-bench: spec {:?} ({}) as a Slurm job array, one task per cell.\n",
        spec.name,
        spec_path.display()
    );
    out += "# Written by `tactile-bench plan SPEC --slurm`.\n#\n";
    out += "#   sbatch THIS_FILE   submits the array; merge afterwards with the `report` line below\n";
    out += "#   bash THIS_FILE     submits the array and a merge job that runs once every task succeeded\n#\n";
    out += &format!("#   merge by hand:     {} report {}\n#\n", exe.display(), dir.display());
    out += &format!("# {} cells (array index: record):\n", cells.len());
    for (i, c) in cells.iter().enumerate() {
        out += &format!("#   {i}: records/{}.json\n", c.stem());
    }
    for line in &array {
        out += &format!("#SBATCH {line}\n");
    }
    out += "set -euo pipefail\n";
    out += &format!("BIN=\"${{TACTILE_BENCH:-{}}}\"\n", exe.display());
    out += &format!("SPEC={}\n", quote(&spec_path.display().to_string()));
    out += &format!("OUT={}\n", quote(&results_root.display().to_string()));
    out += &format!("DIR={}\n", quote(&dir.display().to_string()));
    out += "if [ -z \"${SLURM_ARRAY_TASK_ID:-}\" ]; then\n";
    out += "  # Not an array task: submit the array, then the merge that waits for it.\n";
    out += &format!("  mkdir -p {}\n", quote(&logs.display().to_string()));
    out += "  array=$(sbatch --parsable \"$0\")\n  array=${array%%;*}\n";
    out += &format!(
        "  merge=$(sbatch --parsable --dependency=afterok:\"$array\" {} --wrap \"$(printf '%q report %q' \"$BIN\" \"$DIR\")\")\n",
        merge.iter().map(|l| quote(l)).collect::<Vec<_>>().join(" ")
    );
    out += &format!("  echo \"submitted array $array ({} tasks) and merge job $merge; tables in $DIR\"\n", cells.len());
    out += "  exit 0\nfi\n";
    out += "exec \"$BIN\" run \"$SPEC\" --cell \"$SLURM_ARRAY_TASK_ID\" --out \"$OUT\"\n";
    Ok(out)
}
