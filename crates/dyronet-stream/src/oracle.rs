//! The streaming oracle (`streaming-oracle[:W]`): with hindsight (it reads the ground truth), a
//! branch per window of W consecutive frames, chosen through the very simulator, clock, runtime
//! models and output source every other strategy runs on, so that a switch costs exactly what the
//! runtime pays for it (the schedule's phase, a StreamYOLO buffer that the other branch did not
//! fill, the extra work [`OutputSource::extra_runtime_s`] charges). It estimates how much
//! streaming AP a router could gain over the best fixed branch; it is **not a bound**: the search
//! is greedy and optimises a per-window stand-in, while sAP does not decompose per frame.
//!
//! # The search
//! Sequence by sequence (runtime draws continue across sequences, so sequence q is searched from
//! the draw state the decided sequences before it leave), window by window j = 0, 1, … of frames
//! `[jW, (j+1)W)`: for each candidate branch k, the sequence is simulated from its start with the
//! decisions fixed so far on windows `< j`, k on window j and a **continuation** on the next
//! windows, up to the query time of the last scored frame, and the **stand-in** is computed over
//! the scored frames. The candidate with the best stand-in is fixed for window j.
//!
//! * Scored frames: windows j … j + `lookahead` (default 1), and at least ⌈ρ⌉ + 1 frames past
//!   window j, ρ the slowest branch's mean runtime in frames, so that what a candidate starts
//!   late in the window is paired within them (a window's first frames are mostly paired with
//!   outputs started before it).
//! * Continuation [`Continuation::EachBranch`] (default): every branch is tried on the windows
//!   after j that the scored frames reach, held over all of them, and k is scored by its best
//!   continuation (K² simulations per window): k is judged by what it leads to at best, not by
//!   what it does when kept past a change of motion. [`Continuation::Keep`]: k is kept there (K
//!   simulations per window). On the demo's world (3 × 120 frames, StreamYOLO-nano 69 ms / -tiny
//!   181 ms, their cached offline detections) `EachBranch` found the higher sAP at every window
//!   tried (W = 1, 2, 4, 8; at W = 4: 0.0289 against 0.0277, fixed nano 0.0267) for a quarter
//!   more distinct network outputs (355 against 282; the two fixed runs take 237 together).
//! * Stand-in: the COCO AP@[.5:.95] (pycocotools' stat 0, through `dyronet_eval`, area "all",
//!   100 detections per image) of the outputs the streaming pairing gives the scored frames (the
//!   latest output finished by each frame's query time `(ii − η)/fps`, as sAP pairs them),
//!   against those frames' ground truth only. It is sAP's own formula on the frames the decision
//!   affects, so it weighs what sAP weighs: a stale box on a moving object loses IoU and fails the
//!   high thresholds before it fails 0.5 (AP50 would not see the moderate staleness a faster
//!   branch saves), detections are ranked by score, so low-score clutter costs little (a
//!   score-weighted TP − FP count would punish the hundred low-score boxes per frame that a
//!   0.01 threshold keeps), and frames before the first output count as misses. It is cheap
//!   (one small evaluation per simulation). Scoring the whole sequence up to the scored frames
//!   instead (the decided frames as the ranking context the window's boxes meet in sAP) was no
//!   better on the world above (sAP within ±0.002 of it) and 2.5–7.5 times slower.
//! * Ties (equal stand-ins; every candidate when the frames have no ground truth, where the AP is
//!   undefined and no simulation runs) go to the faster branch (lower mean runtime), then the
//!   lower index.
//!
//! # Cost
//! Each simulation replays the sequence from its start (correct by construction: the source sees
//! every processed frame in order, with the history it really has), so a sequence of n frames
//! costs ⌈n/W⌉ × K² simulations (K with [`Continuation::Keep`]) of at most n frames each: about
//! 0.1 s in all for 3 sequences × 120 frames and 2 branches (release build, cached detections of
//! ~110 boxes per frame). The network outputs come from the source: a memoised live source
//! (`LiveSource::memoize`) computes each distinct (branch, frame, support) output once, and the
//! replayed prefix costs look-ups only.
//!
//! # Result
//! The decisions as a [`TablePolicy`] (every image id of every sequence → its window's branch;
//! [`TablePolicy::to_json`] writes the `table:FILE.json` format), and the [`Simulation`] of that
//! table through [`simulate_with`] from the draw state the oracle started with: the caller scores
//! it with true sAP, and replaying the table later gives the identical simulation.

use std::collections::HashMap;
use std::ops::Range;

use dyronet_data::{CocoGt, Detection, SequenceOutputs};
use dyronet_eval::coco::CocoIndex;
use dyronet_eval::params::{AreaRange, Params};
use dyronet_eval::summary::Summary;
use serde::Serialize;

use crate::policy::{FrameContext, NoFeatures, Policy, TablePolicy};
use crate::runtime::{RuntimeModel, RuntimeSampler};
use crate::sim::{
    check_inputs, simulate_with, CacheSource, CachedBranch, Candidate, Collect, OutputSource, Run,
    SimOptions, Simulation,
};
use crate::StreamError;

/// The default window, frames per decision (0.13 s at 30 fps): short enough to follow a change of
/// motion, a quarter of the simulations of a decision per frame (a branch slower than a frame
/// gets a candidate frame every 2–5 frames anyway, so most one-frame windows decide nothing),
/// and on the demo's world the best sAP of W = 1, 2, 4 and 8 with the default continuation
/// (0.0285, 0.0275, 0.0289, 0.0271; see the module docs).
pub const DEFAULT_WINDOW: usize = 4;

/// What the search assumes after the decided window (see the [module docs](self)).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Continuation {
    /// The candidate branch is kept on the lookahead windows.
    Keep,
    /// Every branch is tried on the lookahead windows (held over all of them); a candidate
    /// scores its best continuation.
    #[default]
    EachBranch,
}

/// Options of the search.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OracleOptions {
    /// Frames per decision (≥ 1; 1 = a decision per frame).
    pub window: usize,
    /// Windows after the decided one whose frames are scored too (the scored frames reach at
    /// least the slowest branch's latency past the window whatever this is).
    pub lookahead: usize,
    pub continuation: Continuation,
    /// The query offset of the pairing, in frames, as the sAP evaluation that will score the run
    /// uses it (frame ii is queried at (ii − eta)/fps; default 0).
    pub eta: f64,
    /// After a sequence's windows are decided, compare the decisions with every branch held
    /// over the whole sequence on the stand-in of all its frames and keep the best (default
    /// on: the greedy search looks a window ahead only).
    pub sequence_check: bool,
}

impl Default for OracleOptions {
    fn default() -> Self {
        Self {
            window: DEFAULT_WINDOW,
            lookahead: 1,
            continuation: Continuation::EachBranch,
            eta: 0.0,
            sequence_check: true,
        }
    }
}

impl OracleOptions {
    /// The options of `streaming-oracle:W`.
    pub fn with_window(window: usize) -> Self {
        Self {
            window,
            ..Self::default()
        }
    }

    fn check(&self) -> Result<(), StreamError> {
        if self.window == 0 {
            return Err(StreamError::invalid(
                "streaming oracle: the window must be at least 1 frame",
            ));
        }
        if !(self.eta.is_finite() && self.eta >= -1.0) {
            return Err(StreamError::invalid(format!(
                "streaming oracle: eta must be >= -1, got {}",
                self.eta
            )));
        }
        Ok(())
    }
}

/// Counts of the search.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct OracleStats {
    /// Windows decided, over all sequences.
    pub windows: usize,
    /// Windows whose scored frames have no ground truth (decided by the tie rule, unsimulated).
    pub windows_without_gt: usize,
    /// Windows where the best stand-in was shared by another candidate (the tie rule decided).
    pub ties: usize,
    /// Simulations of a candidate (each a replay of the sequence up to the scored frames).
    pub simulations: usize,
    /// Windows per branch.
    pub windows_per_branch: Vec<usize>,
    /// Sequences where a branch held throughout beat the greedy decisions on the stand-in
    /// (the sequence check).
    pub sequences_replaced: usize,
}

/// Where the search is, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OracleProgress {
    pub sequence_index: usize,
    pub sequences: usize,
    /// Windows of this sequence decided so far.
    pub window: usize,
    pub windows: usize,
}

/// What [`streaming_oracle`] found.
#[derive(Debug, Clone)]
pub struct StreamingOracle {
    /// Every image id of every sequence → the branch of its window.
    pub table: TablePolicy,
    /// Per sequence (annotation order), the branch of each window.
    pub decisions: Vec<Vec<usize>>,
    /// The table run through [`simulate_with`]: what the caller scores with sAP.
    pub simulation: Simulation,
    pub stats: OracleStats,
    pub options: OracleOptions,
}

/// The policy of a search step: window j's branch for every frame of window j (the last
/// decision for frames past the decided ones).
struct WindowPolicy<'d> {
    window: usize,
    decisions: &'d [usize],
}

impl Policy for WindowPolicy<'_> {
    fn name(&self) -> String {
        "streaming-oracle search".into()
    }
    fn choose(&mut self, ctx: &FrameContext<'_>) -> Result<usize, StreamError> {
        let j = (ctx.frame / self.window).min(self.decisions.len().saturating_sub(1));
        self.decisions
            .get(j)
            .copied()
            .ok_or_else(|| StreamError::invalid("internal: no decisions"))
    }
}

/// The search over one sequence's windows, with what every simulation of it shares.
struct Search<'a> {
    names: &'a [String],
    runtimes: &'a [RuntimeModel],
    opts: &'a SimOptions,
    oracle: &'a OracleOptions,
    /// Candidates in tie-break order: mean runtime, then index.
    order: Vec<usize>,
    params: Params,
}

impl Search<'_> {
    /// Simulate sequence `c` with `decisions` from `samplers` (and the source's draw state
    /// `draw`), up to `until` (or entirely with nothing collected).
    fn simulate(
        &self,
        c: &Candidate<'_>,
        decisions: &[usize],
        samplers: &[RuntimeSampler],
        source: &mut dyn OutputSource,
        draw: Option<&crate::sim::DrawState>,
        collect: Collect,
    ) -> Result<(SequenceOutputs, Vec<RuntimeSampler>), StreamError> {
        if let Some(d) = draw {
            source.restore_draw_state(d);
        }
        let mut policy = WindowPolicy {
            window: self.oracle.window,
            decisions,
        };
        let mut run = Run::new(
            self.names,
            self.runtimes,
            &mut policy,
            &NoFeatures,
            self.opts.fps,
        );
        run.samplers = samplers.to_vec();
        let (_, out) = run.sequence(c, source, self.opts.schedule, collect)?;
        Ok((out, run.samplers))
    }

    /// The stand-in: COCO AP@[.5:.95] of the outputs paired with the frames `span` of sequence
    /// `c`, against their ground truth `index`.
    fn stand_in(
        &self,
        out: &SequenceOutputs,
        c: &Candidate<'_>,
        span: Range<usize>,
        index: &CocoIndex,
    ) -> f64 {
        let mut dets = Vec::new();
        for ii in span {
            // SPEC §6.2: the latest output whose timestamp is <= (ii - eta) / fps (the outputs
            // are in completion order).
            let t = (ii as f64 - self.oracle.eta) / self.opts.fps;
            let Some(j) = out.timestamps.partition_point(|&s| s <= t).checked_sub(1) else {
                continue;
            };
            let o = &out.results[j];
            for ((b, &score), &label) in o.bboxes_ltrb.iter().zip(&o.scores).zip(&o.labels) {
                dets.push(Detection {
                    image_id: c.image_ids[ii],
                    category_id: label,
                    bbox: [b[0], b[1], b[2] - b[0], b[3] - b[1]],
                    score,
                });
            }
        }
        Summary::from_eval(&index.evaluate(&dets)).stats[0]
    }
}

/// The ground truth of some frames as an annotation file of their own (for the stand-in).
fn frames_gt(
    gt: &CocoGt,
    positions: &[usize],
    by_image: &HashMap<i64, Vec<usize>>,
) -> Option<CocoGt> {
    let mut images = Vec::with_capacity(positions.len());
    let mut annotations = Vec::new();
    for &p in positions {
        let mut im = gt.images[p].clone();
        im.extra.clear();
        if let Some(anns) = by_image.get(&im.id) {
            annotations.extend(anns.iter().map(|&a| gt.annotations[a].clone()));
        }
        images.push(im);
    }
    // Without a non-crowd GT box the AP is undefined for every candidate.
    annotations.iter().any(|a| !a.iscrowd).then(|| CocoGt {
        images,
        annotations,
        categories: gt.categories.clone(),
        sequences: None,
        seq_dirs: None,
    })
}

/// The streaming oracle over every sequence of `gt` (see the [module docs](self)): the same
/// inputs as [`simulate_with`] — branch `names`, their runtime models, the output source (a
/// memoised live source, or [`CacheSource`] over cached detections) and the simulation options —
/// plus the search's options. The decision rule is charged nothing (like `fixed` and `table`):
/// give the runtimes of the branches alone.
///
/// A source whose [`OutputSource::extra_runtime_s`] draws runtimes must implement
/// [`OutputSource::draw_state`], so that every simulation of a sequence draws the same extra
/// runtimes and the final simulation starts from the draws the oracle started with.
pub fn streaming_oracle(
    gt: &CocoGt,
    names: &[String],
    runtimes: &[RuntimeModel],
    source: &mut dyn OutputSource,
    opts: &SimOptions,
    oracle: &OracleOptions,
) -> Result<StreamingOracle, StreamError> {
    streaming_oracle_with(gt, names, runtimes, source, opts, oracle, &mut |_| {})
}

/// [`streaming_oracle`] over cached detections of every branch (`stream simulate`).
pub fn streaming_oracle_cached(
    gt: &CocoGt,
    branches: &[CachedBranch],
    opts: &SimOptions,
    oracle: &OracleOptions,
) -> Result<StreamingOracle, StreamError> {
    let (names, runtimes) = crate::sim::names_and_runtimes(branches);
    streaming_oracle(
        gt,
        &names,
        &runtimes,
        &mut CacheSource(branches),
        opts,
        oracle,
    )
}

/// [`streaming_oracle`], calling `progress` after every decided window.
pub fn streaming_oracle_with(
    gt: &CocoGt,
    names: &[String],
    runtimes: &[RuntimeModel],
    source: &mut dyn OutputSource,
    opts: &SimOptions,
    oracle: &OracleOptions,
    progress: &mut dyn FnMut(&OracleProgress),
) -> Result<StreamingOracle, StreamError> {
    check_inputs(names, runtimes, opts)?;
    oracle.check()?;
    let frames = gt.frames_by_sequence("annotations")?;
    let seqs = gt.sequences.clone().unwrap_or_default();
    let mut by_image: HashMap<i64, Vec<usize>> = HashMap::new();
    for (i, a) in gt.annotations.iter().enumerate() {
        by_image.entry(a.image_id).or_default().push(i);
    }
    let means: Vec<f64> = runtimes.iter().map(RuntimeModel::mean_s).collect();
    let mut order: Vec<usize> = (0..names.len()).collect();
    order.sort_by(|&a, &b| means[a].total_cmp(&means[b]).then(a.cmp(&b)));
    let search = Search {
        names,
        runtimes,
        opts,
        oracle,
        order,
        params: Params {
            area_rngs: vec![AreaRange::new("all", 0.0, 1e10)],
            max_dets: vec![100],
            ..Params::default()
        },
    };
    let w = oracle.window;
    // Frames past a window that its outputs may reach: the slowest mean runtime in frames,
    // rounded up, plus the frame after it finishes (at most the longest sequence).
    let longest = frames.iter().map(Vec::len).max().unwrap_or(0);
    let slowest = means.iter().copied().fold(0.0, f64::max) * opts.fps;
    let reach = if slowest.is_finite() {
        (slowest.ceil() as usize).saturating_add(1).min(longest)
    } else {
        longest
    };
    let initial_draw = source.draw_state();
    let mut samplers: Vec<RuntimeSampler> = runtimes.iter().map(RuntimeModel::sampler).collect();
    let mut stats = OracleStats {
        windows_per_branch: vec![0; names.len()],
        ..OracleStats::default()
    };
    let mut decisions = Vec::with_capacity(seqs.len());
    let mut table = HashMap::with_capacity(gt.images.len());
    for (sid, seq) in seqs.iter().enumerate() {
        let image_ids: Vec<i64> = frames[sid].iter().map(|&i| gt.images[i].id).collect();
        let c = Candidate {
            sid,
            seq,
            n: image_ids.len(),
            image_ids: &image_ids,
        };
        let draw = source.draw_state();
        let n_windows = c.n.div_ceil(w);
        let mut d: Vec<usize> = Vec::with_capacity(n_windows);
        for j in 0..n_windows {
            // The decided window, the lookahead windows, and at least the slowest branch's
            // latency past the window (so that what a candidate starts in it is paired there).
            let end = (j + 1)
                .saturating_add(oracle.lookahead)
                .saturating_mul(w)
                .max(((j + 1) * w).saturating_add(reach));
            let span = j * w..end.min(c.n);
            let last_window = (span.end - 1) / w;
            let chosen = match frames_gt(gt, &frames[sid][span.clone()], &by_image) {
                None => {
                    stats.windows_without_gt += 1;
                    search.order[0]
                }
                Some(sub) => {
                    let index = CocoIndex::with_params(&sub, search.params.clone())
                        .map_err(|e| StreamError::invalid(format!("streaming oracle: {e}")))?;
                    let until = ((span.end - 1) as f64 - oracle.eta) / opts.fps;
                    let mut best: Option<(usize, f64)> = None;
                    let mut tied = false;
                    for &k in &search.order {
                        let continuations: &[usize] = match oracle.continuation {
                            Continuation::EachBranch if last_window > j => &search.order,
                            _ => std::slice::from_ref(&k),
                        };
                        let mut score = f64::NEG_INFINITY;
                        for &then in continuations {
                            let mut trial = d.clone();
                            trial.push(k);
                            trial.extend(std::iter::repeat_n(then, last_window - j));
                            let (out, _) = search.simulate(
                                &c,
                                &trial,
                                &samplers,
                                source,
                                draw.as_ref(),
                                Collect::Until(until),
                            )?;
                            stats.simulations += 1;
                            score = score.max(search.stand_in(&out, &c, span.clone(), &index));
                        }
                        match best {
                            Some((_, s)) if score > s => {
                                best = Some((k, score));
                                tied = false;
                            }
                            Some((_, s)) if score == s => tied = true,
                            Some(_) => {}
                            None => best = Some((k, score)),
                        }
                    }
                    stats.ties += usize::from(tied);
                    best.map_or(search.order[0], |b| b.0)
                }
            };
            d.push(chosen);
            stats.windows += 1;
            stats.windows_per_branch[chosen] += 1;
            progress(&OracleProgress {
                sequence_index: sid,
                sequences: seqs.len(),
                window: j + 1,
                windows: n_windows,
            });
        }
        // The sequence check: the greedy decisions against every branch held over the whole
        // sequence, by the stand-in over all of the sequence's frames; the best is kept, so on
        // the stand-in the oracle never does worse than a fixed branch on a sequence.
        if oracle.sequence_check {
            if let Some(sub) = frames_gt(gt, &frames[sid], &by_image) {
                let index = CocoIndex::with_params(&sub, search.params.clone())
                    .map_err(|e| StreamError::invalid(format!("streaming oracle: {e}")))?;
                let until = ((c.n - 1) as f64 - oracle.eta) / opts.fps;
                let score = |dec: &[usize],
                             source: &mut dyn OutputSource,
                             stats: &mut OracleStats|
                 -> Result<f64, StreamError> {
                    let (out, _) = search.simulate(
                        &c,
                        dec,
                        &samplers,
                        source,
                        draw.as_ref(),
                        Collect::Until(until),
                    )?;
                    stats.simulations += 1;
                    Ok(search.stand_in(&out, &c, 0..c.n, &index))
                };
                let mut best = score(&d, source, &mut stats)?;
                let mut replaced: Option<Vec<usize>> = None;
                for &k in &search.order {
                    let u = vec![k; n_windows];
                    if u == d {
                        continue;
                    }
                    let sc = score(&u, source, &mut stats)?;
                    if sc > best {
                        best = sc;
                        replaced = Some(u);
                    }
                }
                if let Some(u) = replaced {
                    for (&old, &new) in d.iter().zip(&u) {
                        stats.windows_per_branch[old] -= 1;
                        stats.windows_per_branch[new] += 1;
                    }
                    stats.sequences_replaced += 1;
                    d = u;
                }
            }
        }
        // The decided sequence, for the draw state it leaves to the next one.
        let (_, after) =
            search.simulate(&c, &d, &samplers, source, draw.as_ref(), Collect::Nothing)?;
        samplers = after;
        for (ii, &id) in image_ids.iter().enumerate() {
            table.insert(id, d[ii / w]);
        }
        decisions.push(d);
    }
    let mut table = TablePolicy {
        name: format!("streaming-oracle:{w}"),
        table,
        fallback: None,
    };
    if let Some(dr) = &initial_draw {
        source.restore_draw_state(dr);
    }
    let simulation = simulate_with(gt, names, runtimes, &mut table, &NoFeatures, source, opts)?;
    Ok(StreamingOracle {
        table,
        decisions,
        simulation,
        stats,
        options: *oracle,
    })
}
