//! The loader on the real flat dataset: the measured facts of STUDY §1–2.
//!
//! Needs `TACTILE_DATA` pointing at the dataset; without it every test prints that it is
//! skipped and passes. Set but wrong, the tests fail.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Instant;
use tactile_bench::data::flat::{hash_flat, load_flat};
use tactile_bench::data::inspect::inspect;
use tactile_bench::data::preprocess::prepare;
use tactile_bench::data::source::load_dataset;
use tactile_bench::data::{Dataset, RawTrial, TACTILE_DIM, TAXELS};
use tactile_bench::spec::{DataSpec, PreprocessSpec, WindowStarts};

struct Loaded {
    dir: PathBuf,
    raw: Vec<RawTrial>,
    hash: String,
    notes: Vec<String>,
}

/// The dataset, parsed once per test binary; `None` (after saying so) without TACTILE_DATA.
fn loaded() -> Option<&'static Loaded> {
    static LOADED: OnceLock<Option<Loaded>> = OnceLock::new();
    LOADED
        .get_or_init(|| {
            let Some(dir) = std::env::var_os("TACTILE_DATA").map(PathBuf::from) else {
                eprintln!("TACTILE_DATA is not set: real-data tests skipped");
                return None;
            };
            let t = Instant::now();
            let (raw, hash, notes) = load_flat(&dir, 1).expect("TACTILE_DATA must hold the dataset");
            eprintln!("parsed the flat dataset in {:.3} s", t.elapsed().as_secs_f64());
            Some(Loaded { dir, raw, hash, notes })
        })
        .as_ref()
}

fn in_folder<'a>(l: &'a Loaded, folder: &'a str) -> impl Iterator<Item = &'a RawTrial> + 'a {
    l.raw.iter().filter(move |t| t.folder == folder)
}

fn raw_rows(t: &RawTrial) -> usize {
    t.truncation.map_or(t.tactile.len() / TACTILE_DIM, |r| r.tactile_rows)
}

fn dataset(l: &Loaded, smoothing: bool) -> Dataset {
    let p = PreprocessSpec { smoothing, ..Default::default() };
    let trials = l.raw.iter().map(|r| prepare(r, &p)).collect();
    Dataset { trials, hash: l.hash.clone(), source: "test".into(), notes: l.notes.clone() }
}

#[test]
fn trial_and_frame_counts() {
    let Some(l) = loaded() else { return };
    assert_eq!(in_folder(l, "train").count(), 52);
    assert_eq!(in_folder(l, "test").count(), 23);
    let raw = |f| in_folder(l, f).map(raw_rows).sum::<usize>();
    assert_eq!((raw("train"), raw("test")), (41_117, 11_547));
    assert_eq!(l.raw.iter().map(raw_rows).sum::<usize>(), 52_664);
    let lens: Vec<usize> = l.raw.iter().map(raw_rows).collect();
    assert_eq!((lens.iter().min(), lens.iter().max()), (Some(&132), Some(&3_785)));
    let aligned = |f| in_folder(l, f).map(|t| t.tactile.len() / TACTILE_DIM).sum::<usize>();
    assert_eq!((aligned("train"), aligned("test")), (41_101, 11_544));
    for t in &l.raw {
        let n = t.tactile.len() / TACTILE_DIM;
        assert_eq!((t.ee.len(), t.marker_z.len()), (n, n), "{}", t.name);
    }
}

#[test]
fn deterministic_order() {
    let Some(l) = loaded() else { return };
    let folders: Vec<&str> = l.raw.iter().map(|t| t.folder.as_str()).collect();
    assert!(folders.windows(2).all(|w| !(w[0] == "test" && w[1] == "train")));
    for f in ["train", "test"] {
        let names: Vec<&str> = in_folder(l, f).map(|t| t.name.as_str()).collect();
        assert!(names.windows(2).all(|w| w[0] < w[1]), "{f} sorted by name");
    }
}

#[test]
fn truncated_trials_and_notes() {
    let Some(l) = loaded() else { return };
    let truncated = |f| in_folder(l, f).filter(|t| t.truncation.is_some()).count();
    assert_eq!((truncated("train"), truncated("test")), (16, 3));
    assert_eq!(l.notes.len(), 19);
    for t in l.raw.iter().filter(|t| t.truncation.is_some()) {
        let r = t.truncation.expect("truncated");
        assert_eq!((r.robot_rows, r.marker_rows), (r.tactile_rows - 1, r.tactile_rows - 1));
        let note = format!(
            "{}/{}: xela {} rows, robot_state {}, marker {}: truncated to {}",
            t.folder, t.name, r.tactile_rows, r.robot_rows, r.marker_rows, r.robot_rows
        );
        assert!(l.notes.contains(&note), "missing note {note}");
    }
}

#[test]
fn objects() {
    let Some(l) = loaded() else { return };
    let train: BTreeSet<u32> = in_folder(l, "train").map(|t| t.meta.object_id).collect();
    assert_eq!(train, [4, 5, 7, 10, 12, 13, 14, 16, 17].into_iter().collect());
    assert!(in_folder(l, "train").all(|t| t.meta.seen));
    for (object, seen, trials, frames) in [(7, true, 7, 3_243), (9, false, 7, 3_332), (11, false, 9, 4_972)] {
        let of: Vec<&RawTrial> = in_folder(l, "test").filter(|t| t.meta.object_id == object).collect();
        assert_eq!(of.len(), trials, "object {object}");
        assert!(of.iter().all(|t| t.meta.seen == seen), "object {object} seen");
        assert_eq!(of.iter().map(|t| raw_rows(t)).sum::<usize>(), frames, "object {object}");
    }
    let all: BTreeSet<u32> = l.raw.iter().map(|t| t.meta.object_id).collect();
    assert_eq!(all.len(), 11);
}

#[test]
fn meta_notes() {
    let Some(l) = loaded() else { return };
    let find = |name: &str| l.raw.iter().find(|t| t.name == format!("data_sample_{name}")).expect("trial present");
    let quiet = find("2021-11-25-13-42-05");
    assert!(quiet.meta.notes.contains("zero slip"), "{:?}", quiet.meta.notes);
    let drop = find("2021-11-25-13-12-16");
    assert_eq!(drop.meta.notes, "Side to Side motion, loose grip, high slip and drop!");
    assert!(drop.meta.dropped);
    assert_eq!(drop.meta.object_id, 11);
    assert!(in_folder(l, "train").all(|t| t.meta.frequency_hz > 30.0 && t.meta.frequency_hz < 50.0));
}

#[test]
fn window_counts() {
    let Some(l) = loaded() else { return };
    for (smoothing, train, test) in [(false, 40_113, 11_107), (true, 39_801, 10_969)] {
        let ins = inspect(&dataset(l, smoothing), true, 10, 10, 1, WindowStarts::All);
        let windows = |f| ins.folder(Some(f)).expect("folder row").counts.windows;
        assert_eq!((windows("train"), windows("test")), (train, test), "smoothing {smoothing}");
        let row = ins.folder(Some("train")).expect("train row");
        assert_eq!((row.counts.raw_frames, row.counts.aligned_frames), (41_117, 41_101));
        assert_eq!(row.counts.truncated_trials, 16);
        assert_eq!(ins.object("test", 9).expect("object 9").counts.raw_frames, 3_332);
        assert_eq!(ins.object("test", 9).expect("object 9").seen, Some(false));
        let table = ins.render();
        assert!(table.contains("41117") && table.contains("52664"), "{table}");
    }
    // The study's own start rule: one window fewer per trial (unsmoothed, aligned).
    let ins = inspect(&dataset(l, false), false, 10, 10, 1, WindowStarts::Study);
    assert_eq!(ins.folder(Some("train")).expect("train").counts.windows, 40_113 - 52);
}

#[test]
fn offset_first_frame_equals_truncated_mean() {
    let Some(l) = loaded() else { return };
    let p = PreprocessSpec { smoothing: false, ..Default::default() };
    for raw in &l.raw {
        let t = prepare(raw, &p);
        for axis in 0..3 {
            let mean: f64 = (0..TAXELS).map(|k| raw.tactile[k * 3 + axis] as f64).sum::<f64>() / TAXELS as f64;
            let first = &t.frame(0)[axis * TAXELS..(axis + 1) * TAXELS];
            assert!(first.iter().all(|&v| v as f64 == mean.trunc()), "{} axis {axis}", raw.name);
        }
    }
}

#[test]
fn marker_missing_fraction() {
    let Some(l) = loaded() else { return };
    let frames: usize = l.raw.iter().map(|t| t.marker_z.len()).sum();
    let missing: usize = l.raw.iter().map(|t| t.marker_z.iter().filter(|z| z.is_none()).count()).sum();
    let fraction = missing as f64 / frames as f64;
    assert!((0.07..0.11).contains(&fraction), "marker 1 missing in {fraction:.3} of frames");
    assert!(l.raw.iter().flat_map(|t| &t.marker_z).flatten().all(|&z| z != 10.0));
}

#[test]
fn hash_without_parsing_matches() {
    let Some(l) = loaded() else { return };
    let t = Instant::now();
    let hash = hash_flat(&l.dir, 1).expect("hash");
    eprintln!("hashed the flat dataset in {:.3} s", t.elapsed().as_secs_f64());
    assert_eq!(hash, l.hash);
    assert_eq!(hash.len(), 64);
    assert_ne!(hash_flat(&l.dir, 2).expect("hash sensor 2"), hash);
}

#[test]
fn cache_miss_hit_and_corrupt() {
    let Some(l) = loaded() else { return };
    let cache = tempfile::tempdir().expect("tempdir");
    let data = DataSpec { path: Some(l.dir.clone()), cache_dir: cache.path().into(), ..Default::default() };
    let pre = PreprocessSpec::default();
    let t = Instant::now();
    let miss = load_dataset(&data, &pre).expect("miss");
    eprintln!("cache miss (hash + parse + prepare + write) {:.3} s", t.elapsed().as_secs_f64());
    let t = Instant::now();
    let hit = load_dataset(&data, &pre).expect("hit");
    eprintln!("cache hit (hash + read) {:.3} s", t.elapsed().as_secs_f64());
    assert_eq!(hit, miss);
    assert_eq!(miss.hash, l.hash);
    assert_eq!(miss.alignment_notes(), l.notes, "the per-trial lines come from the trials");
    assert!(miss.notes.is_empty(), "{:?}", miss.notes);
    let expect: Vec<_> = l.raw.iter().map(|r| prepare(r, &pre)).collect();
    assert_eq!(hit.trials, expect);

    let files: Vec<_> = std::fs::read_dir(cache.path()).expect("ls").map(|e| e.expect("entry").path()).collect();
    assert_eq!(files.len(), 1, "one cache file, no temporary left: {files:?}");
    let mut bytes = std::fs::read(&files[0]).expect("read cache");
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&files[0], &bytes).expect("corrupt the cache");
    let rebuilt = load_dataset(&data, &pre).expect("corrupt cache is rebuilt");
    assert_eq!(rebuilt.trials, miss.trials);
    assert!(rebuilt.notes.iter().any(|n| n.contains("corrupt cache")), "{:?}", rebuilt.notes);
    assert_eq!(load_dataset(&data, &pre).expect("hit again"), miss);

    // Other options that change trials key another file.
    let unsmoothed = PreprocessSpec { smoothing: false, ..Default::default() };
    let other = load_dataset(&data, &unsmoothed).expect("other key");
    assert_eq!(other.trials.iter().map(|t| t.len()).sum::<usize>(), 52_645);
    assert_eq!(std::fs::read_dir(cache.path()).expect("ls").count(), 2);
}

#[test]
fn the_real_off_by_one_fits_the_default_bound_in_one_line() {
    let Some(l) = loaded() else { return };
    let cache = tempfile::tempdir().expect("tempdir");
    let spec = DataSpec { path: Some(l.dir.clone()), cache_dir: cache.path().into(), ..Default::default() };
    let ds = load_dataset(&spec, &PreprocessSpec::default()).expect("loads under the default bound");
    assert_eq!(ds.alignment_counts(), (19, 19));
    assert_eq!(
        ds.load_messages(false),
        vec!["19 trials aligned by dropping ≤ 1 row; `data inspect` (or -v) lists them".to_string()]
    );
    assert_eq!(ds.load_messages(true).len(), 20, "the summary and one line per trial");
    let e =
        tactile_bench::data::flat::load_flat_aligned(&l.dir, 1, 0).expect_err("a bound of 0 refuses the off-by-one");
    assert!(format!("{e:#}").contains("differ by 1 rows"), "{e:#}");
}
