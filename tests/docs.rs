//! The user documentation holds: the README stays short and its links and commands work, and
//! the spec reference (`docs/spec.md`) names every key the spec accepts and every option each
//! built-in model takes.

mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_yaml_ng::{Mapping, Value};
use tactile_bench::models::{ModelConfig, Registry};
use tactile_bench::spec::parse_spec;

const BIN: &str = env!("CARGO_BIN_EXE_tactile-bench");

/// The repository root.
fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(root().join(rel)).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

#[test]
fn the_readme_is_at_most_15_kb() {
    let size = read("README.md").len();
    assert!(size <= 15 * 1024, "README.md is {size} bytes; move detail to a page under docs/");
}

/// Every relative link `](target)` of `text`, without its `#anchor`.
fn relative_links(text: &str) -> Vec<String> {
    text.split("](")
        .skip(1)
        .filter_map(|rest| rest.split_once(')').map(|(target, _)| target))
        .filter(|t| !t.contains("://") && !t.starts_with('#') && !t.starts_with("mailto:"))
        .map(|t| t.split('#').next().unwrap().to_string())
        .collect()
}

#[test]
fn every_relative_link_of_the_readme_and_the_guides_resolves() {
    let mut pages = vec![PathBuf::from("README.md")];
    for entry in std::fs::read_dir(root().join("docs")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "md") {
            pages.push(path.strip_prefix(root()).unwrap().to_path_buf());
        }
    }
    let mut broken = Vec::new();
    for page in &pages {
        let text = std::fs::read_to_string(root().join(page)).unwrap();
        let dir = root().join(page).parent().unwrap().to_path_buf();
        for link in relative_links(&text) {
            if !dir.join(&link).exists() {
                broken.push(format!("{}: {link}", page.display()));
            }
        }
    }
    assert!(broken.is_empty(), "links to nothing:\n{}", broken.join("\n"));
}

#[test]
fn every_guide_is_listed_in_the_docs_index() {
    let index = read("docs/README.md");
    for entry in std::fs::read_dir(root().join("docs")).unwrap() {
        let name = entry.unwrap().file_name().into_string().unwrap();
        if name.ends_with(".md") && name != "README.md" {
            assert!(index.contains(&format!("]({name})")), "docs/README.md does not link {name}");
        }
    }
}

/// The command lines of the README's `sh` blocks, comments dropped.
fn readme_commands() -> Vec<String> {
    let readme = read("README.md");
    let mut commands = Vec::new();
    let mut in_sh = false;
    for line in readme.lines() {
        match line.trim() {
            "```sh" => in_sh = true,
            "```" => in_sh = false,
            l if in_sh && !l.is_empty() && !l.starts_with('#') => {
                commands.push(l.split(" #").next().unwrap().trim().to_string());
            }
            _ => {}
        }
    }
    commands
}

/// How each command the README shows is run: by [`the_readme_commands_run_as_written`], or
/// elsewhere (named). A command added to the README must be added here.
const README_COMMANDS: [(&str, &str); 8] = [
    (
        "cargo run --release -- run configs/all.yaml",
        "the study itself (days on a CPU); CI runs configs/ci.yaml through the same runner",
    ),
    ("cargo test --release", "CI's test command: this test runs inside it"),
    ("cargo run --release -- run configs/synthetic.yaml", "here"),
    ("cargo run --release -- data fetch", "tests/fetch.rs, from a local repository standing in for the public one"),
    ("cargo run --release --example custom_model -- run examples/custom_model/correction.yaml", ".ci/run, as written"),
    (
        "cargo run --release --example custom_model -- run examples/custom_model/early_fusion.yaml",
        ".ci/run, as written",
    ),
    ("cargo run --release -- compare results/quick --a actp --b persistence", "here"),
    ("cargo run --release -- run configs/all.yaml --dry-run", "here, when TACTILE_DATA is set"),
];

#[test]
fn every_readme_command_is_run_by_a_test_or_ci() {
    let shown: BTreeSet<String> = readme_commands().into_iter().collect();
    let known: BTreeSet<String> = README_COMMANDS.iter().map(|(c, _)| c.to_string()).collect();
    let unknown: Vec<_> = shown.difference(&known).collect();
    assert!(unknown.is_empty(), "README commands no test or CI step runs (add them to README_COMMANDS): {unknown:?}");
    let stale: Vec<_> = known.difference(&shown).collect();
    assert!(stale.is_empty(), "README_COMMANDS lists commands the README no longer shows: {stale:?}");
}

/// Runs `tactile-bench args` in `dir`; panics with its output when it fails.
fn run_in(dir: &Path, args: &[&str]) -> String {
    let o = Command::new(BIN).args(args).current_dir(dir).output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "`tactile-bench {}` failed:\n{out}", args.join(" "));
    out
}

/// The arguments after `cargo run --release --` of a README command.
fn args_of(command: &str) -> Vec<&str> {
    command.strip_prefix("cargo run --release -- ").unwrap().split(' ').collect()
}

#[test]
fn the_readme_commands_run_as_written() {
    let said = |c: &str| README_COMMANDS.iter().any(|(k, how)| *k == c && how.starts_with("here"));
    // The README says, in its text, how many models `list` shows.
    let names = run_in(root(), &["list"]);
    let built_in = Registry::builtin().names().len();
    let readme = read("README.md");
    let words =
        ["no", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten", "eleven", "twelve"];
    let word = |n: usize| words.get(n).map_or_else(|| n.to_string(), |w| w.to_string());
    assert!(
        readme.contains(&format!("shows all {} built in", word(built_in))),
        "the README should say `list` shows all {built_in} built-in models:\n{names}"
    );

    let compare = "cargo run --release -- compare results/quick --a actp --b persistence";
    assert!(said(compare));
    let out = run_in(root(), &args_of(compare));
    assert!(out.contains("ACTP") || out.contains("actp"), "{out}");

    // The first try writes results/synthetic/ and its index.html where it is run.
    let tmp = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(tmp.path().join("configs")).unwrap();
    std::fs::copy(root().join("configs/synthetic.yaml"), tmp.path().join("configs/synthetic.yaml")).unwrap();
    let first_try = "cargo run --release -- run configs/synthetic.yaml";
    assert!(said(first_try));
    run_in(tmp.path(), &args_of(first_try));
    assert!(tmp.path().join("results/synthetic/index.html").is_file());
    let records = std::fs::read_dir(tmp.path().join("results/synthetic/records")).unwrap();
    let models = records.filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().contains("-seed")).count();
    assert!(
        readme.contains(&format!("trains and scores {} models", word(models))),
        "the first try ran {models} models"
    );

    let dry_run = "cargo run --release -- run configs/all.yaml --dry-run";
    assert!(said(dry_run));
    if common::real_data().is_some() {
        let out = run_in(root(), &args_of(dry_run));
        assert!(out.contains("time left"), "{out}");
    }
}

/// The probe key: no spec type has a field of that name.
const PROBE: &str = "zz_probe";

/// What the spec parser says of a minimal spec with the probe key inside the mapping at
/// `path` (under `models`, its first model; a value that is no mapping becomes one);
/// `None`: it parses.
fn probe_at(path: &[String]) -> Option<String> {
    let mut spec: Mapping = serde_yaml_ng::from_str("{name: probe, models: [{name: persistence}]}").unwrap();
    let mut node = &mut spec;
    for key in path {
        let child = if key == "models" {
            &mut node.get_mut("models").and_then(Value::as_sequence_mut).unwrap()[0]
        } else {
            node.entry(key.as_str().into()).or_insert(Value::Null)
        };
        if !child.is_mapping() {
            *child = Value::Mapping(Mapping::new());
        }
        node = child.as_mapping_mut().unwrap();
    }
    node.insert(PROBE.into(), 1.into());
    parse(&spec)
}

fn parse(spec: &Mapping) -> Option<String> {
    let text = serde_yaml_ng::to_string(spec).unwrap();
    parse_spec(&text, "probe.yaml").err().map(|e| e.to_string())
}

/// The names listed after `expected` in a serde error (`one of `a`, `b``, `` `a` ``).
fn expected_names(message: &str) -> Vec<String> {
    let Some((_, list)) = message.split_once("expected") else { return Vec::new() };
    list.split('`').skip(1).step_by(2).map(str::to_string).collect()
}

/// The fields of the mapping at `path`, or `None` when a mapping is not what it takes.
fn fields_at(path: &[String]) -> Option<Vec<String>> {
    let message = probe_at(path)?;
    message.contains(&format!("unknown field `{PROBE}`")).then(|| expected_names(&message))
}

/// Every key path the spec parser accepts whose value is not a mapping of further keys, as
/// `docs/spec.md` writes them (`models[].name`).
fn accepted_keys() -> BTreeSet<String> {
    let mut keys = BTreeSet::new();
    let mut todo = vec![Vec::<String>::new()];
    while let Some(path) = todo.pop() {
        match fields_at(&path) {
            Some(fields) => todo.extend(fields.into_iter().map(|f| [path.clone(), vec![f]].concat())),
            None => {
                keys.insert(path.join(".").replace("models.", "models[]."));
            }
        }
    }
    keys
}

#[test]
fn the_spec_reference_names_every_key_the_spec_accepts() {
    let keys = accepted_keys();
    for key in ["name", "models[].training.epochs", "slip.forest.trees", "splits.folds.holdout", "check.mae.abs"] {
        assert!(keys.contains(key), "the probe missed {key}: {keys:?}");
    }
    let reference = read("docs/spec.md");
    let missing: Vec<_> = keys.iter().filter(|k| !reference.contains(&format!("| `{k}` |"))).collect();
    assert!(missing.is_empty(), "docs/spec.md has no row for {missing:?}");
}

#[test]
fn the_spec_reference_names_every_option_of_every_built_in_model() {
    let reference = read("docs/spec.md");
    let registry = Registry::builtin();
    let mut missing = Vec::new();
    for name in registry.names() {
        let mut cfg = ModelConfig::study();
        cfg.options.insert(PROBE.into(), 1.into());
        let message = match registry.build(name, &cfg) {
            Ok(_) => panic!("{name} accepted the option {PROBE}"),
            Err(e) => format!("{e:#}"),
        };
        assert!(message.contains(PROBE), "{name}: {message}");
        for option in expected_names(message.split_once(PROBE).unwrap().1) {
            if !reference.contains(&format!("| `{name}` | `{option}` |")) {
                missing.push(format!("{name}.{option}"));
            }
        }
    }
    assert!(reference.contains("| `residual` |"), "docs/spec.md does not name the residual option");
    assert!(missing.is_empty(), "docs/spec.md's model options lack {missing:?}");
}
