//! Training progress on stderr: an `indicatif` bar (epoch, batch, loss, windows/s, ETA) when
//! stderr is a terminal, else one plain line per epoch with the same numbers (and one a minute
//! within long epochs). Cells trained at once (`run --jobs`) each get a bar, stacked.

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use std::cell::Cell;
use std::io::IsTerminal;
use std::time::{Duration, Instant};

/// Every bar of the process, so that the bars of cells trained at once stack.
fn bars() -> &'static MultiProgress {
    static BARS: std::sync::OnceLock<MultiProgress> = std::sync::OnceLock::new();
    BARS.get_or_init(MultiProgress::new)
}

/// Prints a line on stderr above the bars.
fn line(text: &str) {
    bars().suspend(|| eprintln!("{text}"));
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Style {
    Bar,
    Lines,
    Quiet,
}

/// How [`fit`](super::fit) reports progress.
#[derive(Debug, Clone)]
pub struct Progress {
    label: String,
    style: Style,
}

impl Progress {
    /// A bar when stderr is a terminal, else lines; `label` prefixes everything (e.g. the cell).
    pub fn auto(label: impl Into<String>) -> Self {
        let style = if std::io::stderr().is_terminal() { Style::Bar } else { Style::Lines };
        Progress { label: label.into(), style }
    }

    /// One plain line per epoch on stderr, whatever stderr is.
    pub fn lines(label: impl Into<String>) -> Self {
        Progress { label: label.into(), style: Style::Lines }
    }

    /// Nothing at all (tests).
    pub fn quiet() -> Self {
        Progress { label: String::new(), style: Style::Quiet }
    }

    /// A one-off message (resume notes and the like).
    pub(crate) fn note(&self, msg: &str) {
        if self.style != Style::Quiet {
            line(&format!("{}: {msg}", self.label));
        }
    }

    /// Starts epoch `epoch` (1-based) of `epochs`, `batches` batches long, `done` of them
    /// already trained (a resumed epoch).
    pub(crate) fn epoch(&self, epoch: usize, epochs: usize, batches: usize, done: usize) -> EpochProgress {
        let bar = (self.style == Style::Bar).then(|| {
            let bar = bars().add(ProgressBar::new(batches as u64));
            bar.set_style(
                ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} batches {msg} eta {eta}")
                    .expect("valid template")
                    .progress_chars("=> "),
            );
            bar.set_prefix(format!("{} epoch {epoch}/{epochs}", self.label));
            bar.set_position(done as u64);
            bar
        });
        EpochProgress {
            bar,
            style: self.style,
            label: self.label.clone(),
            epoch,
            batches,
            done: Cell::new(done),
            last_line: Cell::new(Instant::now()),
        }
    }
}

/// Seconds between the progress lines of a long epoch in [`Progress::lines`] style.
const LINE_EVERY_S: u64 = 60;

/// Progress within one epoch.
pub(crate) struct EpochProgress {
    bar: Option<ProgressBar>,
    style: Style,
    label: String,
    epoch: usize,
    batches: usize,
    done: Cell<usize>,
    last_line: Cell<Instant>,
}

impl EpochProgress {
    /// A batch is done; `loss` is the running mean train loss of the epoch. Without a bar
    /// (logs, batch jobs) a line is printed at most once a minute, so that long epochs of the
    /// image models show progress too.
    pub(crate) fn batch(&self, loss: f64, windows_per_s: f64) {
        self.done.set(self.done.get() + 1);
        if let Some(bar) = &self.bar {
            bar.set_message(format!("loss {loss:.5} | {windows_per_s:.0} windows/s"));
            bar.inc(1);
        } else if self.style == Style::Lines && self.last_line.get().elapsed() >= Duration::from_secs(LINE_EVERY_S) {
            self.last_line.set(Instant::now());
            eprintln!(
                "{}: epoch {}: batch {}/{}, loss {loss:.5}, {windows_per_s:.1} windows/s",
                self.label,
                self.epoch,
                self.done.get(),
                self.batches
            );
        }
    }

    /// The epoch is done; `summary` is its line (kept on screen above the next bar).
    pub(crate) fn finish(self, summary: &str) {
        match (self.bar, self.style) {
            (Some(bar), _) => {
                bar.finish_and_clear();
                bars().remove(&bar);
                line(&format!("{}: {summary}", self.label));
            }
            (None, Style::Lines) => eprintln!("{}: {summary}", self.label),
            (None, _) => {}
        }
    }
}
