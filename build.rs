//! Records the versions of the numerical crates from Cargo.lock for result records.

fn main() {
    const CRATES: &[&str] = &["candle-core", "candle-nn", "gemm", "linfa", "serde_yaml_ng", "rand_chacha"];
    println!("cargo:rerun-if-changed=Cargo.lock");
    let lock = std::fs::read_to_string("Cargo.lock").unwrap_or_default();
    let mut found = Vec::new();
    let mut name = None;
    for line in lock.lines() {
        if let Some(n) = line.strip_prefix("name = ") {
            name = Some(n.trim_matches('"').to_string());
        } else if let (Some(v), Some(n)) = (line.strip_prefix("version = "), name.take()) {
            if CRATES.contains(&n.as_str()) {
                found.push(format!("{n}={}", v.trim_matches('"')));
            }
        }
    }
    println!("cargo:rustc-env=TACTILE_LOCKED_VERSIONS={}", found.join(","));
}
