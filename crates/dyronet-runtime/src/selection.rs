//! Which branch a run chose: the share of samples (frames) per branch, overall and per
//! `motion_state` value ([`crate::frameset::motion_state`]).

use std::collections::BTreeMap;

use serde::Serialize;

/// Share of samples per branch, overall and per `motion_state` value.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Selection {
    pub counts: Vec<usize>,
    pub by_motion_state: BTreeMap<String, Vec<usize>>,
}

impl Selection {
    pub fn new(k: usize) -> Self {
        Self {
            counts: vec![0; k],
            by_motion_state: BTreeMap::new(),
        }
    }

    pub fn add(&mut self, branch: usize, motion: Option<&str>) {
        self.counts[branch] += 1;
        if let Some(m) = motion {
            let k = self.counts.len();
            self.by_motion_state
                .entry(m.to_string())
                .or_insert_with(|| vec![0; k])[branch] += 1;
        }
    }

    fn shares(c: &[usize]) -> Vec<f64> {
        let n: usize = c.iter().sum();
        c.iter().map(|&x| x as f64 / n.max(1) as f64).collect()
    }

    /// `{"share": [...], "by_motion_state": {"state": [...]}, "counts": [...]}`.
    pub fn to_json(&self) -> serde_json::Value {
        let by: serde_json::Map<String, serde_json::Value> = self
            .by_motion_state
            .iter()
            .map(|(k, v)| (k.clone(), serde_json::json!(Self::shares(v))))
            .collect();
        serde_json::json!({"counts": self.counts, "share": Self::shares(&self.counts), "by_motion_state": by})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_overall_and_per_motion_state() {
        let mut s = Selection::new(2);
        s.add(0, Some("stop"));
        s.add(1, Some("turning"));
        s.add(1, None);
        s.add(1, Some("turning"));
        let j = s.to_json();
        assert_eq!(j["counts"], serde_json::json!([1, 3]));
        assert_eq!(j["share"], serde_json::json!([0.25, 0.75]));
        assert_eq!(j["by_motion_state"]["stop"], serde_json::json!([1.0, 0.0]));
        assert_eq!(
            j["by_motion_state"]["turning"],
            serde_json::json!([0.0, 1.0])
        );
    }
}
