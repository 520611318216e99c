//! `data inspect`: trial, frame and window counts per folder and per object.

use super::Dataset;
use crate::spec::WindowStarts;
use comfy_table::{presets::UTF8_FULL, Table};

/// Windows cut from a trial of `frames` frames: starts `0 ..= frames - (context + horizon)`
/// (one fewer for [`WindowStarts::Study`]), keeping every `stride`-th start from 0
/// (a stride of 0 counts as 1). 0 when the trial is shorter than a window.
pub fn window_count(frames: usize, context: usize, horizon: usize, stride: usize, starts: WindowStarts) -> usize {
    let len = context + horizon;
    if frames < len {
        return 0;
    }
    let all = frames - len + 1;
    let n = match starts {
        WindowStarts::All => all,
        WindowStarts::Study => all - 1,
    };
    n.div_ceil(stride.max(1))
}

/// Counts over a group of trials.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Counts {
    /// Trials in the group.
    pub trials: usize,
    /// Rows of the tactile files (before alignment).
    pub raw_frames: usize,
    /// Frames after aligning every stream to the shortest (before smoothing).
    pub aligned_frames: usize,
    /// Frames after preprocessing (what windows are cut from).
    pub frames: usize,
    /// Windows.
    pub windows: usize,
    /// Frames whose marker 1 was not seen.
    pub missing_marker_frames: usize,
    /// Trials whose streams were truncated for alignment.
    pub truncated_trials: usize,
    /// Frames those truncations dropped (per trial, the longest stream minus the shortest).
    pub dropped_frames: usize,
}

/// One line of the inspection: a whole folder (`object: None`) or one object in it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InspectRow {
    /// Dataset folder (`train`, `test`), or `all` for the total.
    pub folder: String,
    /// Object id; `None` for a folder's total.
    pub object: Option<u32>,
    /// Whether the object is also in train; `None` for totals.
    pub seen: Option<bool>,
    /// The counts.
    pub counts: Counts,
}

/// Counts per folder and per object, in folder order, objects by id, then the total.
#[derive(Debug, Clone, PartialEq)]
pub struct Inspection {
    /// Source of the dataset.
    pub source: String,
    /// Data hash.
    pub hash: String,
    /// Window settings the counts use: context, horizon, stride, starts.
    pub window: (usize, usize, usize, WindowStarts),
    /// Folder totals, each followed by its objects; the last row is the grand total.
    pub rows: Vec<InspectRow>,
    /// Explain under the table how raw, aligned and preprocessed frames differ.
    pub raw_frames_note: bool,
}

impl Inspection {
    /// The row of a folder's total (`None` for the grand total).
    pub fn folder(&self, folder: Option<&str>) -> Option<&InspectRow> {
        let name = folder.unwrap_or("all");
        self.rows.iter().find(|r| r.folder == name && r.object.is_none())
    }

    /// The row of one object in one folder.
    pub fn object(&self, folder: &str, object: u32) -> Option<&InspectRow> {
        self.rows.iter().find(|r| r.folder == folder && r.object == Some(object))
    }

    /// A plain-text table of the rows, with the window settings and optional note.
    pub fn render(&self) -> String {
        let mut table = Table::new();
        table.load_style(UTF8_FULL).set_header(vec![
            "folder",
            "object",
            "seen",
            "trials",
            "raw frames",
            "aligned",
            "frames",
            "windows",
            "no marker",
            "truncated",
            "dropped",
        ]);
        for r in &self.rows {
            let c = &r.counts;
            table.add_row(vec![
                r.folder.clone(),
                r.object.map_or("all".into(), |o| o.to_string()),
                r.seen.map_or(String::new(), |s| if s { "yes" } else { "no" }.into()),
                c.trials.to_string(),
                c.raw_frames.to_string(),
                c.aligned_frames.to_string(),
                c.frames.to_string(),
                c.windows.to_string(),
                c.missing_marker_frames.to_string(),
                c.truncated_trials.to_string(),
                c.dropped_frames.to_string(),
            ]);
        }
        let (c, h, s, starts) = self.window;
        let mut out = format!("source: {}\nhash: {}\n{table}\n", self.source, self.hash);
        out += &format!("windows: context {c} + horizon {h}, stride {s}, starts {starts:?}\n");
        if self.raw_frames_note {
            out += "raw frames: rows of the tactile file; aligned: every stream cut to the \
                    shortest; frames: after preprocessing (smoothing drops the trial ends); \
                    no marker: frames whose marker 1 was not seen; truncated: trials aligned \
                    that way, dropped: the frames it dropped (longest stream minus shortest).\n";
        }
        out
    }
}

/// Counts the dataset per folder and per object, with windows of `context + horizon`
/// frames every `stride` frames. `raw_frames_note` asks [`Inspection::render`] to explain
/// the frame columns.
pub fn inspect(
    ds: &Dataset,
    raw_frames_note: bool,
    context: usize,
    horizon: usize,
    stride: usize,
    starts: WindowStarts,
) -> Inspection {
    let mut rows: Vec<InspectRow> = Vec::new();
    let mut total = Counts::default();
    let mut folders: Vec<&str> = Vec::new();
    for t in &ds.trials {
        if !folders.contains(&t.folder.as_str()) {
            folders.push(&t.folder);
        }
    }
    for folder in folders {
        let trials: Vec<_> = ds.trials.iter().filter(|t| t.folder == folder).collect();
        let mut objects: Vec<u32> = trials.iter().map(|t| t.meta.object_id).collect();
        objects.sort_unstable();
        objects.dedup();
        let count = |keep: &dyn Fn(&super::Trial) -> bool| {
            let mut c = Counts::default();
            for t in trials.iter().filter(|t| keep(t)) {
                add_trial(&mut c, t, window_count(t.len(), context, horizon, stride, starts));
            }
            c
        };
        let folder_counts = count(&|_| true);
        add_counts(&mut total, &folder_counts);
        rows.push(InspectRow { folder: folder.into(), object: None, seen: None, counts: folder_counts });
        for o in objects {
            let seen = trials.iter().find(|t| t.meta.object_id == o).map(|t| t.meta.seen);
            let counts = count(&|t| t.meta.object_id == o);
            rows.push(InspectRow { folder: folder.into(), object: Some(o), seen, counts });
        }
    }
    rows.push(InspectRow { folder: "all".into(), object: None, seen: None, counts: total });
    Inspection {
        source: ds.source.clone(),
        hash: ds.hash.clone(),
        window: (context, horizon, stride, starts),
        rows,
        raw_frames_note,
    }
}

fn add_trial(c: &mut Counts, t: &super::Trial, windows: usize) {
    c.trials += 1;
    c.raw_frames += t.raw_frames;
    c.aligned_frames += t.truncation.map_or(t.raw_frames, |r| r.kept());
    c.frames += t.len();
    c.windows += windows;
    c.missing_marker_frames += t.missing_marker_frames();
    c.truncated_trials += t.truncation.is_some() as usize;
    c.dropped_frames += t.truncation.map_or(0, |r| r.dropped());
}

fn add_counts(total: &mut Counts, c: &Counts) {
    total.trials += c.trials;
    total.raw_frames += c.raw_frames;
    total.aligned_frames += c.aligned_frames;
    total.frames += c.frames;
    total.windows += c.windows;
    total.missing_marker_frames += c.missing_marker_frames;
    total.truncated_trials += c.truncated_trials;
    total.dropped_frames += c.dropped_frames;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_counts() {
        assert_eq!(window_count(19, 10, 10, 1, WindowStarts::All), 0);
        assert_eq!(window_count(20, 10, 10, 1, WindowStarts::All), 1);
        assert_eq!(window_count(20, 10, 10, 1, WindowStarts::Study), 0);
        assert_eq!(window_count(100, 10, 10, 1, WindowStarts::All), 81);
        assert_eq!(window_count(100, 10, 10, 1, WindowStarts::Study), 80);
        assert_eq!(window_count(100, 10, 10, 4, WindowStarts::All), 21);
        assert_eq!(window_count(100, 10, 10, 0, WindowStarts::All), 81);
    }
}
