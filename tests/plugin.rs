//! Models defined outside the crate (the `custom_model` example: a taxel and an image model,
//! written with the plugin prelude alone) register, train and fill the tables through the
//! same runner.

mod common;

#[path = "../examples/custom_model/correction.rs"]
mod correction;
#[path = "../examples/custom_model/early_fusion.rs"]
mod early_fusion;

use tactile_bench::models::{ModelConfig, Registry};
use tactile_bench::record::ResultRecord;
use tactile_bench::runner::{run, RunOptions};

#[test]
fn an_outside_model_runs_from_yaml_through_train_eval_and_tables() {
    let tmp = tempfile::tempdir().unwrap();
    let mut registry = Registry::builtin();
    registry.register("correction", |cfg| Ok(Box::new(correction::Correction::new(cfg)?)));
    let yaml = format!(
        "name: plugin\n{}models: [{{name: persistence}}, {{name: correction, training: {{epochs: 2}}}}]\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec, &registry, &RunOptions::default()).unwrap();
    let rec = ResultRecord::read(&out.dir.join("records/correction-seed42.json")).unwrap();
    assert_eq!(rec.model.parameters, (48 + 6) * 48 + 48);
    let report = rec.training.as_ref().and_then(|t| t.report()).expect("correction was trained");
    assert_eq!(report.epochs_run, 2);
    let table3 = out.tables.split("Table 3").nth(1).unwrap();
    assert!(table3.contains("Correction") && table3.contains("Persistence"), "{table3}");

    // The built-in registry alone rejects the outside model's name.
    let err = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap_err().to_string();
    assert!(err.contains("model \"correction\" is not registered"), "{err}");
}

#[test]
fn an_outside_image_model_trains_on_images_and_fills_the_tables() {
    let tmp = tempfile::tempdir().unwrap();
    let mut registry = Registry::builtin();
    registry.register("early_fusion", |cfg| Ok(Box::new(early_fusion::EarlyFusion::new(cfg)?)));
    let yaml = format!(
        "name: image-plugin\n{}models: [{{name: persistence}}, {{name: early_fusion, training: {{epochs: 1, batch_size: 8}}}}]\noutput: {{ dir: {} }}\n",
        common::synthetic_data_yaml(tmp.path()),
        tmp.path().join("results").display()
    );
    let spec = common::write_spec(tmp.path(), &yaml);
    let out = run(&spec, &registry, &RunOptions::default()).unwrap();
    let rec = ResultRecord::read(&out.dir.join("records/early_fusion-seed42.json")).unwrap();
    // PMN-AC's layers with the 12 tile planes at ConvLSTM1 instead of ConvLSTM2: the same count.
    let pmn_ac = Registry::builtin().build("pmn_ac", &ModelConfig::study()).unwrap().info().parameters;
    assert_eq!(rec.model.parameters, pmn_ac);
    assert_eq!(rec.model.representation, tactile_bench::models::Representation::Image { size: 32 });
    let report = rec.training.as_ref().and_then(|t| t.report()).expect("early_fusion was trained");
    assert_eq!(report.epochs_run, 1);
    assert!(report.train_loss.iter().all(|l| l.is_finite()), "{:?}", report.train_loss);
    for table in ["Table 1", "Table 3"] {
        let text = out.tables.split(table).nth(1).unwrap();
        assert!(text.contains("EarlyFusion"), "{table}:\n{text}");
    }
}

#[test]
fn a_model_registered_under_another_name_than_its_own_is_an_error() {
    let mut registry = Registry::builtin();
    registry.register("corr", |cfg| Ok(Box::new(correction::Correction::new(cfg)?)));
    let err = registry.build("corr", &ModelConfig::study()).err().expect("a name mismatch").to_string();
    assert!(err.contains("registered as \"corr\" calls itself \"correction\""), "{err}");
}

#[test]
fn the_outside_model_rejects_options_it_does_not_take() {
    let mut cfg = ModelConfig::study();
    cfg.options.insert("hiden".into(), 32.into());
    let err = correction::Correction::new(&cfg).err().expect("an unknown option").to_string();
    assert_eq!(err, "options of model correction: unknown option `hiden`: correction takes no options");
}
