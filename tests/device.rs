//! `device: cpu | cuda:N`: CPU runs, a malformed device and (in a build without the `cuda`
//! feature) a GPU are spec errors naming the field.

mod common;

use tactile_bench::models::Registry;
use tactile_bench::runner::{run, RunOptions};

fn spec(root: &std::path::Path, device: &str) -> std::path::PathBuf {
    let yaml = format!(
        "name: dev\ndevice: {device}\n{}models: [{{name: persistence}}]\nevaluation: {{ ssim: false }}\nslip: {{ enabled: false }}\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(root),
        root.join("results").display()
    );
    common::write_spec(root, &yaml)
}

#[test]
fn the_device_field_is_validated() {
    let tmp = tempfile::tempdir().unwrap();
    let registry = Registry::builtin();
    let out = run(&spec(tmp.path(), "cpu"), &registry, &RunOptions::default()).unwrap();
    assert!(out.tables.contains("Persistence"));
    let err = run(&spec(tmp.path(), "gpu0"), &registry, &RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("device: must be cpu or cuda:N (e.g. cuda:0), got \"gpu0\""), "{err}");
    let err = run(&spec(tmp.path(), "cuda:x"), &registry, &RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("device: must be cpu or cuda:N"), "{err}");
    if !cfg!(feature = "cuda") {
        let err = run(&spec(tmp.path(), "cuda:0"), &registry, &RunOptions::default()).unwrap_err().to_string();
        assert!(err.contains("device: cuda:0 needs a build with the `cuda` feature"), "{err}");
    }
}
