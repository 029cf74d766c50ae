//! Runtime models (SPEC §6.3 "Runtime model"): how long one processed frame takes, per branch.
//!
//! * a constant;
//! * empirical samples drawn with replacement from a seeded generator, exactly as the toolkit's
//!   `np.random.seed(seed)` + `np.random.choice(samples)` per draw (see [`crate::rng`]);
//! * an explicit sequence of runtimes consumed in order (cross-language tests, replays);
//!
//! each divided by `perf_factor` (1.25 = 25 % faster). One draw is consumed per processed frame,
//! continuing across sequences; the dynamic rule uses [`RuntimeModel::mean_s`], the mean of the
//! samples after `perf_factor` (not of the draws).

use std::path::Path;

use serde_json::Value;

use crate::rng::{numpy_mean, NumpyRandomState};
use crate::StreamError;

/// Where the runtimes come from, in seconds before `perf_factor`.
#[derive(Debug, Clone, PartialEq)]
pub enum RuntimeSource {
    Const(f64),
    /// Drawn uniformly with replacement; `seed` seeds a numpy-compatible legacy `RandomState`.
    Empirical {
        samples: Vec<f64>,
        seed: u32,
    },
    /// Consumed in order, one per processed frame; running out is an error.
    Sequence(Vec<f64>),
}

/// A runtime model: a source and a speed-up factor.
#[derive(Debug, Clone, PartialEq)]
pub struct RuntimeModel {
    pub source: RuntimeSource,
    /// Every runtime is divided by this (the toolkit's `--perf-factor`); 1 = as measured.
    pub perf_factor: f64,
    /// The mean the dynamic rule uses, seconds after `perf_factor`, when it is not the mean of
    /// the values (a replayed sequence of draws from a larger sample set: upstream's rule uses
    /// the mean of the samples, not of the draws).
    pub mean_override: Option<f64>,
}

impl RuntimeModel {
    pub fn constant(seconds: f64) -> Self {
        Self {
            source: RuntimeSource::Const(seconds),
            perf_factor: 1.0,
            mean_override: None,
        }
    }
    pub fn empirical(samples: Vec<f64>, seed: u32) -> Self {
        Self {
            source: RuntimeSource::Empirical { samples, seed },
            perf_factor: 1.0,
            mean_override: None,
        }
    }
    pub fn sequence(values: Vec<f64>) -> Self {
        Self {
            source: RuntimeSource::Sequence(values),
            perf_factor: 1.0,
            mean_override: None,
        }
    }
    pub fn with_perf_factor(mut self, perf_factor: f64) -> Self {
        self.perf_factor = perf_factor;
        self
    }
    /// Set [`Self::mean_override`].
    pub fn with_mean(mut self, mean_s: f64) -> Self {
        self.mean_override = Some(mean_s);
        self
    }

    /// Check that every runtime is finite and positive (a zero runtime never lets the simulated
    /// clock leave the frame) and that `perf_factor` is finite and positive. `branch` names the
    /// model in messages.
    pub fn validate(&self, branch: &str) -> Result<(), StreamError> {
        let err = |m: String| {
            Err(StreamError::Runtime {
                branch: branch.to_string(),
                message: m,
            })
        };
        if !(self.perf_factor.is_finite() && self.perf_factor > 0.0) {
            return err(format!(
                "perf_factor must be finite and > 0, got {}",
                self.perf_factor
            ));
        }
        let values: &[f64] = match &self.source {
            RuntimeSource::Const(v) => std::slice::from_ref(v),
            RuntimeSource::Empirical { samples, .. } => samples,
            RuntimeSource::Sequence(v) => v,
        };
        if values.is_empty() {
            return err("no runtime samples".into());
        }
        if let Some(m) = self.mean_override {
            if !(m.is_finite() && m > 0.0) {
                return err(format!(
                    "mean runtime {m} s is not a positive finite number"
                ));
            }
        }
        if let Some((i, v)) = values
            .iter()
            .enumerate()
            .find(|(_, v)| !(v.is_finite() && **v > 0.0))
        {
            return err(format!(
                "runtime {v} s (entry {i}) is not a positive finite number of seconds"
            ));
        }
        Ok(())
    }

    /// The runtimes after `perf_factor` (the constant, the samples or the sequence).
    fn scaled(&self) -> Vec<f64> {
        let pf = self.perf_factor;
        match &self.source {
            RuntimeSource::Const(v) => vec![v / pf],
            RuntimeSource::Empirical { samples, .. } => samples.iter().map(|v| v / pf).collect(),
            RuntimeSource::Sequence(v) => v.iter().map(|x| x / pf).collect(),
        }
    }

    /// The mean runtime the dynamic rule uses: [`Self::mean_override`] if set, else the
    /// constant, or numpy's mean of the samples (or sequence) after `perf_factor`.
    pub fn mean_s(&self) -> f64 {
        self.mean_override
            .unwrap_or_else(|| numpy_mean(&self.scaled()))
    }

    /// A fresh draw state (the generator seeded, the sequence at its start).
    pub fn sampler(&self) -> RuntimeSampler {
        RuntimeSampler {
            values: self.scaled(),
            state: match &self.source {
                RuntimeSource::Const(_) => SamplerState::Const,
                RuntimeSource::Empirical { seed, .. } => {
                    SamplerState::Empirical(NumpyRandomState::new(*seed))
                }
                RuntimeSource::Sequence(_) => SamplerState::Sequence(0),
            },
            draws: 0,
        }
    }

    /// A short description for reports: `const 0.05 s`, `empirical 40 samples (seed 3)`, ...
    pub fn describe(&self) -> String {
        let base = match &self.source {
            RuntimeSource::Const(v) => format!("const {v} s"),
            RuntimeSource::Empirical { samples, seed } => {
                format!("empirical, {} samples, seed {seed}", samples.len())
            }
            RuntimeSource::Sequence(v) => format!("sequence of {} runtimes", v.len()),
        };
        if self.perf_factor == 1.0 {
            base
        } else {
            format!("{base} / perf_factor {}", self.perf_factor)
        }
    }
}

#[derive(Debug, Clone)]
enum SamplerState {
    Const,
    Empirical(NumpyRandomState),
    Sequence(usize),
}

/// The draw state of a [`RuntimeModel`].
#[derive(Debug, Clone)]
pub struct RuntimeSampler {
    values: Vec<f64>,
    state: SamplerState,
    draws: usize,
}

impl RuntimeSampler {
    /// The next runtime in seconds (after `perf_factor`), or `None` when a sequence is used up.
    pub fn draw(&mut self) -> Option<f64> {
        let v = match &mut self.state {
            SamplerState::Const => self.values[0],
            SamplerState::Empirical(rng) => rng.choice(&self.values)?,
            SamplerState::Sequence(i) => {
                let v = *self.values.get(*i)?;
                *i += 1;
                v
            }
        };
        self.draws += 1;
        Some(v)
    }

    /// How many runtimes have been drawn.
    pub fn draws(&self) -> usize {
        self.draws
    }
}

/// Runtime samples (seconds) for `branch` from a JSON value. Accepted layouts:
///
/// * a list of seconds: `[0.031, 0.029, ...]`;
/// * an object with `samples_s` (or `samples`): `{"samples_s": [...], ...}`;
/// * a latency profile ([`crate::profile::LatencyProfile`], `dyronet bench latency`): the
///   branch's forward samples plus its median decode/NMS;
/// * a streaming results file (`{"<seq>": {"timestamps": ..., "runtime": [...]}}`): the measured
///   `runtime` lists of all sequences, in sequence-name order.
pub fn samples_from_json(
    value: &Value,
    branch: &str,
    origin: &str,
) -> Result<Vec<f64>, StreamError> {
    let bad = |m: String| StreamError::Invalid(format!("{origin}: {m}"));
    let numbers = |v: &Value, what: &str| -> Result<Vec<f64>, StreamError> {
        let arr = v
            .as_array()
            .ok_or_else(|| bad(format!("{what} must be a list of seconds")))?;
        arr.iter()
            .enumerate()
            .map(|(i, x)| {
                x.as_f64()
                    .ok_or_else(|| bad(format!("{what}[{i}] = {x} is not a number")))
            })
            .collect()
    };
    match value {
        Value::Array(_) => numbers(value, "the runtime list"),
        Value::Object(m) => {
            if m.contains_key("format") || m.contains_key("branches") {
                let p = crate::profile::LatencyProfile::from_json(&value.to_string(), origin)?;
                return p
                    .branch_samples(branch, None)
                    .map_err(|e| bad(e.to_string()));
            }
            for key in ["samples_s", "samples"] {
                if let Some(v) = m.get(key) {
                    return numbers(v, key);
                }
            }
            if !m.is_empty() && m.values().all(|v| v.get("timestamps").is_some()) {
                let mut out = Vec::new();
                let mut seqs: Vec<(&String, &Value)> = m.iter().collect();
                seqs.sort_by(|a, b| a.0.cmp(b.0));
                for (seq, v) in seqs {
                    let r = v.get("runtime").ok_or_else(|| {
                        bad(format!(
                            "streaming results: sequence \"{seq}\" has no \"runtime\" list"
                        ))
                    })?;
                    out.extend(numbers(r, &format!("{seq}.runtime"))?);
                }
                return Ok(out);
            }
            Err(bad(
                "expected a list of seconds, {\"samples_s\": [...]}, a latency profile (dyronet bench latency) or a streaming results file"
                    .into(),
            ))
        }
        _ => Err(bad("expected a list or an object of runtime samples".into())),
    }
}

/// [`samples_from_json`] on a file.
pub fn samples_from_file(path: &Path, branch: &str) -> Result<Vec<f64>, StreamError> {
    let v: Value = dyronet_data::json::read(path)?;
    samples_from_json(&v, branch, &path.display().to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn perf_factor_divides_and_mean_uses_samples() {
        let m = RuntimeModel::constant(0.05).with_perf_factor(1.25);
        assert_eq!(m.mean_s(), 0.05 / 1.25);
        assert_eq!(m.sampler().draw(), Some(0.05 / 1.25));
        let e = RuntimeModel::empirical(vec![0.01, 0.03], 0);
        assert_eq!(e.mean_s(), 0.02);
        let mut s = e.sampler();
        for _ in 0..20 {
            let v = s.draw().expect("draw");
            assert!(v == 0.01 || v == 0.03);
        }
        assert_eq!(s.draws(), 20);
    }

    #[test]
    fn sequence_runs_out() {
        let mut s = RuntimeModel::sequence(vec![0.1, 0.2]).sampler();
        assert_eq!(s.draw(), Some(0.1));
        assert_eq!(s.draw(), Some(0.2));
        assert_eq!(s.draw(), None);
    }

    #[test]
    fn validation_names_the_bad_entry() {
        let e = RuntimeModel::empirical(vec![0.1, 0.0], 0)
            .validate("s")
            .expect_err("zero");
        assert!(e.to_string().contains("entry 1"), "{e}");
        assert!(RuntimeModel::constant(0.1)
            .with_perf_factor(0.0)
            .validate("s")
            .is_err());
        assert!(RuntimeModel::sequence(vec![]).validate("s").is_err());
    }

    #[test]
    fn sample_layouts() {
        let j = |s: &str| serde_json::from_str::<Value>(s).expect("json");
        assert_eq!(
            samples_from_json(&j("[0.1, 0.2]"), "a", "f").expect("list"),
            vec![0.1, 0.2]
        );
        assert_eq!(
            samples_from_json(&j(r#"{"samples_s": [0.3], "median_s": 0.3}"#), "a", "f")
                .expect("obj"),
            vec![0.3]
        );
        // A latency profile: forward + median decode/NMS; a loose {"branches": ...} is refused.
        let t = |v: &[f64]| crate::profile::Timing::of(v.to_vec());
        let p = crate::profile::LatencyProfile {
            format: crate::profile::PROFILE_FORMAT.into(),
            version: crate::profile::PROFILE_VERSION,
            device: "cpu".into(),
            device_name: "test".into(),
            dtype: "f32".into(),
            layout: "contiguous".into(),
            batch: 1,
            synchronized: false,
            threads: 1,
            size: [64, 96],
            runs: 1,
            warmup: 0,
            branches: [(
                "a".to_string(),
                crate::profile::BranchLatency {
                    mode: crate::profile::ForwardMode::Offline,
                    size: [64, 96],
                    forward: t(&[0.25, 0.5]),
                    support: None,
                    postprocess: t(&[0.125]),
                },
            )]
            .into(),
            router: t(&[0.001]),
            mean_diff: t(&[0.001]),
            derived: None,
        };
        let pj = j(&p.to_json());
        assert_eq!(
            samples_from_json(&pj, "a", "f").expect("profile"),
            vec![0.375, 0.625]
        );
        let e = samples_from_json(&pj, "c", "f").expect_err("missing");
        assert!(e.to_string().contains("it has: a"), "{e}");
        assert!(samples_from_json(&j(r#"{"branches": {"a": [0.4]}}"#), "a", "f").is_err());
        assert_eq!(
            samples_from_json(
                &j(r#"{"s2": {"timestamps": [1], "runtime": [0.7]}, "s1": {"timestamps": [1], "runtime": [0.6]}}"#),
                "a",
                "f"
            )
            .expect("results"),
            vec![0.6, 0.7]
        );
        assert!(samples_from_json(&j(r#"{"x": 1}"#), "a", "f").is_err());
        assert!(samples_from_json(&j(r#"[0.1, "x"]"#), "a", "f").is_err());
    }
}
