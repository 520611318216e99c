//! Slip figures: a trial's marker z, CUSUM statistic and labels; the slip score per model;
//! one trial's labels against the forest's classifications. Files are written atomically by
//! [`crate::report::plot`].

use std::ops::Range;
use std::path::Path;

use anyhow::Result;
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::common::figure::{span, with_ext, write_png, write_svg};

const SLIP_SHADE: RGBColor = RGBColor(255, 200, 200);

/// Runs of `true` in `flags`, as frame ranges.
fn runs(flags: &[bool]) -> Vec<Range<usize>> {
    let mut out = Vec::new();
    let mut start = None;
    for (i, &f) in flags.iter().chain(std::iter::once(&false)).enumerate() {
        match (f, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                out.push(s..i);
                start = None;
            }
            _ => {}
        }
    }
    out
}

/// One panel: `values` over frames with the slip runs of `labels` shaded.
fn series_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    caption: &str,
    y_desc: &str,
    values: &[f64],
    labels: &[bool],
    color: &RGBColor,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let n = values.len().max(1);
    let y = span(values);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(64)
        .build_cartesian_2d(0f64..n as f64, y.clone())?;
    chart
        .configure_mesh()
        .x_desc("frame")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_desc(y_desc)
        .light_line_style(WHITE)
        .draw()?;
    chart.draw_series(
        runs(labels)
            .into_iter()
            .map(|r| Rectangle::new([(r.start as f64, y.start), (r.end as f64, y.end)], SLIP_SHADE.filled())),
    )?;
    chart
        .draw_series(LineSeries::new(values.iter().enumerate().map(|(i, &v)| (i as f64, v)), color.stroke_width(2)))?;
    Ok(())
}

/// A trial's filled marker z and CUSUM statistic (both shown in mm) over frames, slip-labelled
/// frames shaded, written as a PNG at `path`.
pub fn plot_labels(path: &Path, title: &str, z: &[f64], statistic: &[f64], labels: &[bool]) -> Result<()> {
    let z_mm: Vec<f64> = z.iter().map(|v| v * 1e3).collect();
    let s_mm: Vec<f64> = statistic.iter().map(|v| v * 1e3).collect();
    let slip = 100.0 * labels.iter().filter(|&&l| l).count() as f64 / labels.len().max(1) as f64;
    write_png(path, (1200, 700), |root| {
        let root = root.titled(&format!("{title}  (slip {slip:.1} % of frames, shaded)"), ("sans-serif", 22))?;
        let (top, bottom) = root.split_vertically(350);
        series_panel(&top, "marker-1 z, gaps filled", "z (mm)", &z_mm, labels, &BLUE)?;
        series_panel(&bottom, "CUSUM statistic", "statistic (mm)", &s_mm, labels, &RED)?;
        Ok(())
    })
}

fn scores_chart<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, rows: &[(String, f64, f64, f64)]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let hi = rows.iter().map(|r| r.3.max(r.1)).fold(0.0f64, f64::max).max(0.1) * 1.1;
    let n = rows.len().max(1);
    let mut chart = ChartBuilder::on(root)
        .caption("slip score per model (mean over test objects; bar: best and worst object)", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(70)
        .y_label_area_size(56)
        .build_cartesian_2d(-0.5f64..n as f64 - 0.5, 0f64..hi)?;
    let names: Vec<&str> = rows.iter().map(|r| r.0.as_str()).collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n)
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).map(|s| s.to_string()).unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc("score = f1 + 0.1·s1 + 0.2·s2")
        .draw()?;
    chart.draw_series(
        rows.iter()
            .enumerate()
            .map(|(i, r)| Rectangle::new([(i as f64 - 0.3, 0.0), (i as f64 + 0.3, r.1)], BLUE.mix(0.5).filled())),
    )?;
    chart.draw_series(
        rows.iter()
            .enumerate()
            .map(|(i, r)| ErrorBar::new_vertical(i as f64, r.2, r.1, r.3, BLACK.stroke_width(2), 12)),
    )?;
    chart.draw_series(
        rows.iter()
            .enumerate()
            .map(|(i, r)| Text::new(format!("{:.3}", r.1), (i as f64 + 0.05, r.1 + hi * 0.02), ("sans-serif", 14))),
    )?;
    Ok(())
}

/// The slip score per model as bars (mean) with the best and worst object as an error bar;
/// `rows` are (model, mean, min, max). Writes `path_stem.png` and `path_stem.svg`.
pub fn plot_slip_scores(path_stem: &Path, rows: &[(String, f64, f64, f64)]) -> Result<()> {
    let width = (160 * rows.len() as u32).clamp(640, 1600);
    write_png(&with_ext(path_stem, "png"), (width, 560), |root| scores_chart(root, rows))?;
    write_svg(&with_ext(path_stem, "svg"), (width, 560), |root| scores_chart(root, rows))
}

/// The three classification lanes of one trial, on frame numbers.
fn classification_chart<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    lanes: &[(String, Vec<bool>, RGBColor)],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let n = lanes.iter().map(|l| l.1.len()).max().unwrap_or(0).max(1);
    let k = lanes.len();
    let names: Vec<String> = lanes.iter().map(|l| l.0.clone()).collect();
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(250)
        .build_cartesian_2d(0f64..n as f64, -0.5f64..k as f64 - 0.5)?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .y_labels(k)
        .y_label_formatter(&|y| {
            let i = y.round();
            if (y - i).abs() < 1e-6 && i >= 0.0 {
                names.get(k.saturating_sub(1 + i as usize)).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .x_desc("frame")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .draw()?;
    for (j, (_, flags, color)) in lanes.iter().enumerate() {
        let y = (k - 1 - j) as f64;
        chart.draw_series(
            runs(flags)
                .into_iter()
                .map(|r| Rectangle::new([(r.start as f64, y - 0.35), (r.end as f64, y + 0.35)], color.filled())),
        )?;
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(0.0, y - 0.35), (n as f64, y - 0.35)],
            BLACK.mix(0.3),
        )))?;
    }
    Ok(())
}

/// One trial over frames: its slip labels, the ground-truth forest's classification and the
/// forest's classification of the frames predicted `horizon` steps ahead, each placed at the
/// frame it is about (`gt_alarm[f]`, `pred_alarm[f]` for frame f). Writes `path_stem.png`
/// and `path_stem.svg`.
pub fn plot_trial_classification(
    path_stem: &Path,
    title: &str,
    labels: &[bool],
    gt_alarm: &[bool],
    pred_alarm: &[bool],
    horizon: usize,
) -> Result<()> {
    let lanes = vec![
        ("slip label".to_string(), labels.to_vec(), RGBColor(200, 40, 40)),
        ("forest on ground truth".to_string(), gt_alarm.to_vec(), RGBColor(40, 110, 200)),
        (format!("forest on predicted t+{horizon}"), pred_alarm.to_vec(), RGBColor(240, 150, 30)),
    ];
    let size = (1200, 360);
    write_png(&with_ext(path_stem, "png"), size, |root| classification_chart(root, title, &lanes))?;
    write_svg(&with_ext(path_stem, "svg"), size, |root| classification_chart(root, title, &lanes))
}
