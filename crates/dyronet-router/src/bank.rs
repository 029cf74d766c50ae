//! The model bank: K ≥ 2 branches of any family and scale plus the router, described by a TOML
//! file (SPEC §1.3, §3.9, §3.10).
//!
//! ```toml
//! # Paths are relative to this file.
//! # checkpoint = "dyronet.pth"        # optional: an upstream DyRoNet checkpoint (branch-indexed keys)
//! # lora_checkpoint = "lora.pth"      # optional: an upstream DyRoNet LoRA checkpoint
//! # strict = true                     # false = upstream's strict=False (skipped keys are reported)
//! # stale_buffer = "recompute"        # streaming: recompute | current-frame (stale StreamYOLO buffer)
//!
//! [router]
//! weights = "router.safetensors"      # keys speed_detector.*; optional (see below)
//! input = "diff"                      # diff | frame | concat | diff-stack:N (N = 2..8)
//! antialias = false                   # resize with antialiasing (torchvision >= 0.17)
//! feed = "paper"                      # paper | upstream (upstream's input slicing, F1)
//! batch_rule = "per-sample"           # per-sample | max | min | most | random
//!
//! [[branch]]
//! family = "streamyolo"               # streamyolo | longshortnet | damo_streamnet | yolox
//! scale = "s"                         # nano | tiny | s | m | l, or <depth>x<width>[-dw]
//! weights = "streamyolo_s.pth"
//! lora = { rank = 32, alpha = 2 }     # optional; `weights = "..."` inside for the adapters
//! # device = "cuda:1"                 # optional: auto | cpu | cuda | cuda:N, used under
//! #                                   # `--device auto`; an explicit --device overrides it
//!
//! [[branch]]
//! family = "longshortnet"
//! scale = "m"
//! weights = "longshortnet_m.pth"
//! ```
//!
//! Every branch is built by the zoo from what its checkpoint contains (family, scale, classes,
//! branch layout) and cross-checked with the declared family and scale. Branch weights come from
//! `weights`, or from part i of `checkpoint`; LoRA adapters from the branch checkpoint itself (if
//! saved wrapped), part i of `lora_checkpoint`, then `lora.weights` (later sources override
//! earlier ones, as upstream loads the LoRA checkpoint after the branches). With LoRA the branch is
//! built wrapped (`build_with_lora`), loaded, then merged for inference. The router weights come
//! from `[router] weights`, else `lora_checkpoint`, else `checkpoint`; without any the bank has no
//! router (the fixed, random, mean-diff and oracle policies still work).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use dyronet_ckpt::{Checkpoint, Format, RawTensor};
use dyronet_detectors::zoo::{Detector, Family, ModelSpec};
use dyronet_detectors::Scale;
use dyronet_device::DeviceSpec;
use dyronet_nn::lora::{build_with_lora, LoraSet, LoraSpec};
use dyronet_nn::LoadReport;
use serde::Deserialize;
use tch::{nn, Device};

use crate::router::{BatchRule, FrameFeed, RouterConfig, RouterInput, SpeedRouter};
use crate::stale::StaleBuffer;
use crate::RouterError;

/// The bank file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BankFile {
    /// An upstream DyRoNet checkpoint holding every branch (`backbone.<i>.…`, `head.<i>.…`, …)
    /// and `speed_detector.*`.
    pub checkpoint: Option<PathBuf>,
    /// An upstream DyRoNet LoRA checkpoint (`lora_*`, biases, BN statistics, `speed_detector.*`,
    /// branch-indexed).
    pub lora_checkpoint: Option<PathBuf>,
    /// Strict loading (default): every variable must be found with the right shape.
    #[serde(default = "yes")]
    pub strict: bool,
    /// Streaming mode: what a StreamYOLO branch with a stale feature buffer does
    /// (`recompute` from the stored raw frame, default, or `current-frame`).
    #[serde(default)]
    pub stale_buffer: StaleBuffer,
    #[serde(default)]
    pub router: RouterSection,
    #[serde(default)]
    pub branch: Vec<BranchSection>,
}

fn yes() -> bool {
    true
}

/// `[router]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RouterSection {
    pub weights: Option<PathBuf>,
    #[serde(default)]
    pub input: RouterInput,
    #[serde(default)]
    pub antialias: bool,
    #[serde(default)]
    pub feed: FrameFeed,
    #[serde(default)]
    pub batch_rule: BatchRule,
    /// The latency table the router was trained with (E²'s softmax(latency)), by name: a
    /// profile preset (`measured`, `paper-gpu`, `edge`) or `custom`. A router is only meaningful
    /// for that table; reports name a run under another profile a cross-profile evaluation.
    pub latency_profile: Option<String>,
}

/// One `[[branch]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BranchSection {
    /// A label for logs (default `<family>-<scale>`).
    pub name: Option<String>,
    pub family: String,
    pub scale: String,
    pub weights: Option<PathBuf>,
    pub lora: Option<LoraSection>,
    /// Where this branch runs (`auto | cpu | cuda | cuda:N`) when the command's device is auto.
    /// Checked by [`BankFile::parse`]; read it with [`BranchSection::device_spec`].
    pub device: Option<String>,
}

impl BranchSection {
    /// The branch's own device, when it names one (valid after [`BankFile::parse`]).
    pub fn device_spec(&self) -> Option<DeviceSpec> {
        self.device.as_deref().and_then(|d| d.parse().ok())
    }
}

/// Where a bank's networks live: the router (and the frames it routes, so ΔI and its resize run
/// there) and each branch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Placement {
    pub router: Device,
    pub branches: Vec<Device>,
}

impl Placement {
    /// Everything on one device.
    pub fn uniform(device: Device, k: usize) -> Self {
        Self {
            router: device,
            branches: vec![device; k],
        }
    }
}

/// `lora = { rank = 32, alpha = 2, weights = "..." }`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraSection {
    #[serde(default = "default_rank")]
    pub rank: i64,
    #[serde(default = "default_alpha")]
    pub alpha: f64,
    /// Adapter tensors of this branch (keys without a branch index).
    pub weights: Option<PathBuf>,
}

fn default_rank() -> i64 {
    32
}

fn default_alpha() -> f64 {
    2.0
}

impl BankFile {
    /// Parse a bank file (errors name the file, line and field).
    pub fn read(path: &Path) -> Result<Self, RouterError> {
        let text = std::fs::read_to_string(path).map_err(|e| RouterError::Bank {
            path: path.display().to_string(),
            message: format!("cannot read: {e}"),
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    pub fn parse(text: &str, origin: &str) -> Result<Self, RouterError> {
        let f: Self = toml::from_str(text).map_err(|e| RouterError::Bank {
            path: origin.to_string(),
            message: e.to_string(),
        })?;
        if f.branch.len() < 2 {
            return Err(RouterError::Bank {
                path: origin.to_string(),
                message: format!(
                    "a bank needs at least 2 [[branch]] tables, found {}",
                    f.branch.len()
                ),
            });
        }
        for (i, b) in f.branch.iter().enumerate() {
            parse_family(&b.family).map_err(|m| RouterError::Bank {
                path: origin.to_string(),
                message: format!("branch {i}: {m}"),
            })?;
            if let Some(d) = &b.device {
                d.parse::<DeviceSpec>().map_err(|e| RouterError::Bank {
                    path: origin.to_string(),
                    message: format!("branch {i}: field `device`: {}", e.reason),
                })?;
            }
            if let Some(l) = &b.lora {
                if l.rank <= 0 || l.alpha.is_nan() || l.alpha <= 0.0 {
                    return Err(RouterError::Bank {
                        path: origin.to_string(),
                        message: format!(
                            "branch {i}: lora rank {} / alpha {} must be positive",
                            l.rank, l.alpha
                        ),
                    });
                }
            }
        }
        Ok(f)
    }
}

/// A family name as written in bank files (`-` and `_` are equivalent; `damo` = DAMO-StreamNet).
pub fn parse_family(s: &str) -> Result<Family, String> {
    let n = s.to_ascii_lowercase().replace('-', "_");
    [
        Family::Yolox,
        Family::StreamYolo,
        Family::LongShortNet,
        Family::DamoStreamNet,
    ]
    .into_iter()
    .find(|f| f.name() == n || (*f == Family::DamoStreamNet && n == "damo"))
    .ok_or_else(|| {
        format!("family {s:?}: expected streamyolo, longshortnet, damo_streamnet or yolox")
    })
}

/// How a scale is written in bank files: a preset name (`nano`, `tiny`, `s`, `m`, `l`) or, for
/// other multipliers, `<depth>x<width>` with `-dw` for depthwise-separable convs (the fixtures'
/// plain-conv nano is `0.33x0.25`).
pub fn scale_label(s: Scale) -> String {
    match s.name() {
        Some(n) => n.to_string(),
        None => format!(
            "{}x{}{}",
            s.depth,
            s.width,
            if s.depthwise { "-dw" } else { "" }
        ),
    }
}

/// Whether the declared scale names `s` (see [`scale_label`]; case-insensitive).
pub fn scale_matches(declared: &str, s: Scale) -> bool {
    let d = declared.trim().to_ascii_lowercase();
    if let Some(p) = Scale::preset(&d) {
        return p == s;
    }
    let (body, dw) = match d.strip_suffix("-dw") {
        Some(b) => (b, true),
        None => (d.as_str(), false),
    };
    let Some((depth, width)) = body.split_once('x') else {
        return false;
    };
    match (depth.parse::<f64>(), width.parse::<f64>()) {
        (Ok(dp), Ok(w)) => {
            (dp - s.depth).abs() < 1e-9 && (w - s.width).abs() < 1e-9 && dw == s.depthwise
        }
        _ => false,
    }
}

/// One loaded branch.
#[derive(Debug)]
pub struct Branch {
    pub name: String,
    pub detector: Detector,
    /// The adapters (merged into the weights for inference) when the branch is LoRA-adapted.
    pub lora: Option<LoraSet>,
    /// What loading did (non-empty lists only with `strict = false`, or fresh adapters).
    pub report: LoadReport,
    /// Checkpoint keys set aside: a DAMO-StreamNet distillation teacher (`backbone_t.*`,
    /// `head_t.*`) is not part of the inference model.
    pub ignored: Vec<String>,
    /// Where the weights came from.
    pub source: String,
}

impl Branch {
    /// Parameters of the detector (BatchNorm running statistics excluded; LoRA adapters
    /// included when present).
    pub fn num_params(&self) -> i64 {
        self.detector
            .vs
            .variables()
            .iter()
            .filter(|(k, _)| !k.ends_with("running_mean") && !k.ends_with("running_var"))
            .map(|(_, t)| t.numel() as i64)
            .sum()
    }

    /// LoRA adapter parameters (0 without LoRA).
    pub fn lora_params(&self) -> i64 {
        self.lora.as_ref().map_or(0, LoraSet::num_params)
    }

    /// Past frames the branch needs.
    pub fn history(&self) -> usize {
        self.detector.history()
    }
}

/// The router with its weights.
#[derive(Debug)]
pub struct LoadedRouter {
    pub net: SpeedRouter,
    pub vs: nn::VarStore,
    pub source: String,
}

/// A loaded bank.
#[derive(Debug)]
pub struct Bank {
    pub branches: Vec<Branch>,
    pub router: Option<LoadedRouter>,
    pub router_config: RouterConfig,
    pub feed: FrameFeed,
    pub batch_rule: BatchRule,
    pub stale_buffer: StaleBuffer,
    /// `[router] latency_profile`: the latency table the router was trained for.
    pub router_profile: Option<String>,
}

impl Bank {
    /// Load the bank file at `path` (relative paths resolve against its directory).
    /// Everything (router and branches) on `device`, whatever the branches' `device` fields say.
    pub fn load(path: &Path, device: Device) -> Result<Self, RouterError> {
        Self::load_with(path, |f| Ok(Placement::uniform(device, f.branch.len())))
    }

    /// Load with a placement chosen from the parsed file (e.g. from its branches' `device`
    /// fields); an error of `place` is reported against the file.
    pub fn load_with(
        path: &Path,
        place: impl FnOnce(&BankFile) -> Result<Placement, String>,
    ) -> Result<Self, RouterError> {
        let cfg = BankFile::read(path)?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let placement = place(&cfg).map_err(|message| RouterError::Bank {
            path: path.display().to_string(),
            message,
        })?;
        Self::from_config_placed(&cfg, dir, &placement).map_err(|e| match e {
            RouterError::Bank { .. } => e,
            other => RouterError::Bank {
                path: path.display().to_string(),
                message: other.to_string(),
            },
        })
    }

    /// Load from a parsed bank file; `dir` is what relative paths resolve against.
    pub fn from_config(cfg: &BankFile, dir: &Path, device: Device) -> Result<Self, RouterError> {
        Self::from_config_placed(cfg, dir, &Placement::uniform(device, cfg.branch.len()))
    }

    /// [`Bank::from_config`] with each network on its own device.
    pub fn from_config_placed(
        cfg: &BankFile,
        dir: &Path,
        placement: &Placement,
    ) -> Result<Self, RouterError> {
        let resolve = |p: &Path| {
            if p.is_absolute() {
                p.to_path_buf()
            } else {
                dir.join(p)
            }
        };
        let read =
            |p: &Path| -> Result<Checkpoint, RouterError> { Ok(dyronet_ckpt::read(&resolve(p))?) };
        let k = cfg.branch.len();
        if placement.branches.len() != k {
            return Err(RouterError::Config(format!(
                "placement names {} branch devices, the bank has {k} branches",
                placement.branches.len()
            )));
        }
        let split_of =
            |p: &Option<PathBuf>, what: &str| -> Result<Option<UpstreamSplit>, RouterError> {
                let Some(p) = p else { return Ok(None) };
                let s = split_upstream(&read(p)?).map_err(|m| {
                    RouterError::Config(format!("{what} {}: {m}", resolve(p).display()))
                })?;
                if s.branches.len() > k {
                    return Err(RouterError::Config(format!(
                        "{what} {} holds {} branches, the bank declares {k}",
                        resolve(p).display(),
                        s.branches.len()
                    )));
                }
                Ok(Some(s))
            };
        let full = split_of(&cfg.checkpoint, "checkpoint")?;
        let lora_full = split_of(&cfg.lora_checkpoint, "lora_checkpoint")?;
        if let Some(s) = &full {
            let other: Vec<&String> = s
                .shared
                .tensors
                .iter()
                .map(|(k, _)| k)
                .filter(|k| !is_teacher_key(k))
                .collect();
            if !other.is_empty() && cfg.strict {
                return Err(RouterError::Config(format!(
                    "checkpoint: {} key(s) belong to no branch and are not a teacher (e.g. {:?})",
                    other.len(),
                    other.iter().take(3).collect::<Vec<_>>()
                )));
            }
        }

        let mut branches = Vec::with_capacity(k);
        for (i, b) in cfg.branch.iter().enumerate() {
            let ctx = |m: String| RouterError::Config(format!("branch {i} ({}): {m}", b.family));
            let (base, source) = match (&b.weights, &full) {
                (Some(p), _) => (read(p)?, resolve(p).display().to_string()),
                (None, Some(s)) => (
                    s.branches.get(i).cloned().ok_or_else(|| {
                        ctx("the bank checkpoint has no keys for this branch".into())
                    })?,
                    format!("checkpoint part {i}"),
                ),
                (None, None) => {
                    return Err(ctx(
                        "no weights: give `weights = \"...\"` or a bank-level `checkpoint`".into(),
                    ))
                }
            };
            let mut adapters: Vec<Checkpoint> = Vec::new();
            if let Some(s) = &lora_full {
                if let Some(part) = s.branches.get(i) {
                    adapters.push(part.clone());
                }
            }
            if let Some(p) = b.lora.as_ref().and_then(|l| l.weights.as_ref()) {
                let ck = read(p)?;
                if is_branch_indexed(&ck) {
                    return Err(ctx(format!(
                        "{}: keys carry a branch index (an upstream DyRoNet checkpoint): give it as the bank-level `lora_checkpoint`",
                        resolve(p).display()
                    )));
                }
                adapters.push(without_router(&ck));
            }
            let device = placement.branches[i];
            let branch = load_branch(i, b, &base, &adapters, cfg.strict, device, source).map_err(
                |e| match e {
                    RouterError::Config(m) => ctx(m),
                    other => ctx(other.to_string()),
                },
            )?;
            branches.push(branch);
        }

        // One results stream: every branch must predict the same classes.
        if let Some(b) = branches
            .iter()
            .find(|b| b.detector.spec.num_classes != branches[0].detector.spec.num_classes)
        {
            return Err(RouterError::Config(format!(
                "branch {} predicts {} classes, {} predicts {}: a bank needs one class set",
                b.name,
                b.detector.spec.num_classes,
                branches[0].name,
                branches[0].detector.spec.num_classes
            )));
        }
        let router_config = RouterConfig {
            k: k as i64,
            input: cfg.router.input,
            antialias: cfg.router.antialias,
        };
        if cfg.router.feed == FrameFeed::Upstream && router_config.input.camera_history() {
            return Err(RouterError::Config(format!(
                "[router] input = \"{}\" with feed = \"upstream\": upstream's input slicing builds \
                 one 3-channel input; a frame-difference stack needs feed = \"paper\"",
                router_config.input
            )));
        }
        let router_ck: Option<(Checkpoint, String)> = match &cfg.router.weights {
            Some(p) => Some((read(p)?, resolve(p).display().to_string())),
            None => lora_full
                .as_ref()
                .filter(|s| !s.router.tensors.is_empty())
                .map(|s| (s.router.clone(), "lora_checkpoint".to_string()))
                .or_else(|| {
                    full.as_ref()
                        .filter(|s| !s.router.tensors.is_empty())
                        .map(|s| (s.router.clone(), "checkpoint".to_string()))
                }),
        };
        let router = match router_ck {
            None => None,
            Some((ck, source)) => {
                let ck = only_router(&ck);
                let mut vs = nn::VarStore::new(placement.router);
                let net = SpeedRouter::new(&vs.root(), router_config);
                dyronet_nn::load_checkpoint(&mut vs, &ck, true).map_err(|e| {
                    RouterError::Config(format!(
                        "router weights {source} (K = {k}, input {}): {e}",
                        router_config.input.name()
                    ))
                })?;
                Some(LoadedRouter { net, vs, source })
            }
        };
        Ok(Self {
            branches,
            router,
            router_config,
            feed: cfg.router.feed,
            batch_rule: cfg.router.batch_rule,
            stale_buffer: cfg.stale_buffer,
            router_profile: cfg.router.latency_profile.clone(),
        })
    }

    /// Classes every branch predicts.
    pub fn num_classes(&self) -> i64 {
        self.branches
            .first()
            .map_or(0, |b| b.detector.spec.num_classes)
    }

    pub fn k(&self) -> usize {
        self.branches.len()
    }

    /// A bank of one branch without a router: one detector run through the dispatcher (history,
    /// StreamYOLO buffer) like any bank branch.
    pub fn single(name: &str, detector: Detector, source: &str) -> Self {
        Self {
            branches: vec![Branch {
                name: name.to_string(),
                detector,
                lora: None,
                report: LoadReport::default(),
                ignored: Vec::new(),
                source: source.to_string(),
            }],
            router: None,
            router_config: RouterConfig::new(1),
            feed: FrameFeed::default(),
            batch_rule: BatchRule::default(),
            stale_buffer: StaleBuffer::default(),
            router_profile: None,
        }
    }

    /// Where routed frames live: the router's device (so ΔI and its resize run there), else the
    /// first branch's.
    pub fn home_device(&self) -> Device {
        self.router
            .as_ref()
            .map(|r| r.vs.device())
            .or_else(|| self.branches.first().map(|b| b.detector.vs.device()))
            .unwrap_or(Device::Cpu)
    }

    /// Turn every branch into its inference form ([`Detector::prepare_inference`]: BatchNorm
    /// folded, RepConv fused, LoRA merged, weights cast to `inf.precision`; its outputs come back
    /// as float32, so decoding, NMS and evaluation are unchanged). The router stays in float32:
    /// it is a single small conv + linear (well under 1 % of a branch's cost) whose argmax picks
    /// the branch, and 16-bit rounding would flip near-tied decisions. Errors name the branch.
    pub fn prepare_inference(&mut self, inf: dyronet_nn::Inference) -> Result<(), RouterError> {
        for b in &mut self.branches {
            b.detector
                .prepare_inference(inf)
                .map_err(|e| RouterError::Config(format!("branch {}: {e}", b.name)))?;
        }
        Ok(())
    }

    /// The most past frames any branch needs.
    pub fn max_history(&self) -> usize {
        self.branches.iter().map(Branch::history).max().unwrap_or(0)
    }
}

/// `backbone_t.*` / `head_t.*`: DAMO-StreamNet's distillation teacher.
fn is_teacher_key(k: &str) -> bool {
    k.starts_with("backbone_t.") || k.starts_with("head_t.")
}

fn ck_from(tensors: Vec<(String, RawTensor)>) -> Checkpoint {
    Checkpoint {
        format: Format::Safetensors,
        tensors,
        meta: BTreeMap::new(),
    }
}

fn without_router(ck: &Checkpoint) -> Checkpoint {
    ck_from(
        ck.tensors
            .iter()
            .filter(|(k, _)| !k.starts_with("speed_detector."))
            .cloned()
            .collect(),
    )
}

fn only_router(ck: &Checkpoint) -> Checkpoint {
    ck_from(
        ck.tensors
            .iter()
            .filter(|(k, _)| k.starts_with("speed_detector."))
            .cloned()
            .collect(),
    )
}

/// A checkpoint saved from a LoRA-wrapped model (`X.conv.weight`, `X.lora_A`, …) split into the
/// plain layout (`X.weight`, `X.bias`) and the adapter tensors (`X.lora_A`, `X.lora_B`).
pub fn unwrap_lora_layout(ck: &Checkpoint) -> (Checkpoint, Checkpoint) {
    let wrapped: BTreeSet<&str> = ck
        .tensors
        .iter()
        .filter_map(|(k, _)| k.strip_suffix(".lora_A"))
        .collect();
    let mut plain = Vec::new();
    let mut adapters = Vec::new();
    for (k, t) in &ck.tensors {
        if k.ends_with(".lora_A") || k.ends_with(".lora_B") {
            adapters.push((k.clone(), t.clone()));
            continue;
        }
        let renamed = ["weight", "bias"].iter().find_map(|leaf| {
            let x = k.strip_suffix(leaf)?.strip_suffix(".conv.")?;
            wrapped.contains(x).then(|| format!("{x}.{leaf}"))
        });
        plain.push((renamed.unwrap_or_else(|| k.clone()), t.clone()));
    }
    (ck_from(plain), ck_from(adapters))
}

fn load_branch(
    index: usize,
    b: &BranchSection,
    base: &Checkpoint,
    extra_adapters: &[Checkpoint],
    strict: bool,
    device: Device,
    source: String,
) -> Result<Branch, RouterError> {
    let ignored: Vec<String> = base
        .tensors
        .iter()
        .map(|(k, _)| k.clone())
        .filter(|k| is_teacher_key(k))
        .collect();
    let student = ck_from(
        base.tensors
            .iter()
            .filter(|(k, _)| !is_teacher_key(k) && !k.starts_with("speed_detector."))
            .cloned()
            .collect(),
    );
    let (plain, own_adapters) = unwrap_lora_layout(&student);
    let spec = ModelSpec::from_checkpoint(&plain).map_err(|e| RouterError::Spec {
        path: source.clone(),
        source: e,
    })?;
    // Cross-check what the file says with what the bank declares.
    let declared = parse_family(&b.family).map_err(RouterError::Config)?;
    if spec.family != declared {
        return Err(RouterError::Config(format!(
            "{source} is a {} checkpoint, the bank declares family = {:?}",
            spec.family.name(),
            b.family
        )));
    }
    if !scale_matches(&b.scale, spec.scale) {
        return Err(RouterError::Config(format!(
            "{source} is scale {} (depth {}, width {}, {} convs), the bank declares scale = {:?}",
            scale_label(spec.scale),
            spec.scale.depth,
            spec.scale.width,
            if spec.scale.depthwise {
                "depthwise-separable"
            } else {
                "plain"
            },
            b.scale
        )));
    }
    let has_adapters = !own_adapters.tensors.is_empty()
        || extra_adapters
            .iter()
            .any(|c| c.tensors.iter().any(|(k, _)| k.contains("lora_")));
    let name = b
        .name
        .clone()
        .unwrap_or_else(|| format!("{}-{}", spec.family.name(), b.scale.to_ascii_lowercase()));
    let Some(l) = &b.lora else {
        if has_adapters {
            return Err(RouterError::Config(format!(
                "{source}: LoRA adapters found but the branch declares no `lora = {{ rank = …, alpha = … }}`"
            )));
        }
        let mut det = Detector::build(&spec, device)?;
        // Overlay BN statistics / biases an upstream LoRA checkpoint may carry even without LoRA.
        let ck = overlay(&plain, extra_adapters);
        let report = dyronet_nn::load_checkpoint(&mut det.vs, &ck, strict)?;
        return Ok(Branch {
            name,
            detector: det,
            lora: None,
            report,
            ignored,
            source,
        });
    };
    let lspec = LoraSpec {
        rank: l.rank,
        alpha: l.alpha,
        ..LoraSpec::default()
    };
    let (det, set) = build_with_lora(&lspec, || Detector::build(&spec, device));
    let mut det = det?;
    let wrapped = set.wrap_checkpoint_keys(&plain);
    let mut layers = vec![own_adapters];
    layers.extend(extra_adapters.iter().cloned());
    let ck = overlay(&wrapped, &layers);
    let report = dyronet_nn::load_checkpoint(&mut det.vs, &ck, false)?;
    let fresh_only = report
        .missing
        .iter()
        .all(|k| k.ends_with(".lora_A") || k.ends_with(".lora_B"));
    let bad = !report.unexpected.is_empty()
        || !report.shape_mismatch.is_empty()
        || (has_adapters && !report.missing.is_empty())
        || !fresh_only;
    if strict && bad {
        return Err(RouterError::Config(format!(
            "branch {index} with LoRA r = {}, α = {}: checkpoint does not fit the model:\n{}",
            l.rank,
            l.alpha,
            report.describe()
        )));
    }
    // Inference runs merged (loralib `eval()`); fresh adapters have B = 0, a no-op.
    set.merge();
    Ok(Branch {
        name,
        detector: det,
        lora: Some(set),
        report,
        ignored,
        source,
    })
}

/// `base` with the tensors of `layers` added or replacing (later layers win).
fn overlay(base: &Checkpoint, layers: &[Checkpoint]) -> Checkpoint {
    let mut order: Vec<String> = Vec::new();
    let mut map: BTreeMap<String, RawTensor> = BTreeMap::new();
    for ck in std::iter::once(base).chain(layers) {
        for (k, t) in &ck.tensors {
            if map.insert(k.clone(), t.clone()).is_none() {
                order.push(k.clone());
            }
        }
    }
    ck_from(
        order
            .into_iter()
            .filter_map(|k| map.remove(&k).map(|t| (k, t)))
            .collect(),
    )
}

/// An upstream DyRoNet checkpoint split by branch (SPEC §3.9).
#[derive(Debug, Clone)]
pub struct UpstreamSplit {
    /// Per branch i, the keys whose second dotted component is `i`, with that component removed
    /// (`head.1.stems.0.conv.weight` → `head.stems.0.conv.weight` in branch 1).
    pub branches: Vec<Checkpoint>,
    /// `speed_detector.*`, unchanged.
    pub router: Checkpoint,
    /// Everything else (DAMO's shared teacher `backbone_t.*`, `head_t.*`), unchanged.
    pub shared: Checkpoint,
}

/// Whether some key's second component is a branch index (`backbone.0.…`). No plain detector
/// checkpoint has one (`backbone.backbone…`, `head.stems.0…`, `jian2.conv…`).
pub fn is_branch_indexed(ck: &Checkpoint) -> bool {
    ck.tensors.iter().any(|(k, _)| branch_index(k).is_some())
}

fn branch_index(key: &str) -> Option<(usize, String)> {
    let mut parts = key.splitn(3, '.');
    let (first, second, rest) = (parts.next()?, parts.next()?, parts.next()?);
    if first == "speed_detector" || second.is_empty() || !second.bytes().all(|c| c.is_ascii_digit())
    {
        return None;
    }
    Some((second.parse().ok()?, format!("{first}.{rest}")))
}

/// Split an upstream DyRoNet (or DyRoNet LoRA) checkpoint into per-branch state_dicts
/// (upstream `resume_branch`'s key rule), the router and the shared rest. Errors when no key is
/// branch-indexed or a branch index in 0..K has no key.
pub fn split_upstream(ck: &Checkpoint) -> Result<UpstreamSplit, String> {
    let mut branches: BTreeMap<usize, Vec<(String, RawTensor)>> = BTreeMap::new();
    let mut router = Vec::new();
    let mut shared = Vec::new();
    for (k, t) in &ck.tensors {
        if k.starts_with("speed_detector.") {
            router.push((k.clone(), t.clone()));
        } else if let Some((i, plain)) = branch_index(k) {
            branches.entry(i).or_default().push((plain, t.clone()));
        } else {
            shared.push((k.clone(), t.clone()));
        }
    }
    let k = branches.keys().next_back().map_or(0, |&i| i + 1);
    if k == 0 {
        return Err("no branch-indexed keys (`backbone.<i>.…`, `head.<i>.…`): not an upstream DyRoNet checkpoint".into());
    }
    let out = (0..k)
        .map(|i| {
            branches
                .remove(&i)
                .map(ck_from)
                .ok_or_else(|| format!("branches 0..{k}: no key for branch {i}"))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(UpstreamSplit {
        branches: out,
        router: ck_from(router),
        shared: ck_from(shared),
    })
}

/// The inverse of [`split_upstream`]: per-branch state_dicts joined into the upstream DyRoNet key
/// layout (branch index inserted after the first component), plus `speed_detector.*` and any
/// shared keys.
pub fn join_upstream(
    branches: &[Checkpoint],
    router: Option<&Checkpoint>,
    shared: Option<&Checkpoint>,
) -> Checkpoint {
    let mut tensors = Vec::new();
    for (i, b) in branches.iter().enumerate() {
        for (k, t) in &b.tensors {
            let key = match k.split_once('.') {
                Some((first, rest)) => format!("{first}.{i}.{rest}"),
                None => format!("{k}.{i}"),
            };
            tensors.push((key, t.clone()));
        }
    }
    for extra in [router, shared].into_iter().flatten() {
        tensors.extend(extra.tensors.iter().cloned());
    }
    ck_from(tensors)
}

/// Write a checkpoint as `.safetensors` (floats as float32, integers as int64), e.g. a bank
/// joined into the upstream layout by [`join_upstream`].
pub fn save_safetensors(ck: &Checkpoint, path: &Path) -> Result<(), RouterError> {
    let tensors: Vec<(String, tch::Tensor)> = ck
        .tensors
        .iter()
        .map(|(k, t)| (k.clone(), dyronet_nn::load::to_tensor(t)))
        .collect();
    tch::Tensor::write_safetensors(&tensors, path).map_err(|e| RouterError::Bank {
        path: path.display().to_string(),
        message: format!("cannot write: {e}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: f32) -> RawTensor {
        RawTensor::from_f32(vec![v], vec![1])
    }

    const TWO: &str = r#"
[[branch]]
family = "streamyolo"
scale = "nano"
weights = "a.safetensors"
device = "cuda:1"

[[branch]]
family = "streamyolo"
scale = "tiny"
weights = "b.safetensors"
"#;

    #[test]
    fn branch_devices_parse() {
        let f = BankFile::parse(TWO, "bank.toml").expect("valid");
        assert_eq!(f.branch[0].device_spec(), Some(DeviceSpec::Cuda(Some(1))));
        assert_eq!(f.branch[1].device_spec(), None);
        for d in ["auto", "cpu", "cuda", "cuda:0"] {
            let text = TWO.replace("cuda:1", d);
            let f = BankFile::parse(&text, "bank.toml").expect(d);
            assert_eq!(
                f.branch[0].device_spec().map(|s| s.to_string()).as_deref(),
                Some(d)
            );
        }
    }

    #[test]
    fn a_bad_branch_device_names_the_branch_and_the_field() {
        let text = TWO.replace("scale = \"tiny\"", "scale = \"tiny\"\ndevice = \"gpu1\"");
        let e = BankFile::parse(&text, "bank.toml")
            .expect_err("gpu1")
            .to_string();
        assert!(e.contains("bank.toml"), "{e}");
        assert!(e.contains("branch 1: field `device`"), "{e}");
        assert!(e.contains("expected auto, cpu, cuda or cuda:N"), "{e}");
        let e = BankFile::parse(&TWO.replace("cuda:1", "cuda:one"), "b.toml")
            .expect_err("cuda:one")
            .to_string();
        assert!(
            e.contains("branch 0: field `device`") && e.contains("not a GPU index"),
            "{e}"
        );
        // Not a string: the TOML error names the key.
        let e = BankFile::parse(&TWO.replace("\"cuda:1\"", "1"), "b.toml")
            .expect_err("integer")
            .to_string();
        assert!(e.contains("device"), "{e}");
    }

    #[test]
    fn a_placement_must_cover_every_branch() {
        let f = BankFile::parse(TWO, "bank.toml").expect("valid");
        let p = Placement {
            router: Device::Cpu,
            branches: vec![Device::Cpu],
        };
        let e = Bank::from_config_placed(&f, Path::new("."), &p).expect_err("one device for two");
        assert!(
            e.to_string()
                .contains("placement names 1 branch devices, the bank has 2"),
            "{e}"
        );
        assert_eq!(
            Placement::uniform(Device::Cpu, 2).branches,
            vec![Device::Cpu; 2]
        );
    }

    #[test]
    fn split_rule() {
        let ck = ck_from(vec![
            ("backbone.0.backbone.stem.conv.conv.weight".into(), t(1.0)),
            ("head.1.stems.0.conv.weight".into(), t(2.0)),
            ("jian2.1.conv.weight".into(), t(3.0)),
            ("speed_detector.head.0.weight".into(), t(4.0)),
            ("backbone_t.backbone.stem.conv.conv.weight".into(), t(5.0)),
        ]);
        let s = split_upstream(&ck).expect("split");
        assert_eq!(s.branches.len(), 2);
        let keys = |c: &Checkpoint| c.tensors.iter().map(|(k, _)| k.clone()).collect::<Vec<_>>();
        assert_eq!(
            keys(&s.branches[0]),
            vec!["backbone.backbone.stem.conv.conv.weight"]
        );
        assert_eq!(
            keys(&s.branches[1]),
            vec!["head.stems.0.conv.weight", "jian2.conv.weight"]
        );
        assert_eq!(keys(&s.router), vec!["speed_detector.head.0.weight"]);
        assert_eq!(
            keys(&s.shared),
            vec!["backbone_t.backbone.stem.conv.conv.weight"]
        );
        let back = join_upstream(&s.branches, Some(&s.router), Some(&s.shared));
        let mut a = keys(&back);
        let mut b = keys(&ck);
        a.sort();
        b.sort();
        assert_eq!(a, b);
        // A gap in the branch indices is an error.
        let gap = ck_from(vec![("head.1.x.weight".into(), t(0.0))]);
        assert!(split_upstream(&gap)
            .expect_err("must fail")
            .contains("no key for branch 0"));
        assert!(split_upstream(&ck_from(vec![("head.stems.0.w".into(), t(0.0))])).is_err());
    }

    #[test]
    fn scale_names() {
        assert!(scale_matches("S", Scale::S));
        assert!(!scale_matches("m", Scale::S));
        assert!(scale_matches("nano", Scale::NANO));
        assert!(!scale_matches("nano", Scale::NANO_FIXTURE));
        assert!(scale_matches("0.33x0.25", Scale::NANO_FIXTURE));
        assert!(scale_matches("0.33x0.25-dw", Scale::NANO));
        assert!(!scale_matches("0.33x0.25", Scale::NANO));
        assert!(!scale_matches("small", Scale::S));
        assert_eq!(scale_label(Scale::NANO_FIXTURE), "0.33x0.25");
        assert_eq!(scale_label(Scale::M), "m");
    }

    #[test]
    fn lora_layout_unwraps() {
        let ck = ck_from(vec![
            ("a.conv.conv.weight".into(), t(1.0)),
            ("a.conv.lora_A".into(), t(2.0)),
            ("a.conv.lora_B".into(), t(3.0)),
            ("a.bn.bias".into(), t(4.0)),
            ("b.conv.weight".into(), t(5.0)),
        ]);
        let (plain, ad) = unwrap_lora_layout(&ck);
        let keys = |c: &Checkpoint| c.tensors.iter().map(|(k, _)| k.clone()).collect::<Vec<_>>();
        assert_eq!(
            keys(&plain),
            vec!["a.conv.weight", "a.bn.bias", "b.conv.weight"]
        );
        assert_eq!(keys(&ad), vec!["a.conv.lora_A", "a.conv.lora_B"]);
    }

    #[test]
    fn bank_file_errors_are_clear() {
        let one = "[[branch]]\nfamily = \"streamyolo\"\nscale = \"s\"\n";
        let e = BankFile::parse(one, "b.toml")
            .expect_err("must fail")
            .to_string();
        assert!(e.contains("at least 2"), "{e}");
        let bad = format!("{one}[[branch]]\nfamily = \"yolov8\"\nscale = \"s\"\n");
        let e = BankFile::parse(&bad, "b.toml")
            .expect_err("must fail")
            .to_string();
        assert!(e.contains("branch 1") && e.contains("yolov8"), "{e}");
        let typo = format!("{one}{one}[router]\ninptu = \"diff\"\n");
        let e = BankFile::parse(&typo, "b.toml")
            .expect_err("must fail")
            .to_string();
        assert!(e.contains("inptu"), "{e}");
        let input = format!("{one}{one}[router]\ninput = \"flow\"\n");
        let e = BankFile::parse(&input, "b.toml")
            .expect_err("must fail")
            .to_string();
        assert!(e.contains("flow"), "{e}");
        let ok = format!(
            "{one}[[branch]]\nfamily = \"longshortnet\"\nscale = \"m\"\nlora = {{ rank = 32, alpha = 2 }}\n[router]\ninput = \"concat\"\nbatch_rule = \"max\"\n"
        );
        let f = BankFile::parse(&ok, "b.toml").expect("parse");
        assert_eq!(f.stale_buffer, StaleBuffer::Recompute);
        let sb = format!("stale_buffer = \"current-frame\"\n{ok}");
        let g = BankFile::parse(&sb, "b.toml").expect("parse");
        assert_eq!(g.stale_buffer, StaleBuffer::CurrentFrame);
        let e = BankFile::parse(&format!("stale_buffer = \"lazy\"\n{ok}"), "b.toml")
            .expect_err("must fail")
            .to_string();
        assert!(e.contains("lazy"), "{e}");
        assert_eq!(f.router.input, RouterInput::Concat);
        assert_eq!(f.router.batch_rule, BatchRule::Max);
        let l = f.branch[1].lora.as_ref().expect("lora");
        assert_eq!((l.rank, l.alpha), (32, 2.0));
        assert!(f.strict);
    }
}
