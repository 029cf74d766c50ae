//! Streaming AP (SPEC §6.2): pair every ground-truth frame with the latest output finished by its
//! query time, then run one COCO evaluation over the whole annotation file.
//!
//! Mirrors `sAP:det/streaming_eval.py` (identical rule in `sap_toolkit` and StreamYOLO's copy).

use std::collections::BTreeSet;

use dyronet_data::coco::{DropReason, DropReport};
use dyronet_data::{CocoGt, DataError, Detection, StreamResults};
use dyronet_geom::Xyxy;
use serde::Serialize;

use crate::coco::{CocoEvaluation, CocoIndex, DetArea, ImageEvaluation};
use crate::summary::Summary;
use crate::EvalError;

/// Arithmetic of the ltrb → ltwh conversion and of the detection areas.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BoxPrecision {
    /// `F32` when every box coordinate and score in the results is exactly a float32 value (the
    /// file was written from float32 arrays, as the real-time detectors' pickles are), else `F64`.
    /// This reproduces upstream whichever dtype the producer had.
    #[default]
    Auto,
    /// As upstream on float32 arrays: `w = x2 - x1` in float32, area in float32.
    F32,
    /// Everything in f64 (upstream on float64 arrays, e.g. the simulator fed by offline results).
    F64,
}

impl BoxPrecision {
    /// Resolve `Auto` for `results`; `F32` / `F64` are returned as they are.
    pub fn resolve(self, results: &StreamResults) -> Self {
        if self != Self::Auto {
            return self;
        }
        let exact = |v: f64| f64::from(v as f32) == v;
        let all_f32 = results.values().flat_map(|s| &s.results).all(|o| {
            o.bboxes_ltrb.iter().all(|b| b.iter().all(|&v| exact(v)))
                && o.scores.iter().all(|&v| exact(v))
        });
        if all_f32 {
            Self::F32
        } else {
            Self::F64
        }
    }

    fn convert(self, b: [f64; 4], score: f64) -> (dyronet_geom::Ltwh, f64) {
        let xyxy = Xyxy::from_array(b);
        match self {
            Self::F32 => (xyxy.to_ltwh_f32(), f64::from(score as f32)),
            Self::Auto | Self::F64 => (xyxy.to_ltwh(), score),
        }
    }
}

/// Options of the streaming evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StreamOptions {
    /// Frame rate of the annotation (Argoverse-HD: 30).
    pub fps: f64,
    /// Query-time offset in frames: frame `ii` is queried at `(ii - eta) / fps`. −1 removes the lag.
    pub eta: f64,
    pub box_precision: BoxPrecision,
    /// Drop and count bad boxes (non-finite, negative size, unknown label) instead of failing.
    pub lenient: bool,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            fps: 30.0,
            eta: 0.0,
            box_precision: BoxPrecision::Auto,
            lenient: false,
        }
    }
}

/// For each of `n_frames` frames, the index of the latest output whose timestamp is `<=` the
/// frame's query time `(ii - eta) / fps`, or `None` before the first output.
pub fn pair_indices(timestamps: &[f64], n_frames: usize, fps: f64, eta: f64) -> Vec<Option<usize>> {
    let mut out = Vec::with_capacity(n_frames);
    let mut ptr = 0usize;
    for ii in 0..n_frames {
        let t = (ii as f64 - eta) / fps;
        while ptr < timestamps.len() && timestamps[ptr] <= t {
            ptr += 1;
        }
        out.push(ptr.checked_sub(1));
    }
    out
}

/// Association diagnostics, summed over all frames of all sequences.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Assoc {
    /// Frames before the first output (no detections).
    pub miss: u64,
    /// Paired frames whose output was computed on that very frame.
    pub in_time: u64,
    /// Σ (frame index − input frame index) over paired frames: total staleness in frames.
    pub mismatch: i64,
}

/// What pairing produced: the COCO results list plus diagnostics.
#[derive(Debug, Clone, Default)]
pub struct Paired {
    pub detections: Vec<Detection>,
    pub assoc: Assoc,
    pub frames: u64,
    pub warnings: Vec<String>,
    pub dropped: DropReport,
    /// The box arithmetic used (`Auto` resolved).
    pub box_precision: BoxPrecision,
}

/// Pair the outputs of every sequence with its frames and convert the paired boxes to COCO results
/// under each frame's `image_id`. `origin` names the results file in messages.
pub fn pair(
    gt: &CocoGt,
    results: &StreamResults,
    opts: &StreamOptions,
    origin: &str,
) -> Result<Paired, EvalError> {
    if !(opts.fps.is_finite() && opts.fps > 0.0) {
        return Err(EvalError::Invalid(format!(
            "fps must be positive, got {}",
            opts.fps
        )));
    }
    if !opts.eta.is_finite() || opts.eta < -1.0 {
        return Err(EvalError::Invalid(format!(
            "eta must be >= -1, got {}",
            opts.eta
        )));
    }
    let seqs = gt.sequences.as_deref().unwrap_or_default();
    let frames = gt.frames_by_sequence("annotations")?;
    let known: BTreeSet<&str> = seqs.iter().map(String::as_str).collect();
    let unknown: Vec<&str> = results
        .keys()
        .map(String::as_str)
        .filter(|k| !known.contains(k))
        .collect();
    if !unknown.is_empty() {
        return Err(EvalError::Data(DataError::invalid(
            origin,
            format!(
                "{} sequence(s) are not in the annotations' \"sequences\": {}",
                unknown.len(),
                unknown
                    .iter()
                    .map(|s| format!("\"{s}\""))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )));
    }
    let categories: BTreeSet<i64> = gt.categories.iter().map(|c| c.id).collect();
    let precision = opts.box_precision.resolve(results);
    let mut out = Paired {
        box_precision: precision,
        ..Paired::default()
    };
    let missing: Vec<&str> = seqs
        .iter()
        .map(String::as_str)
        .filter(|s| !results.contains_key(*s))
        .collect();
    if !missing.is_empty() {
        out.warnings.push(format!(
            "{} sequence(s) have no outputs in {origin} and count as all-miss: {}",
            missing.len(),
            missing.join(", ")
        ));
    }
    let empty = dyronet_data::SequenceOutputs::default();
    for (sid, name) in seqs.iter().enumerate() {
        let frame_list = &frames[sid];
        let so = results.get(name).unwrap_or(&empty);
        so.validate(frame_list.len(), &format!("{origin}: sequence \"{name}\""))?;
        out.frames += frame_list.len() as u64;
        for (ii, pick) in pair_indices(&so.timestamps, frame_list.len(), opts.fps, opts.eta)
            .into_iter()
            .enumerate()
        {
            let Some(j) = pick else {
                out.assoc.miss += 1;
                continue;
            };
            let ifidx = so.input_fidx[j];
            out.assoc.in_time += u64::from(ii as i64 == ifidx);
            out.assoc.mismatch += ii as i64 - ifidx;
            let image_id = gt.images[frame_list[ii]].id;
            let o = &so.results[j];
            for (b, (&score, &label)) in o.bboxes_ltrb.iter().zip(o.scores.iter().zip(&o.labels)) {
                let (ltwh, score) = precision.convert(*b, score);
                let reason = if !ltwh.is_finite() || !score.is_finite() {
                    Some(DropReason::NonFinite)
                } else if ltwh.w < 0.0 || ltwh.h < 0.0 {
                    Some(DropReason::NegativeSize)
                } else if !categories.contains(&label) {
                    Some(DropReason::UnknownCategory)
                } else {
                    None
                };
                if let Some(r) = reason {
                    if !opts.lenient {
                        return Err(EvalError::Data(DataError::invalid(
                            origin,
                            format!(
                                "sequence \"{name}\" output {j} box {b:?} (score {score}, label {label}): {} (use --lenient to drop and count such boxes)",
                                r.describe()
                            ),
                        )));
                    }
                    *out.dropped.dropped.entry(r).or_default() += 1;
                    continue;
                }
                out.detections.push(Detection {
                    image_id,
                    category_id: label,
                    bbox: ltwh.to_array(),
                    score,
                });
            }
        }
    }
    Ok(out)
}

/// A complete streaming evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct StreamEvaluation {
    pub stats: [f64; 12],
    pub per_category: std::collections::BTreeMap<i64, f64>,
    pub assoc: Assoc,
    pub frames: u64,
    /// mismatch / (frames − miss): the mean staleness of the paired outputs, in frames.
    pub mean_staleness_frames: Option<f64>,
    pub num_paired_detections: usize,
    pub options: StreamOptions,
    pub warnings: Vec<String>,
    pub dropped: DropReport,
    #[serde(skip)]
    pub evaluation: CocoEvaluation,
    #[serde(skip)]
    pub summary: Summary,
}

/// Pair and evaluate. `index` must be built from the same `gt`.
pub fn evaluate(
    gt: &CocoGt,
    index: &CocoIndex,
    results: &StreamResults,
    opts: &StreamOptions,
    origin: &str,
) -> Result<StreamEvaluation, EvalError> {
    evaluate_with_images(gt, index, results, opts, origin).map(|(ev, _)| ev)
}

/// How the detection areas of a pairing are formed (the box arithmetic it used).
pub fn det_area(precision: BoxPrecision) -> DetArea {
    match precision {
        BoxPrecision::F32 => DetArea::F32,
        BoxPrecision::Auto | BoxPrecision::F64 => DetArea::F64,
    }
}

/// The per-image evaluation of a pairing: what sAP accumulates (every frame's paired detections
/// matched against its GT), for bootstrap replicates and subsets
/// ([`crate::bootstrap`]). Its [`ImageEvaluation::accumulate`] is the sAP of [`evaluate`].
pub fn image_evaluation(index: &CocoIndex, paired: &Paired) -> ImageEvaluation {
    index.evaluate_images(&paired.detections, det_area(paired.box_precision))
}

/// [`evaluate`], also returning the per-image evaluation it accumulated.
pub fn evaluate_with_images(
    gt: &CocoGt,
    index: &CocoIndex,
    results: &StreamResults,
    opts: &StreamOptions,
    origin: &str,
) -> Result<(StreamEvaluation, ImageEvaluation), EvalError> {
    let paired = pair(gt, results, opts, origin)?;
    let images = image_evaluation(index, &paired);
    let evaluation = images.accumulate();
    let summary = Summary::from_eval(&evaluation);
    let paired_frames = paired.frames - paired.assoc.miss;
    let ev = StreamEvaluation {
        stats: summary.stats,
        per_category: summary.per_category.clone(),
        assoc: paired.assoc,
        frames: paired.frames,
        mean_staleness_frames: (paired_frames > 0)
            .then(|| paired.assoc.mismatch as f64 / paired_frames as f64),
        num_paired_detections: paired.detections.len(),
        options: StreamOptions {
            box_precision: paired.box_precision,
            ..*opts
        },
        warnings: paired.warnings,
        dropped: paired.dropped,
        evaluation,
        summary,
    };
    Ok((ev, images))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_precision_follows_the_producer_dtype() {
        let mk = |b: [f64; 4], s: f64| {
            let mut r = StreamResults::new();
            let o = dyronet_data::StreamOutput {
                bboxes_ltrb: vec![b],
                scores: vec![s],
                labels: vec![0],
            };
            r.insert(
                "s".into(),
                dyronet_data::SequenceOutputs {
                    timestamps: vec![0.0],
                    input_fidx: vec![0],
                    runtime: None,
                    results: vec![o],
                },
            );
            r
        };
        let f32_file = mk(
            [
                1_797.726_074_218_75,
                535.716_064_453_125,
                1_919.0,
                723.625_061_035_156_2,
            ],
            0.5,
        );
        assert_eq!(BoxPrecision::Auto.resolve(&f32_file), BoxPrecision::F32);
        let f64_file = mk([655.38, 576.11, 997.69, 1186.7], 0.7403);
        assert_eq!(BoxPrecision::Auto.resolve(&f64_file), BoxPrecision::F64);
        assert_eq!(BoxPrecision::F32.resolve(&f64_file), BoxPrecision::F32);
    }

    #[test]
    fn boundary_is_inclusive() {
        let ts = [1.0 / 30.0];
        assert_eq!(pair_indices(&ts, 2, 30.0, 0.0), vec![None, Some(0)]);
    }

    #[test]
    fn f64_accumulation_decides_the_boundary() {
        // 0.1 + 0.1 + 0.1 = 0.30000000000000004 > 9/30: frame 9 still sees the second output.
        let ts = [0.1, 0.1 + 0.1, 0.1 + 0.1 + 0.1];
        let p = pair_indices(&ts, 10, 30.0, 0.0);
        assert_eq!(p[9], Some(1));
        assert_eq!(p[6], Some(1));
        assert_eq!(p[5], Some(0));
    }
}

#[cfg(test)]
mod prop {
    use super::pair_indices;
    use proptest::prelude::*;

    /// Plain reference: the last output (largest index) whose timestamp is <= the query time.
    fn reference(ts: &[f64], n: usize, fps: f64, eta: f64) -> Vec<Option<usize>> {
        (0..n)
            .map(|ii| {
                let t = (ii as f64 - eta) / fps;
                ts.iter().rposition(|&s| s <= t)
            })
            .collect()
    }

    proptest! {
        #[test]
        fn pointer_equals_reference(mut ts in proptest::collection::vec(0.0..3.0f64, 0..40), n in 0usize..90,
                                    eta in prop_oneof![Just(0.0), Just(-1.0), 0.0..2.0f64], fps in prop_oneof![Just(30.0), 5.0..60.0f64],
                                    snap in any::<bool>()) {
            ts.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
            if snap {
                // Put outputs exactly on frame times to exercise the `<=`.
                for s in &mut ts { *s = (*s * fps).floor() / fps; }
            }
            prop_assert_eq!(pair_indices(&ts, n, fps, eta), reference(&ts, n, fps, eta));
        }
    }
}

/// Every output's detections keyed by the image it was **computed on** (its `input_fidx`), as a
/// COCO results list: turns a streaming run back into offline detections (for the offline AP and
/// the next-frame proxy of the same run). Boxes are converted like [`pair`] converts them.
pub fn outputs_as_offline_detections(
    gt: &CocoGt,
    results: &StreamResults,
    precision: BoxPrecision,
) -> Result<Vec<Detection>, EvalError> {
    let precision = precision.resolve(results);
    let frames = gt.frames_by_sequence("annotations")?;
    let seqs = gt.sequences.as_deref().unwrap_or_default();
    let mut out = Vec::new();
    for (sid, name) in seqs.iter().enumerate() {
        let Some(so) = results.get(name) else {
            continue;
        };
        so.validate(frames[sid].len(), &format!("sequence \"{name}\""))?;
        for (o, &k) in so.results.iter().zip(&so.input_fidx) {
            let image_id = gt.images[frames[sid][k as usize]].id;
            for (b, (&score, &label)) in o.bboxes_ltrb.iter().zip(o.scores.iter().zip(&o.labels)) {
                let (ltwh, score) = precision.convert(*b, score);
                out.push(Detection {
                    image_id,
                    category_id: label,
                    bbox: ltwh.to_array(),
                    score,
                });
            }
        }
    }
    Ok(out)
}
