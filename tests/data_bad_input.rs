//! The flat loader on small fake datasets: every malformed input is an error naming the
//! file, the line and what was expected; alignment and marker sentinels behave as STUDY §1.

use std::fs;
use std::path::{Path, PathBuf};
use tactile_bench::data::fetch::fetch;
use tactile_bench::data::flat::load_flat;
use tempfile::TempDir;

const META_HEADER: &str = "object_name,object_class,seen,dropped,sensor_type,frequency_hz,start_time,stop_time";
const META_ROW: &str = "7,box,1,0,xela_2fingers_noglove,41.7,2021-11-24 15:19:09.1,2021-11-24 15:19:34.6";

fn tactile_header() -> String {
    (1..=16).flat_map(|k| ["x", "y", "z"].map(|a| format!("txl{k}_{a}"))).collect::<Vec<_>>().join(",")
}

fn robot_header() -> String {
    let mut cols: Vec<String> = (1..=7).map(|j| format!("position_panda_joint{j}")).collect();
    cols.push("position_panda_finger".into());
    cols.extend((1..=7).map(|j| format!("velocity_panda_joint{j}")));
    cols.extend(["x", "y", "z"].map(|a| format!("ee_state_position_{a}")));
    cols.extend(["x", "y", "z", "w"].map(|a| format!("ee_state_orientation_{a}")));
    cols.join(",")
}

fn marker_header() -> String {
    let mut cols = Vec::new();
    for m in 1..=2 {
        cols.extend(["x", "y", "z"].map(|a| format!("marker{m}_position_{a}")));
        cols.extend(["x", "y", "z", "w"].map(|a| format!("marker{m}_quaternion_{a}")));
    }
    cols.join(",")
}

fn tactile_row(i: usize) -> String {
    (0..48).map(|c| format!("{}.0", 30000 + 10 * c + i)).collect::<Vec<_>>().join(",")
}

fn robot_row(i: usize) -> String {
    let mut v = vec!["0.1".to_string(); 15];
    v.extend([format!("0.4{i}"), "0.0".into(), "0.17".into()]);
    v.extend(["0.0", "1.0", "0.0", "0.0"].map(String::from));
    v.join(",")
}

fn marker_row(i: usize) -> String {
    let m1 = format!("0.01,0.02,0.1{i},0.0,0.0,0.0,1.0");
    format!("{m1},10.0,10.0,10.0,10.0,10.0,10.0,10.0")
}

fn csv(header: &str, rows: impl Iterator<Item = String>) -> String {
    let mut s = format!("{header}\n");
    for r in rows {
        s += &r;
        s += "\n";
    }
    s
}

/// A fake dataset: one train trial and one test trial of `n` frames each.
struct Fake {
    dir: TempDir,
}

impl Fake {
    fn new(n: usize) -> Fake {
        let dir = tempfile::tempdir().expect("tempdir");
        let fake = Fake { dir };
        for folder in ["train", "test"] {
            let t = fake.trial_dir(folder);
            fs::create_dir_all(&t).expect("mkdir");
            fake.write(folder, "meta_data.csv", &format!("{META_HEADER}\n{META_ROW}\n"));
            fake.write(folder, "xela_sensor1.csv", &csv(&tactile_header(), (0..n).map(tactile_row)));
            fake.write(folder, "robot_state.csv", &csv(&robot_header(), (0..n).map(robot_row)));
            fake.write(folder, "marker.csv", &csv(&marker_header(), (0..n).map(marker_row)));
        }
        fake
    }

    fn root(&self) -> &Path {
        self.dir.path()
    }

    fn trial_dir(&self, folder: &str) -> PathBuf {
        self.root().join(folder).join("data_sample_2021-11-24-15-19-34")
    }

    fn write(&self, folder: &str, file: &str, text: &str) {
        fs::write(self.trial_dir(folder).join(file), text).expect("write");
    }

    /// Replaces line `line` (1-based) of a train file.
    fn edit_line(&self, file: &str, line: usize, text: &str) {
        let path = self.trial_dir("train").join(file);
        let old = fs::read_to_string(&path).expect("read");
        let mut lines: Vec<String> = old.lines().map(String::from).collect();
        lines[line - 1] = text.to_string();
        fs::write(&path, lines.join("\n") + "\n").expect("write");
    }

    fn error(&self) -> String {
        format!("{:#}", load_flat(self.root(), 1).expect_err("should fail"))
    }
}

fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "message {msg:?} lacks {p:?}");
    }
}

#[test]
fn a_good_fake_loads() {
    let f = Fake::new(5);
    let (trials, hash, notes) = load_flat(f.root(), 1).expect("loads");
    assert_eq!(trials.len(), 2);
    assert_eq!((trials[0].folder.as_str(), trials[1].folder.as_str()), ("train", "test"));
    assert_eq!(trials[0].tactile.len(), 5 * 48);
    assert_eq!(trials[0].tactile[1], 30010.0);
    assert_eq!(trials[0].ee[2], [0.42, 0.0, 0.17, 0.0, 1.0, 0.0, 0.0]);
    assert_eq!(trials[0].marker_z[3], Some(0.13));
    assert_eq!(trials[0].meta.notes, "");
    assert_eq!(trials[0].truncation, None);
    assert!(notes.is_empty());
    assert_eq!(hash, load_flat(f.root(), 1).expect("again").1, "hash is deterministic");
    f.edit_line("xela_sensor1.csv", 2, &tactile_row(9));
    assert_ne!(hash, load_flat(f.root(), 1).expect("edited").1, "hash sees the bytes");
}

#[test]
fn missing_dataset_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    let e = format!("{:#}", load_flat(&dir.path().join("nope"), 1).expect_err("missing"));
    assert_has(
        &e,
        &["nope", "tactile-bench data fetch", "git clone https://github.com/imanlab/tactile_prediction_flat_dataset"],
    );
}

#[test]
fn missing_split_folder() {
    let f = Fake::new(3);
    fs::remove_dir_all(f.root().join("test")).expect("rm");
    assert_has(&f.error(), &["missing `test/` folder"]);
}

#[test]
fn missing_file() {
    let f = Fake::new(3);
    fs::remove_file(f.trial_dir("test").join("marker.csv")).expect("rm");
    assert_has(&f.error(), &["test/data_sample_2021-11-24-15-19-34/marker.csv", "missing file"]);
}

#[test]
fn wrong_column_count_in_a_row() {
    let f = Fake::new(20);
    let short = tactile_row(15).rsplit_once(',').expect("comma").0.to_string();
    f.edit_line("xela_sensor1.csv", 17, &short);
    assert_has(&f.error(), &["xela_sensor1.csv: line 17: expected 48 columns, got 47"]);
}

#[test]
fn wrong_column_count_in_the_header() {
    let f = Fake::new(3);
    let header = robot_header();
    f.edit_line("robot_state.csv", 1, header.split_once(',').expect("comma").1);
    assert_has(&f.error(), &["robot_state.csv: line 1: expected 22 columns, got 21"]);
}

#[test]
fn missing_named_column() {
    let f = Fake::new(3);
    f.edit_line("robot_state.csv", 1, &robot_header().replace("ee_state_position_x", "ee_x"));
    assert_has(&f.error(), &["robot_state.csv: line 1: missing column `ee_state_position_x`"]);
}

#[test]
fn non_numeric_cell() {
    let f = Fake::new(3);
    f.edit_line("robot_state.csv", 3, &robot_row(1).replace("0.17", "abc"));
    assert_has(&f.error(), &["robot_state.csv: line 3: column `ee_state_position_z`: expected a number, got `abc`"]);
}

#[test]
fn empty_cell() {
    let f = Fake::new(3);
    f.edit_line("marker.csv", 2, &marker_row(0).replacen("0.01", "", 1));
    assert_has(&f.error(), &["marker.csv: line 2: column `marker1_position_x`: expected a number, got ``"]);
}

#[test]
fn nan_and_infinite_values() {
    for bad in ["NaN", "inf", "-Infinity"] {
        let f = Fake::new(4);
        f.edit_line("xela_sensor1.csv", 4, &tactile_row(2).replacen("30002.0", bad, 1));
        assert_has(
            &f.error(),
            &[&format!("xela_sensor1.csv: line 4: column `txl1_x`: expected a finite number, got `{bad}`")],
        );
    }
}

#[test]
fn header_only_and_empty_files() {
    let f = Fake::new(3);
    f.write("train", "marker.csv", &format!("{}\n", marker_header()));
    assert_has(&f.error(), &["marker.csv: no data rows (header only)"]);
    f.write("train", "marker.csv", "");
    assert_has(&f.error(), &["marker.csv: empty file: expected a header line"]);
}

#[test]
fn meta_missing_field() {
    let f = Fake::new(3);
    f.write(
        "train",
        "meta_data.csv",
        &format!("{}\n{}\n", META_HEADER.replace("seen,", ""), META_ROW.replacen("1,", "", 1)),
    );
    assert_has(&f.error(), &["meta_data.csv: line 1: missing column `seen`"]);
}

#[test]
fn meta_invalid_fields() {
    let cases = [
        ("7,box,2,0,", "field `seen`: expected 0 or 1, got `2`"),
        ("x7,box,1,0,", "field `object_name`: expected a non-negative integer object id, got `x7`"),
        ("7,box,1,yes,", "field `dropped`: expected 0 or 1, got `yes`"),
    ];
    for (start, message) in cases {
        let f = Fake::new(3);
        let row = META_ROW.replacen("7,box,1,0,", start, 1);
        f.write("train", "meta_data.csv", &format!("{META_HEADER}\n{row}\n"));
        assert_has(&f.error(), &[&format!("meta_data.csv: line 2: {message}")]);
    }
    let f = Fake::new(3);
    f.write("train", "meta_data.csv", &format!("{META_HEADER}\n{}\n", META_ROW.replace("41.7", "-3")));
    assert_has(
        &f.error(),
        &["meta_data.csv: line 2: field `frequency_hz`: expected a positive number of Hz, got `-3`"],
    );
}

#[test]
fn meta_record_count() {
    let f = Fake::new(3);
    f.write("train", "meta_data.csv", &format!("{META_HEADER}\n"));
    assert_has(&f.error(), &["meta_data.csv: no data record (header only)"]);
    f.write("train", "meta_data.csv", &format!("{META_HEADER}\n{META_ROW}\n{META_ROW}\n"));
    assert_has(&f.error(), &["meta_data.csv: line 3: expected one record after the header"]);
    f.write("train", "meta_data.csv", &format!("{META_HEADER}\n{META_ROW},extra\n"));
    assert_has(&f.error(), &["meta_data.csv: line 2: expected 8 fields (one per header column), got 9"]);
}

#[test]
fn meta_notes_with_commas_and_newlines() {
    let f = Fake::new(3);
    let header = "object_name,object_class,seen,dropped,notes,sensor_type,frequency_hz,start_time,stop_time";
    let row = "11,box,0,1,\"Side to Side motion,\nloose grip, high slip\nand drop!\",xela,34.5,a,b";
    f.write("test", "meta_data.csv", &format!("{header}\n{row}\n"));
    let (trials, _, _) = load_flat(f.root(), 1).expect("quoted newlines parse");
    let meta = &trials[1].meta;
    assert_eq!(meta.notes, "Side to Side motion,\nloose grip, high slip\nand drop!");
    assert_eq!((meta.object_id, meta.seen, meta.dropped, meta.frequency_hz), (11, false, true, 34.5));
    // A second record after the multi-line one is reported at its real line (5).
    f.write("test", "meta_data.csv", &format!("{header}\n{row}\n{row}\n"));
    assert_has(&f.error(), &["meta_data.csv: line 5: expected one record after the header"]);
}

#[test]
fn mismatched_stream_lengths_are_truncated() {
    let f = Fake::new(6);
    f.write("train", "robot_state.csv", &csv(&robot_header(), (0..5).map(robot_row)));
    f.write("train", "marker.csv", &csv(&marker_header(), (0..4).map(marker_row)));
    let (trials, _, notes) = load_flat(f.root(), 1).expect("loads");
    let t = &trials[0];
    assert_eq!((t.tactile.len(), t.ee.len(), t.marker_z.len()), (4 * 48, 4, 4));
    let r = t.truncation.expect("truncation recorded");
    assert_eq!((r.tactile_rows, r.robot_rows, r.marker_rows), (6, 5, 4));
    assert_eq!(
        notes,
        vec!["train/data_sample_2021-11-24-15-19-34: xela 6 rows, robot_state 5, marker 4: truncated to 4".to_string(),]
    );
    assert_eq!(trials[1].truncation, None);
}

#[test]
fn marker_sentinel_rows_are_missing() {
    let f = Fake::new(4);
    let sentinel = vec!["10.0"; 14].join(",");
    f.edit_line("marker.csv", 3, &sentinel);
    // Only some marker-1 fields at 10.0: the marker was seen.
    f.edit_line("marker.csv", 4, &marker_row(2).replacen("0.01,0.02", "10.0,10.0", 1));
    let (trials, _, _) = load_flat(f.root(), 1).expect("loads");
    assert_eq!(trials[0].marker_z, vec![Some(0.10), None, Some(0.12), Some(0.13)]);
}

#[test]
fn sensor_two_reads_its_own_file() {
    let f = Fake::new(3);
    assert_has(
        &format!("{:#}", load_flat(f.root(), 2).expect_err("no sensor 2")),
        &["xela_sensor2.csv", "missing file"],
    );
}

#[test]
fn fetch_on_an_existing_dataset_is_a_no_op() {
    let f = Fake::new(2);
    fetch(f.root()).expect("already there");
}

#[test]
fn fetch_into_a_foreign_folder_explains() {
    let dir = tempfile::tempdir().expect("tempdir");
    fs::write(dir.path().join("something"), "x").expect("write");
    let e = format!("{:#}", fetch(dir.path()).expect_err("not a dataset"));
    assert_has(
        &e,
        &["git clone https://github.com/imanlab/tactile_prediction_flat_dataset", "TACTILE_DATA", "data.path"],
    );
}

#[test]
fn a_stream_cut_to_half_its_rows_is_an_error_naming_the_trial() {
    let f = Fake::new(170);
    f.write("train", "robot_state.csv", &csv(&robot_header(), (0..169).map(robot_row)));
    f.write("train", "marker.csv", &csv(&marker_header(), (0..85).map(marker_row)));
    assert_has(
        &f.error(),
        &[
            "train/data_sample_2021-11-24-15-19-34: its streams differ by 85 rows, more than data.max_misalignment = 2",
            "xela_sensor1.csv has 170 rows",
            "robot_state.csv 169",
            "marker.csv 85",
            "raise data.max_misalignment",
        ],
    );
}

#[test]
fn a_raised_bound_aligns_and_counts_the_dropped_frames() {
    use tactile_bench::data::source::load_dataset;
    use tactile_bench::spec::{DataSpec, PreprocessSpec};
    let f = Fake::new(40);
    f.write("train", "marker.csv", &csv(&marker_header(), (0..20).map(marker_row)));
    let cache = tempfile::tempdir().expect("tempdir");
    let spec = |max| DataSpec {
        path: Some(f.root().into()),
        cache_dir: cache.path().into(),
        max_misalignment: max,
        ..Default::default()
    };
    let pre = PreprocessSpec { smoothing: false, ..Default::default() };
    let e = format!("{:#}", load_dataset(&spec(2), &pre).expect_err("beyond the default bound"));
    assert_has(&e, &["differ by 20 rows", "marker.csv 20"]);
    let ds = load_dataset(&spec(20), &pre).expect("the user raised the bound");
    assert_eq!(ds.alignment_counts(), (1, 20));
    assert_eq!(ds.alignment_summary().as_deref(), Some("1 trial aligned by dropping ≤ 20 rows"));
    let ins = tactile_bench::data::inspect::inspect(&ds, true, 5, 5, 1, tactile_bench::spec::WindowStarts::All);
    let train = ins.folder(Some("train")).expect("train row");
    assert_eq!((train.counts.aligned_frames, train.counts.dropped_frames, train.counts.truncated_trials), (20, 20, 1));
    // The cached trials are checked against the spec's bound too.
    let e = format!("{:#}", load_dataset(&spec(2), &pre).expect_err("cached, still beyond the bound"));
    assert_has(&e, &["differ by 20 rows"]);
}
