//! The live streaming path: frames of an Argoverse-HD split loaded on demand, bank branches run on
//! exactly the frames a scheduler processes, and the branch-selection strategies that look at the
//! frames (router, mean-diff). Shared by `dyronet stream run`, `dyronet bench latency` and the demo.

use std::cell::RefCell;
use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::rc::Rc;

use anyhow::Context;
use dyronet_data::argoverse::Layout;
use dyronet_data::preprocess::{decode_file, letterbox};
use dyronet_data::{CocoGt, StreamOutput};
use dyronet_detectors::postprocess::{postprocess, Det};
use dyronet_detectors::zoo::Detector;
use dyronet_router::moe::moe_combine;
use dyronet_router::router::{upstream_router_input, UpstreamInput};
use dyronet_router::{Bank, FrameFeed, SpeedRouter};
use dyronet_stream::{FixedPolicy, FrameContext, OutputSource, Policy, RandomPolicy, StreamError};
use tch::{Kind, Tensor};

/// The frames of a split, per sequence in annotation order: (image id, file).
#[derive(Debug, Clone)]
pub struct Frames {
    pub seqs: Vec<Vec<(i64, PathBuf)>>,
    /// Category id of each class index (sorted category ids).
    pub cat_ids: Vec<i64>,
}

impl Frames {
    /// The frames of `gt` under `ROOT/Argoverse-1.1/tracking`.
    pub fn of(gt: &CocoGt, ann: &Path, root: &Path) -> anyhow::Result<Self> {
        let layout = Layout {
            annotations: ann.to_path_buf(),
            image_root: root.join("Argoverse-1.1").join("tracking"),
        };
        let frames = gt.frames_by_sequence(&ann.display().to_string())?;
        let seqs = frames
            .iter()
            .map(|f| {
                f.iter()
                    .map(|&i| {
                        Ok((
                            gt.images[i].id,
                            layout
                                .image_path(gt, i)
                                .with_context(|| format!("images[{i}] names no file"))?,
                        ))
                    })
                    .collect::<anyhow::Result<Vec<_>>>()
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        let mut cat_ids: Vec<i64> = gt.categories.iter().map(|c| c.id).collect();
        cat_ids.sort_unstable();
        Ok(Self { seqs, cat_ids })
    }
}

/// A letterboxed frame `[1, 3, H, W]` and its resize ratio.
pub type Prepared = (Tensor, f64);

/// Decodes and letterboxes frames on demand, keeping the most recent ones.
#[derive(Debug)]
pub struct Loader {
    pub frames: Frames,
    cache: HashMap<(usize, usize, usize, usize), (Tensor, f64)>,
    order: VecDeque<(usize, usize, usize, usize)>,
    /// Frames decoded so far.
    pub decoded: usize,
    /// Prepared frames kept (the oldest is dropped beyond this).
    pub capacity: usize,
}

impl Loader {
    pub fn new(frames: Frames) -> Self {
        Self {
            frames,
            cache: HashMap::new(),
            order: VecDeque::new(),
            decoded: 0,
            capacity: 24,
        }
    }

    /// Drop every prepared frame.
    pub fn clear(&mut self) {
        self.cache.clear();
        self.order.clear();
    }

    /// Frame `k` of sequence `sid` letterboxed to `h`×`w`.
    pub fn get(
        &mut self,
        sid: usize,
        k: usize,
        h: usize,
        w: usize,
    ) -> Result<Prepared, StreamError> {
        let key = (sid, k, h, w);
        if let Some((t, r)) = self.cache.get(&key) {
            return Ok((t.shallow_clone(), *r));
        }
        let (_, path) = self
            .frames
            .seqs
            .get(sid)
            .and_then(|s| s.get(k))
            .ok_or_else(|| StreamError::invalid(format!("no frame {k} in sequence {sid}")))?;
        let img = decode_file(path).map_err(|e| StreamError::invalid(format!("{e:#}")))?;
        let (chw, r) = letterbox(&img, h, w);
        let t = Tensor::from_slice(&chw).reshape([1, 3, h as i64, w as i64]);
        self.decoded += 1;
        self.cache.insert(key, (t.shallow_clone(), r));
        self.order.push_back(key);
        while self.order.len() > self.capacity {
            if let Some(old) = self.order.pop_front() {
                self.cache.remove(&old);
            }
        }
        Ok((t, r))
    }
}

/// One branch as the live path runs it: a detector at an input size.
#[derive(Debug)]
pub struct LiveBranch<'b> {
    pub name: String,
    pub det: &'b Detector,
    pub size: (usize, usize),
}

/// Runs the chosen branch on the frame the schedule processes, with the true frames t−1, t−2, …
/// as history (the sequence start repeats the first frame, as the dispatcher does), so the output
/// equals the branch's offline output on that frame whatever ran before. StreamYOLO branches
/// therefore recompute the support features (the dispatcher's exact `recompute` rule).
///
/// With a MoE gate, branch index `branches.len()` is the MoE baseline (SPEC §2.3): every branch
/// runs on the frame and their decoded outputs are mixed by the gate's softmax on ΔI_t before NMS.
pub struct LiveSource<'b> {
    pub loader: Rc<RefCell<Loader>>,
    pub branches: Vec<LiveBranch<'b>>,
    /// The MoE gate (a router-shaped network trained by a `moe` phase of `dyronet train dyronet`).
    pub moe: Option<&'b SpeedRouter>,
    pub conf: f32,
    pub nms: f64,
    /// Per emitted output: (sequence, frame, branch, detections in original pixels).
    pub log: Vec<(usize, usize, usize, Vec<Det>)>,
    pub keep_log: bool,
}

impl LiveSource<'_> {
    /// The branch index of the MoE baseline (one past the last branch).
    pub fn moe_index(&self) -> usize {
        self.branches.len()
    }

    /// Run branch `b` on frame `k` of sequence `sid` (or the MoE mixture for
    /// [`Self::moe_index`]): detections in original pixels.
    pub fn detect(&mut self, b: usize, sid: usize, k: usize) -> Result<Vec<Det>, StreamError> {
        if b == self.moe_index() {
            return self.detect_moe(sid, k);
        }
        let br = self
            .branches
            .get(b)
            .ok_or_else(|| StreamError::invalid(format!("no branch {b}")))?;
        let (h, w) = br.size;
        let (x, r, past) = self.frame_and_history(sid, k, (h, w), br.det.history())?;
        let decoded = br.det.detect(&x, &past).get(0);
        self.finish(&decoded, br.det.spec.num_classes, r)
    }

    /// Frame `k` at `size`, its resize ratio and the frames k−1, …, k−`history` (clamped at 0).
    fn frame_and_history(
        &self,
        sid: usize,
        k: usize,
        (h, w): (usize, usize),
        history: usize,
    ) -> Result<(Tensor, f64, Vec<Tensor>), StreamError> {
        let mut ld = self.loader.borrow_mut();
        let (x, r) = ld.get(sid, k, h, w)?;
        let past = (1..=history)
            .map(|j| ld.get(sid, k.saturating_sub(j), h, w).map(|p| p.0))
            .collect::<Result<Vec<_>, _>>()?;
        Ok((x, r, past))
    }

    /// Decoded `[A, 5 + C]` → NMS → boxes in original pixels.
    fn finish(&self, decoded: &Tensor, nc: i64, r: f64) -> Result<Vec<Det>, StreamError> {
        let pred: Vec<f32> = Vec::<f32>::try_from(decoded.flatten(0, -1))
            .map_err(|e| StreamError::invalid(format!("libtorch: {e}")))?;
        let mut dets = postprocess(&pred, nc as usize, self.conf, self.nms, false);
        for d in &mut dets {
            d.bbox.x1 /= r;
            d.bbox.y1 /= r;
            d.bbox.x2 /= r;
            d.bbox.y2 /= r;
        }
        Ok(dets)
    }

    /// The MoE baseline on frame `k`: every branch's decoded output weighted by the gate's softmax
    /// on ΔI_t (frame k minus the true frame k−1), summed, then NMS.
    fn detect_moe(&mut self, sid: usize, k: usize) -> Result<Vec<Det>, StreamError> {
        let moe_err = |m: String| StreamError::Policy {
            policy: "moe".into(),
            message: m,
        };
        let gate = self
            .moe
            .ok_or_else(|| moe_err("no MoE gate was given".into()))?;
        let first = self
            .branches
            .first()
            .ok_or_else(|| moe_err("the bank has no branches".into()))?;
        let size = first.size;
        if let Some(b) = self.branches.iter().find(|b| b.size != size) {
            return Err(moe_err(format!(
                "the MoE mixture needs one input size for every branch ({} runs at {:?}, {} at {:?})",
                first.name, size, b.name, b.size
            )));
        }
        let history = self
            .branches
            .iter()
            .map(|b| b.det.history())
            .max()
            .unwrap_or(0);
        let (x, r, past) = self.frame_and_history(sid, k, size, history.max(1))?;
        let decoded: Vec<Tensor> = self
            .branches
            .iter()
            .map(|b| b.det.detect(&x, &past[..b.det.history()]).get(0))
            .collect();
        let probs = tch::no_grad(|| gate.forward_frames(&gate.resize(&x), &gate.resize(&past[0])))
            .probs
            .view(-1);
        let weights = Vec::<f32>::try_from(&probs)
            .map_err(|e| StreamError::invalid(format!("libtorch: {e}")))?;
        let mixed = moe_combine(&decoded, &weights).map_err(|e| moe_err(e.to_string()))?;
        self.finish(&mixed, first.det.spec.num_classes, r)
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
        let dets = self.detect(branch, sequence_index, frame)?;
        let cats = self.loader.borrow().frames.cat_ids.clone();
        let out = to_output(&dets, &cats);
        if self.keep_log {
            self.log.push((sequence_index, frame, branch, dets));
        }
        Ok(out)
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

/// How the strategy looks at frames: the router (resized 100×100 difference) or the sign of the
/// mean frame difference.
enum FrameRule<'b> {
    Router(&'b Bank),
    MeanDiff { smallest: usize, largest: usize },
}

/// A strategy that looks at the frame (ΔI_t between the candidate frame and the true previous
/// frame of the sequence, at `size`).
pub struct FramePolicy<'b> {
    rule: FrameRule<'b>,
    loader: Rc<RefCell<Loader>>,
    size: (usize, usize),
    name: String,
}

impl Policy for FramePolicy<'_> {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn choose(&mut self, ctx: &FrameContext<'_>) -> Result<usize, StreamError> {
        let (h, w) = self.size;
        let mut ld = self.loader.borrow_mut();
        let sid = ctx.sequence_index;
        let (x, _) = ld.get(sid, ctx.frame, h, w)?;
        let (p, _) = ld.get(sid, ctx.frame.saturating_sub(1), h, w)?;
        drop(ld);
        match &self.rule {
            FrameRule::MeanDiff { smallest, largest } => {
                let mut m = (&x - &p).mean(Kind::Double).double_value(&[]);
                if m.abs() < 1e-6 {
                    m = 0.0;
                }
                Ok(if m > 0.0 { *largest } else { *smallest })
            }
            FrameRule::Router(bank) => {
                let r = bank.router.as_ref().ok_or_else(|| StreamError::Policy {
                    policy: self.name.clone(),
                    message: "the bank has no router weights".into(),
                })?;
                let out = match bank.feed {
                    FrameFeed::Paper => {
                        tch::no_grad(|| r.net.forward_frames(&r.net.resize(&x), &r.net.resize(&p)))
                    }
                    FrameFeed::Upstream => {
                        let input =
                            upstream_router_input(UpstreamInput::Tensor(&Tensor::cat(&[x, p], 1)))
                                .map_err(|e| StreamError::Policy {
                                    policy: self.name.clone(),
                                    message: e.to_string(),
                                })?;
                        tch::no_grad(|| r.net.forward(&input))
                    }
                };
                Ok(out.argmax().first().copied().unwrap_or(0))
            }
        }
    }
}

/// Parameters per branch (the mean-diff rule's smallest and largest).
pub fn smallest_largest(params: &[i64]) -> (usize, usize) {
    let k = params.len();
    let smallest = (0..k).min_by_key(|&i| (params[i], i)).unwrap_or(0);
    let largest = (0..k).max_by_key(|&i| (params[i], i)).unwrap_or(0);
    (smallest, largest)
}

/// Build a strategy: `router`, `fixed:K` (index or branch name), `random[:SEED]`, `mean-diff`,
/// `moe` (branch index `names.len()`: the caller's [`LiveSource`] needs a gate).
pub fn strategy<'b>(
    spec: &str,
    names: &[String],
    params: &[i64],
    bank: Option<&'b Bank>,
    loader: &Rc<RefCell<Loader>>,
    size: (usize, usize),
) -> anyhow::Result<Box<dyn Policy + 'b>> {
    if let Some(k) = spec.strip_prefix("fixed:") {
        let i = match k.parse::<usize>() {
            Ok(i) => i,
            Err(_) => names.iter().position(|n| n == k).with_context(|| {
                format!(
                    "--strategy {spec}: no branch \"{k}\" (branches: {})",
                    names.join(", ")
                )
            })?,
        };
        anyhow::ensure!(
            i < names.len(),
            "--strategy {spec}: there are {} branches (0..{})",
            names.len(),
            names.len() - 1
        );
        return Ok(Box::new(FixedPolicy(i)));
    }
    if spec == "random" {
        return Ok(Box::new(RandomPolicy::new(0)));
    }
    if spec == "moe" {
        // The caller's source mixes every branch for the index one past the last (LiveSource).
        return Ok(Box::new(FixedPolicy(names.len())));
    }
    if let Some(s) = spec.strip_prefix("random:") {
        let seed = s.parse::<u32>().with_context(|| {
            format!("--strategy {spec}: the seed must be an integer in 0..2^32")
        })?;
        return Ok(Box::new(RandomPolicy::new(u64::from(seed))));
    }
    let rule = match spec {
        "mean-diff" => {
            let (smallest, largest) = smallest_largest(params);
            FrameRule::MeanDiff { smallest, largest }
        }
        "router" => {
            let bank = bank.context("--strategy router needs a bank")?;
            anyhow::ensure!(
                bank.router.is_some(),
                "--strategy router: the bank has no router weights ([router] weights = ...)"
            );
            FrameRule::Router(bank)
        }
        _ => anyhow::bail!(
            "--strategy \"{spec}\": expected router, fixed:K, random, random:SEED, mean-diff or moe"
        ),
    };
    Ok(Box::new(FramePolicy {
        rule,
        loader: loader.clone(),
        size,
        name: spec.to_string(),
    }))
}

/// An output source that moves a progress bar to the frame of the stream it has reached (frames
/// of earlier sequences plus this one's frame index): the bar's length is every frame of the split.
pub struct WithProgress<'s> {
    pub inner: &'s mut dyn OutputSource,
    /// Frames before each sequence.
    pub offsets: Vec<usize>,
    pub bar: crate::progress::Bar,
}

impl<'s> WithProgress<'s> {
    /// `seqs`: the frames of each sequence, as the simulation walks them.
    pub fn new(inner: &'s mut dyn OutputSource, seqs: &[Vec<(i64, PathBuf)>], label: &str) -> Self {
        let mut offsets = Vec::with_capacity(seqs.len());
        let mut n = 0;
        for s in seqs {
            offsets.push(n);
            n += s.len();
        }
        Self {
            inner,
            offsets,
            bar: crate::progress::bar(n as u64, label, "frames"),
        }
    }
}

impl OutputSource for WithProgress<'_> {
    fn output(
        &mut self,
        branch: usize,
        sequence_index: usize,
        frame: usize,
        image_id: i64,
    ) -> Result<StreamOutput, StreamError> {
        let o = self.inner.output(branch, sequence_index, frame, image_id)?;
        let before = self.offsets.get(sequence_index).copied().unwrap_or(0);
        self.bar.set_position((before + frame + 1) as u64);
        Ok(o)
    }
}
