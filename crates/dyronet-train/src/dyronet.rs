//! DyRoNet training (SPEC §1.5, §2.3, §4.7, F2/F3/F10/F12): alternating router and branch epochs
//! over a model bank, plus the MoE gate baseline, behind `dyronet train dyronet`.
//!
//! ```toml
//! bank = "../banks/fixtures_nano.toml"   # the bank (branches, router settings); relative to this file
//! [data]
//! root = "../../data/synth"               # Argoverse-HD layout
//! input = [320, 512]                      # network input [H, W] (every branch)
//! router_prev = "sample-history"          # I_{t−1} of ΔI: sample-history (ΔI = 0 at edges) | previous-frame
//! [train]                                 # every value here is the SPEC §2.3 default
//! phases = ["router", "branch", "router", "branch", "router"]  # per epoch: router | branch | moe
//! batch_size = 4
//! schedule = "warm-cos"                   # warm-cos | upstream-constant | constant (router_lr, branch_lr, gate_lr)
//! lr_per_image = 1.5625e-5                # lr0 = lr_per_image × batch_size = 6.25e-5 (F11)
//! nesterov = true
//! ema = true                              # EMA of the branch weights (F10), exported
//! finetune = "lora"                       # lora (adapters, SPEC F2) | full
//! lora_bias = "all"                       # all | none | lora-only (F16)
//! bn = "train"                            # branch epochs: train | frozen
//! branch_forward = "per-sample"           # per-sample | routed-batch
//! sp_norm = "per-sample"                  # per-sample | sub-batch
//! [e2]
//! time = "table"                          # table | wallclock-unsynced
//! kl = "paper"                            # paper | upstream-probabilities
//! target = "paper"                        # paper | streaming-aware | streaming-offset
//! # fps = 30.0                            # streaming targets; unset: the annotation file's "fps" (else 30)
//! bn = "inference"                        # inference | train (F14)
//! tau_s = 1.0
//! latency_repeats = 50                    # SPEC §6.6: ≥ 50 timed runs ...
//! latency_warmup = 10                     # ... after 10 warm-up runs
//! latency_forward = "runtime"             # runtime (streaming forward + decode) | offline
//! # latency_profile = "profile.json"      # or the table of a `bench latency` profile
//! [latency_s]                             # optional; measured at start when a branch is missing
//! streamyolo-nano = 0.012
//! [moe]
//! gate = "router"                         # router (the trained router is the gate) | separate
//! mixture = "inverse"                     # inverse (mixture back to raw, p ∈ [1e-7, 1-1e-7]) | linear-raw
//! gate_training = "mixture"
//! ```
//!
//! * **Router epochs**: every branch frozen (inference mode, `e2.bn`); per sample each branch's SP loss (the
//!   family's detection loss on that sample, [`crate::loss`]) and the latency vector give the
//!   E² target ([`dyronet_router::e2`]); the router trains by SGD on the KL loss. Samples are not
//!   flipped.
//! * **Branch epochs**: the router frozen; each sample goes alone to its routed branch (BatchNorm in
//!   training mode) and trains only that branch: its LoRA adapters and biases by default (wrapped
//!   before the optimiser is built, so `lora_A/B` are in it, SPEC F2), or every weight with
//!   `finetune = "full"`; the loss is the batch mean of the per-sample SP losses, each normalised
//!   by its own foreground count. The EMA of the branches updates after every branch step.
//! * **MoE gate** (SPEC §2.3): by default (`moe.gate = "router"`) the trained router is the MoE
//!   baseline's gate and nothing more trains. With `moe.gate = "separate"`, **MoE epochs**
//!   (`moe.gate_training = "mixture"`) train an independent gate of the router's shape: its
//!   softmax weights mix the decoded outputs (boxes, sigmoid scores) of every (frozen) branch,
//!   the mixture is converted back to raw quantities (`moe.mixture`, [`moe_mix_heads`]) and the
//!   gate trains on the detection loss of the mixture.
//!
//! Run directory: `config.toml` (resolved, absolute paths), `latency.json` (the latency table and
//! where it came from), `metrics.jsonl` (`train` lines per iteration, `selection` lines per epoch:
//! share of samples per branch overall and per `motion_state`), `state.safetensors` (atomic
//! snapshot after every epoch: router, gate, branches, momentum buffers, EMA), and the exports
//! `bank.toml` + `router.safetensors` + `branch<i>.safetensors` (LoRA merged, plain keys; the EMA
//! weights when `ema = true`) + `moe_gate.safetensors` (with `moe.gate = "separate"` only) for `dyronet eval dyronet --bank RUN/bank.toml`. Beside them
//! `tensorboard/events.out.tfevents.*` (step = training iterations done over the run:
//! `train/loss_<phase>` per iteration, `selection/share_<branch>` and, for router epochs,
//! `e2_targets/share_<branch>` per epoch) and `results.csv` (one row per epoch, see
//! [`crate::runlog::dyronet_results_csv`]), rewritten after every epoch.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use dyronet_data::samples::{epoch_plan, FlipMode, LabelBox, Sample, SampleBuilder, SampleOptions};
use dyronet_detectors::zoo::{Family, Model};
use dyronet_nn::load::{from_tensor, to_tensor};
use dyronet_nn::lora::LoraBias;
use dyronet_router::bank::{scale_label, Bank, BankFile, LoadedRouter, LoraSection};
use dyronet_router::e2::{self, KlVariant};
use dyronet_router::router::SpeedRouter;
use dyronet_router::RouterError;
use dyronet_runtime::frameset::{motion_state, prev_position, FrameSet};
use dyronet_runtime::selection::Selection;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use crate::data::{label_tensor, make_batch, sample_kind, Batch};
use crate::ema::Ema;
use crate::loss::{detection_loss, HeadOutputs, LossConfig, TalParams, Targets};
use crate::multiscale::{self, Multiscale};
use crate::optim::{Sgd, SgdConfig};
use crate::runlog::{self, EventWriter};
use crate::schedule::{LrSchedule, ScheduleKind};

/// What an epoch trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    Router,
    Branch,
    Moe,
}

impl Phase {
    pub fn name(self) -> &'static str {
        match self {
            Self::Router => "router",
            Self::Branch => "branch",
            Self::Moe => "moe",
        }
    }
}

/// Which weights a branch epoch trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Finetune {
    /// The LoRA adapters only (branches without `lora` in the bank get fresh adapters of
    /// `train.lora_rank` / `train.lora_alpha`).
    #[default]
    Lora,
    /// Every weight of the routed branch.
    Full,
}

/// Where the E² latency vector comes from (SPEC F4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum E2Time {
    /// The per-branch latency table (`[latency_s]`, or measured at the start of the run).
    #[default]
    Table,
    /// Upstream's T[b, N]: each sample alone through each branch, its own unsynchronised
    /// wall-clock seconds of forward + loss (SimOTA included); noisy.
    WallclockUnsynced,
}

/// Which ground truth each branch's loss is scored against.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum E2Target {
    /// The sample's future labels (the streaming training target), weighted by
    /// softmax(latency/τ). SPEC §2.3.
    #[default]
    Paper,
    /// A project extension defined from the streaming protocol (SPEC §6.2–6.3): branch k's loss
    /// on sample t is the mean of its SP loss over the labels of every frame its output of frame
    /// t is paired with under the latest-frame scheduler at branch k's latency
    /// ([`streaming_paired_frames`], [`streaming_aware_losses`]); no latency weight (the latency
    /// enters through the pairing), fps from the annotation file (`e2.fps` overrides).
    StreamingAware,
    /// The project's earlier streaming-aware target: the labels of frame
    /// t + max(1, ⌈latency·fps⌉) alone (clamped to the sequence's last frame, unfiltered), and
    /// still weighted by softmax(latency/τ).
    StreamingOffset,
    /// A project extension: the router imitates given decisions — a `table:FILE.json` of image id
    /// → branch name (`[e2] table`), e.g. the streaming oracle's decisions on the training split
    /// (`dyronet stream run --strategy streaming-oracle --save-table`). Router epochs train only on
    /// the frames the table lists, with no branch forward (the targets are given).
    Table,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DyronetConfig {
    /// The bank file (relative to the config file).
    pub bank: PathBuf,
    pub data: DataSection,
    #[serde(default)]
    pub train: TrainSection,
    #[serde(default)]
    pub e2: E2Section,
    /// Latency per branch name in seconds; branches missing here are measured.
    #[serde(default)]
    pub latency_s: BTreeMap<String, f64>,
    #[serde(default)]
    pub moe: MoeSection,
    #[serde(default)]
    pub distill: DistillSection,
}

/// Whether DAMO-StreamNet branches distil from the StreamYOLO-L teacher (SPEC §4.6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DistillMode {
    /// With a teacher (`teacher`, else the `backbone_t.*` / `head_t.*` keys of a DAMO branch's
    /// checkpoint) the DAMO branches' SP loss adds the §4.6 terms; without one the run says so
    /// and trains without them (the released DAMO checkpoints carry no teacher).
    #[default]
    Auto,
    /// As auto, but a DAMO bank without a teacher is an error.
    Require,
    /// Never (the project's earlier trainer).
    Off,
}

/// `[distill]`: DAMO-StreamNet's distillation (SPEC §4.6).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistillSection {
    pub mode: DistillMode,
    /// The teacher's checkpoint (relative to the config file): a DAMO-StreamNet training
    /// checkpoint with `backbone_t.*` / `head_t.*`, or a plain StreamYOLO checkpoint (the
    /// StreamYOLO-L "still" model).
    pub teacher: Option<PathBuf>,
    /// The hint factor f of every DAMO branch; by default each branch's released value (0.2 at
    /// S, 0.4 at M, 0.1 at L; SPEC keeps each branch's original f, F12) and 0.2 (S's) at a scale
    /// without a released config.
    pub factor: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    pub root: PathBuf,
    #[serde(default = "default_train")]
    pub train: String,
    #[serde(default = "default_val")]
    pub val: String,
    pub input: [usize; 2],
    /// Horizontal flip probability in branch epochs (router and MoE epochs never flip).
    #[serde(default = "default_flip")]
    pub flip_p: f64,
    /// The frame I_{t−1} of the router input ΔI_t = I_t − I_{t−1} (router, branch and MoE
    /// epochs): `sample-history` (default, SPEC §2.3) | `previous-frame`.
    #[serde(default)]
    pub router_prev: RouterPrev,
}

/// Which frame is I_{t−1} of the router input ΔI_t in training (SPEC §2.3, §5.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RouterPrev {
    /// The frame the sample's history uses as t−1 (its support / first long frame): t itself
    /// at a sequence start, at a sequence's last frame and at the split's last frame (the sample
    /// builder repeats the current frame there), so ΔI_t = 0 there. SPEC default.
    #[default]
    SampleHistory,
    /// Frame t−1 of the sequence wherever there is one (t itself only at fid 0): what the
    /// runtime feeds the router at inference, where a sequence's last frame is not known to be
    /// the last (the project's earlier trainer).
    PreviousFrame,
}

fn default_train() -> String {
    "train".into()
}
fn default_val() -> String {
    "val".into()
}
fn default_flip() -> f64 {
    0.5
}

/// The learning-rate plan of a run (SPEC F6, F11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LrPlan {
    /// One schedule for every optimiser (F11): quadratic warm-up over `warmup_epochs` from 0 to
    /// lr0 = `lr_per_image` × `batch_size`, then cosine to `min_lr_ratio` · lr0 (F6). SPEC default.
    #[default]
    WarmCos,
    /// Upstream's effective schedule (F6, `lr_schedule = upstream_constant`): the same warm-up,
    /// then a constant `min_lr_ratio` · lr0.
    UpstreamConstant,
    /// The project's earlier trainer: constant, separate `router_lr`, `branch_lr`, `gate_lr`.
    Constant,
}

/// Which biases branch epochs train with `finetune = "lora"` (SPEC F16, loralib's `bias=`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LoraBiasMode {
    /// Only `lora_A`, `lora_B`.
    None,
    /// The adapters and every bias (conv and BatchNorm): upstream's 2-branch trainer. SPEC default.
    #[default]
    All,
    /// loralib's `lora_only`: the biases of LoRA layers; loralib's ConvLoRA has none of its own
    /// (SPEC F2), so this trains what `none` trains.
    LoraOnly,
}

impl LoraBiasMode {
    pub fn lora_bias(self) -> LoraBias {
        match self {
            Self::All => LoraBias::All,
            Self::None | Self::LoraOnly => LoraBias::None,
        }
    }
}

/// How a branch epoch passes the routed samples through their branch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BranchForward {
    /// Each sample alone (BatchNorm statistics of one sample, as upstream). SPEC default.
    #[default]
    PerSample,
    /// The samples routed to a branch as one batch (the project's earlier trainer).
    RoutedBatch,
}

/// How a branch epoch normalises the SP loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SpNorm {
    /// Each sample's loss by its own foreground count (§4.5 on one image), then the mean over the
    /// batch (SPEC §2.3). Default.
    #[default]
    PerSample,
    /// One loss per branch over the samples routed to it, normalised by their foreground count
    /// together, each branch stepped on its own loss (the project's earlier trainer).
    SubBatch,
}

/// BatchNorm mode of the branches while the E² losses are computed (SPEC F14).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum E2Bn {
    /// Running statistics, no update: the losses predict the inference behaviour. SPEC default.
    #[default]
    Inference,
    /// Upstream (`e2_bn = train`): each sample alone in training mode, so BN normalises with that
    /// sample's statistics and the frozen branches' running statistics keep updating.
    Train,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSection {
    /// One entry per epoch (SPEC §2.3: 5 epochs alternating by parity, epoch 0 a router epoch).
    pub phases: Vec<Phase>,
    pub batch_size: usize,
    /// Iterations per epoch at most (0 = the whole training split).
    pub max_iters_per_epoch: usize,
    /// The learning-rate plan: warm-cos (default) | upstream-constant | constant.
    pub schedule: LrPlan,
    /// lr0 = lr_per_image × batch_size (upstream 0.001 / 64: 6.25e-5 at batch 4; F11).
    pub lr_per_image: f64,
    /// Warm-up length in epochs (of `max_iters_per_epoch`-capped iterations).
    pub warmup_epochs: f64,
    pub min_lr_ratio: f64,
    /// `schedule = "constant"` only: the router's lr.
    pub router_lr: f64,
    /// `schedule = "constant"` only: the branches' lr.
    pub branch_lr: f64,
    /// `schedule = "constant"` only: the MoE gate's lr.
    pub gate_lr: f64,
    pub momentum: f64,
    /// Nesterov momentum (SPEC §2.3).
    pub nesterov: bool,
    pub weight_decay: f64,
    /// EMA of the branch weights (SPEC F10: decay 0.9998 with the 2000-update ramp, updated in
    /// branch epochs, exported in `branch<i>.safetensors`); the router stays live.
    pub ema: bool,
    pub finetune: Finetune,
    pub lora_rank: i64,
    pub lora_alpha: f64,
    /// Trainable biases in branch epochs with `finetune = "lora"`: all (default) | none | lora-only.
    pub lora_bias: LoraBiasMode,
    /// Branch epochs: BatchNorm "train" (default, SPEC §2.3) or "frozen" (inference statistics).
    pub bn: String,
    /// Branch epochs: per-sample (default) | routed-batch.
    pub branch_forward: BranchForward,
    /// Branch epochs: per-sample (default) | sub-batch.
    pub sp_norm: SpNorm,
    /// TAL parameters: "original" (the family's released values where known, else upstream
    /// DyRoNet's) or "dyronet-upstream".
    pub tal: String,
    pub seed: u64,
    /// libtorch threads (0 = libtorch's default).
    pub threads: usize,
    /// Timed runs per branch when the latency is measured (SPEC §6.6: ≥ 50; the median).
    pub latency_repeats: usize,
    /// Untimed runs before them (SPEC §6.6: 10).
    pub latency_warmup: usize,
    /// What is timed: "runtime" (default: what the live path runs and the simulated clock
    /// charges — the StreamYOLO one-pass streaming forward, other families offline — plus the
    /// median decode + NMS, as `dyronet bench latency` measures it) or "offline" (the earlier
    /// trainer: the offline forward alone, StreamYOLO with its second backbone pass).
    pub latency_forward: LatencyForward,
    /// Take the latency table from this latency profile (`dyronet bench latency`, the file the
    /// runtime's clock charges) instead of measuring; `[latency_s]` entries still win.
    pub latency_profile: Option<PathBuf>,
    /// Multi-scale training (SPEC §5.7, §2.3 item 4): "spec" (default: a new size every 10
    /// iterations around the input size, the last epoch at the input size; ΔI at the current
    /// size) or "off" (every iteration at the input size).
    pub multiscale: Multiscale,
}

/// What the measured E² latency table times.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LatencyForward {
    #[default]
    Runtime,
    Offline,
}

impl Default for TrainSection {
    fn default() -> Self {
        Self {
            phases: vec![
                Phase::Router,
                Phase::Branch,
                Phase::Router,
                Phase::Branch,
                Phase::Router,
            ],
            batch_size: 4,
            max_iters_per_epoch: 0,
            schedule: LrPlan::WarmCos,
            lr_per_image: 0.001 / 64.0,
            warmup_epochs: 1.0,
            min_lr_ratio: 0.05,
            // ΔI is unnormalised (±255): the router's features are large, so its steps must be small.
            router_lr: 1e-5,
            branch_lr: 0.001,
            gate_lr: 1e-5,
            momentum: 0.9,
            nesterov: true,
            weight_decay: 5e-4,
            ema: true,
            finetune: Finetune::Lora,
            lora_rank: 32,
            lora_alpha: 2.0,
            lora_bias: LoraBiasMode::All,
            bn: "train".into(),
            branch_forward: BranchForward::PerSample,
            sp_norm: SpNorm::PerSample,
            tal: "original".into(),
            seed: 0,
            threads: 1,
            latency_repeats: 50,
            latency_warmup: 10,
            latency_forward: LatencyForward::Runtime,
            latency_profile: None,
            multiscale: Multiscale::Spec,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct E2Section {
    pub time: E2Time,
    pub kl: KlVariant,
    pub target: E2Target,
    /// BatchNorm of the branches while their losses are computed (F14): inference (default) | train.
    pub bn: E2Bn,
    /// τ in seconds (the paper: 1 s; see [`dyronet_router::e2`] on why the unit matters).
    pub tau_s: f64,
    /// Frame rate of the streaming targets (`streaming-aware`, `streaming-offset`); unset = the
    /// training annotation file's `"fps"` (30 when it states none, as Argoverse-HD).
    pub fps: Option<f64>,
    /// `target = "table"`: the decisions to imitate (relative to the config file).
    pub table: Option<PathBuf>,
}

impl Default for E2Section {
    fn default() -> Self {
        Self {
            time: E2Time::Table,
            kl: KlVariant::Paper,
            target: E2Target::Paper,
            bn: E2Bn::Inference,
            tau_s: 1.0,
            fps: None,
            table: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MoeSection {
    /// "mixture": a `moe` phase trains the gate on the loss of the weighted mixture (SPEC §2.3).
    pub gate_training: String,
    /// The gate of the MoE baseline: router (default) | separate.
    pub gate: MoeGate,
    /// How a `moe` phase turns the mixture into the loss's inputs: inverse (default) | linear-raw.
    pub mixture: MoeMixture,
}

impl Default for MoeSection {
    fn default() -> Self {
        Self {
            gate_training: "mixture".into(),
            gate: MoeGate::Router,
            mixture: MoeMixture::Inverse,
        }
    }
}

/// The gate of the MoE baseline (SPEC §2.3, F7).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MoeGate {
    /// The trained DyRoNet router is the gate: the export writes no `moe_gate.safetensors`, and
    /// the runtime and the CLI take the bank's router weights as the gate. A `moe` phase is
    /// refused (it would retrain the router). SPEC default.
    #[default]
    Router,
    /// An independent gate of the router's shape, trained by `moe` phases and exported as
    /// `moe_gate.safetensors` beside `bank.toml` (which the runtime then prefers to the router).
    Separate,
}

/// How gate training forms the loss's inputs from the branches' mixed outputs (SPEC §2.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MoeMixture {
    /// The decoded boxes and sigmoid scores are mixed, as the inference mixture is, and the
    /// mixture converted back to raw quantities: raw xy = c_xy/s − grid, raw wh = log(wh/s),
    /// logits = log p − log(1 − p) with p clamped to [1e−7, 1 − 1e−7] ([`MOE_P_CLAMP`]). SPEC
    /// default.
    #[default]
    Inverse,
    /// The earlier trainer: the raw regression (the L1 input) mixed linearly, so the L1 target
    /// differs from the inference mixture; p clamped to [1e−6, 1 − 1e−6]
    /// ([`MOE_P_CLAMP_LINEAR_RAW`]).
    LinearRaw,
}

/// The clamp of the mixed probabilities before the logit ([`MoeMixture::Inverse`], SPEC §2.3).
pub const MOE_P_CLAMP: f64 = 1e-7;
/// The clamp of [`MoeMixture::LinearRaw`] (the earlier trainer).
pub const MOE_P_CLAMP_LINEAR_RAW: f64 = 1e-6;

fn cfg_err(m: impl std::fmt::Display) -> RouterError {
    RouterError::Config(m.to_string())
}

impl DyronetConfig {
    /// Read a config; relative paths resolve against its directory (the result holds absolute
    /// paths, so the run directory's copy works from anywhere).
    pub fn read(path: &Path) -> Result<Self, RouterError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| cfg_err(format!("{}: cannot read: {e}", path.display())))?;
        let mut c: Self =
            toml::from_str(&text).map_err(|e| cfg_err(format!("{}: {e}", path.display())))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let dir = if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        };
        let dir = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
        if c.bank.is_relative() {
            c.bank = dir.join(&c.bank);
        }
        if c.data.root.is_relative() {
            c.data.root = dir.join(&c.data.root);
        }
        if let Some(t) = c.distill.teacher.as_mut().filter(|t| t.is_relative()) {
            *t = dir.join(&*t);
        }
        if let Some(t) = c.e2.table.as_mut().filter(|t| t.is_relative()) {
            *t = dir.join(&*t);
        }
        c.validate()
            .map_err(|m| cfg_err(format!("{}: {m}", path.display())))?;
        Ok(c)
    }

    pub fn validate(&self) -> Result<(), String> {
        let t = &self.train;
        if t.phases.is_empty() {
            return Err("train.phases is empty (e.g. [\"router\", \"branch\", \"router\"])".into());
        }
        if t.batch_size == 0 {
            return Err("train.batch_size must be at least 1".into());
        }
        if t.bn != "frozen" && t.bn != "train" {
            return Err(format!("train.bn = {:?}: expected frozen or train", t.bn));
        }
        if (self.e2.target == E2Target::Table) != self.e2.table.is_some() {
            return Err(
                "[e2] target = \"table\" and [e2] table = \"DECISIONS.json\" go together".into(),
            );
        }
        if t.tal != "original" && t.tal != "dyronet-upstream" {
            return Err(format!(
                "train.tal = {:?}: expected original or dyronet-upstream",
                t.tal
            ));
        }
        let positive = |x: f64| x.is_finite() && x > 0.0;
        if !positive(t.lr_per_image) {
            return Err("train.lr_per_image must be a positive number".into());
        }
        if !(t.warmup_epochs.is_finite() && t.warmup_epochs >= 0.0) {
            return Err("train.warmup_epochs must be 0 or more".into());
        }
        if !(0.0..=1.0).contains(&t.min_lr_ratio) {
            return Err("train.min_lr_ratio must lie in [0, 1]".into());
        }
        if !positive(self.e2.tau_s) || !self.e2.fps.is_none_or(positive) {
            return Err("e2.tau_s and e2.fps must be positive".into());
        }
        if self.moe.gate_training != "mixture" {
            return Err(format!(
                "moe.gate_training = {:?}: only \"mixture\" (SPEC §2.3) is implemented",
                self.moe.gate_training
            ));
        }
        if self.moe.gate == MoeGate::Router && t.phases.contains(&Phase::Moe) {
            return Err(
                "train.phases has a \"moe\" phase but moe.gate = \"router\" (the default: the trained \
                 router is the MoE gate, SPEC §2.3): set moe.gate = \"separate\" to train an \
                 independent gate, or drop the phase"
                    .into(),
            );
        }
        if let Some((k, v)) = self.latency_s.iter().find(|(_, v)| !positive(**v)) {
            return Err(format!("latency_s.{k} = {v}: must be positive seconds"));
        }
        Ok(())
    }

    /// The resolved config: what the run directory's `config.toml` keeps and `--print-config`
    /// prints ([`crate::config::resolved_toml`]).
    pub fn to_toml(&self) -> String {
        crate::config::resolved_toml(self)
    }
}

/// The loss of a branch's family (SimOTA + TAL for the streaming families).
pub fn branch_loss_config(family: Family, scale: &str, nc: i64, tal: &str) -> LossConfig {
    if family == Family::Yolox {
        return LossConfig::yolox(nc, true);
    }
    let p = if tal == "dyronet-upstream" {
        TalParams::DYRONET_UPSTREAM
    } else {
        TalParams::original(family.name(), scale).unwrap_or(TalParams::DYRONET_UPSTREAM)
    };
    LossConfig::tal(nc, p)
}

/// Input frame slots a family reads (t plus its history, at least one past slot).
pub fn slots_of(model: &Model) -> usize {
    1 + model.history().max(1)
}

/// Per-sample detection losses of `model` on `batch` (inference mode, no gradient).
pub fn per_sample_losses(
    model: &Model,
    batch: &Batch,
    lc: &LossConfig,
) -> Result<Vec<f32>, RouterError> {
    per_sample_losses_bn(model, batch, lc, E2Bn::Inference)
}

/// Per-sample detection losses of `model` on `batch` without gradient, with BatchNorm as `bn`
/// says (SPEC F14): `Inference` runs the batch in inference mode; `Train` runs each sample alone
/// in training mode (one sample's statistics; the running statistics update, as upstream).
pub fn per_sample_losses_bn(
    model: &Model,
    batch: &Batch,
    lc: &LossConfig,
    bn: E2Bn,
) -> Result<Vec<f32>, RouterError> {
    let out = e2_outputs(model, batch, bn)?;
    let v = tch::no_grad(|| per_sample_sp_losses(&out, &batch.targets, lc))?;
    Ok(v.iter().map(|l| l.double_value(&[]) as f32).collect())
}

/// The head outputs of `model` on `batch` without gradient, BatchNorm as `bn` says (F14).
pub fn e2_outputs(model: &Model, batch: &Batch, bn: E2Bn) -> Result<HeadOutputs, RouterError> {
    let strides = model.head().strides;
    Ok(match bn {
        E2Bn::Inference => {
            let (raw, _) =
                tch::no_grad(|| model.forward_frames(&batch.frames[0], &batch.frames[1..], false));
            HeadOutputs::from_raw(&raw, &strides).map_err(cfg_err)?
        }
        E2Bn::Train => {
            let b = batch.frames[0].size()[0];
            let mut outs = Vec::with_capacity(b as usize);
            for i in 0..b {
                let f: Vec<Tensor> = batch.frames.iter().map(|x| x.narrow(0, i, 1)).collect();
                let (raw, _) = tch::no_grad(|| model.forward_frames(&f[0], &f[1..], true));
                outs.push(HeadOutputs::from_raw(&raw, &strides).map_err(cfg_err)?);
            }
            cat_outputs(outs)
        }
    })
}

/// The frames (indices within a sequence of `n` frames) that a branch's output of frame `t` is
/// paired with in streaming evaluation (SPEC §6.2: each frame takes the latest output finished by
/// its time ii/fps) under the latest-frame scheduler of the simulated regime (§6.3 (2), constant
/// runtime `latency_s`, no skipping), in f64 seconds in the simulator's order.
///
/// Convention: the branch starts frame t as it arrives (at t/fps, idle before) and **keeps
/// running after t**: its output of t finishes at s₀ = t/fps + ℓ; it then takes the latest
/// frame k = ⌊s₀·fps⌋ (frame t + 1 at (t + 1)/fps when that is still t) and finishes it ℓ after
/// starting it, at s₁. The output of t serves the frames with s₀ ≤ ii/fps < s₁. Truncated at the
/// sequence end: frames ii ≥ n do not exist, and with s₁ past the end the output of t serves
/// up to the last frame; an output finishing after the last frame's time serves none (empty).
pub fn streaming_paired_frames(
    t: usize,
    n: usize,
    latency_s: f64,
    fps: f64,
) -> std::ops::Range<usize> {
    let s0 = t as f64 / fps + latency_s;
    let k = (s0 * fps).floor();
    let start = if k <= t as f64 {
        (t + 1) as f64 / fps
    } else {
        s0
    };
    let s1 = start + latency_s;
    let first = (t + 1..n).find(|&ii| s0 <= ii as f64 / fps).unwrap_or(n);
    let end = (first..n).find(|&ii| s1 <= ii as f64 / fps).unwrap_or(n);
    first..end
}

/// The mean of `loss_on(j)` over `frames` (the label frames an output is paired with;
/// [`streaming_paired_frames`]), or +∞ when it serves none: that output is never scored in
/// streaming, so it never wins the E² target (all +∞: the lowest index, as every tie).
pub fn mean_over_paired<E>(
    frames: impl IntoIterator<Item = usize>,
    mut loss_on: impl FnMut(usize) -> Result<f32, E>,
) -> Result<f32, E> {
    let (mut sum, mut n) = (0f64, 0usize);
    for j in frames {
        sum += f64::from(loss_on(j)?);
        n += 1;
    }
    Ok(if n == 0 {
        f32::INFINITY
    } else {
        (sum / n as f64) as f32
    })
}

/// The streaming-aware E² losses of one branch ([`E2Target::StreamingAware`]): per sample b the
/// mean of its SP loss (normalised on the sample alone, with its own current labels for the TAL
/// weights) over the label sets `paired[b]`; +∞ for a sample whose output serves no frame.
pub fn streaming_aware_losses(
    out: &HeadOutputs,
    targets: &Targets,
    paired: &[Vec<Vec<LabelBox>>],
    lc: &LossConfig,
) -> Result<Vec<f32>, RouterError> {
    let mut v = Vec::with_capacity(paired.len());
    for (i, sets) in paired.iter().enumerate() {
        let i = i as i64;
        let sub = HeadOutputs {
            preds: out.preds.narrow(0, i, 1),
            origin_preds: out.origin_preds.narrow(0, i, 1),
            grid: out.grid.shallow_clone(),
            strides: out.strides.shallow_clone(),
        };
        let current = targets.current.as_ref().map(|c| c.narrow(0, i, 1));
        v.push(mean_over_paired(0..sets.len(), |j| {
            let t = Targets {
                future: label_tensor(std::iter::once(sets[j].as_slice())),
                current: current.as_ref().map(Tensor::shallow_clone),
            };
            let l = tch::no_grad(|| detection_loss(&sub, &t, lc)).map_err(cfg_err)?;
            Ok::<f32, RouterError>(l.values().total as f32)
        })?);
    }
    Ok(v)
}

/// Head outputs of single samples (or sub-batches) stacked in order along the batch.
pub fn cat_outputs(outs: Vec<HeadOutputs>) -> HeadOutputs {
    let preds: Vec<&Tensor> = outs.iter().map(|o| &o.preds).collect();
    let origin: Vec<&Tensor> = outs.iter().map(|o| &o.origin_preds).collect();
    HeadOutputs {
        preds: Tensor::cat(&preds, 0),
        origin_preds: Tensor::cat(&origin, 0),
        grid: outs[0].grid.shallow_clone(),
        strides: outs[0].strides.shallow_clone(),
    }
}

/// Per-sample SP losses (each sample's own foreground normalisation, SPEC §4.5 on one image),
/// differentiable.
pub fn per_sample_sp_losses(
    out: &HeadOutputs,
    targets: &Targets,
    lc: &LossConfig,
) -> Result<Vec<Tensor>, RouterError> {
    per_sample_sp_losses_distill(out, targets, lc, None)
}

/// The teacher's outputs on a batch and the branch's hint factor (SPEC §4.6).
#[derive(Debug, Clone, Copy)]
pub struct DistillInputs<'a> {
    pub teacher: &'a HeadOutputs,
    pub factor: f64,
}

fn sample_of(out: &HeadOutputs, i: i64) -> HeadOutputs {
    HeadOutputs {
        preds: out.preds.narrow(0, i, 1),
        origin_preds: out.origin_preds.narrow(0, i, 1),
        grid: out.grid.shallow_clone(),
        strides: out.strides.shallow_clone(),
    }
}

/// The SP loss of `out` on `targets`: the detection loss (§4.5), plus for a distilling DAMO
/// branch the §4.6 terms on the detection loss's foreground and TAL weights.
fn sp_total(
    out: &HeadOutputs,
    targets: &Targets,
    lc: &LossConfig,
    distill: Option<(&HeadOutputs, f64)>,
) -> Result<Tensor, RouterError> {
    let det = detection_loss(out, targets, lc).map_err(cfg_err)?;
    Ok(match distill {
        Some((teacher, f)) => {
            let d = crate::distill::distillation_loss(out, teacher, &det, f).map_err(cfg_err)?;
            &det.total + d.total
        }
        None => det.total,
    })
}

/// [`per_sample_sp_losses`] with DAMO-StreamNet's distillation terms when `distill` is given.
pub fn per_sample_sp_losses_distill(
    out: &HeadOutputs,
    targets: &Targets,
    lc: &LossConfig,
    distill: Option<DistillInputs<'_>>,
) -> Result<Vec<Tensor>, RouterError> {
    let b = out.preds.size()[0];
    let mut v = Vec::with_capacity(b as usize);
    for i in 0..b {
        let t = Targets {
            future: targets.future.narrow(0, i, 1),
            current: targets.current.as_ref().map(|c| c.narrow(0, i, 1)),
        };
        let teacher = distill.map(|d| (sample_of(d.teacher, i), d.factor));
        v.push(sp_total(
            &sample_of(out, i),
            &t,
            lc,
            teacher.as_ref().map(|(h, f)| (h, *f)),
        )?);
    }
    Ok(v)
}

/// The branch-epoch SP loss of a batch under `norm`: the mean of the per-sample losses
/// ([`SpNorm::PerSample`], SPEC §2.3) or one loss over the whole batch ([`SpNorm::SubBatch`]).
pub fn sp_loss(
    out: &HeadOutputs,
    targets: &Targets,
    lc: &LossConfig,
    norm: SpNorm,
) -> Result<Tensor, RouterError> {
    sp_loss_distill(out, targets, lc, norm, None)
}

/// [`sp_loss`] with DAMO-StreamNet's distillation terms when `distill` is given.
pub fn sp_loss_distill(
    out: &HeadOutputs,
    targets: &Targets,
    lc: &LossConfig,
    norm: SpNorm,
    distill: Option<DistillInputs<'_>>,
) -> Result<Tensor, RouterError> {
    match norm {
        SpNorm::PerSample => {
            let v = per_sample_sp_losses_distill(out, targets, lc, distill)?;
            Ok(Tensor::stack(&v, 0).mean(Kind::Float))
        }
        SpNorm::SubBatch => sp_total(out, targets, lc, distill.map(|d| (d.teacher, d.factor))),
    }
}

/// The training form of [`moe_combine`](dyronet_router::moe::moe_combine) on head outputs of a
/// batch (SPEC §2.3): the decoded boxes and the sigmoid objectness and class scores mixed by the
/// weights, as the inference mixes them; then, by `mixture`, the raw regression (the L1 input)
/// recovered from the mixed boxes ([`MoeMixture::Inverse`]) or mixed linearly
/// ([`MoeMixture::LinearRaw`]), and the mixed scores turned back into logits after the clamp of
/// the variant. `w` is `[B, K]` (with grad).
pub fn moe_mix_heads(outs: &[HeadOutputs], w: &Tensor, mixture: MoeMixture) -> HeadOutputs {
    let mut boxes: Option<Tensor> = None;
    let mut probs: Option<Tensor> = None;
    let mut origin: Option<Tensor> = None;
    for (k, o) in outs.iter().enumerate() {
        let wk = w.narrow(1, k as i64, 1).unsqueeze(2);
        let b = o.preds.narrow(2, 0, 4) * &wk;
        let p = o.preds.narrow(2, 4, o.preds.size()[2] - 4).sigmoid() * &wk;
        let r = &o.origin_preds * &wk;
        boxes = Some(boxes.map_or(b.shallow_clone(), |a| a + &b));
        probs = Some(probs.map_or(p.shallow_clone(), |a| a + &p));
        origin = Some(origin.map_or(r.shallow_clone(), |a| a + &r));
    }
    let empty = || Tensor::zeros([0], (Kind::Float, w.device()));
    let boxes = boxes.unwrap_or_else(empty);
    let (grid, strides) = (
        outs[0].grid.shallow_clone(),
        outs[0].strides.shallow_clone(),
    );
    let (eps, origin) = match mixture {
        MoeMixture::Inverse => {
            // The inverse of the decode of `HeadOutputs::from_raw`: xy = (raw + grid)·s,
            // wh = exp(raw)·s.
            let s = strides.view([1, -1, 1]);
            let xy = boxes.narrow(2, 0, 2) / &s - grid.unsqueeze(0);
            let wh = (boxes.narrow(2, 2, 2) / &s).log();
            (MOE_P_CLAMP, Tensor::cat(&[xy, wh], 2))
        }
        MoeMixture::LinearRaw => (MOE_P_CLAMP_LINEAR_RAW, origin.unwrap_or_else(empty)),
    };
    let p = probs.unwrap_or_else(empty);
    let p = p.clamp(eps, 1.0 - eps);
    let logits = p.log() - (p.ones_like() - &p).log();
    HeadOutputs {
        preds: Tensor::cat(&[boxes, logits], 2),
        origin_preds: origin,
        grid,
        strides,
    }
}

/// Median wall seconds of `repeats` synchronised forwards of one sample at `input` (after two
/// warm-up runs). On the CPU every op is synchronous; on CUDA the device is synchronised.
pub fn measure_latency(
    det: &dyronet_detectors::zoo::Detector,
    input: (usize, usize),
    repeats: usize,
    warmup: usize,
    what: LatencyForward,
) -> Result<f64, RouterError> {
    match what {
        LatencyForward::Runtime => {
            let opts = dyronet_runtime::profiler::ProfileOptions {
                runs: repeats.max(1),
                warmup,
                threads: tch::get_num_threads(),
                ..Default::default()
            };
            let b = dyronet_runtime::profiler::ProfiledBranch {
                name: "branch",
                det,
                size: input,
            };
            let p = dyronet_runtime::profiler::profile(
                &[b],
                None,
                dyronet_router::RouterConfig::new(2),
                &opts,
                &mut |_| {},
            )
            .map_err(|e| cfg_err(e.to_string()))?;
            let e = p.branch("branch").map_err(|e| cfg_err(e.to_string()))?;
            Ok(e.forward.median_s + e.postprocess.median_s)
        }
        LatencyForward::Offline => {
            let model = &det.model;
            let (h, w) = (input.0 as i64, input.1 as i64);
            let x = Tensor::full([1, 3, h, w], 114.0, (Kind::Float, det.vs.device()));
            let past: Vec<Tensor> = (0..model.history()).map(|_| x.shallow_clone()).collect();
            let mut times = Vec::with_capacity(repeats.max(1));
            for r in 0..repeats.max(1) + warmup {
                let t0 = Instant::now();
                let _ = tch::no_grad(|| model.forward_frames(&x, &past, false).1.sum(Kind::Float));
                if let Device::Cuda(i) = det.vs.device() {
                    tch::Cuda::synchronize(i as i64);
                }
                if r >= warmup {
                    times.push(t0.elapsed().as_secs_f64());
                }
            }
            times.sort_by(f64::total_cmp);
            Ok(times[times.len() / 2])
        }
    }
}

/// What the caller sees while a run goes on.
pub trait DyronetObserver {
    fn message(&mut self, _m: &str) {}
    fn epoch(&mut self, _epoch: usize, _phase: Phase, _summary: &serde_json::Value) {}
    /// Iteration `iter` (1-based) of `per_epoch` in `epoch` is done; `loss` is its loss.
    fn iteration(
        &mut self,
        _epoch: usize,
        _phase: Phase,
        _iter: usize,
        _per_epoch: usize,
        _loss: f64,
    ) {
    }
}

/// An observer that ignores everything.
#[derive(Debug)]
pub struct Quiet;
impl DyronetObserver for Quiet {}

/// The end of a run.
#[derive(Debug, Clone, Serialize)]
pub struct DyronetSummary {
    pub epochs: usize,
    pub latency_s: Vec<f64>,
    pub selection: Vec<serde_json::Value>,
}

/// Everything a run trains, built from the config.
pub struct Trainee {
    pub bank: Bank,
    pub gate_vs: nn::VarStore,
    pub gate: SpeedRouter,
    pub router_sgd: Sgd,
    pub gate_sgd: Sgd,
    pub branch_sgd: Vec<Sgd>,
    pub loss_cfg: Vec<LossConfig>,
    /// The EMA of each branch (`train.ema`; empty when off): what trains and the BatchNorm
    /// running statistics (F10), updated after every branch step.
    pub ema: Vec<Ema>,
    /// The learning rate of the next step under the schedule (set by [`train`] before every
    /// step; the base lr after [`Trainee::new`]; `schedule = "constant"` uses its own lrs).
    pub lr: f64,
    /// DAMO-StreamNet's distillation teacher (SPEC §4.6), when `[distill]` found one.
    pub teacher: Option<Teacher>,
    /// Per branch: the hint factor of its distillation, `None` where it does not distil.
    pub distill_factor: Vec<Option<f64>>,
}

/// The frozen StreamYOLO-L "still" teacher of DAMO-StreamNet branches.
pub struct Teacher {
    pub model: dyronet_detectors::streamyolo::StreamYolo,
    pub vs: nn::VarStore,
    /// Where it came from (a file, or a branch's checkpoint).
    pub source: String,
}

impl std::fmt::Debug for Teacher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Teacher({})", self.source)
    }
}

/// The teacher in checkpoint `ck` (`origin` names it): its `backbone_t.*` / `head_t.*` keys, or
/// the whole checkpoint when it is a plain StreamYOLO one.
pub fn teacher_from_checkpoint(
    ck: &dyronet_ckpt::Checkpoint,
    origin: &str,
    device: Device,
) -> Result<Option<Teacher>, RouterError> {
    use dyronet_detectors::zoo::ModelSpec;
    let err = |e: &dyronet_detectors::DetectorError| cfg_err(format!("teacher {origin}: {e}"));
    let (_, embedded) = dyronet_detectors::damo::split_teacher(ck);
    let (model, mut vs) = if embedded.is_some() {
        let (m, _, vs) =
            dyronet_detectors::teacher::load_teacher(ck, device).map_err(|e| err(&e))?;
        (m, vs)
    } else {
        let spec = ModelSpec::from_checkpoint(ck).map_err(|e| err(&e))?;
        if spec.family != Family::StreamYolo {
            return Ok(None);
        }
        let mut vs = nn::VarStore::new(device);
        let m = dyronet_detectors::streamyolo::StreamYolo::new(
            &vs.root(),
            spec.scale,
            spec.num_classes,
        );
        dyronet_nn::load_checkpoint(&mut vs, ck, true)
            .map_err(|e| cfg_err(format!("teacher {origin}: {e}")))?;
        (m, vs)
    };
    vs.freeze();
    Ok(Some(Teacher {
        model,
        vs,
        source: origin.to_string(),
    }))
}

/// The teacher and per-branch factors `[distill]` asks for: from `teacher`, else from the first
/// DAMO branch checkpoint that embeds one.
fn distillation_setup(
    cfg: &DyronetConfig,
    file: &BankFile,
    dir: &Path,
    bank: &Bank,
    device: Device,
) -> Result<(Option<Teacher>, Vec<Option<f64>>), RouterError> {
    let damo: Vec<bool> = bank
        .branches
        .iter()
        .map(|b| b.detector.spec.family == Family::DamoStreamNet)
        .collect();
    let none = vec![None; damo.len()];
    if cfg.distill.mode == DistillMode::Off || !damo.contains(&true) {
        return Ok((None, none));
    }
    let read = |p: &Path| {
        dyronet_ckpt::read(p).map_err(|e| cfg_err(format!("teacher {}: {e}", p.display())))
    };
    let mut teacher = None;
    if let Some(p) = &cfg.distill.teacher {
        teacher = teacher_from_checkpoint(&read(p)?, &p.display().to_string(), device)?;
        if teacher.is_none() {
            return Err(cfg_err(format!(
                "[distill] teacher {}: not a StreamYOLO checkpoint and no backbone_t.* / head_t.* keys",
                p.display()
            )));
        }
    } else {
        for (entry, _) in file.branch.iter().zip(&damo).filter(|(_, d)| **d) {
            let Some(w) = entry.weights.as_ref().or(file.checkpoint.as_ref()) else {
                continue;
            };
            let p = if w.is_relative() {
                dir.join(w)
            } else {
                w.clone()
            };
            let ck = read(&p)?;
            if dyronet_detectors::damo::split_teacher(&ck).1.is_some() {
                teacher = teacher_from_checkpoint(&ck, &p.display().to_string(), device)?;
                break;
            }
        }
    }
    if teacher.is_none() {
        if cfg.distill.mode == DistillMode::Require {
            return Err(cfg_err(
                "[distill] mode = \"require\": no teacher (give [distill] teacher = \"streamyolo_l_still.pth\", or DAMO checkpoints with backbone_t.* / head_t.*)",
            ));
        }
        return Ok((None, none));
    }
    let factors = bank
        .branches
        .iter()
        .zip(&damo)
        .map(|(b, &d)| {
            d.then(|| {
                cfg.distill.factor.unwrap_or_else(|| {
                    crate::distill::hint_factor(b.detector.spec.scale).unwrap_or(0.2)
                })
            })
        })
        .collect();
    Ok((teacher, factors))
}

impl std::fmt::Debug for Trainee {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Trainee(K = {})", self.bank.k())
    }
}

impl Trainee {
    /// Load the bank (branches LoRA-wrapped, unmerged, only the adapters and the biases of
    /// `lora_bias` trainable, unless `finetune = "full"`), a fresh router when the bank has none, the MoE gate and one optimiser
    /// per trained module, built after the wrapping (SPEC F2).
    pub fn new(cfg: &DyronetConfig) -> Result<Self, RouterError> {
        Self::new_on(cfg, Device::Cpu)
    }

    /// [`Trainee::new`] with every network (branches, router, gate) on `device`.
    pub fn new_on(cfg: &DyronetConfig, device: Device) -> Result<Self, RouterError> {
        let mut file = BankFile::read(&cfg.bank)?;
        if cfg.train.finetune == Finetune::Lora {
            for b in &mut file.branch {
                if b.lora.is_none() {
                    b.lora = Some(LoraSection {
                        rank: cfg.train.lora_rank,
                        alpha: cfg.train.lora_alpha,
                        weights: None,
                    });
                }
            }
        }
        let dir = cfg.bank.parent().unwrap_or(Path::new("."));
        let mut bank = Bank::from_config(&file, dir, device)?;
        if bank.router.is_none() {
            let vs = nn::VarStore::new(device);
            let net = SpeedRouter::new(&vs.root(), bank.router_config);
            bank.router = Some(LoadedRouter {
                net,
                vs,
                source: "fresh".into(),
            });
        }
        let gate_vs = nn::VarStore::new(device);
        let gate = SpeedRouter::new(&gate_vs.root(), bank.router_config);
        let sgd_cfg = SgdConfig {
            momentum: cfg.train.momentum,
            nesterov: cfg.train.nesterov,
            weight_decay: cfg.train.weight_decay,
        };
        let mut branch_sgd = Vec::new();
        let mut loss_cfg = Vec::new();
        for b in &bank.branches {
            if let Some(set) = &b.lora {
                set.unmerge();
                if cfg.train.finetune == Finetune::Lora {
                    set.mark_only_lora_trainable(&b.detector.vs, cfg.train.lora_bias.lora_bias());
                }
            }
            branch_sgd.push(Sgd::new(&b.detector.vs, sgd_cfg));
            loss_cfg.push(branch_loss_config(
                b.detector.spec.family,
                &scale_label(b.detector.spec.scale),
                b.detector.spec.num_classes,
                &cfg.train.tal,
            ));
        }
        let ema = if cfg.train.ema {
            bank.branches
                .iter()
                .map(|b| {
                    let vars = b.detector.vs.variables();
                    Ema::new(&b.detector.vs, |k| {
                        vars[k].requires_grad() || k.contains("running_")
                    })
                })
                .collect()
        } else {
            Vec::new()
        };
        let router_vs = &bank.router.as_ref().ok_or_else(|| cfg_err("no router"))?.vs;
        let router_sgd = Sgd::new(router_vs, sgd_cfg);
        let gate_sgd = Sgd::new(&gate_vs, sgd_cfg);
        let (teacher, distill_factor) = distillation_setup(cfg, &file, dir, &bank, device)?;
        Ok(Self {
            bank,
            gate_vs,
            gate,
            router_sgd,
            gate_sgd,
            branch_sgd,
            loss_cfg,
            ema,
            lr: cfg.train.lr_per_image * cfg.train.batch_size as f64,
            teacher,
            distill_factor,
        })
    }

    /// The teacher's outputs on `batch` when branch `br` distils (SPEC §4.6), with its factor.
    pub fn teacher_outputs(
        &self,
        br: usize,
        batch: &Batch,
    ) -> Result<Option<(HeadOutputs, f64)>, RouterError> {
        let (Some(f), Some(t)) = (
            self.distill_factor.get(br).copied().flatten(),
            &self.teacher,
        ) else {
            return Ok(None);
        };
        let frame = batch.teacher_frame.as_ref().ok_or_else(|| {
            cfg_err(format!(
                "branch {br} distils but its batch has no teacher frame"
            ))
        })?;
        let out = crate::distill::teacher_outputs(&t.model, frame).map_err(cfg_err)?;
        Ok(Some((out, f)))
    }

    fn router(&self) -> Result<&LoadedRouter, RouterError> {
        self.bank
            .router
            .as_ref()
            .ok_or_else(|| cfg_err("no router"))
    }

    /// Every (prefix, VarStore) of the snapshot.
    fn stores(&self) -> Result<Vec<(String, &nn::VarStore)>, RouterError> {
        let mut v = vec![
            ("router".to_string(), &self.router()?.vs),
            ("gate".to_string(), &self.gate_vs),
        ];
        for (i, b) in self.bank.branches.iter().enumerate() {
            v.push((format!("branch{i}"), &b.detector.vs));
        }
        Ok(v)
    }

    fn optims(&mut self) -> Vec<(String, &mut Sgd)> {
        let mut v = vec![
            ("router".to_string(), &mut self.router_sgd),
            ("gate".to_string(), &mut self.gate_sgd),
        ];
        for (i, s) in self.branch_sgd.iter_mut().enumerate() {
            v.push((format!("branch{i}"), s));
        }
        v
    }

    /// Write the snapshot atomically.
    pub fn save(&mut self, path: &Path, epoch: usize) -> Result<(), RouterError> {
        let mut tensors = Vec::new();
        for (p, vs) in self.stores()? {
            let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
            vars.sort_by(|a, b| a.0.cmp(&b.0));
            for (k, t) in vars {
                tensors.push((format!("model/{p}/{k}"), from_tensor(&t)));
            }
        }
        for (p, s) in self.optims() {
            for (k, t) in s.state() {
                tensors.push((format!("optim/{p}/{k}"), from_tensor(&t)));
            }
        }
        let mut meta = BTreeMap::new();
        for (i, e) in self.ema.iter().enumerate() {
            for (k, t) in e.state() {
                tensors.push((format!("ema/branch{i}/{k}"), from_tensor(t)));
            }
            meta.insert(format!("ema_updates/branch{i}"), e.updates.to_string());
        }
        meta.insert("format".into(), "dyronet-dyronet-state/1".into());
        meta.insert("epochs_done".into(), epoch.to_string());
        dyronet_ckpt::write_safetensors(path, &tensors, &meta)?;
        Ok(())
    }

    /// Restore a snapshot; returns the number of completed epochs.
    pub fn restore(&mut self, path: &Path) -> Result<usize, RouterError> {
        let ck = dyronet_ckpt::read(path)?;
        if ck.meta.get("format").map(String::as_str) != Some("dyronet-dyronet-state/1") {
            return Err(cfg_err(format!(
                "{}: not a dyronet DyRoNet-training snapshot",
                path.display()
            )));
        }
        let mut model: BTreeMap<String, BTreeMap<String, Tensor>> = BTreeMap::new();
        let mut optim: BTreeMap<String, Vec<(String, Tensor)>> = BTreeMap::new();
        let mut ema: BTreeMap<String, Vec<(String, Tensor)>> = BTreeMap::new();
        for (k, t) in &ck.tensors {
            let (kind, rest) = k.split_once('/').unwrap_or(("", k));
            let (p, name) = rest.split_once('/').unwrap_or(("", rest));
            match kind {
                "model" => {
                    model
                        .entry(p.into())
                        .or_default()
                        .insert(name.into(), to_tensor(t));
                }
                "optim" => optim
                    .entry(p.into())
                    .or_default()
                    .push((name.into(), to_tensor(t))),
                "ema" => ema
                    .entry(p.into())
                    .or_default()
                    .push((name.into(), to_tensor(t))),
                _ => return Err(cfg_err(format!("{}: unexpected entry {k}", path.display()))),
            }
        }
        for (p, vs) in self.stores()? {
            let saved = model.remove(&p).unwrap_or_default();
            let vars = vs.variables();
            if vars.len() != saved.len() {
                return Err(cfg_err(format!(
                    "{}: {p} has {} tensors, the model {}",
                    path.display(),
                    saved.len(),
                    vars.len()
                )));
            }
            tch::no_grad(|| -> Result<(), RouterError> {
                for (k, v) in vars {
                    let t = saved
                        .get(&k)
                        .ok_or_else(|| cfg_err(format!("{}: {p} lacks {k}", path.display())))?;
                    let mut v = v;
                    v.copy_(t);
                }
                Ok(())
            })?;
        }
        for (p, s) in self.optims() {
            s.load_state(optim.remove(&p).unwrap_or_default())
                .map_err(cfg_err)?;
        }
        for (i, e) in self.ema.iter_mut().enumerate() {
            let p = format!("branch{i}");
            let updates = ck
                .meta
                .get(&format!("ema_updates/{p}"))
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| {
                    cfg_err(format!(
                        "{}: no EMA of {p} (train.ema = false resumes a run without one)",
                        path.display()
                    ))
                })?;
            let saved = ema.remove(&p).unwrap_or_default();
            if saved.len() != e.state().len() {
                return Err(cfg_err(format!(
                    "{}: EMA of {p} has {} tensors, the run {}",
                    path.display(),
                    saved.len(),
                    e.state().len()
                )));
            }
            e.load_state(saved, updates).map_err(cfg_err)?;
        }
        ck.meta
            .get("epochs_done")
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| cfg_err(format!("{}: no epochs_done", path.display())))
    }
}

/// The samples of every branch by image position (`[plain, flipped]`), the labels of every
/// position, and the data.
pub struct TrainData<'f> {
    pub frames: &'f FrameSet,
    pub samples: Vec<Vec<[Sample; 2]>>,
    pub labels: Vec<Vec<LabelBox>>,
    pub slots: Vec<usize>,
    /// Which frame is I_{t−1} of the router input (set from `data.router_prev` by [`train`]).
    pub router_prev: RouterPrev,
    /// The frame rate of the annotations (set by [`train`]; 30 by default); `e2.fps` overrides.
    pub fps: f64,
    /// Multi-scale training (SPEC §5.7): the size this iteration trains at, when it is not the
    /// frames' input size. Frames (branch inputs and the router's ΔI) are resized to it, labels
    /// scaled with them.
    pub size: Option<(usize, usize)>,
    /// `[e2] target = "table"`: the branch to imitate per position (positions the table lists).
    pub decisions: Option<BTreeMap<usize, usize>>,
    /// Where each branch's batches go (its weights' device) and where the router's frames go.
    pub branch_devices: Vec<Device>,
    pub router_device: Device,
}

impl std::fmt::Debug for TrainData<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "TrainData({} frames)", self.frames.len())
    }
}

impl<'f> TrainData<'f> {
    pub fn new(frames: &'f FrameSet, bank: &Bank) -> Result<Self, RouterError> {
        let mut samples = Vec::new();
        let mut slots = Vec::new();
        let mut labels = Vec::new();
        for (k, b) in bank.branches.iter().enumerate() {
            let opts = SampleOptions {
                kind: sample_kind(b.detector.spec.family),
                past_frames: b.detector.history().max(1),
                stride: 1,
                input_hw: frames.input,
                flip_mode: FlipMode::Consistent,
            };
            let sb = SampleBuilder::new(&frames.gt, opts).map_err(|e| cfg_err(e.to_string()))?;
            samples.push(
                (0..sb.len())
                    .map(|i| [sb.sample(i, false), sb.sample(i, true)])
                    .collect(),
            );
            if k == 0 {
                labels = (0..sb.len()).map(|i| sb.labels(i)).collect();
            }
            slots.push(slots_of(&b.detector.model));
        }
        if frames.is_empty() {
            return Err(cfg_err("the training split has no frames"));
        }
        Ok(Self {
            frames,
            samples,
            labels,
            slots,
            router_prev: RouterPrev::default(),
            fps: 30.0,
            size: None,
            decisions: None,
            branch_devices: bank
                .branches
                .iter()
                .map(|b| b.detector.vs.device())
                .collect(),
            router_device: bank.home_device(),
        })
    }

    /// The same data with the annotations' frame rate `fps`.
    pub fn with_fps(mut self, fps: f64) -> Self {
        self.fps = fps;
        self
    }

    /// The sequence of position `i` as (its first position, its number of frames): the run of
    /// consecutive positions with the same `sid` and consecutive `fid`s.
    pub fn sequence_of(&self, i: usize) -> (usize, usize) {
        let im = &self.frames.gt.images;
        let next =
            |j: usize| im[j + 1].sid == im[j].sid && im[j + 1].fid == im[j].fid.map(|f| f + 1);
        let mut a = i;
        while a > 0 && next(a - 1) {
            a -= 1;
        }
        let mut b = i;
        while b + 1 < im.len() && next(b) {
            b += 1;
        }
        (a, b - a + 1)
    }

    /// Labels of position `j` as a sample's label set: mirrored at the width of position `i`'s
    /// resized frame when `flip`, then the sample builder's filter `min(w, h) > 1` (SPEC §5.5).
    /// At a multi-scale size the boxes are scaled with the frame after the filter (the filter
    /// is the sample builder's, at the input size).
    pub fn label_set(&self, i: usize, j: usize, flip: bool) -> Vec<LabelBox> {
        let width = self.frames.resized_w[i] as f64;
        let (sy, sx) = match self.size {
            Some((h, w)) => (
                h as f64 / self.frames.input.0 as f64,
                w as f64 / self.frames.input.1 as f64,
            ),
            None => (1.0, 1.0),
        };
        self.labels[j]
            .iter()
            .map(|b| {
                let mut b = *b;
                if flip {
                    (b.x1, b.x2) = (width - b.x2, width - b.x1);
                }
                b
            })
            .filter(|b| (b.x2 - b.x1).min(b.y2 - b.y1) > 1.0)
            .map(|mut b| {
                (b.x1, b.x2, b.y1, b.y2) = (b.x1 * sx, b.x2 * sx, b.y1 * sy, b.y2 * sy);
                b
            })
            .collect()
    }

    /// Label rows `[B, M, 5]` at the input size, scaled to this iteration's size.
    pub fn fit_labels(&self, labels: Tensor) -> Tensor {
        match self.size {
            Some(to) => multiscale::scale_labels(&labels, self.frames.input, to),
            None => labels,
        }
    }

    /// Frames `[B, 3, H, W]` at the input size, resized to this iteration's size.
    pub fn fit_frames(&self, x: Tensor) -> Tensor {
        match self.size {
            Some(to) => multiscale::resize(&x, to),
            None => x,
        }
    }

    /// The same data with I_{t−1} of the router input chosen by `rule`.
    pub fn with_router_prev(mut self, rule: RouterPrev) -> Self {
        self.router_prev = rule;
        self
    }

    /// The position of I_{t−1} of the router input of position `i` (see [`RouterPrev`]).
    pub fn router_prev_position(&self, i: usize) -> usize {
        match self.router_prev {
            // Every branch's builder applies the same edge rule (SPEC §5.5) with stride 1, so the
            // first history slot of branch 0's sample is the frame every branch's history uses.
            RouterPrev::SampleHistory => self.samples[0][i][0].frames.get(1).copied().unwrap_or(i),
            RouterPrev::PreviousFrame => prev_position(self.frames, i),
        }
    }

    pub fn batch(&self, k: usize, items: &[(usize, bool)]) -> Batch {
        let chosen: Vec<&Sample> = items
            .iter()
            .map(|&(i, f)| &self.samples[k][i][usize::from(f)])
            .collect();
        let b = make_batch(self.frames, &chosen, self.slots[k]).to_device(self.branch_devices[k]);
        if self.size.is_none() {
            return b;
        }
        Batch {
            frames: b.frames.into_iter().map(|x| self.fit_frames(x)).collect(),
            teacher_frame: b.teacher_frame.map(|x| self.fit_frames(x)),
            targets: Targets {
                future: self.fit_labels(b.targets.future),
                current: b.targets.current.map(|c| self.fit_labels(c)),
            },
        }
    }

    /// The position `offset` frames after `i` within its sequence (clamped to its last frame).
    pub fn ahead(&self, i: usize, offset: usize) -> usize {
        let gt = &self.frames.gt;
        let sid = gt.images[i].sid;
        let mut j = i;
        while j - i < offset && j + 1 < gt.images.len() && gt.images[j + 1].sid == sid {
            if gt.images[j + 1].fid != gt.images[j].fid.map(|f| f + 1) {
                break;
            }
            j += 1;
        }
        j
    }

    /// Router inputs of the items for a router reading `input`: frame t `[B, 3, H, W]` and the
    /// earlier frames, most recent first — for diff / concat / frame the one frame
    /// [`TrainData::router_prev_position`] names, for diff-stack:N the true previous frames
    /// t−1 … t−N (clamped to the sequence's first frame), as the runtime feeds them.
    pub fn router_inputs(
        &self,
        items: &[(usize, bool)],
        input: dyronet_router::RouterInput,
    ) -> (Tensor, Vec<Tensor>) {
        if !input.camera_history() {
            let (cur, prev) = self.router_frames(items);
            return (cur, vec![prev]);
        }
        let d = self.router_device;
        let mut at: Vec<(usize, bool)> = items.to_vec();
        let cur = self.fit_frames(self.frames.stack(&at).to_device(d));
        let mut refs = Vec::with_capacity(input.history());
        for _ in 0..input.history() {
            for p in &mut at {
                p.0 = prev_position(self.frames, p.0);
            }
            refs.push(self.fit_frames(self.frames.stack(&at).to_device(d)));
        }
        (cur, refs)
    }

    /// Router inputs of the items: frames t and t−1 `[B, 3, H, W]` each (t−1 by
    /// [`TrainData::router_prev_position`]).
    pub fn router_frames(&self, items: &[(usize, bool)]) -> (Tensor, Tensor) {
        let cur: Vec<(usize, bool)> = items.to_vec();
        let prev: Vec<(usize, bool)> = items
            .iter()
            .map(|&(i, f)| (self.router_prev_position(i), f))
            .collect();
        let d = self.router_device;
        (
            self.fit_frames(self.frames.stack(&cur).to_device(d)),
            self.fit_frames(self.frames.stack(&prev).to_device(d)),
        )
    }
}

/// The E² losses of branch `br` on `items` (the target `cfg.e2.target` defines) and the seconds
/// the forward and the losses took (the batch's construction not included).
fn e2_branch_losses(
    t: &Trainee,
    data: &TrainData<'_>,
    items: &[(usize, bool)],
    br: usize,
    cfg: &DyronetConfig,
    latency: &[f64],
    fps: f64,
) -> Result<(Vec<f32>, f64), RouterError> {
    let mut batch = data.batch(br, items);
    let model = &t.bank.branches[br].detector.model;
    if cfg.e2.target == E2Target::StreamingAware {
        let paired: Vec<Vec<Vec<LabelBox>>> = items
            .iter()
            .map(|&(i, f)| {
                let (first, n) = data.sequence_of(i);
                streaming_paired_frames(i - first, n, latency[br], fps)
                    .map(|j| data.label_set(i, first + j, f))
                    .collect()
            })
            .collect();
        let t0 = Instant::now();
        let out = e2_outputs(model, &batch, cfg.e2.bn)?;
        let l = streaming_aware_losses(&out, &batch.targets, &paired, &t.loss_cfg[br])?;
        return Ok((l, t0.elapsed().as_secs_f64()));
    }
    if cfg.e2.target == E2Target::StreamingOffset {
        let off = e2::streaming_offset(latency[br], fps).max(1);
        let future: Vec<&[LabelBox]> = items
            .iter()
            .map(|&(i, _)| data.labels[data.ahead(i, off)].as_slice())
            .collect();
        batch.targets.future = data
            .fit_labels(label_tensor(future.into_iter()))
            .to_device(data.branch_devices[br]);
    }
    let t0 = Instant::now();
    let teacher = t.teacher_outputs(br, &batch)?;
    let l = match &teacher {
        // DAMO with its teacher: the SP loss includes the §4.6 terms (upstream's T[b, N] also
        // includes the teacher's forward).
        Some((h, f)) => {
            let out = e2_outputs(model, &batch, cfg.e2.bn)?;
            let d = DistillInputs {
                teacher: h,
                factor: *f,
            };
            let v = tch::no_grad(|| {
                per_sample_sp_losses_distill(&out, &batch.targets, &t.loss_cfg[br], Some(d))
            })?;
            v.iter().map(|l| l.double_value(&[]) as f32).collect()
        }
        None => per_sample_losses_bn(model, &batch, &t.loss_cfg[br], cfg.e2.bn)?,
    };
    Ok((l, t0.elapsed().as_secs_f64()))
}

/// A `[B][K]` matrix of per-sample, per-branch values.
pub type E2Matrix = Vec<Vec<f32>>;

/// The E² loss matrix `[B][K]` of `items` (the target `cfg.e2.target` defines) and, with
/// `e2.time = "wallclock-unsynced"`, upstream's time matrix T[b, N]: each sample alone through
/// each branch, its own unsynchronised wall-clock seconds of forward + loss (zeros otherwise).
pub fn e2_losses(
    t: &Trainee,
    data: &TrainData<'_>,
    items: &[(usize, bool)],
    cfg: &DyronetConfig,
    latency: &[f64],
) -> Result<(E2Matrix, E2Matrix), RouterError> {
    let k = t.bank.k();
    let b = items.len();
    let mut loss = vec![vec![0f32; k]; b];
    let mut wall = vec![vec![0f32; k]; b];
    let fps = cfg.e2.fps.unwrap_or(data.fps);
    for br in 0..k {
        if cfg.e2.time == E2Time::WallclockUnsynced {
            // Upstream's T[b, N]: each sample alone, its own unsynchronised wall-clock time of
            // forward + loss (SimOTA included).
            for s in 0..b {
                let (l, secs) = e2_branch_losses(t, data, &items[s..=s], br, cfg, latency, fps)?;
                loss[s][br] = l[0];
                wall[s][br] = secs as f32;
            }
        } else {
            let (l, _) = e2_branch_losses(t, data, items, br, cfg, latency, fps)?;
            for s in 0..b {
                loss[s][br] = l[s];
            }
        }
    }
    Ok((loss, wall))
}

/// One router step (branches frozen): returns (E² loss, the targets, the router's choices).
pub fn router_step(
    t: &mut Trainee,
    data: &TrainData<'_>,
    items: &[(usize, bool)],
    cfg: &DyronetConfig,
    latency: &[f64],
) -> Result<(f64, Vec<usize>, Vec<usize>), RouterError> {
    let b = items.len();
    let index: Vec<usize> = if cfg.e2.target == E2Target::Table {
        let d = data
            .decisions
            .as_ref()
            .ok_or_else(|| cfg_err("[e2] target = \"table\" without decisions"))?;
        items
            .iter()
            .map(|&(i, _)| {
                d.get(&i).copied().ok_or_else(|| {
                    cfg_err(format!(
                        "the decision table lists no branch for position {i}"
                    ))
                })
            })
            .collect::<Result<_, _>>()?
    } else {
        let (loss, wall) = e2_losses(t, data, items, cfg, latency)?;
        let time = match cfg.e2.time {
            E2Time::Table => e2::time_matrix_from_table(latency, b),
            E2Time::WallclockUnsynced => wall,
        };
        match cfg.e2.target {
            // No second latency weight: the latency enters through the pairing.
            E2Target::StreamingAware => e2::streaming_aware_targets(&loss, latency, None)?.index,
            _ => e2::targets(&loss, &time, cfg.e2.tau_s)?.index,
        }
    };
    let r = t.router()?;
    let (cur, refs) = data.router_inputs(items, r.net.config.input);
    let refs: Vec<Tensor> = refs.iter().map(|x| r.net.resize(x)).collect();
    let out = r.net.forward_history(&r.net.resize(&cur), &refs);
    let choices = out.argmax();
    let l = e2::loss(&out.logits, &index, cfg.e2.kl)?;
    t.router_sgd.zero_grad();
    l.backward();
    t.router_sgd.step(step_lr(cfg, t.lr, cfg.train.router_lr));
    Ok((l.double_value(&[]), index, choices))
}

/// The lr of a step: the schedule's `scheduled`, or `constant` with `schedule = "constant"`.
fn step_lr(cfg: &DyronetConfig, scheduled: f64, constant: f64) -> f64 {
    match cfg.train.schedule {
        LrPlan::Constant => constant,
        LrPlan::WarmCos | LrPlan::UpstreamConstant => scheduled,
    }
}

/// The schedule of a run of `per_epoch` iterations per epoch (`None` with `schedule = "constant"`).
pub fn lr_schedule(cfg: &DyronetConfig, per_epoch: usize) -> Option<LrSchedule> {
    let kind = match cfg.train.schedule {
        LrPlan::WarmCos => ScheduleKind::WarmCos,
        LrPlan::UpstreamConstant => ScheduleKind::UpstreamConstant,
        LrPlan::Constant => return None,
    };
    Some(LrSchedule {
        kind,
        lr0: cfg.train.lr_per_image * cfg.train.batch_size as f64,
        warmup: (cfg.train.warmup_epochs * per_epoch as f64).round() as u64,
        total: (per_epoch * cfg.train.phases.len()) as u64,
        min_lr_ratio: cfg.train.min_lr_ratio,
    })
}

/// Head outputs of `members` through branch `br` (with gradient), in `members` order: each sample
/// alone or the members as one batch, by `forward`.
fn branch_outputs(
    t: &Trainee,
    data: &TrainData<'_>,
    br: usize,
    members: &[(usize, bool)],
    forward: BranchForward,
    train_bn: bool,
) -> Result<HeadOutputs, RouterError> {
    let model = &t.bank.branches[br].detector.model;
    let strides = model.head().strides;
    let run = |items: &[(usize, bool)]| -> Result<HeadOutputs, RouterError> {
        let batch = data.batch(br, items);
        let (raw, _) = model.forward_frames(&batch.frames[0], &batch.frames[1..], train_bn);
        HeadOutputs::from_raw(&raw, &strides).map_err(cfg_err)
    };
    match forward {
        BranchForward::RoutedBatch => run(members),
        BranchForward::PerSample => {
            let outs = members
                .iter()
                .map(|m| run(std::slice::from_ref(m)))
                .collect::<Result<Vec<_>, _>>()?;
            Ok(cat_outputs(outs))
        }
    }
}

/// One branch step (router frozen): each sample trains its routed branch. With `sp_norm =
/// "per-sample"` the loss is the batch mean of the per-sample SP losses and every routed branch
/// steps on it; with `"sub-batch"` each routed branch steps on the loss of its sub-batch and the
/// mean over those branches is returned. Then the EMA (if on) updates. Returns the loss and the
/// choices.
pub fn branch_step(
    t: &mut Trainee,
    data: &TrainData<'_>,
    items: &[(usize, bool)],
    cfg: &DyronetConfig,
) -> Result<(f64, Vec<usize>), RouterError> {
    let choices = {
        let r = t.router()?;
        let (cur, refs) = data.router_inputs(items, r.net.config.input);
        r.net.route_history(&cur, &refs).0
    };
    let train_bn = cfg.train.bn == "train";
    let lr = step_lr(cfg, t.lr, cfg.train.branch_lr);
    let groups: Vec<Vec<(usize, bool)>> = (0..t.bank.k())
        .map(|br| {
            items
                .iter()
                .zip(&choices)
                .filter(|(_, c)| **c == br)
                .map(|(it, _)| *it)
                .collect()
        })
        .collect();
    let check = |br: usize, v: f64| {
        if v.is_finite() {
            Ok(())
        } else {
            Err(cfg_err(format!("branch {br}: the loss became {v}")))
        }
    };
    let value = match cfg.train.sp_norm {
        SpNorm::PerSample => {
            let mut sum: Option<Tensor> = None;
            for (br, members) in groups.iter().enumerate() {
                if members.is_empty() {
                    continue;
                }
                let out = branch_outputs(t, data, br, members, cfg.train.branch_forward, train_bn)?;
                let batch = data.batch(br, members);
                let teacher = t.teacher_outputs(br, &batch)?;
                let d = teacher.as_ref().map(|(h, f)| DistillInputs {
                    teacher: h,
                    factor: *f,
                });
                for l in per_sample_sp_losses_distill(&out, &batch.targets, &t.loss_cfg[br], d)? {
                    check(br, l.double_value(&[]))?;
                    sum = Some(sum.map_or(l.shallow_clone(), |s| s + l));
                }
            }
            let loss = sum.ok_or_else(|| cfg_err("empty batch"))? / items.len() as f64;
            let routed: Vec<usize> = (0..groups.len())
                .filter(|&br| !groups[br].is_empty())
                .collect();
            for &br in &routed {
                t.branch_sgd[br].zero_grad();
            }
            loss.backward();
            for &br in &routed {
                t.branch_sgd[br].step(lr);
            }
            loss.double_value(&[])
        }
        SpNorm::SubBatch => {
            let mut total = 0.0;
            let mut n = 0;
            for (br, members) in groups.iter().enumerate() {
                if members.is_empty() {
                    continue;
                }
                let out = branch_outputs(t, data, br, members, cfg.train.branch_forward, train_bn)?;
                let batch = data.batch(br, members);
                let teacher = t.teacher_outputs(br, &batch)?;
                let d = teacher.as_ref().map(|(h, f)| DistillInputs {
                    teacher: h,
                    factor: *f,
                });
                let l =
                    sp_loss_distill(&out, &batch.targets, &t.loss_cfg[br], SpNorm::SubBatch, d)?;
                let v = l.double_value(&[]);
                check(br, v)?;
                t.branch_sgd[br].zero_grad();
                l.backward();
                t.branch_sgd[br].step(lr);
                total += v;
                n += 1;
            }
            total / f64::from(n.max(1))
        }
    };
    for (e, b) in t.ema.iter_mut().zip(&t.bank.branches) {
        e.update(&b.detector.vs);
    }
    Ok((value, choices))
}

/// One MoE gate step (branches frozen): the loss of the mixture. Returns the loss and each
/// sample's largest-weight branch.
pub fn moe_step(
    t: &mut Trainee,
    data: &TrainData<'_>,
    items: &[(usize, bool)],
    cfg: &DyronetConfig,
) -> Result<(f64, Vec<usize>), RouterError> {
    let mut outs = Vec::new();
    let mut targets = None;
    for br in 0..t.bank.k() {
        let batch = data.batch(br, items);
        let model = &t.bank.branches[br].detector.model;
        let (raw, _) =
            tch::no_grad(|| model.forward_frames(&batch.frames[0], &batch.frames[1..], false));
        let strides = model.head().strides;
        outs.push(HeadOutputs::from_raw(&raw, &strides).map_err(cfg_err)?);
        if targets.is_none() {
            targets = Some(batch.targets);
        }
    }
    let targets = targets.ok_or_else(|| cfg_err("empty bank"))?;
    let (cur, refs) = data.router_inputs(items, t.gate.config.input);
    let refs: Vec<Tensor> = refs.iter().map(|x| t.gate.resize(x)).collect();
    let g = t.gate.forward_history(&t.gate.resize(&cur), &refs);
    let w = g.logits.softmax(1, Kind::Float);
    let mixed = moe_mix_heads(&outs, &w, cfg.moe.mixture);
    let l = detection_loss(&mixed, &targets, &t.loss_cfg[0]).map_err(cfg_err)?;
    t.gate_sgd.zero_grad();
    l.total.backward();
    t.gate_sgd.step(step_lr(cfg, t.lr, cfg.train.gate_lr));
    Ok((l.values().total, g.argmax()))
}

/// The latency table: `[latency_s]` entries, measured for the branches it lacks; a resumed run
/// reads the table it saved.
fn latency_table(
    cfg: &DyronetConfig,
    bank: &Bank,
    run_dir: &Path,
    resume: bool,
    obs: &mut dyn DyronetObserver,
) -> Result<Vec<f64>, RouterError> {
    let path = run_dir.join("latency.json");
    if resume && path.exists() {
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(&path)
                .map_err(|e| cfg_err(format!("{}: {e}", path.display())))?,
        )
        .map_err(|e| cfg_err(format!("{}: {e}", path.display())))?;
        return bank
            .branches
            .iter()
            .map(|b| {
                v["latency_s"][&b.name].as_f64().ok_or_else(|| {
                    cfg_err(format!("{}: no latency for {}", path.display(), b.name))
                })
            })
            .collect();
    }
    let input = (cfg.data.input[0], cfg.data.input[1]);
    let profile = match &cfg.train.latency_profile {
        Some(p) => {
            Some(dyronet_stream::LatencyProfile::read(p).map_err(|e| cfg_err(e.to_string()))?)
        }
        None => None,
    };
    let mut table = serde_json::Map::new();
    let mut source = serde_json::Map::new();
    let mut out = Vec::new();
    for b in &bank.branches {
        let (s, from) = match (cfg.latency_s.get(&b.name), &profile) {
            (Some(&s), _) => (s, "config".to_string()),
            (None, Some(p)) => {
                let e = p.branch(&b.name).map_err(|e| cfg_err(e.to_string()))?;
                (
                    e.forward.median_s + e.postprocess.median_s,
                    format!(
                        "latency profile {}: median forward ({}) + median decode/NMS at {}x{}",
                        cfg.train.latency_profile.as_deref().unwrap_or(Path::new("")).display(),
                        e.mode,
                        e.size[0],
                        e.size[1]
                    ),
                )
            }
            (None, None) => (
                measure_latency(
                    &b.detector,
                    input,
                    cfg.train.latency_repeats,
                    cfg.train.latency_warmup,
                    cfg.train.latency_forward,
                )?,
                format!(
                    "measured ({}): median of {} runs after {} warm-up at {}x{}, batch 1, {} libtorch thread(s)",
                    match cfg.train.latency_forward {
                        LatencyForward::Runtime => "the runtime's forward + decode/NMS",
                        LatencyForward::Offline => "offline forward",
                    },
                    cfg.train.latency_repeats.max(1),
                    cfg.train.latency_warmup,
                    input.0,
                    input.1,
                    tch::get_num_threads()
                ),
            ),
        };
        obs.message(&format!("latency {}: {:.2} ms ({from})", b.name, s * 1e3));
        table.insert(b.name.clone(), serde_json::json!(s));
        source.insert(b.name.clone(), serde_json::json!(from));
        out.push(s);
    }
    let text =
        serde_json::to_string_pretty(&serde_json::json!({"latency_s": table, "source": source}))
            .unwrap_or_default();
    dyronet_ckpt::write_atomic(&path, text.as_bytes()).map_err(|e| cfg_err(e.to_string()))?;
    Ok(out)
}

/// Write `bank.toml`, `router.safetensors`, `branch<i>.safetensors` (LoRA merged, plain keys) and,
/// with `gate = MoeGate::Separate`, `moe_gate.safetensors`.
/// The name of the E² latency table a recipe trains with, written into the exported bank as
/// `[router] latency_profile`: `custom` when `[latency_s]` gives any branch, the preset of a
/// derived `latency_profile` file (or `measured` for a measured one), `measured` when the
/// trainer times the branches itself.
pub fn latency_table_name(cfg: &DyronetConfig) -> String {
    if !cfg.latency_s.is_empty() {
        return "custom".to_string();
    }
    if let Some(p) = &cfg.train.latency_profile {
        return match dyronet_stream::LatencyProfile::read(p) {
            Ok(pr) => pr.derived.map_or("measured".to_string(), |d| d.name),
            Err(_) => "custom".to_string(),
        };
    }
    "measured".to_string()
}

/// Write the bank of the run directory: branches (LoRA merged), router, gate and bank.toml;
/// `profile` names the router's latency table.
pub fn export(
    t: &Trainee,
    run_dir: &Path,
    gate: MoeGate,
    profile: &str,
) -> Result<(), RouterError> {
    let meta = BTreeMap::new();
    let write = |name: &str, vars: Vec<(String, Tensor)>| -> Result<(), RouterError> {
        let mut vars = vars;
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let raw: Vec<(String, dyronet_ckpt::RawTensor)> = vars
            .iter()
            .map(|(k, v)| (k.clone(), from_tensor(v)))
            .collect();
        dyronet_ckpt::write_safetensors(&run_dir.join(name), &raw, &meta)?;
        Ok(())
    };
    write(
        "router.safetensors",
        t.router()?.vs.variables().into_iter().collect(),
    )?;
    let gate_file = run_dir.join("moe_gate.safetensors");
    match gate {
        // An independent gate beside the bank: what the runtime loads for the MoE baseline.
        MoeGate::Separate => write(
            "moe_gate.safetensors",
            t.gate_vs.variables().into_iter().collect(),
        )?,
        // The router is the gate: no file, and none left from an earlier export of this run
        // directory (the runtime would prefer it to the router).
        MoeGate::Router => {
            if gate_file.is_file() {
                std::fs::remove_file(&gate_file)
                    .map_err(|e| cfg_err(format!("{}: {e}", gate_file.display())))?;
            }
        }
    }
    let rc = t.bank.router_config;
    let mut toml = format!(
        "# Written by `dyronet train dyronet`: the trained bank (LoRA merged into the weights).\n\
         # dyronet eval dyronet --bank {}/bank.toml --root ROOT --all\n\n[router]\n\
         weights = \"router.safetensors\"\ninput = \"{}\"\nantialias = {}\nfeed = \"{}\"\nbatch_rule = \"{}\"\n\
         latency_profile = \"{}\"  # the E² latency table the router was trained with\n",
        run_dir.display(),
        rc.input.name(),
        rc.antialias,
        t.bank.feed.name(),
        t.bank.batch_rule.name(),
        profile
    );
    for (i, b) in t.bank.branches.iter().enumerate() {
        // With the EMA on, the export holds the averaged weights (F10): swap them in, read, and
        // put the live weights back.
        let live: Option<Vec<(String, Tensor)>> = t.ema.get(i).map(|e| {
            let vars = b.detector.vs.variables();
            e.state()
                .iter()
                .filter_map(|(n, _)| vars.get(n).map(|v| (n.clone(), v.detach().copy())))
                .collect()
        });
        if let Some(e) = t.ema.get(i) {
            e.copy_to(&b.detector.vs);
        }
        let vars = match &b.lora {
            Some(set) => set.merged_state(&b.detector.vs),
            None => b
                .detector
                .vs
                .variables()
                .into_iter()
                .map(|(k, v)| (k, v.detach().copy()))
                .collect(),
        };
        if let Some(live) = live {
            let cur = b.detector.vs.variables();
            tch::no_grad(|| {
                for (n, v) in &live {
                    let mut w = cur[n].shallow_clone();
                    w.copy_(v);
                }
            });
        }
        write(&format!("branch{i}.safetensors"), vars)?;
        toml.push_str(&format!(
            "\n[[branch]]\nname = \"{}\"\nfamily = \"{}\"\nscale = \"{}\"\nweights = \"branch{i}.safetensors\"\n",
            b.name,
            b.detector.spec.family.name(),
            scale_label(b.detector.spec.scale)
        ));
    }
    dyronet_ckpt::write_atomic(&run_dir.join("bank.toml"), toml.as_bytes())
        .map_err(|e| cfg_err(e.to_string()))
}

/// Keep the metrics lines of epochs `< epochs_done`.
fn truncate_metrics(path: &Path, epochs_done: usize) -> Result<(), RouterError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let mut s: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["epoch"].as_u64())
                .is_some_and(|e| (e as usize) < epochs_done)
        })
        .collect::<Vec<_>>()
        .join("\n");
    if !s.is_empty() {
        s.push('\n');
    }
    dyronet_ckpt::write_atomic(path, s.as_bytes()).map_err(|e| cfg_err(e.to_string()))
}

/// Train by `cfg` into `run_dir`. With `resume` the run continues after its last completed epoch.
/// `stop_after` ends the run after that many epochs (a test of resume; `None` = every phase).
pub fn train(
    cfg: &DyronetConfig,
    run_dir: &Path,
    resume: bool,
    stop_after: Option<usize>,
    obs: &mut dyn DyronetObserver,
) -> Result<DyronetSummary, RouterError> {
    train_on(cfg, run_dir, resume, stop_after, Device::Cpu, obs)
}

/// [`train`] with the bank, router and gate on `device` (batches moved there once each).
/// Snapshots hold CPU tensors whatever the device; resuming copies them onto this run's device.
pub fn train_on(
    cfg: &DyronetConfig,
    run_dir: &Path,
    resume: bool,
    stop_after: Option<usize>,
    device: Device,
    obs: &mut dyn DyronetObserver,
) -> Result<DyronetSummary, RouterError> {
    cfg.validate().map_err(cfg_err)?;
    let io = |e: std::io::Error| cfg_err(format!("{}: {e}", run_dir.display()));
    std::fs::create_dir_all(run_dir).map_err(io)?;
    let state_path = run_dir.join("state.safetensors");
    let metrics_path = run_dir.join("metrics.jsonl");
    if !resume && (state_path.exists() || metrics_path.exists()) {
        return Err(cfg_err(format!(
            "{} already holds a run: continue it with --resume, or choose a new directory",
            run_dir.display()
        )));
    }
    dyronet_ckpt::write_atomic(&run_dir.join("config.toml"), cfg.to_toml().as_bytes())
        .map_err(io)?;
    if cfg.train.threads > 0 {
        tch::set_num_threads(cfg.train.threads as i32);
    }
    tch::manual_seed(cfg.train.seed as i64);
    let mut t = Trainee::new_on(cfg, device)?;
    let damo = t
        .bank
        .branches
        .iter()
        .any(|b| b.detector.spec.family == Family::DamoStreamNet);
    if damo {
        obs.message(&match (&t.teacher, cfg.distill.mode) {
            (Some(te), _) => format!(
                "distillation (SPEC §4.6): teacher {}; factors {:?}",
                te.source, t.distill_factor
            ),
            (None, DistillMode::Off) => "distillation off ([distill] mode = \"off\")".into(),
            (None, _) => "distillation off: no teacher (give [distill] teacher = \"PATH\")".into(),
        });
    }
    let k = t.bank.k();
    obs.message(&format!(
        "bank {}: {} branches ({}), router {}",
        cfg.bank.display(),
        k,
        t.bank
            .branches
            .iter()
            .map(|b| format!(
                "{}: {} params, {} LoRA",
                b.name,
                b.num_params(),
                b.lora_params()
            ))
            .collect::<Vec<_>>()
            .join("; "),
        t.router()?.source
    ));
    let latency = latency_table(cfg, &t.bank, run_dir, resume, obs)?;
    let input = (cfg.data.input[0], cfg.data.input[1]);
    let frames =
        FrameSet::load(&cfg.data.root, &cfg.data.train, input, |_, _| true).map_err(cfg_err)?;
    let fps = match cfg.e2.fps {
        Some(f) => f,
        None => {
            let ann = dyronet_data::synth::annotation_path(&cfg.data.root, &cfg.data.train);
            dyronet_data::argoverse::stated_fps(&ann)
                .map_err(|e| cfg_err(e.to_string()))?
                .unwrap_or(30.0)
        }
    };
    if matches!(
        cfg.e2.target,
        E2Target::StreamingAware | E2Target::StreamingOffset
    ) {
        obs.message(&format!(
            "streaming E² target at {fps} fps ({})",
            if cfg.e2.fps.is_some() {
                "e2.fps"
            } else {
                "the annotation file"
            }
        ));
    }
    let mut data = TrainData::new(&frames, &t.bank)?
        .with_router_prev(cfg.data.router_prev)
        .with_fps(fps);
    if let Some(path) = &cfg.e2.table {
        let names: Vec<String> = t.bank.branches.iter().map(|b| b.name.clone()).collect();
        let table = dyronet_stream::policy::TablePolicy::read(path, &names)
            .map_err(|e| cfg_err(e.to_string()))?;
        let d: BTreeMap<usize, usize> = frames
            .gt
            .images
            .iter()
            .enumerate()
            .filter_map(|(i, im)| table.table.get(&im.id).map(|&b| (i, b)))
            .collect();
        if d.len() < cfg.train.batch_size {
            return Err(cfg_err(format!(
                "{}: lists {} of the {} training frames, fewer than one batch",
                path.display(),
                d.len(),
                frames.len()
            )));
        }
        obs.message(&format!(
            "E² target: the decisions of {} on {} of {} training frames",
            path.display(),
            d.len(),
            frames.len()
        ));
        data.decisions = Some(d);
    }
    let n = data.frames.len();
    let bs = cfg.train.batch_size;
    let mut per_epoch = n / bs;
    if cfg.train.max_iters_per_epoch > 0 {
        per_epoch = per_epoch.min(cfg.train.max_iters_per_epoch);
    }
    if per_epoch == 0 {
        return Err(cfg_err(format!(
            "{n} training frames are fewer than one batch of {bs}"
        )));
    }
    let schedule = lr_schedule(cfg, per_epoch);
    let mut start = 0;
    if resume {
        if state_path.exists() {
            start = t.restore(&state_path)?;
            obs.message(&format!("resumed after epoch {start}"));
        }
        truncate_metrics(&metrics_path, start)?;
    }
    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .map_err(io)?;
    // TensorBoard step: training iterations done over the run (what metrics.jsonl holds so far).
    let mut step = runlog::count_train_lines(&std::fs::read_to_string(&metrics_path).map_err(io)?);
    let mut tb = EventWriter::create(
        &run_dir.join("tensorboard"),
        resume.then_some(step as i64 + 1),
    )
    .map_err(io)?;
    let branch_names: Vec<String> = t.bank.branches.iter().map(|b| b.name.clone()).collect();
    let t0 = Instant::now();
    let end = stop_after.map_or(cfg.train.phases.len(), |s| s.min(cfg.train.phases.len()));
    let mut selection = Vec::new();
    for (epoch, &phase) in cfg.train.phases.iter().enumerate().take(end).skip(start) {
        let flip = if phase == Phase::Branch {
            cfg.data.flip_p
        } else {
            0.0
        };
        let mut plan = epoch_plan(n, cfg.train.seed, epoch as u64, true, flip);
        let mut iters = per_epoch;
        if let (Phase::Router, Some(d)) = (phase, &data.decisions) {
            // Imitation: only the frames the decision table lists.
            plan.retain(|(i, _)| d.contains_key(i));
            iters = per_epoch.min(plan.len() / bs);
        }
        let mut sel = Selection::new(k);
        let mut target_sel = Selection::new(k);
        for it in 0..iters {
            let items = &plan[it * bs..(it + 1) * bs];
            data.size = multiscale::size_at(
                cfg.train.multiscale,
                cfg.train.seed,
                epoch,
                cfg.train.phases.len(),
                it,
                data.frames.input,
            );
            if let Some(s) = &schedule {
                t.lr = s.lr((epoch * per_epoch + it) as u64);
            }
            let lr = match (phase, cfg.train.schedule) {
                (Phase::Router, LrPlan::Constant) => cfg.train.router_lr,
                (Phase::Branch, LrPlan::Constant) => cfg.train.branch_lr,
                (Phase::Moe, LrPlan::Constant) => cfg.train.gate_lr,
                _ => t.lr,
            };
            let (loss, choices, targets) = match phase {
                Phase::Router => {
                    let (l, tg, c) = router_step(&mut t, &data, items, cfg, &latency)?;
                    (l, c, Some(tg))
                }
                Phase::Branch => {
                    let (l, c) = branch_step(&mut t, &data, items, cfg)?;
                    (l, c, None)
                }
                Phase::Moe => {
                    let (l, c) = moe_step(&mut t, &data, items, cfg)?;
                    (l, c, None)
                }
            };
            for (s, &(pos, _)) in items.iter().enumerate() {
                let m = motion_state(data.frames, pos);
                sel.add(choices[s], m.as_deref());
                if let Some(tg) = &targets {
                    target_sel.add(tg[s], m.as_deref());
                }
            }
            let line = serde_json::json!({"kind": "train", "epoch": epoch, "phase": phase.name(),
                "iter": it, "lr": lr, "loss": loss, "choices": choices, "targets": targets,
                "size": data.size.map_or([data.frames.input.0, data.frames.input.1], |(h, w)| [h, w]),
                "elapsed_s": t0.elapsed().as_secs_f64()});
            writeln!(metrics, "{line}").map_err(io)?;
            step += 1;
            tb.scalars(step, &[(format!("train/loss_{}", phase.name()), loss)])
                .map_err(io)?;
            obs.iteration(epoch, phase, it + 1, per_epoch, loss);
        }
        let mut summary = serde_json::json!({"kind": "selection", "epoch": epoch, "phase": phase.name(),
            "selection": sel.to_json()});
        if phase == Phase::Router {
            summary["e2_targets"] = target_sel.to_json();
        }
        writeln!(metrics, "{summary}").map_err(io)?;
        metrics.flush().map_err(io)?;
        let mut shares: Vec<(String, f64)> = Vec::new();
        for (group, key) in [("selection", "selection"), ("e2_targets", "e2_targets")] {
            for (i, b) in branch_names.iter().enumerate() {
                if let Some(x) = summary[key]["share"][i].as_f64() {
                    shares.push((format!("{group}/share_{b}"), x));
                }
            }
        }
        tb.scalars(step, &shares).map_err(io)?;
        tb.flush().map_err(io)?;
        let text = std::fs::read_to_string(&metrics_path).map_err(io)?;
        dyronet_ckpt::write_atomic(
            &run_dir.join("results.csv"),
            runlog::dyronet_results_csv(&text, &branch_names).as_bytes(),
        )
        .map_err(io)?;
        obs.epoch(epoch, phase, &summary);
        selection.push(summary);
        export(&t, run_dir, cfg.moe.gate, &latency_table_name(cfg))?;
        t.save(&state_path, epoch + 1)?;
    }
    Ok(DyronetSummary {
        epochs: end,
        latency_s: latency,
        selection,
    })
}
