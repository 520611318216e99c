//! The tactile data: the public flat dataset or the built-in synthetic one, aligned,
//! preprocessed (STUDY §1–2), scaled, windowed, and shown to models as taxels or images.

pub mod batch;
pub mod cache;
pub mod fetch;
pub mod flat;
pub mod image;
pub mod inspect;
pub mod preprocess;
pub mod scaler;
pub mod source;
pub mod splits;
pub mod synthetic;
pub mod windows;

pub use batch::{Batch, Representation};

use serde::{Deserialize, Serialize};

/// Taxels per sensor.
pub const TAXELS: usize = 16;
/// Values per tactile frame: 16 taxels × (shear x, shear y, normal z).
pub const TACTILE_DIM: usize = 48;

/// The metadata row of a trial (`meta_data.csv`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrialMeta {
    /// Integer object id.
    pub object_id: u32,
    /// Object class, e.g. `box`.
    pub object_class: String,
    /// Whether the object also appears in train.
    pub seen: bool,
    /// Whether the object was dropped.
    pub dropped: bool,
    /// Free-text notes.
    pub notes: String,
    /// Sampling rate of the trial.
    pub frequency_hz: f64,
}

/// One trial as recorded, streams aligned to the shortest, nothing else changed.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RawTrial {
    /// Folder name, e.g. `data_sample_2021-11-25-13-07-20`.
    pub name: String,
    /// Dataset folder it came from: `train` or `test`.
    pub folder: String,
    /// Metadata row.
    pub meta: TrialMeta,
    /// Sensor rows as in the file, row-major `frames × 48`, taxel-major within a row
    /// (x1, y1, z1, x2, ...).
    pub tactile: Vec<f32>,
    /// End-effector position (x, y, z) and orientation quaternion (x, y, z, w) per frame.
    pub ee: Vec<[f64; 7]>,
    /// Marker-1 position z per frame, `None` where the marker was not seen (sentinel 10.0).
    pub marker_z: Vec<Option<f64>>,
    /// Rows of each stream in the files, when they differed and were truncated.
    pub truncation: Option<Truncation>,
}

/// Stream lengths of a trial whose files disagreed (all truncated to the shortest).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
pub struct Truncation {
    /// Rows of the tactile file.
    pub tactile_rows: usize,
    /// Rows of `robot_state.csv`.
    pub robot_rows: usize,
    /// Rows of `marker.csv`.
    pub marker_rows: usize,
}

impl Truncation {
    /// Frames kept: the rows of the shortest stream.
    pub fn kept(&self) -> usize {
        self.tactile_rows.min(self.robot_rows).min(self.marker_rows)
    }

    /// Rows by which the streams differ (longest minus shortest): the frames alignment drops.
    pub fn dropped(&self) -> usize {
        self.tactile_rows.max(self.robot_rows).max(self.marker_rows) - self.kept()
    }

    /// The log line of trial `folder/name` aligned by this truncation.
    pub fn note(&self, folder: &str, name: &str) -> String {
        format!(
            "{folder}/{name}: xela {} rows, robot_state {}, marker {}: truncated to {}",
            self.tactile_rows,
            self.robot_rows,
            self.marker_rows,
            self.kept()
        )
    }
}

/// A preprocessed trial (STUDY §2 steps 1–3): offset, axis-major, poses, smoothing; not
/// yet scaled.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Trial {
    /// Folder name.
    pub name: String,
    /// Dataset folder: `train` or `test`.
    pub folder: String,
    /// Metadata row.
    pub meta: TrialMeta,
    /// Tactile frames, row-major `frames × 48`, axis-major within a row:
    /// x1..x16, y1..y16, z1..z16.
    pub tactile: Vec<f32>,
    /// Poses: position then the angle values (`pose_dim` per frame, row-major).
    pub pose: Vec<f32>,
    /// Values per pose.
    pub pose_dim: usize,
    /// Marker-1 z per frame, `None` where missing.
    pub marker_z: Vec<Option<f64>>,
    /// Rows of the tactile file before alignment and smoothing.
    pub raw_frames: usize,
    /// Stream lengths, where they were truncated for alignment.
    pub truncation: Option<Truncation>,
}

impl Trial {
    /// Frames in the trial.
    pub fn len(&self) -> usize {
        self.tactile.len() / TACTILE_DIM
    }

    /// Whether the trial has no frame.
    pub fn is_empty(&self) -> bool {
        self.tactile.is_empty()
    }

    /// Tactile frame `i` (48 values, axis-major).
    pub fn frame(&self, i: usize) -> &[f32] {
        &self.tactile[i * TACTILE_DIM..(i + 1) * TACTILE_DIM]
    }

    /// Frames whose marker 1 was not seen.
    pub fn missing_marker_frames(&self) -> usize {
        self.marker_z.iter().filter(|z| z.is_none()).count()
    }
}

/// A window: `context + horizon` consecutive frames of one trial.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct WindowRef {
    /// Index of the trial in the list the window was cut from.
    pub trial: usize,
    /// First frame of the window.
    pub start: usize,
}

/// A trial scaled to [0, 1] (STUDY §2.4), ready for windowing.
#[derive(Debug, Clone, PartialEq)]
pub struct ScaledTrial {
    /// Tactile frames, row-major `frames × 48`, axis-major within a row.
    pub tactile: Vec<f32>,
    /// Poses, row-major `frames × pose_dim`.
    pub pose: Vec<f32>,
    /// Values per pose.
    pub pose_dim: usize,
}

impl ScaledTrial {
    /// Frames in the trial.
    pub fn len(&self) -> usize {
        self.tactile.len() / TACTILE_DIM
    }

    /// Whether the trial has no frame.
    pub fn is_empty(&self) -> bool {
        self.tactile.is_empty()
    }
}

/// All trials of a source, in deterministic order (train then test, by folder name).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Dataset {
    /// Preprocessed trials.
    pub trials: Vec<Trial>,
    /// SHA-256 over the source files (or the synthetic settings), hex.
    pub hash: String,
    /// Human-readable source: a folder, or `synthetic(seed=…)`.
    pub source: String,
    /// Notes made while loading (a corrupt or unwritable cache and the like); the trials'
    /// alignment is reported by [`Dataset::alignment_notes`] and [`Dataset::alignment_summary`].
    pub notes: Vec<String>,
}

impl Dataset {
    /// One line per trial whose streams were aligned by dropping rows.
    pub fn alignment_notes(&self) -> Vec<String> {
        self.trials.iter().filter_map(|t| t.truncation.map(|r| r.note(&t.folder, &t.name))).collect()
    }

    /// Trials aligned by dropping rows and the frames dropped (longest minus shortest stream,
    /// summed over those trials).
    pub fn alignment_counts(&self) -> (usize, usize) {
        let dropped: Vec<usize> = self.trials.iter().filter_map(|t| t.truncation.map(|r| r.dropped())).collect();
        (dropped.len(), dropped.iter().sum())
    }

    /// The one line that sums up the alignment, e.g. `19 trials aligned by dropping ≤ 1 row`;
    /// `None` when every trial's streams had the same length.
    pub fn alignment_summary(&self) -> Option<String> {
        let most = self.trials.iter().filter_map(|t| t.truncation.map(|r| r.dropped())).max()?;
        let (trials, _) = self.alignment_counts();
        let (trials_word, rows_word) =
            (if trials == 1 { "trial" } else { "trials" }, if most == 1 { "row" } else { "rows" });
        Some(format!("{trials} {trials_word} aligned by dropping ≤ {most} {rows_word}"))
    }

    /// What loading has to say: the alignment summary (and, `verbose`, one line per aligned
    /// trial), then the other notes.
    pub fn load_messages(&self, verbose: bool) -> Vec<String> {
        let alignment = match self.alignment_summary() {
            Some(s) if verbose => std::iter::once(format!("{s}:"))
                .chain(self.alignment_notes().into_iter().map(|n| format!("  {n}")))
                .collect(),
            Some(s) => vec![format!("{s}; `data inspect` (or -v) lists them")],
            None => Vec::new(),
        };
        alignment.into_iter().chain(self.notes.iter().cloned()).collect()
    }
}
