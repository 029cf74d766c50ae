//! The factor analysis of the paper's appendix (SPEC "Appendix A, factor analyses"): per clip
//! (sequence) of a split its weather, time of day and dominant motion state, the objects per
//! frame, the share of small objects and the sAP of every results file on that clip alone; then
//! per results file the correlation of objects per frame and per-clip sAP, and the mean sAP per
//! weather + time-of-day group. [`factor_table`] runs all steps; each is public on its own.

use std::collections::{BTreeMap, HashMap, HashSet};

use dyronet_data::{CocoGt, StreamResults};
use serde::Serialize;
use serde_json::Value;

use crate::stats::{mean_std, pearson, spearman};
use crate::stream::{self, StreamOptions};
use crate::{CocoIndex, EvalError};

/// COCO "small": box area below 32² pixels.
pub const SMALL_AREA: f64 = 32.0 * 32.0;

/// A failure of the factor analysis, naming the clip.
#[derive(Debug, thiserror::Error)]
pub enum FactorError {
    #[error("sequence {sid} \"{name}\": cannot index its ground truth")]
    Index {
        sid: usize,
        name: String,
        #[source]
        source: EvalError,
    },
    #[error("streaming evaluation of {origin} on sequence \"{name}\"")]
    Evaluate {
        origin: String,
        name: String,
        #[source]
        source: EvalError,
    },
}

/// One results file of the analysis.
#[derive(Debug, Clone, Copy)]
pub struct Run<'a> {
    /// The name its columns and correlation go by.
    pub name: &'a str,
    /// Where it came from (error messages and the toolkit's warnings).
    pub origin: &'a str,
    pub results: &'a StreamResults,
}

/// One row of the factor table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClipRow {
    pub sid: usize,
    pub name: String,
    pub frames: usize,
    pub weather: String,
    pub time_of_day: String,
    pub motion_state: String,
    pub objects: usize,
    pub objects_per_frame_mean: Option<f64>,
    /// Population variance (ddof 0) over the clip's frames.
    pub objects_per_frame_var: Option<f64>,
    pub small_share: Option<f64>,
    /// Results name → sAP of the clip (`None`: no ground truth in the clip).
    pub sap: BTreeMap<String, Option<f64>>,
    /// Results names without outputs for this clip (scored as all-miss).
    pub no_outputs: Vec<String>,
}

/// Objects per frame against per-clip sAP, for one results file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Correlation {
    /// Clips taking part (those with ground truth).
    pub clips: usize,
    pub spearman: Option<f64>,
    pub pearson: Option<f64>,
}

/// The clips of one weather + time-of-day group and their mean per-clip sAP.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Group {
    /// `weather+time_of_day`.
    pub group: String,
    pub clips: Vec<String>,
    pub objects_per_frame_mean: Option<f64>,
    pub sap_mean: BTreeMap<String, Option<f64>>,
}

/// Everything the factor analysis computes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FactorTable {
    pub clips: Vec<ClipRow>,
    /// Population variance of the objects per frame over every frame of the split.
    pub objects_per_frame_var_split: Option<f64>,
    /// Frames of the split.
    pub frames: usize,
    pub correlation: BTreeMap<String, Correlation>,
    pub groups: Vec<Group>,
}

/// The number of ground-truth boxes of every image that has any.
pub fn objects_per_image(gt: &CocoGt) -> HashMap<i64, usize> {
    let mut per_image: HashMap<i64, usize> = HashMap::new();
    for an in &gt.annotations {
        *per_image.entry(an.image_id).or_default() += 1;
    }
    per_image
}

/// The most frequent value (ties: the smallest), or "n/a" when none is known.
pub fn dominant<'a>(values: impl Iterator<Item = Option<&'a str>>) -> String {
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for v in values.flatten() {
        *counts.entry(v).or_default() += 1;
    }
    let best = counts.values().copied().max().unwrap_or(0);
    counts
        .into_iter()
        .find(|&(_, c)| c == best)
        .map_or("n/a".to_string(), |(v, _)| v.to_string())
}

/// The string `key` of image `i`'s extra fields, if it has one.
fn extra_str<'a>(gt: &'a CocoGt, i: usize, key: &str) -> Option<&'a str> {
    gt.images[i].extra.get(key).and_then(Value::as_str)
}

/// The ground truth of one sequence as an annotation file of its own (sid 0).
pub fn clip_gt(gt: &CocoGt, sid: usize, positions: &[usize]) -> CocoGt {
    let images: Vec<_> = positions
        .iter()
        .map(|&i| {
            let mut im = gt.images[i].clone();
            im.sid = Some(0);
            im
        })
        .collect();
    let ids: HashSet<i64> = images.iter().map(|im| im.id).collect();
    CocoGt {
        images,
        annotations: gt
            .annotations
            .iter()
            .filter(|a| ids.contains(&a.image_id))
            .cloned()
            .collect(),
        categories: gt.categories.clone(),
        sequences: gt.sequences.as_ref().map(|s| vec![s[sid].clone()]),
        seq_dirs: gt
            .seq_dirs
            .as_ref()
            .and_then(|d| d.get(sid))
            .map(|d| vec![d.clone()]),
    }
}

/// Results name → per-clip sAP (`None`: no ground truth), and the names without outputs.
type ClipSaps = (BTreeMap<String, Option<f64>>, Vec<String>);

/// The sAP (stats[0], a fraction) of every run on one clip's ground truth `sub`; a run without
/// outputs for the clip is scored as the toolkit scores it (every frame a miss) and listed in
/// the second value. `on_eval` is called after each evaluation (progress).
fn clip_saps(
    sub: &CocoGt,
    sid: usize,
    name: &str,
    runs: &[Run<'_>],
    opts: &StreamOptions,
    on_eval: &mut dyn FnMut(),
) -> Result<ClipSaps, FactorError> {
    let index = CocoIndex::new(sub).map_err(|source| FactorError::Index {
        sid,
        name: name.to_string(),
        source,
    })?;
    let mut sap = BTreeMap::new();
    let mut no_outputs = Vec::new();
    for run in runs {
        let mut one = StreamResults::new();
        match run.results.get(name) {
            Some(so) => {
                one.insert(name.to_string(), so.clone());
            }
            None => no_outputs.push(run.name.to_string()),
        }
        let ev = stream::evaluate(sub, &index, &one, opts, run.origin).map_err(|source| {
            FactorError::Evaluate {
                origin: run.origin.to_string(),
                name: name.to_string(),
                source,
            }
        })?;
        let v = ev.stats[0];
        sap.insert(run.name.to_string(), (v >= 0.0).then_some(v));
        on_eval();
    }
    Ok((sap, no_outputs))
}

/// The row of clip `sid` (its images at `positions` of `gt`) and its objects per frame.
pub fn clip_row(
    gt: &CocoGt,
    sid: usize,
    positions: &[usize],
    per_image: &HashMap<i64, usize>,
    runs: &[Run<'_>],
    opts: &StreamOptions,
    on_eval: &mut dyn FnMut(),
) -> Result<(ClipRow, Vec<f64>), FactorError> {
    let name = gt
        .sequences
        .as_ref()
        .and_then(|s| s.get(sid))
        .cloned()
        .unwrap_or_default();
    let counts: Vec<f64> = positions
        .iter()
        .map(|&i| per_image.get(&gt.images[i].id).copied().unwrap_or(0) as f64)
        .collect();
    let sub = clip_gt(gt, sid, positions);
    let small = sub
        .annotations
        .iter()
        .filter(|an| an.area.unwrap_or(0.0) < SMALL_AREA)
        .count();
    let objects = sub.annotations.len();
    let (sap, no_outputs) = clip_saps(&sub, sid, &name, runs, opts, on_eval)?;
    let ms = mean_std(&counts);
    let dom = |key: &str| dominant(positions.iter().map(|&i| extra_str(gt, i, key)));
    let row = ClipRow {
        sid,
        name,
        frames: positions.len(),
        weather: dom("weather"),
        time_of_day: dom("time_of_day"),
        motion_state: dom("motion_state"),
        objects,
        objects_per_frame_mean: ms.map(|v| v.0),
        objects_per_frame_var: ms.map(|v| v.1 * v.1),
        small_share: (objects > 0).then(|| small as f64 / objects as f64),
        sap,
        no_outputs,
    };
    Ok((row, counts))
}

/// Per run: Spearman and Pearson of mean objects per frame and per-clip sAP over the clips where
/// both are defined.
pub fn correlations(rows: &[ClipRow], runs: &[&str]) -> BTreeMap<String, Correlation> {
    runs.iter()
        .map(|&rname| {
            let (x, y): (Vec<f64>, Vec<f64>) = rows
                .iter()
                .filter_map(|r| Some((r.objects_per_frame_mean?, r.sap.get(rname).copied()??)))
                .unzip();
            let c = Correlation {
                clips: x.len(),
                spearman: spearman(&x, &y),
                pearson: pearson(&x, &y),
            };
            (rname.to_string(), c)
        })
        .collect()
}

/// The clips grouped by `weather+time_of_day` (in name order) with the mean objects per frame and
/// the mean per-clip sAP of each run (clips without ground truth left out).
pub fn groups(rows: &[ClipRow], runs: &[&str]) -> Vec<Group> {
    let mut by: BTreeMap<String, Vec<&ClipRow>> = BTreeMap::new();
    for r in rows {
        by.entry(format!("{}+{}", r.weather, r.time_of_day))
            .or_default()
            .push(r);
    }
    by.into_iter()
        .map(|(group, members)| {
            let objs: Vec<f64> = members
                .iter()
                .filter_map(|r| r.objects_per_frame_mean)
                .collect();
            let sap_mean = runs
                .iter()
                .map(|&rname| {
                    let v: Vec<f64> = members
                        .iter()
                        .filter_map(|r| r.sap.get(rname).copied().flatten())
                        .collect();
                    (rname.to_string(), mean_std(&v).map(|x| x.0))
                })
                .collect();
            Group {
                group,
                clips: members.iter().map(|r| r.name.clone()).collect(),
                objects_per_frame_mean: mean_std(&objs).map(|v| v.0),
                sap_mean,
            }
        })
        .collect()
}

/// The whole analysis: a row per sequence (`positions[sid]`: its images' positions in `gt`, in
/// frame order), the split's object-count variance, the correlations and the groups.
pub fn factor_table(
    gt: &CocoGt,
    positions: &[Vec<usize>],
    runs: &[Run<'_>],
    opts: &StreamOptions,
    on_eval: &mut dyn FnMut(),
) -> Result<FactorTable, FactorError> {
    let per_image = objects_per_image(gt);
    let mut all_counts = Vec::new();
    let mut clips = Vec::with_capacity(positions.len());
    for (sid, pos) in positions.iter().enumerate() {
        let (row, counts) = clip_row(gt, sid, pos, &per_image, runs, opts, on_eval)?;
        all_counts.extend_from_slice(&counts);
        clips.push(row);
    }
    let names: Vec<&str> = runs.iter().map(|r| r.name).collect();
    Ok(FactorTable {
        objects_per_frame_var_split: mean_std(&all_counts).map(|v| v.1 * v.1),
        frames: all_counts.len(),
        correlation: correlations(&clips, &names),
        groups: groups(&clips, &names),
        clips,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(name: &str, weather: &str, obj: Option<f64>, sap: Option<f64>) -> ClipRow {
        ClipRow {
            sid: 0,
            name: name.to_string(),
            frames: 1,
            weather: weather.to_string(),
            time_of_day: "day".to_string(),
            motion_state: "n/a".to_string(),
            objects: 0,
            objects_per_frame_mean: obj,
            objects_per_frame_var: None,
            small_share: None,
            sap: [("a".to_string(), sap)].into_iter().collect(),
            no_outputs: Vec::new(),
        }
    }

    #[test]
    fn dominant_values_break_ties_alphabetically() {
        let v = [
            Some("turning"),
            Some("stop"),
            None,
            Some("turning"),
            Some("stop"),
        ];
        assert_eq!(dominant(v.into_iter()), "stop");
        assert_eq!(dominant([None, None].into_iter()), "n/a");
    }

    #[test]
    fn correlations_and_groups_skip_undefined_clips() {
        let rows = [
            row("c1", "sunny", Some(1.0), Some(0.1)),
            row("c2", "sunny", Some(2.0), Some(0.3)),
            row("c3", "rain", Some(3.0), Some(0.2)),
            row("c4", "rain", Some(4.0), None),
        ];
        let c = correlations(&rows, &["a"]);
        // Three clips: x ranks 1 2 3, y ranks 1 3 2: 1 - 6 * 2 / 24 = 0.5.
        assert_eq!(c["a"].clips, 3);
        assert!((c["a"].spearman.expect("test step") - 0.5).abs() < 1e-12);
        let g = groups(&rows, &["a"]);
        assert_eq!(g.len(), 2);
        assert_eq!(g[0].group, "rain+day");
        assert_eq!(g[0].clips, vec!["c3", "c4"]);
        assert_eq!(g[0].objects_per_frame_mean, Some(3.5));
        assert_eq!(g[0].sap_mean["a"], Some(0.2));
        assert!((g[1].sap_mean["a"].expect("test step") - 0.2).abs() < 1e-12);
    }
}
