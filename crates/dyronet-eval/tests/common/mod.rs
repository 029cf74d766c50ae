//! Helpers shared by the golden tests.
#![allow(dead_code)]

use std::path::Path;

use dyronet_data::{CocoGt, Detection};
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

/// The annotation file and results with image position `i` (index order) copied `counts[i]`
/// times; copies get new image ids in (position, copy) order and new annotation ids.
pub fn duplicated(gt: &CocoGt, dets: &[Detection], counts: &[u32]) -> (CocoGt, Vec<Detection>) {
    let mut ids: Vec<i64> = gt.images.iter().map(|im| im.id).collect();
    ids.sort_unstable();
    assert_eq!(ids.len(), counts.len());
    let mut images = Vec::new();
    let mut annotations = Vec::new();
    let mut out_dets = Vec::new();
    for (pos, &id) in ids.iter().enumerate() {
        let im = gt.images.iter().find(|im| im.id == id).expect("image");
        for _ in 0..counts[pos] {
            let new_id = images.len() as i64 + 1;
            let mut c = im.clone();
            c.id = new_id;
            c.sid = None;
            images.push(c);
            for a in gt.annotations.iter().filter(|a| a.image_id == id) {
                let mut a = a.clone();
                a.id = annotations.len() as i64 + 1;
                a.image_id = new_id;
                annotations.push(a);
            }
            for d in dets.iter().filter(|d| d.image_id == id) {
                out_dets.push(Detection {
                    image_id: new_id,
                    ..*d
                });
            }
        }
    }
    let g = CocoGt {
        images,
        annotations,
        categories: gt.categories.clone(),
        sequences: None,
        seq_dirs: None,
    };
    (g, out_dets)
}
