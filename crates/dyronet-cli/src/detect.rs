//! `dyronet detect`: run a checkpoint (or a DyRoNet bank through the dispatcher) on frames and
//! write COCO results in original-image pixels.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use dyronet_data::preprocess::{decode_file, letterbox};
use dyronet_data::{CocoGt, Detection};
use dyronet_detectors::postprocess::postprocess;
use dyronet_detectors::zoo::{Detector, Model};
use dyronet_router::{Bank, Dispatcher, FrameIn, Mode, Policy, StaleBuffer};
use tch::{Device, Tensor};

use crate::report::warn;

#[derive(Debug, Args)]
pub struct DetectArgs {
    /// Checkpoint (.pth or .safetensors); the family, scale and classes are detected from it.
    #[arg(
        long,
        value_name = "CKPT",
        required_unless_present = "bank",
        conflicts_with = "bank"
    )]
    pub weights: Option<PathBuf>,
    /// A DyRoNet model bank (TOML, see `dyronet router inspect --help`) instead of one
    /// checkpoint: per frame the --policy picks a branch and only that branch runs, with the
    /// history it needs kept as raw frames.
    #[arg(long, value_name = "BANK.toml")]
    pub bank: Option<PathBuf>,
    /// With --bank: how the branch is chosen: router (the speed router on ΔI_t), fixed:K,
    /// random[:SEED], mean-diff (larger branch when the mean frame difference is > 0).
    #[arg(long, default_value = "router", requires = "bank")]
    pub policy: String,
    /// With --bank --streaming: a StreamYOLO branch whose feature buffer is stale (it did not run
    /// on the previous frame) recomputes the support features from the stored raw frame
    /// (recompute, exact) or uses the current frame as support (current-frame, cheaper).
    /// Default: the bank's `stale_buffer`, else recompute.
    #[arg(long, value_name = "RULE", requires = "bank")]
    pub stale_buffer: Option<String>,
    /// With --bank: write the branch chosen for every frame as JSON lines (image_id, sequence,
    /// frame, branch, name, router probabilities).
    #[arg(long, value_name = "LOG.jsonl", requires = "bank")]
    pub selection_log: Option<PathBuf>,
    /// Expected model, e.g. streamyolo-s, longshortnet-m, yolox-l, damo-s: an error if the
    /// checkpoint is something else (the model itself is always built from what the checkpoint
    /// contains).
    #[arg(long, value_name = "FAMILY-SCALE", conflicts_with = "bank")]
    pub model: Option<String>,
    /// A directory of frames (.jpg/.png, sorted by name, one sequence).
    #[arg(
        long,
        value_name = "DIR",
        conflicts_with = "annotations",
        required_unless_present_any = ["annotations", "video"]
    )]
    pub frames: Option<PathBuf>,
    /// A video file (mp4/avi/mkv, decoded by the system's ffmpeg): one sequence, image ids
    /// 0..n-1 in frame order.
    #[arg(long, value_name = "VIDEO", conflicts_with_all = ["frames", "annotations"])]
    pub video: Option<PathBuf>,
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
    /// StreamYOLO only: streaming (on_pipe) mode, reusing the previous frame's features (with
    /// --bank: for the StreamYOLO branches).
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
    /// Also write the frames with their boxes drawn (as --draw) into this video (mp4, H.264
    /// through ffmpeg) at the input video's frame rate (30 fps for image frames).
    #[arg(long, value_name = "OUT.mp4")]
    pub save_video: Option<PathBuf>,
    /// Boxes drawn with --draw or --save-video need at least this score.
    #[arg(long, default_value_t = 0.3)]
    pub draw_conf: f32,
    /// Load what fits and report the rest (e.g. COCO-pretrained YOLOX weights with 80 classes).
    /// A bank sets this with `strict = false` in its file.
    #[arg(long, conflicts_with = "bank")]
    pub non_strict: bool,
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
    #[command(flatten)]
    pub precision: crate::precision::PrecisionArgs,
}

/// `--size HxW` ([`dyronet_data::preprocess::parse_hw`]).
pub fn parse_size(s: &str) -> anyhow::Result<(usize, usize)> {
    dyronet_data::preprocess::parse_hw(s).map_err(|e| anyhow::anyhow!("--size {e}"))
}

/// Load one checkpoint, with the --model and --streaming checks.
fn load_single(
    a: &DetectArgs,
    weights: &Path,
    h: usize,
    w: usize,
    device: Device,
) -> anyhow::Result<Detector> {
    let ck = dyronet_ckpt::read(weights)?;
    let (det, report) = Detector::from_checkpoint(&ck, !a.non_strict, device)
        .map_err(|e| anyhow::anyhow!("{}: {e}", weights.display()))?;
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
            weights.display(),
            report.ignored.len()
        );
    }
    eprintln!(
        "{}: {} (depth {}, width {}), {} classes, input {h}x{w}{}",
        weights.display(),
        det.spec.family.name(),
        det.spec.scale.depth,
        det.spec.scale.width,
        det.spec.num_classes,
        if a.streaming { ", streaming" } else { "" }
    );
    if let Some(want) = &a.model {
        let scale = det.spec.scale.name().unwrap_or("custom");
        let have = format!("{}-{scale}", det.spec.family.name());
        let fits = want
            .rsplit_once('-')
            .is_some_and(|(f, s)| det.spec.family.matches_name(f) && s.eq_ignore_ascii_case(scale));
        anyhow::ensure!(
            fits,
            "--model {want}: {} is a {have} checkpoint (depth {}, width {})",
            weights.display(),
            det.spec.scale.depth,
            det.spec.scale.width
        );
    }
    if a.streaming && !matches!(det.model, Model::StreamYolo(_)) {
        anyhow::bail!("--streaming is only available for StreamYOLO checkpoints");
    }
    Ok(det)
}

/// What runs on the frames: a bank (or one detector as a bank of one branch) through the
/// dispatcher, which keeps the history and the StreamYOLO buffer.
struct Engine<'b> {
    disp: Dispatcher<'b>,
    log: Option<std::io::BufWriter<std::fs::File>>,
    /// One detector (`--weights`): no per-branch report.
    single: bool,
}

impl Engine<'_> {
    /// Decoded `[A, 5 + C]` for frame `x` `[1, 3, H, W]` of sequence `seq`, and the caption of
    /// a routed frame (the branch that ran and the router's probability of it; `None` for one
    /// detector).
    fn frame(
        &mut self,
        x: Tensor,
        seq: usize,
        first: bool,
        image_id: i64,
    ) -> anyhow::Result<(Tensor, Option<String>)> {
        let mut out = self.disp.step(vec![FrameIn {
            stream: 0,
            frame: x,
            new_sequence: first,
        }])?;
        let r = out.pop().context("dispatcher returned no output")?;
        if let Some(w) = &mut self.log {
            use std::io::Write;
            let line = serde_json::json!({
                "image_id": image_id,
                "sequence": seq,
                "frame": r.frame_index,
                "branch": r.branch,
                "name": self.disp.bank.branches[r.branch].name,
                "probs": r.probs,
            });
            writeln!(w, "{line}")?;
        }
        let caption = (!self.single).then(|| {
            let name = &self.disp.bank.branches[r.branch].name;
            match r.probs.as_ref().and_then(|p| p.get(r.branch)) {
                Some(p) => format!("frame {} · branch {name} (router p {p:.2})", r.frame_index),
                None => format!("frame {} · branch {name}", r.frame_index),
            }
        });
        Ok((r.decoded, caption))
    }
}

pub fn run(a: &DetectArgs) -> anyhow::Result<()> {
    let (h, w) = parse_size(&a.size)?;
    let bank = match (&a.bank, &a.weights) {
        (Some(p), _) => a.device.load_bank(p)?,
        (None, Some(weights)) => Bank::single(
            "model",
            load_single(a, weights, h, w, a.device.resolve()?)?,
            &weights.display().to_string(),
        ),
        (None, None) => anyhow::bail!("give --weights CKPT or --bank BANK.toml"),
    };
    let bank = a.precision.prepare_bank(bank)?;
    let single = a.bank.is_none();
    let mut engine = if single {
        let mode = if a.streaming {
            Mode::Streaming {
                stale: bank.stale_buffer,
            }
        } else {
            Mode::Offline
        };
        Engine {
            disp: Dispatcher::new(&bank, Policy::Fixed(0), mode)?,
            log: None,
            single,
        }
    } else {
        {
            let names: Vec<String> = bank.branches.iter().map(|b| b.name.clone()).collect();
            let policy = Policy::parse(&a.policy, &names)?;
            let mode = if a.streaming {
                Mode::Streaming {
                    stale: match &a.stale_buffer {
                        Some(s) => StaleBuffer::parse(s)?,
                        None => bank.stale_buffer,
                    },
                }
            } else {
                Mode::Offline
            };
            eprintln!(
                "{}: {} branches ({}), policy {policy:?}, input {h}x{w}{}",
                a.bank
                    .as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_default(),
                bank.k(),
                bank.branches
                    .iter()
                    .map(|b| b.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
                if a.streaming { ", streaming" } else { "" }
            );
            let log = match &a.selection_log {
                Some(p) => Some(std::io::BufWriter::new(
                    std::fs::File::create(p)
                        .with_context(|| format!("cannot create {}", p.display()))?,
                )),
                None => None,
            };
            Engine {
                disp: Dispatcher::new(&bank, policy, mode)?,
                log,
                single,
            }
        }
    };
    let num_classes = bank.num_classes();
    // Sequences of (image id, path), and the category id of each class index.
    let mut names_from_gt: Vec<String> = Vec::new();
    let mut video = match &a.video {
        Some(p) => {
            let r = dyronet_runtime::video::VideoReader::open(p)?;
            eprintln!(
                "{}: {}x{}, {:.3} fps, {} frames",
                p.display(),
                r.info.width,
                r.info.height,
                r.info.fps,
                r.info.frames
            );
            Some(r)
        }
        None => None,
    };
    let (sequences, cat_ids): (Vec<Vec<(i64, PathBuf)>>, Vec<i64>) =
        match (&a.frames, &a.annotations, &a.root) {
            _ if video.is_some() => (Vec::new(), (0..num_classes).collect()),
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
                    (0..num_classes).collect(),
                )
            }
            (None, Some(ann), Some(root)) => {
                let gt = CocoGt::read(ann)?;
                let f = dyronet_runtime::frames::SplitFrames::of(&gt, ann, root)?;
                for &id in &f.cat_ids {
                    if let Some(c) = gt.categories.iter().find(|c| c.id == id) {
                        names_from_gt.push(c.name.clone());
                    }
                }
                (f.seqs, f.cat_ids)
            }
            _ => anyhow::bail!(
                "give --frames DIR, --video VIDEO, or --annotations ANN.json with --root ROOT"
            ),
        };
    // Class names on the drawn frames: the annotation file's categories, else Argoverse-HD's
    // eight classes for an 8-class model, else the class index.
    let class_names: Vec<String> = if names_from_gt.len() == num_classes as usize {
        names_from_gt
    } else if num_classes as usize == dyronet_data::argoverse::CLASSES.len() {
        dyronet_data::argoverse::CLASSES
            .iter()
            .map(|c| c.to_string())
            .collect()
    } else {
        (0..num_classes).map(|c| c.to_string()).collect()
    };
    let mut total: usize = sequences.iter().map(Vec::len).sum();
    if let Some(v) = &video {
        total = v.info.frames;
    }
    let fps = video.as_ref().map_or(30.0, |v| v.info.fps);
    let mut out: Vec<Detection> = Vec::new();
    let mut saver: Option<dyronet_runtime::video::VideoWriter> = None;
    let bar = crate::progress::bar(total as u64, "detect", "frames");
    let mut frame = |si: usize,
                     fi: usize,
                     image_id: i64,
                     img: &dyronet_data::preprocess::BgrImage|
     -> anyhow::Result<()> {
        {
            let image_id = &image_id;
            let (chw, r) = letterbox(img, h, w);
            let x = Tensor::from_slice(&chw).reshape([1, 3, h as i64, w as i64]);
            let (decoded, caption) = engine.frame(x, si, fi == 0, *image_id)?;
            let pred: Vec<f32> = Vec::<f32>::try_from(decoded.flatten(0, -1))?;
            let dets = postprocess(&pred, num_classes as usize, a.conf, a.nms, false);
            if a.draw.is_some() || a.save_video.is_some() {
                let captions: Vec<_> = caption
                    .into_iter()
                    .map(|c| dyronet_plot::frame::Caption::new(c, dyronet_plot::frame::Edge::Top))
                    .collect();
                let cv = annotate(img, &dets, r, a.draw_conf, &class_names, &captions)?;
                if let Some(dir) = &a.draw {
                    write_jpeg(dir, *image_id, &cv)?;
                }
                if let Some(p) = &a.save_video {
                    if saver.is_none() {
                        saver = Some(dyronet_runtime::video::VideoWriter::create(
                            p,
                            cv.width as usize,
                            cv.height as usize,
                            fps,
                            dyronet_runtime::video::PixelOrder::Rgb,
                            &dyronet_runtime::video::Encoding::default(),
                        )?);
                    }
                    if let Some(sv) = &mut saver {
                        sv.write_frame(&cv.rgb)?;
                    }
                }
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
            bar.inc(1);
        }
        Ok(())
    };
    if let Some(v) = &mut video {
        let mut fi = 0;
        while let Some(img) = v.next_frame()? {
            frame(0, fi, fi as i64, &img)?;
            fi += 1;
        }
        total = fi;
    }
    for (si, seq) in sequences.iter().enumerate() {
        for (fi, (image_id, path)) in seq.iter().enumerate() {
            let img = decode_file(path)?;
            frame(si, fi, *image_id, &img)?;
        }
    }
    bar.finish();
    if let Some(sv) = saver {
        let n = sv.finish()?;
        if let Some(p) = &a.save_video {
            eprintln!(
                "wrote {n} annotated frames at {fps:.3} fps to {}",
                p.display()
            );
        }
    }
    if !engine.single {
        let Engine { disp, log, .. } = &mut engine;
        if let Some(w) = log {
            use std::io::Write;
            w.flush().context("selection log")?;
        }
        let st = &disp.stats;
        let n = st.frames.max(1) as f64;
        for (b, c) in disp.bank.branches.iter().zip(&st.per_branch) {
            eprintln!(
                "  branch {:<24} {c:>7} frames ({:5.1} %)",
                b.name,
                100.0 * *c as f64 / n
            );
        }
        eprintln!(
            "  per frame: policy {:.2} ms, branches {:.2} ms{}",
            1e3 * st.router_s / n,
            1e3 * st.branch_s / n,
            if st.recomputed > 0 {
                format!(", {} stale buffers recomputed", st.recomputed)
            } else {
                String::new()
            }
        );
    }
    write_results(&a.out, &out)?;
    eprintln!(
        "wrote {} detections for {total} frames to {}",
        out.len(),
        a.out.display()
    );
    Ok(())
}

/// `img` with the boxes of `dets` (input pixels, divided by `r`) at or above `min_score` drawn,
/// each labelled with its class name and score, and `captions` (drawn by dyronet-plot).
pub(crate) fn annotate(
    img: &dyronet_data::preprocess::BgrImage,
    dets: &[dyronet_detectors::postprocess::Det],
    r: f64,
    min_score: f32,
    class_names: &[String],
    captions: &[dyronet_plot::frame::Caption],
) -> anyhow::Result<dyronet_plot::frame::RgbFrame> {
    use dyronet_plot::frame::{FrameBox, RgbFrame};
    let mut f = RgbFrame::from_bgr(img.width as u32, img.height as u32, &img.data)?;
    let boxes: Vec<FrameBox> = dets
        .iter()
        .filter(|d| d.score() >= min_score)
        .map(|d| FrameBox {
            ltrb: [d.bbox.x1 / r, d.bbox.y1 / r, d.bbox.x2 / r, d.bbox.y2 / r],
            class: d.class,
            label: format!(
                "{} {:.2}",
                class_names
                    .get(d.class)
                    .map_or_else(|| d.class.to_string(), String::clone),
                d.score()
            ),
        })
        .collect();
    f.annotate(&boxes, captions)?;
    Ok(f)
}

/// Write a drawn frame as `<dir>/<image_id>.jpg`.
fn write_jpeg(dir: &Path, image_id: i64, f: &dyronet_plot::frame::RgbFrame) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut bytes = Vec::new();
    dyronet_data::synth::jpeg::encode_rgb(
        &f.rgb,
        f.width as usize,
        f.height as usize,
        90,
        &mut bytes,
    );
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
