//! `COCOeval.summarize()`: the 12 stats, the printed lines, and the per-category AP table.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::coco::CocoEvaluation;

/// The 12 standard stats in pycocotools order, with their printed titles.
pub const STAT_NAMES: [&str; 12] = [
    "AP@[.50:.95] all maxDets=100",
    "AP@.50 all maxDets=100",
    "AP@.75 all maxDets=100",
    "AP@[.50:.95] small maxDets=100",
    "AP@[.50:.95] medium maxDets=100",
    "AP@[.50:.95] large maxDets=100",
    "AR@[.50:.95] all maxDets=1",
    "AR@[.50:.95] all maxDets=10",
    "AR@[.50:.95] all maxDets=100",
    "AR@[.50:.95] small maxDets=100",
    "AR@[.50:.95] medium maxDets=100",
    "AR@[.50:.95] large maxDets=100",
];

/// One of the 12 summary lines: (is AP, IoU threshold or all, area label, maxDets).
#[derive(Debug, Clone, Copy)]
struct StatSpec {
    ap: bool,
    iou: Option<f64>,
    area: &'static str,
    max_dets: usize,
}

const fn spec(ap: bool, iou: Option<f64>, area: &'static str, max_dets: usize) -> StatSpec {
    StatSpec {
        ap,
        iou,
        area,
        max_dets,
    }
}

const SPECS: [StatSpec; 12] = [
    spec(true, None, "all", 100),
    spec(true, Some(0.5), "all", 100),
    spec(true, Some(0.75), "all", 100),
    spec(true, None, "small", 100),
    spec(true, None, "medium", 100),
    spec(true, None, "large", 100),
    spec(false, None, "all", 1),
    spec(false, None, "all", 10),
    spec(false, None, "all", 100),
    spec(false, None, "small", 100),
    spec(false, None, "medium", 100),
    spec(false, None, "large", 100),
];

/// The summary of one evaluation: the 12 stats, per-category AP and the printable lines.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub stats: [f64; 12],
    /// Category id → mean of `precision[:, :, k, all, last maxDet]` over entries > −1, or −1.
    pub per_category: BTreeMap<i64, f64>,
}

/// numpy's float64 pairwise summation (`pairwise_sum` in `loops_utils.h`), reproduced so that our
/// means round like `np.mean`: blocks of 8 partial sums up to 128 elements, recursive halving above.
pub fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        let mut res = 0.0;
        for &x in a {
            res += x;
        }
        res
    } else if n <= 128 {
        let mut r = [a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7]];
        let mut i = 8;
        while i < n - (n % 8) {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        while i < n {
            res += a[i];
            i += 1;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// `np.mean(v)` for a 1-D float64 array (the reduction runs in buffer-sized chunks of 8192).
pub fn np_mean(v: &[f64]) -> f64 {
    let mut acc = 0.0;
    for chunk in v.chunks(8192) {
        acc += pairwise_sum(chunk);
    }
    acc / v.len() as f64
}

fn mean_defined(v: &[f64]) -> f64 {
    if v.is_empty() {
        -1.0
    } else {
        np_mean(v)
    }
}

/// One summary line's value: the mean of the defined cells of its slice (pycocotools `_summarize`).
fn stat(e: &CocoEvaluation, sp: &StatSpec, buf: &mut Vec<f64>) -> f64 {
    let (nt, nr, nk, _, _) = e.dims();
    let p = &e.params;
    let aind: Vec<usize> = p
        .area_rngs
        .iter()
        .enumerate()
        .filter(|(_, r)| r.label == sp.area)
        .map(|(i, _)| i)
        .collect();
    let mind: Vec<usize> = p
        .max_dets
        .iter()
        .enumerate()
        .filter(|(_, &m)| m == sp.max_dets)
        .map(|(i, _)| i)
        .collect();
    let tind: Vec<usize> = match sp.iou {
        Some(v) => p
            .iou_thrs
            .iter()
            .enumerate()
            .filter(|(_, &t)| t == v)
            .map(|(i, _)| i)
            .collect(),
        None => (0..nt).collect(),
    };
    buf.clear();
    // s[s > -1] in C order of the sliced array: t, r, k, a, m (AP) or t, k, a, m (AR).
    for &t in &tind {
        if sp.ap {
            for r in 0..nr {
                for k in 0..nk {
                    for &a in &aind {
                        for &m in &mind {
                            let v = e.precision_at(t, r, k, a, m);
                            if v > -1.0 {
                                buf.push(v);
                            }
                        }
                    }
                }
            }
        } else {
            for k in 0..nk {
                for &a in &aind {
                    for &m in &mind {
                        let v = e.recall_at(t, k, a, m);
                        if v > -1.0 {
                            buf.push(v);
                        }
                    }
                }
            }
        }
    }
    mean_defined(buf)
}

/// The first six summary stats (AP, AP50, AP75, APs, APm, APl): all that the bootstrap reads,
/// without the AR stats and the per-category table. Identical to `Summary::from_eval(e).stats[..6]`.
pub(crate) fn ap_stats(e: &CocoEvaluation) -> [f64; 6] {
    let mut buf = Vec::new();
    std::array::from_fn(|s| stat(e, &SPECS[s], &mut buf))
}

impl Summary {
    /// `COCOeval.summarize()` for bbox with the default parameters' layout (areas all / small /
    /// medium / large and maxDets 1 / 10 / 100 are looked up by label and value, as pycocotools does;
    /// a stat whose area or maxDet is absent is −1).
    pub fn from_eval(e: &CocoEvaluation) -> Self {
        let p = &e.params;
        let (nt, nr, _, _, nm) = e.dims();
        let mut stats = [-1.0; 12];
        let mut buf = Vec::new();
        for (s, sp) in SPECS.iter().enumerate() {
            stats[s] = stat(e, sp, &mut buf);
        }
        let mut per_category = BTreeMap::new();
        let all = p
            .area_rngs
            .iter()
            .position(|r| r.label == "all")
            .unwrap_or(0);
        let last_m = nm.saturating_sub(1);
        for (k, &cid) in e.cat_ids.iter().enumerate() {
            buf.clear();
            for t in 0..nt {
                for r in 0..nr {
                    let v = e.precision_at(t, r, k, all, last_m);
                    if v > -1.0 {
                        buf.push(v);
                    }
                }
            }
            per_category.insert(cid, mean_defined(&buf));
        }
        Self {
            stats,
            per_category,
        }
    }

    /// The 12 lines exactly as `COCOeval.summarize()` prints them.
    pub fn lines(&self) -> Vec<String> {
        SPECS
            .iter()
            .zip(self.stats)
            .map(|(sp, v)| {
                let (title, ty) = if sp.ap {
                    ("Average Precision", "(AP)")
                } else {
                    ("Average Recall", "(AR)")
                };
                let iou = match sp.iou {
                    Some(t) => format!("{t:0.2}"),
                    None => "0.50:0.95".to_string(),
                };
                format!(
                    " {title:<18} {ty} @[ IoU={iou:<9} | area={:>6} | maxDets={:>3} ] = {v:0.3}",
                    sp.area, sp.max_dets
                )
            })
            .collect()
    }

    /// A per-category AP table (AP@[.50:.95], all areas, maxDets 100), `names` giving labels.
    pub fn category_table(&self, names: &BTreeMap<i64, String>) -> String {
        let mut out = String::new();
        let w = names.values().map(String::len).max().unwrap_or(8).max(8);
        let _ = writeln!(out, "| {:>4} | {:<w$} | {:>7} |", "id", "category", "AP");
        let _ = writeln!(
            out,
            "|{}|{}|{}|",
            "-".repeat(6),
            "-".repeat(w + 2),
            "-".repeat(9)
        );
        for (id, ap) in &self.per_category {
            let name = names.get(id).map_or("", String::as_str);
            let v = if *ap < 0.0 {
                "    n/a".to_string()
            } else {
                format!("{:>7.3}", ap * 100.0)
            };
            let _ = writeln!(out, "| {id:>4} | {name:<w$} | {v} |");
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairwise_equals_naive_on_small_integers() {
        let v: Vec<f64> = (0..1000).map(f64::from).collect();
        assert_eq!(pairwise_sum(&v), 499_500.0);
        assert!(np_mean(&[]).is_nan());
    }

    #[test]
    fn pairwise_block_structure() {
        // 0.1 * 10: naive left fold gives 0.9999999999999999, numpy's np.sum([0.1]*10) gives 1.0 ...
        // (8 partial sums of 0.1 then 0.1 + 0.1 added sequentially).
        let v = vec![0.1; 10];
        let r = 0.1f64;
        let expect = ((r + r) + (r + r)) + ((r + r) + (r + r)) + r + r;
        assert_eq!(pairwise_sum(&v), expect);
    }
}
