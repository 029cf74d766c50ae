//! Branch-selection policies: which branch of the model bank processes a frame.
//!
//! The simulator consults the policy once per *candidate* frame (the latest available frame, or
//! every frame with infinite GPUs), before the skip rules, because the dynamic rule needs the
//! chosen branch's mean runtime. A frame the schedule then skips discards the choice.
//! The router, MoE and mean-difference policies live with the router; here are the general ones.

use std::collections::{BTreeMap, HashMap};

use crate::StreamError;

/// What a policy knows about a candidate frame.
#[derive(Debug, Clone, Copy)]
pub struct FrameContext<'a> {
    /// Position of the sequence in the annotations' `sequences`.
    pub sequence_index: usize,
    pub sequence: &'a str,
    /// Frame index within the sequence (position in file order).
    pub frame: usize,
    pub n_frames: usize,
    pub image_id: i64,
    /// The stream clock when the frame is considered, seconds since the sequence started.
    pub time_s: f64,
    /// The last frame of this sequence that was processed and the branch that processed it.
    pub previous: Option<(usize, usize)>,
    /// Caller-supplied per-frame features (see [`FrameFeatures`]), if any.
    pub features: Option<&'a [f64]>,
    /// The branch names, indexed as the policy's answer.
    pub branches: &'a [String],
}

/// Picks a branch (an index into [`FrameContext::branches`]) per candidate frame.
pub trait Policy {
    /// A short name for reports (`fixed:yolox_s`, `random(seed 0)`).
    fn name(&self) -> String;
    /// Called at the start of every sequence, before its first frame.
    fn start_sequence(&mut self, _sequence_index: usize, _sequence: &str, _n_frames: usize) {}
    /// The branch for this frame.
    fn choose(&mut self, ctx: &FrameContext<'_>) -> Result<usize, StreamError>;
}

/// Per-frame features a caller supplies to the policy (frame-difference statistics, ego speed,
/// router inputs ...), keyed by image id.
pub trait FrameFeatures {
    fn features(&self, image_id: i64) -> Option<&[f64]>;
}

/// No features.
#[derive(Debug, Clone, Copy, Default)]
pub struct NoFeatures;

impl FrameFeatures for NoFeatures {
    fn features(&self, _image_id: i64) -> Option<&[f64]> {
        None
    }
}

impl FrameFeatures for BTreeMap<i64, Vec<f64>> {
    fn features(&self, image_id: i64) -> Option<&[f64]> {
        self.get(&image_id).map(Vec::as_slice)
    }
}

impl FrameFeatures for HashMap<i64, Vec<f64>> {
    fn features(&self, image_id: i64) -> Option<&[f64]> {
        self.get(&image_id).map(Vec::as_slice)
    }
}

/// Always the same branch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FixedPolicy(pub usize);

impl Policy for FixedPolicy {
    fn name(&self) -> String {
        format!("fixed:{}", self.0)
    }
    fn choose(&mut self, _ctx: &FrameContext<'_>) -> Result<usize, StreamError> {
        Ok(self.0)
    }
}

/// A uniformly random branch per frame ([`crate::strategy::random_branch`]): keyed by (seed,
/// sequence index, frame index), so the same seed picks the same branch for the same frame in
/// every command and whichever frames the schedule skips.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RandomPolicy {
    seed: u64,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> Self {
        Self { seed }
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> String {
        format!("random:{}", self.seed)
    }
    fn choose(&mut self, ctx: &FrameContext<'_>) -> Result<usize, StreamError> {
        if ctx.branches.is_empty() {
            return Err(StreamError::Policy {
                policy: self.name(),
                message: "no branches to choose from".into(),
            });
        }
        Ok(crate::strategy::random_branch(
            self.seed,
            ctx.sequence_index,
            ctx.frame,
            ctx.branches.len(),
        ))
    }
}

/// A precomputed choice per image id (an oracle computed offline, a router's cached decisions),
/// with an optional fallback for frames the table does not list.
#[derive(Debug, Clone, Default)]
pub struct TablePolicy {
    pub name: String,
    pub table: HashMap<i64, usize>,
    pub fallback: Option<usize>,
}

impl Policy for TablePolicy {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn choose(&mut self, ctx: &FrameContext<'_>) -> Result<usize, StreamError> {
        self.table
            .get(&ctx.image_id)
            .copied()
            .or(self.fallback)
            .ok_or_else(|| StreamError::Policy {
                policy: self.name.clone(),
                message: format!(
                    "no branch for image id {} (sequence \"{}\", frame {}) and no fallback",
                    ctx.image_id, ctx.sequence, ctx.frame
                ),
            })
    }
}

impl TablePolicy {
    /// From the `table:FILE.json` format, `{"<image_id>": "NAME", ..., "default": "NAME"}`:
    /// branch names among `names`, an optional fallback under `"default"`. `origin` names the
    /// table in messages and in the policy's name (`table:ORIGIN`).
    pub fn from_json(
        v: &serde_json::Value,
        names: &[String],
        origin: &str,
    ) -> Result<Self, StreamError> {
        let bad = |m: String| StreamError::invalid(format!("{origin}: {m}"));
        let m = v
            .as_object()
            .ok_or_else(|| bad("expected an object {\"<image_id>\": \"NAME\"}".into()))?;
        let mut table = HashMap::with_capacity(m.len());
        let mut fallback = None;
        for (k, b) in m {
            let b = b
                .as_str()
                .ok_or_else(|| bad(format!("\"{k}\": the value must be a branch name")))?;
            let bi = crate::strategy::BranchRef::Name(b.to_string())
                .resolve(names)
                .map_err(|e| bad(format!("\"{k}\": {e}")))?;
            if k == "default" {
                fallback = Some(bi);
            } else {
                let id = k
                    .parse::<i64>()
                    .map_err(|_| bad(format!("key \"{k}\" is not an image id")))?;
                table.insert(id, bi);
            }
        }
        Ok(Self {
            name: format!("table:{origin}"),
            table,
            fallback,
        })
    }

    /// [`Self::from_json`] on a file.
    pub fn read(path: &std::path::Path, names: &[String]) -> Result<Self, StreamError> {
        let v: serde_json::Value = dyronet_data::json::read(path)?;
        Self::from_json(&v, names, &path.display().to_string())
    }

    /// The `table:FILE.json` format ([`Self::from_json`]) with the branch `names`.
    pub fn to_json(&self, names: &[String]) -> Result<serde_json::Value, StreamError> {
        let name = |b: usize| {
            names.get(b).cloned().ok_or_else(|| {
                StreamError::invalid(format!(
                    "{}: branch {b}, but there are {} branches",
                    self.name,
                    names.len()
                ))
            })
        };
        let mut ids: Vec<(&i64, &usize)> = self.table.iter().collect();
        ids.sort_unstable();
        let mut m = serde_json::Map::new();
        for (id, &b) in ids {
            m.insert(id.to_string(), serde_json::Value::String(name(b)?));
        }
        if let Some(b) = self.fallback {
            m.insert("default".into(), serde_json::Value::String(name(b)?));
        }
        Ok(serde_json::Value::Object(m))
    }
}

/// A policy from a closure (tests, oracles that look at the ground truth, experiments).
pub struct FnPolicy<F> {
    pub name: String,
    pub f: F,
}

impl<F> std::fmt::Debug for FnPolicy<F> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FnPolicy")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

impl<F> FnPolicy<F>
where
    F: FnMut(&FrameContext<'_>) -> usize,
{
    pub fn new(name: impl Into<String>, f: F) -> Self {
        Self {
            name: name.into(),
            f,
        }
    }
}

impl<F> Policy for FnPolicy<F>
where
    F: FnMut(&FrameContext<'_>) -> usize,
{
    fn name(&self) -> String {
        self.name.clone()
    }
    fn choose(&mut self, ctx: &FrameContext<'_>) -> Result<usize, StreamError> {
        Ok((self.f)(ctx))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx<'a>(branches: &'a [String], image_id: i64) -> FrameContext<'a> {
        FrameContext {
            sequence_index: 0,
            sequence: "s",
            frame: 0,
            n_frames: 1,
            image_id,
            time_s: 0.0,
            previous: None,
            features: None,
            branches,
        }
    }

    #[test]
    fn random_is_keyed_by_the_frame_not_the_call() {
        let b: Vec<String> = ["a", "b", "c"].iter().map(|s| s.to_string()).collect();
        let at = |frame: usize| FrameContext {
            frame,
            ..ctx(&b, 0)
        };
        let mut p = RandomPolicy::new(7);
        let every: Vec<usize> = (0..300)
            .map(|f| p.choose(&at(f)).expect("choose"))
            .collect();
        // Asking only for every third frame (a schedule that skips) gives the same branches.
        let mut q = RandomPolicy::new(7);
        for f in (0..300).step_by(3) {
            assert_eq!(q.choose(&at(f)).expect("choose"), every[f], "frame {f}");
        }
        for k in 0..3 {
            let n = every.iter().filter(|&&x| x == k).count();
            assert!((60..140).contains(&n), "branch {k} chosen {n} / 300 times");
        }
    }

    #[test]
    fn table_uses_fallback_or_fails() {
        let b = vec!["a".to_string(), "b".to_string()];
        let mut p = TablePolicy {
            name: "oracle".into(),
            table: HashMap::from([(5, 1)]),
            fallback: None,
        };
        assert_eq!(p.choose(&ctx(&b, 5)).expect("listed"), 1);
        assert!(p.choose(&ctx(&b, 6)).is_err());
        p.fallback = Some(0);
        assert_eq!(p.choose(&ctx(&b, 6)).expect("fallback"), 0);
    }

    #[test]
    fn table_json_round_trips_and_names_its_errors() {
        let names = vec!["fast".to_string(), "slow".to_string()];
        let v = serde_json::json!({"3": "slow", "12": "fast", "default": "fast"});
        let p = TablePolicy::from_json(&v, &names, "t.json").expect("table");
        assert_eq!(p.table, HashMap::from([(3, 1), (12, 0)]));
        assert_eq!(p.fallback, Some(0));
        assert_eq!(p.name, "table:t.json");
        assert_eq!(p.to_json(&names).expect("json"), v);
        for (bad, want) in [
            (serde_json::json!([1]), "expected an object"),
            (
                serde_json::json!({"x": "fast"}),
                "key \"x\" is not an image id",
            ),
            (serde_json::json!({"1": 0}), "must be a branch name"),
            (serde_json::json!({"1": "medium"}), "no branch \"medium\""),
        ] {
            let e = TablePolicy::from_json(&bad, &names, "t.json")
                .expect_err(want)
                .to_string();
            assert!(e.contains("t.json") && e.contains(want), "{e}");
        }
        let three = TablePolicy {
            table: HashMap::from([(1, 2)]),
            ..TablePolicy::default()
        };
        assert!(three.to_json(&names).is_err());
    }
}
