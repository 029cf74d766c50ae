//! `dyronet detect`: run a checkpoint on frames and write COCO results in original-image pixels.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use dyronet_data::argoverse::Layout;
use dyronet_data::preprocess::{decode_file, letterbox};
use dyronet_data::{CocoGt, Detection};
use dyronet_detectors::postprocess::postprocess;
use dyronet_detectors::zoo::{Detector, Model};
use tch::{Device, Tensor};

use crate::report::warn;

#[derive(Debug, Args)]
pub struct DetectArgs {
    /// Checkpoint (.pth or .safetensors); the family, scale and classes are detected from it.
    #[arg(long, value_name = "CKPT")]
    pub weights: PathBuf,
    /// Expected model, e.g. streamyolo-s, longshortnet-m, yolox-l, damo-s: an error if the
    /// checkpoint is something else (the model itself is always built from what the checkpoint
    /// contains).
    #[arg(long, value_name = "FAMILY-SCALE")]
    pub model: Option<String>,
    /// A directory of frames (.jpg/.png, sorted by name, one sequence).
    #[arg(
        long,
        value_name = "DIR",
        conflicts_with = "annotations",
        required_unless_present = "annotations"
    )]
    pub frames: Option<PathBuf>,
    /// Annotations (Argoverse-HD layout): frames are its images, sequences by `sid`.
    #[arg(long, value_name = "ANN.json", requires = "root")]
    pub annotations: Option<PathBuf>,
    /// Dataset root of --annotations (holding Argoverse-1.1/tracking/).
    #[arg(long, value_name = "ROOT")]
    pub root: Option<PathBuf>,
    /// Output COCO results JSON (boxes in original-image pixels, ltwh, unclipped).
    #[arg(long, value_name = "DETS.json")]
    pub out: PathBuf,
    /// Network input size HxW (YOLOX letterbox: resize by min ratio, pad 114 bottom/right).
    #[arg(long, default_value = "600x960")]
    pub size: String,
    /// StreamYOLO only: streaming (on_pipe) mode, reusing the previous frame's features.
    #[arg(long)]
    pub streaming: bool,
    /// Score threshold (obj × class confidence).
    #[arg(long, default_value_t = 0.01)]
    pub conf: f32,
    /// Class-aware NMS IoU threshold.
    #[arg(long, default_value_t = 0.65)]
    pub nms: f64,
    /// Also write every frame with its boxes (class colours, scores) as JPEG into this directory.
    #[arg(long, value_name = "OUTDIR")]
    pub draw: Option<PathBuf>,
    /// Boxes drawn with --draw need at least this score.
    #[arg(long, default_value_t = 0.3)]
    pub draw_conf: f32,
    /// Load what fits and report the rest (e.g. COCO-pretrained YOLOX weights with 80 classes).
    #[arg(long)]
    pub non_strict: bool,
}

fn parse_size(s: &str) -> anyhow::Result<(usize, usize)> {
    let (h, w) = s
        .split_once('x')
        .with_context(|| format!("--size {s:?}: expected HxW, e.g. 600x960"))?;
    Ok((
        h.trim().parse().context("--size height")?,
        w.trim().parse().context("--size width")?,
    ))
}

pub fn run(a: &DetectArgs) -> anyhow::Result<()> {
    let (h, w) = parse_size(&a.size)?;
    let ck = dyronet_ckpt::read(&a.weights)?;
    let (det, report) = Detector::from_checkpoint(&ck, !a.non_strict, Device::Cpu)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.weights.display()))?;
    if !report.is_exact() {
        warn(&format!(
            "--non-strict: {} key(s) not loaded:\n{}",
            report.missing.len() + report.unexpected.len() + report.shape_mismatch.len(),
            report.describe()
        ));
    }
    if !report.ignored.is_empty() {
        eprintln!(
            "{}: set aside {} distillation-teacher tensors (backbone_t.* / head_t.*; not used for \
             inference)",
            a.weights.display(),
            report.ignored.len()
        );
    }
    eprintln!(
        "{}: {} (depth {}, width {}), {} classes, input {h}x{w}{}",
        a.weights.display(),
        det.spec.family.name(),
        det.spec.scale.depth,
        det.spec.scale.width,
        det.spec.num_classes,
        if a.streaming { ", streaming" } else { "" }
    );
    if let Some(want) = &a.model {
        let scale = match (det.spec.scale.depth, det.spec.scale.width) {
            (d, w) if d == 0.33 && w == 0.5 => "s",
            (d, w) if d == 0.67 && w == 0.75 => "m",
            (d, w) if d == 1.0 && w == 1.0 => "l",
            _ => "custom",
        };
        let have = format!("{}-{scale}", det.spec.family.name());
        let fits = want
            .rsplit_once('-')
            .is_some_and(|(f, s)| det.spec.family.matches_name(f) && s.eq_ignore_ascii_case(scale));
        anyhow::ensure!(
            fits,
            "--model {want}: {} is a {have} checkpoint (depth {}, width {})",
            a.weights.display(),
            det.spec.scale.depth,
            det.spec.scale.width
        );
    }
    if a.streaming && !matches!(det.model, Model::StreamYolo(_)) {
        anyhow::bail!("--streaming is only available for StreamYOLO checkpoints");
    }
    // Sequences of (image id, path), and the category id of each class index.
    let (sequences, cat_ids): (Vec<Vec<(i64, PathBuf)>>, Vec<i64>) =
        match (&a.frames, &a.annotations, &a.root) {
            (Some(dir), _, _) => {
                let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                    .with_context(|| format!("cannot read {}", dir.display()))?
                    .filter_map(Result::ok)
                    .map(|e| e.path())
                    .filter(|p| {
                        p.extension().is_some_and(|x| {
                            matches!(
                                x.to_string_lossy().to_lowercase().as_str(),
                                "jpg" | "jpeg" | "png"
                            )
                        })
                    })
                    .collect();
                files.sort();
                anyhow::ensure!(!files.is_empty(), "{}: no .jpg/.png frames", dir.display());
                (
                    vec![files
                        .into_iter()
                        .enumerate()
                        .map(|(i, p)| (i as i64, p))
                        .collect()],
                    (0..det.spec.num_classes).collect(),
                )
            }
            (None, Some(ann), Some(root)) => {
                let gt = CocoGt::read(ann)?;
                let layout = Layout {
                    annotations: ann.clone(),
                    image_root: root.join("Argoverse-1.1").join("tracking"),
                };
                let frames = gt.frames_by_sequence(&ann.display().to_string())?;
                let seqs = frames
                    .iter()
                    .map(|f| {
                        f.iter()
                            .map(|&i| {
                                Ok((
                                    gt.images[i].id,
                                    layout
                                        .image_path(&gt, i)
                                        .with_context(|| format!("images[{i}] names no file"))?,
                                ))
                            })
                            .collect::<anyhow::Result<Vec<_>>>()
                    })
                    .collect::<anyhow::Result<Vec<_>>>()?;
                let mut cats: Vec<i64> = gt.categories.iter().map(|c| c.id).collect();
                cats.sort_unstable();
                (seqs, cats)
            }
            _ => anyhow::bail!("give --frames DIR, or --annotations ANN.json with --root ROOT"),
        };
    let total: usize = sequences.iter().map(Vec::len).sum();
    let mut out: Vec<Detection> = Vec::new();
    let mut done = 0usize;
    let t0 = std::time::Instant::now();
    for seq in &sequences {
        let mut past: Vec<Tensor> = Vec::new(); // t-1, t-2, ... (most recent first)
        let mut buffer: Option<[Tensor; 3]> = None;
        for (image_id, path) in seq {
            let img = decode_file(path)?;
            let (chw, r) = letterbox(&img, h, w);
            let x = Tensor::from_slice(&chw).reshape([1, 3, h as i64, w as i64]);
            let decoded = match (&det.model, a.streaming) {
                (Model::StreamYolo(m), true) => {
                    let o = tch::no_grad(|| m.forward_streaming(&x, buffer.as_ref(), false));
                    buffer = Some(o.pan_t);
                    o.decoded
                }
                _ => det.detect(&x, &past),
            };
            let pred: Vec<f32> = Vec::<f32>::try_from(decoded.get(0).flatten(0, -1))?;
            let dets = postprocess(&pred, det.spec.num_classes as usize, a.conf, a.nms, false);
            if let Some(dir) = &a.draw {
                draw(dir, *image_id, &img, &dets, r, a.draw_conf)?;
            }
            for d in dets {
                let (x1, y1) = (d.bbox.x1 / r, d.bbox.y1 / r);
                out.push(Detection {
                    image_id: *image_id,
                    category_id: cat_ids.get(d.class).copied().unwrap_or(d.class as i64),
                    bbox: [x1, y1, d.bbox.x2 / r - x1, d.bbox.y2 / r - y1],
                    score: f64::from(d.score()),
                });
            }
            past.insert(0, x);
            past.truncate(det.history().max(1));
            done += 1;
            if done.is_multiple_of(50) || done == total {
                eprintln!(
                    "detect: {done}/{total} frames ({:.1} frames/s)",
                    done as f64 / t0.elapsed().as_secs_f64()
                );
            }
        }
    }
    write_results(&a.out, &out)?;
    eprintln!(
        "wrote {} detections for {total} frames to {}",
        out.len(),
        a.out.display()
    );
    Ok(())
}

/// Write `img` with the boxes of `dets` (input pixels, divided by `r`) as `<dir>/<image_id>.jpg`.
fn draw(
    dir: &Path,
    image_id: i64,
    img: &dyronet_data::preprocess::BgrImage,
    dets: &[dyronet_detectors::postprocess::Det],
    r: f64,
    min_score: f32,
) -> anyhow::Result<()> {
    use dyronet_data::synth::{font, jpeg, preview::CLASS_COLOURS, raster::Canvas};
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut cv = Canvas::new(img.width, img.height);
    for (px, bgr) in cv.rgb.chunks_exact_mut(3).zip(img.data.chunks_exact(3)) {
        px.copy_from_slice(&[bgr[2], bgr[1], bgr[0]]);
    }
    for d in dets.iter().filter(|d| d.score() >= min_score) {
        let c = CLASS_COLOURS[d.class % CLASS_COLOURS.len()];
        // Clip to the frame first: a box may extend far outside it (boxes are not clipped).
        let clip = |v: f64, hi: usize| (v / r).round().clamp(-1.0, hi as f64) as i64;
        let (x0, y0) = (clip(d.bbox.x1, img.width), clip(d.bbox.y1, img.height));
        let (x1, y1) = (clip(d.bbox.x2, img.width), clip(d.bbox.y2, img.height));
        if x1 <= x0 || y1 <= y0 {
            continue;
        }
        cv.outline(x0, y0, x1, y1, 2, c);
        font::draw_text(
            &mut cv,
            x0.max(0) as usize,
            (y0 - 10).max(0) as usize,
            &format!("{} {:.2}", d.class, d.score()),
            1,
            c,
        );
    }
    let mut bytes = Vec::new();
    jpeg::encode_rgb(&cv.rgb, cv.w, cv.h, 90, &mut bytes);
    let p = dir.join(format!("{image_id}.jpg"));
    std::fs::write(&p, bytes).with_context(|| format!("cannot write {}", p.display()))
}

fn write_results(path: &Path, dets: &[Detection]) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_string(dets)?)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))?;
    Ok(())
}
