//! The streaming output file (SPEC §7.2): per sequence, timestamped outputs with their input frame.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{json, DataError};

/// The detections of one output, in original-image pixels.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StreamOutput {
    /// `[x1, y1, x2, y2]` per box.
    pub bboxes_ltrb: Vec<[f64; 4]>,
    pub scores: Vec<f64>,
    /// Category ids (Argoverse-HD: 0..7).
    pub labels: Vec<i64>,
}

/// All outputs of one sequence, in completion order.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SequenceOutputs {
    /// Completion time of each output, f64 seconds since the sequence started, non-decreasing.
    pub timestamps: Vec<f64>,
    /// Frame index (position within the sequence) each output was computed from.
    pub input_fidx: Vec<i64>,
    /// Seconds spent on each output (optional, informational).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub runtime: Option<Vec<f64>>,
    pub results: Vec<StreamOutput>,
}

/// A whole `results.json`: sequence name → outputs.
pub type StreamResults = BTreeMap<String, SequenceOutputs>;

/// Read a `results.json` file.
pub fn read_results(path: &Path) -> Result<StreamResults, DataError> {
    json::read(path)
}

impl SequenceOutputs {
    /// Check lengths, ordering and ranges. `n_frames` is the sequence length; `origin` names the
    /// file and sequence in messages.
    pub fn validate(&self, n_frames: usize, origin: &str) -> Result<(), DataError> {
        let err = |m: String| Err(DataError::invalid(origin, m));
        let n = self.timestamps.len();
        if self.input_fidx.len() != n || self.results.len() != n {
            return err(format!(
                "timestamps ({n}), input_fidx ({}) and results ({}) must have the same length",
                self.input_fidx.len(),
                self.results.len()
            ));
        }
        if let Some(r) = &self.runtime {
            if r.len() != n {
                return err(format!("runtime has {} entries, timestamps {n}", r.len()));
            }
        }
        for (j, &t) in self.timestamps.iter().enumerate() {
            if !t.is_finite() {
                return err(format!("timestamps[{j}] = {t} is not finite"));
            }
            if j > 0 && t < self.timestamps[j - 1] {
                return err(format!(
                    "timestamps[{j}] = {t} is earlier than timestamps[{}] = {}: timestamps must be non-decreasing",
                    j - 1,
                    self.timestamps[j - 1]
                ));
            }
        }
        for (j, &k) in self.input_fidx.iter().enumerate() {
            if k < 0 || k as u64 >= n_frames as u64 {
                return err(format!(
                    "input_fidx[{j}] = {k} is outside the sequence's {n_frames} frames"
                ));
            }
        }
        for (j, o) in self.results.iter().enumerate() {
            if o.scores.len() != o.bboxes_ltrb.len() || o.labels.len() != o.bboxes_ltrb.len() {
                return err(format!(
                    "results[{j}]: bboxes_ltrb ({}), scores ({}) and labels ({}) must have the same length",
                    o.bboxes_ltrb.len(),
                    o.scores.len(),
                    o.labels.len()
                ));
            }
        }
        Ok(())
    }
}
