//! The speed router: upstream DyRoNet `exps/model/speed_detector.py` `SpeedDetector` (and its
//! `V2` / `V3` input variants), SPEC §1.2, §2.1, §2.3.
//!
//! ```text
//! router input [B, C, H, W] ─ bilinear resize 100×100 (half-pixel, no antialias by default)
//!   ─ extractor.0 Conv2d(C→8, 3×3, no padding, bias)   [B, 8, 98, 98]   (no activation)
//!   ─ extractor.1 MaxPool2d(4) (floor: rows/cols 96, 97 dropped)   [B, 8, 24, 24]
//!   ─ extractor.2 Flatten (c, y, x)   [B, 4608]
//!   ─ head.0 Linear(4608→K)   logits [B, K]
//!   ─ head.1 Softmax   p [B, K];   σ_b = argmax_k p_{b,k} (ties: lowest index)
//! ```
//!
//! The router input is, by [`RouterInput`]: ΔI_t = I_t − I_{t−1} (the paper, default; C = 3),
//! I_t (`SpeedDetectorV2`, C = 3) or cat(I_t, I_{t−1}) (`SpeedDetectorV3`, C = 6). The frames are
//! the preprocessed detector inputs (BGR float32, 0..255), the difference is signed and unscaled.
//! All three variants have the same key names (`speed_detector.extractor.0.*`,
//! `speed_detector.head.0.*`); only the conv's input channels differ.

use dyronet_data::samples::SplitMix64;
use dyronet_nn::conv::{Conv2d, ConvSpec};
use tch::{nn, Kind, Tensor};

use crate::RouterError;

/// The side of the square the router resizes to. The Linear's 4608 inputs are hard-coded
/// upstream, so this is not a knob.
pub const ROUTER_SIZE: i64 = 100;
/// `8 · 24 · 24`: the Flatten output of a 100×100 input.
pub const ROUTER_FEATURES: i64 = 4608;

/// What the router looks at (SPEC §2.3 "Input modality variants"; `DiffStack` is this project's
/// extension).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(try_from = "String")]
pub enum RouterInput {
    /// ΔI_t = I_t − I_{t−1} (the paper; upstream `SpeedDetector`).
    #[default]
    Diff,
    /// I_t alone (upstream `SpeedDetectorV2`).
    Frame,
    /// cat(I_t, I_{t−1}), 6 channels (upstream `SpeedDetectorV3`).
    Concat,
    /// The last N frame differences of the camera stream, cat(ΔI_t, ΔI_{t−1}, …, ΔI_{t−N+1}),
    /// 3N channels (`diff-stack:N`, 2 ≤ N ≤ 8; this project's extension, not the paper's): a
    /// short motion history instead of one difference. The frames are the true previous camera
    /// frames I_{t−1} … I_{t−N} (a camera ring buffer holds them whichever frames the detector
    /// processed); before a sequence's first frame the first frame repeats (ΔI = 0).
    DiffStack(u8),
}

impl TryFrom<String> for RouterInput {
    type Error = RouterError;
    fn try_from(s: String) -> Result<Self, RouterError> {
        Self::parse(&s)
    }
}

impl std::fmt::Display for RouterInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Diff => f.write_str("diff"),
            Self::Frame => f.write_str("frame"),
            Self::Concat => f.write_str("concat"),
            Self::DiffStack(n) => write!(f, "diff-stack:{n}"),
        }
    }
}

impl RouterInput {
    pub fn name(self) -> String {
        self.to_string()
    }

    pub fn parse(s: &str) -> Result<Self, RouterError> {
        let bad = || {
            RouterError::Config(format!(
                "router input {s:?}: expected diff, frame, concat or diff-stack:N (N = 2..8 frame differences)"
            ))
        };
        match s {
            "diff" => Ok(Self::Diff),
            "frame" => Ok(Self::Frame),
            "concat" => Ok(Self::Concat),
            _ => {
                let n: u8 = s
                    .strip_prefix("diff-stack:")
                    .and_then(|n| n.parse().ok())
                    .ok_or_else(bad)?;
                if (2..=8).contains(&n) {
                    Ok(Self::DiffStack(n))
                } else {
                    Err(bad())
                }
            }
        }
    }

    /// Input channels of `extractor.0`.
    pub fn channels(self) -> i64 {
        match self {
            Self::Concat => 6,
            Self::Diff | Self::Frame => 3,
            Self::DiffStack(n) => 3 * i64::from(n),
        }
    }

    /// How many earlier frames the input is built from (1 for diff, frame and concat: frame
    /// ignores it; N for diff-stack:N).
    pub fn history(self) -> usize {
        match self {
            Self::DiffStack(n) => usize::from(n),
            _ => 1,
        }
    }

    /// Whether the earlier frames are the true previous camera frames I_{t−1} … I_{t−N}
    /// whatever the history rule of the caller (diff-stack), rather than the one reference
    /// frame the rule names (diff, concat).
    pub fn camera_history(self) -> bool {
        matches!(self, Self::DiffStack(_))
    }
}

/// Which frames the router is fed (SPEC §2.2 F1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FrameFeed {
    /// The true ΔI_t for every bank type (project decision; default).
    #[default]
    Paper,
    /// Upstream's input slicing ([`upstream_router_input`]): StreamYOLO banks get ΔI_t from the
    /// 6-channel input (zero for a 3-channel input), LongShortNet / DAMO / mixed banks get the
    /// raw frame I_{t−1} at evaluation (`tuple_eval`). For checkpoint-parity reproduction only.
    Upstream,
}

impl FrameFeed {
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Upstream => "upstream",
        }
    }
}

/// The router's hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RouterConfig {
    /// Number of branches K (≥ 2).
    pub k: i64,
    pub input: RouterInput,
    /// Antialiased bilinear resize (torchvision ≥ 0.17's default). Off by default: the pinned
    /// upstream environment (torchvision 0.8.2) resizes without antialiasing (SPEC F13).
    pub antialias: bool,
}

impl RouterConfig {
    pub fn new(k: i64) -> Self {
        Self {
            k,
            input: RouterInput::Diff,
            antialias: false,
        }
    }
}

/// Everything one router forward computes.
#[derive(Debug)]
pub struct RouterOutput {
    /// `[B, C, 100, 100]`
    pub resized: Tensor,
    /// `[B, 4608]`
    pub features: Tensor,
    /// `[B, K]`, the Linear output (the E² loss takes its log-softmax).
    pub logits: Tensor,
    /// `[B, K]`, softmax of the logits (what the upstream module returns).
    pub probs: Tensor,
}

impl RouterOutput {
    /// σ_b = argmax_k p_{b,k}, ties to the lowest index.
    pub fn argmax(&self) -> Vec<usize> {
        argmax_rows(&self.probs)
    }
}

/// The speed router with the upstream key names, created under `root / "speed_detector"`.
#[derive(Debug)]
pub struct SpeedRouter {
    conv: Conv2d,
    linear: nn::Linear,
    pub config: RouterConfig,
}

impl SpeedRouter {
    /// Create the variables `speed_detector.extractor.0.{weight,bias}` and
    /// `speed_detector.head.0.{weight,bias}` under `root` with PyTorch's default init
    /// (kaiming-uniform a = √5, biases U(±1/√fan_in)). Build it outside any LoRA scope: the
    /// router is never wrapped (upstream ignores `speed_detector` when converting to LoRA).
    pub fn new(root: &nn::Path, config: RouterConfig) -> Self {
        let p = root / "speed_detector";
        let conv = Conv2d::new(
            &(&p / "extractor" / "0"),
            ConvSpec {
                c_in: config.input.channels(),
                c_out: 8,
                k: 3,
                stride: 1,
                padding: 0,
                dilation: 1,
                groups: 1,
                bias: true,
            },
        );
        let linear = nn::linear(
            &p / "head" / "0",
            ROUTER_FEATURES,
            config.k,
            Default::default(),
        );
        Self {
            conv,
            linear,
            config,
        }
    }

    /// Parameters: `8·C·9 + 8` (conv) + `K·4608 + K` (linear).
    pub fn num_params(&self) -> i64 {
        let mut n = self.conv.ws.numel() + self.linear.ws.numel();
        n += self.conv.bs.as_ref().map_or(0, Tensor::numel);
        n += self.linear.bs.as_ref().map_or(0, Tensor::numel);
        n as i64
    }

    /// Bilinear resize to 100×100 (align_corners = false), antialiased or not per the config.
    pub fn resize(&self, x: &Tensor) -> Tensor {
        let size = [ROUTER_SIZE, ROUTER_SIZE];
        // The resize (and so ΔI) runs where the router's weights are; a no-op move when the
        // frame is already there.
        let x = &x.to_device(self.device());
        if self.config.antialias {
            x.internal_upsample_bilinear2d_aa(size, false, None, None)
        } else {
            x.upsample_bilinear2d(size, false, None, None)
        }
    }

    /// The router input from frames t and t−1 (each `[B, 3, H, W]`, preprocessed BGR 0..255).
    /// At a sequence start pass `prev = cur` (ΔI = 0, SPEC §2.3).
    pub fn input(&self, cur: &Tensor, prev: &Tensor) -> Tensor {
        self.input_history(cur, std::slice::from_ref(prev))
    }

    /// The router input from frame t (`cur`) and the earlier frames `refs`, most recent first
    /// (I_{t−1}, I_{t−2}, …; each `[B, 3, H, W]`). The input uses the first
    /// [`RouterInput::history`] of them; when fewer are given the oldest one given repeats (the
    /// first frame of a sequence: none given, `cur` itself, ΔI = 0).
    pub fn input_history(&self, cur: &Tensor, refs: &[Tensor]) -> Tensor {
        let n = self.config.input.history();
        let at = |j: usize| -> &Tensor {
            // Frame t−j for j ≥ 1.
            refs.get(j - 1).or(refs.last()).unwrap_or(cur)
        };
        match self.config.input {
            RouterInput::Diff => cur - at(1),
            RouterInput::Frame => cur.shallow_clone(),
            RouterInput::Concat => Tensor::cat(&[cur.shallow_clone(), at(1).shallow_clone()], 1),
            RouterInput::DiffStack(_) => {
                let d: Vec<Tensor> = (0..n)
                    .map(|j| {
                        if j == 0 {
                            cur - at(1)
                        } else {
                            at(j) - at(j + 1)
                        }
                    })
                    .collect();
                Tensor::cat(&d, 1)
            }
        }
    }

    /// # Shapes
    /// router input `[B, C, H, W]` (any H, W; C = [`RouterInput::channels`]) → [`RouterOutput`].
    /// This is upstream's order of operations (difference at full size, then resize).
    /// The device of the router's weights.
    pub fn device(&self) -> tch::Device {
        self.linear.ws.device()
    }

    pub fn forward(&self, input: &Tensor) -> RouterOutput {
        self.forward_resized(self.resize(&input.to_kind(Kind::Float)))
    }

    /// The router from frames already resized to 100×100 ([`Self::resize`] of I_t and I_{t−1},
    /// each `[B, 3, 100, 100]`): the input is built at 100×100 (ΔI = R(I_t) − R(I_{t−1})).
    ///
    /// The resize is linear, so this equals [`Self::forward`] on the full-size input up to float
    /// rounding (≈1e-5 relative), and per frame only I_t needs resizing (R(I_{t−1}) is the
    /// previous frame's): the router never touches a full-size difference image. The dispatcher
    /// routes this way.
    pub fn forward_frames(&self, cur_resized: &Tensor, prev_resized: &Tensor) -> RouterOutput {
        self.forward_resized(self.input(cur_resized, prev_resized))
    }

    /// [`Self::forward_frames`] with the earlier frames' resizes `refs_resized`, most recent
    /// first (see [`Self::input_history`]).
    pub fn forward_history(&self, cur_resized: &Tensor, refs_resized: &[Tensor]) -> RouterOutput {
        self.forward_resized(self.input_history(cur_resized, refs_resized))
    }

    /// Conv, pool, flatten, linear and softmax on a resized router input `[B, C, 100, 100]`.
    pub fn forward_resized(&self, resized: Tensor) -> RouterOutput {
        let features = self
            .conv
            .forward(&resized)
            .max_pool2d([4, 4], [4, 4], [0, 0], [1, 1], false)
            .flatten(1, -1);
        let logits = features.apply(&self.linear);
        let probs = logits.softmax(1, Kind::Float);
        RouterOutput {
            resized,
            features,
            logits,
            probs,
        }
    }

    /// Route full-size frames t (`cur`) against t−1 (`prev`), each `[B, 3, H, W]`: the
    /// per-sample argmax and the probabilities (through [`Self::forward_frames`]).
    pub fn route(&self, cur: &Tensor, prev: &Tensor) -> (Vec<usize>, Tensor) {
        self.route_history(cur, std::slice::from_ref(prev))
    }

    /// [`Self::route`] with the earlier full-size frames `refs`, most recent first (see
    /// [`Self::input_history`]).
    pub fn route_history(&self, cur: &Tensor, refs: &[Tensor]) -> (Vec<usize>, Tensor) {
        let out = tch::no_grad(|| {
            let refs: Vec<Tensor> = refs.iter().map(|x| self.resize(x)).collect();
            self.forward_history(&self.resize(cur), &refs)
        });
        (out.argmax(), out.probs)
    }
}

/// What upstream `SpeedDetector.forward` receives: a tensor (StreamYOLO banks) or a tuple
/// `(x0, x1)` (LongShortNet / DAMO banks).
#[derive(Debug, Clone, Copy)]
pub enum UpstreamInput<'a> {
    /// `[B, 3 or 6, H, W]`; 6 channels = cat(I_t, I_{t−1}).
    Tensor(&'a Tensor),
    /// `x0 [B, 3·n0, H, W]` (I_t, plus I_{t+1} in training), `x1 [B, 3·n1, H, W]` (I_{t−1}, …).
    Tuple(&'a Tensor, &'a Tensor),
}

/// Upstream's input slicing (the `router_input = upstream` compatibility switch, SPEC F1): the
/// tensor its resize sees.
/// * 6-channel tensor: `x[:, :3] − x[:, -3:]` (a real ΔI_t);
/// * 3-channel tensor: `x − x.clone()` = 0 everywhere;
/// * tuple: current = `x0[:, :-3]`, history = `x1[:, :3]`; equal shapes → current − history,
///   otherwise (evaluation: `x0` has 3 channels, so current is empty) → history = I_{t−1} itself.
pub fn upstream_router_input(x: UpstreamInput<'_>) -> Result<Tensor, RouterError> {
    match x {
        UpstreamInput::Tensor(t) => match t.size().get(1) {
            Some(3) => Ok(t - t.copy()),
            Some(6) => Ok(t.narrow(1, 0, 3) - t.narrow(1, 3, 3)),
            _ => Err(RouterError::Shape(format!(
                "upstream router input {:?}: expected [B, 3 or 6, H, W]",
                t.size()
            ))),
        },
        UpstreamInput::Tuple(x0, x1) => {
            let (c0, c1) = (x0.size()[1], x1.size()[1]);
            if c0 < 3 || c1 < 3 {
                return Err(RouterError::Shape(format!(
                    "upstream router tuple input: x0 {:?}, x1 {:?} need ≥ 3 channels each",
                    x0.size(),
                    x1.size()
                )));
            }
            let cur = x0.narrow(1, 0, c0 - 3);
            let hist = x1.narrow(1, 0, 3);
            Ok(if cur.size() == hist.size() {
                cur - hist
            } else {
                hist
            })
        }
    }
}

/// Per row of `[B, K]`, the index of the largest value (ties: the lowest index).
pub fn argmax_rows(t: &Tensor) -> Vec<usize> {
    let size = t.size();
    let (b, k) = (size[0] as usize, size[1] as usize);
    let v: Vec<f32> = Vec::<f32>::try_from(t.to_kind(Kind::Float).contiguous().view(-1))
        .unwrap_or_else(|_| vec![0.0; b * k]);
    (0..b)
        .map(|i| {
            let row = &v[i * k..(i + 1) * k];
            let mut best = 0;
            for (j, &x) in row.iter().enumerate() {
                if x > row[best] {
                    best = j;
                }
            }
            best
        })
        .collect()
}

/// Batch-level routing: upstream evaluation runs ONE branch per batch, reduced from the
/// per-sample argmaxes (`--router-mode`, SPEC §2.1); the project routes per sample (F9).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BatchRule {
    /// Every sample keeps its own branch (project default).
    #[default]
    PerSample,
    /// The largest index (upstream's default, used by every upstream script).
    Max,
    /// The smallest index.
    Min,
    /// The most frequent index; ties to the smallest (`torch.unique` sorts).
    Most,
    /// One branch drawn uniformly per batch (upstream `np.random.randint(K)`; here the seeded
    /// project PRNG).
    Random,
}

impl BatchRule {
    pub fn parse(s: &str) -> Result<Self, RouterError> {
        Ok(match s {
            "per-sample" => Self::PerSample,
            "max" => Self::Max,
            "min" => Self::Min,
            "most" => Self::Most,
            "random" => Self::Random,
            _ => {
                return Err(RouterError::Config(format!(
                    "batch rule {s:?}: expected per-sample, max, min, most or random"
                )))
            }
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::PerSample => "per-sample",
            Self::Max => "max",
            Self::Min => "min",
            Self::Most => "most",
            Self::Random => "random",
        }
    }

    /// The branch of every sample after the reduction. `k` is the number of branches (for
    /// `Random`); an empty batch stays empty.
    pub fn apply(self, choices: &[usize], k: usize, rng: &mut SplitMix64) -> Vec<usize> {
        let one = match self {
            Self::PerSample => return choices.to_vec(),
            _ if choices.is_empty() => return Vec::new(),
            Self::Max => choices.iter().copied().max().unwrap_or(0),
            Self::Min => choices.iter().copied().min().unwrap_or(0),
            Self::Most => {
                let mut counts = vec![0usize; choices.iter().copied().max().unwrap_or(0) + 1];
                for &c in choices {
                    counts[c] += 1;
                }
                // First maximum of the counts = the smallest of the most frequent values.
                let mut best = 0;
                for (v, &n) in counts.iter().enumerate() {
                    if n > counts[best] {
                        best = v;
                    }
                }
                best
            }
            Self::Random => rng.below(k.max(1) as u64) as usize,
        };
        vec![one; choices.len()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batch_rules() {
        let mut rng = SplitMix64::new(1);
        let c = [2, 0, 0, 1, 2];
        assert_eq!(BatchRule::PerSample.apply(&c, 3, &mut rng), c.to_vec());
        assert_eq!(BatchRule::Max.apply(&c, 3, &mut rng), vec![2; 5]);
        assert_eq!(BatchRule::Min.apply(&c, 3, &mut rng), vec![0; 5]);
        // 0 and 2 both twice: the smaller wins.
        assert_eq!(BatchRule::Most.apply(&c, 3, &mut rng), vec![0; 5]);
        assert_eq!(BatchRule::Most.apply(&[1, 2, 2], 3, &mut rng), vec![2; 3]);
        let r = BatchRule::Random.apply(&c, 3, &mut rng);
        assert!(r.iter().all(|&x| x == r[0] && x < 3));
        assert!(BatchRule::Max.apply(&[], 3, &mut rng).is_empty());
    }

    #[test]
    fn argmax_ties_go_to_the_lowest_index() {
        let t = Tensor::from_slice(&[0.5f32, 0.5, 0.2, 0.1, 0.7, 0.7]).view([2, 3]);
        assert_eq!(argmax_rows(&t), vec![0, 1]);
    }

    #[test]
    fn shapes_and_key_names() {
        for input in [
            RouterInput::Diff,
            RouterInput::Frame,
            RouterInput::Concat,
            RouterInput::DiffStack(4),
        ] {
            let vs = nn::VarStore::new(tch::Device::Cpu);
            let r = SpeedRouter::new(
                &vs.root(),
                RouterConfig {
                    k: 3,
                    input,
                    antialias: false,
                },
            );
            let x = Tensor::rand([2, 3, 60, 96], (Kind::Float, tch::Device::Cpu)) * 255.0;
            let o = r.forward(&r.input(&x, &x.flip([3])));
            assert_eq!(o.features.size(), vec![2, ROUTER_FEATURES]);
            assert_eq!(o.logits.size(), vec![2, 3]);
            let mut names: Vec<(String, Vec<i64>)> = vs
                .variables()
                .into_iter()
                .map(|(k, v)| (k, v.size()))
                .collect();
            names.sort();
            assert_eq!(
                names,
                vec![
                    ("speed_detector.extractor.0.bias".to_string(), vec![8]),
                    (
                        "speed_detector.extractor.0.weight".to_string(),
                        vec![8, input.channels(), 3, 3]
                    ),
                    ("speed_detector.head.0.bias".to_string(), vec![3]),
                    ("speed_detector.head.0.weight".to_string(), vec![3, 4608]),
                ]
            );
        }
    }

    #[test]
    fn input_names_parse_and_print() {
        for (text, want, ch, hist) in [
            ("diff", RouterInput::Diff, 3, 1),
            ("frame", RouterInput::Frame, 3, 1),
            ("concat", RouterInput::Concat, 6, 1),
            ("diff-stack:2", RouterInput::DiffStack(2), 6, 2),
            ("diff-stack:8", RouterInput::DiffStack(8), 24, 8),
        ] {
            let got = RouterInput::parse(text).expect(text);
            assert_eq!(got, want);
            assert_eq!(got.to_string(), text);
            assert_eq!((got.channels(), got.history()), (ch, hist), "{text}");
            assert_eq!(got.camera_history(), text.starts_with("diff-stack"));
        }
        for bad in [
            "diff-stack:1",
            "diff-stack:9",
            "diff-stack:",
            "diff-stack:x",
            "flow",
        ] {
            let e = RouterInput::parse(bad).expect_err(bad).to_string();
            assert!(e.contains("diff-stack:N"), "{bad}: {e}");
        }
        // Through serde, as a bank file names it.
        #[derive(serde::Deserialize)]
        struct T {
            input: RouterInput,
        }
        let t: T = toml::from_str("input = \"diff-stack:3\"").expect("toml");
        assert_eq!(t.input, RouterInput::DiffStack(3));
        assert!(toml::from_str::<T>("input = \"diff-stack:0\"").is_err());
    }

    /// A constant `[1, 3, 2, 2]` frame of value `v`.
    fn flat(v: f32) -> Tensor {
        Tensor::full([1, 3, 2, 2], f64::from(v), (Kind::Float, tch::Device::Cpu))
    }

    /// The per-channel-group values of a diff-stack input (each group of 3 channels constant).
    fn groups(x: &Tensor) -> Vec<f32> {
        let n = x.size()[1] / 3;
        (0..n)
            .map(|g| x.get(0).get(3 * g).get(0).get(0).double_value(&[]) as f32)
            .collect()
    }

    #[test]
    fn a_diff_stack_is_the_last_frame_differences_with_the_oldest_frame_repeating() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let r = SpeedRouter::new(
            &vs.root(),
            RouterConfig {
                k: 2,
                input: RouterInput::DiffStack(3),
                antialias: false,
            },
        );
        // I_t = 9, I_{t-1} = 5, I_{t-2} = 4, I_{t-3} = 1: ΔI_t = 4, ΔI_{t-1} = 1, ΔI_{t-2} = 3.
        let x = r.input_history(&flat(9.0), &[flat(5.0), flat(4.0), flat(1.0)]);
        assert_eq!(x.size(), vec![1, 9, 2, 2]);
        assert_eq!(groups(&x), vec![4.0, 1.0, 3.0]);
        // More frames than needed: the extra ones are not read.
        let x = r.input_history(&flat(9.0), &[flat(5.0), flat(4.0), flat(1.0), flat(-50.0)]);
        assert_eq!(groups(&x), vec![4.0, 1.0, 3.0]);
        // Early in a sequence the oldest frame given repeats: I_{t-2} = I_{t-3} = 5.
        let x = r.input_history(&flat(9.0), &[flat(5.0)]);
        assert_eq!(groups(&x), vec![4.0, 0.0, 0.0]);
        // The first frame: nothing before it, every difference 0.
        let x = r.input_history(&flat(9.0), &[]);
        assert_eq!(groups(&x), vec![0.0, 0.0, 0.0]);
        // diff reads only the first earlier frame, whatever else is given.
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let d = SpeedRouter::new(&vs.root(), RouterConfig::new(2));
        let x = d.input_history(&flat(9.0), &[flat(5.0), flat(4.0)]);
        assert_eq!(groups(&x), vec![4.0]);
    }
}
