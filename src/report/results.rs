//! What a results folder holds, read back for the report.

use crate::record::{GroundTruthRecord, Manifest, ResultRecord};
use crate::recovery;
use std::path::Path;

/// Everything a results folder holds.
pub struct Results {
    /// The run's manifest.
    pub manifest: Manifest,
    /// One record per cell.
    pub records: Vec<ResultRecord>,
    /// The ground-truth slip forests, one per fold.
    pub ground_truth: Vec<GroundTruthRecord>,
}

/// Reads a results folder's manifest and records. A damaged file is an error naming it and
/// the command that recovers it ([`crate::recovery`]).
pub fn load_results(dir: &Path) -> anyhow::Result<Results> {
    let manifest = recovery::read_manifest(dir)?;
    let records = manifest
        .records
        .iter()
        .enumerate()
        .map(|(i, r)| ResultRecord::read(&dir.join(r)).map_err(|e| recovery::cell_recovery(e, dir, &manifest, i)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let output_dir = Some(manifest.spec.output.dir.clone());
    let ground_truth = manifest
        .ground_truth
        .iter()
        .map(|r| {
            GroundTruthRecord::read(&dir.join(r))
                .map_err(|e| recovery::run_recovery(e, dir, &manifest.spec_name, output_dir.as_deref()))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(Results { manifest, records, ground_truth })
}
