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

/// The per-image field [`StatePolicy`] reads by default: the synthetic world's motion state
/// (`stop`, `straight`, `turning`), written per image into the Argoverse-HD-format annotations.
pub const MOTION_STATE_FIELD: &str = "motion_state";

/// A branch per *state* of the frame, from a per-state table: the state is a string field of the
/// image's annotation record (`motion_state` in the synthetic world). A policy that is told the
/// ego's motion state rather than inferring it from the frames: an upper reference for a router
/// that would have to infer it.
#[derive(Debug, Clone, Default)]
pub struct StatePolicy {
    pub name: String,
    /// The image field the states come from (for messages).
    pub field: String,
    /// Each image's state (images without the field are absent).
    pub states: HashMap<i64, String>,
    /// State → branch.
    pub table: BTreeMap<String, usize>,
    /// For images without a state, or with a state the table does not list.
    pub fallback: Option<usize>,
}

/// Each image's value of the string field `field` in `gt` (images without it, or with a value
/// that is not a string, are left out).
pub fn image_states(gt: &dyronet_data::CocoGt, field: &str) -> HashMap<i64, String> {
    gt.images
        .iter()
        .filter_map(|im| {
            im.extra
                .get(field)
                .and_then(serde_json::Value::as_str)
                .map(|s| (im.id, s.to_string()))
        })
        .collect()
}

impl Policy for StatePolicy {
    fn name(&self) -> String {
        self.name.clone()
    }
    fn choose(&mut self, ctx: &FrameContext<'_>) -> Result<usize, StreamError> {
        let state = self.states.get(&ctx.image_id);
        if let Some(b) = state.and_then(|s| self.table.get(s)).copied() {
            return Ok(b);
        }
        self.fallback.ok_or_else(|| StreamError::Policy {
            policy: self.name.clone(),
            message: match state {
                None => format!(
                    "image id {} (sequence \"{}\", frame {}) has no \"{}\" in the annotations, and the table has no \"default\"",
                    ctx.image_id, ctx.sequence, ctx.frame, self.field
                ),
                Some(s) => format!(
                    "image id {} (sequence \"{}\", frame {}) has {} \"{s}\", which the table does not list ({}), and the table has no \"default\"",
                    ctx.image_id,
                    ctx.sequence,
                    ctx.frame,
                    self.field,
                    self.table.keys().cloned().collect::<Vec<_>>().join(", ")
                ),
            },
        })
    }
}

/// The `state-table:FILE.json` format: a branch name per state of an image field.
///
/// ```json
/// {"field": "motion_state",
///  "branches": {"stop": "tiny", "straight": "tiny", "turning": "nano"},
///  "default": "nano",
///  "counts": {"stop": {"nano": 12, "tiny": 40}, ...},
///  "derived_from": {...}}
/// ```
///
/// `field` defaults to `motion_state`; `default` (the branch of images without a listed state) is
/// optional; `counts` (the decisions per state and branch the table was derived from, see
/// [`StateTable::derive`]) and `derived_from` (free-form provenance) are informational.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct StateTable {
    pub field: String,
    pub branches: BTreeMap<String, String>,
    pub default: Option<String>,
    pub counts: BTreeMap<String, BTreeMap<String, usize>>,
    pub derived_from: Option<serde_json::Value>,
}

impl StateTable {
    /// Per state, the branch most of `decisions` (image id → branch name, e.g. the streaming
    /// oracle's `--save-table`) chose on the images of that state (`states`, image id → state);
    /// a tie goes to the branch that comes first in `faster_first` (the branches, fastest first).
    /// Every decided image must have a state and every decided branch must be in `faster_first`:
    /// a decision table and annotations of different worlds are refused rather than half-used.
    pub fn derive(
        field: &str,
        decisions: &BTreeMap<i64, String>,
        states: &HashMap<i64, String>,
        faster_first: &[String],
    ) -> Result<Self, StreamError> {
        let mut counts: BTreeMap<String, BTreeMap<String, usize>> = BTreeMap::new();
        for (id, b) in decisions {
            if !faster_first.contains(b) {
                return Err(StreamError::invalid(format!(
                    "image id {id}: branch \"{b}\" is none of {}",
                    faster_first.join(", ")
                )));
            }
            let s = states.get(id).ok_or_else(|| {
                StreamError::invalid(format!(
                    "image id {id} is decided but has no \"{field}\" in the annotations (another world's decisions?)"
                ))
            })?;
            *counts
                .entry(s.clone())
                .or_default()
                .entry(b.clone())
                .or_insert(0) += 1;
        }
        if counts.is_empty() {
            return Err(StreamError::invalid("no decisions to derive a table from"));
        }
        let branches = counts
            .iter()
            .map(|(s, c)| {
                // The first branch (fastest first) with the highest count.
                let mut best: Option<(&String, usize)> = None;
                for b in faster_first {
                    let n = c.get(b).copied().unwrap_or(0);
                    if best.is_none_or(|(_, m)| n > m) {
                        best = Some((b, n));
                    }
                }
                let (b, _) = best.expect("at least one branch");
                (s.clone(), b.clone())
            })
            .collect();
        Ok(Self {
            field: field.to_string(),
            branches,
            default: None,
            counts,
            derived_from: None,
        })
    }

    /// From the JSON format (see [`StateTable`]); `origin` names the file in messages.
    pub fn from_json(v: &serde_json::Value, origin: &str) -> Result<Self, StreamError> {
        let bad = |m: String| StreamError::invalid(format!("{origin}: {m}"));
        let m = v.as_object().ok_or_else(|| {
            bad("expected an object {\"field\": \"motion_state\", \"branches\": {\"STATE\": \"BRANCH\"}}".into())
        })?;
        let mut t = Self {
            field: MOTION_STATE_FIELD.to_string(),
            ..Self::default()
        };
        for (k, x) in m {
            match k.as_str() {
                "field" => {
                    t.field = x
                        .as_str()
                        .ok_or_else(|| bad("\"field\" must be a string".into()))?
                        .to_string()
                }
                "branches" => {
                    let o = x.as_object().ok_or_else(|| {
                        bad("\"branches\" must be an object {\"STATE\": \"BRANCH\"}".into())
                    })?;
                    for (s, b) in o {
                        let b = b.as_str().ok_or_else(|| {
                            bad(format!("branches.\"{s}\": the value must be a branch name"))
                        })?;
                        t.branches.insert(s.clone(), b.to_string());
                    }
                }
                "default" => {
                    t.default = Some(
                        x.as_str()
                            .ok_or_else(|| bad("\"default\" must be a branch name".into()))?
                            .to_string(),
                    )
                }
                "counts" => {
                    t.counts = serde_json::from_value(x.clone()).map_err(|e| {
                        bad(format!("\"counts\" must be {{\"STATE\": {{\"BRANCH\": N}}}}: {e}"))
                    })?
                }
                "derived_from" => t.derived_from = Some(x.clone()),
                other => {
                    return Err(bad(format!(
                        "unknown key \"{other}\" (keys: field, branches, default, counts, derived_from)"
                    )))
                }
            }
        }
        if t.branches.is_empty() && t.default.is_none() {
            return Err(bad(
                "\"branches\" is missing or empty, and there is no \"default\"".into(),
            ));
        }
        Ok(t)
    }

    /// The JSON format (see [`StateTable`]).
    pub fn to_json(&self) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        m.insert("field".into(), self.field.clone().into());
        m.insert("branches".into(), serde_json::json!(self.branches));
        if let Some(d) = &self.default {
            m.insert("default".into(), d.clone().into());
        }
        if !self.counts.is_empty() {
            m.insert("counts".into(), serde_json::json!(self.counts));
        }
        if let Some(d) = &self.derived_from {
            m.insert("derived_from".into(), d.clone());
        }
        serde_json::Value::Object(m)
    }

    /// [`Self::from_json`] on a file.
    pub fn read(path: &std::path::Path) -> Result<Self, StreamError> {
        let v: serde_json::Value = dyronet_data::json::read(path)?;
        Self::from_json(&v, &path.display().to_string())
    }

    /// The policy of this table over the branches `names`, reading each image's state from
    /// `gt`'s image records; `origin` names the table (`state-table:ORIGIN`).
    pub fn policy(
        &self,
        names: &[String],
        gt: &dyronet_data::CocoGt,
        origin: &str,
    ) -> Result<StatePolicy, StreamError> {
        let resolve = |what: &str, b: &str| {
            crate::strategy::BranchRef::Name(b.to_string())
                .resolve(names)
                .map_err(|e| StreamError::invalid(format!("{origin}: {what}: {e}")))
        };
        let table = self
            .branches
            .iter()
            .map(|(s, b)| Ok((s.clone(), resolve(&format!("branches.\"{s}\""), b)?)))
            .collect::<Result<BTreeMap<_, _>, StreamError>>()?;
        let fallback = self
            .default
            .as_deref()
            .map(|b| resolve("\"default\"", b))
            .transpose()?;
        Ok(StatePolicy {
            name: format!("state-table:{origin}"),
            field: self.field.clone(),
            states: image_states(gt, &self.field),
            table,
            fallback,
        })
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

    fn gt_with_states(states: &[(i64, Option<&str>)]) -> dyronet_data::CocoGt {
        let images: Vec<serde_json::Value> = states
            .iter()
            .map(|(id, s)| match s {
                Some(s) => serde_json::json!({"id": id, "motion_state": s, "ego_speed_mps": 3.0}),
                None => serde_json::json!({"id": id}),
            })
            .collect();
        let v = serde_json::json!({"images": images, "annotations": [], "categories": []});
        dyronet_data::CocoGt::from_json_str("t.json", &v.to_string()).expect("gt")
    }

    #[test]
    fn state_table_takes_each_states_majority_and_ties_go_to_the_faster_branch() {
        // Worked out by hand: stop 3 tiny / 1 nano → tiny; straight 2 / 2 → a tie → nano (the
        // faster, first in `faster_first`); turning 1 tiny / 2 nano → nano; parked 1 tiny → tiny.
        let decided = [
            (1, "stop", "tiny"),
            (2, "stop", "tiny"),
            (3, "stop", "nano"),
            (4, "stop", "tiny"),
            (5, "straight", "tiny"),
            (6, "straight", "nano"),
            (7, "straight", "tiny"),
            (8, "straight", "nano"),
            (9, "turning", "nano"),
            (10, "turning", "tiny"),
            (11, "turning", "nano"),
            (12, "parked", "tiny"),
        ];
        let decisions: BTreeMap<i64, String> = decided
            .iter()
            .map(|&(i, _, b)| (i, b.to_string()))
            .collect();
        let states: HashMap<i64, String> = decided
            .iter()
            .map(|&(i, s, _)| (i, s.to_string()))
            .collect();
        let fast = vec!["nano".to_string(), "tiny".to_string()];
        let t = StateTable::derive("motion_state", &decisions, &states, &fast).expect("derive");
        let want: BTreeMap<String, String> = [
            ("parked", "tiny"),
            ("stop", "tiny"),
            ("straight", "nano"),
            ("turning", "nano"),
        ]
        .iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
        assert_eq!(t.branches, want);
        assert_eq!(t.counts["stop"]["tiny"], 3);
        assert_eq!(t.counts["stop"]["nano"], 1);
        assert_eq!(t.counts["straight"]["nano"], 2);
        assert!(!t.counts["parked"].contains_key("nano"));
        // With the speed order the other way round the tie flips, nothing else does.
        let slow_first = vec!["tiny".to_string(), "nano".to_string()];
        let u = StateTable::derive("motion_state", &decisions, &states, &slow_first).expect("u");
        assert_eq!(u.branches["straight"], "tiny");
        assert_eq!(u.branches["turning"], "nano");
        // Another world's decisions (an image without a state), an unknown branch, nothing.
        let mut other = decisions.clone();
        other.insert(99, "nano".into());
        let e = StateTable::derive("motion_state", &other, &states, &fast)
            .expect_err("no state")
            .to_string();
        assert!(
            e.contains("image id 99") && e.contains("motion_state"),
            "{e}"
        );
        let mut odd = decisions.clone();
        odd.insert(1, "small".into());
        let e = StateTable::derive("motion_state", &odd, &states, &fast)
            .expect_err("branch")
            .to_string();
        assert!(e.contains("\"small\"") && e.contains("nano, tiny"), "{e}");
        assert!(StateTable::derive("motion_state", &BTreeMap::new(), &states, &fast).is_err());
    }

    #[test]
    fn state_table_json_round_trips_and_names_its_errors() {
        let v = serde_json::json!({
            "field": "motion_state",
            "branches": {"stop": "slow", "turning": "fast"},
            "default": "fast",
            "counts": {"stop": {"slow": 4}, "turning": {"fast": 2, "slow": 1}},
        });
        let t = StateTable::from_json(&v, "s.json").expect("table");
        assert_eq!(t.branches["stop"], "slow");
        assert_eq!(t.default.as_deref(), Some("fast"));
        assert_eq!(t.counts["turning"]["slow"], 1);
        assert_eq!(t.to_json(), v);
        // The field defaults to motion_state.
        let d = StateTable::from_json(&serde_json::json!({"branches": {"stop": "fast"}}), "d")
            .expect("default field");
        assert_eq!(d.field, "motion_state");
        for (bad, want) in [
            (serde_json::json!([1]), "expected an object"),
            (serde_json::json!({"branches": {}}), "missing or empty"),
            (
                serde_json::json!({"branches": {"stop": 1}}),
                "must be a branch name",
            ),
            (
                serde_json::json!({"branch": {"stop": "fast"}}),
                "unknown key \"branch\"",
            ),
            (
                serde_json::json!({"branches": {"stop": "fast"}, "counts": [1]}),
                "\"counts\" must be",
            ),
        ] {
            let e = StateTable::from_json(&bad, "s.json")
                .expect_err(want)
                .to_string();
            assert!(e.contains("s.json") && e.contains(want), "{e}");
        }
        // A branch the bank does not have is refused when the policy is built.
        let gt = gt_with_states(&[(1, Some("stop"))]);
        let names = vec!["fast".to_string(), "mid".to_string()];
        let e = t
            .policy(&names, &gt, "s.json")
            .expect_err("slow")
            .to_string();
        assert!(
            e.contains("s.json") && e.contains("no branch \"slow\""),
            "{e}"
        );
    }

    #[test]
    fn state_policy_reads_the_state_per_image_and_fails_clearly_without_one() {
        let names = vec!["nano".to_string(), "tiny".to_string()];
        let gt = gt_with_states(&[
            (10, Some("stop")),
            (11, Some("turning")),
            (12, Some("straight")),
            (13, None),
            (14, Some("reversing")),
        ]);
        let t = StateTable::from_json(
            &serde_json::json!({"branches": {"stop": "tiny", "straight": "tiny", "turning": "nano"}}),
            "s.json",
        )
        .expect("table");
        let mut p = t.policy(&names, &gt, "s.json").expect("policy");
        assert_eq!(p.name(), "state-table:s.json");
        assert_eq!(p.choose(&ctx(&names, 10)).expect("stop"), 1);
        assert_eq!(p.choose(&ctx(&names, 11)).expect("turning"), 0);
        assert_eq!(p.choose(&ctx(&names, 12)).expect("straight"), 1);
        let e = p
            .choose(&ctx(&names, 13))
            .expect_err("no state")
            .to_string();
        assert!(
            e.contains("image id 13")
                && e.contains("no \"motion_state\"")
                && e.contains("no \"default\""),
            "{e}"
        );
        let e = p
            .choose(&ctx(&names, 14))
            .expect_err("unlisted")
            .to_string();
        assert!(
            e.contains("\"reversing\"") && e.contains("stop, straight, turning"),
            "{e}"
        );
        // With a default both go to it.
        let mut t = t;
        t.default = Some("nano".into());
        let mut p = t.policy(&names, &gt, "s.json").expect("policy");
        assert_eq!(p.choose(&ctx(&names, 13)).expect("default"), 0);
        assert_eq!(p.choose(&ctx(&names, 14)).expect("default"), 0);
        assert_eq!(p.choose(&ctx(&names, 10)).expect("stop"), 1);
        assert_eq!(image_states(&gt, "motion_state").len(), 4);
    }
}
