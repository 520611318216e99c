//! A test-local reader of the flat dataset's marker, metadata and tactile files (the crate's
//! own loader lives elsewhere): enough for the slip tests.

// Each slip test crate uses a different part of this module.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// One trial as the slip tests need it.
pub struct Trial {
    /// Folder name.
    pub name: String,
    /// `train` or `test`.
    pub split: &'static str,
    /// Object id.
    pub object: u32,
    /// `dropped` from the metadata.
    pub dropped: bool,
    /// Marker-1 z per frame, `None` where all 7 marker-1 fields are 10.0.
    pub marker_z: Vec<Option<f64>>,
    /// Folder of the trial.
    pub path: PathBuf,
}

/// `TACTILE_DATA`, or `None` (with a message) when unset. Panics when set but not a dataset.
pub fn data_dir() -> Option<PathBuf> {
    let Some(dir) = std::env::var_os("TACTILE_DATA").map(PathBuf::from) else {
        eprintln!("TACTILE_DATA is not set: skipping the real-data slip checks");
        return None;
    };
    assert!(
        dir.join("train").is_dir() && dir.join("test").is_dir(),
        "TACTILE_DATA={} has no train/ and test/",
        dir.display()
    );
    Some(dir)
}

fn rows(path: &Path) -> Vec<csv::StringRecord> {
    csv::Reader::from_path(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .records()
        .map(|r| r.unwrap())
        .collect()
}

fn stream_len(trial: &Path) -> usize {
    ["xela_sensor1.csv", "robot_state.csv", "marker.csv"].iter().map(|f| rows(&trial.join(f)).len()).min().unwrap()
}

/// Marker-1 z per row, cut to the trial's shortest stream.
fn read_marker_z(trial: &Path, n: usize) -> Vec<Option<f64>> {
    rows(&trial.join("marker.csv"))
        .iter()
        .take(n)
        .map(|rec| {
            let m1: Vec<f64> = (0..7).map(|i| rec[i].trim().parse().unwrap()).collect();
            if m1.iter().all(|&v| v == 10.0) {
                None
            } else {
                Some(m1[2])
            }
        })
        .collect()
}

/// The raw `xela_sensor1.csv` rows (48 values each), cut to the marker length.
pub fn read_tactile(t: &Trial) -> Vec<f64> {
    rows(&t.path.join("xela_sensor1.csv"))
        .iter()
        .take(t.marker_z.len())
        .flat_map(|rec| (0..48).map(|i| rec[i].trim().parse::<f64>().unwrap()).collect::<Vec<_>>())
        .collect()
}

/// The trials of one split, sorted by folder name.
pub fn read_trials(dir: &Path, split: &'static str) -> Vec<Trial> {
    let mut names: Vec<String> = std::fs::read_dir(dir.join(split))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("data_sample_"))
        .collect();
    names.sort();
    names
        .into_iter()
        .map(|name| {
            let path = dir.join(split).join(&name);
            let mut meta = csv::Reader::from_path(path.join("meta_data.csv")).unwrap();
            let header = meta.headers().unwrap().clone();
            let row = meta.records().next().unwrap().unwrap();
            let field = |f: &str| row[header.iter().position(|h| h == f).unwrap()].trim().to_string();
            let n = stream_len(&path);
            Trial {
                object: field("object_name").parse().unwrap(),
                dropped: field("dropped") == "1",
                marker_z: read_marker_z(&path, n),
                name,
                split,
                path,
            }
        })
        .collect()
}
