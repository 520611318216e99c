//! The experiment spec: defaults, hashing, and errors that name the file, line and key path.

use tactile_bench::models::Registry;
use tactile_bench::spec::{parse_spec, validate, ScalerFit};

const MINIMAL: &str = "name: t\nmodels:\n  - name: persistence\n";

fn parse_err(yaml: &str) -> String {
    parse_spec(yaml, "spec.yaml").expect_err("spec must be rejected").to_string()
}

fn validate_err(yaml: &str) -> String {
    let spec = parse_spec(yaml, "spec.yaml").expect("parses");
    let errors = validate(&spec, &Registry::builtin().names(), "spec.yaml").expect_err("spec must be invalid");
    errors.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("\n")
}

#[test]
fn defaults_reproduce_the_study_windows_with_an_honest_scaler() {
    let spec = parse_spec(MINIMAL, "spec.yaml").unwrap();
    assert_eq!((spec.preprocess.context, spec.preprocess.horizon, spec.preprocess.stride), (10, 10, 1));
    assert!(spec.preprocess.smoothing && spec.preprocess.offset);
    assert_eq!(spec.preprocess.scaler_fit, ScalerFit::Train);
    assert_eq!(spec.seeds, vec![42]);
    assert!(validate(&spec, &Registry::builtin().names(), "spec.yaml").unwrap().is_empty());
}

#[test]
fn hash_ignores_spelling_but_not_values() {
    let a = parse_spec(MINIMAL, "a").unwrap();
    let b = parse_spec("models: [{name: persistence}]\nname: t\npreprocess: {context: 10}\n", "b").unwrap();
    let c = parse_spec("name: t\nmodels: [{name: persistence}]\npreprocess: {context: 9}\n", "c").unwrap();
    assert_eq!(a.hash(), b.hash());
    assert_ne!(a.hash(), c.hash());
}

#[test]
fn unknown_key_names_its_path_and_line() {
    let msg = parse_err("name: t\nmodels:\n  - name: persistence\npreprocess:\n  contxt: 10\n");
    assert!(msg.starts_with("spec.yaml: preprocess.contxt: line 5, column 3: unknown field `contxt`"), "{msg}");
    assert!(msg.contains("unknown field `contxt`"), "{msg}");
}

#[test]
fn a_misspelt_sweep_key_is_named_with_the_keys_a_grid_takes() {
    for sweep in ["{drift: [0.001]}", "[{drift_k: [0.001]}, {threshold: [0.002]}]"] {
        let msg = parse_err(&format!("{MINIMAL}slip: {{sweep: {sweep}}}\n"));
        assert!(msg.starts_with("spec.yaml: slip.sweep: "), "{msg}");
        assert!(
            msg.contains("unknown field") && msg.contains("expected one of `drift_k`, `threshold_h`, `reset_level`"),
            "{msg}"
        );
    }
}

#[test]
fn an_option_given_to_persistence_is_an_error() {
    let mut cfg = tactile_bench::models::ModelConfig::study();
    cfg.options.insert("horizn".into(), 10.into());
    let err = Registry::builtin().build("persistence", &cfg).err().expect("persistence takes no options");
    assert!(err.to_string().contains("unknown option `horizn`: persistence takes no options"), "{err}");
}

#[test]
fn wrong_type_names_its_path() {
    let msg = parse_err("name: t\nmodels:\n  - name: persistence\n  - name: x\n    training: {epochs: many}\n");
    assert!(msg.contains("models[1].training.epochs"), "{msg}");
    assert!(msg.contains("line 5"), "{msg}");
}

#[test]
fn missing_models_is_an_error() {
    let msg = parse_err("name: t\n");
    assert!(msg.contains("missing field `models`"), "{msg}");
}

#[test]
fn horizon_zero_names_the_model() {
    let msg = validate_err("name: t\nmodels:\n  - name: persistence\n  - name: persistence\n    horizon: 0\n");
    assert!(msg.contains("spec.yaml: models[1].horizon: must be >= 1, got 0"), "{msg}");
}

#[test]
fn context_zero_is_rejected() {
    let msg = validate_err("name: t\nmodels: [{name: persistence}]\npreprocess: {context: 0}\n");
    assert!(msg.contains("preprocess.context: must be >= 1, got 0"), "{msg}");
}

#[test]
fn unregistered_model_lists_the_registered_ones() {
    let msg = validate_err("name: t\nmodels: [{name: persistence}, {name: my_model}]\n");
    assert!(
        msg.contains("models[1].name: model \"my_model\" is not registered; registered models: persistence"),
        "{msg}"
    );
}

#[test]
fn study_models_missing_from_the_build_are_warnings_not_errors() {
    let mut registry = Registry::empty();
    registry.register("persistence", |cfg| Registry::builtin().build("persistence", cfg));
    let spec = parse_spec("name: t\nmodels: [{name: persistence}, {name: svg}]\n", "s").unwrap();
    // A build registering only persistence runs it and warns about the study's SVG.
    let warnings = validate(&spec, &registry.names(), "s").unwrap();
    assert_eq!(warnings.len(), 1);
    assert!(warnings[0].contains("models[1]: model \"svg\" is not registered in this build"), "{warnings:?}");
    // The built-in registry has every study model.
    assert!(validate(&spec, &Registry::builtin().names(), "s").unwrap().is_empty());
    assert_eq!(Registry::builtin().planned().count(), 0);
}

#[test]
fn every_error_is_reported_at_once() {
    let msg = validate_err(
        "name: 'bad name'\nmodels: [{name: persistence}]\nseeds: []\nevaluation: {table_steps: [1, 11]}\n",
    );
    for expected in [
        "name: must be",
        "seeds: must list",
        "evaluation.table_steps[1]: must be in 1..=10 (the shortest model horizon), got 11",
    ] {
        assert!(msg.contains(expected), "missing {expected:?} in {msg}");
    }
}

#[test]
fn a_wall_clock_budget_is_warned_about() {
    let spec = parse_spec("name: t\nmodels: [{name: mlp, training: {time_budget_s: 60}}]\n", "s").unwrap();
    let warnings = validate(&spec, &Registry::builtin().names(), "s").unwrap();
    assert!(warnings.iter().any(|w| w.contains("training.time_budget_s") && w.contains("wall-clock")), "{warnings:?}");
    let without = parse_spec("name: t\nmodels: [{name: mlp, training: {epochs: 3}}]\n", "s").unwrap();
    assert!(validate(&without, &Registry::builtin().names(), "s").unwrap().is_empty());
}
