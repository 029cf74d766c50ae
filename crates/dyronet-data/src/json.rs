//! JSON reading with errors that point at the file, line and column.

use std::path::Path;

use serde::de::DeserializeOwned;

use crate::DataError;

/// Parse `text` (the content of `path`, used for messages only).
pub fn from_str<T: DeserializeOwned>(path: &Path, text: &str) -> Result<T, DataError> {
    serde_json::from_str(text).map_err(|e| {
        let mut message = strip_position(&e.to_string());
        if let Some(tok) = non_finite_token_at(text, e.line(), e.column()) {
            message.push_str(&format!(
                " (found `{tok}`: NaN and Infinity are not JSON numbers; remove or fix that entry, e.g. write finite values)"
            ));
        }
        DataError::Json { path: path.to_path_buf(), line: e.line(), column: e.column(), message }
    })
}

/// Python's `json` writes `NaN`, `Infinity`, `-Infinity`; say so when a parse error sits on one.
fn non_finite_token_at(text: &str, line: usize, column: usize) -> Option<&'static str> {
    let l = text.lines().nth(line.checked_sub(1)?)?;
    // serde_json's column points at (or just after) the offending character.
    let start = column.saturating_sub(2).min(l.len());
    let around = l.get(start.saturating_sub(1)..(start + 12).min(l.len()))?;
    ["-Infinity", "Infinity", "NaN"]
        .into_iter()
        .find(|t| around.contains(t))
}

/// Read and parse a JSON file. Floats are parsed with correct rounding (serde_json
/// `float_roundtrip`), so every value equals what Python's `json` module reads.
pub fn read<T: DeserializeOwned>(path: &Path) -> Result<T, DataError> {
    let text = std::fs::read_to_string(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    from_str(path, &text)
}

/// serde_json appends " at line L column C"; we print the position in front instead.
fn strip_position(msg: &str) -> String {
    match msg.rfind(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg.to_string(),
    }
}

/// Accept `true`/`false` or an integer (0 = false) for a flag such as `iscrowd` or `ignore`.
pub(crate) mod flag {
    use serde::{Deserialize, Deserializer};

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Raw {
        Bool(bool),
        Int(i64),
        Float(f64),
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<bool, D::Error> {
        Ok(match Raw::deserialize(d)? {
            Raw::Bool(b) => b,
            Raw::Int(i) => i != 0,
            Raw::Float(f) => f != 0.0,
        })
    }

    pub fn deserialize_opt<'de, D: Deserializer<'de>>(d: D) -> Result<Option<bool>, D::Error> {
        Option::<Raw>::deserialize(d).map(|o| {
            o.map(|r| match r {
                Raw::Bool(b) => b,
                Raw::Int(i) => i != 0,
                Raw::Float(f) => f != 0.0,
            })
        })
    }
}
