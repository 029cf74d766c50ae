//! Box types and IoU for dyronet.
//!
//! This crate is framework-free: it is shared by the evaluation truth (COCO AP, sAP) and by the
//! detectors, and must never see the tensor engine.
//!
//! Box formats (SPEC §0): [`Ltwh`] is COCO's `[x, y, w, h]`, [`Xyxy`] is `(x1, y1, x2, y2)` (also called
//! `ltrb`), [`Cxcywh`] is the detector head's `(cx, cy, w, h)`. All coordinates are pixels in whatever
//! space the caller states in its names (`box_in_image`, `box_in_input`, ...).

use serde::{Deserialize, Serialize};

pub mod matching;

/// A COCO box: left, top, width, height (pixels).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Ltwh {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub h: f64,
}

/// A corner box: left, top, right, bottom (pixels). Also called `ltrb`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Xyxy {
    pub x1: f64,
    pub y1: f64,
    pub x2: f64,
    pub y2: f64,
}

/// A centre box: centre x, centre y, width, height (pixels), as the YOLOX head predicts it.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Cxcywh {
    pub cx: f64,
    pub cy: f64,
    pub w: f64,
    pub h: f64,
}

impl Ltwh {
    pub const fn new(x: f64, y: f64, w: f64, h: f64) -> Self {
        Self { x, y, w, h }
    }

    /// From a COCO `bbox` array `[x, y, w, h]`.
    pub const fn from_array(b: [f64; 4]) -> Self {
        Self::new(b[0], b[1], b[2], b[3])
    }

    pub const fn to_array(self) -> [f64; 4] {
        [self.x, self.y, self.w, self.h]
    }

    /// `w * h`, the area pycocotools' `loadRes` gives a detection and `maskApi.c bbIou` uses.
    pub fn area(self) -> f64 {
        self.w * self.h
    }

    /// True when all four numbers are finite.
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.w.is_finite() && self.h.is_finite()
    }

    pub fn to_xyxy(self) -> Xyxy {
        Xyxy {
            x1: self.x,
            y1: self.y,
            x2: self.x + self.w,
            y2: self.y + self.h,
        }
    }
}

impl Xyxy {
    pub const fn new(x1: f64, y1: f64, x2: f64, y2: f64) -> Self {
        Self { x1, y1, x2, y2 }
    }

    pub const fn from_array(b: [f64; 4]) -> Self {
        Self::new(b[0], b[1], b[2], b[3])
    }

    pub fn is_finite(self) -> bool {
        self.x1.is_finite() && self.y1.is_finite() && self.x2.is_finite() && self.y2.is_finite()
    }

    /// `w = x2 - x1`, `h = y2 - y1` in f64.
    pub fn to_ltwh(self) -> Ltwh {
        Ltwh {
            x: self.x1,
            y: self.y1,
            w: self.x2 - self.x1,
            h: self.y2 - self.y1,
        }
    }

    /// The conversion the sAP evaluators perform on their float32 `bboxes` arrays: the corners are
    /// float32 and `w`, `h` are float32 differences (`sAP:det/streaming_eval.py`,
    /// `bboxes[:, 2:] -= bboxes[:, :2]` on a float32 array), then widened to f64 for pycocotools.
    #[allow(clippy::cast_possible_truncation)]
    pub fn to_ltwh_f32(self) -> Ltwh {
        let (x1, y1, x2, y2) = (
            self.x1 as f32,
            self.y1 as f32,
            self.x2 as f32,
            self.y2 as f32,
        );
        Ltwh {
            x: f64::from(x1),
            y: f64::from(y1),
            w: f64::from(x2 - x1),
            h: f64::from(y2 - y1),
        }
    }

    pub fn to_cxcywh(self) -> Cxcywh {
        let w = self.x2 - self.x1;
        let h = self.y2 - self.y1;
        Cxcywh {
            cx: self.x1 + w / 2.0,
            cy: self.y1 + h / 2.0,
            w,
            h,
        }
    }
}

impl Cxcywh {
    pub const fn new(cx: f64, cy: f64, w: f64, h: f64) -> Self {
        Self { cx, cy, w, h }
    }

    /// Half-extent subtraction as YOLOX's `postprocess` does it: `x1 = cx - w / 2`, `x2 = cx + w / 2`.
    pub fn to_xyxy(self) -> Xyxy {
        Xyxy {
            x1: self.cx - self.w / 2.0,
            y1: self.cy - self.h / 2.0,
            x2: self.cx + self.w / 2.0,
            y2: self.cy + self.h / 2.0,
        }
    }
}

/// IoU of a detection against a ground-truth box, exactly as pycocotools' `maskApi.c bbIou`:
/// boxes are ltwh, there is no `+1`, a width or height `<= 0` of the intersection gives 0, and
/// against a crowd GT the union is the detection's own area (`IoU = inter / area(det)`).
pub fn coco_iou(det: Ltwh, gt: Ltwh, gt_is_crowd: bool) -> f64 {
    let w = (det.w + det.x).min(gt.w + gt.x) - det.x.max(gt.x);
    if w <= 0.0 {
        return 0.0;
    }
    let h = (det.h + det.y).min(gt.h + gt.y) - det.y.max(gt.y);
    if h <= 0.0 {
        return 0.0;
    }
    let inter = w * h;
    let da = det.w * det.h;
    let union = if gt_is_crowd {
        da
    } else {
        da + gt.w * gt.h - inter
    };
    inter / union
}

/// Plain IoU of two corner boxes (no `+1`), 0 when they do not overlap. Used by NMS.
pub fn iou_xyxy(a: Xyxy, b: Xyxy) -> f64 {
    let w = a.x2.min(b.x2) - a.x1.max(b.x1);
    let h = a.y2.min(b.y2) - a.y1.max(b.y1);
    if w <= 0.0 || h <= 0.0 {
        return 0.0;
    }
    let inter = w * h;
    let ua = (a.x2 - a.x1) * (a.y2 - a.y1) + (b.x2 - b.x1) * (b.y2 - b.y1) - inter;
    if ua <= 0.0 {
        0.0
    } else {
        inter / ua
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn iou_identical_is_one() {
        let b = Ltwh::new(10.0, 20.0, 30.0, 40.0);
        assert_eq!(coco_iou(b, b, false), 1.0);
        assert_eq!(coco_iou(b, b, true), 1.0);
    }

    #[test]
    fn iou_touching_is_zero() {
        let a = Ltwh::new(0.0, 0.0, 10.0, 10.0);
        let b = Ltwh::new(10.0, 0.0, 10.0, 10.0);
        assert_eq!(coco_iou(a, b, false), 0.0);
    }

    #[test]
    fn crowd_iou_is_inter_over_det_area() {
        let det = Ltwh::new(0.0, 0.0, 10.0, 10.0);
        let crowd = Ltwh::new(0.0, 0.0, 100.0, 100.0);
        assert_eq!(coco_iou(det, crowd, true), 1.0);
        assert_eq!(coco_iou(det, crowd, false), 0.01);
    }

    #[test]
    fn half_overlap() {
        let a = Ltwh::new(0.0, 0.0, 2.0, 1.0);
        let b = Ltwh::new(1.0, 0.0, 2.0, 1.0);
        assert_eq!(coco_iou(a, b, false), 1.0 / 3.0);
    }

    #[test]
    fn f32_conversion_rounds_width_in_f32() {
        // 1797.72607421875 and 1919.0 are f32 values; their f32 difference is what upstream stores.
        let b = Xyxy::new(
            1_797.726_074_218_75,
            535.716_064_453_125,
            1_919.0,
            723.625_061_035_156_2,
        );
        let l = b.to_ltwh_f32();
        assert_eq!(l.w, 121.273_925_781_25);
        assert_eq!(l.h, 187.908_996_582_031_25);
    }

    fn reference_iou(d: Ltwh, g: Ltwh, crowd: bool) -> f64 {
        // Independent formulation via corner boxes.
        let (a, b) = (d.to_xyxy(), g.to_xyxy());
        let iw = (a.x2.min(b.x2) - a.x1.max(b.x1)).max(0.0);
        let ih = (a.y2.min(b.y2) - a.y1.max(b.y1)).max(0.0);
        let i = iw * ih;
        if i == 0.0 {
            return 0.0;
        }
        let u = if crowd {
            d.w * d.h
        } else {
            d.w * d.h + g.w * g.h - i
        };
        i / u
    }

    proptest! {
        #[test]
        fn iou_matches_reference(x1 in 0.0..100.0f64, y1 in 0.0..100.0f64, w1 in 0.1..50.0f64, h1 in 0.1..50.0f64,
                                 x2 in 0.0..100.0f64, y2 in 0.0..100.0f64, w2 in 0.1..50.0f64, h2 in 0.1..50.0f64,
                                 crowd in any::<bool>()) {
            let d = Ltwh::new(x1, y1, w1, h1);
            let g = Ltwh::new(x2, y2, w2, h2);
            let a = coco_iou(d, g, crowd);
            let b = reference_iou(d, g, crowd);
            prop_assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{a} vs {b}");
            prop_assert!(a >= 0.0);
            if !crowd { prop_assert!(a <= 1.0 + 1e-12); }
        }
    }
}
