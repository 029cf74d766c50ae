//! Streaming simulation from cached detections (SPEC §6.3, regimes 2 and 3), and the real-time
//! loop (regime 1) over any [`Clock`].
//!
//! [`simulate`] walks every sequence of the annotations in order with a [`SimClock`], asks the
//! [`Policy`] for a branch per candidate frame, applies the [`Schedule`], draws the branch's
//! runtime and emits the branch's cached detections of the input frame. The result is the
//! streaming results file that `dyronet_eval::stream` scores, plus a per-frame trace.

use dyronet_data::{CocoGt, SequenceOutputs, StreamOutput, StreamResults};
use serde::Serialize;

use crate::cache::DetectionCache;
use crate::clock::{Clock, SimClock};
use crate::policy::{FrameContext, FrameFeatures, Policy};
use crate::runtime::{RuntimeModel, RuntimeSampler};
use crate::schedule::Schedule;
use crate::StreamError;

/// One branch of a cached-detection simulation: its per-frame detections and its runtime model
/// (a bank branch is `dyronet_router::Branch`; the live path runs `dyronet_runtime::live::LiveBranch`).
#[derive(Debug, Clone)]
pub struct CachedBranch {
    pub name: String,
    pub detections: DetectionCache,
    pub runtime: RuntimeModel,
}

/// Simulation parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SimOptions {
    /// Frame rate of the stream (Argoverse-HD: 30).
    pub fps: f64,
    pub schedule: Schedule,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            fps: 30.0,
            schedule: Schedule::latest(),
        }
    }
}

/// What happened to a candidate frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Processed; its output is in the results.
    Emitted,
    /// Skipped by the dynamic (shrinking-tail) rule.
    SkippedDynamic,
    /// Skipped by the det-stride rule.
    SkippedStride,
    /// Processed, but it would finish at or after the end of the stream: discarded (its runtime
    /// draw is consumed all the same) and the sequence ends.
    OverRan,
}

/// One candidate frame of the trace.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Step {
    pub frame: usize,
    /// The branch the policy chose.
    pub branch: usize,
    /// Clock when the frame was considered (single GPU) or started (infinite GPUs).
    pub start_s: f64,
    /// Drawn runtime, for processed frames (including `extra_s`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub runtime_s: Option<f64>,
    /// Of `runtime_s`, the extra work the output source does on this frame beyond the branch's
    /// forward ([`OutputSource::extra_runtime_s`]: recomputing a stale StreamYOLO buffer).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub extra_s: Option<f64>,
    /// Completion time, for processed frames.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finish_s: Option<f64>,
    pub outcome: Outcome,
}

/// The trace of one sequence.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SequenceTrace {
    pub sequence: String,
    pub n_frames: usize,
    pub steps: Vec<Step>,
}

/// The outcome of [`simulate`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Simulation {
    pub branches: Vec<String>,
    pub policy: String,
    pub options: SimOptions,
    /// The streaming results file (timestamps, input_fidx, runtime, results per sequence).
    #[serde(skip)]
    pub results: StreamResults,
    /// Per sequence, in annotation order.
    pub traces: Vec<SequenceTrace>,
    /// Runtime draws consumed per branch (including the over-running ones).
    pub draws: Vec<usize>,
}

impl Simulation {
    /// Emitted outputs per branch.
    pub fn outputs_per_branch(&self) -> Vec<usize> {
        let mut n = vec![0; self.branches.len()];
        for s in self.traces.iter().flat_map(|t| &t.steps) {
            if s.outcome == Outcome::Emitted {
                n[s.branch] += 1;
            }
        }
        n
    }

    /// Total emitted outputs.
    pub fn outputs(&self) -> usize {
        self.outputs_per_branch().iter().sum()
    }

    /// Mean runtime of the emitted outputs, seconds (None without outputs).
    pub fn mean_runtime_s(&self) -> Option<f64> {
        let r: Vec<f64> = self
            .traces
            .iter()
            .flat_map(|t| &t.steps)
            .filter(|s| s.outcome == Outcome::Emitted)
            .filter_map(|s| s.runtime_s)
            .collect();
        (!r.is_empty()).then(|| r.iter().sum::<f64>() / r.len() as f64)
    }
}

fn check_options(opts: &SimOptions) -> Result<(), StreamError> {
    if !(opts.fps.is_finite() && opts.fps > 0.0) {
        return Err(StreamError::invalid(format!(
            "fps must be finite and > 0, got {}",
            opts.fps
        )));
    }
    if let Schedule::SingleGpu { det_stride: 0, .. } = opts.schedule {
        return Err(StreamError::invalid("det_stride must be >= 1"));
    }
    Ok(())
}

/// Where the output of a processed frame comes from: the cached detections of the chosen branch
/// ([`simulate`]) or a detector run on demand ([`simulate_with`]: `dyronet stream run`).
pub trait OutputSource {
    /// The output of `branch` on frame `frame` (image `image_id`) of sequence `sequence_index`.
    /// Called once per emitted output, in frame order within a sequence, sequences in order. A
    /// search ([`crate::oracle`]) replays a sequence from its start many times, each replay
    /// asking for the outputs of one simulation in frame order, up to some frame: a source that
    /// keeps history must take a frame that is not after the last one it output as the start of
    /// a new pass over the sequence (the live source does).
    fn output(
        &mut self,
        branch: usize,
        sequence_index: usize,
        frame: usize,
        image_id: i64,
    ) -> Result<StreamOutput, StreamError>;

    /// The runtime of extra work the source will do when it processes frame `frame` with
    /// `branch`, given the previous processed frame of the sequence and its branch, beyond what
    /// the branch's runtime model charges (a StreamYOLO buffer that does not hold frame
    /// `frame − 1` recomputed from that frame, under the `recompute` rule). The simulated clock
    /// adds it to the frame's runtime, so the clock pays for what the output costs. Asked once
    /// per processed frame, in processing order, before [`Self::output`]. Default: none.
    fn extra_runtime_s(
        &mut self,
        _branch: usize,
        _sequence_index: usize,
        _frame: usize,
        _previous: Option<(usize, usize)>,
    ) -> Result<Option<f64>, StreamError> {
        Ok(None)
    }

    /// A copy of the state behind the draws of [`Self::extra_runtime_s`] (the generators of the
    /// extra passes' runtimes), for a search that simulates one stretch of stream several times
    /// ([`crate::oracle`]): after [`Self::restore_draw_state`] the next simulation draws what
    /// the first one drew. Default: `None`, for a source whose extra runtimes draw nothing.
    fn draw_state(&self) -> Option<DrawState> {
        None
    }

    /// Put back a state [`Self::draw_state`] returned. Default: nothing to restore.
    fn restore_draw_state(&mut self, _state: &DrawState) {}
}

/// The state of an output source's own runtime draws ([`OutputSource::draw_state`]): one
/// sampler per branch that has extra work to charge.
#[derive(Debug, Clone, Default)]
pub struct DrawState(pub Vec<Option<RuntimeSampler>>);

/// The branch names and runtime models of cached branches, in order (what [`simulate_with`] and
/// the streaming oracle take beside the [`CacheSource`]).
pub(crate) fn names_and_runtimes(branches: &[CachedBranch]) -> (Vec<String>, Vec<RuntimeModel>) {
    (
        branches.iter().map(|b| b.name.clone()).collect(),
        branches.iter().map(|b| b.runtime.clone()).collect(),
    )
}

/// The cached detections of every branch as an [`OutputSource`] (what [`simulate`] runs on).
#[derive(Debug, Clone, Copy)]
pub struct CacheSource<'a>(pub &'a [CachedBranch]);

impl OutputSource for CacheSource<'_> {
    fn output(
        &mut self,
        branch: usize,
        _sequence_index: usize,
        _frame: usize,
        image_id: i64,
    ) -> Result<StreamOutput, StreamError> {
        Ok(self.0[branch].detections.output(image_id))
    }
}

/// Mutable state shared by the sequences of one simulation.
pub(crate) struct Run<'a> {
    pub(crate) names: &'a [String],
    pub(crate) means: Vec<f64>,
    pub(crate) samplers: Vec<RuntimeSampler>,
    pub(crate) policy: &'a mut dyn Policy,
    pub(crate) features: &'a dyn FrameFeatures,
    pub(crate) fps: f64,
}

/// The sequence being simulated, for the policy and the trace.
pub(crate) struct Candidate<'s> {
    pub(crate) sid: usize,
    pub(crate) seq: &'s str,
    pub(crate) n: usize,
    pub(crate) image_ids: &'s [i64],
}

/// Which outputs of a sequence [`Run::sequence`] asks the source for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Collect {
    /// Every emitted output (a simulation).
    All,
    /// The stream only up to this clock reading: candidates considered after it are not
    /// simulated, and the outputs asked for are those in frame order up to the last one that
    /// finishes by then (a search that scores the frames queried by then, [`crate::oracle`]).
    Until(f64),
    /// No outputs: the schedule and the runtime draws only.
    Nothing,
}

/// Check the inputs of a simulation.
pub(crate) fn check_inputs(
    names: &[String],
    runtimes: &[RuntimeModel],
    opts: &SimOptions,
) -> Result<(), StreamError> {
    check_options(opts)?;
    if names.is_empty() {
        return Err(StreamError::invalid("no branches to simulate"));
    }
    if names.len() != runtimes.len() {
        return Err(StreamError::invalid(format!(
            "{} branch names but {} runtime models",
            names.len(),
            runtimes.len()
        )));
    }
    for (n, r) in names.iter().zip(runtimes) {
        r.validate(n)?;
    }
    Ok(())
}

impl<'a> Run<'a> {
    pub(crate) fn new(
        names: &'a [String],
        runtimes: &[RuntimeModel],
        policy: &'a mut dyn Policy,
        features: &'a dyn FrameFeatures,
        fps: f64,
    ) -> Self {
        Self {
            names,
            means: runtimes.iter().map(RuntimeModel::mean_s).collect(),
            samplers: runtimes.iter().map(RuntimeModel::sampler).collect(),
            policy,
            features,
            fps,
        }
    }

    /// One sequence: the schedule's steps, then the source's outputs (as `collect` says) in
    /// frame order, returned in completion order (stable: equal finishing times keep frame
    /// order; upstream's argsort is unstable).
    pub(crate) fn sequence(
        &mut self,
        c: &Candidate<'_>,
        source: &mut dyn OutputSource,
        schedule: Schedule,
        collect: Collect,
    ) -> Result<(Vec<Step>, SequenceOutputs), StreamError> {
        let until = match collect {
            Collect::Until(t) => Some(t),
            Collect::All | Collect::Nothing => None,
        };
        self.policy.start_sequence(c.sid, c.seq, c.n);
        let steps = match schedule {
            Schedule::SingleGpu {
                det_stride,
                dynamic,
            } => self.single_gpu(c, source, det_stride, dynamic, until)?,
            Schedule::InfiniteGpu => self.infinite_gpu(c, source, until)?,
        };
        let wanted = match collect {
            Collect::All => steps.len(),
            Collect::Nothing => 0,
            // Up to the last output that finishes by `t`, so that the source sees every
            // processed frame before it (its history) in order.
            Collect::Until(t) => steps
                .iter()
                .rposition(|s| s.outcome == Outcome::Emitted && s.finish_s.is_some_and(|f| f <= t))
                .map_or(0, |i| i + 1),
        };
        // Outputs in frame order (the order a live detector computes them).
        let mut emitted: Vec<(&Step, StreamOutput)> = Vec::new();
        for s in steps[..wanted]
            .iter()
            .filter(|s| s.outcome == Outcome::Emitted)
        {
            let o = source.output(s.branch, c.sid, s.frame, c.image_ids[s.frame])?;
            emitted.push((s, o));
        }
        emitted.sort_by(|a, b| {
            a.0.finish_s
                .partial_cmp(&b.0.finish_s)
                .expect("finite times")
        });
        let out = SequenceOutputs {
            timestamps: emitted.iter().filter_map(|s| s.0.finish_s).collect(),
            input_fidx: emitted.iter().map(|s| s.0.frame as i64).collect(),
            runtime: Some(emitted.iter().filter_map(|s| s.0.runtime_s).collect()),
            results: emitted.into_iter().map(|s| s.1).collect(),
        };
        Ok((steps, out))
    }

    fn choose(
        &mut self,
        c: &Candidate<'_>,
        k: usize,
        time_s: f64,
        previous: Option<(usize, usize)>,
    ) -> Result<usize, StreamError> {
        let image_id = c.image_ids[k];
        let ctx = FrameContext {
            sequence_index: c.sid,
            sequence: c.seq,
            frame: k,
            n_frames: c.n,
            image_id,
            time_s,
            previous,
            features: self.features.features(image_id),
            branches: self.names,
        };
        let b = self.policy.choose(&ctx)?;
        if b >= self.names.len() {
            return Err(StreamError::Policy {
                policy: self.policy.name(),
                message: format!(
                    "chose branch {b} for sequence \"{}\" frame {k}, but there are only {} branches",
                    c.seq,
                    self.names.len()
                ),
            });
        }
        Ok(b)
    }

    fn draw(&mut self, b: usize) -> Result<f64, StreamError> {
        let s = &mut self.samplers[b];
        s.draw().ok_or_else(|| StreamError::Runtime {
            branch: self.names[b].clone(),
            message: format!("the runtime sequence is used up after {} draws", s.draws()),
        })
    }

    /// `sAP:det/srt_det.py`, one sequence, in the toolkit's exact order of f64 operations.
    fn single_gpu(
        &mut self,
        c: &Candidate<'_>,
        source: &mut dyn OutputSource,
        det_stride: usize,
        dynamic: bool,
        until: Option<f64>,
    ) -> Result<Vec<Step>, StreamError> {
        let fps = self.fps;
        let t_total = c.n as f64 / fps;
        let mut clock = SimClock::new();
        let mut steps = Vec::new();
        let mut last: Option<usize> = None;
        let mut previous: Option<(usize, usize)> = None;
        let mut cnt = 0usize;
        loop {
            let t = clock.now();
            if t >= t_total {
                break;
            }
            let fc = t * fps;
            let mut k = fc.floor() as usize;
            if last == Some(k) {
                // Faster than a frame: idle until the next one arrives (fc keeps its value).
                k += 1;
                if k >= c.n {
                    break;
                }
                clock.wait_until(k as f64 / fps);
            }
            if k >= c.n {
                // fc rounded up to n just before the end of the stream (upstream would index
                // past the sequence here).
                break;
            }
            let start_s = clock.now();
            if until.is_some_and(|u| start_s > u) {
                // What starts after the horizon finishes after it.
                break;
            }
            last = Some(k);
            let b = self.choose(c, k, start_s, previous)?;
            let skip = |outcome| Step {
                frame: k,
                branch: b,
                start_s,
                runtime_s: None,
                extra_s: None,
                finish_s: None,
                outcome,
            };
            if dynamic {
                let rho = self.means[b] * fps;
                if rho > 1.0 && rho < ((fc - k as f64) + rho).floor() {
                    steps.push(skip(Outcome::SkippedDynamic));
                    continue;
                }
            }
            if cnt.is_multiple_of(det_stride) {
                cnt = 1;
            } else {
                cnt += 1;
                steps.push(skip(Outcome::SkippedStride));
                continue;
            }
            let r = self.draw(b)?;
            let extra = source.extra_runtime_s(b, c.sid, k, previous)?;
            // One addition to the clock per frame, as the toolkit does (r + 0 is r).
            let r = r + extra.unwrap_or(0.0);
            clock.spend(r);
            let finish = clock.now();
            let over = finish >= t_total;
            steps.push(Step {
                frame: k,
                branch: b,
                start_s,
                runtime_s: Some(r),
                extra_s: extra,
                finish_s: Some(finish),
                outcome: if over {
                    Outcome::OverRan
                } else {
                    Outcome::Emitted
                },
            });
            if over {
                break;
            }
            previous = Some((k, b));
        }
        Ok(steps)
    }

    /// `sAP:det/srt_det_inf.py`, one sequence: frame ii starts at ii / fps and finishes at
    /// ii / fps + r_ii. Steps are in frame order; outputs are ordered by finishing time.
    fn infinite_gpu(
        &mut self,
        c: &Candidate<'_>,
        source: &mut dyn OutputSource,
        until: Option<f64>,
    ) -> Result<Vec<Step>, StreamError> {
        let mut steps = Vec::with_capacity(c.n);
        let mut previous = None;
        for ii in 0..c.n {
            let start = ii as f64 / self.fps;
            if until.is_some_and(|u| start > u) {
                break;
            }
            let b = self.choose(c, ii, start, previous)?;
            let r = self.draw(b)?;
            let extra = source.extra_runtime_s(b, c.sid, ii, previous)?;
            let r = r + extra.unwrap_or(0.0);
            steps.push(Step {
                frame: ii,
                branch: b,
                start_s: start,
                runtime_s: Some(r),
                extra_s: extra,
                finish_s: Some(start + r),
                outcome: Outcome::Emitted,
            });
            previous = Some((ii, b));
        }
        Ok(steps)
    }
}

/// Simulate a streaming run over every sequence of `gt` (in `sequences` order) from the cached
/// detections of `branches`, choosing a branch per candidate frame with `policy`.
///
/// Runtime draws continue across sequences (one per processed frame, the over-running one
/// included), as the toolkit's global random state does.
pub fn simulate(
    gt: &CocoGt,
    branches: &[CachedBranch],
    policy: &mut dyn Policy,
    features: &dyn FrameFeatures,
    opts: &SimOptions,
) -> Result<Simulation, StreamError> {
    let (names, runtimes) = names_and_runtimes(branches);
    simulate_with(
        gt,
        &names,
        &runtimes,
        policy,
        features,
        &mut CacheSource(branches),
        opts,
    )
}

/// [`simulate`] with the outputs taken from `source` (a detector run on demand on exactly the
/// frames the schedule processes) instead of cached detections. `names` and `runtimes` are per
/// branch. The schedule, clock and runtime draws are those of [`simulate`].
pub fn simulate_with(
    gt: &CocoGt,
    names: &[String],
    runtimes: &[RuntimeModel],
    policy: &mut dyn Policy,
    features: &dyn FrameFeatures,
    source: &mut dyn OutputSource,
    opts: &SimOptions,
) -> Result<Simulation, StreamError> {
    check_inputs(names, runtimes, opts)?;
    let frames = gt.frames_by_sequence("annotations")?;
    let seqs = gt.sequences.clone().unwrap_or_default();
    let mut run = Run::new(names, runtimes, policy, features, opts.fps);
    let mut results = StreamResults::new();
    let mut traces = Vec::with_capacity(seqs.len());
    for (sid, seq) in seqs.iter().enumerate() {
        let image_ids: Vec<i64> = frames[sid].iter().map(|&i| gt.images[i].id).collect();
        let c = Candidate {
            sid,
            seq,
            n: image_ids.len(),
            image_ids: &image_ids,
        };
        let (steps, out) = run.sequence(&c, source, opts.schedule, Collect::All)?;
        results.insert(seq.clone(), out);
        traces.push(SequenceTrace {
            sequence: seq.clone(),
            n_frames: c.n,
            steps,
        });
    }
    Ok(Simulation {
        branches: names.to_vec(),
        policy: run.policy.name(),
        options: *opts,
        results,
        traces,
        draws: run.samplers.iter().map(RuntimeSampler::draws).collect(),
    })
}

/// Options of the real-time loop.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RealtimeOptions {
    pub fps: f64,
    /// Process every `det_stride`-th candidate frame.
    pub det_stride: usize,
    /// The real-time dynamic rule: skip frame k when the fractional frame position
    /// elapsed·fps − k exceeds 0.5 (SPEC §6.3 (1).3; differs from the simulator's rule).
    pub dynamic: bool,
}

impl Default for RealtimeOptions {
    fn default() -> Self {
        Self {
            fps: 30.0,
            det_stride: 1,
            dynamic: false,
        }
    }
}

/// One output of [`run_realtime`].
#[derive(Debug, Clone, PartialEq)]
pub struct Timed<R> {
    /// Completion time, seconds since the sequence started.
    pub timestamp_s: f64,
    pub input_fidx: usize,
    /// Completion − the clock reading that started this iteration.
    pub runtime_s: f64,
    pub output: R,
}

/// The real-time loop of `sAP:det/rt_det.py` for one sequence of `n_frames` (frames preloaded by
/// the caller): restart the clock, and repeatedly take the latest available frame k =
/// ⌊elapsed·fps⌋, waiting for the next frame when k was already processed, and `process` it.
/// `process` does the work; with a [`crate::WallClock`] the time passes by itself, with a
/// [`SimClock`] it must call [`Clock::spend`]. Outputs that complete at or after n / fps are
/// dropped and end the sequence.
pub fn run_realtime<C: Clock, R, E>(
    clock: &mut C,
    n_frames: usize,
    opts: &RealtimeOptions,
    mut process: impl FnMut(&mut C, usize) -> Result<R, E>,
) -> Result<Vec<Timed<R>>, E> {
    let fps = opts.fps;
    let stride = opts.det_stride.max(1);
    let t_total = n_frames as f64 / fps;
    let mut out = Vec::new();
    let mut last: Option<usize> = None;
    let mut cnt = 0usize;
    clock.restart();
    loop {
        let mut start = clock.now();
        if start >= t_total {
            break;
        }
        let mut k = (start * fps).floor() as usize;
        if let Some(l) = last {
            if k <= l {
                // The toolkit busy-waits, re-reading the clock, until the next frame arrives.
                if l + 1 >= n_frames {
                    break;
                }
                clock.wait_until((l + 1) as f64 / fps);
                start = clock.now();
                if start >= t_total {
                    break;
                }
                k = ((start * fps).floor() as usize).max(l + 1);
            }
        }
        if k >= n_frames {
            break;
        }
        last = Some(k);
        if opts.dynamic && start * fps - k as f64 > 0.5 {
            continue;
        }
        if cnt.is_multiple_of(stride) {
            cnt = 1;
        } else {
            cnt += 1;
            continue;
        }
        let output = process(clock, k)?;
        let done = clock.now();
        if done >= t_total {
            break;
        }
        out.push(Timed {
            timestamp_s: done,
            input_fidx: k,
            runtime_s: done - start,
            output,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{FixedPolicy, FnPolicy, NoFeatures};

    fn gt(frames: &[usize]) -> CocoGt {
        let mut images = Vec::new();
        let mut id = 0;
        for (sid, &n) in frames.iter().enumerate() {
            for fid in 0..n {
                images.push(serde_json::json!({"id": id, "sid": sid, "fid": fid, "width": 100, "height": 100}));
                id += 1;
            }
        }
        let v = serde_json::json!({
            "images": images, "annotations": [], "categories": [{"id": 0, "name": "car"}],
            "sequences": (0..frames.len()).map(|i| format!("s{i}")).collect::<Vec<_>>(),
        });
        CocoGt::from_json_str("test", &v.to_string()).expect("gt")
    }

    fn branch(name: &str, rt: RuntimeModel) -> CachedBranch {
        CachedBranch {
            name: name.into(),
            detections: DetectionCache::default(),
            runtime: rt,
        }
    }

    #[test]
    fn boundary_case_of_the_spec() {
        // 0.1 s per frame: outputs at 0.1, 0.2, 0.30000000000000004 on frames 0, 3, 6.
        let g = gt(&[12]);
        let s = simulate(
            &g,
            &[branch("a", RuntimeModel::constant(0.1))],
            &mut FixedPolicy(0),
            &NoFeatures,
            &SimOptions::default(),
        )
        .expect("sim");
        let o = &s.results["s0"];
        assert_eq!(o.timestamps, vec![0.1, 0.2, 0.1 + 0.1 + 0.1]);
        assert_eq!(o.input_fidx, vec![0, 3, 6]);
        // The fourth draw (frame 9, finishing at 0.4 = 12/30) over-runs and is consumed.
        assert_eq!(s.draws, vec![4]);
        assert_eq!(
            s.traces[0].steps.last().map(|st| st.outcome),
            Some(Outcome::OverRan)
        );
    }

    /// A source that charges 0.05 s of extra work whenever the previous processed frame is not
    /// frame k − 1 of the same branch (the `recompute` rule of a stale StreamYOLO buffer).
    struct Recomputing {
        asked: Vec<(usize, Option<(usize, usize)>)>,
        emitted: Vec<usize>,
    }

    impl OutputSource for Recomputing {
        fn output(
            &mut self,
            _branch: usize,
            _sequence_index: usize,
            frame: usize,
            _image_id: i64,
        ) -> Result<StreamOutput, StreamError> {
            self.emitted.push(frame);
            Ok(StreamOutput::default())
        }
        fn extra_runtime_s(
            &mut self,
            branch: usize,
            _sequence_index: usize,
            frame: usize,
            previous: Option<(usize, usize)>,
        ) -> Result<Option<f64>, StreamError> {
            self.asked.push((frame, previous));
            let fresh = frame == 0 || previous == Some((frame - 1, branch));
            Ok((!fresh).then_some(0.05))
        }
    }

    #[test]
    fn the_clock_charges_the_sources_extra_work() {
        // 0.01 s forward: every frame is processed, buffers stay fresh, nothing extra.
        let g = gt(&[6]);
        let names = vec!["a".to_string()];
        let run = |rt: f64, src: &mut Recomputing| {
            simulate_with(
                &g,
                &names,
                &[RuntimeModel::constant(rt)],
                &mut FixedPolicy(0),
                &NoFeatures,
                src,
                &SimOptions::default(),
            )
            .expect("sim")
        };
        let mut src = Recomputing {
            asked: Vec::new(),
            emitted: Vec::new(),
        };
        let s = run(0.01, &mut src);
        assert_eq!(s.results["s0"].input_fidx, vec![0, 1, 2, 3, 4, 5]);
        assert!(s.traces[0].steps.iter().all(|st| st.extra_s.is_none()));
        // 0.05 s over 8 frames: frames 0 and 1 back to back, then frame 3 after a skip pays
        // 0.05 s extra (finishing at 0.1 + 0.1), and frame 6 (extra too) over-runs the stream.
        let g = gt(&[8]);
        let mut src = Recomputing {
            asked: Vec::new(),
            emitted: Vec::new(),
        };
        let s = simulate_with(
            &g,
            &names,
            &[RuntimeModel::constant(0.05)],
            &mut FixedPolicy(0),
            &NoFeatures,
            &mut src,
            &SimOptions::default(),
        )
        .expect("sim");
        let o = &s.results["s0"];
        assert_eq!(o.input_fidx, vec![0, 1, 3]);
        assert_eq!(o.runtime, Some(vec![0.05, 0.05, 0.05 + 0.05]));
        assert_eq!(o.timestamps, vec![0.05, 0.05 + 0.05, 0.1 + (0.05 + 0.05)]);
        assert_eq!(
            src.asked,
            vec![
                (0, None),
                (1, Some((0, 0))),
                (3, Some((1, 0))),
                (6, Some((3, 0)))
            ]
        );
        assert_eq!(src.emitted, vec![0, 1, 3]);
        let st = &s.traces[0].steps;
        assert_eq!(st[1].extra_s, None);
        assert_eq!(st[2].extra_s, Some(0.05));
    }

    #[test]
    fn fast_detector_idles_and_processes_every_frame() {
        let g = gt(&[5, 3]);
        let s = simulate(
            &g,
            &[branch("a", RuntimeModel::constant(0.01))],
            &mut FixedPolicy(0),
            &NoFeatures,
            &SimOptions::default(),
        )
        .expect("sim");
        assert_eq!(s.results["s0"].input_fidx, vec![0, 1, 2, 3, 4]);
        assert_eq!(s.results["s1"].input_fidx, vec![0, 1, 2]);
        assert_eq!(s.results["s0"].timestamps[1], 1.0 / 30.0 + 0.01);
    }

    #[test]
    fn policy_sees_previous_processed_frame_and_branch_runtimes_apply() {
        let g = gt(&[30]);
        let mut seen = Vec::new();
        let mut p = FnPolicy::new("alternate", |c: &FrameContext<'_>| {
            seen.push(c.previous);
            c.frame % 2
        });
        let s = simulate(
            &g,
            &[
                branch("fast", RuntimeModel::constant(0.01)),
                branch("slow", RuntimeModel::constant(0.05)),
            ],
            &mut p,
            &NoFeatures,
            &SimOptions::default(),
        )
        .expect("sim");
        let o = &s.results["s0"];
        // frame 0 fast (idle to 1), frame 1 slow: 1/30 + 0.05 = 2.5 frames -> next is frame 2.
        assert_eq!(&o.input_fidx[..3], &[0, 1, 2]);
        assert_eq!(o.runtime.as_ref().expect("rt")[..2], [0.01, 0.05]);
        assert_eq!(seen[0], None);
        assert_eq!(seen[1], Some((0, 0)));
        assert_eq!(seen[2], Some((1, 1)));
        assert_eq!(
            s.outputs_per_branch().iter().sum::<usize>(),
            o.timestamps.len()
        );
    }

    #[test]
    fn outputs_carry_the_chosen_branch_detections_of_the_input_frame() {
        let g = gt(&[20]);
        // Branch b detects one box per image with label b and score = image id / 100.
        let cache = |label: i64| {
            let dets: Vec<dyronet_data::Detection> = g
                .images
                .iter()
                .map(|im| dyronet_data::Detection {
                    image_id: im.id,
                    category_id: label,
                    bbox: [1.0, 2.0, 3.0, 4.0],
                    score: im.id as f64 / 100.0,
                })
                .collect();
            DetectionCache::from_detections(&g, &dets, "dets").expect("cache")
        };
        let branches = [
            CachedBranch {
                name: "a".into(),
                detections: cache(0),
                runtime: RuntimeModel::constant(0.02),
            },
            CachedBranch {
                name: "b".into(),
                detections: cache(1),
                runtime: RuntimeModel::constant(0.045),
            },
        ];
        let mut p = FnPolicy::new("thirds", |c: &FrameContext<'_>| {
            usize::from(c.frame.is_multiple_of(3))
        });
        let s = simulate(&g, &branches, &mut p, &NoFeatures, &SimOptions::default()).expect("sim");
        let o = &s.results["s0"];
        for (j, &k) in o.input_fidx.iter().enumerate() {
            let want = i64::from(k % 3 == 0);
            assert_eq!(o.results[j].labels, vec![want], "output {j}");
            assert_eq!(o.results[j].scores, vec![k as f64 / 100.0]);
            assert_eq!(o.results[j].bboxes_ltrb, vec![[1.0, 2.0, 4.0, 6.0]]);
            let rt = if want == 1 { 0.045 } else { 0.02 };
            assert_eq!(o.runtime.as_ref().expect("rt")[j], rt);
        }
        assert_eq!(
            s.outputs_per_branch().iter().sum::<usize>(),
            o.input_fidx.len()
        );
        assert!(s.outputs_per_branch().iter().all(|&n| n > 0));
    }

    #[test]
    fn on_demand_source_is_asked_for_exactly_the_emitted_frames() {
        // A source that records its calls and answers with the frame index as the score.
        struct Rec(Vec<(usize, usize, usize)>);
        impl OutputSource for Rec {
            fn output(
                &mut self,
                b: usize,
                sid: usize,
                k: usize,
                _id: i64,
            ) -> Result<StreamOutput, StreamError> {
                self.0.push((b, sid, k));
                Ok(StreamOutput {
                    bboxes_ltrb: vec![[0.0, 0.0, 1.0, 1.0]],
                    scores: vec![k as f64],
                    labels: vec![b as i64],
                })
            }
        }
        let g = gt(&[20, 9]);
        let names = vec!["fast".to_string(), "slow".to_string()];
        let rts = vec![RuntimeModel::constant(0.02), RuntimeModel::constant(0.07)];
        let mut p = FnPolicy::new("alt", |c: &FrameContext<'_>| c.frame % 2);
        let mut src = Rec(Vec::new());
        let s = simulate_with(
            &g,
            &names,
            &rts,
            &mut p,
            &NoFeatures,
            &mut src,
            &SimOptions::default(),
        )
        .expect("sim");
        let want: Vec<(usize, usize, usize)> = s
            .traces
            .iter()
            .enumerate()
            .flat_map(|(sid, t)| {
                t.steps
                    .iter()
                    .filter(|st| st.outcome == Outcome::Emitted)
                    .map(move |st| (st.branch, sid, st.frame))
            })
            .collect();
        assert_eq!(src.0, want);
        assert!(src.0.iter().any(|c| c.0 == 1) && src.0.iter().any(|c| c.0 == 0));
        for (seq, o) in &s.results {
            let scores: Vec<f64> = o.results.iter().map(|r| r.scores[0]).collect();
            let fidx: Vec<f64> = o.input_fidx.iter().map(|&k| k as f64).collect();
            assert_eq!(
                scores, fidx,
                "{seq}: each output is the source's answer for its frame"
            );
        }
        // Mismatched names and runtimes are an error.
        assert!(simulate_with(
            &g,
            &names,
            &rts[..1],
            &mut FixedPolicy(0),
            &NoFeatures,
            &mut src,
            &SimOptions::default()
        )
        .is_err());
    }

    #[test]
    fn dynamic_rule_uses_the_chosen_branch_mean() {
        // 0.05 s = 1.5 frames. After frame 0 finishes at 1.5 frames, the slow branch's rule
        // skips frame 1 (1.5 < floor(0.5 + 1.5) = 2) and waits for frame 2; a branch under one
        // frame is never held back.
        let g = gt(&[12]);
        let opts = SimOptions {
            schedule: "dynamic".parse().expect("schedule"),
            ..SimOptions::default()
        };
        let run = |rt: f64| {
            simulate(
                &g,
                &[branch("x", RuntimeModel::constant(rt))],
                &mut FixedPolicy(0),
                &NoFeatures,
                &opts,
            )
            .expect("sim")
        };
        let slow = run(0.05);
        assert_eq!(&slow.results["s0"].input_fidx[..3], &[0, 2, 4]);
        assert!(slow.traces[0]
            .steps
            .iter()
            .any(|st| st.outcome == Outcome::SkippedDynamic && st.frame == 1));
        let fast = run(0.02);
        assert!(fast.traces[0]
            .steps
            .iter()
            .all(|st| st.outcome != Outcome::SkippedDynamic));
    }

    #[test]
    fn bad_policy_and_options_are_errors() {
        let g = gt(&[3]);
        let b = [branch("a", RuntimeModel::constant(0.01))];
        let e = simulate(
            &g,
            &b,
            &mut FixedPolicy(2),
            &NoFeatures,
            &SimOptions::default(),
        )
        .expect_err("index");
        assert!(e.to_string().contains("only 1 branches"), "{e}");
        let opts = SimOptions {
            fps: 0.0,
            ..SimOptions::default()
        };
        assert!(simulate(&g, &b, &mut FixedPolicy(0), &NoFeatures, &opts).is_err());
        let e = simulate(
            &g,
            &[branch("a", RuntimeModel::sequence(vec![0.01]))],
            &mut FixedPolicy(0),
            &NoFeatures,
            &SimOptions::default(),
        )
        .expect_err("used up");
        assert!(e.to_string().contains("used up after 1 draws"), "{e}");
    }

    #[test]
    fn infinite_gpu_sorts_by_finish_time_stably() {
        let g = gt(&[3]);
        let run = |rts: Vec<f64>| {
            let s = simulate(
                &g,
                &[branch("a", RuntimeModel::sequence(rts))],
                &mut FixedPolicy(0),
                &NoFeatures,
                &SimOptions {
                    fps: 1.0,
                    schedule: Schedule::InfiniteGpu,
                },
            )
            .expect("sim");
            let o = s.results["s0"].clone();
            (o.input_fidx, o.timestamps)
        };
        assert_eq!(
            run(vec![3.0, 1.0, 0.5]),
            (vec![1, 2, 0], vec![2.0, 2.5, 3.0])
        );
        // Frames 0 and 1 both finish at 2.0: frame order is kept.
        assert_eq!(
            run(vec![2.0, 1.0, 0.5]),
            (vec![0, 1, 2], vec![2.0, 2.0, 2.5])
        );
    }

    #[test]
    fn realtime_loop_on_the_simulated_clock_matches_the_simulator() {
        for rt in [0.01, 0.05, 0.1, 1.0 / 30.0] {
            let g = gt(&[40]);
            let s = simulate(
                &g,
                &[branch("a", RuntimeModel::constant(rt))],
                &mut FixedPolicy(0),
                &NoFeatures,
                &SimOptions::default(),
            )
            .expect("sim");
            let mut clock = SimClock::new();
            let out = run_realtime(&mut clock, 40, &RealtimeOptions::default(), |c, _k| {
                c.spend(rt);
                Ok::<(), StreamError>(())
            })
            .expect("rt");
            let ts: Vec<f64> = out.iter().map(|o| o.timestamp_s).collect();
            let k: Vec<i64> = out.iter().map(|o| o.input_fidx as i64).collect();
            assert_eq!(ts, s.results["s0"].timestamps, "runtime {rt}");
            assert_eq!(k, s.results["s0"].input_fidx, "runtime {rt}");
        }
    }

    #[test]
    fn realtime_dynamic_rule_skips_late_frames() {
        // 0.06 s = 1.8 frames: frame 0 finishes 0.8 into frame 1, so frame 1 is skipped and the
        // detector waits for frame 2.
        let mut clock = SimClock::new();
        let opts = RealtimeOptions {
            dynamic: true,
            ..RealtimeOptions::default()
        };
        let out = run_realtime(&mut clock, 10, &opts, |c, _| {
            c.spend(0.06);
            Ok::<(), StreamError>(())
        })
        .expect("rt");
        assert_eq!(out[0].input_fidx, 0);
        assert_eq!(out[1].input_fidx, 2);
    }
}
