//! `replay`: a recorded trial through the streaming predictor, frame by frame, as a controller
//! would see it: the latency of every control step and the slip alarms over time against the
//! labels. The recorded poses stand in for the plan (the next poses the robot executed).

use super::{StreamOptions, StreamPredictor};
use crate::data::preprocess::prepare;
use crate::data::TACTILE_DIM;
use crate::models::Registry;
use crate::slip::SlipCounts;
use std::fmt::Write as _;
use std::path::Path;
use std::time::{Duration, Instant};

/// How a trial is replayed.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Registered model name of the cell (needed when the results hold several).
    pub model: Option<String>,
    /// Feed frames at the trial's recorded rate instead of as fast as possible.
    pub realtime: bool,
}

/// One prediction's slip: the newest frame t, the alarm A(t) for t+h, the label of t+h (if the
/// trial has frame t+h).
pub type Alarm = (usize, bool, Option<bool>);

/// What a replay measured.
#[derive(Debug, Clone)]
pub struct Replay {
    /// Duration of every control step that produced a prediction.
    pub latencies: Vec<Duration>,
    /// Per prediction, its [`Alarm`].
    pub alarms: Vec<Alarm>,
    /// The report as printed.
    pub report: String,
}

/// The `q`-quantile (0..=1) of sorted durations, nearest rank.
pub fn quantile(sorted: &[Duration], q: f64) -> Duration {
    if sorted.is_empty() {
        return Duration::ZERO;
    }
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// Replays the trial folder `trial` (of the flat dataset) through cell `opts.model` of the
/// results folder `results`.
pub fn replay(results: &Path, trial: &Path, registry: &Registry, opts: &ReplayOptions) -> anyhow::Result<Replay> {
    let manifest = crate::recovery::read_manifest(results)?;
    let spec = manifest.spec;
    let raw = crate::data::flat::read_trial_folder(trial, spec.data.sensor)?;
    let t_load = Instant::now();
    let mut predictor = StreamPredictor::load(results, opts.model.as_deref(), registry, &StreamOptions::default())?;
    let load_s = t_load.elapsed().as_secs_f64();
    let labels = crate::slip::slip_labels(&prepare(&raw, &spec.preprocess).marker_z, &spec.slip).labels;
    let (h, delay) = (predictor.horizon(), predictor.delay());
    let n = raw.ee.len();
    let hz = raw.meta.frequency_hz;
    anyhow::ensure!(
        hz > 0.0 || !opts.realtime,
        "{}: meta_data.csv gives frequency {hz} Hz: cannot replay in real time",
        trial.display()
    );
    let mut latencies = Vec::with_capacity(n);
    let mut alarms = Vec::with_capacity(n);
    let mut late = 0usize;
    let start = Instant::now();
    for r in 0..n {
        let ahead = h.saturating_sub(delay);
        if r + ahead >= n {
            break;
        }
        if opts.realtime {
            let due = start + Duration::from_secs_f64(r as f64 / hz);
            match due.checked_duration_since(Instant::now()) {
                Some(wait) => std::thread::sleep(wait),
                None if r > 0 => late += 1,
                None => {}
            }
        }
        let planned = &raw.ee[r + 1..=r + ahead];
        let t0 = Instant::now();
        let step = predictor.push(&raw.tactile[r * TACTILE_DIM..(r + 1) * TACTILE_DIM], &raw.ee[r], planned)?;
        let elapsed = t0.elapsed();
        if let Some(p) = step {
            latencies.push(elapsed);
            let alarm = p.slip_alarm.last().copied().unwrap_or(false);
            alarms.push((p.frame, alarm, labels.get(p.frame + h).copied()));
        }
    }
    let mut report = String::new();
    let m = predictor.model().info();
    writeln!(
        report,
        "replay of {} ({} frames at {hz} Hz, object {}) through {} ({} path), c = {}, h = {h}",
        trial.display(),
        n,
        raw.meta.object_id,
        m.display_name,
        predictor.engine_name(),
        predictor.context()
    )?;
    writeln!(
        report,
        "loaded in {load_s:.2} s; {} mode{}",
        if opts.realtime { "real-time" } else { "as-fast-as-possible" },
        if opts.realtime { format!(", {late} frames fed late") } else { String::new() }
    )?;
    if delay > 0 {
        writeln!(
            report,
            "smoothing is centred: each prediction starts from the frame {delay} raw frames before the newest"
        )?;
    }
    let mut sorted = latencies.clone();
    sorted.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    writeln!(
        report,
        "control step latency over {} predictions: p50 {:.3} ms, p90 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        sorted.len(),
        ms(quantile(&sorted, 0.5)),
        ms(quantile(&sorted, 0.9)),
        ms(quantile(&sorted, 0.99)),
        ms(quantile(&sorted, 1.0))
    )?;
    if predictor.has_slip() {
        report += &slip_summary(&alarms, h);
    } else {
        writeln!(report, "no slip forests in this cell (slip prediction was off)")?;
    }
    Ok(Replay { latencies, alarms, report })
}

/// The alarms A(t) against the labels of t+h: counts, f1 as table 5 scores it
/// ([`SlipCounts::f1`]), and a compact timeline.
fn slip_summary(alarms: &[Alarm], h: usize) -> String {
    let mut c = SlipCounts::default();
    for &(_, a, l) in alarms {
        if let Some(l) = l {
            c.add_pair(a, l);
        }
    }
    let mut out = format!("slip at t+{h}: TP {}, FP {}, FN {}, TN {}, f1 {:.3}\n", c.tp, c.fp, c.fn_, c.tn, c.f1());
    let Some(&(first, _, _)) = alarms.first() else { return out };
    let width = 100;
    let per = alarms.len().div_ceil(width).max(1);
    let line = |pick: &dyn Fn(&Alarm) -> bool| -> String {
        alarms.chunks(per).map(|c| if c.iter().any(pick) { '#' } else { '.' }).collect()
    };
    out += &format!("timeline from t = {first}, one character per {per} frame(s), # = slip:\n");
    out += &format!("  label(t+{h}) {}\n", line(&|x| x.2 == Some(true)));
    out += &format!("  alarm A(t)  {}\n", line(&|x| x.1));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_quantiles() {
        let d: Vec<Duration> = (1..=100).map(Duration::from_millis).collect();
        assert_eq!(quantile(&d, 0.5), Duration::from_millis(50));
        assert_eq!(quantile(&d, 0.99), Duration::from_millis(99));
        assert_eq!(quantile(&d, 1.0), Duration::from_millis(100));
        assert_eq!(quantile(&[], 0.5), Duration::ZERO);
    }

    #[test]
    fn slip_counts_and_timeline() {
        let alarms = vec![
            (10, true, Some(true)),
            (11, true, Some(false)),
            (12, false, Some(true)),
            (13, false, Some(false)),
            (14, true, None),
        ];
        let s = slip_summary(&alarms, 10);
        assert!(s.contains("TP 1, FP 1, FN 1, TN 1, f1 0.500"), "{s}");
        assert!(s.contains("label(t+10) #.#..") && s.contains("alarm A(t)  ##..#"), "{s}");
    }

    #[test]
    fn a_trial_without_slip_or_alarm_scores_f1_1_as_table_5_does() {
        let alarms: Vec<Alarm> = (0..146).map(|t| (t, false, Some(false))).collect();
        let s = slip_summary(&alarms, 10);
        assert!(s.contains("TP 0, FP 0, FN 0, TN 146, f1 1.000"), "{s}");
        let mut table5 = SlipCounts::default();
        table5.add_trial(&[false; 146], &[false; 156], 0, 10);
        assert_eq!(table5.score().f1, 1.0);
    }
}
