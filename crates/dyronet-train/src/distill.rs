//! DAMO-StreamNet distillation (SPEC §4.6): the student head (`TALHeadODDil`) is pulled towards a
//! frozen StreamYOLO-L "still" teacher that sees the future frame I_{t+1}.
//!
//! With f the branch's hint factor (0.2 at S, 0.4 at M, 0.1 at L):
//! - cls: f·MSE(cls logits, student vs teacher), the mean over every anchor × class of the batch;
//! - obj: f·MSE(obj logits), the mean over every anchor;
//! - iou: f·Σ_f ŵ_f·ℓ_iou(box_s,f, box_t,f) / num_fg over the student's foreground anchors, with
//!   the TAL weights ŵ of §4.4 (those of the detection loss's IoU term) and without the factor 5.
//!
//! The teacher's outputs are detached: only the student learns. Its input is the still form of
//! StreamYOLO (the frame fused with itself: [`StreamYolo::forward_offline`] on three channels),
//! in eval mode (SPEC §3.8: "frozen and in eval mode", fed I_{t+1}).

use dyronet_detectors::streamyolo::StreamYolo;
use dyronet_detectors::Scale;
use tch::{Kind, Reduction, Tensor};

use crate::loss::{iou_loss, HeadOutputs, LossError, LossOutput};

/// The three distillation terms and their sum (each already multiplied by the factor).
#[derive(Debug)]
pub struct DistillLoss {
    pub cls: Tensor,
    pub obj: Tensor,
    pub iou: Tensor,
    pub total: Tensor,
}

/// The released configs' `hint_{cls,obj,iou}_factor` for a DAMO-StreamNet scale: 0.2 (S), 0.4
/// (M), 0.1 (L); `None` for a scale without a released config (the caller names its choice).
pub fn hint_factor(scale: Scale) -> Option<f64> {
    match scale.name() {
        Some("s") => Some(0.2),
        Some("m") => Some(0.4),
        Some("l") => Some(0.1),
        _ => None,
    }
}

/// The distillation terms of `student` against `teacher` (same anchors), on the foreground and
/// TAL weights of the student's detection loss `det`.
///
/// # Shapes
/// `student.preds`, `teacher.preds`: `[B, A, 5 + C]` (decoded cxcywh, raw obj logit, raw class
/// logits).
pub fn distillation_loss(
    student: &HeadOutputs,
    teacher: &HeadOutputs,
    det: &LossOutput,
    factor: f64,
) -> Result<DistillLoss, LossError> {
    let (s, t) = (&student.preds, &teacher.preds.detach());
    if s.size() != t.size() || s.dim() != 3 || s.size()[2] < 6 {
        return Err(LossError::Shape(format!(
            "student {:?} and teacher {:?} must be the same [B, A, 5 + C]",
            s.size(),
            t.size()
        )));
    }
    let nc = s.size()[2] - 5;
    let mse = |a: Tensor, b: Tensor| a.mse_loss(&b, Reduction::Mean);
    let cls = mse(s.narrow(2, 5, nc), t.narrow(2, 5, nc)) * factor;
    let obj = mse(s.select(2, 4), t.select(2, 4)) * factor;
    let box_s = s
        .narrow(2, 0, 4)
        .reshape([-1, 4])
        .index_select(0, &det.fg_index);
    let box_t = t
        .narrow(2, 0, 4)
        .reshape([-1, 4])
        .index_select(0, &det.fg_index);
    let norm = det.num_fg.max(1) as f64;
    let iou = (&det.iou_weight * iou_loss(&box_s, &box_t)).sum(Kind::Float) / norm * factor;
    let total = &cls + &obj + &iou;
    Ok(DistillLoss {
        cls,
        obj,
        iou,
        total,
    })
}

/// The teacher's head outputs for the future frames `[B, 3, H, W]`: eval mode, no gradient.
pub fn teacher_outputs(teacher: &StreamYolo, future: &Tensor) -> Result<HeadOutputs, LossError> {
    let raw = tch::no_grad(|| teacher.forward_offline(future, false).raw);
    let out = HeadOutputs::from_raw(&raw, &[8, 16, 32])?;
    Ok(HeadOutputs {
        preds: out.preds.detach(),
        origin_preds: out.origin_preds.detach(),
        grid: out.grid,
        strides: out.strides,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).reshape(shape)
    }

    /// A detection loss whose only content is its foreground and TAL weights.
    fn detection(num_fg: i64, fg_index: Tensor, iou_weight: Tensor) -> LossOutput {
        LossOutput {
            total: Tensor::from(0.0f32),
            iou: Tensor::from(0.0f32),
            obj: Tensor::from(0.0f32),
            cls: Tensor::from(0.0f32),
            l1: Tensor::from(0.0f32),
            num_fg,
            num_gt: num_fg,
            images: Vec::new(),
            fg_index,
            iou_weight,
        }
    }

    /// One image, three anchors, one class; anchor 1 is the only foreground anchor, weight 1.5.
    #[test]
    fn terms_by_hand() {
        // Rows: cx, cy, w, h, obj, cls.
        let student = t(
            &[
                10.0, 10.0, 4.0, 4.0, 0.5, -1.0, //
                20.0, 20.0, 4.0, 4.0, 1.0, 2.0, //
                30.0, 30.0, 2.0, 2.0, -2.0, 0.0,
            ],
            &[1, 3, 6],
        );
        let teacher = t(
            &[
                10.0, 10.0, 4.0, 4.0, 0.0, -1.0, //
                21.0, 20.0, 4.0, 4.0, 2.0, 1.0, //
                30.0, 30.0, 2.0, 2.0, -2.0, 3.0,
            ],
            &[1, 3, 6],
        );
        let heads = |p: Tensor| HeadOutputs {
            origin_preds: Tensor::zeros([1, 3, 4], (Kind::Float, Device::Cpu)),
            grid: Tensor::zeros([3, 2], (Kind::Float, Device::Cpu)),
            strides: Tensor::ones([3], (Kind::Float, Device::Cpu)),
            preds: p,
        };
        let det = detection(
            1,
            Tensor::from_slice(&[1i64]),
            Tensor::from_slice(&[1.5f32]),
        );
        let f = 0.2;
        let d = distillation_loss(&heads(student), &heads(teacher), &det, f).expect("loss");
        // cls: ((−1+1)² + (2−1)² + (0−3)²) / 3 = 10/3.
        let cls = f * 10.0 / 3.0;
        // obj: ((0.5−0)² + (1−2)² + 0²) / 3 = 1.25/3.
        let obj = f * 1.25 / 3.0;
        // Anchor 1: boxes [18, 22]² and [19, 23]×[18, 22]: intersection 3×4 = 12, union
        // 16 + 16 − 12 = 20, IoU 0.6, ℓ = 1 − 0.36 = 0.64; weight 1.5, num_fg 1.
        let iou = f * 1.5 * 0.64;
        let v = |x: &Tensor| x.double_value(&[]);
        assert!((v(&d.cls) - cls).abs() < 1e-6, "{} vs {cls}", v(&d.cls));
        assert!((v(&d.obj) - obj).abs() < 1e-6, "{} vs {obj}", v(&d.obj));
        assert!((v(&d.iou) - iou).abs() < 1e-6, "{} vs {iou}", v(&d.iou));
        assert!((v(&d.total) - (cls + obj + iou)).abs() < 1e-6);
    }

    #[test]
    fn released_hint_factors_and_shape_errors() {
        assert_eq!(hint_factor(Scale::S), Some(0.2));
        assert_eq!(hint_factor(Scale::M), Some(0.4));
        assert_eq!(hint_factor(Scale::L), Some(0.1));
        assert_eq!(hint_factor(Scale::NANO_FIXTURE), None);
        let h = |a: i64| HeadOutputs {
            preds: Tensor::zeros([1, a, 6], (Kind::Float, Device::Cpu)),
            origin_preds: Tensor::zeros([1, a, 4], (Kind::Float, Device::Cpu)),
            grid: Tensor::zeros([a, 2], (Kind::Float, Device::Cpu)),
            strides: Tensor::ones([a], (Kind::Float, Device::Cpu)),
        };
        let det = detection(
            0,
            Tensor::zeros([0], (Kind::Int64, Device::Cpu)),
            Tensor::zeros([0], (Kind::Float, Device::Cpu)),
        );
        assert!(distillation_loss(&h(3), &h(4), &det, 0.2).is_err());
        // No foreground: the box term is 0, not NaN.
        let d = distillation_loss(&h(3), &h(3), &det, 0.2).expect("empty fg");
        assert_eq!(d.iou.double_value(&[]), 0.0);
    }
}
