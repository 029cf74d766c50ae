//! `dyronet data convert-nuscenes`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, ValueEnum};
use dyronet_data::nuscenes::{self, ConvertOptions, ImageMode, Visibilities};

/// Convert a nuScenes / nuScenes-H version to 2D boxes of one camera, in the Argoverse-HD layout.
#[derive(Debug, Args)]
#[command(after_help = CONVERT_HELP, disable_version_flag = true)]
pub struct ConvertNuscenesArgs {
    /// nuScenes data root (holds samples/, sweeps/ and the version directories).
    #[arg(long, value_name = "DIR")]
    pub dataroot: PathBuf,
    /// Version directory under the data root: v1.0-mini, v1.0-trainval, or nuScenes-H's
    /// interp_12Hz_trainval, ...
    #[arg(long, value_name = "NAME")]
    pub version: String,
    /// Camera channel (the paper uses CAM_FRONT only).
    #[arg(long, default_value = "CAM_FRONT")]
    pub camera: String,
    /// Visibility tokens to keep, comma-separated (e.g. 1,2,3,4; `empty` = annotations without a
    /// visibility), or `all`. The default keeps every box, as the devkit's default does.
    #[arg(long, default_value = "all", value_parser = Visibilities::parse, value_name = "LIST")]
    pub visibilities: Visibilities,
    /// Output root (gets Argoverse-HD/annotations/<split>.json and Argoverse-1.1/tracking/).
    #[arg(long, value_name = "ROOT")]
    pub out: PathBuf,
    /// Name of the annotation file (its stem) and of the image folder.
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Convert only these scenes (comma-separated names, e.g. scene-0061,scene-0103).
    #[arg(long, value_delimiter = ',', value_name = "NAMES")]
    pub scenes: Option<Vec<String>>,
    /// How the frames get into the output: symbolic links to the data root's files, copies, or
    /// none (annotations only; check them with `data check --no-files`).
    #[arg(long, value_enum, default_value_t = Images::Link)]
    pub images: Images,
    /// Replace an existing annotation file of the same split.
    #[arg(long)]
    pub force: bool,
    /// Print the summary as JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Images {
    Link,
    Copy,
    None,
}

const CONVERT_HELP: &str = "\
The rule is the nuScenes devkit's 2D export (export_2d_annotations_as_json.py), box for box:
  camera keyframes only (plain nuScenes: 2 Hz; nuScenes-H marks every 12 Hz frame a keyframe);
  box corners global -> ego (the camera frame's own ego pose) -> camera; corners with depth <= 0
  are discarded, not clipped; the rest are projected with the camera intrinsic; the 2D box is the
  min/max of (their convex hull) ∩ the 1600x900 image. No distance, size or point-count filter.
  Boxes whose hull misses the image are dropped; where the hull or the intersection is only a
  point or a segment (the devkit crashes there) the box is dropped and counted in a warning.

What it writes:
  ROOT/Argoverse-HD/annotations/SPLIT.json   COCO + sequences (one per scene, in time order),
      seq_dirs, sid, fid, name; \"fps\" = the frame rate of the sample_data timestamps (12 on
      nuScenes-H), which `eval stream` uses; categories 0..22 = the nuScenes-H classes (adult,
      child, ..., car, ..., bicycle_rack). Each image keeps sample_data_token, sample_token and
      timestamp; each box keeps nuscenes_category, sample_annotation_token and instance_token.
  ROOT/Argoverse-1.1/tracking/SPLIT/<scene>/CAMERA/<file>.jpg   links to (or copies of) the frames

Example:
  dyronet data convert-nuscenes --dataroot /data/nuscenes --version interp_12Hz_trainval \\
      --scenes scene-0003,scene-0012 --split test --out /data/nuscenes-h-2d
  dyronet data check --root /data/nuscenes-h-2d --split test
  dyronet data preview --root /data/nuscenes-h-2d --split test --sequence 0 --out preview.png";

pub fn run(a: &ConvertNuscenesArgs) -> anyhow::Result<()> {
    let opts = ConvertOptions {
        camera: a.camera.clone(),
        visibilities: a.visibilities.clone(),
        split: a.split.clone(),
        scenes: a.scenes.clone(),
        images: match a.images {
            Images::Link => ImageMode::Link,
            Images::Copy => ImageMode::Copy,
            Images::None => ImageMode::None,
        },
        force: a.force,
    };
    let t0 = std::time::Instant::now();
    let s = nuscenes::convert(&a.dataroot, &a.version, &a.out, &opts).with_context(|| {
        format!(
            "dyronet data convert-nuscenes --dataroot {} --version {}",
            a.dataroot.display(),
            a.version
        )
    })?;
    for w in &s.warnings {
        eprintln!("warning: {w}");
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
        return Ok(());
    }
    println!(
        "wrote {} ({} {} {}) in {:.1} s",
        s.annotations,
        s.version,
        s.camera,
        s.split,
        t0.elapsed().as_secs_f64()
    );
    println!(
        "  scenes {}  frames {}  boxes {}  images {} ({})",
        s.scenes,
        s.frames,
        s.boxes,
        s.images_written,
        match a.images {
            Images::Link => "linked",
            Images::Copy => "copied",
            Images::None => "not written",
        }
    );
    let ms = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.1}"));
    println!(
        "  frame rate {} Hz (measured {}; frame interval {}..{} ms)",
        s.fps.map_or("unknown".to_string(), |v| format!("{v}")),
        s.fps_measured
            .map_or("n/a".to_string(), |v| format!("{v:.3} Hz")),
        ms(s.frame_interval_ms_min),
        ms(s.frame_interval_ms_max)
    );
    let d = &s.drops;
    println!(
        "  dropped: {} no corner in front, {} hull outside the image, {} degenerate, {} by visibility, {} unmapped category",
        d.no_corner_in_front,
        d.hull_outside_image,
        d.degenerate,
        d.visibility,
        d.unmapped_category.values().sum::<usize>()
    );
    println!("  boxes per class:");
    for (id, name, n) in &s.boxes_per_category {
        println!("    {id:>2} {name:<20} {n:>8}");
    }
    Ok(())
}
