//! The study's checkpoints as its authors' trainers save them load through `checkpoint:`
//! and predict as PyTorch does with them. The fixtures in `tests/fixtures/authors/` are made
//! by its `make_fixtures.py` with PyTorch (whole modules with the authors' class and
//! attribute names and forward passes, saved from "cuda:0"; SVG's dict of modules; a
//! Chainer-style npz) with PyTorch's predictions on two windows; these tests need no Python.
//!
//! Both sides start from the same taxel windows. PyTorch gets the authors' images (their
//! resize, `np.rot90` and permute (1, 0, 4, 3, 2)); tactile-bench builds its own from the
//! taxels, so the image models match only under `conventions: authors`, which feeds them the
//! authors' orientation and gives their predictions back in ours (the fixture's expected
//! images are brought back by undoing the authors' pipeline, not by our mirroring).
//! CDNA's fixture is made by `make_cdna_fixture.py` with Chainer from the authors' class,
//! saved as their trainer saves it, on frames built as their formatter builds them (rotated).

mod common;

use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tactile_bench::data::image::mirror_width;
use tactile_bench::data::image::taxels_to_image;
use tactile_bench::models::svg::Svg;
use tactile_bench::models::torch_import::{load_state_dict, read_checkpoint};
use tactile_bench::models::{Batch, Conventions, Mode, Model, ModelConfig, Registry};
use tactile_bench::record::{ResultRecord, Training};
use tactile_bench::runner::{run, RunOptions};

const CONTEXT: usize = 3;
const HORIZON: usize = 2;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/authors").join(name)
}

/// The window and PyTorch's predictions, by name.
fn expected() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture("expected.safetensors"), &Device::Cpu).unwrap()
}

fn config(options: &str, seed: u64, conventions: Conventions) -> ModelConfig {
    ModelConfig {
        context: CONTEXT,
        horizon: HORIZON,
        seed,
        options: serde_yaml_ng::from_str(options).unwrap(),
        conventions,
        ..ModelConfig::study()
    }
}

fn build_in(name: &str, options: &str, seed: u64, conventions: Conventions) -> Box<dyn Model> {
    Registry::builtin().build(name, &config(options, seed, conventions)).unwrap()
}

fn build(name: &str, options: &str, seed: u64) -> Box<dyn Model> {
    build_in(name, options, seed, Conventions::Harness)
}

/// The fixture's window as tactile-bench builds it: its taxels, or its 32×32 images made
/// from them (`images`) in the harness's orientation.
fn batch(frames: &str) -> Batch {
    let e = expected();
    let taxels = e["taxels"].clone();
    let frames = match frames {
        "taxels" => taxels,
        "images" => common::images_of(&taxels, 32),
        other => panic!("no frames {other}"),
    };
    Batch { frames, poses: e["poses"].clone(), context: CONTEXT, horizon: HORIZON }
}

/// The largest difference between `a` and `b` relative to `b`'s largest magnitude.
fn relative_difference(a: &Tensor, b: &Tensor) -> f32 {
    let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
    a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max) / scale
}

/// Every value of `got` within 1e-5 of `want`'s largest magnitude.
fn assert_close(got: &Tensor, want: &Tensor, what: &str) {
    assert_eq!(got.dims(), want.dims(), "{what}: shapes");
    let g: Vec<f32> = got.flatten_all().unwrap().to_vec1().unwrap();
    let w: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
    let scale = w.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = g.iter().zip(&w).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(worst <= 1e-5 * scale, "{what}: largest difference {worst:e} against values up to {scale}");
}

/// Loads `file` into a fresh `model` in the authors' conventions, checks it predicts
/// PyTorch's `key` on the window's `frames`, and returns what the import ignored.
fn loads_and_predicts(model: &str, options: &str, file: &str, frames: &str, key: &str) -> Vec<String> {
    let m = build_in(model, options, 1, Conventions::Authors);
    let before = m.forward(&batch(frames), Mode::Eval).unwrap();
    let imported = load_state_dict(m.as_ref(), &fixture(file)).unwrap();
    assert!(imported.layout.starts_with("a whole module (__main__."), "{}", imported.layout);
    let got = m.forward(&batch(frames), Mode::Eval).unwrap();
    assert!(before.sub(&got).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 1e-3);
    assert_close(&got, &expected()[key], model);
    imported.ignored
}

#[test]
fn mlp_saved_whole_by_its_trainer_predicts_as_pytorch() {
    assert!(loads_and_predicts("mlp", "{}", "mlp.pt", "taxels", "mlp").is_empty());
}

#[test]
fn mlp_ac_saved_whole_by_its_trainer_predicts_as_pytorch() {
    assert!(loads_and_predicts("mlp_ac", "{}", "mlp_ac.pt", "taxels", "mlp_ac").is_empty());
}

#[test]
fn actp_saved_whole_from_the_gpu_predicts_as_pytorch_on_the_cpu() {
    assert!(loads_and_predicts("actp", "hidden: 8", "actp.pt", "taxels", "actp").is_empty());
}

#[test]
fn actvp_as_the_authors_class_predicts_as_pytorch_on_their_images() {
    assert!(loads_and_predicts("actvp", "{}", "actvp.pt", "images", "actvp").is_empty());
    let actvp = build_in("actvp", "{}", 1, Conventions::Authors);
    assert_eq!(actvp.info().parameters, 50_124);
    assert_eq!(build("actvp", "{}", 1).info().parameters, 66_123);
    // In the harness's conventions ACTVP is STUDY's, with two output convolutions.
    let err = load_state_dict(build("actvp", "{}", 1).as_ref(), &fixture("actvp.pt")).unwrap_err().to_string();
    assert!(err.contains("does not fit model actvp: missing conv2.bias, conv2.weight"), "{err}");
}

#[test]
fn pmn_loads_without_its_unused_encoder_and_predicts_as_pytorch() {
    let ignored = loads_and_predicts("pmn", "{}", "pmn.pt", "images", "pmn");
    assert_eq!(ignored, ["encoder.0.bias", "encoder.0.weight", "encoder.3.bias", "encoder.3.weight"]);
}

#[test]
fn the_authors_weights_in_the_harness_orientation_predict_otherwise() {
    // The same file and window in the harness's conventions: their images are ours mirrored,
    // so the predictions differ (and mirroring those would not give PyTorch's either).
    let e = expected();
    let pmn = build("pmn", "{}", 1);
    load_state_dict(pmn.as_ref(), &fixture("pmn.pt")).unwrap();
    let got = pmn.forward(&batch("images"), Mode::Eval).unwrap();
    assert!(relative_difference(&got, &e["pmn"]) > 1e-3);
    // PyTorch's own layout of its predictions is the harness's mirrored.
    assert!(relative_difference(&mirror_width(&e["pmn_authors"]).unwrap(), &e["pmn"]) < 1e-6);
}

#[test]
fn pmn_ac_and_pmn_ac_na_load_the_same_authors_class_and_predict_as_pytorch() {
    for (model, key) in [("pmn_ac", "pmn_ac"), ("pmn_ac_na", "pmn_ac_na")] {
        let ignored = loads_and_predicts(model, "{}", "pmn_ac.pt", "images", key);
        assert_eq!(ignored.len(), 4, "{model}: {ignored:?}");
        assert!(ignored.iter().all(|n| n.starts_with("encoder.")), "{model}: {ignored:?}");
    }
}

#[test]
fn svgs_dict_of_modules_reads_as_one_model_under_svgs_parameter_names() {
    let ckpt = read_checkpoint(&fixture("svg_small.pt")).unwrap();
    assert_eq!(ckpt.layout, "a dict of modules (encoder, decoder, frame_predictor, posterior, prior)");
    assert_eq!(ckpt.settings, ["features"]);
    // The names are those of tactile-bench's SVG plus batch norm's counters; the shapes are
    // the fixture's shrunk ones, so the import names only shape differences.
    let svg = build("svg", "{}", 1);
    let names: Vec<String> = svg.varmap().unwrap().data().lock().unwrap().keys().cloned().collect();
    let counters: Vec<&String> = ckpt.tensors.keys().filter(|k| k.ends_with(".num_batches_tracked")).collect();
    assert_eq!(counters.len(), 7, "{counters:?}");
    let mut file_names: Vec<&String> = ckpt.tensors.keys().filter(|k| !k.ends_with(".num_batches_tracked")).collect();
    let mut model_names: Vec<&String> = names.iter().collect();
    file_names.sort();
    model_names.sort();
    assert_eq!(file_names, model_names);
    let err = load_state_dict(svg.as_ref(), &fixture("svg_small.pt")).unwrap_err().to_string();
    assert!(err.contains("shapes differ for") && err.contains("decoder.upc1.0.weight: the model has"), "{err}");
    assert!(!err.contains("missing") && !err.contains("unexpected"), "{err}");
}

/// SVG at the fixture's sizes (nf 4, g 8, z 2, LSTMs 8).
const SMALL_SVG: &str = "{ nf: 4, g_dim: 8, z_dim: 2, rnn_size: 8 }";

#[test]
fn svg_in_the_authors_conventions_predicts_as_their_test_code_at_a_fixed_noise_draw() {
    // Their tester: batch norm on the batch's statistics, the windows padded with zero windows
    // to 16, [p_0, p_i], z from the prior with the fixture's noise; their images.
    let e = expected();
    let svg = Svg::new(&config(SMALL_SVG, 1, Conventions::Authors)).unwrap();
    let imported = load_state_dict(&svg, &fixture("svg_small.pt")).unwrap();
    assert_eq!(imported.ignored.len(), 7, "batch norm's counters: {:?}", imported.ignored);
    let images = batch("images");
    let theirs = Batch { frames: mirror_width(&images.frames).unwrap(), ..images };
    let got = mirror_width(&svg.forward_with_noise(&theirs, Mode::Eval, &e["svg_eps"]).unwrap()).unwrap();
    assert_close(&got, &e["svg"], "svg");
    // Without the zero windows their batch statistics are not ours.
    let eps = e["svg_eps"].narrow(1, 0, 2).unwrap();
    let harness = Svg::new(&config(
        &SMALL_SVG.replace(" }", ", batch_norm_at_test: batch, action: current }"),
        1,
        Conventions::Harness,
    ))
    .unwrap();
    load_state_dict(&harness, &fixture("svg_small.pt")).unwrap();
    let unpadded = mirror_width(&harness.forward_with_noise(&theirs, Mode::Eval, &eps).unwrap()).unwrap();
    assert!(relative_difference(&unpadded, &e["svg"]) > 1e-3);
    // Options that contradict the authors' conventions are refused.
    for (option, says) in [("batch_norm_at_test: running", "never calls .eval()"), ("action: next", "input frame")] {
        let err = Svg::new(&config(&format!("{{ {option} }}"), 1, Conventions::Authors)).err().unwrap().to_string();
        assert!(err.contains(option) && err.contains(says), "{err}");
    }
}

#[test]
fn a_chainer_npz_reads_with_its_paths_as_names() {
    let ckpt = read_checkpoint(&fixture("cdna_chainer.npz")).unwrap();
    let names: Vec<&str> = ckpt.tensors.keys().map(|k| k.as_str()).collect();
    assert_eq!(names, ["enc0.W", "enc0.b", "fc_stp.W", "lstm1.lateral.W"]);
    assert_eq!(ckpt.tensors["enc0.b"].to_vec1::<f32>().unwrap(), [0., 1., 2., 3.]);
    assert_eq!(ckpt.tensors["fc_stp.W"].dims(), [6, 5]);
    // Its names are Chainer's, which the harness's CDNA layout does not take (the authors' does:
    // see the tests below).
    let err = load_state_dict(build("cdna", "{ image_size: 16 }", 1).as_ref(), &fixture("cdna_chainer.npz"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("cdna_chainer.npz") && err.contains("unexpected enc0.W"), "{err}");
}

/// CDNA in the authors' layout (context 3, horizon 2, 64×64 images).
/// The window of CDNA's Chainer fixture with frames built by our image code from its taxels,
/// and the fixture's expected values.
fn cdna_window() -> (Batch, HashMap<String, Tensor>) {
    let e = candle_core::safetensors::load(fixture("cdna_authors_expected.safetensors"), &Device::Cpu).unwrap();
    let (taxels, poses) = (&e["taxels"], &e["poses"]);
    let (b, t, _) = taxels.dims3().unwrap();
    let mut frames = vec![0f32; b * t * 3 * 64 * 64];
    let values: Vec<f32> = taxels.flatten_all().unwrap().to_vec1().unwrap();
    for (frame, out) in values.chunks(48).zip(frames.chunks_mut(3 * 64 * 64)) {
        taxels_to_image(frame, 64, out);
    }
    let frames = Tensor::from_vec(frames, (b, t, 3, 64, 64), &Device::Cpu).unwrap();
    let batch = Batch { frames, poses: poses.clone(), context: CONTEXT, horizon: HORIZON };
    (batch, e)
}

fn authors_cdna(seed: u64) -> Box<dyn Model> {
    let cfg = ModelConfig {
        context: CONTEXT,
        horizon: HORIZON,
        seed,
        conventions: Conventions::Authors,
        ..ModelConfig::study()
    };
    Registry::builtin().build("cdna", &cfg).unwrap()
}

#[test]
fn the_authors_cdna_layout_has_their_classs_7_901_430_parameters() {
    let cfg = ModelConfig { conventions: Conventions::Authors, ..ModelConfig::study() };
    let cdna = Registry::builtin().build("cdna", &cfg).unwrap();
    assert_eq!(cdna.info().parameters, 7_901_430);
    let harness = Registry::builtin().build("cdna", &ModelConfig::study()).unwrap();
    assert_eq!(harness.info().parameters, 7_001_334);
}

#[test]
fn the_authors_cdna_saved_by_chainer_loads_and_predicts_as_chainer() {
    // make_cdna_fixture.py: the authors' Chainer class, saved with serializers.save_npz, and
    // its test-mode predictions on frames built by their formatter (cv2 + np.rot90), turned
    // back to our orientation. Here the frames are built by ours from the same taxels.
    let (batch, e) = cdna_window();
    let cdna = authors_cdna(1);
    let before = cdna.forward(&batch, Mode::Eval).unwrap();
    let imported = load_state_dict(cdna.as_ref(), &fixture("cdna_authors.npz")).unwrap();
    assert_eq!(imported.layout, "a numpy npz (Chainer's save_npz)");
    assert!(imported.ignored.is_empty(), "{:?}", imported.ignored);
    let got = cdna.forward(&batch, Mode::Eval).unwrap();
    assert!(before.sub(&got).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 1e-3);
    assert_close(&got, &e["cdna"], "cdna (authors)");
}

#[test]
fn the_authors_cdna_file_does_not_fit_the_harness_layout() {
    let harness = build("cdna", "{}", 1);
    let err = load_state_dict(harness.as_ref(), &fixture("cdna_authors.npz")).unwrap_err().to_string();
    assert!(
        err.contains("cdna_authors.npz") && err.contains("unexpected current_state.W, current_state.b, enc0.W"),
        "{err}"
    );
}

#[test]
fn a_truncated_file_is_refused_naming_it_and_the_model_is_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixture("mlp.pt")).unwrap();
    let model = build("mlp", "{}", 1);
    let before = model.forward(&batch("taxels"), Mode::Eval).unwrap().to_vec3::<f32>().unwrap();
    for keep in [bytes.len() / 2, bytes.len() - 30] {
        let path = dir.path().join(format!("mlp-{keep}.pt"));
        std::fs::write(&path, &bytes[..keep]).unwrap();
        let err = format!("{:#}", load_state_dict(model.as_ref(), &path).unwrap_err());
        assert!(err.contains(&path.display().to_string()) && err.contains("zip"), "{err}");
    }
    // A storage cut short inside an intact zip: the entry is named.
    let path = dir.path().join("short-storage.pt");
    rewrite_zip(
        &fixture("mlp.pt"),
        &path,
        |name, data| if name.ends_with("data/0") { data[..8].to_vec() } else { data },
    );
    let err = format!("{:#}", load_state_dict(model.as_ref(), &path).unwrap_err());
    assert!(err.contains("short-storage.pt") && err.contains("entry fc1.") && err.contains("truncated"), "{err}");
    assert_eq!(model.forward(&batch("taxels"), Mode::Eval).unwrap().to_vec3::<f32>().unwrap(), before);
}

/// Copies the zip at `from` to `to`, each entry's data through `edit` (stored, uncompressed).
fn rewrite_zip(from: &Path, to: &Path, edit: impl Fn(&str, Vec<u8>) -> Vec<u8>) {
    use std::io::{Read, Write};
    let mut src = zip::ZipArchive::new(std::fs::File::open(from).unwrap()).unwrap();
    let mut dst = zip::ZipWriter::new(std::fs::File::create(to).unwrap());
    let options = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for i in 0..src.len() {
        let mut f = src.by_index(i).unwrap();
        let name = f.name().unwrap().to_string();
        let mut data = Vec::new();
        f.read_to_end(&mut data).unwrap();
        dst.start_file(name.as_str(), options).unwrap();
        dst.write_all(&edit(&name, data)).unwrap();
    }
    dst.finish().unwrap();
}

#[test]
fn a_file_that_holds_something_else_is_refused_naming_what_it_holds() {
    let mlp = build("mlp", "{}", 1);
    let err = format!("{:#}", load_state_dict(mlp.as_ref(), &fixture("foreign.pt")).unwrap_err());
    assert!(err.contains("foreign.pt") && err.contains("no tensor or module (keys: epoch, note)"), "{err}");
    // Another model's whole module: the names that do not fit are listed.
    let err = load_state_dict(mlp.as_ref(), &fixture("actp.pt")).unwrap_err().to_string();
    assert!(err.contains("actp.pt (a whole module (__main__.ACTP)) does not fit model mlp"), "{err}");
    assert!(err.contains("missing none; unexpected fc2.bias, fc2.weight, lstm1."), "{err}");
    assert!(err.contains("lstm1.weight_ih_l0"), "{err}");
}

#[test]
fn a_pickled_function_call_is_read_as_data_and_never_run() {
    let marker = Path::new("/tmp/tactile-bench-pickle-was-run");
    let _ = std::fs::remove_file(marker);
    let err = format!("{:#}", load_state_dict(build("mlp", "{}", 1).as_ref(), &fixture("not_code.pt")).unwrap_err());
    assert!(err.contains("not_code.pt") && err.contains("an object of class posix.system"), "{err}");
    assert!(!marker.exists(), "the pickle's os.system call ran");
}

#[test]
fn wrong_shapes_are_refused_naming_each_entry() {
    // The fixture's MLP is for context 3, horizon 2; the study's is 10 + 10.
    let study = Registry::builtin().build("mlp", &ModelConfig::study()).unwrap();
    let err = load_state_dict(study.as_ref(), &fixture("mlp.pt")).unwrap_err().to_string();
    assert!(err.contains("mlp.pt (a whole module (__main__.simple_MLP)) does not fit model mlp"), "{err}");
    assert!(err.contains("fc1.weight: the model has [480, 480], the file [96, 144]"), "{err}");
}

#[test]
fn only_the_known_unused_entries_are_ignored() {
    let dir = tempfile::tempdir().unwrap();
    let pmn = build("pmn", "{}", 1);
    let mut tensors: HashMap<String, Tensor> =
        pmn.varmap().unwrap().data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    let zeros = |shape: &[usize]| Tensor::zeros(shape, candle_core::DType::F32, &Device::Cpu).unwrap();
    tensors.insert("encoder.0.weight".into(), zeros(&[16, 1, 3, 3]));
    tensors.insert("encoder.0.bias".into(), zeros(&[16]));
    let save = |name: &str, tensors: &HashMap<String, Tensor>| {
        let path = dir.path().join(name);
        candle_core::safetensors::save(tensors, &path).unwrap();
        path
    };
    let ok = save("known.safetensors", &tensors);
    assert_eq!(load_state_dict(pmn.as_ref(), &ok).unwrap().ignored, ["encoder.0.bias", "encoder.0.weight"]);

    let mut extra = tensors.clone();
    extra.insert("encoder.6.weight".into(), zeros(&[2]));
    let err = load_state_dict(pmn.as_ref(), &save("extra.safetensors", &extra)).unwrap_err().to_string();
    assert!(err.contains("extra.safetensors") && err.contains("missing none; unexpected encoder.6.weight"), "{err}");

    let mut wrong = tensors.clone();
    wrong.insert("encoder.0.bias".into(), zeros(&[8]));
    let err = load_state_dict(pmn.as_ref(), &save("wrong.safetensors", &wrong)).unwrap_err().to_string();
    assert!(err.contains("encoder.0.bias: the authors' unused entry has [16], the file [8]"), "{err}");

    // PMN's encoder is PMN's own: another model does not take it.
    let mlp = build("mlp", "{}", 1);
    let mut mlp_tensors: HashMap<String, Tensor> =
        [("fc1.weight", vec![96, 144]), ("fc1.bias", vec![96]), ("encoder.0.bias", vec![16])]
            .into_iter()
            .map(|(k, s)| (k.to_string(), zeros(s.as_slice())))
            .collect();
    let err = load_state_dict(mlp.as_ref(), &save("mlp.safetensors", &mlp_tensors)).unwrap_err().to_string();
    assert!(err.contains("unexpected encoder.0.bias"), "{err}");
    // A batch-norm counter without a batch norm is unexpected too.
    mlp_tensors.remove("encoder.0.bias");
    mlp_tensors.insert("bn.num_batches_tracked".into(), Tensor::new(3i64, &Device::Cpu).unwrap());
    let err = load_state_dict(mlp.as_ref(), &save("counter.safetensors", &mlp_tensors)).unwrap_err().to_string();
    assert!(err.contains("unexpected bn.num_batches_tracked"), "{err}");
}

/// A synthetic-data spec scoring `model` (context 3, horizon 2) with `checkpoint`, the
/// model entry's further YAML keys `more` (`, key: value` each).
fn spec_with_checkpoint(root: &Path, model: &str, checkpoint: &Path, more: &str) -> PathBuf {
    let yaml = format!(
        "name: authors\n{}preprocess: {{ scaler_fit: train, stride: 4, context: {CONTEXT}, horizon: {HORIZON} }}\n\
         models:\n  - {{ name: {model}, checkpoint: {}{more} }}\n\
         evaluation: {{ table_steps: [1, 2], test_stride: 4 }}\nslip: {{ horizons: [2], forest: {{ trees: 5 }} }}\n\
         output: {{ dir: {} }}\n",
        common::synthetic_data_yaml(root),
        checkpoint.display(),
        root.join("results").display()
    );
    common::write_spec(root, &yaml)
}

#[test]
fn a_run_in_the_authors_conventions_records_them_and_the_ignored_entries_of_their_pmn() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = spec_with_checkpoint(tmp.path(), "pmn", &fixture("pmn.pt"), ", conventions: authors");
    let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
    let rec = ResultRecord::read(&out.dir.join("records/pmn-seed42.json")).unwrap();
    assert_eq!(rec.provenance.conventions, Conventions::Authors);
    let Some(Training::Imported { checkpoint, ignored }) = rec.training else {
        panic!("a checkpoint is recorded: {:?}", rec.training)
    };
    assert!(checkpoint.ends_with("pmn.pt"), "{checkpoint:?}");
    assert_eq!(ignored, ["encoder.0.bias", "encoder.0.weight", "encoder.3.bias", "encoder.3.weight"]);
    // The harness's conventions, the default, are left out of the record.
    let json = std::fs::read_to_string(out.dir.join("records/pmn-seed42.json")).unwrap();
    assert!(json.contains("\"conventions\": \"authors\""), "{json}");
}

#[test]
fn the_authors_svg_actvp_and_cdna_score_in_a_run_in_their_conventions() {
    let tmp = tempfile::tempdir().unwrap();
    for (model, file, more) in [
        ("svg", "svg_small.pt", format!(", conventions: authors, options: {SMALL_SVG}")),
        ("actvp", "actvp.pt", ", conventions: authors".to_string()),
        ("cdna", "cdna_authors.npz", ", conventions: authors".to_string()),
    ] {
        let root = tmp.path().join(model);
        std::fs::create_dir_all(&root).unwrap();
        let spec = spec_with_checkpoint(&root, model, &fixture(file), &more);
        let out = run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap();
        let rec = ResultRecord::read(&out.dir.join(format!("records/{model}-seed42.json"))).unwrap();
        assert_eq!(rec.provenance.conventions, Conventions::Authors, "{model}");
        assert!(rec.trials.iter().all(|t| t.taxels.mae.iter().all(|v| v.is_finite())), "{model}");
        if model == "cdna" {
            cdna_exports_as_chainer_saves_it(&out.dir, &root.join("exported"));
        }
    }
}

/// `export` of the authors' CDNA cell writes `<cell>.npz` as Chainer's `save_npz` does; read
/// back, it predicts what the fixture does bit for bit. With `TACTILE_EXPORT_CHECK=DIR` the
/// file is kept as `DIR/cdna.npz`, for `tests/fixtures/authors/check_export_chainer.py`,
/// which loads it into the authors' Chainer class.
fn cdna_exports_as_chainer_saves_it(results: &Path, out: &Path) {
    let files =
        tactile_bench::export::export(results, Some("cdna"), &Registry::builtin(), out, Conventions::Authors).unwrap();
    assert!(files[0].ends_with("cdna-seed42.npz") && files[1].ends_with("cdna-seed42.safetensors"), "{files:?}");
    let (batch, _) = cdna_window();
    let (fixture_model, exported) = (authors_cdna(1), authors_cdna(2));
    load_state_dict(fixture_model.as_ref(), &fixture("cdna_authors.npz")).unwrap();
    let imported = load_state_dict(exported.as_ref(), &files[0]).unwrap();
    assert_eq!(imported.layout, "a numpy npz (Chainer's save_npz)");
    let values =
        |m: &dyn Model| m.forward(&batch, Mode::Eval).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(values(exported.as_ref()) == values(fixture_model.as_ref()), "the exported npz predicts otherwise");
    if let Some(dir) = std::env::var_os("TACTILE_EXPORT_CHECK") {
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(&files[0], Path::new(&dir).join("cdna.npz")).unwrap();
    }
    // In the harness's layout CDNA has no form in the authors' conventions: the error says why.
    let harness = build("cdna", "{}", 1);
    let named = tactile_bench::train::checkpoint::named_weights(harness.varmap().unwrap());
    let err = harness.authors_weights(named).unwrap_err().to_string();
    assert!(err.contains("cannot compute") && err.contains("conventions: authors"), "{err}");
}

#[test]
fn the_authors_conventions_are_refused_for_a_model_they_never_wrote_and_for_a_residual_one() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = spec_with_checkpoint(tmp.path(), "ridge", &fixture("mlp.pt"), ", conventions: authors");
    let err = format!("{:#}", run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap_err());
    assert!(err.contains("models[0].conventions") && err.contains("\"ridge\" is not one of the study's"), "{err}");
    let spec = spec_with_checkpoint(
        tmp.path(),
        "mlp",
        &fixture("mlp.pt"),
        ", conventions: authors, options: { residual: true }",
    );
    let err = format!("{:#}", run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap_err());
    assert!(err.contains("models[0].conventions") && err.contains("not residual"), "{err}");
}

#[test]
fn a_run_with_a_damaged_checkpoint_fails_naming_it_and_writes_no_record() {
    let tmp = tempfile::tempdir().unwrap();
    let damaged = tmp.path().join("damaged.pt");
    let bytes = std::fs::read(fixture("mlp.pt")).unwrap();
    std::fs::write(&damaged, &bytes[..bytes.len() / 3]).unwrap();
    let spec = spec_with_checkpoint(tmp.path(), "mlp", &damaged, "");
    let err = format!("{:#}", run(&spec, &Registry::builtin(), &RunOptions::default()).unwrap_err());
    assert!(err.contains("damaged.pt") && err.contains("not a readable zip archive"), "{err}");
    let written = files_under(tmp.path());
    assert!(!written.iter().any(|f| f.ends_with("mlp-seed42.json") || f.ends_with("tables.txt")), "{written:?}");
}

/// Every file under `dir`, recursively.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        if path.is_dir() {
            out.extend(files_under(&path));
        } else {
            out.push(path);
        }
    }
    out
}

#[test]
fn every_study_model_takes_the_authors_conventions_and_a_misspelt_value_is_named() {
    use tactile_bench::spec::{parse_spec, validate, STUDY_MODELS};
    let registry = Registry::builtin();
    let models: String = STUDY_MODELS.iter().map(|m| format!("  - {{ name: {m}, conventions: authors }}\n")).collect();
    let spec = parse_spec(&format!("name: all-authors\nmodels:\n{models}"), "all.yaml").unwrap();
    assert!(spec.models.iter().all(|m| !m.conventions.is_harness()));
    validate(&spec, &registry.names(), "all.yaml").unwrap();
    let err = parse_spec("name: x\nmodels:\n  - { name: pmn, conventions: author }\n", "x.yaml").unwrap_err();
    let err = format!("{err}");
    assert!(err.contains("models[0].conventions") && err.contains("authors"), "{err}");
}
