//! Captions compare with the study's numbers only on the study's dataset.

mod common;

use std::path::Path;
use tactile_bench::models::Registry;
use tactile_bench::report::{build_tables, load_results};

fn table5_caption(dir: &Path) -> String {
    build_tables(&load_results(dir).unwrap()).into_iter().find(|t| t.id == "5").expect("table 5").caption
}

#[test]
fn the_study_slip_fraction_is_compared_on_the_study_data_only() {
    let quick = table5_caption(&Path::new(env!("CARGO_MANIFEST_DIR")).join("results/quick"));
    assert!(quick.contains("Slip labels: 10.4 % of train frames (the study reports 10.5 %)."), "{quick}");

    let tmp = tempfile::tempdir().unwrap();
    let yaml = format!(
        "name: captions\n{}models:\n  - name: persistence\nslip: {{ forest: {{ trees: 5 }}, horizons: [5] }}\noutput: {{ dir: {}, formats: [markdown] }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = tactile_bench::runner::run(&spec, &Registry::builtin(), &Default::default()).unwrap();
    let synthetic = table5_caption(&out.dir);
    assert!(synthetic.contains("% of train frames.") && !synthetic.contains("the study reports"), "{synthetic}");
}
