//! COCOeval parameters (`pycocotools.cocoeval.Params`, iouType `bbox`).

use serde::Serialize;

/// An area range: inclusive at both ends, measured on the GT `area` field (detections: `w * h`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AreaRange {
    pub label: String,
    pub lo: f64,
    pub hi: f64,
}

impl AreaRange {
    pub fn new(label: &str, lo: f64, hi: f64) -> Self {
        Self {
            label: label.to_string(),
            lo,
            hi,
        }
    }

    /// pycocotools: `area < aRng[0] or area > aRng[1]`.
    #[inline]
    pub fn excludes(&self, area: f64) -> bool {
        area < self.lo || area > self.hi
    }
}

/// Evaluation parameters. [`Params::default`] is pycocotools' default for bbox.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Params {
    /// IoU thresholds (at most 16; the fast matcher keeps one bit per threshold).
    pub iou_thrs: Vec<f64>,
    /// Recall thresholds.
    pub rec_thrs: Vec<f64>,
    /// Increasing; the last one is the per-(image, category) cut applied before matching.
    pub max_dets: Vec<usize>,
    pub area_rngs: Vec<AreaRange>,
}

/// The most IoU thresholds [`Params`] may hold.
pub const MAX_IOU_THRESHOLDS: usize = 16;

impl Default for Params {
    fn default() -> Self {
        Self {
            iou_thrs: linspace(0.5, 0.95, 10),
            rec_thrs: linspace(0.0, 1.0, 101),
            max_dets: vec![1, 10, 100],
            area_rngs: vec![
                AreaRange::new("all", 0.0, 1e10),
                AreaRange::new("small", 0.0, 1024.0),
                AreaRange::new("medium", 1024.0, 9216.0),
                AreaRange::new("large", 9216.0, 1e10),
            ],
        }
    }
}

impl Params {
    pub fn max_det(&self) -> usize {
        self.max_dets.last().copied().unwrap_or(0)
    }

    /// Check the invariants the evaluator relies on.
    pub fn check(&self) -> Result<(), String> {
        if self.iou_thrs.is_empty() || self.iou_thrs.len() > MAX_IOU_THRESHOLDS {
            return Err(format!(
                "need 1..={MAX_IOU_THRESHOLDS} IoU thresholds, got {}",
                self.iou_thrs.len()
            ));
        }
        if self.rec_thrs.is_empty() {
            return Err("need at least one recall threshold".into());
        }
        if self.rec_thrs.windows(2).any(|w| w[0] > w[1]) {
            return Err("recall thresholds must be increasing".into());
        }
        if self.max_dets.is_empty() || self.max_dets.windows(2).any(|w| w[0] > w[1]) {
            return Err(format!(
                "maxDets must be non-empty and increasing, got {:?}",
                self.max_dets
            ));
        }
        if self.area_rngs.is_empty() {
            return Err("need at least one area range".into());
        }
        Ok(())
    }
}

/// numpy's `linspace(start, stop, num)` for `endpoint=True`, bit for bit: `start + i * step` with
/// `step = (stop - start) / (num - 1)`, and the last element set to `stop` exactly.
pub fn linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    if num == 0 {
        return Vec::new();
    }
    if num == 1 {
        return vec![start];
    }
    let div = (num - 1) as f64;
    let step = (stop - start) / div;
    let mut v: Vec<f64> = (0..num).map(|i| start + i as f64 * step).collect();
    v[num - 1] = stop;
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_numpy() {
        let t = linspace(0.5, 0.95, 10);
        assert_eq!(t[8], 0.899_999_999_999_999_9);
        assert_eq!(t[9], 0.95);
        assert_eq!(t[5], 0.75);
        let r = linspace(0.0, 1.0, 101);
        assert_eq!(r[35], 0.350_000_000_000_000_03);
        assert_eq!(r[100], 1.0);
    }
}
