//! Offline scoring of per-frame outputs: the detections of one decoded head output in
//! original-image pixels, and the offline next-frame proxy (SPEC §6.4, clean rule) COCO summary of
//! detections made on a [`FrameSet`], by `dyronet-eval`.

use dyronet_data::Detection;
use dyronet_detectors::postprocess::postprocess;
use dyronet_eval::coco::CocoIndex;
use dyronet_eval::proxy::{rekey, ProxyRule};
use dyronet_eval::summary::Summary;
use tch::Tensor;

use crate::frameset::FrameSet;

/// The detections of one decoded head output `[A, 5 + C]` (input pixels) of image position `i`:
/// postprocessed (score threshold `conf`, class-wise NMS at `nms`) and mapped back to
/// original-image pixels. `cat_ids` are the dataset's category ids, sorted.
pub fn frame_detections(
    decoded: &Tensor,
    val: &FrameSet,
    i: usize,
    cat_ids: &[i64],
    nc: usize,
    conf: f32,
    nms: f64,
) -> Result<Vec<Detection>, String> {
    let pred: Vec<f32> = Vec::<f32>::try_from(decoded.flatten(0, -1)).map_err(|e| e.to_string())?;
    let r = val.ratios[i];
    Ok(postprocess(&pred, nc, conf, nms, false)
        .into_iter()
        .map(|d| {
            let (x1, y1) = (d.bbox.x1 / r, d.bbox.y1 / r);
            Detection {
                image_id: val.gt.images[i].id,
                category_id: cat_ids.get(d.class).copied().unwrap_or(d.class as i64),
                bbox: [x1, y1, d.bbox.x2 / r - x1, d.bbox.y2 / r - y1],
                score: f64::from(d.score()),
            }
        })
        .collect())
}

/// Offline-proxy COCO summary (clean rule) of detections made on the image positions
/// `positions` of `val` (sorted; the GT is restricted to those images).
pub fn proxy_summary_at(
    val: &FrameSet,
    positions: &[usize],
    dets: &[Detection],
) -> Result<Summary, String> {
    let mut gt = val.gt.clone();
    if positions.len() < gt.images.len() {
        let keep: std::collections::HashSet<i64> =
            positions.iter().map(|&i| gt.images[i].id).collect();
        gt.images.retain(|im| keep.contains(&im.id));
        gt.annotations.retain(|a| keep.contains(&a.image_id));
    }
    let (scored, _) = rekey(&gt, dets, &ProxyRule::Clean).map_err(|e| e.to_string())?;
    let index = CocoIndex::new(&gt).map_err(|e| e.to_string())?;
    Ok(Summary::from_eval(&index.evaluate(&scored)))
}

/// [`proxy_summary_at`] on the first `n` image positions.
pub fn proxy_summary(val: &FrameSet, n: usize, dets: &[Detection]) -> Result<Summary, String> {
    let positions: Vec<usize> = (0..n.min(val.len())).collect();
    proxy_summary_at(val, &positions, dets)
}
