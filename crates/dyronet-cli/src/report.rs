//! Printing and JSON output shared by the evaluation commands.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use dyronet_eval::summary::STAT_NAMES;
use dyronet_eval::Summary;
use serde_json::{json, Value};

/// Print the 12 pycocotools lines and the per-category table.
pub fn print_summary(title: &str, s: &Summary, names: &BTreeMap<i64, String>) {
    println!("== {title} ==");
    for l in s.lines() {
        println!("{l}");
    }
    println!();
    print!("{}", s.category_table(names));
}

/// The common JSON body: stats, their names, per-category AP and category names.
pub fn summary_json(s: &Summary, names: &BTreeMap<i64, String>) -> serde_json::Map<String, Value> {
    let mut m = serde_json::Map::new();
    m.insert("stats".into(), json!(s.stats));
    m.insert("stat_names".into(), json!(STAT_NAMES));
    m.insert(
        "per_category".into(),
        json!(s
            .per_category
            .iter()
            .map(|(k, v)| (k.to_string(), *v))
            .collect::<BTreeMap<_, _>>()),
    );
    m.insert(
        "category_names".into(),
        json!(names
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect::<BTreeMap<_, _>>()),
    );
    m
}

/// Write `value` to `path` atomically (temporary file + rename), so a crash never leaves half a file.
pub fn write_json(path: &Path, value: &Value) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text + "\n").with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))?;
    crate::progress::println(format!("wrote {}", path.display()));
    Ok(())
}

pub fn warn(msg: &str) {
    crate::progress::println(format!("warning: {msg}"));
}
