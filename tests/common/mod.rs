//! Shared test helpers: where the data comes from, and temporary study folders.
#![allow(dead_code)]

use std::path::PathBuf;

/// The real dataset when `TACTILE_DATA` is set (it must then exist: a wrong path fails the
/// test, never skips it), else `None`: tests then use the built-in synthetic dataset.
pub fn real_data() -> Option<PathBuf> {
    let dir = PathBuf::from(std::env::var_os("TACTILE_DATA")?);
    assert!(
        dir.join("train").is_dir() && dir.join("test").is_dir(),
        "TACTILE_DATA is set to {} but that is not the flat dataset (no train/ and test/)",
        dir.display()
    );
    Some(dir)
}

/// The `data:` block of a spec on the synthetic dataset, with its cache in `root`.
pub fn synthetic_data_yaml(root: &std::path::Path) -> String {
    format!(
        "data:\n  source: synthetic\n  cache_dir: {}\n  synthetic: {{ train_trials: 4, test_trials: 4, frames: 60, seed: 3 }}\n",
        root.join("cache").display()
    )
}

/// The `data:` block of a spec on the real dataset at `dir`, with its cache in `root`.
pub fn flat_data_yaml(dir: &std::path::Path, root: &std::path::Path) -> String {
    format!("data:\n  source: flat\n  path: {}\n  cache_dir: {}\n", dir.display(), root.join("cache").display())
}

/// The folders of cell `stem` in the weight store `weights` (`<output.dir>/weights`), one
/// per training key, sorted.
pub fn weights_of(weights: &std::path::Path, stem: &str) -> Vec<PathBuf> {
    let prefix = format!("{stem}-");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(weights)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| {
            e.file_name().to_str().is_some_and(|n| {
                n.strip_prefix(&prefix).is_some_and(|key| key.len() == 16 && key.chars().all(|c| c.is_ascii_hexdigit()))
            })
        })
        .map(|e| e.path())
        .collect();
    dirs.sort();
    dirs
}

/// Writes `yaml` as `spec.yaml` in `root` and returns its path.
pub fn write_spec(root: &std::path::Path, yaml: &str) -> PathBuf {
    let path = root.join("spec.yaml");
    std::fs::write(&path, yaml).unwrap();
    path
}

/// Writes a small flat-format dataset into `root`: trials of `frames` frames of object 7
/// in `train/` and `test/` (seen) and of object 9 in `test/` (novel), in the public
/// dataset's file layout and columns.
pub fn write_fake_dataset(root: &std::path::Path, frames: usize) {
    let tactile: Vec<String> = (1..=16).flat_map(|k| ["x", "y", "z"].map(|a| format!("txl{k}_{a}"))).collect();
    let mut robot: Vec<String> = (1..=7).map(|j| format!("position_panda_joint{j}")).collect();
    robot.push("position_panda_finger".into());
    robot.extend((1..=7).map(|j| format!("velocity_panda_joint{j}")));
    robot.extend(["x", "y", "z"].map(|a| format!("ee_state_position_{a}")));
    robot.extend(["x", "y", "z", "w"].map(|a| format!("ee_state_orientation_{a}")));
    let marker: Vec<String> = (1..=2)
        .flat_map(|m| {
            let pos = ["x", "y", "z"].map(|a| format!("marker{m}_position_{a}"));
            let quat = ["x", "y", "z", "w"].map(|a| format!("marker{m}_quaternion_{a}"));
            pos.into_iter().chain(quat)
        })
        .collect();
    let trials = [
        ("train", "data_sample_2021-11-24-15-19-34", 7, 1),
        ("test", "data_sample_2021-11-25-13-00-00", 7, 1),
        ("test", "data_sample_2021-11-25-13-10-00", 9, 0),
    ];
    for (folder, name, object, seen) in trials {
        let dir = root.join(folder).join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let file = |file: &str, header: &[String], row: &dyn Fn(usize) -> String| {
            let mut text = header.join(",") + "\n";
            for i in 0..frames {
                text += &(row(i) + "\n");
            }
            std::fs::write(dir.join(file), text).unwrap();
        };
        file("xela_sensor1.csv", &tactile, &|i| {
            (0..48)
                .map(|c| format!("{:.1}", 30000.0 + 10.0 * c as f64 + (i as f64 * 0.3 + c as f64).sin() * 40.0))
                .collect::<Vec<_>>()
                .join(",")
        });
        file("robot_state.csv", &robot, &|i| {
            let mut v = vec!["0.1".to_string(); 15];
            v.extend([
                format!("{:.4}", 0.4 + 0.001 * i as f64),
                "0.0".into(),
                "0.17".into(),
                "0.0".into(),
                "1.0".into(),
                "0.0".into(),
                "0.0".into(),
            ]);
            v.join(",")
        });
        file("marker.csv", &marker, &|i| {
            format!("0.01,0.02,{:.4},0.0,0.0,0.0,1.0,10.0,10.0,10.0,10.0,10.0,10.0,10.0", 0.1 + 0.0001 * i as f64)
        });
        std::fs::write(
            dir.join("meta_data.csv"),
            format!("object_name,object_class,seen,dropped,sensor_type,frequency_hz,start_time,stop_time\n{object},box,{seen},0,xela_2fingers_noglove,41.7,2021-11-24 15:19:09.1,2021-11-24 15:19:34.6\n"),
        )
        .unwrap();
    }
}

/// A batch of `b` windows of uniform random values in [0, 1) in `model`'s representation
/// (frames `[b, c + h, ...]`, poses `[b, c + h, P]`), from `seed`.
pub fn random_batch(
    model: &dyn tactile_bench::models::Model,
    cfg: &tactile_bench::models::ModelConfig,
    b: usize,
    seed: u64,
) -> tactile_bench::models::Batch {
    use rand::{RngExt, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let t = cfg.context + cfg.horizon;
    let frame: Vec<usize> = match model.info().representation {
        tactile_bench::models::Representation::Taxels => vec![48],
        tactile_bench::models::Representation::Image { size } => vec![3, size, size],
    };
    let mut random = |dims: Vec<usize>| {
        let n = dims.iter().product();
        let values: Vec<f32> = (0..n).map(|_| rng.random_range(0f32..1.0)).collect();
        candle_core::Tensor::from_vec(values, dims, &candle_core::Device::Cpu).unwrap()
    };
    let frames = random([vec![b, t], frame].concat());
    let poses = random(vec![b, t, cfg.pose_dim]);
    tactile_bench::models::Batch { frames, poses, context: cfg.context, horizon: cfg.horizon }
}

/// The `[B, T, 3, size, size]` images tactile-bench builds from the taxel windows `taxels`
/// `[B, T, 48]` (its own orientation).
#[allow(dead_code)]
pub fn images_of(taxels: &candle_core::Tensor, size: usize) -> candle_core::Tensor {
    let (b, t, _) = taxels.dims3().unwrap();
    let values: Vec<f32> = taxels.flatten_all().unwrap().to_vec1().unwrap();
    let mut image = vec![0f32; b * t * 3 * size * size];
    for (frame, out) in values.chunks_exact(48).zip(image.chunks_exact_mut(3 * size * size)) {
        tactile_bench::data::image::taxels_to_image(frame, size, out);
    }
    candle_core::Tensor::from_vec(image, (b, t, 3, size, size), &candle_core::Device::Cpu).unwrap()
}

/// The table files (`table*`) of a results folder by name, with their bytes.
pub fn table_files(dir: &std::path::Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("table"))
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect()
}

/// Kills `child` with SIGKILL once it has made progress: waits until `progress()` differs
/// from its value at the call, then `extra` more. Returns whether the child was still running
/// when killed. Kills that follow progress, not a fixed share of a wall time, land mid-run
/// however slow or loaded the machine is.
pub fn kill_after_progress<T: PartialEq>(
    child: &mut std::process::Child,
    progress: impl Fn() -> T,
    extra: std::time::Duration,
) -> bool {
    let start = progress();
    while child.try_wait().unwrap().is_none() && progress() == start {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    std::thread::sleep(extra);
    let running = child.try_wait().unwrap().is_none();
    if running {
        child.kill().unwrap();
    }
    child.wait().unwrap();
    running
}
