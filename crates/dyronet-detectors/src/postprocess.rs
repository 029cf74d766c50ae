//! YOLOX `postprocess` in plain Rust (SPEC §3.5): score = obj·max cls, threshold, class-aware NMS.

use dyronet_geom::{iou_xyxy, Xyxy};

/// One detection row: `(x1, y1, x2, y2, obj, class_conf, class)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Det {
    pub bbox: Xyxy,
    pub obj: f32,
    pub class_conf: f32,
    pub class: usize,
}

impl Det {
    pub fn score(&self) -> f32 {
        self.obj * self.class_conf
    }

    /// The YOLOX output row `(x1, y1, x2, y2, obj_conf, class_conf, class_index)` in float32.
    pub fn row(&self) -> [f32; 7] {
        let b = self.bbox;
        [
            b.x1 as f32,
            b.y1 as f32,
            b.x2 as f32,
            b.y2 as f32,
            self.obj,
            self.class_conf,
            self.class as f32,
        ]
    }
}

/// Post-process one image's decoded predictions `[A, 5 + C]` (row-major f32, cxcywh + obj + cls
/// probabilities). `class_agnostic` runs plain NMS over all classes.
pub fn postprocess(
    pred: &[f32],
    num_classes: usize,
    conf_thre: f32,
    nms_thre: f64,
    class_agnostic: bool,
) -> Vec<Det> {
    let stride = 5 + num_classes;
    let mut cand: Vec<Det> = Vec::new();
    for row in pred.chunks_exact(stride) {
        let (cx, cy, w, h) = (row[0], row[1], row[2], row[3]);
        // argmax keeps the first maximum, as torch.max does on CPU.
        let mut best = 0usize;
        for c in 1..num_classes {
            if row[5 + c] > row[5 + best] {
                best = c;
            }
        }
        let class_conf = row[5 + best];
        let obj = row[4];
        if obj * class_conf >= conf_thre {
            // cxcywh -> xyxy in float32, as YOLOX computes it on the tensor.
            let bbox = Xyxy::new(
                f64::from(cx - w / 2.0),
                f64::from(cy - h / 2.0),
                f64::from(cx + w / 2.0),
                f64::from(cy + h / 2.0),
            );
            cand.push(Det {
                bbox,
                obj,
                class_conf,
                class: best,
            });
        }
    }
    nms(cand, nms_thre, class_agnostic)
}

/// Greedy NMS in descending score order (stable on ties); a box is suppressed when its IoU with a
/// kept box (of the same class unless `class_agnostic`) is `> thre`.
pub fn nms(mut cand: Vec<Det>, thre: f64, class_agnostic: bool) -> Vec<Det> {
    let mut order: Vec<usize> = (0..cand.len()).collect();
    order.sort_by(|&a, &b| {
        cand[b]
            .score()
            .partial_cmp(&cand[a].score())
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    let mut keep: Vec<Det> = Vec::new();
    for i in order {
        let d = cand[i];
        if keep
            .iter()
            .all(|k| (!class_agnostic && k.class != d.class) || iou_xyxy(k.bbox, d.bbox) <= thre)
        {
            keep.push(d);
        }
    }
    cand.clear();
    keep
}
