//! Bootstrap confidence intervals of COCO / sAP stats over clips, paired between strategies, and
//! the stats of a subset of frames (SPEC issue 17 item 6).
//!
//! **Clips** are the resampling unit: frames within a few seconds of each other are dependent, so
//! resampling single frames would make the intervals too narrow. [`Clips::from_sequences`] cuts
//! every sequence (its frames in file order, as the sAP evaluators take them) into consecutive
//! clips of `clip_frames` frames; a last, shorter clip is kept when it has at least half a clip
//! (`2 * rest >= clip_frames`), else its frames join the previous clip; a sequence shorter than
//! half a clip is one clip. [`clip_frames`] turns seconds into frames (default 2 s at the stream's
//! rate, 30 FPS on Argoverse-HD: 60 frames).
//!
//! **Replicates.** Replicate `r` draws as many clips as there are, uniformly with replacement
//! (SplitMix64 seeded with `seed`, `below(K)` for each draw, replicates one after the other), and
//! accumulates pycocotools' per-image evaluation over the multiset of the drawn clips' images (an
//! image drawn twice counts twice: [`ImageEvaluation::accumulate_multiset`], which states the
//! order rule for equal scores). Matching runs once per strategy; a replicate only accumulates.
//! A replicate's stats depend on the multiset of drawn clips, not on the order of the draws.
//! Every clip once is the full data, bit for bit.
//!
//! **Paired** intervals: every strategy is accumulated over the same replicates, and the interval
//! of sAP(A) − sAP(B) is taken from the per-replicate differences. Intervals are percentile
//! intervals: `np.percentile(values, [(100 − L) / 2, (100 + L) / 2])` with numpy's default linear
//! interpolation, `L` the level in percent (95). A stat that is −1 in a replicate (no
//! non-ignored GT of its area range among the drawn clips) is left out of that stat's interval;
//! `replicates_used` says how many took part.

use std::ops::Range;

use dyronet_data::samples::SplitMix64;
use dyronet_data::{CocoGt, StreamResults};
use rayon::prelude::*;
use serde::Serialize;

use crate::coco::{ImageEvaluation, Scratch};
use crate::stream::{self, StreamOptions};
use crate::summary::Summary;
use crate::{CocoIndex, EvalError};

/// The stats the intervals are given for: the first six of pycocotools' summary, in its order.
pub const HEADLINE: [&str; 6] = ["AP", "AP50", "AP75", "APs", "APm", "APl"];

/// The maxDets value of the headline stats (pycocotools' `summarize`).
const HEADLINE_MAX_DETS: usize = 100;

/// The default clip length in seconds.
pub const DEFAULT_CLIP_S: f64 = 2.0;

/// Frames per clip: `clip_s * fps` rounded to the nearest whole frame, at least 1.
pub fn clip_frames(clip_s: f64, fps: f64) -> Result<usize, EvalError> {
    if !(clip_s.is_finite() && clip_s > 0.0 && fps.is_finite() && fps > 0.0) {
        return Err(EvalError::Invalid(format!(
            "a clip needs a positive length and frame rate, got {clip_s} s at {fps} FPS"
        )));
    }
    Ok(((clip_s * fps).round() as usize).max(1))
}

/// The clips of a sequence of `n` frames as ranges of frame indices (the module's rule: full clips
/// of `clip_frames`; a rest of at least half a clip is a clip of its own, a shorter one joins the
/// previous clip). `clip_frames` must be positive.
pub fn split_sequence(n: usize, clip_frames: usize) -> Vec<Range<usize>> {
    assert!(clip_frames > 0, "clip_frames must be positive");
    let full = n / clip_frames;
    let rest = n % clip_frames;
    let mut out: Vec<Range<usize>> = (0..full)
        .map(|c| c * clip_frames..(c + 1) * clip_frames)
        .collect();
    if rest > 0 {
        match out.last_mut() {
            Some(last) if 2 * rest < clip_frames => last.end = n,
            _ => out.push(full * clip_frames..n),
        }
    }
    out
}

/// A partition of an index's images into clips.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Clips {
    /// Each clip's images as positions in the index's image order.
    clips: Vec<Vec<u32>>,
    clip_frames: usize,
    num_images: usize,
}

impl Clips {
    /// Every sequence of `gt` (needs `sequences` and a `sid` per image) cut into clips of
    /// `clip_frames` frames by the module's rule. `index` must be built from `gt`.
    pub fn from_sequences(
        gt: &CocoGt,
        index: &CocoIndex,
        clip_frames: usize,
    ) -> Result<Self, EvalError> {
        if clip_frames == 0 {
            return Err(EvalError::Invalid("clip_frames must be positive".into()));
        }
        let frames = gt.frames_by_sequence("annotations")?;
        let mut clips = Vec::new();
        for seq in &frames {
            for r in split_sequence(seq.len(), clip_frames) {
                clips.push(seq[r].iter().map(|&i| gt.images[i].id).collect::<Vec<_>>());
            }
        }
        Self::from_image_ids(index, clip_frames, &clips)
    }

    /// Clips given as lists of image ids; together they must hold every image of `index` exactly
    /// once. `clip_frames` is the nominal clip length (reported, not checked).
    pub fn from_image_ids(
        index: &CocoIndex,
        clip_frames: usize,
        clips: &[Vec<i64>],
    ) -> Result<Self, EvalError> {
        let n = index.num_images();
        let mut seen = vec![false; n];
        let mut out = Vec::with_capacity(clips.len());
        for (c, ids) in clips.iter().enumerate() {
            let mut pos = Vec::with_capacity(ids.len());
            for &id in ids {
                let p = index.image_position(id).ok_or_else(|| {
                    EvalError::Invalid(format!("clip {c}: image id {id} is not in the annotations"))
                })?;
                if std::mem::replace(&mut seen[p], true) {
                    return Err(EvalError::Invalid(format!(
                        "clip {c}: image id {id} is in more than one clip (or twice)"
                    )));
                }
                pos.push(p as u32);
            }
            if !pos.is_empty() {
                out.push(pos);
            }
        }
        if let Some(p) = seen.iter().position(|&s| !s) {
            return Err(EvalError::Invalid(format!(
                "image id {} is in no clip: clips must cover every image",
                index.image_ids()[p]
            )));
        }
        if out.is_empty() {
            return Err(EvalError::Invalid(
                "no clips: the annotations have no image".into(),
            ));
        }
        Ok(Self {
            clips: out,
            clip_frames,
            num_images: n,
        })
    }

    pub fn len(&self) -> usize {
        self.clips.len()
    }

    pub fn is_empty(&self) -> bool {
        self.clips.is_empty()
    }

    pub fn clip_frames(&self) -> usize {
        self.clip_frames
    }

    /// The number of frames of every clip.
    pub fn sizes(&self) -> Vec<usize> {
        self.clips.iter().map(Vec::len).collect()
    }

    /// Per image position: how often the clips `draws` (clip indices, repeats allowed) hold it.
    pub fn counts(&self, draws: &[u32]) -> Vec<u32> {
        let mut counts = vec![0u32; self.num_images];
        self.add_counts(draws, &mut counts);
        counts
    }

    fn add_counts(&self, draws: &[u32], counts: &mut [u32]) {
        for &c in draws {
            for &i in &self.clips[c as usize] {
                counts[i as usize] += 1;
            }
        }
    }

    /// The draws of `replicates` replicates from `seed` (the module's rule).
    pub fn draws(&self, replicates: usize, seed: u64) -> Vec<Vec<u32>> {
        let k = self.clips.len();
        let mut rng = SplitMix64::new(seed);
        (0..replicates)
            .map(|_| (0..k).map(|_| rng.below(k as u64) as u32).collect())
            .collect()
    }
}

/// Bootstrap settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BootstrapOptions {
    pub replicates: usize,
    pub seed: u64,
    /// Interval level in percent.
    pub level_percent: f64,
}

impl Default for BootstrapOptions {
    fn default() -> Self {
        Self {
            replicates: 2000,
            seed: 0,
            level_percent: 95.0,
        }
    }
}

/// The interval of one stat.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Interval {
    /// One of [`HEADLINE`].
    pub stat: &'static str,
    /// On the full data (every clip once); `None` where the stat is undefined (−1).
    pub estimate: Option<f64>,
    /// The percentile interval; `None` when no replicate has the stat defined.
    pub lo: Option<f64>,
    pub hi: Option<f64>,
    /// Replicates in which the stat was defined (the others are left out).
    pub replicates_used: usize,
}

/// Intervals of the six headline stats (of one strategy, or of a difference of two).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Intervals {
    /// In [`HEADLINE`] order.
    pub stats: Vec<Interval>,
    /// Replicates drawn.
    pub replicates: usize,
    pub clips: usize,
    /// Nominal frames per clip.
    pub clip_frames: usize,
    pub seed: u64,
    pub level_percent: f64,
}

impl Intervals {
    /// The interval of `stat` (a [`HEADLINE`] name).
    pub fn get(&self, stat: &str) -> Option<&Interval> {
        self.stats.iter().find(|i| i.stat == stat)
    }
}

/// A paired comparison: sAP(A) − sAP(B) and each strategy's own intervals, on the same replicates.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairedBootstrap {
    pub difference: Intervals,
    pub a: Intervals,
    pub b: Intervals,
}

/// The headline stats of several evaluations on the full data and on every replicate (the same
/// replicates for all: paired). Intervals of one evaluation or of a difference are read from it,
/// so comparing many pairs accumulates each evaluation only once per replicate.
#[derive(Debug, Clone)]
pub struct Replicates {
    /// Per evaluation: the headline stats on the full data.
    full: Vec<[f64; 6]>,
    /// Per evaluation, per replicate.
    reps: Vec<Vec<[f64; 6]>>,
    clips: usize,
    clip_frames: usize,
    opts: BootstrapOptions,
}

/// The headline stats of an accumulation.
fn headline(e: &crate::CocoEvaluation) -> [f64; 6] {
    crate::summary::ap_stats(e)
}

impl Replicates {
    /// Accumulate every evaluation over the full data and over `opts.replicates` replicates of
    /// `clips`. The evaluations must come from the same index (images, categories, parameters).
    /// Replicates run in parallel (rayon); the result does not depend on the thread count.
    pub fn compute(
        evals: &[&ImageEvaluation],
        clips: &Clips,
        opts: &BootstrapOptions,
    ) -> Result<Self, EvalError> {
        if opts.replicates == 0 {
            return Err(EvalError::Invalid(
                "the bootstrap needs at least one replicate".into(),
            ));
        }
        if !(opts.level_percent > 0.0 && opts.level_percent < 100.0) {
            return Err(EvalError::Invalid(format!(
                "the interval level must be in (0, 100) percent, got {}",
                opts.level_percent
            )));
        }
        for e in evals {
            if e.num_images() != clips.num_images {
                return Err(EvalError::Invalid(format!(
                    "the clips cover {} images, an evaluation has {}: not the same annotations",
                    clips.num_images,
                    e.num_images()
                )));
            }
            if e.cat_ids() != evals[0].cat_ids() || e.params() != evals[0].params() {
                return Err(EvalError::Invalid(
                    "evaluations to compare must come from the same annotations and parameters"
                        .into(),
                ));
            }
        }
        let full = evals.iter().map(|e| headline(&e.accumulate())).collect();
        let draws = clips.draws(opts.replicates, opts.seed);
        let per_rep: Vec<Vec<[f64; 6]>> = draws
            .par_iter()
            .map_init(
                || (Scratch::default(), vec![0u32; clips.num_images]),
                |(scratch, counts), d| {
                    counts.fill(0);
                    clips.add_counts(d, counts);
                    evals
                        .iter()
                        .map(|e| {
                            headline(&e.accumulate_impl(
                                Some(counts),
                                Some(scratch),
                                Some(HEADLINE_MAX_DETS),
                            ))
                        })
                        .collect()
                },
            )
            .collect();
        let reps = (0..evals.len())
            .map(|i| per_rep.iter().map(|r| r[i]).collect())
            .collect();
        Ok(Self {
            full,
            reps,
            clips: clips.len(),
            clip_frames: clips.clip_frames,
            opts: *opts,
        })
    }

    /// The number of evaluations.
    pub fn len(&self) -> usize {
        self.full.len()
    }

    pub fn is_empty(&self) -> bool {
        self.full.is_empty()
    }

    /// The headline stats of evaluation `i` on the full data (−1 where undefined).
    pub fn full(&self, i: usize) -> [f64; 6] {
        self.full[i]
    }

    /// The headline stats of evaluation `i` in every replicate (−1 where undefined).
    pub fn replicate_stats(&self, i: usize) -> &[[f64; 6]] {
        &self.reps[i]
    }

    /// The intervals of evaluation `i`'s own stats.
    pub fn single(&self, i: usize) -> Intervals {
        self.intervals(|s| {
            let f = self.full[i][s];
            let v: Vec<f64> = self.reps[i]
                .iter()
                .map(|r| r[s])
                .filter(|&x| defined(x))
                .collect();
            (defined(f).then_some(f), v)
        })
    }

    /// The intervals of stat(`i`) − stat(`j`), paired per replicate.
    pub fn difference(&self, i: usize, j: usize) -> Intervals {
        self.intervals(|s| {
            let (fa, fb) = (self.full[i][s], self.full[j][s]);
            let v: Vec<f64> = self.reps[i]
                .iter()
                .zip(&self.reps[j])
                .filter(|(a, b)| defined(a[s]) && defined(b[s]))
                .map(|(a, b)| a[s] - b[s])
                .collect();
            ((defined(fa) && defined(fb)).then_some(fa - fb), v)
        })
    }

    fn intervals(&self, per_stat: impl Fn(usize) -> (Option<f64>, Vec<f64>)) -> Intervals {
        let q_lo = (100.0 - self.opts.level_percent) / 2.0;
        let q_hi = (100.0 + self.opts.level_percent) / 2.0;
        let stats = HEADLINE
            .iter()
            .enumerate()
            .map(|(s, &stat)| {
                let (estimate, mut v) = per_stat(s);
                v.sort_by(f64::total_cmp);
                Interval {
                    stat,
                    estimate,
                    lo: percentile_sorted(&v, q_lo),
                    hi: percentile_sorted(&v, q_hi),
                    replicates_used: v.len(),
                }
            })
            .collect();
        Intervals {
            stats,
            replicates: self.opts.replicates,
            clips: self.clips,
            clip_frames: self.clip_frames,
            seed: self.opts.seed,
            level_percent: self.opts.level_percent,
        }
    }
}

/// A pycocotools stat is −1 where undefined, else in [0, 1].
fn defined(v: f64) -> bool {
    v > -1.0
}

/// `np.percentile(sorted, q)` (q in percent) with the default linear method: the virtual index
/// `(n − 1) · q / 100` between the two order statistics around it, interpolated as numpy's
/// `_lerp` does (from the upper one when the fraction is at least one half). `None` when empty.
pub fn percentile_sorted(sorted: &[f64], q: f64) -> Option<f64> {
    let n = sorted.len();
    if n == 0 {
        return None;
    }
    let h = (n - 1) as f64 * (q / 100.0);
    let i = (h.floor() as usize).min(n - 1);
    if i + 1 >= n {
        return Some(sorted[n - 1]);
    }
    let t = h - i as f64;
    let (a, b) = (sorted[i], sorted[i + 1]);
    let d = b - a;
    Some(if t >= 0.5 {
        b - d * (1.0 - t)
    } else {
        a + d * t
    })
}

/// The intervals of one evaluation's stats.
pub fn bootstrap(
    e: &ImageEvaluation,
    clips: &Clips,
    opts: &BootstrapOptions,
) -> Result<Intervals, EvalError> {
    Ok(Replicates::compute(&[e], clips, opts)?.single(0))
}

/// The paired bootstrap of stat(A) − stat(B), with A's and B's own intervals.
pub fn paired_bootstrap(
    a: &ImageEvaluation,
    b: &ImageEvaluation,
    clips: &Clips,
    opts: &BootstrapOptions,
) -> Result<PairedBootstrap, EvalError> {
    let r = Replicates::compute(&[a, b], clips, opts)?;
    Ok(PairedBootstrap {
        difference: r.difference(0, 1),
        a: r.single(0),
        b: r.single(1),
    })
}

/// The summary (12 stats, per-category AP) on a subset of the images: pycocotools with
/// `params.imgIds` set to `image_ids` (repeats count once). An id outside the index is an error.
pub fn subset_summary(
    e: &ImageEvaluation,
    index: &CocoIndex,
    image_ids: &[i64],
) -> Result<Summary, EvalError> {
    let mut counts = vec![0u32; index.num_images()];
    for &id in image_ids {
        let p = index.image_position(id).ok_or_else(|| {
            EvalError::Invalid(format!("image id {id} is not in the annotations"))
        })?;
        counts[p] = 1;
    }
    Ok(Summary::from_eval(&e.accumulate_multiset(&counts)?))
}

/// The ids of the images whose extra field `field` is the string `value` (e.g. `motion_state` =
/// `turning` in the synthetic world's annotations), in file order.
pub fn image_ids_where(gt: &CocoGt, field: &str, value: &str) -> Vec<i64> {
    gt.images
        .iter()
        .filter(|im| im.extra.get(field).and_then(serde_json::Value::as_str) == Some(value))
        .map(|im| im.id)
        .collect()
}

/// Pair two streaming runs with the frames of `gt` and bootstrap the difference of their sAP
/// (A − B) over `clips`. `index` must be built from `gt`.
pub fn compare_streams(
    gt: &CocoGt,
    index: &CocoIndex,
    a: (&StreamResults, &str),
    b: (&StreamResults, &str),
    opts: &StreamOptions,
    clips: &Clips,
    bopts: &BootstrapOptions,
) -> Result<PairedBootstrap, EvalError> {
    let ea = stream::image_evaluation(index, &stream::pair(gt, a.0, opts, a.1)?);
    let eb = stream::image_evaluation(index, &stream::pair(gt, b.0, opts, b.1)?);
    paired_bootstrap(&ea, &eb, clips, bopts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequences_split_by_the_half_clip_rule() {
        assert_eq!(split_sequence(120, 60), vec![0..60, 60..120]);
        // A rest of 30 = half a clip is kept; 29 joins the previous clip.
        assert_eq!(split_sequence(150, 60), vec![0..60, 60..120, 120..150]);
        assert_eq!(split_sequence(149, 60), vec![0..60, 60..149]);
        // Shorter than a clip: one clip, however short.
        assert_eq!(split_sequence(10, 60), vec![0..10]);
        assert_eq!(split_sequence(0, 60), Vec::<Range<usize>>::new());
        assert_eq!(split_sequence(3, 1), vec![0..1, 1..2, 2..3]);
    }

    #[test]
    fn clip_length_rounds_to_frames() {
        assert_eq!(clip_frames(2.0, 30.0).expect("valid"), 60);
        assert_eq!(clip_frames(2.0, 12.0).expect("valid"), 24);
        assert_eq!(clip_frames(0.01, 30.0).expect("valid"), 1);
        assert!(clip_frames(0.0, 30.0).is_err());
        assert!(clip_frames(2.0, f64::NAN).is_err());
    }

    #[test]
    fn percentiles_are_numpys_linear_ones() {
        // np.percentile(np.arange(101.0), [2.5, 97.5]) = [2.5, 97.5]
        let v: Vec<f64> = (0..101).map(f64::from).collect();
        assert_eq!(percentile_sorted(&v, 2.5), Some(2.5));
        assert_eq!(percentile_sorted(&v, 97.5), Some(97.5));
        // Index 0.2 * 3 = 0.6 between 10 and 20: 20 - 10 * 0.4 = 16 (numpy 16.0).
        assert_eq!(
            percentile_sorted(&[10.0, 20.0, 30.0, 40.0], 20.0),
            Some(16.0)
        );
        assert_eq!(percentile_sorted(&[5.0], 2.5), Some(5.0));
        assert_eq!(percentile_sorted(&[], 50.0), None);
        assert_eq!(percentile_sorted(&[1.0, 2.0], 100.0), Some(2.0));
    }
}
