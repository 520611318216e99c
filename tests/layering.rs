//! The source tree reads as the pipeline: a module may use only the modules below it, never
//! one above it or beside it. This test reads every path `crate::<module>` in the code of
//! `src/` (doc comments and comments aside) and fails on one that runs up.

use std::path::{Path, PathBuf};

/// The top-level modules of the library, from the ground floor up; modules on one floor may
/// not use each other.
const FLOORS: &[&[&str]] = &[
    &["common", "allocator"],
    &["spec"],
    &["data"],
    &["models"],
    &["train"],
    &["eval"],
    &["slip"],
    &["record"],
    &["recovery"],
    &["report"],
    &["check", "stream"],
    &["runner"],
    &["slurm"],
    &["cli"],
    &["plugin"],
];

fn floor(module: &str) -> Option<usize> {
    FLOORS.iter().position(|f| f.contains(&module))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The top-level module a file of `src/` belongs to (`None` for `lib.rs` and `main.rs`).
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let first = file.strip_prefix(src).unwrap().components().next()?.as_os_str().to_str()?.to_string();
    let name = first.strip_suffix(".rs").unwrap_or(&first).to_string();
    (name != "lib" && name != "main").then_some(name)
}

/// The modules that `line` (code, not comments) names as `crate::<module>`, also inside
/// `use crate::{a, b::c}` groups.
fn used_modules(line: &str) -> Vec<String> {
    let code = line.split("//").next().unwrap();
    let mut used = Vec::new();
    for (i, _) in code.match_indices("crate::") {
        let rest = &code[i + "crate::".len()..];
        if let Some(group) = rest.strip_prefix('{') {
            let group = group.split('}').next().unwrap();
            used.extend(group.split(',').map(|p| p.trim().split("::").next().unwrap().to_string()));
        } else {
            used.push(rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect());
        }
    }
    used.retain(|m| !m.is_empty() && m != "self");
    used
}

#[test]
fn no_module_uses_one_above_it() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut upward = Vec::new();
    for file in &files {
        let Some(module) = module_of(&src, file) else { continue };
        let own = floor(&module).unwrap_or_else(|| panic!("src/{module}: not on a floor of this test; place it"));
        for (n, line) in std::fs::read_to_string(file).unwrap().lines().enumerate() {
            for used in used_modules(line) {
                let theirs =
                    floor(&used).unwrap_or_else(|| panic!("{}:{}: unknown module {used}", file.display(), n + 1));
                if used != module && theirs >= own {
                    upward.push(format!("{}:{}: {module} uses {used}", file.display(), n + 1));
                }
            }
        }
    }
    assert!(upward.is_empty(), "imports that run up the pipeline:\n{}", upward.join("\n"));
}

#[test]
fn the_reader_finds_crate_paths_in_code_only() {
    assert_eq!(used_modules("use crate::data::{Batch, Role};"), ["data"]);
    assert_eq!(used_modules("use crate::{data::Role, models::Model};"), ["data", "models"]);
    assert_eq!(used_modules("    let x = crate::common::sha256_hex(b); // crate::runner"), ["common"]);
    assert!(used_modules("/// See [`crate::runner`].").is_empty());
    assert_eq!(floor("report"), Some(9));
    assert!(floor("check") == floor("stream") && floor("spec") < floor("data"));
}
