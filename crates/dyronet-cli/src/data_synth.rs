//! `dyronet data synth` and `dyronet data preview`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use dyronet_data::synth::{self, preview, Progress, ScheduleMode, SynthConfig};

/// Generate the synthetic driving world in the Argoverse-HD layout.
#[derive(Debug, Args)]
#[command(after_help = SYNTH_HELP)]
pub struct SynthArgs {
    /// Output root (gets Argoverse-HD/annotations/ and Argoverse-1.1/tracking/); must be missing
    /// or empty unless --force.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of sequences, over both splits (the first six cycle through every weather x
    /// lighting combination).
    #[arg(long, default_value_t = 10)]
    pub sequences: usize,
    /// Frames per sequence (30 FPS; the real clips have 400 to 900).
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Image size as HEIGHTxWIDTH, e.g. 600x960 (the models' input size) or 1200x1920.
    #[arg(long, default_value = "600x960", value_parser = dyronet_data::preprocess::parse_hw)]
    pub size: (usize, usize),
    /// Random seed; the same seed writes identical files.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Share of the sequences written to train.json; the rest go to val.json (each split gets at
    /// least one sequence when there are two or more).
    #[arg(long, default_value_t = 0.7)]
    pub split_ratio: f64,
    /// JPEG quality, 1..100.
    #[arg(long, default_value_t = 88)]
    pub quality: u8,
    /// The ego's motion schedule: varying (a new motion state every 1 to 4 s) or classic (each
    /// held 2 to 7 s; the bundled bank's world); see "Ego schedules" below.
    #[arg(long, default_value = "varying", value_parser = parse_schedule)]
    pub schedule: ScheduleMode,
    /// Replace the Argoverse-HD/ and Argoverse-1.1/ folders of a non-empty output root (nothing
    /// else in it is touched).
    #[arg(long)]
    pub force: bool,
    /// Print the world's statistics as JSON on stdout instead of the text summary.
    #[arg(long)]
    pub json: bool,
}

/// Tile a few frames of one sequence with their boxes (class colours) and per-frame metadata into
/// a PNG, to look at a (synthetic or real) Argoverse-HD sequence.
#[derive(Debug, Args)]
pub struct PreviewArgs {
    /// Dataset root (holds Argoverse-HD/ and Argoverse-1.1/).
    #[arg(long)]
    pub root: PathBuf,
    /// Split whose annotation file is read (Argoverse-HD/annotations/<split>.json).
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Sequence index (sid) within the split.
    #[arg(long, default_value_t = 0)]
    pub sequence: usize,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of frames, spread evenly over the sequence.
    #[arg(long, default_value_t = 6)]
    pub frames: usize,
    /// Width of each tile in pixels (frames are scaled to it).
    #[arg(long, default_value_t = 640)]
    pub tile_width: usize,
}

fn parse_schedule(s: &str) -> Result<ScheduleMode, String> {
    ScheduleMode::parse(s).ok_or_else(|| format!("{s:?}: expected classic or varying"))
}

const SYNTH_HELP: &str = "\
What it writes (exactly the Argoverse-HD layout, so every other command reads it as the real set):
  ROOT/Argoverse-HD/annotations/train.json, val.json   COCO + sequences, seq_dirs, sid, fid, name
  ROOT/Argoverse-1.1/tracking/<split>/<log id>/ring_front_center/ring_front_center_<ns>.jpg
  ROOT/Argoverse-HD/synth.json                          how it was made (schedule, seed, settings)

The world: a forward-facing pinhole camera (about 69 degrees wide) over an urban road with lanes,
kerbs, sidewalks, buildings, trees and sky, at 30 FPS. All 8 classes (person, bicycle, car,
motorcycle, bus, truck, traffic_light, stop_sign) move on their own. The ego stops, drives straight
(2 to 22 m/s) and turns (up to about 20 deg/s); weather is sunny, cloudy or rainy, by day or night.

Ego schedules (--schedule):
  varying  (default) a new motion state every 1 to 4 s through real transitions: pulling away,
           braking to a stop, changing speed, turning in and out (at most 3 m/s² up, 5 m/s² down),
           so even a 4 s clip changes; a moving vehicle stays in view while the ego stands.
  classic  each state held 2 to 7 s at one speed: the world the bundled bank was trained on (a
           seed writes the same frames and annotations as before this option existed).

Per image: ego_speed_mps, yaw_rate_dps, motion_state (stop | straight | turning), weather,
time_of_day. Boxes are the visible extent after occlusion, clipped to the frame; hidden objects and
boxes under 2 px are not labelled; track ids are stable across frames. The same seed gives
byte-identical files. A summary (boxes per class, COCO size shares, mean frame difference per
motion state) is printed at the end.

Example:
  dyronet data synth --out /tmp/synth --sequences 10 --frames 300
  dyronet data synth --out /tmp/classic --sequences 10 --frames 300 --schedule classic
  dyronet data preview --root /tmp/synth --sequence 0 --out /tmp/preview.png";

pub fn run_synth(a: &SynthArgs) -> anyhow::Result<()> {
    let cfg = SynthConfig {
        sequences: a.sequences,
        frames: a.frames,
        width: a.size.1,
        height: a.size.0,
        seed: a.seed,
        split_ratio: a.split_ratio,
        jpeg_quality: a.quality,
        schedule: a.schedule,
    };
    let t0 = Instant::now();
    let bar = crate::progress::bar((cfg.sequences * cfg.frames) as u64, "synth", "frames");
    let report = |p: Progress| {
        bar.set_length(p.total as u64);
        bar.set_position(p.done as u64);
    };
    let s = synth::generate(&cfg, &a.out, a.force, &report)
        .with_context(|| format!("dyronet data synth --out {}", a.out.display()))?;
    bar.finish();
    let secs = t0.elapsed().as_secs_f64();
    if a.json {
        let mut v = serde_json::to_value(&s)?;
        v["seconds"] = serde_json::json!(secs);
        v["frames_per_second"] = serde_json::json!(s.frames as f64 / secs.max(1e-9));
        v["small_share"] = serde_json::json!(s.small_share());
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "wrote {} frames ({} train + {} val sequences, {}x{} HxW) to {} in {:.1} s ({:.0} frames/s, {} threads)",
        s.frames,
        cfg.train_count(),
        cfg.sequences - cfg.train_count(),
        cfg.height,
        cfg.width,
        a.out.display(),
        secs,
        s.frames as f64 / secs.max(1e-9),
        synth::threads()
    );
    println!("ego schedule: {}", cfg.schedule);
    println!(
        "boxes: {} ({:.1} % small, {:.1} % medium, {:.1} % large by COCO area)",
        s.boxes,
        100.0 * s.small_share(),
        100.0 * s.medium as f64 / s.boxes.max(1) as f64,
        100.0 * s.large as f64 / s.boxes.max(1) as f64
    );
    for name in synth::CATEGORIES {
        println!(
            "  {name:<14} {:>8}",
            s.per_class.get(name).copied().unwrap_or(0)
        );
    }
    println!("motion states (frames, mean |frame - previous frame| over RGB, 0..255):");
    for st in ["stop", "straight", "turning"] {
        println!(
            "  {st:<9} {:>7} frames  diff {:.2}",
            s.frames_per_state.get(st).copied().unwrap_or(0),
            s.mean_frame_diff.get(st).copied().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}

pub fn run_preview(a: &PreviewArgs) -> anyhow::Result<()> {
    let opts = preview::PreviewOptions {
        split: a.split.clone(),
        sequence: a.sequence,
        frames: a.frames,
        tile_width: a.tile_width,
    };
    let info = preview::write_preview(&a.root, &opts, &a.out)
        .with_context(|| format!("dyronet data preview --root {}", a.root.display()))?;
    println!(
        "wrote {} ({} frames of sequence {} {:?}, {} boxes drawn)",
        a.out.display(),
        info.frames,
        a.sequence,
        info.sequence_name,
        info.boxes
    );
    Ok(())
}
