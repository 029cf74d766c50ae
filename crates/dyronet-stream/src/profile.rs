//! The latency profile (SPEC §6.6): what `dyronet bench latency` measures and what the simulated
//! clock charges, as one typed, versioned file.
//!
//! Per branch: the forward the live path runs (StreamYOLO: the one-pass streaming forward with the
//! previous frame's features in the buffer; other families: the offline forward on [t, t−1, …]),
//! for StreamYOLO the extra backbone + neck pass that recomputing a stale buffer costs
//! (`support`), and decode + NMS. Then the decision rules: the router (one 100×100 resize of the
//! current frame, the previous one kept, and the forward) and the mean-difference rule. Every
//! entry is required: a profile that cannot say what the router costs is rejected instead of
//! charging it nothing.
//!
//! ```json
//! {"format": "dyronet-latency-profile", "version": 2, "device": "cpu",
//!  "device_name": "Intel(R) Xeon(R) ...", "dtype": "f32", "layout": "contiguous", "batch": 1,
//!  "synchronized": false,
//!  "threads": 1, "size": [600, 960], "runs": 50, "warmup": 10,
//!  "branches": {"nano": {"mode": "streaming", "size": [600, 960],
//!                        "forward": {"samples_s": [...], "median_s": ..., "p90_s": ..., "mean_s": ...},
//!                        "support": {...}, "postprocess": {...}}},
//!  "router": {...}, "mean_diff": {...}}
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::runtime::RuntimeModel;
use crate::StreamError;

/// The `format` value of a profile file.
pub const PROFILE_FORMAT: &str = "dyronet-latency-profile";
/// The profile layout this build writes. Version 1 (no `device_name`, `dtype`, `batch`,
/// `synchronized`) is still read: a CPU measurement in f32 at batch 1, which is all version 1
/// could be.
pub const PROFILE_VERSION: u32 = 2;
/// The fields version 2 added; required in a version-2 file.
const V2_FIELDS: [&str; 4] = ["device_name", "dtype", "batch", "synchronized"];

/// Timed samples of one measurement and their statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Timing {
    /// Every timed run, seconds, in the order measured.
    pub samples_s: Vec<f64>,
    pub median_s: f64,
    /// 90th percentile (numpy's linear interpolation).
    pub p90_s: f64,
    pub mean_s: f64,
}

impl Timing {
    /// Statistics of `samples` (seconds).
    pub fn of(samples: Vec<f64>) -> Self {
        let mut s = samples.clone();
        s.sort_by(f64::total_cmp);
        let q = |p: f64| -> f64 {
            if s.is_empty() {
                return f64::NAN;
            }
            let x = p * (s.len() - 1) as f64;
            let (i, f) = (x.floor() as usize, x - x.floor());
            let j = (i + 1).min(s.len() - 1);
            s[i] + (s[j] - s[i]) * f
        };
        let mean = samples.iter().sum::<f64>() / samples.len().max(1) as f64;
        Self {
            median_s: q(0.5),
            p90_s: q(0.9),
            mean_s: mean,
            samples_s: samples,
        }
    }

    fn validate(&self, what: &str) -> Result<(), StreamError> {
        if self.samples_s.is_empty() {
            return Err(StreamError::invalid(format!("{what}: no samples")));
        }
        if let Some((i, v)) = self
            .samples_s
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v > 0.0))
        {
            return Err(StreamError::invalid(format!(
                "{what}: samples_s[{i}] = {v} is not a positive number of seconds"
            )));
        }
        Ok(())
    }
}

/// How a branch's forward was run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ForwardMode {
    /// StreamYOLO `on_pipe`: one backbone pass, the buffered features of the previous frame.
    Streaming,
    /// Every frame of [t, t−1, …] through the network.
    Offline,
}

impl std::fmt::Display for ForwardMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Streaming => "streaming",
            Self::Offline => "offline",
        })
    }
}

/// One branch of the profile.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BranchLatency {
    pub mode: ForwardMode,
    /// Network input `[H, W]`.
    pub size: [usize; 2],
    pub forward: Timing,
    /// StreamYOLO: one backbone + neck pass (what recomputing a stale buffer costs); absent for
    /// families without a feature buffer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub support: Option<Timing>,
    /// Decode + NMS of this branch's output.
    pub postprocess: Timing,
}

/// A latency profile (`dyronet bench latency`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatencyProfile {
    /// Always [`PROFILE_FORMAT`].
    pub format: String,
    /// [`PROFILE_VERSION`].
    pub version: u32,
    /// `cpu`, `cuda:0`, ... (the first branch's; each branch records its own).
    pub device: String,
    /// The processor: the CPU's model name or the GPU's name.
    #[serde(default = "unknown")]
    pub device_name: String,
    /// The weights' dtype of the first branch (`f32`, `bf16`, `f16`).
    #[serde(default = "f32_name")]
    pub dtype: String,
    /// The conv weights' memory layout: `contiguous` (NCHW) or `channels-last` (NHWC,
    /// `--channels-last`).
    #[serde(default = "contiguous")]
    pub layout: String,
    /// Frames per forward (the streaming protocol runs one).
    #[serde(default = "one")]
    pub batch: usize,
    /// Whether every timed call ended with a device synchronisation (CUDA: kernels run
    /// asynchronously, so without it the clock measures the launch, not the work). CPU work is
    /// synchronous: false there.
    #[serde(default)]
    pub synchronized: bool,
    /// libtorch intra-op threads.
    pub threads: i32,
    /// Input `[H, W]` of the first branch (every branch lists its own).
    pub size: [usize; 2],
    pub runs: usize,
    pub warmup: usize,
    pub branches: BTreeMap<String, BranchLatency>,
    /// The speed router (or an untrained router of the same shape for a bank without router
    /// weights: its cost does not depend on the weights).
    pub router: Timing,
    /// The mean-difference rule (mean of ΔI_t over the frame).
    pub mean_diff: Timing,
    /// Set when the profile is not a measurement but derived from one ([`Self::derive`]): a
    /// profile of the simulated clock within the simulated regime, named in every report.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub derived: Option<Derivation>,
}

fn unknown() -> String {
    "unknown".into()
}
fn f32_name() -> String {
    "f32".into()
}

fn contiguous() -> String {
    "contiguous".into()
}

fn one() -> usize {
    1
}

/// How a derived profile was made from a measured one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Derivation {
    /// The preset's name (`paper-gpu`, `edge`) or `custom`.
    pub name: String,
    /// The measured profile's device and threads (`cpu, 1 thread`).
    pub from: String,
    /// The per-frame cost (forward median + decode median) of the fastest and the slowest branch
    /// after the rescaling, seconds.
    pub fastest_s: f64,
    pub slowest_s: f64,
    /// Each branch's factor on its measured samples (forward, support, decode).
    pub factors: BTreeMap<String, f64>,
}

/// The named latency profiles of the simulated clock besides the one measured on this machine
/// (issue 17): where the branches stand relative to the 33.3 ms frame interval of a 30 fps
/// camera decides whether speed routing can pay at all.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// The measurement as it is.
    Measured,
    /// The paper's RTX 3090 range (WACV 2025 Table 2: 21.3 ms to 29.3 ms per frame): every
    /// branch inside one frame, so every branch's output of frame t is paired with frame t+1.
    PaperGpu,
    /// An embedded accelerator: the fastest branch fits one frame (25 ms, 0.75 frame), the
    /// slowest does not (50 ms, 1.5 frames), so the accurate branch's outputs are a frame
    /// staler: the trade-off a speed router exists for.
    Edge,
}

impl Preset {
    pub const ALL: [Preset; 3] = [Self::Measured, Self::PaperGpu, Self::Edge];

    pub fn name(self) -> &'static str {
        match self {
            Self::Measured => "measured",
            Self::PaperGpu => "paper-gpu",
            Self::Edge => "edge",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == s)
    }

    /// Per-frame cost (forward + decode) of the fastest and the slowest branch, seconds; `None`
    /// for the measurement.
    pub fn range_s(self) -> Option<(f64, f64)> {
        match self {
            Self::Measured => None,
            Self::PaperGpu => Some((0.0213, 0.0293)),
            Self::Edge => Some((0.025, 0.050)),
        }
    }
}

/// Which decision rule runs before the branch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision {
    Router,
    MeanDiff,
}

impl LatencyProfile {
    /// Parse and check a profile; `origin` names it in errors.
    pub fn from_json(text: &str, origin: &str) -> Result<Self, StreamError> {
        // Say what is wrong with an older or foreign file before serde's field-level message.
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(text) {
            match v.get("format").and_then(serde_json::Value::as_str) {
                Some(PROFILE_FORMAT) => {}
                Some(other) => {
                    return Err(StreamError::invalid(format!(
                        "{origin}: \"format\" is \"{other}\", not a {PROFILE_FORMAT}"
                    )))
                }
                None => {
                    return Err(StreamError::invalid(format!(
                        "{origin}: not a latency profile (no \"format\": \"{PROFILE_FORMAT}\"); write one with `dyronet bench latency` (profiles of earlier versions must be measured again)"
                    )))
                }
            }
            if let Some(ver) = v.get("version").and_then(serde_json::Value::as_u64) {
                if ver != 1 && ver != u64::from(PROFILE_VERSION) {
                    return Err(StreamError::invalid(format!(
                        "{origin}: profile version {ver}; this build reads versions 1 and {PROFILE_VERSION} (measure it again with `dyronet bench latency`)"
                    )));
                }
                if ver == u64::from(PROFILE_VERSION) {
                    if let Some(missing) = V2_FIELDS.iter().find(|f| v.get(**f).is_none()) {
                        return Err(StreamError::invalid(format!(
                            "{origin}: missing field `{missing}` (required in version {PROFILE_VERSION})"
                        )));
                    }
                }
            }
        }
        let mut p: Self = serde_json::from_str(text)
            .map_err(|e| StreamError::invalid(format!("{origin}: {e}")))?;
        p.validate(origin)?;
        // A version-1 file is read as the version-2 profile it stands for (defaults above).
        p.version = PROFILE_VERSION;
        Ok(p)
    }

    /// [`Self::from_json`] on a file.
    pub fn read(path: &Path) -> Result<Self, StreamError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| StreamError::invalid(format!("{}: {e}", path.display())))?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// The profile's name in reports: the derivation's, else `measured (DEVICE)`.
    pub fn label(&self) -> String {
        match &self.derived {
            Some(d) => format!("{} (derived from {})", d.name, d.from),
            None => format!(
                "measured ({}{}{}, {} thread{})",
                self.device,
                if self.dtype == "f32" {
                    String::new()
                } else {
                    format!(" {}", self.dtype)
                },
                if self.layout == "channels-last" {
                    " channels-last"
                } else {
                    ""
                },
                self.threads,
                if self.threads == 1 { "" } else { "s" }
            ),
        }
    }

    /// The per-frame cost of branch `name` the rescaling works on: forward median + decode median.
    fn frame_cost_s(b: &BranchLatency) -> f64 {
        b.forward.median_s + b.postprocess.median_s
    }

    /// A profile of the simulated clock derived from this measurement: branch k's per-frame cost
    /// c_k (forward median + decode median) is mapped to `fastest_s` for the cheapest branch,
    /// `slowest_s` for the dearest and linearly in c between them for the others; every sample of
    /// the branch (forward, support pass, decode) is multiplied by the one factor target_k / c_k,
    /// so the spread of the measurement is kept. The decision rules (router, mean-difference) run
    /// on the same device as the branches: they are scaled by the fastest branch's factor. A
    /// single-branch profile goes to `fastest_s`.
    pub fn derive(&self, name: &str, fastest_s: f64, slowest_s: f64) -> Result<Self, StreamError> {
        if !(fastest_s.is_finite()
            && fastest_s > 0.0
            && slowest_s.is_finite()
            && slowest_s >= fastest_s)
        {
            return Err(StreamError::invalid(format!(
                "derived profile \"{name}\": need 0 < fastest ({fastest_s} s) <= slowest ({slowest_s} s)"
            )));
        }
        if self.derived.is_some() {
            return Err(StreamError::invalid(format!(
                "derived profile \"{name}\": the source is itself derived ({}); derive from a measurement",
                self.label()
            )));
        }
        self.validate("the measured profile")?;
        let costs: Vec<(String, f64)> = self
            .branches
            .iter()
            .map(|(n, b)| (n.clone(), Self::frame_cost_s(b)))
            .collect();
        let lo = costs.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
        let hi = costs.iter().map(|c| c.1).fold(0.0, f64::max);
        let target = |c: f64| {
            if hi > lo {
                fastest_s + (slowest_s - fastest_s) * (c - lo) / (hi - lo)
            } else {
                fastest_s
            }
        };
        let scale = |t: &Timing, f: f64| Timing::of(t.samples_s.iter().map(|v| v * f).collect());
        let mut out = self.clone();
        let mut factors = BTreeMap::new();
        let mut fastest_factor = 1.0;
        for (n, c) in &costs {
            let f = target(*c) / c;
            if *c == lo {
                fastest_factor = f;
            }
            let b = out.branches.get_mut(n).expect("the branch exists");
            b.forward = scale(&b.forward, f);
            b.postprocess = scale(&b.postprocess, f);
            b.support = b.support.as_ref().map(|s| scale(s, f));
            factors.insert(n.clone(), f);
        }
        out.router = scale(&self.router, fastest_factor);
        out.mean_diff = scale(&self.mean_diff, fastest_factor);
        out.derived = Some(Derivation {
            name: name.to_string(),
            from: format!(
                "{}, {} thread{}",
                self.device,
                self.threads,
                if self.threads == 1 { "" } else { "s" }
            ),
            fastest_s,
            slowest_s,
            factors,
        });
        out.validate(name)?;
        Ok(out)
    }

    /// [`Self::derive`] for a preset (`Measured`: the profile unchanged).
    pub fn preset(&self, p: Preset) -> Result<Self, StreamError> {
        match p.range_s() {
            None => Ok(self.clone()),
            Some((a, b)) => self.derive(p.name(), a, b),
        }
    }

    /// Write the profile as pretty JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Every timing present and positive, at least one branch.
    pub fn validate(&self, origin: &str) -> Result<(), StreamError> {
        if self.branches.is_empty() {
            return Err(StreamError::invalid(format!("{origin}: no branches")));
        }
        for (n, b) in &self.branches {
            b.forward
                .validate(&format!("{origin}: branches.{n}.forward"))?;
            b.postprocess
                .validate(&format!("{origin}: branches.{n}.postprocess"))?;
            if let Some(s) = &b.support {
                s.validate(&format!("{origin}: branches.{n}.support"))?;
            }
        }
        self.router.validate(&format!("{origin}: router"))?;
        self.mean_diff.validate(&format!("{origin}: mean_diff"))?;
        Ok(())
    }

    /// The entry of branch `name`, or an error listing the profiled branches.
    pub fn branch(&self, name: &str) -> Result<&BranchLatency, StreamError> {
        self.branches.get(name).ok_or_else(|| {
            StreamError::invalid(format!(
                "the latency profile has no branch \"{name}\" (it has: {}); measure this bank with `dyronet bench latency`",
                self.branches.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })
    }

    fn decision_s(&self, d: Option<Decision>) -> f64 {
        match d {
            Some(Decision::Router) => self.router.median_s,
            Some(Decision::MeanDiff) => self.mean_diff.median_s,
            None => 0.0,
        }
    }

    /// The runtimes of one processed frame of branch `name`: its forward samples plus the median
    /// decode/NMS and the decision rule's median.
    pub fn branch_samples(
        &self,
        name: &str,
        decision: Option<Decision>,
    ) -> Result<Vec<f64>, StreamError> {
        let b = self.branch(name)?;
        let extra = b.postprocess.median_s + self.decision_s(decision);
        Ok(b.forward.samples_s.iter().map(|v| v + extra).collect())
    }

    /// [`Self::branch_samples`] as a runtime model whose draws are seeded with `seed`.
    pub fn branch_model(
        &self,
        name: &str,
        decision: Option<Decision>,
        seed: u32,
    ) -> Result<RuntimeModel, StreamError> {
        let m = RuntimeModel::empirical(self.branch_samples(name, decision)?, seed);
        m.validate(name)?;
        Ok(m)
    }

    /// The MoE baseline's runtime: every branch runs, so its samples are the element-wise sums
    /// of the branches' forward samples (as many as the shortest list), plus each branch's
    /// median decode (the mixture is decoded once, but every branch's output is brought to the
    /// host) — charged as the largest decode median — and the gate (a router).
    pub fn moe_model(&self, names: &[String], seed: u32) -> Result<RuntimeModel, StreamError> {
        let per = names
            .iter()
            .map(|n| self.branch(n))
            .collect::<Result<Vec<_>, _>>()?;
        let len = per
            .iter()
            .map(|b| b.forward.samples_s.len())
            .min()
            .unwrap_or(0);
        let post = per
            .iter()
            .map(|b| b.postprocess.median_s)
            .fold(0.0, f64::max);
        let extra = post + self.router.median_s;
        let sums: Vec<f64> = (0..len)
            .map(|i| per.iter().map(|b| b.forward.samples_s[i]).sum::<f64>() + extra)
            .collect();
        let m = RuntimeModel::empirical(sums, seed);
        m.validate("moe")?;
        Ok(m)
    }

    /// The extra pass of recomputing branch `name`'s stale StreamYOLO buffer, seeded with
    /// `seed`; an error when the profile has none for it (it is not a StreamYOLO branch, or the
    /// profile predates the measurement).
    pub fn support_model(&self, name: &str, seed: u32) -> Result<RuntimeModel, StreamError> {
        let b = self.branch(name)?;
        let s = b.support.as_ref().ok_or_else(|| {
            StreamError::invalid(format!(
                "the latency profile has no \"support\" timing for branch \"{name}\" (only StreamYOLO branches have a feature buffer to recompute)"
            ))
        })?;
        let m = RuntimeModel::empirical(s.samples_s.clone(), seed);
        m.validate(name)?;
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn timing(v: &[f64]) -> Timing {
        Timing::of(v.to_vec())
    }

    fn profile() -> LatencyProfile {
        let b = |f: &[f64]| BranchLatency {
            mode: ForwardMode::Streaming,
            size: [64, 96],
            forward: timing(f),
            support: Some(timing(&[0.01])),
            postprocess: timing(&[0.002]),
        };
        LatencyProfile {
            format: PROFILE_FORMAT.into(),
            version: PROFILE_VERSION,
            device: "cpu".into(),
            device_name: "test".into(),
            dtype: "f32".into(),
            layout: contiguous(),
            batch: 1,
            synchronized: false,
            threads: 1,
            size: [64, 96],
            runs: 2,
            warmup: 1,
            branches: BTreeMap::from([("a".into(), b(&[0.02, 0.04])), ("b".into(), b(&[0.1]))]),
            router: timing(&[0.001]),
            mean_diff: timing(&[0.0005]),
            derived: None,
        }
    }

    #[test]
    fn derived_profiles_put_the_branches_where_the_preset_says() {
        // Per-frame costs: a = 0.03 + 0.002 = 0.032, b = 0.1 + 0.002 = 0.102 (medians).
        let p = profile();
        let e = p.preset(Preset::Edge).expect("edge");
        let cost = |q: &LatencyProfile, n: &str| {
            let b = &q.branches[n];
            b.forward.median_s + b.postprocess.median_s
        };
        assert!((cost(&e, "a") - 0.025).abs() < 1e-12, "{}", cost(&e, "a"));
        assert!((cost(&e, "b") - 0.050).abs() < 1e-12, "{}", cost(&e, "b"));
        // One factor per branch: a's two forward samples keep their ratio (1:2), its support
        // pass is scaled too; the router by the fastest branch's factor 0.025 / 0.032.
        let fa = 0.025 / 0.032;
        assert!((e.branches["a"].forward.samples_s[0] - 0.02 * fa).abs() < 1e-15);
        assert!((e.branches["a"].forward.samples_s[1] - 0.04 * fa).abs() < 1e-15);
        assert!(
            (e.branches["b"].support.as_ref().expect("s").samples_s[0] - 0.01 * 0.05 / 0.102).abs()
                < 1e-15
        );
        assert!((e.router.median_s - 0.001 * fa).abs() < 1e-15);
        let d = e.derived.as_ref().expect("derived");
        assert_eq!(
            (d.name.as_str(), d.fastest_s, d.slowest_s),
            ("edge", 0.025, 0.05)
        );
        assert!(
            e.label().starts_with("edge (derived from cpu, 1 thread)"),
            "{}",
            e.label()
        );
        // Round trip with the new field; a measured profile has none and keeps its label.
        assert_eq!(
            LatencyProfile::from_json(&e.to_json(), "e").expect("parse"),
            e
        );
        assert!(!p.to_json().contains("derived"));
        assert_eq!(p.preset(Preset::Measured).expect("m"), p);
        let g = p.preset(Preset::PaperGpu).expect("gpu");
        assert!((cost(&g, "a") - 0.0213).abs() < 1e-12 && (cost(&g, "b") - 0.0293).abs() < 1e-12);
        // Deriving from a derived profile or with an empty range is refused.
        assert!(e
            .derive("x", 0.01, 0.02)
            .expect_err("twice")
            .to_string()
            .contains("derive from a measurement"));
        assert!(p.derive("x", 0.02, 0.01).is_err());
        assert_eq!(Preset::parse("paper-gpu"), Some(Preset::PaperGpu));
        assert_eq!(Preset::parse("gpu"), None);
    }

    #[test]
    fn round_trips_and_charges_what_it_says() {
        let p = profile();
        let q = LatencyProfile::from_json(&p.to_json(), "p").expect("parse");
        assert_eq!(p, q);
        let m = q.branch_model("a", Some(Decision::Router), 0).expect("a");
        assert_eq!(m.mean_s(), (0.022 + 0.001 + 0.042 + 0.001) / 2.0);
        let moe = q
            .moe_model(&["a".to_string(), "b".to_string()], 0)
            .expect("moe");
        // One sample (the shorter list): 0.02 + 0.1 + decode 0.002 + gate 0.001.
        assert!((moe.mean_s() - 0.123).abs() < 1e-15, "{}", moe.mean_s());
        assert_eq!(q.support_model("b", 0).expect("support").mean_s(), 0.01);
    }

    #[test]
    fn a_profile_without_the_router_entry_is_rejected() {
        let mut v: serde_json::Value = serde_json::from_str(&profile().to_json()).expect("json");
        v.as_object_mut().expect("obj").remove("router");
        let e = LatencyProfile::from_json(&v.to_string(), "prof.json")
            .expect_err("no router")
            .to_string();
        assert!(e.contains("prof.json") && e.contains("router"), "{e}");
    }

    #[test]
    fn unknown_fields_old_layouts_and_bad_samples_are_rejected() {
        let mut v: serde_json::Value = serde_json::from_str(&profile().to_json()).expect("json");
        v["branches"]["a"]["fwd"] = serde_json::json!(1);
        let e = LatencyProfile::from_json(&v.to_string(), "p")
            .expect_err("unknown")
            .to_string();
        assert!(e.contains("fwd"), "{e}");
        let old = r#"{"branches": {"a": {"samples_s": [0.1]}}, "router": {"median_s": 0.001}}"#;
        let e = LatencyProfile::from_json(old, "old.json")
            .expect_err("old")
            .to_string();
        assert!(e.contains("bench latency"), "{e}");
        let mut v: serde_json::Value = serde_json::from_str(&profile().to_json()).expect("json");
        v["version"] = serde_json::json!(7);
        assert!(LatencyProfile::from_json(&v.to_string(), "p")
            .expect_err("version")
            .to_string()
            .contains("version 7"));
        let mut p = profile();
        p.router.samples_s[0] = 0.0;
        assert!(LatencyProfile::from_json(&p.to_json(), "p")
            .expect_err("zero")
            .to_string()
            .contains("router"));
        let e = profile().branch("c").expect_err("c").to_string();
        assert!(e.contains("it has: a, b"), "{e}");
    }

    #[test]
    fn version_one_reads_as_a_cpu_f32_batch_one_profile_and_version_two_needs_its_fields() {
        let mut v: serde_json::Value = serde_json::from_str(&profile().to_json()).expect("json");
        for f in V2_FIELDS {
            v.as_object_mut().expect("obj").remove(f);
        }
        let e = LatencyProfile::from_json(&v.to_string(), "v2.json")
            .expect_err("v2 without device_name")
            .to_string();
        assert!(e.contains("v2.json") && e.contains("device_name"), "{e}");
        v["version"] = serde_json::json!(1);
        let p = LatencyProfile::from_json(&v.to_string(), "v1.json").expect("v1");
        assert_eq!(p.version, PROFILE_VERSION);
        assert_eq!(
            (
                p.device_name.as_str(),
                p.dtype.as_str(),
                p.batch,
                p.synchronized
            ),
            ("unknown", "f32", 1, false)
        );
        assert_eq!(p.branches, profile().branches);
        let mut q = profile();
        q.dtype = "bf16".into();
        assert_eq!(q.label(), "measured (cpu bf16, 1 thread)");
        assert_eq!(profile().label(), "measured (cpu, 1 thread)");
    }
}
