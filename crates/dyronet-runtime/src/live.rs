//! The live path (SPEC §6.3 (1).5): a bank's branches run on exactly the frames a scheduler
//! processes, each with the history it really has, and the strategies that look at the frames.
//!
//! [`History::Processed`] (default) is the live design of SPEC §6.3 (1).5:
//! * ΔI_t (router, mean difference, MoE gate) is formed against the previous **processed** frame
//!   of the sequence (the frame itself at a sequence start: ΔI = 0);
//! * each StreamYOLO branch keeps the PAFPN features of the last frame *it* processed; the buffer
//!   is used when that frame is the previous processed frame of the sequence, and otherwise (stale
//!   or empty: another branch ran last, or a sequence start) the current frame is its own
//!   support. The output is the one-pass streaming forward that `bench latency` times, so the
//!   simulated clock charges exactly the computation that produced the scored output.
//!
//! [`History::TruePrevious`] is the dispatcher's `recompute` rule: ΔI against the true frame
//! t−1, and a StreamYOLO buffer that does not hold frame t−1 recomputed from it — one extra
//! backbone + neck pass, which the simulated clock charges from the profile's `support` timing
//! ([`OutputSource::extra_runtime_s`]). The output then equals the branch's offline output.
//!
//! LongShortNet and DAMO-StreamNet branches run their offline forward on the true frames
//! [t, t−1, …] (the camera delivered them whether or not they were processed), which is also
//! what the profile times for them.
//!
//! With a MoE gate, branch index `branches.len()` is the MoE baseline (SPEC §2.3): every branch
//! runs on the frame (each with its own buffer, as above) and their decoded outputs are mixed by
//! the gate's softmax on ΔI_t before NMS.

use std::cell::RefCell;
use std::collections::VecDeque;
use std::rc::Rc;

use dyronet_data::StreamOutput;
use dyronet_detectors::postprocess::{postprocess, Det};
use dyronet_detectors::zoo::{Detector, Model};
use dyronet_router::moe::moe_combine;
use dyronet_router::rules::{mean_diff_choice, route_frame, smallest_largest};
use dyronet_router::{Bank, FrameFeed, SpeedRouter};
use dyronet_stream::{
    DrawState, FixedPolicy, FrameContext, OutputSource, Policy, RandomPolicy, RuntimeModel,
    RuntimeSampler, StateTable, StrategyKind, StrategySpec, StreamError, TablePolicy,
};
use tch::Tensor;

use crate::frames::Loader;
use crate::RuntimeError;

/// Which history the live path gives the router and the StreamYOLO buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum History {
    /// SPEC §6.3 (1).5: the previous processed frame; stale buffers use the current frame.
    #[default]
    Processed,
    /// The true frame t−1; stale buffers recomputed from it (charged by the simulated clock).
    TruePrevious,
}

impl History {
    pub fn parse(s: &str) -> Result<Self, RuntimeError> {
        match s {
            "processed" => Ok(Self::Processed),
            "true-previous" => Ok(Self::TruePrevious),
            _ => Err(RuntimeError::Config(format!(
                "history \"{s}\": expected processed or true-previous"
            ))),
        }
    }

    /// The frame ΔI_t is formed against for frame `frame`, given the previous processed frame.
    pub fn reference_frame(self, frame: usize, previous_processed: Option<usize>) -> usize {
        match self {
            Self::Processed => previous_processed.unwrap_or(frame),
            Self::TruePrevious => frame.saturating_sub(1),
        }
    }
}

impl std::fmt::Display for History {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Processed => "processed",
            Self::TruePrevious => "true-previous",
        })
    }
}

/// One branch as the live path runs it: a detector at an input size.
#[derive(Debug)]
pub struct LiveBranch<'b> {
    pub name: String,
    pub det: &'b Detector,
    pub size: (usize, usize),
}

impl<'b> LiveBranch<'b> {
    /// Every branch of `bank` at one input size.
    pub fn of_bank(bank: &'b Bank, size: (usize, usize)) -> Vec<Self> {
        bank.branches
            .iter()
            .map(|b| LiveBranch {
                name: b.name.clone(),
                det: &b.detector,
                size,
            })
            .collect()
    }
}

/// One output the live source produced (kept with [`LiveSource::keep_log`]).
#[derive(Debug, Clone)]
pub struct LiveOutput {
    pub sequence: usize,
    pub frame: usize,
    pub branch: usize,
    /// Detections in original pixels.
    pub dets: Vec<Det>,
    /// StreamYOLO branches whose stale buffer was recomputed for this output.
    pub recomputed: usize,
}

#[derive(Debug, Default)]
struct SeqState {
    sid: Option<usize>,
    /// The previous processed frame of the sequence.
    last: Option<usize>,
    /// Per branch: the frame its buffer holds and its PAFPN outputs (`None`: not computed yet,
    /// after a memoised output; computed from the frame when needed).
    buffers: Vec<Option<(usize, Option<[Tensor; 3]>)>>,
}

/// Whether branch `b`'s buffer holds frame `frame − 1`, from the previous processed frame and
/// the branch (or the MoE index `moe`, which runs every branch) that processed it.
fn holds_previous_frame(
    frame: usize,
    previous: Option<(usize, usize)>,
    b: usize,
    moe: usize,
) -> bool {
    frame > 0 && previous.is_some_and(|(f, pb)| f + 1 == frame && (pb == b || pb == moe))
}

/// The output source of the live path: runs the chosen branch on the frames the schedule
/// processes, with the history of [`History`].
pub struct LiveSource<'b> {
    pub loader: Rc<RefCell<Loader>>,
    pub branches: Vec<LiveBranch<'b>>,
    /// The MoE gate (a router-shaped network).
    pub moe: Option<&'b SpeedRouter>,
    pub conf: f32,
    pub nms: f64,
    pub history: History,
    /// Per emitted output, when `keep_log`.
    pub log: Vec<LiveOutput>,
    pub keep_log: bool,
    /// Stale StreamYOLO buffers recomputed so far ([`History::TruePrevious`]).
    pub recomputed: usize,
    support: Vec<Option<RuntimeSampler>>,
    /// Recomputations the clock was charged for, per (sequence, frame), awaiting their output.
    planned: VecDeque<(usize, usize, usize)>,
    state: SeqState,
    /// With [`Self::memoize`]: detections by (branch, sequence, frame, support frame of each
    /// member branch, ΔI reference frame), so that sweeping strategies computes each distinct
    /// output once.
    memo: Option<std::collections::HashMap<MemoKey, Vec<Det>>>,
}

type MemoKey = (usize, usize, usize, Vec<Option<usize>>, usize);

impl std::fmt::Debug for LiveSource<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveSource")
            .field("branches", &self.branches)
            .field("history", &self.history)
            .field("recomputed", &self.recomputed)
            .finish_non_exhaustive()
    }
}

impl<'b> LiveSource<'b> {
    pub fn new(
        loader: Rc<RefCell<Loader>>,
        branches: Vec<LiveBranch<'b>>,
        conf: f32,
        nms: f64,
        history: History,
    ) -> Self {
        Self {
            loader,
            branches,
            moe: None,
            conf,
            nms,
            history,
            log: Vec::new(),
            keep_log: false,
            recomputed: 0,
            support: Vec::new(),
            planned: VecDeque::new(),
            state: SeqState::default(),
            memo: None,
        }
    }

    /// Keep every output by what determines it (branch, frame, the frames its support features
    /// come from, the ΔI reference) and reuse it when the same computation comes again: a sweep
    /// over strategies then computes each distinct output once. The outputs are those of the
    /// computation itself; the buffers after a reused output are filled on demand.
    pub fn memoize(mut self) -> Self {
        self.memo = Some(std::collections::HashMap::new());
        self
    }

    /// Outputs computed (not reused) so far, with [`Self::memoize`].
    pub fn memoized(&self) -> usize {
        self.memo.as_ref().map_or(0, std::collections::HashMap::len)
    }

    /// The MoE baseline's gate (branch index [`Self::moe_index`]).
    pub fn with_moe(mut self, gate: Option<&'b SpeedRouter>) -> Self {
        self.moe = gate;
        self
    }

    /// Per branch, the runtime model of one support pass (a stale buffer recomputed), which the
    /// simulated clock charges under [`History::TruePrevious`].
    pub fn with_support(mut self, models: Vec<Option<RuntimeModel>>) -> Self {
        self.support = models.into_iter().map(|m| m.map(|m| m.sampler())).collect();
        self
    }

    /// The branch index of the MoE baseline (one past the last branch).
    pub fn moe_index(&self) -> usize {
        self.branches.len()
    }

    fn is_streamyolo(&self, b: usize) -> bool {
        self.branches
            .get(b)
            .is_some_and(|br| matches!(br.det.model, Model::StreamYolo(_)))
    }

    /// The branches that run for index `b` (all of them for the MoE index).
    fn members(&self, b: usize) -> Vec<usize> {
        if b == self.moe_index() {
            (0..self.branches.len()).collect()
        } else {
            vec![b]
        }
    }

    /// Start the sequence's state at its first processed frame: another sequence, or a frame
    /// not after the last one processed (a new pass over the split).
    fn enter(&mut self, sid: usize, k: usize) {
        if self.state.sid != Some(sid) || self.state.last.is_some_and(|l| k <= l) {
            self.state = SeqState {
                sid: Some(sid),
                last: None,
                buffers: (0..self.branches.len()).map(|_| None).collect(),
            };
        }
    }

    /// Run branch `b` (or the MoE mixture for [`Self::moe_index`]) on frame `k` of sequence
    /// `sid`, the next processed frame of that sequence: detections in original pixels.
    pub fn detect(&mut self, b: usize, sid: usize, k: usize) -> Result<Vec<Det>, RuntimeError> {
        self.enter(sid, k);
        if b > self.moe_index() || (b == self.moe_index() && self.moe.is_none()) {
            return Err(RuntimeError::Config(if b == self.moe_index() {
                "the MoE baseline needs a gate (none was given)".into()
            } else {
                format!("no branch {b} (the bank has {})", self.branches.len())
            }));
        }
        let before = self.recomputed;
        let key = self.memo.is_some().then(|| self.memo_key(b, sid, k));
        let cached = match (&self.memo, &key) {
            (Some(m), Some(key)) => m.get(key).cloned(),
            _ => None,
        };
        let dets = match cached {
            Some(d) => {
                // The same computation as before: its accounting and buffers, not its work.
                for m in self.members(b) {
                    if self.would_recompute(m, k) {
                        self.recomputed += 1;
                    }
                    if self.is_streamyolo(m) {
                        self.state.buffers[m] = Some((k, None));
                    }
                }
                d
            }
            None => {
                let d = if b == self.moe_index() {
                    self.detect_moe(sid, k)?
                } else {
                    let (decoded, r) = self.decoded(b, sid, k)?;
                    let nc = self.branches[b].det.spec.num_classes;
                    self.finish(&decoded, nc, r)?
                };
                if let (Some(m), Some(key)) = (&mut self.memo, key) {
                    m.insert(key, d.clone());
                }
                d
            }
        };
        let recomputed = self.recomputed - before;
        // What the clock was charged for this frame (simulated runs plan every processed frame):
        // entries of earlier frames were charged but never output (the over-running last one).
        while self
            .planned
            .front()
            .is_some_and(|&(ps, pk, _)| ps == sid && pk < k)
        {
            self.planned.pop_front();
        }
        if let Some(&(ps, pk, n)) = self.planned.front() {
            if (ps, pk) == (sid, k) {
                self.planned.pop_front();
                if n != recomputed {
                    return Err(RuntimeError::Config(format!(
                        "internal: the clock was charged {n} support pass(es) for sequence {sid} frame {k}, the output computed {recomputed}"
                    )));
                }
            }
        }
        self.state.last = Some(k);
        if self.keep_log {
            self.log.push(LiveOutput {
                sequence: sid,
                frame: k,
                branch: b,
                dets: dets.clone(),
                recomputed,
            });
        }
        Ok(dets)
    }

    /// Branch `b`'s decoded output `[A, 5 + C]` on frame `k` and the frame's resize ratio,
    /// advancing its buffer.
    fn decoded(&mut self, b: usize, sid: usize, k: usize) -> Result<(Tensor, f64), RuntimeError> {
        let br = &self.branches[b];
        let (h, w) = br.size;
        let det = br.det;
        // Frames come from the loader's device; a branch placed elsewhere gets them moved
        // (no-op when the devices agree, the usual case).
        let dev = det.vs.device();
        let (x, r) = self.loader.borrow_mut().get(sid, k, h, w)?;
        let x = x.to_device(dev);
        match &det.model {
            Model::StreamYolo(m) => {
                let support = self.support_features(m, b, sid, k, (h, w))?;
                let o = tch::no_grad(|| m.forward_streaming(&x, support.as_ref(), false));
                self.state.buffers[b] = Some((k, Some(o.pan_t)));
                Ok((o.decoded.get(0), r))
            }
            _ => {
                let past = {
                    let mut ld = self.loader.borrow_mut();
                    (1..=det.history())
                        .map(|j| {
                            ld.get(sid, k.saturating_sub(j), h, w)
                                .map(|p| p.0.to_device(dev))
                        })
                        .collect::<Result<Vec<_>, _>>()?
                };
                Ok((det.detect(&x, &past).get(0), r))
            }
        }
    }

    /// The frame whose features are branch `b`'s support on frame `k` (`None`: the current frame
    /// is its own support), by the rule of [`History`].
    fn support_frame(&self, b: usize, k: usize) -> Option<usize> {
        if !self.is_streamyolo(b) {
            return None;
        }
        match self.history {
            History::Processed => self.state.buffers[b]
                .as_ref()
                .map(|(f, _)| *f)
                .filter(|f| Some(*f) == self.state.last),
            History::TruePrevious => k.checked_sub(1),
        }
    }

    /// Whether branch `b`'s buffer must be recomputed from frame k − 1 for frame `k`.
    fn would_recompute(&self, b: usize, k: usize) -> bool {
        self.history == History::TruePrevious
            && k > 0
            && self.is_streamyolo(b)
            && self.state.buffers[b]
                .as_ref()
                .is_none_or(|(f, _)| *f + 1 != k)
    }

    fn memo_key(&self, b: usize, sid: usize, k: usize) -> MemoKey {
        let supports = self
            .members(b)
            .into_iter()
            .map(|m| self.support_frame(m, k))
            .collect();
        let reference = if b == self.moe_index() {
            self.history.reference_frame(k, self.state.last)
        } else {
            0
        };
        (b, sid, k, supports, reference)
    }

    /// Branch `b`'s support features for frame `k` ([`Self::support_frame`]): the buffer, the
    /// buffer's frame recomputed when a reused output left it empty, or (true-previous, stale)
    /// frame k − 1 recomputed and counted.
    fn support_features(
        &mut self,
        m: &dyronet_detectors::streamyolo::StreamYolo,
        b: usize,
        sid: usize,
        k: usize,
        (h, w): (usize, usize),
    ) -> Result<Option<[Tensor; 3]>, RuntimeError> {
        let Some(f) = self.support_frame(b, k) else {
            return Ok(None);
        };
        if self.would_recompute(b, k) {
            self.recomputed += 1;
        } else if let Some((held, Some(t))) = &self.state.buffers[b] {
            if *held == f {
                return Ok(Some(std::array::from_fn(|l| t[l].shallow_clone())));
            }
        }
        let (prev, _) = self.loader.borrow_mut().get(sid, f, h, w)?;
        let prev = prev.to_device(self.branches[b].det.vs.device());
        Ok(Some(tch::no_grad(|| m.features(&prev, false).1)))
    }

    /// Decoded `[A, 5 + C]` → NMS → boxes in original pixels.
    fn finish(&self, decoded: &Tensor, nc: i64, r: f64) -> Result<Vec<Det>, RuntimeError> {
        let pred: Vec<f32> = Vec::<f32>::try_from(decoded.flatten(0, -1))?;
        let mut dets = postprocess(&pred, nc as usize, self.conf, self.nms, false);
        for d in &mut dets {
            d.bbox.x1 /= r;
            d.bbox.y1 /= r;
            d.bbox.x2 /= r;
            d.bbox.y2 /= r;
        }
        Ok(dets)
    }

    /// The MoE baseline on frame `k`: every branch's decoded output weighted by the gate's
    /// softmax on ΔI_t, summed, then NMS.
    fn detect_moe(&mut self, sid: usize, k: usize) -> Result<Vec<Det>, RuntimeError> {
        let moe_err = |m: String| RuntimeError::Config(format!("moe: {m}"));
        let gate = self
            .moe
            .ok_or_else(|| moe_err("no MoE gate was given".into()))?;
        let first = self
            .branches
            .first()
            .ok_or_else(|| moe_err("the bank has no branches".into()))?;
        let size = first.size;
        let nc = first.det.spec.num_classes;
        if let Some(b) = self.branches.iter().find(|b| b.size != size) {
            return Err(moe_err(format!(
                "the MoE mixture needs one input size for every branch ({} runs at {:?}, {} at {:?})",
                first.name, size, b.name, b.size
            )));
        }
        let mut decoded: Vec<Tensor> = Vec::with_capacity(self.branches.len());
        let mut ratio = 1.0;
        for b in 0..self.branches.len() {
            let (d, r) = self.decoded(b, sid, k)?;
            // The mixture is summed on the first branch's device.
            let d = match decoded.first() {
                Some(first) => d.to_device(first.device()),
                None => d,
            };
            decoded.push(d);
            ratio = r;
        }
        let reference = self.history.reference_frame(k, self.state.last);
        let (x, refs) = {
            let mut ld = self.loader.borrow_mut();
            let x = ld.get(sid, k, size.0, size.1)?.0;
            let mut refs = Vec::new();
            for j in router_ref_frames(gate, k, reference) {
                let f = ld.get(sid, j, size.0, size.1)?.0;
                refs.push(tch::no_grad(|| gate.resize(&f)));
            }
            (x, refs)
        };
        let probs = tch::no_grad(|| gate.forward_history(&gate.resize(&x), &refs))
            .probs
            .view(-1);
        let weights = Vec::<f32>::try_from(&probs)?;
        let mixed = moe_combine(&decoded, &weights)?;
        self.finish(&mixed, nc, ratio)
    }
}

impl OutputSource for LiveSource<'_> {
    fn output(
        &mut self,
        branch: usize,
        sequence_index: usize,
        frame: usize,
        _image_id: i64,
    ) -> Result<StreamOutput, StreamError> {
        let dets = self
            .detect(branch, sequence_index, frame)
            .map_err(|e| StreamError::invalid(e.to_string()))?;
        let cats = self.loader.borrow().frames.cat_ids.clone();
        Ok(to_output(&dets, &cats))
    }

    fn extra_runtime_s(
        &mut self,
        branch: usize,
        sequence_index: usize,
        frame: usize,
        previous: Option<(usize, usize)>,
    ) -> Result<Option<f64>, StreamError> {
        if self.history != History::TruePrevious {
            return Ok(None);
        }
        // A new sequence or a new pass: what is still planned was never output.
        if self
            .planned
            .back()
            .is_some_and(|&(ps, pk, _)| ps != sequence_index || pk >= frame)
        {
            self.planned.clear();
        }
        let moe = self.moe_index();
        let mut total = None;
        let mut n = 0;
        // Frame 0 has no frame t−1: nothing to recompute.
        for b in self.members(branch).into_iter().filter(|_| frame > 0) {
            if !self.is_streamyolo(b) || holds_previous_frame(frame, previous, b, moe) {
                continue;
            }
            let name = &self.branches[b].name;
            let s = self
                .support
                .get_mut(b)
                .and_then(Option::as_mut)
                .ok_or_else(|| StreamError::Runtime {
                    branch: name.clone(),
                    message: "history true-previous recomputes stale StreamYOLO buffers, and the clock must charge that pass: give a latency profile with a \"support\" timing (dyronet bench latency)".into(),
                })?;
            let r = s.draw().ok_or_else(|| StreamError::Runtime {
                branch: name.clone(),
                message: "the support runtimes are used up".into(),
            })?;
            total = Some(total.unwrap_or(0.0) + r);
            n += 1;
        }
        self.planned.push_back((sequence_index, frame, n));
        Ok(total)
    }

    /// The support passes' generators (the streaming oracle simulates a sequence many times).
    fn draw_state(&self) -> Option<DrawState> {
        Some(DrawState(self.support.clone()))
    }

    fn restore_draw_state(&mut self, state: &DrawState) {
        self.support.clone_from(&state.0);
    }
}

/// Detections (original pixels) as a streaming output.
pub fn to_output(dets: &[Det], cat_ids: &[i64]) -> StreamOutput {
    let mut o = StreamOutput::default();
    for d in dets {
        o.bboxes_ltrb
            .push([d.bbox.x1, d.bbox.y1, d.bbox.x2, d.bbox.y2]);
        o.scores.push(f64::from(d.score()));
        o.labels
            .push(cat_ids.get(d.class).copied().unwrap_or(d.class as i64));
    }
    o
}

/// How a frame-looking strategy decides.
enum FrameRule<'b> {
    Router(&'b Bank),
    MeanDiff { smallest: usize, largest: usize },
}

/// A strategy that looks at the frame: ΔI_t between the candidate frame and the frame
/// [`History::reference_frame`] names, at the branches' input size.
pub struct FramePolicy<'b> {
    rule: FrameRule<'b>,
    loader: Rc<RefCell<Loader>>,
    size: (usize, usize),
    history: History,
    name: String,
    /// The router's 100×100 resizes of recent frames, by (sequence, frame): each frame is
    /// resized once and reused as the next frame's reference.
    resized: VecDeque<((usize, usize), Tensor)>,
    /// How many resizes are kept.
    keep: usize,
}

impl std::fmt::Debug for FramePolicy<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FramePolicy")
            .field("name", &self.name)
            .field("size", &self.size)
            .field("history", &self.history)
            .finish_non_exhaustive()
    }
}

/// The earlier frames whose resizes the router input of frame `k` is built from, most recent
/// first: the history rule's `reference` for diff / concat, the camera frames k−1 … k−N (the
/// first frame repeating before a sequence starts) for diff-stack:N.
fn router_ref_frames(net: &SpeedRouter, k: usize, reference: usize) -> Vec<usize> {
    let input = net.config.input;
    if input.camera_history() {
        (1..=input.history()).map(|j| k.saturating_sub(j)).collect()
    } else {
        vec![reference]
    }
}

impl FramePolicy<'_> {
    fn resized(&mut self, net: &SpeedRouter, sid: usize, k: usize) -> Result<Tensor, StreamError> {
        if let Some((_, t)) = self.resized.iter().find(|(key, _)| *key == (sid, k)) {
            return Ok(t.shallow_clone());
        }
        let (h, w) = self.size;
        let (x, _) = self
            .loader
            .borrow_mut()
            .get(sid, k, h, w)
            .map_err(|e| StreamError::invalid(e.to_string()))?;
        let t = tch::no_grad(|| net.resize(&x));
        self.keep_resized(sid, k, t.shallow_clone());
        Ok(t)
    }

    fn keep_resized(&mut self, sid: usize, k: usize, t: Tensor) {
        if self.resized.iter().any(|(key, _)| *key == (sid, k)) {
            return;
        }
        self.resized.push_back(((sid, k), t));
        while self.resized.len() > self.keep {
            self.resized.pop_front();
        }
    }
}

impl Policy for FramePolicy<'_> {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn choose(&mut self, ctx: &FrameContext<'_>) -> Result<usize, StreamError> {
        let sid = ctx.sequence_index;
        let k = ctx.frame;
        let reference = self
            .history
            .reference_frame(k, ctx.previous.map(|(f, _)| f));
        let (loader, (h, w)) = (self.loader.clone(), self.size);
        let frame = |j: usize| -> Result<Tensor, StreamError> {
            loader
                .borrow_mut()
                .get(sid, j, h, w)
                .map(|p| p.0)
                .map_err(|e| StreamError::invalid(e.to_string()))
        };
        match &self.rule {
            FrameRule::MeanDiff { smallest, largest } => Ok(mean_diff_choice(
                &frame(k)?,
                &frame(reference)?,
                *smallest,
                *largest,
            )),
            FrameRule::Router(bank) => {
                let bank = *bank;
                let r = bank.router.as_ref().ok_or_else(|| StreamError::Policy {
                    policy: self.name.clone(),
                    message: "the bank has no router weights".into(),
                })?;
                let out = match bank.feed {
                    FrameFeed::Paper => {
                        // R(reference) (diff-stack: R(I_{t−1}) … R(I_{t−N})) was kept from when
                        // it was the frame (resized once); route_frame resizes this frame, kept
                        // for the frames after it.
                        // Oldest first into the cache, so that the most recent frames (the
                        // next decision's references) are evicted last.
                        let mut refs = Vec::new();
                        for j in router_ref_frames(&r.net, k, reference).into_iter().rev() {
                            refs.push(self.resized(&r.net, sid, j)?);
                        }
                        refs.reverse();
                        let (out, now) = route_frame(&r.net, &frame(k)?, &refs);
                        self.keep_resized(sid, k, now);
                        out
                    }
                    FrameFeed::Upstream => {
                        let past = (0..3)
                            .map(|j| frame(reference.saturating_sub(j)))
                            .collect::<Result<Vec<_>, _>>()?;
                        let input = bank.upstream_input(&frame(k)?, &past).map_err(|e| {
                            StreamError::Policy {
                                policy: self.name.clone(),
                                message: e.to_string(),
                            }
                        })?;
                        tch::no_grad(|| r.net.forward(&input))
                    }
                };
                Ok(out.argmax().first().copied().unwrap_or(0))
            }
        }
    }
}

/// The strategies the live path runs as a policy ([`build_policy`]); `streaming-oracle` is a
/// search rather than a policy: `dyronet_stream::streaming_oracle` on a (memoised)
/// [`LiveSource`] decides, and its table is then a policy like any other.
pub const LIVE_STRATEGIES: [StrategyKind; 7] = [
    StrategyKind::Router,
    StrategyKind::Fixed,
    StrategyKind::Random,
    StrategyKind::MeanDiff,
    StrategyKind::Moe,
    StrategyKind::Table,
    StrategyKind::StateTable,
];

/// The policy of `spec` over the branches `names` (parameter counts `params`) of `bank`:
/// `moe` is [`FixedPolicy`] on the MoE index `names.len()` (the [`LiveSource`] needs a gate);
/// `table:FILE` reads the file ([`TablePolicy::read`], branch names among `names`);
/// `state-table:FILE` reads the per-state table ([`StateTable::read`]) and each frame's state from
/// `gt`'s image records.
#[allow(clippy::too_many_arguments)]
pub fn build_policy<'b>(
    spec: &StrategySpec,
    names: &[String],
    params: &[i64],
    bank: Option<&'b Bank>,
    loader: &Rc<RefCell<Loader>>,
    size: (usize, usize),
    history: History,
    gt: &dyronet_data::CocoGt,
) -> Result<Box<dyn Policy + 'b>, RuntimeError> {
    let cfg = |e: StreamError| RuntimeError::Config(e.to_string());
    if let StrategySpec::StreamingOracle { .. } = spec {
        return Err(RuntimeError::Config(format!(
            "strategy {spec} is a search, not a per-frame policy: run it with dyronet_stream::streaming_oracle on the live source (`stream run --strategy {spec}` does)"
        )));
    }
    spec.check_supported(&LIVE_STRATEGIES, "the live path (`stream run`, the demo)")
        .map_err(cfg)?;
    let rule = match spec {
        StrategySpec::Table(f) => return Ok(Box::new(TablePolicy::read(f, names).map_err(cfg)?)),
        StrategySpec::StateTable(f) => {
            let t = StateTable::read(f).map_err(cfg)?;
            return Ok(Box::new(
                t.policy(names, gt, &f.display().to_string()).map_err(cfg)?,
            ));
        }
        StrategySpec::Fixed(b) => return Ok(Box::new(FixedPolicy(b.resolve(names).map_err(cfg)?))),
        StrategySpec::Random { seed } => return Ok(Box::new(RandomPolicy::new(*seed))),
        StrategySpec::Moe => return Ok(Box::new(FixedPolicy(names.len()))),
        StrategySpec::MeanDiff => {
            let (smallest, largest) = smallest_largest(params);
            FrameRule::MeanDiff { smallest, largest }
        }
        StrategySpec::Router => {
            let bank =
                bank.ok_or_else(|| RuntimeError::Config("strategy router needs a bank".into()))?;
            if bank.router.is_none() {
                return Err(RuntimeError::Config(
                    "strategy router: the bank has no router weights ([router] weights = ...)"
                        .into(),
                ));
            }
            FrameRule::Router(bank)
        }
        other => {
            return Err(RuntimeError::Config(format!(
                "internal: strategy {other} passed the live path's check"
            )))
        }
    };
    // Enough kept resizes for the router's input (diff-stack:N reads N earlier frames) and the
    // frames a schedule skips between two decisions.
    let keep = match &rule {
        FrameRule::Router(b) => b
            .router
            .as_ref()
            .map_or(4, |r| 4.max(r.net.config.input.history() + 2)),
        FrameRule::MeanDiff { .. } => 4,
    };
    Ok(Box::new(FramePolicy {
        rule,
        loader: loader.clone(),
        size,
        history,
        name: spec.to_string(),
        resized: VecDeque::new(),
        keep,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_buffer_holds_the_previous_frame_only_after_its_branch_ran_on_it() {
        // Branch 0 of two, MoE index 2.
        assert!(!holds_previous_frame(0, None, 0, 2));
        assert!(holds_previous_frame(5, Some((4, 0)), 0, 2));
        assert!(!holds_previous_frame(5, Some((4, 1)), 0, 2));
        assert!(!holds_previous_frame(5, Some((3, 0)), 0, 2));
        assert!(holds_previous_frame(5, Some((4, 2)), 0, 2));
    }

    #[test]
    fn a_diff_stack_router_reads_the_camera_frames_whatever_the_history_rule() {
        use dyronet_router::{RouterConfig, RouterInput};
        let vs = tch::nn::VarStore::new(tch::Device::Cpu);
        let mk = |input| {
            SpeedRouter::new(
                &vs.root(),
                RouterConfig {
                    k: 2,
                    input,
                    antialias: false,
                },
            )
        };
        let stack = mk(RouterInput::DiffStack(3));
        // Frame 7 whose reference (the last processed frame) is 4: frames 6, 5, 4.
        assert_eq!(router_ref_frames(&stack, 7, 4), vec![6, 5, 4]);
        assert_eq!(router_ref_frames(&stack, 1, 0), vec![0, 0, 0]);
        assert_eq!(router_ref_frames(&stack, 0, 0), vec![0, 0, 0]);
        let vs2 = tch::nn::VarStore::new(tch::Device::Cpu);
        let diff = SpeedRouter::new(&vs2.root(), RouterConfig::new(2));
        assert_eq!(router_ref_frames(&diff, 7, 4), vec![4]);
    }

    #[test]
    fn history_reference_frames() {
        assert_eq!(History::Processed.reference_frame(7, Some(4)), 4);
        assert_eq!(History::Processed.reference_frame(0, None), 0);
        assert_eq!(History::TruePrevious.reference_frame(7, Some(4)), 6);
        assert_eq!(History::TruePrevious.reference_frame(0, None), 0);
        assert_eq!(History::parse("processed").expect("p"), History::Processed);
        assert!(History::parse("previous").is_err());
    }
}
