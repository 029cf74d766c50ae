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
//! {"format": "dyronet-latency-profile", "version": 1, "device": "cpu", "threads": 1,
//!  "size": [600, 960], "runs": 50, "warmup": 10,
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
/// The profile layout this build reads and writes.
pub const PROFILE_VERSION: u32 = 1;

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
    /// `cpu`, `cuda:0`, ...
    pub device: String,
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
                if ver != u64::from(PROFILE_VERSION) {
                    return Err(StreamError::invalid(format!(
                        "{origin}: profile version {ver}; this build reads version {PROFILE_VERSION} (measure it again with `dyronet bench latency`)"
                    )));
                }
            }
        }
        let p: Self = serde_json::from_str(text)
            .map_err(|e| StreamError::invalid(format!("{origin}: {e}")))?;
        p.validate(origin)?;
        Ok(p)
    }

    /// [`Self::from_json`] on a file.
    pub fn read(path: &Path) -> Result<Self, StreamError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| StreamError::invalid(format!("{}: {e}", path.display())))?;
        Self::from_json(&text, &path.display().to_string())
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
            threads: 1,
            size: [64, 96],
            runs: 2,
            warmup: 1,
            branches: BTreeMap::from([("a".into(), b(&[0.02, 0.04])), ("b".into(), b(&[0.1]))]),
            router: timing(&[0.001]),
            mean_diff: timing(&[0.0005]),
        }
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
}
