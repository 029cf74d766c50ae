//! `dyronet data check | synth | preview | convert-nuscenes`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use clap::{Args, Subcommand};
use dyronet_data::argoverse::{self, CheckOptions, Layout};

use crate::report::write_json;
use crate::{data_nuscenes, data_synth};

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Check an Argoverse-HD split (or any COCO video set with sid/fid) and print its statistics.
    ///
    /// Fails, naming the file and entry, on: missing image files, ids that are not the list
    /// position, sid out of range, sequences not contiguous or frames out of fid order, boxes
    /// entirely outside the image or with non-positive size, unknown categories, duplicate ids,
    /// and (with --decode) unreadable, truncated or mis-sized images. Boxes partly outside the
    /// image (objects entering the frame, truncated vehicles: common in real annotations) are a
    /// warning with a count, a failure with --strict. Reports sequences, frames, boxes per class,
    /// boxes per frame and the small-object share (area < 1 % of the frame).
    ///
    /// Examples:
    ///   dyronet data check --root data/synth --split val --decode
    ///   dyronet data check --annotations ann.json --no-files --strict --json report.json
    Check(CheckArgs),
    /// Generate the synthetic driving world in the Argoverse-HD layout.
    Synth(data_synth::SynthArgs),
    /// Tile a few frames of one sequence with their boxes and metadata into a PNG.
    #[command(after_long_help = "Example:
  dyronet data preview --root data/synth --split val --sequence 0 --out preview.png --frames 6")]
    Preview(data_synth::PreviewArgs),
    /// Write one sequence of an Argoverse-HD-layout split (the synthetic world, say) as a video
    /// (H.264 through the system's ffmpeg), frames in fid order.
    #[command(after_long_help = "Example:
  dyronet data to-video --root data/synth --split val --sequence 0 --out seq0.mp4")]
    ToVideo(ToVideoArgs),
    /// Convert nuScenes / nuScenes-H 3D boxes of one camera to 2D (the devkit's export rule) in the
    /// Argoverse-HD layout.
    ConvertNuscenes(data_nuscenes::ConvertNuscenesArgs),
}

#[derive(Debug, Args)]
pub struct CheckArgs {
    /// Dataset root holding Argoverse-HD/annotations/ and Argoverse-1.1/tracking/.
    #[arg(long, required_unless_present = "annotations")]
    pub root: Option<PathBuf>,
    /// Split (the annotation file's stem: train, val, test-meta).
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Instead of --root: an annotation file of any COCO video set.
    #[arg(long, conflicts_with = "root", value_name = "ANN.json")]
    pub annotations: Option<PathBuf>,
    /// With --annotations: the directory image paths are relative to (default: the file's directory).
    #[arg(long, requires = "annotations", value_name = "DIR")]
    pub image_root: Option<PathBuf>,
    /// Decode every image fully (slower): catches unreadable, truncated and mis-sized files.
    #[arg(long)]
    pub decode: bool,
    /// Do not look at the image files at all (annotation checks only).
    #[arg(long, conflicts_with = "decode")]
    pub no_files: bool,
    /// Pixels a box may extend beyond the image before it counts as partly outside.
    #[arg(long, default_value_t = 0.0)]
    pub box_tolerance: f64,
    /// Boxes partly outside the image are failures, not warnings.
    #[arg(long)]
    pub strict: bool,
    /// At most this many messages per kind of problem.
    #[arg(long, default_value_t = 20)]
    pub max_listed: usize,
    /// Write the report as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct ToVideoArgs {
    /// Dataset root holding Argoverse-HD/annotations/ and Argoverse-1.1/tracking/.
    #[arg(long)]
    pub root: PathBuf,
    /// Split (the annotation file's stem: train, val, test-meta).
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Sequence index (the `sid`) to write.
    #[arg(long, default_value_t = 0)]
    pub sequence: usize,
    /// Output video (.mp4, .mkv, .avi).
    #[arg(long, value_name = "OUT.mp4")]
    pub out: PathBuf,
    /// Frame rate of the video (Argoverse-HD: 30).
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// x264 constant rate factor (0 best, 51 worst; 18 is visually lossless).
    #[arg(long, default_value_t = 18, conflicts_with = "lossless")]
    pub crf: u32,
    /// Lossless H.264 (crf 0, yuv444p: no chroma subsampling; players may not show it).
    #[arg(long)]
    pub lossless: bool,
}

fn to_video(a: &ToVideoArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    let layout = Layout::argoverse(&a.root, &a.split);
    let gt = dyronet_data::CocoGt::read(&layout.annotations)?;
    let f = dyronet_runtime::frames::SplitFrames::of(&gt, &layout.annotations, &a.root)?;
    let seq = f.seqs.get(a.sequence).with_context(|| {
        format!(
            "--sequence {}: {} has {} sequences",
            a.sequence,
            layout.annotations.display(),
            f.seqs.len()
        )
    })?;
    let enc = if a.lossless {
        dyronet_runtime::video::Encoding {
            crf: 0,
            pix_fmt: "yuv444p".into(),
        }
    } else {
        dyronet_runtime::video::Encoding {
            crf: a.crf,
            ..Default::default()
        }
    };
    let mut frames = Vec::with_capacity(seq.len());
    for (_, p) in seq {
        frames.push(dyronet_data::preprocess::decode_file(p)?);
    }
    let n = dyronet_runtime::video::write_video(frames, a.fps, &a.out, &enc)?;
    eprintln!(
        "wrote {n} frames of sequence {} at {} fps to {}",
        a.sequence,
        a.fps,
        a.out.display()
    );
    Ok(())
}

pub fn run(cmd: DataCommand) -> anyhow::Result<()> {
    match cmd {
        DataCommand::Check(a) => check(&a),
        DataCommand::Synth(a) => data_synth::run_synth(&a),
        DataCommand::Preview(a) => data_synth::run_preview(&a),
        DataCommand::ToVideo(a) => to_video(&a),
        DataCommand::ConvertNuscenes(a) => data_nuscenes::run(&a),
    }
}

fn check(a: &CheckArgs) -> anyhow::Result<()> {
    let layout = match (&a.root, &a.annotations) {
        (Some(root), _) => Layout::argoverse(root, &a.split),
        (None, Some(ann)) => Layout {
            annotations: ann.clone(),
            image_root: a
                .image_root
                .clone()
                .unwrap_or_else(|| ann.parent().map(PathBuf::from).unwrap_or_default()),
        },
        (None, None) => anyhow::bail!("give --root ROOT or --annotations FILE"),
    };
    if !layout.annotations.is_file() {
        let dir = layout
            .annotations
            .parent()
            .map(PathBuf::from)
            .unwrap_or_default();
        let have: Vec<String> = std::fs::read_dir(&dir)
            .map(|rd| {
                rd.filter_map(Result::ok)
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
            .unwrap_or_default();
        anyhow::bail!(
            "{} does not exist{}",
            layout.annotations.display(),
            if have.is_empty() {
                format!(" ({} is empty or missing)", dir.display())
            } else {
                format!(" ({} has: {})", dir.display(), have.join(", "))
            }
        );
    }
    let opts = CheckOptions {
        files: !a.no_files,
        decode: a.decode,
        box_tolerance_px: a.box_tolerance,
        strict: a.strict,
        max_listed: a.max_listed,
    };
    let bar = crate::progress::bar(0, if opts.decode { "decode" } else { "check" }, "images");
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let r = argoverse::check(&layout, &opts, &progress);
    bar.finish();
    let r = r?;
    println!("{}", r.annotations);
    println!(
        "  sequences {}  frames {}  boxes {} ({} crowd)  boxes/frame mean {:.2} max {}",
        r.sequences,
        r.frames,
        r.boxes,
        r.crowd_boxes,
        r.boxes_per_frame_mean,
        r.boxes_per_frame_max
    );
    println!(
        "  small objects (area < 1 % of the frame): {:.1} %   COCO-small (< 32²): {:.1} %",
        100.0 * r.small_share_1pct,
        100.0 * r.coco_small_share
    );
    println!("  boxes per class:");
    // Keys are "<id> <name>": list them in id order (nuScenes-H has 23 classes).
    let mut classes: Vec<(&String, &usize)> = r.boxes_per_class.iter().collect();
    classes.sort_by_key(|(c, _)| {
        c.split(' ')
            .next()
            .and_then(|i| i.parse::<i64>().ok())
            .unwrap_or(i64::MAX)
    });
    let width = classes
        .iter()
        .map(|(c, _)| c.len())
        .max()
        .unwrap_or(0)
        .max(18);
    for (c, n) in classes {
        println!("    {c:<width$} {n:>9}");
    }
    if opts.files {
        println!(
            "  image files checked: {}{}",
            r.images_checked_on_disk,
            if opts.decode { " (decoded)" } else { "" }
        );
    }
    if let Some(out) = &a.json {
        write_json(out, &serde_json::to_value(&r)?)?;
    }
    let list =
        |what: &str, listed: &BTreeMap<String, Vec<String>>, more: &BTreeMap<String, usize>| {
            for (kind, msgs) in listed {
                let more = more.get(kind).copied().unwrap_or(0);
                eprintln!("{what}: {kind} ({} case(s))", msgs.len() + more);
                for m in msgs {
                    eprintln!("  {m}");
                }
                if more > 0 {
                    eprintln!("  ... and {more} more");
                }
            }
        };
    list("warning", &r.warnings, &r.warnings_not_listed);
    let n = r.problem_count();
    let w = r.warning_count();
    if n == 0 {
        if w == 0 {
            println!("OK: no problems found");
        } else {
            println!("OK: no problems found ({w} warning(s); --strict makes them failures)");
        }
        return Ok(());
    }
    list("problem", &r.problems, &r.problems_not_listed);
    anyhow::bail!("{n} problem(s) in {}", r.annotations)
}
