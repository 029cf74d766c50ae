//! The dispatcher (SPEC §1.3, §2.3, §6.3 item 5): per frame, choose a branch per sample by a
//! [`Policy`], run only that branch, and give it correct history whatever ran before.
//!
//! * The dispatcher keeps, per stream (sequence slot), the raw preprocessed frames t−1, t−2, …
//!   (as many as the most demanding branch needs). A branch that was not chosen on earlier frames
//!   still gets the true [t, t−1, …] input; at a sequence start missing frames repeat the oldest
//!   available one (upstream's sequence-start rule; the first frame is its own t−1).
//! * In a batch every sample goes to its own branch; samples routed to the same branch run
//!   together.
//! * [`Mode::Streaming`]: StreamYOLO branches reuse their own feature buffer (the PAFPN outputs of
//!   the previous processed frame, `on_pipe`). A buffer is *stale* when that branch did not run
//!   on frame t−1; [`StaleBuffer::Recompute`] (default) recomputes the support features from the
//!   stored raw frame t−1 (exact: the output equals the offline one, at one extra backbone pass),
//!   [`StaleBuffer::CurrentFrame`] uses the current frame as support (SPEC §6.3's cheaper rule).
//!   Other families run on the stored raw frames in either mode.
//! * The router ([`Policy::Router`], `feed = "paper"`) resizes each frame to 100×100 once and keeps
//!   it per stream, so ΔI_t is formed at 100×100 ([`crate::SpeedRouter::forward_frames`]; equal
//!   to upstream's difference-then-resize up to float rounding). `feed = "upstream"` runs
//!   upstream's exact slicing at full size instead.

use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use dyronet_data::samples::SplitMix64;
use dyronet_detectors::zoo::Model;
use dyronet_stream::{random_branch, StrategyKind, StrategySpec};
use tch::{Kind, Tensor};

use crate::bank::Bank;
use crate::router::FrameFeed;
use crate::stale::StaleBuffer;
use crate::RouterError;

/// What the oracle callback is asked about one sample.
#[derive(Debug)]
pub struct OracleQuery<'a> {
    pub stream: usize,
    /// Index of the frame in its sequence (0 = first).
    pub frame_index: u64,
    /// `[1, 3, H, W]`
    pub frame: &'a Tensor,
}

/// The oracle: any function that names the best branch for a sample (e.g. the one with the lowest
/// loss against the ground truth, computed by the caller).
pub type OracleFn = Box<dyn FnMut(&OracleQuery<'_>) -> usize + Send>;

/// How the branch of each sample is chosen.
pub enum Policy {
    /// σ = argmax of the router (then the bank's batch rule).
    Router,
    /// Always branch k.
    Fixed(usize),
    /// Uniform per sample, keyed by (seed, stream, frame index): [`random_branch`], the draw of
    /// every command.
    Random { seed: u64 },
    /// 𝔼\[ΔI_t\] sign: m = mean of ΔI_t over 3·H·W in f64, |m| < 1e-6 → 0; the largest branch
    /// (by parameter count) when m > 0, else the smallest (SPEC §2.3).
    MeanDiff,
    /// A per-sample callback (the upper-bound oracle).
    Oracle(OracleFn),
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Router => write!(f, "router"),
            Self::Fixed(k) => write!(f, "fixed:{k}"),
            Self::Random { seed } => write!(f, "random:{seed}"),
            Self::MeanDiff => write!(f, "mean-diff"),
            Self::Oracle(_) => write!(f, "oracle"),
        }
    }
}

impl Policy {
    /// `router`, `fixed:K` (index or branch name among `names`), `random[:SEED]` or `mean-diff`,
    /// in the one strategy grammar ([`StrategySpec`]).
    pub fn parse(s: &str, names: &[String]) -> Result<Self, RouterError> {
        let cfg = |e: dyronet_stream::StreamError| RouterError::Config(e.to_string());
        let kinds = [
            StrategyKind::Router,
            StrategyKind::Fixed,
            StrategyKind::Random,
            StrategyKind::MeanDiff,
        ];
        Ok(
            match StrategySpec::parse_supported(s, &kinds, "the dispatcher").map_err(cfg)? {
                StrategySpec::Router => Self::Router,
                StrategySpec::Fixed(b) => Self::Fixed(b.resolve(names).map_err(cfg)?),
                StrategySpec::Random { seed } => Self::Random { seed },
                StrategySpec::MeanDiff => Self::MeanDiff,
                other => {
                    return Err(RouterError::Config(format!(
                        "internal: strategy {other} passed the dispatcher's check"
                    )))
                }
            },
        )
    }
}

/// Offline (every branch on raw frames) or streaming (StreamYOLO feature buffers).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Mode {
    #[default]
    Offline,
    Streaming {
        stale: StaleBuffer,
    },
}

/// One input sample.
#[derive(Debug)]
pub struct FrameIn {
    /// The stream (sequence slot) the frame belongs to; its history is kept per stream.
    pub stream: usize,
    /// `[3, H, W]` or `[1, 3, H, W]`, preprocessed BGR 0..255.
    pub frame: Tensor,
    /// The first frame of a new sequence on this stream (history and buffers are dropped).
    pub new_sequence: bool,
}

/// The result for one sample.
#[derive(Debug)]
pub struct Routed {
    pub stream: usize,
    pub frame_index: u64,
    pub branch: usize,
    /// Router probabilities (router policy only).
    pub probs: Option<Vec<f32>>,
    /// Decoded head output `[A, 5 + C]` (cx, cy, w, h in input pixels, obj, class scores).
    pub decoded: Tensor,
    /// Streaming only: the support features were recomputed from the raw frame t−1.
    pub recomputed_support: bool,
}

/// Running totals for reports.
#[derive(Debug, Clone, Default)]
pub struct DispatchStats {
    pub frames: usize,
    /// Samples per branch.
    pub per_branch: Vec<usize>,
    /// Wall seconds spent in the router (policy) and in the branches.
    pub router_s: f64,
    pub branch_s: f64,
    /// Streaming: support features recomputed for a stale buffer.
    pub recomputed: usize,
}

#[derive(Debug, Default)]
struct StreamState {
    /// t−1, t−2, … (most recent first), each `[1, 3, H, W]`.
    past: VecDeque<Tensor>,
    /// Index of the next frame.
    next: u64,
    /// Per branch: the frame index its buffer holds and the PAFPN outputs.
    buffers: Vec<Option<(u64, [Tensor; 3])>>,
    /// The router's 100×100 resizes of the latest frames, most recent first (`[1, 3, 100, 100]`
    /// each; as many as the router's input needs: one for diff, N for diff-stack:N).
    resized: VecDeque<Tensor>,
}

/// Frame t−1−`j` of a stream (the oldest kept one, or `x` itself, when it has fewer).
fn past_of(st: &StreamState, x: &Tensor, j: usize) -> Tensor {
    st.past
        .get(j)
        .or_else(|| st.past.back())
        .unwrap_or(x)
        .shallow_clone()
}

/// The dispatcher over a loaded [`Bank`].
#[derive(Debug)]
pub struct Dispatcher<'b> {
    pub bank: &'b Bank,
    pub policy: Policy,
    pub mode: Mode,
    pub stats: DispatchStats,
    rng: SplitMix64,
    streams: BTreeMap<usize, StreamState>,
    smallest: usize,
    largest: usize,
}

impl<'b> Dispatcher<'b> {
    pub fn new(bank: &'b Bank, policy: Policy, mode: Mode) -> Result<Self, RouterError> {
        let k = bank.k();
        match &policy {
            Policy::Router if bank.router.is_none() => {
                return Err(RouterError::Config(
                    "policy router: the bank has no router weights ([router] weights, or a checkpoint with speed_detector.*)".into(),
                ))
            }
            Policy::Fixed(i) if *i >= k => {
                return Err(RouterError::Config(format!(
                    "policy fixed:{i}: the bank has {k} branches (0..{})",
                    k - 1
                )))
            }
            _ => {}
        }
        let params: Vec<i64> = bank.branches.iter().map(|b| b.num_params()).collect();
        let (smallest, largest) = crate::rules::smallest_largest(&params);
        let seed = match &policy {
            Policy::Random { seed } => *seed,
            _ => 0,
        };
        Ok(Self {
            bank,
            policy,
            mode,
            stats: DispatchStats {
                per_branch: vec![0; k],
                ..DispatchStats::default()
            },
            rng: SplitMix64::new(seed),
            streams: BTreeMap::new(),
            smallest,
            largest,
        })
    }

    /// Forget a stream's history and buffers.
    pub fn reset(&mut self, stream: usize) {
        self.streams.remove(&stream);
    }

    /// Route and run one frame per sample. Each sample's stream must appear at most once.
    /// Check the batch and normalise each frame to `[1, 3, H, W]` f32; a new sequence drops its
    /// stream's history. Returns the frames and each one's index in its stream.
    fn admit(&mut self, batch: &[FrameIn]) -> Result<(Vec<Tensor>, Vec<u64>), RouterError> {
        let mut seen = std::collections::BTreeSet::new();
        let home = self.bank.home_device();
        // Normalise inputs and gather each sample's frames t, t−1, ….
        let mut cur = Vec::with_capacity(batch.len());
        let mut index = Vec::with_capacity(batch.len());
        for f in batch {
            if !seen.insert(f.stream) {
                return Err(RouterError::Shape(format!(
                    "stream {} appears twice in one batch",
                    f.stream
                )));
            }
            let x = match f.frame.dim() {
                3 => f.frame.unsqueeze(0),
                4 if f.frame.size()[0] == 1 => f.frame.shallow_clone(),
                _ => {
                    return Err(RouterError::Shape(format!(
                        "frame {:?}: expected [3, H, W] or [1, 3, H, W]",
                        f.frame.size()
                    )))
                }
            }
            // Moved once to where the router runs (a no-op when the frame is already there).
            .to_kind(Kind::Float)
            .to_device(home);
            if f.new_sequence {
                self.streams.remove(&f.stream);
            }
            let st = self.streams.entry(f.stream).or_default();
            if let Some(p) = st.past.front() {
                if p.size() != x.size() {
                    return Err(RouterError::Shape(format!(
                        "stream {}: frame {:?} after {:?} (start a new sequence to change size)",
                        f.stream,
                        x.size(),
                        p.size()
                    )));
                }
            }
            index.push(st.next);
            cur.push(x);
        }
        Ok((cur, index))
    }

    /// Step 1: the branch of every sample by the policy (router probabilities with the router).
    #[allow(clippy::type_complexity)]
    fn choose(
        &mut self,
        batch: &[FrameIn],
        cur: &[Tensor],
        index: &[u64],
    ) -> Result<(Vec<usize>, Vec<Option<Vec<f32>>>), RouterError> {
        let k = self.bank.k();
        let mut probs: Vec<Option<Vec<f32>>> = vec![None; batch.len()];
        let choice: Vec<usize> = match &mut self.policy {
            Policy::Fixed(i) => vec![*i; batch.len()],
            Policy::Random { seed } => batch
                .iter()
                .zip(index)
                .map(|(f, &fi)| random_branch(*seed, f.stream, fi as usize, k))
                .collect(),
            Policy::MeanDiff => batch
                .iter()
                .zip(cur)
                .map(|(f, x)| {
                    let prev = past_of(&self.streams[&f.stream], x, 0);
                    crate::rules::mean_diff_choice(x, &prev, self.smallest, self.largest)
                })
                .collect(),
            Policy::Oracle(f) => {
                let mut out = Vec::with_capacity(batch.len());
                for ((b, x), &fi) in batch.iter().zip(cur).zip(index) {
                    let c = f(&OracleQuery {
                        stream: b.stream,
                        frame_index: fi,
                        frame: x,
                    });
                    if c >= k {
                        return Err(RouterError::Config(format!(
                            "oracle chose branch {c} of {k}"
                        )));
                    }
                    out.push(c);
                }
                out
            }
            Policy::Router => {
                let r = self.bank.router.as_ref().ok_or_else(|| {
                    RouterError::Config("policy router: the bank has no router".into())
                })?;
                let out = match self.bank.feed {
                    FrameFeed::Paper => {
                        // Resize each frame once (kept for the next frames) and build the router
                        // input at 100×100: no full-size difference image.
                        let n = r.net.config.input.history();
                        let mut rc = Vec::with_capacity(batch.len());
                        let mut slots: Vec<Vec<Tensor>> =
                            (0..n).map(|_| Vec::with_capacity(batch.len())).collect();
                        for (f, x) in batch.iter().zip(cur) {
                            let st = self.streams.get_mut(&f.stream).ok_or_else(|| {
                                RouterError::Config("internal: stream state missing".into())
                            })?;
                            let now = tch::no_grad(|| r.net.resize(x));
                            let mut refs: Vec<Tensor> =
                                st.resized.iter().map(Tensor::shallow_clone).collect();
                            if refs.is_empty() {
                                // Frames held without a kept resize (the policy changed to the
                                // router mid-stream): resize the ones the input needs.
                                refs = st
                                    .past
                                    .iter()
                                    .take(n)
                                    .map(|p| tch::no_grad(|| r.net.resize(p)))
                                    .collect();
                            }
                            // Frame t−1−j, the oldest kept one repeating (`now` with none).
                            for (j, slot) in slots.iter_mut().enumerate() {
                                let t = refs.get(j).or(refs.last()).unwrap_or(&now);
                                slot.push(t.shallow_clone());
                            }
                            st.resized.push_front(now.shallow_clone());
                            st.resized.truncate(n);
                            rc.push(now);
                        }
                        let refs: Vec<Tensor> = slots.iter().map(|s| Tensor::cat(s, 0)).collect();
                        tch::no_grad(|| r.net.forward_history(&Tensor::cat(&rc, 0), &refs))
                    }
                    FrameFeed::Upstream => {
                        let parts = batch
                            .iter()
                            .zip(cur)
                            .map(|(f, x)| {
                                let st = &self.streams[&f.stream];
                                let past: Vec<Tensor> = (0..3).map(|j| past_of(st, x, j)).collect();
                                self.bank.upstream_input(x, &past)
                            })
                            .collect::<Result<Vec<_>, _>>()?;
                        tch::no_grad(|| r.net.forward(&Tensor::cat(&parts, 0)))
                    }
                };
                let p: Vec<f32> = Vec::<f32>::try_from(out.probs.contiguous().view(-1))?;
                for (b, slot) in probs.iter_mut().enumerate() {
                    *slot = Some(p[b * k..(b + 1) * k].to_vec());
                }
                self.bank.batch_rule.apply(&out.argmax(), k, &mut self.rng)
            }
        };
        Ok((choice, probs))
    }

    /// Step 2: run each branch on its samples (StreamYOLO through its buffer in streaming mode).
    /// Returns each sample's decoded output and whether its support was recomputed.
    #[allow(clippy::type_complexity)]
    fn run_branches(
        &mut self,
        batch: &[FrameIn],
        cur: &[Tensor],
        index: &[u64],
        choice: &[usize],
    ) -> Result<(Vec<Option<Tensor>>, Vec<bool>), RouterError> {
        let k = self.bank.k();
        let mut decoded: Vec<Option<Tensor>> = (0..batch.len()).map(|_| None).collect();
        let mut recomputed = vec![false; batch.len()];
        for br in 0..k {
            let members: Vec<usize> = (0..batch.len()).filter(|&b| choice[b] == br).collect();
            if members.is_empty() {
                continue;
            }
            let det = &self.bank.branches[br].detector;
            // A branch on another device than the router gets its frames there (no-op otherwise).
            let dev = det.vs.device();
            let on = |t: &Tensor| t.to_device(dev);
            match (&det.model, self.mode) {
                (Model::StreamYolo(m), Mode::Streaming { stale }) => {
                    for &b in &members {
                        let st = self.streams.get_mut(&batch[b].stream).ok_or_else(|| {
                            RouterError::Config("internal: stream state missing".into())
                        })?;
                        st.buffers.resize_with(k, || None);
                        let fi = index[b];
                        let fresh = match &st.buffers[br] {
                            Some((held, f)) if fi > 0 && *held + 1 == fi => {
                                Some(std::array::from_fn(|l| f[l].shallow_clone()))
                            }
                            _ => None,
                        };
                        let support: Option<[Tensor; 3]> = match (fresh, st.past.front()) {
                            (Some(f), _) => Some(f),
                            (None, Some(prev)) if stale == StaleBuffer::Recompute => {
                                recomputed[b] = true;
                                Some(tch::no_grad(|| m.features(&on(prev), false).1))
                            }
                            _ => None,
                        };
                        let o = tch::no_grad(|| {
                            m.forward_streaming(&on(&cur[b]), support.as_ref(), false)
                        });
                        st.buffers[br] = Some((fi, o.pan_t));
                        decoded[b] = Some(o.decoded.squeeze_dim(0));
                    }
                }
                _ => {
                    let frames: Vec<Tensor> = members.iter().map(|&b| on(&cur[b])).collect();
                    let past: Vec<Tensor> = (0..det.history())
                        .map(|j| {
                            let col: Vec<Tensor> = members
                                .iter()
                                .map(|&b| on(&past_of(&self.streams[&batch[b].stream], &cur[b], j)))
                                .collect();
                            Tensor::cat(&col, 0)
                        })
                        .collect();
                    let out = det.detect(&Tensor::cat(&frames, 0), &past);
                    for (g, &b) in members.iter().enumerate() {
                        decoded[b] = Some(out.get(g as i64));
                    }
                }
            }
        }
        Ok((decoded, recomputed))
    }

    pub fn step(&mut self, batch: Vec<FrameIn>) -> Result<Vec<Routed>, RouterError> {
        let keep = self.bank.max_history().max(1);
        let (cur, index) = self.admit(&batch)?;
        let t0 = Instant::now();
        let (choice, mut probs) = self.choose(&batch, &cur, &index)?;
        self.stats.router_s += t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let (mut decoded, recomputed) = self.run_branches(&batch, &cur, &index, &choice)?;
        self.stats.branch_s += t1.elapsed().as_secs_f64();

        // 3. Keep the raw frames as history and advance.
        let mut out = Vec::with_capacity(batch.len());
        for (b, f) in batch.iter().enumerate() {
            let st = self.streams.entry(f.stream).or_default();
            st.past.push_front(cur[b].shallow_clone());
            st.past.truncate(keep);
            st.next += 1;
            self.stats.frames += 1;
            self.stats.per_branch[choice[b]] += 1;
            self.stats.recomputed += usize::from(recomputed[b]);
            out.push(Routed {
                stream: f.stream,
                frame_index: index[b],
                branch: choice[b],
                probs: probs[b].take(),
                decoded: decoded[b]
                    .take()
                    .ok_or_else(|| RouterError::Config("internal: a sample was not run".into()))?,
                recomputed_support: recomputed[b],
            });
        }
        Ok(out)
    }
}
