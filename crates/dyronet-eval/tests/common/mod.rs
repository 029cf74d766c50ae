//! Helpers shared by the golden tests.
#![allow(dead_code)]

use std::path::Path;

use serde_json::Value;

/// The parity tolerance on COCO / sAP stats (SPEC §7.4).
pub const TOL: f64 = 1e-12;

pub fn read_json(p: &Path) -> Value {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

pub fn f64s(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

pub fn i64s(v: &Value) -> Vec<i64> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_i64().expect("integer"))
        .collect()
}

/// Record every stat farther than [`TOL`] from the expected value.
pub fn compare(name: &str, got: &[f64], want: &[f64], fails: &mut Vec<String>) {
    if got.len() != want.len() {
        fails.push(format!(
            "{name}: {} stats, expected {}",
            got.len(),
            want.len()
        ));
        return;
    }
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        if (g - w).abs() > TOL {
            fails.push(format!(
                "{name}: stat {i}: got {g:.17}, expected {w:.17} (diff {:.3e})",
                g - w
            ));
        }
    }
}

/// Compare a per-category AP map of an expected file (`{"<id>": ap}`) with ours.
pub fn compare_per_category(
    name: &str,
    got: &std::collections::BTreeMap<i64, f64>,
    want: &Value,
    fails: &mut Vec<String>,
) {
    let Some(pc) = want.as_object() else { return };
    for (cid, w) in pc {
        let cid: i64 = cid.parse().expect("category id");
        let w = w.as_f64().expect("number");
        match got.get(&cid) {
            Some(g) if (g - w).abs() <= TOL => {}
            other => fails.push(format!(
                "{name}: per-category AP of {cid}: got {other:?}, expected {w}"
            )),
        }
    }
}
