//! The periodic evaluation of a training run: the offline next-frame proxy (SPEC §6.4, clean
//! rule) of a model on the validation frames, COCO AP by `dyronet-eval` (per-frame detections and
//! the summary from [`dyronet_runtime::offline`]).

use dyronet_data::Detection;
use dyronet_detectors::zoo::Model;
use dyronet_eval::summary::Summary;
use dyronet_runtime::frameset::FrameSet;
use dyronet_runtime::offline::{frame_detections, proxy_summary_at};
use tch::Tensor;

/// Detections of `model` on every image position in `positions` (sequence order), each made
/// from the frame and its history within the sequence, in original-image pixels and keyed by the
/// input image. Runs under no-grad in eval mode, `batch` frames at a time; frames are moved to
/// `device`, where the model's weights are (decode + NMS stay on the host).
pub fn detect_frames(
    model: &Model,
    device: tch::Device,
    val: &FrameSet,
    positions: &[usize],
    batch: usize,
    conf: f32,
    nms: f64,
) -> Result<Vec<Detection>, String> {
    let gt = &val.gt;
    let hist = model.history();
    let mut cat_ids: Vec<i64> = gt.categories.iter().map(|c| c.id).collect();
    cat_ids.sort_unstable();
    let nc = model.head().num_classes as usize;
    let mut out = Vec::new();
    for chunk in positions.chunks(batch.max(1)) {
        // History of each frame within its sequence (fid counts back to the sequence start).
        let past_of = |i: usize, k: usize| -> usize {
            let fid = gt.images[i].fid.unwrap_or(0).max(0) as usize;
            i - k.min(fid)
        };
        let cur: Vec<(usize, bool)> = chunk.iter().map(|&i| (i, false)).collect();
        let x = val.stack(&cur).to_device(device);
        let past: Vec<Tensor> = (1..=hist)
            .map(|k| {
                let sel: Vec<(usize, bool)> =
                    chunk.iter().map(|&i| (past_of(i, k), false)).collect();
                val.stack(&sel).to_device(device)
            })
            .collect();
        let decoded = tch::no_grad(|| model.forward_frames(&x, &past, false).1);
        for (b, &i) in chunk.iter().enumerate() {
            out.extend(frame_detections(
                &decoded.get(b as i64),
                val,
                i,
                &cat_ids,
                nc,
                conf,
                nms,
            )?);
        }
    }
    Ok(out)
}

/// Offline-proxy COCO summary of `model` on the validation frames at `positions` (sorted image
/// positions; the GT is restricted to those images).
pub fn proxy_ap(
    model: &Model,
    device: tch::Device,
    val: &FrameSet,
    positions: &[usize],
) -> Result<Summary, String> {
    let dets = detect_frames(model, device, val, positions, 8, 0.01, 0.65)?;
    proxy_summary_at(val, positions, &dets)
}
