//! Cached per-frame detections of one branch (an offline run over every frame), so a strategy
//! sweep costs no network inference: an output computed on frame k carries exactly the cached
//! detections of frame k.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use dyronet_data::{CocoGt, DataError, Detection, StreamOutput};
use dyronet_geom::Ltwh;

/// Detections per image id, as streaming outputs (ltrb boxes, scores, labels), in file order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DetectionCache {
    by_image: HashMap<i64, StreamOutput>,
    count: usize,
}

impl DetectionCache {
    /// From a COCO results list (ltwh boxes in original pixels, keyed by the image each was
    /// computed on). Boxes become `[x, y, x + w, y + h]` in f64, as the toolkit's simulator gets
    /// them. Every image id must exist in `gt`; `origin` names the list in messages.
    pub fn from_detections(
        gt: &CocoGt,
        dets: &[Detection],
        origin: &str,
    ) -> Result<Self, DataError> {
        let ids: HashSet<i64> = gt.images.iter().map(|im| im.id).collect();
        let mut by_image: HashMap<i64, StreamOutput> = HashMap::new();
        for (i, d) in dets.iter().enumerate() {
            if !ids.contains(&d.image_id) {
                return Err(DataError::invalid(
                    origin,
                    format!(
                        "detection {i}: image_id {} is not in the annotations",
                        d.image_id
                    ),
                ));
            }
            let b = Ltwh::from_array(d.bbox).to_xyxy();
            let o = by_image.entry(d.image_id).or_default();
            o.bboxes_ltrb.push([b.x1, b.y1, b.x2, b.y2]);
            o.scores.push(d.score);
            o.labels.push(d.category_id);
        }
        Ok(Self {
            by_image,
            count: dets.len(),
        })
    }

    /// Read a COCO results file and index it.
    pub fn read(gt: &CocoGt, path: &Path) -> Result<Self, DataError> {
        let dets = dyronet_data::coco::read_detections(path)?;
        Self::from_detections(gt, &dets, &path.display().to_string())
    }

    /// The detections of `image_id` (empty when the detector found nothing there).
    pub fn output(&self, image_id: i64) -> StreamOutput {
        self.by_image.get(&image_id).cloned().unwrap_or_default()
    }

    /// Number of detections.
    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Number of images with at least one detection.
    pub fn images_with_detections(&self) -> usize {
        self.by_image.len()
    }
}
