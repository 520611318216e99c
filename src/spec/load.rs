//! Reading a spec file: YAML → [`Spec`], with errors that name the file, line and key.

use super::schema::Spec;
use std::fmt;
use std::path::Path;

/// A spec that could not be read or is invalid.
#[derive(Debug, Clone, PartialEq)]
pub struct SpecError {
    /// The spec file (or `<string>`).
    pub file: String,
    /// Key path of the offending value, e.g. `models[2].training.epochs`.
    pub path: String,
    /// What was wrong and what was expected.
    pub message: String,
}

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.path.is_empty() || self.path == "." {
            write!(f, "{}: {}", self.file, self.message)
        } else {
            write!(f, "{}: {}: {}", self.file, self.path, self.message)
        }
    }
}

impl std::error::Error for SpecError {}

/// Reads and parses a spec file (not yet validated: see [`super::validate`]).
pub fn load_spec(path: &Path) -> Result<Spec, SpecError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| SpecError {
        file: file.clone(),
        path: String::new(),
        message: format!("cannot read spec file: {e}"),
    })?;
    parse_spec(&text, &file)
}

/// Parses spec YAML; `file` names the source in errors.
pub fn parse_spec(text: &str, file: &str) -> Result<Spec, SpecError> {
    let de = serde_yaml_ng::Deserializer::from_str(text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let text = strip_location(&inner.to_string());
        // serde_yaml_ng may start its message with (part of) the key path: drop it.
        let text = match text.split_once(": ") {
            Some((head, rest)) if !head.contains(' ') && path.starts_with(head) => rest.to_string(),
            _ => text,
        };
        let message = match inner.location() {
            Some(loc) => format!("line {}, column {}: {text}", loc.line(), loc.column()),
            None => text,
        };
        SpecError { file: file.to_string(), path, message }
    })
}

/// serde_yaml_ng appends " at line L column C"; we print the location first instead.
fn strip_location(msg: &str) -> String {
    match msg.rfind(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg.to_string(),
    }
}
