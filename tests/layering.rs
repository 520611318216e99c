//! The source tree reads as the pipeline, file by file. Every path in the code of `src/`
//! (comments and string literals aside) that names a module — `crate::…`, `super::…`,
//! `self::…`, or a child module by its name — is an import of that module's file. Two rules:
//!
//! 1. **Floors.** A file may import only files of its own top-level module or of a floor
//!    below it ([`FLOORS`]); never one above or beside it.
//! 2. **No circle.** No file imports, directly or through others, a file that imports it.
//!    A `mod.rs` that re-exports its children is a facade: its children import each other's
//!    files, never the facade above them.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// The top-level modules of the library, from the ground floor up; modules on one floor may
/// not use each other.
const FLOORS: &[&[&str]] = &[
    &["common", "allocator"],
    &["spec"],
    &["data"],
    &["ops"],
    &["nn"],
    &["models"],
    &["train"],
    &["eval"],
    &["slip"],
    &["record"],
    &["recovery"],
    &["report"],
    &["check", "stream"],
    &["runner", "export"],
    &["slurm"],
    &["cli"],
    &["plugin"],
];

fn floor(module: &str) -> Option<usize> {
    FLOORS.iter().position(|f| f.contains(&module))
}

/// The library's source files (path relative to `src/` → text), `main.rs` aside (the
/// binary sees the library from outside).
fn library_files() -> BTreeMap<String, String> {
    fn walk(dir: &Path, src: &Path, out: &mut BTreeMap<String, String>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(&path, src, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let rel = path.strip_prefix(src).unwrap().to_str().unwrap().replace('\\', "/");
                if rel != "main.rs" {
                    out.insert(rel, std::fs::read_to_string(&path).unwrap());
                }
            }
        }
    }
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = BTreeMap::new();
    walk(&src, &src, &mut files);
    files
}

/// The module path of a file: `ops/conv/mod.rs` → `[ops, conv]`, `nn/lstm.rs` → `[nn, lstm]`,
/// `lib.rs` → `[]`.
fn module_of(file: &str) -> Vec<String> {
    let mut parts: Vec<String> = file.trim_end_matches(".rs").split('/').map(str::to_string).collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib")) {
        parts.pop();
    }
    parts
}

/// `text` with comments and the contents of string and character literals blanked (line
/// breaks kept, so offsets keep their line numbers).
fn code_only(text: &str) -> String {
    let chars: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let blank = |c: char| if c == '\n' { '\n' } else { ' ' };
    while i < chars.len() {
        let rest = &chars[i..];
        if rest.starts_with(&['/', '/']) {
            while i < chars.len() && chars[i] != '\n' {
                out.push(' ');
                i += 1;
            }
        } else if rest.starts_with(&['/', '*']) {
            while i < chars.len() && !chars[i..].starts_with(&['*', '/']) {
                out.push(blank(chars[i]));
                i += 1;
            }
            out.push_str("  ");
            i += 2;
        } else if chars[i] == 'r' && (rest.starts_with(&['r', '"']) || rest.starts_with(&['r', '#'])) {
            let hashes = rest[1..].iter().take_while(|&&c| c == '#').count();
            if rest.get(1 + hashes) != Some(&'"') {
                out.push(chars[i]);
                i += 1;
                continue;
            }
            let close: Vec<char> = std::iter::once('"').chain(std::iter::repeat_n('#', hashes)).collect();
            out.push_str("r\"");
            i += 2 + hashes;
            while i < chars.len() && !chars[i..].starts_with(&close) {
                out.push(blank(chars[i]));
                i += 1;
            }
            out.push('"');
            i += close.len();
        } else if chars[i] == '"' {
            out.push('"');
            i += 1;
            while i < chars.len() && chars[i] != '"' {
                let skip = if chars[i] == '\\' { 2 } else { 1 };
                for _ in 0..skip.min(chars.len() - i) {
                    out.push(blank(chars[i]));
                    i += 1;
                }
            }
            out.push('"');
            i += 1;
        } else if chars[i] == '\'' && (rest.get(2) == Some(&'\'') || (rest.get(1) == Some(&'\\'))) {
            // A character literal ('x' or '\n'); a lifetime has no closing quote.
            let len =
                if rest[1] == '\\' { rest.iter().skip(2).position(|&c| c == '\'').map_or(1, |p| p + 3) } else { 3 };
            out.push_str(&" ".repeat(len));
            i += len;
        } else {
            out.push(chars[i]);
            i += 1;
        }
    }
    out
}

/// The module a line of a file is in: the file's module plus the inline modules
/// (`mod tests {`) open at that line, found by rustfmt's indentation.
fn line_modules(file_module: &[String], code: &str) -> Vec<Vec<String>> {
    let mut open: Vec<(usize, String)> = Vec::new();
    let mut per_line = Vec::new();
    for line in code.lines() {
        let indent = line.len() - line.trim_start().len();
        let trimmed = line.trim();
        if open.last().is_some_and(|(i, _)| *i == indent && trimmed.starts_with('}')) {
            open.pop();
        }
        let mut here = file_module.to_vec();
        here.extend(open.iter().map(|(_, name)| name.clone()));
        per_line.push(here);
        let words: Vec<&str> = trimmed.split_whitespace().collect();
        if let Some(at) = words.iter().position(|w| *w == "mod") {
            if words.get(at + 2) == Some(&"{") && words[..at].iter().all(|w| w.starts_with("pub")) {
                open.push((indent, words[at + 1].to_string()));
            }
        }
    }
    per_line
}

fn is_ident(c: char) -> bool {
    c.is_alphanumeric() || c == '_'
}

/// The paths of a `use` tree or expression path starting at `text[i..]` (just after a `::`),
/// each as its segments after `prefix`: `{a::b, c}` gives `prefix+[a, b]` and `prefix+[c]`.
fn path_tree(text: &[char], mut i: usize, prefix: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
    let skip_ws = |i: &mut usize| {
        while *i < text.len() && text[*i].is_whitespace() {
            *i += 1
        }
    };
    skip_ws(&mut i);
    if text.get(i) == Some(&'{') {
        i += 1;
        loop {
            skip_ws(&mut i);
            match text.get(i) {
                Some('}') => return i + 1,
                Some(',') => i += 1,
                None => return i,
                _ => {
                    let before = i;
                    i = path_tree(text, i, prefix.clone(), out);
                    if i == before {
                        i += 1;
                    }
                }
            }
        }
    }
    let start = i;
    while i < text.len() && is_ident(text[i]) {
        i += 1;
    }
    let segment: String = text[start..i].iter().collect();
    let mut path = prefix;
    if !segment.is_empty() && segment != "self" {
        path.push(segment);
    }
    if text.get(i) == Some(&':') && text.get(i + 1) == Some(&':') {
        return path_tree(text, i + 2, path, out);
    }
    if text.get(i) == Some(&'*') {
        i += 1;
    }
    out.push(path);
    i
}

/// An import: the file that uses, its line, and the file used.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
struct Import {
    from: String,
    line: usize,
    to: String,
}

/// Every import between two different files of `files`.
fn imports(files: &BTreeMap<String, String>) -> Vec<Import> {
    let module_files: BTreeMap<Vec<String>, String> = files.keys().map(|f| (module_of(f), f.clone())).collect();
    let children = |m: &[String]| -> BTreeSet<String> {
        module_files.keys().filter(|k| k.len() == m.len() + 1 && k.starts_with(m)).map(|k| k[m.len()].clone()).collect()
    };
    let file_of = |path: &[String]| -> String {
        (0..=path.len()).rev().find_map(|n| module_files.get(&path[..n])).cloned().expect("lib.rs is the root")
    };
    let mut found = Vec::new();
    for (file, text) in files {
        let code = code_only(text);
        let per_line = line_modules(&module_of(file), &code);
        let chars: Vec<char> = code.chars().collect();
        let mut line = 0;
        let mut i = 0;
        while i < chars.len() {
            if chars[i] == '\n' {
                line += 1;
            }
            let word_start = is_ident(chars[i]) && (i == 0 || !(is_ident(chars[i - 1]) || chars[i - 1] == ':'));
            if !word_start {
                i += 1;
                continue;
            }
            let end = (i..chars.len()).find(|&j| !is_ident(chars[j])).unwrap_or(chars.len());
            let word: String = chars[i..end].iter().collect();
            if !(chars.get(end) == Some(&':') && chars.get(end + 1) == Some(&':')) {
                i = end;
                continue;
            }
            let here = &per_line[line];
            let (mut base, mut rest) = (here.clone(), end + 2);
            match word.as_str() {
                "crate" => base.clear(),
                "self" => {}
                "super" => {
                    base.pop();
                    let mut j = rest;
                    while chars[j..].starts_with(&['s', 'u', 'p', 'e', 'r', ':', ':']) {
                        base.pop();
                        j += 7;
                    }
                    rest = j;
                }
                child if children(here).contains(child) => base.push(child.to_string()),
                _ => {
                    i = end;
                    continue;
                }
            }
            let mut paths = Vec::new();
            let after = path_tree(&chars, rest, base, &mut paths);
            for path in paths {
                let to = file_of(&path);
                if &to != file {
                    found.push(Import { from: file.clone(), line: line + 1, to });
                }
            }
            line += chars[i..after.min(chars.len())].iter().filter(|&&c| c == '\n').count();
            i = after.max(end);
        }
    }
    found.sort();
    found.dedup();
    found
}

/// The imports that run up the floors or across one floor.
fn upward(files: &BTreeMap<String, String>) -> Vec<String> {
    let top = |f: &str| module_of(f).first().cloned();
    let mut bad = Vec::new();
    for imp in imports(files) {
        let (Some(a), Some(b)) = (top(&imp.from), top(&imp.to)) else { continue };
        let fa = floor(&a).unwrap_or_else(|| panic!("src/{a}: not on a floor of this test; place it"));
        let fb = floor(&b).unwrap_or_else(|| panic!("src/{b}: not on a floor of this test; place it"));
        if a != b && fb >= fa {
            bad.push(format!("src/{}:{}: {a} uses {b} (src/{})", imp.from, imp.line, imp.to));
        }
    }
    bad
}

/// Every import circle between files, each as `a.rs:line → b.rs:line → … → a.rs`.
fn circles(files: &BTreeMap<String, String>) -> Vec<String> {
    let mut graph: BTreeMap<String, Vec<(String, usize)>> = BTreeMap::new();
    for imp in imports(files) {
        graph.entry(imp.from).or_default().push((imp.to, imp.line));
    }
    // A circle through `start`: a path back to it, by breadth-first search.
    let mut reported: BTreeSet<BTreeSet<String>> = BTreeSet::new();
    let mut found = Vec::new();
    for start in graph.keys() {
        let mut back: BTreeMap<String, (String, usize)> = BTreeMap::new();
        let mut queue = std::collections::VecDeque::from([start.clone()]);
        let mut closing = None;
        while let Some(f) = queue.pop_front() {
            for (to, line) in graph.get(&f).into_iter().flatten() {
                if to == start {
                    closing = Some((f.clone(), *line));
                    break;
                }
                if !back.contains_key(to) {
                    back.insert(to.clone(), (f.clone(), *line));
                    queue.push_back(to.clone());
                }
            }
            if closing.is_some() {
                break;
            }
        }
        let Some((last, line)) = closing else { continue };
        let mut steps = vec![(last.clone(), line)];
        let mut at = last;
        while &at != start {
            let (prev, l) = back[&at].clone();
            steps.push((prev.clone(), l));
            at = prev;
        }
        steps.reverse();
        let members: BTreeSet<String> = steps.iter().map(|(f, _)| f.clone()).collect();
        if reported.insert(members) {
            let chain: Vec<String> = steps.iter().map(|(f, l)| format!("src/{f}:{l}")).collect();
            found.push(format!("{} → src/{start}", chain.join(" → ")));
        }
    }
    found
}

#[test]
fn no_file_imports_one_above_its_floor() {
    let bad = upward(&library_files());
    assert!(bad.is_empty(), "imports that run up the pipeline:\n{}", bad.join("\n"));
}

#[test]
fn no_files_import_each_other_in_a_circle() {
    let bad = circles(&library_files());
    assert!(bad.is_empty(), "import circles:\n{}", bad.join("\n"));
}

/// `files` with `line` added at the end of `file`.
fn planted(file: &str, line: &str) -> BTreeMap<String, String> {
    let mut files = library_files();
    let text = files.get_mut(file).unwrap_or_else(|| panic!("src/{file} is gone; plant elsewhere"));
    text.push('\n');
    text.push_str(line);
    files
}

#[test]
fn a_planted_super_import_that_runs_up_fails() {
    let bad = upward(&planted("ops/gemm.rs", "use super::super::nn::Linear;"));
    assert_eq!(bad.len(), 1, "{bad:?}");
    assert!(bad[0].starts_with("src/ops/gemm.rs:") && bad[0].contains("ops uses nn (src/nn/mod.rs)"), "{}", bad[0]);
    // The same through crate:: and from an inline test module.
    let bad = upward(&planted("nn/lstm.rs", "mod more {\n    use crate::models::model::Model;\n}"));
    assert!(bad.len() == 1 && bad[0].contains("nn uses models (src/models/model.rs)"), "{bad:?}");
}

#[test]
fn a_planted_import_that_closes_a_circle_fails() {
    // conv/op.rs reads its inputs through storage.rs; storage.rs using the conv facade closes
    // storage → conv/mod.rs → conv/op.rs → storage.
    let bad = circles(&planted("ops/storage.rs", "use super::conv::Channels;"));
    assert!(bad.iter().any(|c| c.contains("src/ops/storage.rs:") && c.contains("src/ops/conv/mod.rs")), "{bad:?}");
    // A child that imports its own facade: models/mod.rs re-exports registry.rs.
    let bad = circles(&planted("models/registry.rs", "use super::Registry as Again;"));
    assert!(bad.iter().any(|c| c.contains("src/models/registry.rs") && c.contains("src/models/mod.rs")), "{bad:?}");
}

#[test]
fn the_reader_finds_paths_in_code_only() {
    let files: BTreeMap<String, String> = [
        ("lib.rs", "pub mod a;\npub mod b;\n"),
        ("a/mod.rs", "mod x;\nmod y;\npub use x::X;\n"),
        ("a/x.rs", "use super::y::{\n    self,\n    Y,\n};\n// use crate::b::B;\nconst S: &str = \"crate::b::B\";\n"),
        ("a/y.rs", "pub fn f() { let c = '\"'; crate::b::g(c) }\n#[cfg(test)]\nmod tests {\n    use super::*;\n}\n"),
        ("b.rs", "pub fn g() {}\n"),
    ]
    .into_iter()
    .map(|(f, t)| (f.to_string(), t.to_string()))
    .collect();
    let found: Vec<(String, usize, String)> = imports(&files).into_iter().map(|i| (i.from, i.line, i.to)).collect();
    let want = [("a/mod.rs", 3, "a/x.rs"), ("a/x.rs", 1, "a/y.rs"), ("a/y.rs", 1, "b.rs")];
    assert_eq!(found, want.map(|(a, l, b)| (a.to_string(), l, b.to_string())));
    assert_eq!(floor("report"), Some(11));
    assert!(floor("ops") < floor("nn") && floor("nn") < floor("models") && floor("data") < floor("ops"));
}
