//! The YOLOX / StreamYOLO-TAL detection loss with SimOTA label assignment (SPEC §4).
//!
//! Mirrors `YOLOX:yolox/models/yolo_head.py` 0.3.0 (`get_losses`, `get_assignments`,
//! `get_in_boxes_info`, `dynamic_k_matching`, `get_l1_target`), `YOLOX:yolox/models/losses.py`
//! (`IOUloss`, `loss_type = "iou"`) and `StreamYOLO:exps/model/tal_head.py` (`get_losses` with the
//! trend-aware weights). Every step is written as the same libtorch operations in the same order and
//! precision as upstream (float32, the assignment under no-grad), so the SimOTA assignment of a
//! fixture is reproduced exactly and the loss components to float rounding.
//!
//! Entry points: [`HeadOutputs`] (the head's training outputs, built from the raw level outputs),
//! [`Targets`], [`LossConfig`] and [`detection_loss`], which returns a [`LossOutput`] whose `total`
//! is differentiable through tch autograd. [`simota`] is the per-image assignment alone.

use dyronet_detectors::yolox::LevelRaw;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Reduction, Tensor};

/// Invalid inputs to the loss (shapes, class ids, configuration).
#[derive(Debug, thiserror::Error)]
pub enum LossError {
    #[error("loss input: {0}")]
    Shape(String),
    #[error("loss targets: {0}")]
    Targets(String),
    #[error("loss config: {0}")]
    Config(String),
    #[error("loss input: {0}")]
    NonFinite(String),
}

/// Trend-aware loss parameters (SPEC §4.4, Tab. 3-1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TalParams {
    /// ω = 1/(iou^γ + 1e−8).
    pub gamma: f64,
    /// A future GT whose best IoU with the current GTs is below this gets `ignore_value`.
    pub ignore_thr: f64,
    pub ignore_value: f64,
}

impl TalParams {
    /// What upstream DyRoNet builds for every StreamYOLO branch whatever its size (SPEC §2.2 F12):
    /// the option `tal_params = dyronet_upstream`.
    pub const DYRONET_UPSTREAM: Self = Self {
        gamma: 1.0,
        ignore_thr: 0.5,
        ignore_value: 1.5,
    };

    /// The branch's original config (Tab. 3-1; the project default by F12). `family` is
    /// `streamyolo`, `longshortnet` or `damo_streamnet`; `scale` is `s`, `m` or `l` (the narrower
    /// test models `nano` and `tiny` take the S row, as the fixtures do). `None` for anything else,
    /// including plain YOLOX, which has no TAL.
    pub fn original(family: &str, scale: &str) -> Option<Self> {
        let row = match scale.to_ascii_lowercase().as_str() {
            "nano" | "tiny" | "s" => 0,
            "m" => 1,
            "l" => 2,
            _ => return None,
        };
        let (thr, value) = match family {
            "streamyolo" | "longshortnet" => [(0.5, 1.5), (0.4, 1.7), (0.5, 1.6)][row],
            "damo_streamnet" => (0.5, 1.5),
            _ => return None,
        };
        Some(Self {
            gamma: 1.0,
            ignore_thr: thr,
            ignore_value: value,
        })
    }
}

/// Which loss a head computes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossConfig {
    pub num_classes: i64,
    /// The L1 term on the raw regression (YOLOX `use_l1`, switched on for the last no-augmentation
    /// epochs; the TAL heads compute it unconditionally, so it must be on with `tal`).
    pub use_l1: bool,
    /// `Some`: the StreamYOLO / LongShortNet / DAMO TAL head, whose targets carry the current frame's
    /// GT. `None`: plain YOLOX.
    pub tal: Option<TalParams>,
    /// Factor of the IoU term in the total (upstream `reg_weight = 5.0`).
    pub reg_weight: f64,
    /// SimOTA centre prior half-side in strides (upstream `center_radius = 2.5`).
    pub center_radius: f64,
}

impl LossConfig {
    /// Plain YOLOX (`YOLOXHead.get_losses`).
    pub fn yolox(num_classes: i64, use_l1: bool) -> Self {
        Self {
            num_classes,
            use_l1,
            tal: None,
            reg_weight: 5.0,
            center_radius: 2.5,
        }
    }

    /// A TAL head (`TALHead.get_losses`), with L1 on.
    pub fn tal(num_classes: i64, params: TalParams) -> Self {
        Self {
            tal: Some(params),
            ..Self::yolox(num_classes, true)
        }
    }
}

/// The head's outputs in training mode: what `get_losses` receives.
#[derive(Debug)]
pub struct HeadOutputs {
    /// `[B, A, 5 + C]`: decoded (cx, cy, w, h) in input pixels, **raw** obj logit, **raw** class
    /// logits; levels in stride order, each flattened row-major over (y, x).
    pub preds: Tensor,
    /// `[B, A, 4]`: the raw regression (upstream `origin_preds`, the L1 input).
    pub origin_preds: Tensor,
    /// `[A, 2]` float32: the anchor's grid cell (gx, gy) = (column, row) in its level.
    pub grid: Tensor,
    /// `[A]` float32: the anchor's stride.
    pub strides: Tensor,
}

impl HeadOutputs {
    /// From the raw 1×1 outputs of each level (keeps the autograd graph).
    ///
    /// # Shapes
    /// level k: reg `[B, 4, h_k, w_k]`, obj `[B, 1, h_k, w_k]`, cls `[B, C, h_k, w_k]`.
    pub fn from_raw(raw: &[LevelRaw], strides: &[i64]) -> Result<Self, LossError> {
        if raw.is_empty() || raw.len() != strides.len() {
            return Err(LossError::Shape(format!(
                "{} levels but {} strides",
                raw.len(),
                strides.len()
            )));
        }
        let device = raw[0].reg.device();
        let hw = dyronet_detectors::yolox::level_hw(raw);
        let mut outs = Vec::new();
        let mut origs = Vec::new();
        for l in raw {
            let b = l.reg.size()[0];
            // tal_head.py / yolo_head.py: cat[reg, obj, cls] on channels, then (y, x) row-major.
            let t = Tensor::cat(&[&l.reg, &l.obj, &l.cls], 1).to_kind(Kind::Float);
            let n = t.size()[1];
            outs.push(t.permute([0, 2, 3, 1]).reshape([b, -1, n]));
            origs.push(
                l.reg
                    .to_kind(Kind::Float)
                    .permute([0, 2, 3, 1])
                    .reshape([b, -1, 4]),
            );
        }
        let out = Tensor::cat(&outs, 1);
        let (grid, st) = anchors(&hw, strides, device);
        let s3 = st.view([1, -1, 1]);
        let xy = (out.narrow(2, 0, 2) + grid.unsqueeze(0)) * &s3;
        let wh = out.narrow(2, 2, 2).exp() * &s3;
        let n = out.size()[2];
        let preds = Tensor::cat(&[xy, wh, out.narrow(2, 4, n - 4)], 2);
        Ok(Self {
            preds,
            origin_preds: Tensor::cat(&origs, 1),
            grid,
            strides: st,
        })
    }

    /// From already assembled `preds` `[B, A, 5 + C]` and `origin_preds` `[B, A, 4]` (e.g. stored
    /// fixture tensors), with the level sizes `(h, w)` in stride order.
    pub fn from_tensors(
        preds: Tensor,
        origin_preds: Tensor,
        level_hw: &[(i64, i64)],
        strides: &[i64],
    ) -> Result<Self, LossError> {
        if level_hw.len() != strides.len() {
            return Err(LossError::Shape(format!(
                "{} level sizes but {} strides",
                level_hw.len(),
                strides.len()
            )));
        }
        let (grid, st) = anchors(level_hw, strides, preds.device());
        Ok(Self {
            preds,
            origin_preds,
            grid,
            strides: st,
        })
    }
}

/// The anchor grid `[A, 2]` (gx, gy) and strides `[A]` (float32) of levels `(h, w)` in stride
/// order, each row-major over (y, x).
pub fn anchors(level_hw: &[(i64, i64)], strides: &[i64], device: Device) -> (Tensor, Tensor) {
    let mut grids = Vec::new();
    let mut ss = Vec::new();
    for (&(h, w), &s) in level_hw.iter().zip(strides) {
        let ys = Tensor::arange(h, (Kind::Float, device));
        let xs = Tensor::arange(w, (Kind::Float, device));
        let gy = ys.unsqueeze(1).expand([h, w], false);
        let gx = xs.unsqueeze(0).expand([h, w], false);
        grids.push(Tensor::stack(&[gx, gy], 2).reshape([h * w, 2]));
        ss.push(Tensor::full([h * w], s as f64, (Kind::Float, device)));
    }
    (Tensor::cat(&grids, 0), Tensor::cat(&ss, 0))
}

/// Ground truth of a batch. Rows are (class, cx, cy, w, h) in input pixels; a row is a label iff its
/// sum is > 0, and the labels of an image come first (the data loader pads to `max_labels`).
#[derive(Debug)]
pub struct Targets {
    /// `[B, M, 5]` (or more columns: only the first 5 are read, like upstream with mixup): what the
    /// model must predict (frame t+1 for the streaming families).
    pub future: Tensor,
    /// `[B, M', 5]`: the current frame's GT, used only for the TAL weights (required with TAL).
    pub current: Option<Tensor>,
}

/// SimOTA's result for one image.
#[derive(Debug)]
pub struct Assignment {
    /// `[A]` bool: the foreground anchors.
    pub fg_mask: Tensor,
    /// `[F]` int64: for each foreground anchor in anchor order, its GT index.
    pub matched_gt: Tensor,
    /// `[F]` float32: IoU between its predicted box and its GT (the soft class target).
    pub pred_ious: Tensor,
    /// `[F]` int64: the class of its GT.
    pub classes: Tensor,
    pub num_fg: i64,
}

/// The assignment of one image that has GT, with its TAL IoUs.
#[derive(Debug)]
pub struct ImageAssignment {
    /// Index of the image in the batch.
    pub image: usize,
    pub num_gt: i64,
    pub assignment: Assignment,
    /// TAL only, `[G]` float32: per future GT its best IoU with the current GTs after the
    /// `ignore_thr` → `ignore_value` replacement (1 when the image has no current GT).
    pub tal_iou: Option<Tensor>,
}

/// Every component of the loss. `total` carries the autograd graph; the others too (for logging
/// call [`LossOutput::values`]).
#[derive(Debug)]
pub struct LossOutput {
    /// `reg_weight·L_iou + L_obj + L_cls + L_l1`.
    pub total: Tensor,
    /// `reg_weight·L_iou`: like upstream's `iou_loss`, it already carries the factor 5.
    pub iou: Tensor,
    pub obj: Tensor,
    pub cls: Tensor,
    /// 0 when `use_l1` is off.
    pub l1: Tensor,
    /// Foreground anchors of the batch (before the `max(·, 1)` of the normalisation).
    pub num_fg: i64,
    pub num_gt: i64,
    /// SimOTA per image with GT, in batch order (upstream's "calls").
    pub images: Vec<ImageAssignment>,
    /// `[F]` int64: the foreground anchors' indices into the flattened `[B·A]` anchors, in the
    /// order of the loss terms.
    pub fg_index: Tensor,
    /// `[F]`: the IoU term's per-anchor weight ŵ_f (SPEC §4.4 step 3, detached); ones without
    /// TAL. The distillation's box term (§4.6) reuses it.
    pub iou_weight: Tensor,
}

/// The scalar values of a [`LossOutput`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LossValues {
    pub total: f64,
    pub iou: f64,
    pub obj: f64,
    pub cls: f64,
    pub l1: f64,
    pub num_fg: i64,
    /// num_fg / max(num_gt, 1): what upstream returns as `num_fg`.
    pub fg_per_gt: f64,
}

impl LossOutput {
    /// num_fg / max(num_gt, 1), the ratio upstream reports as `num_fg`.
    pub fn fg_per_gt(&self) -> f64 {
        self.num_fg as f64 / self.num_gt.max(1) as f64
    }

    pub fn values(&self) -> LossValues {
        let v = |t: &Tensor| t.double_value(&[]);
        LossValues {
            total: v(&self.total),
            iou: v(&self.iou),
            obj: v(&self.obj),
            cls: v(&self.cls),
            l1: v(&self.l1),
            num_fg: self.num_fg,
            fg_per_gt: self.fg_per_gt(),
        }
    }
}

fn vec_i64(t: &Tensor) -> Vec<i64> {
    Vec::<i64>::try_from(&t.to_device(Device::Cpu).to_kind(Kind::Int64)).unwrap_or_default()
}

fn vec_f64(t: &Tensor) -> Vec<f64> {
    Vec::<f64>::try_from(&t.to_device(Device::Cpu).to_kind(Kind::Double)).unwrap_or_default()
}

/// Pairwise IoU `[N, M]` of cxcywh boxes `a` `[N, 4]` and `b` `[M, 4]`, no epsilon
/// (`YOLOX:yolox/utils/boxes.py bboxes_iou(xyxy=False)`).
pub fn pairwise_iou(a: &Tensor, b: &Tensor) -> Tensor {
    let a_xy = a.narrow(1, 0, 2).unsqueeze(1);
    let a_wh = a.narrow(1, 2, 2).unsqueeze(1);
    let b_xy = b.narrow(1, 0, 2);
    let b_wh = b.narrow(1, 2, 2);
    let tl = (&a_xy - &a_wh / 2.0).maximum(&(&b_xy - &b_wh / 2.0));
    let br = (&a_xy + &a_wh / 2.0).minimum(&(&b_xy + &b_wh / 2.0));
    let area_a = a.narrow(1, 2, 2).prod_dim_int(1, false, Kind::Float);
    let area_b = b_wh.prod_dim_int(1, false, Kind::Float);
    let en = tl
        .lt_tensor(&br)
        .to_kind(Kind::Float)
        .prod_dim_int(2, false, Kind::Float);
    let area_i = (&br - &tl).prod_dim_int(2, false, Kind::Float) * en;
    &area_i / (area_a.unsqueeze(1) + area_b - &area_i)
}

/// `1 − IoU²` of aligned cxcywh boxes `[F, 4]`, IoU = inter/(union + 1e−16)
/// (`YOLOX:yolox/models/losses.py IOUloss`, `loss_type = "iou"`). Differentiable.
pub fn iou_loss(pred: &Tensor, target: &Tensor) -> Tensor {
    let (p_xy, p_wh) = (pred.narrow(1, 0, 2), pred.narrow(1, 2, 2));
    let (t_xy, t_wh) = (target.narrow(1, 0, 2), target.narrow(1, 2, 2));
    let tl = (&p_xy - &p_wh / 2.0).maximum(&(&t_xy - &t_wh / 2.0));
    let br = (&p_xy + &p_wh / 2.0).minimum(&(&t_xy + &t_wh / 2.0));
    let area_p = p_wh.prod_dim_int(1, false, Kind::Float);
    let area_t = t_wh.prod_dim_int(1, false, Kind::Float);
    let en = tl
        .lt_tensor(&br)
        .to_kind(Kind::Float)
        .prod_dim_int(1, false, Kind::Float);
    let area_i = (&br - &tl).prod_dim_int(1, false, Kind::Float) * en;
    let area_u = area_p + area_t - &area_i;
    let iou = area_i / (area_u + 1e-16);
    1.0 - iou.pow_tensor_scalar(2)
}

/// SimOTA for one image (SPEC §4.2), under no-grad, in float32 like upstream.
///
/// # Shapes
/// `gt_boxes` `[G, 4]` cxcywh, `gt_classes` `[G]` (class ids, any numeric kind), `boxes` `[A, 4]`
/// decoded cxcywh, `obj_logits` `[A, 1]`, `cls_logits` `[A, C]`, `grid` `[A, 2]`, `strides` `[A]`.
///
/// An image whose GTs have no candidate anchor at all gets no foreground (upstream fails there).
#[allow(clippy::too_many_arguments)]
pub fn simota(
    gt_boxes: &Tensor,
    gt_classes: &Tensor,
    boxes: &Tensor,
    obj_logits: &Tensor,
    cls_logits: &Tensor,
    grid: &Tensor,
    strides: &Tensor,
    center_radius: f64,
) -> Assignment {
    let _guard = tch::no_grad_guard();
    let device = boxes.device();
    let a = boxes.size()[0];
    let g = gt_boxes.size()[0];
    let c = cls_logits.size()[1];
    let gt_boxes = gt_boxes.to_kind(Kind::Float);
    let boxes = boxes.detach().to_kind(Kind::Float);

    // get_in_boxes_info: anchor centres, strictly inside the GT box or the centre square.
    let xc = (grid.select(1, 0) * strides + strides * 0.5).unsqueeze(0);
    let yc = (grid.select(1, 1) * strides + strides * 0.5).unsqueeze(0);
    let col = |j: i64| gt_boxes.select(1, j).unsqueeze(1);
    let (cx, cy, w, h) = (col(0), col(1), col(2), col(3));
    let b_l = &xc - (&cx - &w * 0.5);
    let b_r = (&cx + &w * 0.5) - &xc;
    let b_t = &yc - (&cy - &h * 0.5);
    let b_b = (&cy + &h * 0.5) - &yc;
    let in_box = Tensor::stack(&[b_l, b_t, b_r, b_b], 2)
        .amin(-1, false)
        .gt(0.0);
    let rs = (strides * center_radius).unsqueeze(0);
    let c_l = &xc - (&cx - &rs);
    let c_r = (&cx + &rs) - &xc;
    let c_t = &yc - (&cy - &rs);
    let c_b = (&cy + &rs) - &yc;
    let in_ctr = Tensor::stack(&[c_l, c_t, c_r, c_b], 2)
        .amin(-1, false)
        .gt(0.0);
    let cand = in_box
        .any_dim(0, false)
        .logical_or(&in_ctr.any_dim(0, false));
    let cand_idx = cand.nonzero().squeeze_dim(1);
    let n = cand_idx.size()[0];
    let empty = || Assignment {
        fg_mask: Tensor::zeros([a], (Kind::Bool, device)),
        matched_gt: Tensor::zeros([0], (Kind::Int64, device)),
        pred_ious: Tensor::zeros([0], (Kind::Float, device)),
        classes: Tensor::zeros([0], (Kind::Int64, device)),
        num_fg: 0,
    };
    if n == 0 || g == 0 {
        return empty();
    }
    let in_both = in_box
        .index_select(1, &cand_idx)
        .logical_and(&in_ctr.index_select(1, &cand_idx));
    let pb = boxes.index_select(0, &cand_idx);
    let cls_c = cls_logits
        .detach()
        .index_select(0, &cand_idx)
        .to_kind(Kind::Float);
    let obj_c = obj_logits
        .detach()
        .reshape([a, 1])
        .index_select(0, &cand_idx)
        .to_kind(Kind::Float);

    // get_assignments: cost = cls BCE on sqrt(σcls·σobj) + 3·(−log IoU) + 1e5·¬(in box ∧ in centre).
    let ious = pairwise_iou(&gt_boxes, &pb);
    let iou_cost = (&ious + 1e-8).log().neg();
    let onehot = gt_classes
        .to_kind(Kind::Int64)
        .one_hot(c)
        .to_kind(Kind::Float)
        .unsqueeze(1)
        .expand([g, n, c], false);
    let p = (cls_c.unsqueeze(0).expand([g, n, c], false).sigmoid()
        * obj_c.unsqueeze(0).expand([g, n, 1], false).sigmoid())
    .sqrt();
    let cls_cost = p
        .binary_cross_entropy::<Tensor>(&onehot, None, Reduction::None)
        .sum_dim_intlist([-1].as_slice(), false, Kind::Float);
    let cost = cls_cost + iou_cost * 3.0 + in_both.logical_not().to_kind(Kind::Float) * 100000.0;

    // dynamic_k_matching: k_g = max(1, int(Σ top-min(10, n) IoU)); lowest-cost k_g candidates.
    let (top, _) = ious.topk(n.min(10), 1, true, true);
    let ks = vec_i64(
        &top.sum_dim_intlist([1].as_slice(), false, Kind::Float)
            .to_kind(Kind::Int)
            .clamp_min(1),
    );
    let mut matching = Tensor::zeros([g, n], (Kind::Float, device));
    for (gi, &k) in ks.iter().enumerate() {
        let (_, pos) = cost.get(gi as i64).topk(k.min(n), 0, false, true);
        let mut row = matching.get(gi as i64);
        let _ = row.index_fill_(0, &pos, 1.0);
    }
    // An anchor taken by several GTs keeps the GT of minimum cost over the full cost column.
    let multi = matching
        .sum_dim_intlist([0].as_slice(), false, Kind::Float)
        .gt(1.0);
    let multi_cols = multi.nonzero().squeeze_dim(1);
    if multi_cols.size()[0] > 0 {
        let (_, argmin) = cost.index_select(1, &multi_cols).min_dim(0, false);
        let _ = matching.index_fill_(1, &multi_cols, 0.0);
        let one = Tensor::ones([], (Kind::Float, device));
        let _ = matching.index_put_(&[Some(argmin), Some(multi_cols)], &one, false);
    }
    let fg_in = matching
        .sum_dim_intlist([0].as_slice(), false, Kind::Float)
        .gt(0.0);
    let fg_cols = fg_in.nonzero().squeeze_dim(1);
    let num_fg = fg_cols.size()[0];
    let mut fg_mask = Tensor::zeros([a], (Kind::Bool, device));
    let _ = fg_mask.index_fill_(0, &cand_idx.index_select(0, &fg_cols), 1);
    let matched_gt = matching.index_select(1, &fg_cols).argmax(0, false);
    let classes = gt_classes.to_kind(Kind::Int64).index_select(0, &matched_gt);
    let pred_ious = (&matching * &ious)
        .sum_dim_intlist([0].as_slice(), false, Kind::Float)
        .index_select(0, &fg_cols);
    Assignment {
        fg_mask,
        matched_gt,
        pred_ious,
        classes,
        num_fg,
    }
}

/// `get_l1_target`: (g_cx/s − gx, g_cy/s − gy, ln(g_w/s + 1e−8), ln(g_h/s + 1e−8)).
fn l1_target(gt: &Tensor, strides: &Tensor, grid: &Tensor) -> Tensor {
    let c = |j: i64| gt.select(1, j);
    Tensor::stack(
        &[
            c(0) / strides - grid.select(1, 0),
            c(1) / strides - grid.select(1, 1),
            (c(2) / strides + 1e-8).log(),
            (c(3) / strides + 1e-8).log(),
        ],
        1,
    )
}

/// TAL weight normalisation (SPEC §4.4 step 3): ŵ = ω·Σℓ / Σωℓ, detached. When Σωℓ is 0 (every
/// ℓ is 0) upstream divides 0 by 0; here the weights become 0, which gives the same (zero) loss
/// without NaN.
fn tal_normalise(w: &Tensor, l: &Tensor) -> Tensor {
    let _guard = tch::no_grad_guard();
    let den = (w * l).sum(Kind::Float);
    let den = den.where_self(&den.ne(0.0), &den.ones_like());
    ((w * l.sum(Kind::Float)) / den).detach()
}

/// The batch loss (SPEC §4.3–4.5), differentiable in `out.preds` and `out.origin_preds`.
pub fn detection_loss(
    out: &HeadOutputs,
    targets: &Targets,
    cfg: &LossConfig,
) -> Result<LossOutput, LossError> {
    let ps = out.preds.size();
    let nc = cfg.num_classes;
    if ps.len() != 3 || ps[2] != 5 + nc {
        return Err(LossError::Shape(format!(
            "preds must be [B, A, 5 + {nc}], got {ps:?}"
        )));
    }
    let (b, a) = (ps[0], ps[1]);
    if b == 0 {
        return Err(LossError::Shape("empty batch".into()));
    }
    if out.origin_preds.size() != [b, a, 4] {
        return Err(LossError::Shape(format!(
            "origin_preds must be [{b}, {a}, 4], got {:?}",
            out.origin_preds.size()
        )));
    }
    // SimOTA on NaN/Inf predictions has no meaning (and libtorch's top-k on them can fail deep
    // inside): a diverged model is an error the trainer reports, not a panic.
    let finite = |t: &Tensor| bool::try_from(t.isfinite().all()).unwrap_or(false);
    if !finite(&out.preds) || !finite(&out.origin_preds) {
        return Err(LossError::NonFinite(
            "the head outputs hold NaN or Inf (the weights diverged: lower the learning rate)"
                .into(),
        ));
    }
    if out.grid.size() != [a, 2] || out.strides.size() != [a] {
        return Err(LossError::Shape(format!(
            "anchor grid {:?} / strides {:?} do not match {a} anchors",
            out.grid.size(),
            out.strides.size()
        )));
    }
    if cfg.tal.is_some() && !cfg.use_l1 {
        return Err(LossError::Config(
            "the TAL head computes L1 unconditionally (SPEC §4.3): use_l1 must be true".into(),
        ));
    }
    let device = out.preds.device();
    let labels = |t: &Tensor, what: &str| -> Result<Tensor, LossError> {
        let s = t.size();
        if s.len() != 3 || s[0] != b || s[2] < 5 {
            return Err(LossError::Targets(format!(
                "{what} must be [{b}, M, 5] rows (class, cx, cy, w, h), got {s:?}"
            )));
        }
        Ok(t.to_device(device).to_kind(Kind::Float).narrow(2, 0, 5))
    };
    let future = labels(&targets.future, "future GT")?;
    let current = match (&cfg.tal, &targets.current) {
        (Some(_), Some(c)) => Some(labels(c, "current GT")?),
        (Some(_), None) => {
            return Err(LossError::Targets(
                "the TAL loss needs the current frame's GT (targets.current)".into(),
            ))
        }
        (None, _) => None,
    };
    let count = |t: &Tensor| {
        vec_i64(
            &t.sum_dim_intlist([2].as_slice(), false, Kind::Float)
                .gt(0.0)
                .sum_dim_intlist([1].as_slice(), false, Kind::Int64),
        )
    };
    let nlabel = count(&future);
    let support_nlabel = current.as_ref().map(count);
    // Class ids of the valid rows must be integers in 0..C.
    for (bi, &n) in nlabel.iter().enumerate() {
        for (j, &cl) in vec_f64(&future.get(bi as i64).narrow(0, 0, n).select(1, 0))
            .iter()
            .enumerate()
        {
            if cl.fract() != 0.0 || cl < 0.0 || cl >= nc as f64 {
                return Err(LossError::Targets(format!(
                    "image {bi}, label {j}: class {cl} is not an integer in 0..{nc}"
                )));
            }
        }
    }

    let preds = out.preds.to_kind(Kind::Float);
    let bbox = preds.narrow(2, 0, 4);
    let obj = preds.narrow(2, 4, 1);
    let cls = preds.narrow(2, 5, nc);
    let origin = out.origin_preds.to_kind(Kind::Float);

    let zeros = |s: &[i64]| Tensor::zeros(s, (Kind::Float, device));
    let mut cls_t = Vec::new();
    let mut reg_t = Vec::new();
    let mut l1_t = Vec::new();
    let mut fg_masks = Vec::new();
    let mut tal_t = Vec::new();
    let mut images = Vec::new();
    let mut num_fg = 0i64;
    let mut num_gt = 0i64;
    for bi in 0..b as usize {
        let g = nlabel[bi];
        num_gt += g;
        if g == 0 {
            cls_t.push(zeros(&[0, nc]));
            reg_t.push(zeros(&[0, 4]));
            l1_t.push(zeros(&[0, 4]));
            tal_t.push(zeros(&[0]));
            fg_masks.push(Tensor::zeros([a], (Kind::Bool, device)));
            continue;
        }
        let gt = future.get(bi as i64).narrow(0, 0, g);
        let gt_boxes = gt.narrow(1, 1, 4);
        let gt_classes = gt.select(1, 0);
        let asg = simota(
            &gt_boxes,
            &gt_classes,
            &bbox.get(bi as i64),
            &obj.get(bi as i64),
            &cls.get(bi as i64),
            &out.grid,
            &out.strides,
            cfg.center_radius,
        );
        num_fg += asg.num_fg;
        cls_t.push(asg.classes.one_hot(nc).to_kind(Kind::Float) * asg.pred_ious.unsqueeze(-1));
        let matched_boxes = gt_boxes.index_select(0, &asg.matched_gt);
        if cfg.use_l1 {
            let fg_idx = asg.fg_mask.nonzero().squeeze_dim(1);
            l1_t.push(l1_target(
                &matched_boxes,
                &out.strides.index_select(0, &fg_idx),
                &out.grid.index_select(0, &fg_idx),
            ));
        }
        reg_t.push(matched_boxes);
        let tal_iou = match (&cfg.tal, &current, &support_nlabel) {
            (Some(p), Some(cur), Some(sn)) => {
                let m = sn[bi];
                let ious = if m == 0 {
                    Tensor::ones([g], (Kind::Float, device))
                } else {
                    let cur_boxes = cur.get(bi as i64).narrow(0, 0, m).narrow(1, 1, 4);
                    let (best, _) = pairwise_iou(&gt_boxes, &cur_boxes).max_dim(1, false);
                    best.masked_fill(&best.lt(p.ignore_thr), p.ignore_value)
                };
                tal_t.push(ious.index_select(0, &asg.matched_gt));
                Some(ious)
            }
            _ => None,
        };
        fg_masks.push(asg.fg_mask.shallow_clone());
        images.push(ImageAssignment {
            image: bi,
            num_gt: g,
            assignment: asg,
            tal_iou,
        });
    }

    let cls_t = Tensor::cat(&cls_t, 0);
    let reg_t = Tensor::cat(&reg_t, 0);
    let fg_all = Tensor::cat(&fg_masks, 0);
    let obj_t = fg_all.to_kind(Kind::Float).unsqueeze(1);
    let fg_idx = fg_all.nonzero().squeeze_dim(1);
    let norm = num_fg.max(1) as f64;

    let iou_l = iou_loss(&bbox.reshape([-1, 4]).index_select(0, &fg_idx), &reg_t);
    let l1_l = cfg.use_l1.then(|| {
        origin
            .reshape([-1, 4])
            .index_select(0, &fg_idx)
            .l1_loss(&Tensor::cat(&l1_t, 0), Reduction::None)
    });
    let (loss_iou, loss_l1, iou_weight) = match &cfg.tal {
        Some(p) => {
            // tal_head.py: ω = 1/(iou^γ + 1e−8) per fg anchor, normalised separately for IoU and L1.
            let w = (Tensor::cat(&tal_t, 0).pow_tensor_scalar(p.gamma) + 1e-8).reciprocal();
            let iou_w = tal_normalise(&w, &iou_l);
            let loss_iou = (&iou_w * &iou_l).sum(Kind::Float) / norm;
            let loss_l1 = l1_l.map(|l| {
                let w4 = w.unsqueeze(1).repeat([1, 4]);
                (tal_normalise(&w4, &l) * &l).sum(Kind::Float) / norm
            });
            (loss_iou, loss_l1, iou_w)
        }
        None => (
            iou_l.sum(Kind::Float) / norm,
            l1_l.map(|l| l.sum(Kind::Float) / norm),
            iou_l.ones_like().detach(),
        ),
    };
    let loss_obj = obj
        .reshape([-1, 1])
        .binary_cross_entropy_with_logits::<Tensor>(&obj_t, None, None, Reduction::None)
        .sum(Kind::Float)
        / norm;
    let loss_cls = cls
        .reshape([-1, nc])
        .index_select(0, &fg_idx)
        .binary_cross_entropy_with_logits::<Tensor>(&cls_t, None, None, Reduction::None)
        .sum(Kind::Float)
        / norm;
    let loss_l1 = loss_l1.unwrap_or_else(|| Tensor::zeros([], (Kind::Float, device)));
    let iou = loss_iou * cfg.reg_weight;
    let total = &iou + &loss_obj + &loss_cls + &loss_l1;
    Ok(LossOutput {
        total,
        iou,
        obj: loss_obj,
        cls: loss_cls,
        l1: loss_l1,
        num_fg,
        num_gt,
        images,
        fg_index: fg_idx,
        iou_weight,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use dyronet_nn::seeded::Seeded;

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).reshape(shape)
    }

    /// One 4×4 level at stride 8 (anchor centres 4, 12, 20, 28 on each axis).
    fn level() -> (Tensor, Tensor) {
        anchors(&[(4, 4)], &[8], Device::Cpu)
    }

    #[test]
    fn tal_presets_follow_tab_3_1() {
        let p = |f, s| TalParams::original(f, s).map(|p| (p.ignore_thr, p.ignore_value));
        assert_eq!(p("streamyolo", "s"), Some((0.5, 1.5)));
        assert_eq!(p("streamyolo", "nano"), Some((0.5, 1.5)));
        assert_eq!(p("streamyolo", "m"), Some((0.4, 1.7)));
        assert_eq!(p("longshortnet", "L"), Some((0.5, 1.6)));
        assert_eq!(p("damo_streamnet", "m"), Some((0.5, 1.5)));
        assert_eq!(p("yolox", "s"), None);
        assert_eq!(TalParams::DYRONET_UPSTREAM.ignore_value, 1.5);
    }

    /// GT (cx 12, cy 12, 16×16) = box [4, 20]²: only the anchor centred at (12, 12) is strictly
    /// inside (4 and 20 lie on the border); every anchor is within 2.5·8 = 20 px of the centre, so
    /// all 16 are candidates. All predictions equal the GT (IoU 1), so k = ⌊10·1⌋ = 10; the other 15
    /// carry the 1e5 penalty, so the 9 of them with the highest class score join anchor 5.
    #[test]
    fn simota_by_hand() {
        let (grid, strides) = level();
        let gt = t(&[12.0, 12.0, 16.0, 16.0], &[1, 4]);
        let boxes = gt.repeat([16, 1]);
        let obj = Tensor::zeros([16, 1], (Kind::Float, Device::Cpu));
        // class-0 logit of anchor i = i/4 (anchor 5 is in both priors anyway).
        let logits: Vec<f32> = (0..16).map(|i| i as f32 / 4.0).collect();
        let cls = Tensor::stack(
            &[
                t(&logits, &[16]),
                Tensor::zeros([16], (Kind::Float, Device::Cpu)),
            ],
            1,
        );
        let a = simota(
            &gt,
            &Tensor::from_slice(&[0.0f32]),
            &boxes,
            &obj,
            &cls,
            &grid,
            &strides,
            2.5,
        );
        let fg: Vec<i64> = vec_i64(&a.fg_mask.nonzero().squeeze_dim(1));
        let mut want: Vec<i64> = (7..16).collect();
        want.push(5);
        want.sort();
        assert_eq!(fg, want);
        assert_eq!(a.num_fg, 10);
        assert_eq!(vec_i64(&a.matched_gt), vec![0; 10]);
        assert_eq!(vec_f64(&a.pred_ious), vec![1.0; 10]);
    }

    /// Two identical GTs of different classes both take the single in-both anchor; it goes to the
    /// one whose class the prediction scores higher (lower cost).
    #[test]
    fn conflicts_go_to_the_cheaper_gt() {
        let (grid, strides) = level();
        // A 12×12 box at (12, 12): anchor 5 strictly inside, the others only in the centre prior.
        let gt = t(&[12.0, 12.0, 12.0, 12.0, 12.0, 12.0, 12.0, 12.0], &[2, 4]);
        // Predictions that overlap nothing except at anchor 5: IoU 1 there, 0 elsewhere → k = 1.
        let mut b = vec![0f32; 64];
        for i in 0..16 {
            b[i * 4..i * 4 + 4].copy_from_slice(&[100.0, 100.0, 1.0, 1.0]);
        }
        b[20..24].copy_from_slice(&[12.0, 12.0, 12.0, 12.0]);
        let boxes = t(&b, &[16, 4]);
        let obj = Tensor::zeros([16, 1], (Kind::Float, Device::Cpu));
        let mut c = vec![0f32; 32];
        c[5 * 2 + 1] = 3.0; // anchor 5 prefers class 1 = GT 1
        let cls = t(&c, &[16, 2]);
        let a = simota(
            &gt,
            &Tensor::from_slice(&[0.0f32, 1.0]),
            &boxes,
            &obj,
            &cls,
            &grid,
            &strides,
            2.5,
        );
        assert_eq!(vec_i64(&a.fg_mask.nonzero().squeeze_dim(1)), vec![5]);
        assert_eq!(vec_i64(&a.matched_gt), vec![1]);
        assert_eq!(vec_i64(&a.classes), vec![1]);
    }

    /// Head outputs of `b` images over a 4×4 (stride 8) and a 2×2 (stride 16) level, from a fixed
    /// pseudo-random stream: raw regression N(0, 0.3²), logits N(0, 1).
    fn random_outputs(b: i64, nc: i64) -> HeadOutputs {
        // A fixed stream owned by the test: libtorch's generator is process-global and the
        // tests run in parallel threads.
        let mut rng = Seeded::new(7);
        let a = 16 + 4;
        let (grid, strides) = anchors(&[(4, 4), (2, 2)], &[8, 16], Device::Cpu);
        let raw = rng.randn(&[b, a, 4], Kind::Float) * 0.3;
        let xy = (raw.narrow(2, 0, 2) + grid.unsqueeze(0)) * strides.view([1, -1, 1]);
        let wh = raw.narrow(2, 2, 2).exp() * strides.view([1, -1, 1]);
        let logits = rng.randn(&[b, a, 1 + nc], Kind::Float);
        HeadOutputs {
            preds: Tensor::cat(&[xy, wh, logits], 2),
            origin_preds: raw,
            grid,
            strides,
        }
    }

    /// Diverged head outputs (a NaN anywhere) are an error naming the cause, not a panic.
    #[test]
    fn non_finite_outputs_are_an_error() {
        let mut out = random_outputs(2, 3);
        let _ = out.preds.get(1).get(7).get(4).fill_(f64::NAN);
        let targets = Targets {
            future: Tensor::zeros([2, 5, 5], (Kind::Float, Device::Cpu)),
            current: Some(Tensor::zeros([2, 5, 5], (Kind::Float, Device::Cpu))),
        };
        let cfg = LossConfig::tal(3, TalParams::DYRONET_UPSTREAM);
        let e = detection_loss(&out, &targets, &cfg).expect_err("NaN");
        assert!(matches!(e, LossError::NonFinite(_)), "{e}");
        assert!(e.to_string().contains("diverged"), "{e}");
        out.preds = out.preds.nan_to_num(0.0, None, None);
        assert!(detection_loss(&out, &targets, &cfg).is_ok());
    }

    /// No GT anywhere: only objectness (target 0 on every anchor) remains, Σ softplus(obj) / 1.
    #[test]
    fn no_gt_gives_only_objectness() {
        let out = random_outputs(2, 3);
        let targets = Targets {
            future: Tensor::zeros([2, 5, 5], (Kind::Float, Device::Cpu)),
            current: Some(Tensor::zeros([2, 5, 5], (Kind::Float, Device::Cpu))),
        };
        let l = detection_loss(
            &out,
            &targets,
            &LossConfig::tal(3, TalParams::DYRONET_UPSTREAM),
        )
        .expect("loss");
        let v = l.values();
        assert_eq!((v.iou, v.cls, v.l1, v.num_fg), (0.0, 0.0, 0.0, 0));
        let want: f64 = vec_f64(&out.preds.narrow(2, 4, 1).flatten(0, -1))
            .iter()
            .map(|&x| x.max(0.0) + (-x.abs()).exp().ln_1p())
            .sum();
        assert!((v.obj - want).abs() < 1e-4 * want, "{} vs {want}", v.obj);
        assert!((v.total - want).abs() < 1e-4 * want);
        assert!(l.images.is_empty());
    }

    /// TAL IoUs: no current GT → 1; a future GT far from every current GT → ignore_value; one equal
    /// to a current GT → 1.
    #[test]
    fn tal_ious_per_gt() {
        let out = random_outputs(2, 3);
        let mut fut = vec![0f32; 2 * 3 * 5];
        fut[..5].copy_from_slice(&[0.0, 12.0, 12.0, 10.0, 10.0]);
        fut[5..10].copy_from_slice(&[1.0, 24.0, 20.0, 8.0, 12.0]);
        fut[15..20].copy_from_slice(&[2.0, 16.0, 16.0, 12.0, 12.0]);
        let mut cur = vec![0f32; 2 * 3 * 5];
        cur[..5].copy_from_slice(&[0.0, 12.0, 12.0, 10.0, 10.0]);
        let targets = Targets {
            future: t(&fut, &[2, 3, 5]),
            current: Some(t(&cur, &[2, 3, 5])),
        };
        let l = detection_loss(
            &out,
            &targets,
            &LossConfig::tal(3, TalParams::DYRONET_UPSTREAM),
        )
        .expect("loss");
        assert_eq!(l.images.len(), 2);
        let iou = |i: usize| vec_f64(l.images[i].tal_iou.as_ref().expect("tal"));
        assert_eq!(iou(0), vec![1.0, 1.5]);
        assert_eq!(iou(1), vec![1.0]);
        assert_eq!(l.num_gt, 3);
        assert!(l.num_fg >= 3);
        assert!(l.total.double_value(&[]).is_finite());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let out = random_outputs(2, 3);
        let good = || Tensor::zeros([2, 4, 5], (Kind::Float, Device::Cpu));
        let cfg = LossConfig::yolox(3, false);
        let e = detection_loss(
            &out,
            &Targets {
                future: Tensor::zeros([3, 4, 5], (Kind::Float, Device::Cpu)),
                current: None,
            },
            &cfg,
        );
        assert!(matches!(e, Err(LossError::Targets(_))));
        let e = detection_loss(
            &out,
            &Targets {
                future: good(),
                current: None,
            },
            &LossConfig::yolox(4, false),
        );
        assert!(matches!(e, Err(LossError::Shape(_))));
        let e = detection_loss(
            &out,
            &Targets {
                future: good(),
                current: None,
            },
            &LossConfig::tal(3, TalParams::DYRONET_UPSTREAM),
        );
        assert!(matches!(e, Err(LossError::Targets(_))));
        let mut f = vec![0f32; 40];
        f[..5].copy_from_slice(&[3.0, 10.0, 10.0, 5.0, 5.0]);
        let e = detection_loss(
            &out,
            &Targets {
                future: t(&f, &[2, 4, 5]),
                current: None,
            },
            &cfg,
        );
        let msg = e.map(|_| ()).expect_err("class 3 of 3").to_string();
        assert!(msg.contains("class 3"), "{msg}");
    }
}
