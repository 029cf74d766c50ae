//! The synthetic driving world: a plain-Rust renderer that writes the Argoverse-HD layout.
//!
//! `dyronet data synth` generates sequences in which ego speed, yaw rate, object sizes, weather
//! and lighting are controlled and labelled, so DyRoNet's premise (the frame difference reveals
//! the ego's speed) can be tested without real driving data. The output is laid out exactly like
//! Argoverse-HD (SPEC §5.1-5.3), so every other command reads it like the real set:
//!
//! ```text
//! ROOT/Argoverse-HD/annotations/{train,val}.json
//! ROOT/Argoverse-1.1/tracking/<split>/<log id>/ring_front_center/ring_front_center_<ns>.jpg
//! ```
//!
//! Each image entry carries, besides `id, sid, fid, name, width, height`, the per-frame metadata
//! `ego_speed_mps`, `yaw_rate_dps`, `motion_state` (`stop | straight | turning`), `weather`
//! (`sunny | cloudy | rainy`) and `time_of_day` (`day | night`). Boxes are the **visible** extent of
//! each object after occlusion (painter's algorithm with an object-id buffer), clipped to the
//! frame; objects that are fully hidden or narrower / lower than 2 px are not labelled. `track`
//! ids are stable across the frames of a sequence. Annotation ids start at 1 (pycocotools treats a
//! matched id 0 as unmatched, SPEC §6.1).
//!
//! Every frame is a pure function of (seed, sequence, frame index), so the output is identical for
//! a seed whatever the thread count, and frames are rendered in parallel.
//!
//! The ego schedule has two modes ([`ScheduleMode`], `SynthConfig::schedule`,
//! `data synth --schedule`):
//!
//! - `varying` (the default): short segments (1 to 4 s, median 2.5 s), each a real transition
//!   under acceleration limits (2 to 3 m/s² up, 3.5 to 5 m/s² down) and a short hold: pulling
//!   away, braking to a stop, changing speed, turning in and out, so a 4 s clip shows two or more
//!   motion states or a speed range of 8 m/s or more; while the ego stands, a moving vehicle is
//!   kept in view.
//! - `classic`: segments of 2 to 7 s, each state held at one speed (the first worlds, on which the
//!   bundled bank was trained); unchanged, a seed gives the same bytes as before the modes existed.
//!
//! Besides the annotation files, `ROOT/Argoverse-HD/synth.json` records how the world was made
//! (generator, schedule mode, seed, sequences, frames, size, split ratio, JPEG quality).
//!
//! Modules: [`rng`] (SplitMix64), [`world`] (road, ego schedule, objects), [`render`] (camera and
//! painter), [`raster`] (polygon fill + id buffer), [`jpeg`] (encoder), [`preview`] and [`font`].

pub mod font;
pub mod jpeg;
pub mod preview;
pub mod raster;
pub mod render;
pub mod rng;
pub mod world;

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;
use serde_json::{json, Value};

use crate::coco::{Annotation, Category, CocoGt, Image};
use rng::Rng;
pub use world::ScheduleMode;
use world::{MotionState, Sequence, TimeOfDay, Weather};

/// The Argoverse-HD classes, ids 0..7 (SPEC §5.2).
pub use crate::argoverse::CLASSES as CATEGORIES;

/// Frames rendered by one parallel job (consecutive frames of one sequence).
const CHUNK: usize = 24;
/// Nanoseconds between frames at 30 FPS (the `name` timestamps).
const FRAME_NS: u64 = 33_333_333;

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    /// Number of sequences over both splits.
    pub sequences: usize,
    /// Frames per sequence (30 FPS).
    pub frames: usize,
    /// Image width and height in pixels.
    pub width: usize,
    pub height: usize,
    pub seed: u64,
    /// Share of the sequences that go to `train` (the rest to `val`).
    pub split_ratio: f64,
    /// JPEG quality, 1..=100.
    pub jpeg_quality: u8,
    /// How the ego schedule is built (module docs).
    pub schedule: ScheduleMode,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            sequences: 10,
            frames: 300,
            width: 960,
            height: 600,
            seed: 0,
            split_ratio: 0.7,
            jpeg_quality: 88,
            schedule: ScheduleMode::Varying,
        }
    }
}

/// Every way generating the world can fail.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("invalid synth settings: {0}")]
    Config(String),
    #[error("{0} exists and is not empty (use --force to replace the generated folders in it)")]
    NotEmpty(PathBuf),
    #[error("cannot write {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot serialise {path}: {source}")]
    Json {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("image {path}: {source}")]
    Image {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error(transparent)]
    Data(#[from] crate::DataError),
    #[error("{0}")]
    Preview(String),
}

/// Worker threads used for rendering (rayon's pool; `RAYON_NUM_THREADS` sets it).
pub fn threads() -> usize {
    rayon::current_num_threads()
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl SynthConfig {
    /// Check the settings; the error says what to change.
    pub fn validate(&self) -> Result<(), SynthError> {
        let bad = |m: String| Err(SynthError::Config(m));
        if self.sequences == 0 {
            return bad("--sequences must be at least 1".into());
        }
        if self.frames == 0 {
            return bad("--frames must be at least 1".into());
        }
        if !(16..=8192).contains(&self.width) || !(16..=8192).contains(&self.height) {
            return bad(format!(
                "image size {}x{} (HxW) is outside 16..8192 pixels per side",
                self.height, self.width
            ));
        }
        if !(0.0..=1.0).contains(&self.split_ratio) {
            return bad(format!(
                "--split-ratio {} must be within 0..1",
                self.split_ratio
            ));
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return bad(format!("JPEG quality {} must be 1..100", self.jpeg_quality));
        }
        Ok(())
    }

    /// Number of sequences in `train`; both splits get at least one when there are two or more.
    pub fn train_count(&self) -> usize {
        let n = self.sequences;
        let t = ((n as f64) * self.split_ratio).round() as usize;
        if n >= 2 {
            t.clamp(1, n - 1)
        } else {
            t.min(n)
        }
    }
}

/// One sequence of the plan: which split, its index there, and its conditions.
#[derive(Debug, Clone, Copy)]
pub struct PlannedSequence {
    pub split: &'static str,
    pub sid: usize,
    pub seed: u64,
    pub weather: Weather,
    pub time: TimeOfDay,
}

/// The sequences of a world: the first six cycle through every weather x lighting combination
/// (in a seed-dependent order), later ones are drawn with Argoverse-like weights (mostly day).
pub fn plan(cfg: &SynthConfig) -> Vec<PlannedSequence> {
    let mut r = Rng::new(cfg.seed).fork(0x5eed);
    let combos = [
        (Weather::Sunny, TimeOfDay::Day),
        (Weather::Cloudy, TimeOfDay::Day),
        (Weather::Rainy, TimeOfDay::Day),
        (Weather::Sunny, TimeOfDay::Night),
        (Weather::Cloudy, TimeOfDay::Night),
        (Weather::Rainy, TimeOfDay::Night),
    ];
    let mut cycle = combos;
    r.shuffle(&mut cycle);
    let n_train = cfg.train_count();
    (0..cfg.sequences)
        .map(|i| {
            let (weather, time) = if i < cycle.len() {
                cycle[i]
            } else {
                combos[r.weighted(&[0.35, 0.3, 0.1, 0.1, 0.07, 0.08])]
            };
            let (split, sid) = if i < n_train {
                ("train", i)
            } else {
                ("val", i - n_train)
            };
            PlannedSequence {
                split,
                sid,
                seed: rng::hash(&[cfg.seed, i as u64, 0x5e9]),
                weather,
                time,
            }
        })
        .collect()
}

/// Generation progress, reported after each finished chunk of frames.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    pub done: usize,
    pub total: usize,
}

/// Statistics of a generated world.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct SynthSummary {
    /// The ego schedule mode (`classic` or `varying`).
    pub schedule: String,
    pub frames: usize,
    pub boxes: usize,
    /// Boxes per category name.
    pub per_class: BTreeMap<String, usize>,
    /// COCO area bins (small < 32², medium < 96², large).
    pub small: usize,
    pub medium: usize,
    pub large: usize,
    /// Frames per motion state.
    pub frames_per_state: BTreeMap<String, usize>,
    /// Mean absolute difference (0..255, over all channels) between each frame and the previous
    /// one, on the rendered frames, per motion state of the later frame (fid 0 is skipped).
    pub mean_frame_diff: BTreeMap<String, f64>,
}

impl SynthSummary {
    /// Share of boxes that are COCO-small.
    pub fn small_share(&self) -> f64 {
        self.small as f64 / self.boxes.max(1) as f64
    }
}

struct FrameOut {
    labels: Vec<render::FrameLabel>,
    diff: Option<f64>,
}

fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
    let s: u64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as i32 - y as i32).unsigned_abs() as u64)
        .sum();
    s as f64 / a.len().max(1) as f64
}

/// `ring_front_center_<ns>.jpg`: a 30 FPS timestamp per frame.
fn frame_name(global_seq: usize, fid: usize) -> String {
    let ns =
        315_966_000_000_000_000u64 + global_seq as u64 * 1_000_000_000_000 + fid as u64 * FRAME_NS;
    format!("ring_front_center_{ns}.jpg")
}

/// The annotation file path of a split under `root`.
pub fn annotation_path(root: &Path, split: &str) -> PathBuf {
    crate::argoverse::Layout::argoverse(root, split).annotations
}

/// The image folder that `seq_dirs` entries are relative to.
pub fn tracking_root(root: &Path) -> PathBuf {
    crate::argoverse::Layout::argoverse(root, "").image_root
}

/// Prepare `root`: it must be missing or empty unless `force`, which removes the generated
/// `Argoverse-HD` and `Argoverse-1.1` folders in it (nothing else).
fn prepare_root(root: &Path, force: bool) -> Result<(), SynthError> {
    if root.exists() {
        if !root.is_dir() {
            return Err(SynthError::Io {
                path: root.to_path_buf(),
                source: std::io::Error::new(std::io::ErrorKind::AlreadyExists, "not a folder"),
            });
        }
        let non_empty = std::fs::read_dir(root)
            .map_err(io_err(root))?
            .next()
            .is_some();
        if non_empty {
            if !force {
                return Err(SynthError::NotEmpty(root.to_path_buf()));
            }
            for sub in ["Argoverse-HD", "Argoverse-1.1"] {
                let p = root.join(sub);
                if p.exists() {
                    std::fs::remove_dir_all(&p).map_err(io_err(&p))?;
                }
            }
        }
    }
    std::fs::create_dir_all(root).map_err(io_err(root))
}

/// Generate the world under `root`. `progress` is called (from worker threads) after each chunk.
pub fn generate(
    cfg: &SynthConfig,
    root: &Path,
    force: bool,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<SynthSummary, SynthError> {
    cfg.validate()?;
    prepare_root(root, force)?;
    let plan = plan(cfg);
    let seqs: Vec<Sequence> = plan
        .par_iter()
        .map(|p| Sequence::generate(p.seed, cfg.frames, p.weather, p.time, cfg.schedule))
        .collect();
    let seq_dir = |i: usize| format!("{}/{}/ring_front_center", plan[i].split, seqs[i].name);
    for i in 0..seqs.len() {
        let d = tracking_root(root).join(seq_dir(i));
        std::fs::create_dir_all(&d).map_err(io_err(&d))?;
    }
    let jobs: Vec<(usize, usize, usize)> = (0..seqs.len())
        .flat_map(|i| {
            (0..cfg.frames)
                .step_by(CHUNK)
                .map(move |f0| (i, f0, (f0 + CHUNK).min(cfg.frames)))
        })
        .collect();
    let total = seqs.len() * cfg.frames;
    let done = AtomicUsize::new(0);
    let (w, h) = (cfg.width, cfg.height);
    let chunks: Vec<Vec<FrameOut>> = jobs
        .par_iter()
        .map(|&(i, f0, f1)| -> Result<Vec<FrameOut>, SynthError> {
            let seq = &seqs[i];
            let dir = tracking_root(root).join(seq_dir(i));
            let mut prev = if f0 > 0 {
                Some(render::render_frame(seq, f0 - 1, w, h).0.rgb)
            } else {
                None
            };
            let mut out = Vec::with_capacity(f1 - f0);
            let mut buf = Vec::with_capacity(w * h / 2);
            for fid in f0..f1 {
                let (cv, labels) = render::render_frame(seq, fid, w, h);
                buf.clear();
                jpeg::encode_rgb(&cv.rgb, w, h, cfg.jpeg_quality, &mut buf);
                let path = dir.join(frame_name(i, fid));
                std::fs::write(&path, &buf).map_err(io_err(&path))?;
                let diff = prev.as_ref().map(|p| mean_abs_diff(p, &cv.rgb));
                prev = Some(cv.rgb);
                out.push(FrameOut { labels, diff });
            }
            let n = done.fetch_add(f1 - f0, Ordering::Relaxed) + (f1 - f0);
            progress(Progress { done: n, total });
            Ok(out)
        })
        .collect::<Result<_, _>>()?;

    // Assemble per split, in sequence then frame order.
    let mut frames: Vec<Vec<FrameOut>> = (0..seqs.len()).map(|_| Vec::new()).collect();
    for ((i, _, _), c) in jobs.iter().zip(chunks) {
        frames[*i].extend(c);
    }
    let mut summary = SynthSummary {
        schedule: cfg.schedule.name().into(),
        ..SynthSummary::default()
    };
    let mut diff_sum: BTreeMap<String, (f64, usize)> = BTreeMap::new();
    for split in ["train", "val"] {
        let members: Vec<usize> = (0..seqs.len())
            .filter(|&i| plan[i].split == split)
            .collect();
        let mut gt = CocoGt {
            images: Vec::new(),
            annotations: Vec::new(),
            categories: CATEGORIES
                .iter()
                .enumerate()
                .map(|(id, n)| Category {
                    id: id as i64,
                    name: (*n).to_string(),
                })
                .collect(),
            sequences: Some(members.iter().map(|&i| seqs[i].name.clone()).collect()),
            seq_dirs: Some(members.iter().map(|&i| seq_dir(i)).collect()),
        };
        // Track ids are unique within a split: each sequence's ids are offset past the previous ones.
        let mut track_base = 0i64;
        for (sid, &i) in members.iter().enumerate() {
            let seq = &seqs[i];
            for (fid, fr) in frames[i].iter().enumerate() {
                let e = seq.ego[fid];
                let image_id = gt.images.len() as i64;
                let mut extra = serde_json::Map::new();
                extra.insert("ego_speed_mps".into(), round3(e.speed));
                extra.insert("yaw_rate_dps".into(), round3(e.yaw_rate.to_degrees()));
                extra.insert("motion_state".into(), json!(e.state.name()));
                extra.insert("weather".into(), json!(seq.weather.name()));
                extra.insert("time_of_day".into(), json!(seq.time.name()));
                gt.images.push(Image {
                    id: image_id,
                    width: Some(w as f64),
                    height: Some(h as f64),
                    file_name: None,
                    sid: Some(sid as i64),
                    fid: Some(fid as i64),
                    name: Some(frame_name(i, fid)),
                    extra,
                });
                *summary
                    .frames_per_state
                    .entry(e.state.name().into())
                    .or_default() += 1;
                if let Some(d) = fr.diff {
                    let s = diff_sum.entry(e.state.name().into()).or_default();
                    s.0 += d;
                    s.1 += 1;
                }
                for l in &fr.labels {
                    let area = l.bbox[2] * l.bbox[3];
                    gt.annotations.push(Annotation {
                        id: gt.annotations.len() as i64 + 1,
                        image_id,
                        category_id: l.category,
                        bbox: l.bbox,
                        area: Some(area),
                        iscrowd: false,
                        ignore: Some(false),
                        track: Some(track_base + l.track),
                    });
                    *summary
                        .per_class
                        .entry(CATEGORIES[l.category as usize].into())
                        .or_default() += 1;
                    if area < 1024.0 {
                        summary.small += 1;
                    } else if area < 9216.0 {
                        summary.medium += 1;
                    } else {
                        summary.large += 1;
                    }
                }
            }
            track_base += seq.objects.len() as i64 + 1;
        }
        summary.frames += gt.images.len();
        summary.boxes += gt.annotations.len();
        let path = annotation_path(root, split);
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        }
        let f = std::fs::File::create(&path).map_err(io_err(&path))?;
        let mut wtr = std::io::BufWriter::new(f);
        serde_json::to_writer(&mut wtr, &gt).map_err(|source| SynthError::Json {
            path: path.clone(),
            source,
        })?;
        wtr.flush().map_err(io_err(&path))?;
    }
    summary.mean_frame_diff = diff_sum
        .into_iter()
        .map(|(k, (s, n))| (k, s / n.max(1) as f64))
        .collect();
    let path = info_path(root);
    let text =
        serde_json::to_string_pretty(&world_info(cfg)).map_err(|source| SynthError::Json {
            path: path.clone(),
            source,
        })?;
    std::fs::write(&path, text + "\n").map_err(io_err(&path))?;
    Ok(summary)
}

/// Where [`generate`] records how the world was made: `ROOT/Argoverse-HD/synth.json`.
pub fn info_path(root: &Path) -> PathBuf {
    root.join("Argoverse-HD").join("synth.json")
}

/// What `synth.json` holds: the generator and every setting of `cfg`.
pub fn world_info(cfg: &SynthConfig) -> Value {
    json!({
        "generator": "dyronet data synth",
        "schedule": cfg.schedule.name(),
        "seed": cfg.seed,
        "sequences": cfg.sequences,
        "frames": cfg.frames,
        "fps": world::FPS,
        "width": cfg.width,
        "height": cfg.height,
        "split_ratio": cfg.split_ratio,
        "jpeg_quality": cfg.jpeg_quality,
    })
}

fn round3(v: f32) -> Value {
    json!(((v as f64) * 1000.0).round() / 1000.0)
}

/// Render one frame in memory (no files): the RGB bytes (`3 * w * h`), the motion state and the
/// boxes. For tests and tools that study the world without writing it.
pub fn render_planned(
    cfg: &SynthConfig,
    seq_index: usize,
    fid: usize,
) -> Option<(Vec<u8>, MotionState, Vec<render::FrameLabel>)> {
    let p = plan(cfg).get(seq_index).copied()?;
    let seq = Sequence::generate(p.seed, cfg.frames, p.weather, p.time, cfg.schedule);
    let e = *seq.ego.get(fid)?;
    let (cv, labels) = render::render_frame(&seq, fid, cfg.width, cfg.height);
    Some((cv.rgb, e.state, labels))
}
