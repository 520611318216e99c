//! The prediction figure (the study's qualitative figures): for each model, one test trial's
//! taxel signal, ground truth against the predictions at the traced horizon steps over time.

use super::plot::{LineChart, Series, PALETTE};
use crate::data::{TACTILE_DIM, TAXELS};
use crate::record::{Manifest, ResultRecord};
use crate::spec::{Axis, FigureSpec};
use std::path::Path;

/// Writes `figures/prediction-<model>.{png,svg}` for every model whose record (first seed)
/// holds a trace; returns the file stems written.
pub fn prediction_figures(
    dir: &Path,
    manifest: &Manifest,
    records: &[ResultRecord],
    figure: &FigureSpec,
) -> anyhow::Result<Vec<String>> {
    let channel = figure.axis.index() * TAXELS + figure.taxel - 1;
    let axis = match figure.axis {
        Axis::X => "x",
        Axis::Y => "y",
        Axis::Z => "z",
    };
    let mut written = Vec::new();
    for model in &manifest.models {
        let Some(rec) = records.iter().find(|r| &r.cell.model == model && r.trace.is_some()) else { continue };
        let trace = rec.trace.as_ref().expect("filtered on trace");
        let frames = trace.truth.len() / TACTILE_DIM;
        let mut series = vec![Series {
            name: "ground truth".into(),
            points: (0..frames).map(|f| (f as f64, trace.truth[f * TACTILE_DIM + channel] as f64)).collect(),
            color: PALETTE[0],
        }];
        for (i, step) in trace.steps.iter().enumerate() {
            let n = step.values.len() / TACTILE_DIM;
            series.push(Series {
                name: format!("t+{}", step.step),
                points: (0..n)
                    .map(|j| {
                        ((step.first_frame + j * step.stride) as f64, step.values[j * TACTILE_DIM + channel] as f64)
                    })
                    .collect(),
                color: PALETTE[1 + i % (PALETTE.len() - 1)],
            });
        }
        let title = format!("{}: taxel {} {axis}, test trial {}", rec.model.display_name, figure.taxel, trace.trial);
        let stem = format!("figures/prediction-{model}");
        let chart = LineChart { title, x_label: "frame".into(), y_label: "normalised value".into(), series };
        chart
            .write(&dir.join(&stem), (1000, 420))
            .map_err(|e| anyhow::anyhow!("{}: {e}", dir.join(&stem).display()))?;
        written.push(stem);
    }
    Ok(written)
}
