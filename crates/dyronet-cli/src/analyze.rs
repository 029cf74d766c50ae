//! `dyronet analyze factors | frame-diff`: the factor analyses of the paper's appendix (SPEC
//! "Appendix A, factor analyses") and its Fig. 3 mean frame-difference curves, on any split in the
//! Argoverse-HD layout (the real one or the synthetic world).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use dyronet_data::argoverse::stated_fps;
use dyronet_data::preprocess::{decode_file, resize_linear, BgrImage};
use dyronet_data::streaming::read_results;
use dyronet_data::synth::annotation_path;
use dyronet_data::{CocoGt, StreamResults};
use dyronet_eval::factors::{self, FactorTable, Run};
use dyronet_eval::stats::{mean_std, pearson, spearman};
use dyronet_eval::stream::StreamOptions;
use dyronet_plot::{ChartOptions, LinePanel};
use serde::Serialize;
use serde_json::{json, Value};

use crate::report::write_json;

const FACTORS_HELP: &str = "\
Per clip (sequence) of the split: weather, time of day and the dominant motion state (the most
frequent per-frame \"motion_state\"; ties go to the first name in alphabetical order) where the image
records carry them (the synthetic world does; real Argoverse-HD does not: \"n/a\"), the mean and
population variance of the objects per frame, the share of small objects (COCO \"small\": area < 32^2
px, from the annotations' \"area\" field), and the sAP of every --results file restricted to that
clip. Then, per results file, the Spearman rank correlation (average ranks for ties) between mean
objects per frame and per-clip sAP (the paper reports 0.052 / 0.035 / -0.020 for StreamYOLO / LSN /
DAMO, i.e. no correlation), and the mean sAP per weather + time-of-day group.

Per-clip sAP is the streaming evaluation of dyronet-eval (the same as `dyronet eval stream`) on a
ground truth restricted to the clip's images. A clip that a results file has no outputs for is
treated as the sAP toolkit treats it: every frame is a miss, so its sAP is 0 (and it takes part in
the correlation). A clip without any ground-truth box has no defined AP (pycocotools' -1): its sAP
is \"n/a\" (null in the JSON) and it is left out of the correlation and the group means. sAP values
are fractions (0..1), as `dyronet eval stream` prints them.

Writes OUT/factors.json (every number above, plus the whole-split sAP per results file and the
split's object-per-frame variance) and OUT/factors_scatter.png (objects per frame vs sAP, one
colour per results file), and prints the tables.

Examples:
  # one run, named after the file stem (\"results\")
  dyronet analyze factors --root data/synth --results runs/stream/results.json --out runs/factors
  # three runs side by side, as the paper's object-quantity table
  dyronet analyze factors --root /data/argoverse --split val --results syolo=syolo.json \\
      --results lsn=lsn.json --results damo=damo.json --out runs/factors";

const FRAME_DIFF_HELP: &str = "\
For every chosen sequence and frame t >= 1: the mean over all pixels and all three channels of the
signed frame difference I_t - I_(t-1) (frame values 0..255, no scaling; the router's input, SPEC
§1.2), and of its absolute value |I_t - I_(t-1)| as a second set of curves. Each is computed at full
resolution (\"full\") and after resizing both frames to SxS for every S of --sizes (the project's
cv2-compatible INTER_LINEAR resize; the aspect ratio is not kept, as the router's resize does not
keep it). The paper's Fig. 3 shows the signed curves at full size, 200^2, 100^2 and 50^2.

Prints, per sequence, the number of frames and the mean and standard deviation over t of each curve
(one table for the signed and one for the absolute difference); and, where the image records carry
\"motion_state\" / \"ego_speed_mps\" (the synthetic world), the mean |dI| per motion state and the
Pearson and Spearman correlations between |dI_t| and the ego speed at frame t, over all chosen
frames.

Writes OUT/frame_diff.json (per sequence and size, both curves: entry k is frame t = k + 1, the
position in the sequence in annotation order), OUT/frame_diff.png (signed curves, one panel per size,
one line per sequence) and OUT/frame_diff_abs.png (the same for |dI|).

Examples:
  dyronet analyze frame-diff --root data/synth --out runs/frame_diff
  # two sequences of the real val split, full size and 100x100 only
  dyronet analyze frame-diff --root /data/argoverse --sequences 0,2 --sizes full,100 --out fd";

#[derive(Debug, Subcommand)]
pub enum AnalyzeCommand {
    /// Per-clip factors (weather, time of day, motion, objects per frame, small objects) against
    /// per-clip sAP, with the Spearman correlation of object count and sAP (paper appendix A).
    #[command(after_long_help = FACTORS_HELP)]
    Factors(FactorsArgs),
    /// Mean frame-difference curves per sequence at full size and resized (paper Fig. 3), signed
    /// and absolute, with their relation to motion state and ego speed where known.
    #[command(after_long_help = FRAME_DIFF_HELP)]
    FrameDiff(FrameDiffArgs),
    /// A branch per motion state, from a decision table (the streaming oracle's on a training
    /// world): each state's majority branch, ties to the faster; replayed as strategy
    /// state-table:FILE.json.
    #[command(after_long_help = crate::state_table::HELP)]
    StateTable(crate::state_table::StateTableArgs),
}

#[derive(Debug, Args)]
pub struct FactorsArgs {
    /// Dataset root in the Argoverse-HD layout (holds Argoverse-HD/annotations/SPLIT.json).
    #[arg(long, value_name = "ROOT")]
    pub root: PathBuf,
    /// Split (the annotation file's stem).
    #[arg(long, default_value = "val")]
    pub split: String,
    /// A streaming results file (what `dyronet eval stream` reads), optionally named: NAME=FILE.
    /// Without a name the file stem is used. Repeat to compare runs.
    #[arg(long, value_name = "[NAME=]RESULTS.json", required = true)]
    pub results: Vec<String>,
    /// Frame rate of the annotated stream [default: the annotation file's "fps", else 30].
    #[arg(long)]
    pub fps: Option<f64>,
    /// Query offset in frames, as `dyronet eval stream --eta`.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub eta: f64,
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

#[derive(Debug, Args)]
pub struct FrameDiffArgs {
    /// Dataset root in the Argoverse-HD layout (annotations and Argoverse-1.1/tracking images).
    #[arg(long, value_name = "ROOT")]
    pub root: PathBuf,
    /// Split (the annotation file's stem).
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Sequences to analyse: "all" or sequence indices (sid) separated by commas.
    #[arg(long, default_value = "all", value_name = "all|SID,SID")]
    pub sequences: String,
    /// Resolutions: "full" and/or square sizes S (both frames resized to SxS), comma separated.
    #[arg(long, default_value = "full,200,100,50", value_name = "full,S,S")]
    pub sizes: String,
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

pub fn run(cmd: &AnalyzeCommand) -> anyhow::Result<()> {
    match cmd {
        AnalyzeCommand::Factors(a) => run_factors(a),
        AnalyzeCommand::FrameDiff(a) => frame_diff(a),
        AnalyzeCommand::StateTable(a) => crate::state_table::run(a),
    }
}

// ---------------------------------------------------------------------------------------------
// Printing

fn fmt_opt(v: Option<f64>, decimals: usize) -> String {
    v.filter(|x| x.is_finite())
        .map_or("n/a".to_string(), |x| format!("{x:.decimals$}"))
}

// ---------------------------------------------------------------------------------------------
// Frame difference

/// The mean frame-difference curves of one sequence at one resolution.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FrameDiffCurve {
    /// `None`: full resolution; `Some(s)`: both frames resized to `s`×`s` first.
    pub size: Option<usize>,
    /// Entry `t − 1` for `t = 1..n`: the mean over all pixels and channels of the signed
    /// difference `I_t − I_{t−1}` (frame values 0..255).
    pub signed: Vec<f64>,
    /// The same for `|I_t − I_{t−1}|`.
    pub abs: Vec<f64>,
}

/// Which of the two curves of a [`FrameDiffCurve`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DiffValue {
    Signed,
    Abs,
}

impl FrameDiffCurve {
    pub fn values(&self, which: DiffValue) -> &[f64] {
        match which {
            DiffValue::Signed => &self.signed,
            DiffValue::Abs => &self.abs,
        }
    }
}

/// "full" or "SxS".
pub fn size_name(size: Option<usize>) -> String {
    size.map_or("full".to_string(), |s| format!("{s}x{s}"))
}

/// Parse `full,200,100,50` (a size may also be written `200x200`).
pub fn parse_sizes(text: &str) -> anyhow::Result<Vec<Option<usize>>> {
    let mut out = Vec::new();
    for part in text.split(',').map(str::trim) {
        let size = if part.eq_ignore_ascii_case("full") {
            None
        } else {
            let s = match part.split_once(['x', 'X']) {
                Some((a, b)) if a == b => a,
                Some(_) => bail!("--sizes: \"{part}\" is not square (the curves use SxS resizes)"),
                None => part,
            };
            let n: usize = s.parse().ok().filter(|&n| n > 0).with_context(|| {
                format!("--sizes: \"{part}\" is neither \"full\" nor a positive size S")
            })?;
            Some(n)
        };
        if out.contains(&size) {
            bail!("--sizes: {} is listed twice", size_name(size));
        }
        out.push(size);
    }
    Ok(out)
}

/// Sum of `a − b` and of `|a − b|` over two equally long byte buffers.
fn diff_sums(a: &[u8], b: &[u8]) -> (i64, u64) {
    let (mut s, mut sa) = (0i64, 0u64);
    for (&x, &y) in a.iter().zip(b) {
        let d = i64::from(x) - i64::from(y);
        s += d;
        sa += d.unsigned_abs();
    }
    (s, sa)
}

/// The mean frame-difference curves of one sequence (`frames` in order), one per entry of
/// `sizes` (`None`: full resolution; `Some(s)`: both frames resized to `s`×`s` with the project's
/// cv2-compatible INTER_LINEAR [`resize_linear`], rounded to u8 as cv2 does on u8 frames). Every
/// curve has `frames.len() − 1` entries (none for fewer than two frames). Each frame is decoded once.
///
/// Errors name the file: undecodable frames, a size of 0, and, at full resolution, a frame whose
/// size differs from its predecessor's.
pub fn frame_diff_curves(
    frames: &[PathBuf],
    sizes: &[Option<usize>],
) -> anyhow::Result<Vec<FrameDiffCurve>> {
    if sizes.contains(&Some(0)) {
        bail!("frame-difference size 0: sizes must be positive");
    }
    let mut curves: Vec<FrameDiffCurve> = sizes
        .iter()
        .map(|&size| FrameDiffCurve {
            size,
            signed: Vec::with_capacity(frames.len().saturating_sub(1)),
            abs: Vec::with_capacity(frames.len().saturating_sub(1)),
        })
        .collect();
    let mut prev: Vec<Option<BgrImage>> = vec![None; sizes.len()];
    for (t, path) in frames.iter().enumerate() {
        let img = decode_file(path).with_context(|| format!("frame {t} of the sequence"))?;
        for (k, &size) in sizes.iter().enumerate() {
            let cur = match size {
                None => img.clone(),
                Some(s) => resize_linear(&img, s, s),
            };
            if let Some(p) = &prev[k] {
                if (p.height, p.width) != (cur.height, cur.width) {
                    bail!(
                        "{} is {}x{} but the previous frame {} is {}x{}: the full-size difference needs equal sizes",
                        path.display(),
                        cur.width,
                        cur.height,
                        frames[t - 1].display(),
                        p.width,
                        p.height
                    );
                }
                let n = cur.data.len().max(1) as f64;
                let (s, sa) = diff_sums(&cur.data, &p.data);
                curves[k].signed.push(s as f64 / n);
                curves[k].abs.push(sa as f64 / n);
            }
            prev[k] = Some(cur);
        }
    }
    Ok(curves)
}

/// The curves of several sequences as one chart (PNG or SVG by `path`'s extension): a panel per
/// resolution (the sizes of the first sequence's curves, as in the paper's Fig. 3), a line per
/// sequence; x is the frame index t, y the mean (signed or absolute, per `which`) difference on
/// the 0..255 scale.
pub fn frame_diff_plot(
    title: &str,
    sequences: &[(String, Vec<FrameDiffCurve>)],
    which: DiffValue,
    path: &Path,
) -> anyhow::Result<()> {
    let sizes: Vec<Option<usize>> = sequences
        .first()
        .map(|s| s.1.iter().map(|c| c.size).collect())
        .unwrap_or_default();
    let y_label = match which {
        DiffValue::Signed => "mean of I(t) - I(t-1), 0..255",
        DiffValue::Abs => "mean of |I(t) - I(t-1)|, 0..255",
    };
    let panels: Vec<LinePanel> = sizes
        .iter()
        .map(|&size| LinePanel {
            title: match size {
                None => "full size".to_string(),
                Some(s) => format!("resized to {s}x{s}"),
            },
            x_label: "frame index t".to_string(),
            y_label: y_label.to_string(),
            series: sequences
                .iter()
                .map(|(name, curves)| {
                    let pts = curves
                        .iter()
                        .find(|c| c.size == size)
                        .map(|c| {
                            c.values(which)
                                .iter()
                                .enumerate()
                                .map(|(i, &v)| ((i + 1) as f64, v))
                                .collect()
                        })
                        .unwrap_or_default();
                    (name.clone(), pts)
                })
                .collect(),
        })
        .collect();
    dyronet_plot::line_panels(title, &panels, (960, 300), path)?;
    Ok(())
}

/// `all` or comma-separated sids, each checked against `n` sequences.
fn parse_sequences(text: &str, n: usize, ann: &Path) -> anyhow::Result<Vec<usize>> {
    if text.trim().eq_ignore_ascii_case("all") {
        return Ok((0..n).collect());
    }
    let mut out = Vec::new();
    for part in text.split(',').map(str::trim) {
        let sid: usize = part.parse().with_context(|| {
            format!("--sequences: \"{part}\" is not a sequence index (use \"all\" or e.g. 0,2)")
        })?;
        if sid >= n {
            bail!(
                "--sequences: sequence {sid} does not exist ({} has {n} sequences, 0..{})",
                ann.display(),
                n.saturating_sub(1)
            );
        }
        if !out.contains(&sid) {
            out.push(sid);
        }
    }
    Ok(out)
}

fn read_split(root: &Path, split: &str) -> anyhow::Result<(PathBuf, CocoGt, Vec<Vec<usize>>)> {
    let ann = annotation_path(root, split);
    if !ann.is_file() {
        bail!(
            "{}: no such annotation file (--root must hold Argoverse-HD/annotations/{split}.json)",
            ann.display()
        );
    }
    let gt = CocoGt::read(&ann)?;
    let frames = gt.frames_by_sequence(&ann.display().to_string())?;
    Ok((ann, gt, frames))
}

fn extra_str<'a>(gt: &'a CocoGt, i: usize, key: &str) -> Option<&'a str> {
    gt.images[i].extra.get(key).and_then(Value::as_str)
}

fn extra_f64(gt: &CocoGt, i: usize, key: &str) -> Option<f64> {
    gt.images[i].extra.get(key).and_then(Value::as_f64)
}

/// One frame t >= 1 of the motion-state and speed statistics: motion state and ego speed at t,
/// and the mean |dI_t|.
#[derive(Debug, Clone)]
struct FrameObs(Option<String>, Option<f64>, f64);

fn frame_diff(a: &FrameDiffArgs) -> anyhow::Result<()> {
    let sizes = parse_sizes(&a.sizes)?;
    let (ann, gt, positions) = read_split(&a.root, &a.split)?;
    let files = dyronet_runtime::frames::SplitFrames::of(&gt, &ann, &a.root)?;
    let names = gt.sequences.clone().unwrap_or_default();
    let chosen = parse_sequences(&a.sequences, names.len(), &ann)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;

    let mut all: Vec<(String, Vec<FrameDiffCurve>)> = Vec::new();
    let mut seq_json = Vec::new();
    // Per size: (motion state, ego speed, |dI|) of every frame t >= 1.
    let mut per_frame: Vec<Vec<FrameObs>> = vec![Vec::new(); sizes.len()];
    let bar = crate::progress::bar(
        chosen.iter().map(|&sid| files.seqs[sid].len() as u64).sum(),
        "frame-diff",
        "frames",
    );
    for &sid in &chosen {
        let paths: Vec<PathBuf> = files.seqs[sid].iter().map(|(_, p)| p.clone()).collect();
        bar.println(format!(
            "frame-diff: sequence {sid} \"{}\" ({} frames)",
            names[sid],
            paths.len()
        ));
        let curves = frame_diff_curves(&paths, &sizes)
            .with_context(|| format!("sequence {sid} \"{}\" of {}", names[sid], ann.display()))?;
        bar.inc(paths.len() as u64);
        let pos = &positions[sid];
        let motion: Vec<Option<String>> = pos
            .iter()
            .skip(1)
            .map(|&i| extra_str(&gt, i, "motion_state").map(String::from))
            .collect();
        let speed: Vec<Option<f64>> = pos
            .iter()
            .skip(1)
            .map(|&i| extra_f64(&gt, i, "ego_speed_mps"))
            .collect();
        for (k, c) in curves.iter().enumerate() {
            for (t, &v) in c.abs.iter().enumerate() {
                per_frame[k].push(FrameObs(motion[t].clone(), speed[t], v));
            }
        }
        let curve_json: Vec<Value> = curves
            .iter()
            .map(|c| {
                let s = mean_std(&c.signed);
                let ab = mean_std(&c.abs);
                json!({
                    "size": size_name(c.size),
                    "signed": c.signed,
                    "abs": c.abs,
                    "signed_mean": s.map(|v| v.0),
                    "signed_std": s.map(|v| v.1),
                    "abs_mean": ab.map(|v| v.0),
                    "abs_std": ab.map(|v| v.1),
                })
            })
            .collect();
        let mut sj = json!({
            "sid": sid,
            "name": names[sid],
            "frames": paths.len(),
            "curves": curve_json,
        });
        if motion.iter().any(Option::is_some) {
            sj["motion_state"] = json!(motion);
        }
        if speed.iter().any(Option::is_some) {
            sj["ego_speed_mps"] = json!(speed);
        }
        seq_json.push(sj);
        all.push((names[sid].clone(), curves));
    }
    bar.finish();

    // Tables.
    for (which, title) in [
        (
            DiffValue::Signed,
            "signed mean frame difference E[I_t - I_(t-1)] (0..255): mean / std over t",
        ),
        (
            DiffValue::Abs,
            "mean absolute frame difference E|I_t - I_(t-1)| (0..255): mean / std over t",
        ),
    ] {
        println!("== {title} ==");
        let nw = all.iter().map(|s| s.0.len()).max().unwrap_or(0).max(8);
        let mut head = format!("{:<4} {:<nw$} {:>6}", "sid", "sequence", "frames");
        for &s in &sizes {
            head += &format!(" {:>19}", size_name(s));
        }
        println!("{head}");
        for (&sid, (name, curves)) in chosen.iter().zip(&all) {
            let mut line = format!("{sid:<4} {name:<nw$} {:>6}", files.seqs[sid].len());
            for c in curves {
                let cell = match mean_std(c.values(which)) {
                    Some((m, sd)) => format!("{m:.4} / {sd:.4}"),
                    None => "n/a".to_string(),
                };
                line += &format!(" {cell:>19}");
            }
            println!("{line}");
        }
        println!();
    }

    // Motion state and ego speed.
    let mut by_state_json = Vec::new();
    let mut corr_json = Vec::new();
    let have_state = per_frame.iter().flatten().any(|f| f.0.is_some());
    let have_speed = per_frame.iter().flatten().any(|f| f.1.is_some());
    if have_state {
        let states: std::collections::BTreeSet<&str> = per_frame
            .iter()
            .flatten()
            .filter_map(|f| f.0.as_deref())
            .collect();
        println!("== mean |dI| per motion state (frames t >= 1 of the chosen sequences) ==");
        let mut head = format!("{:<12} {:>7}", "motion", "frames");
        for &s in &sizes {
            head += &format!(" {:>10}", size_name(s));
        }
        println!("{head}");
        for st in &states {
            let mut line = String::new();
            let mut means = BTreeMap::new();
            let mut count = 0;
            for (k, &s) in sizes.iter().enumerate() {
                let v: Vec<f64> = per_frame[k]
                    .iter()
                    .filter(|f| f.0.as_deref() == Some(*st))
                    .map(|f| f.2)
                    .collect();
                count = v.len();
                let m = mean_std(&v).map(|x| x.0);
                means.insert(size_name(s), m);
                line += &format!(" {:>10}", fmt_opt(m, 4));
            }
            println!("{st:<12} {count:>7}{line}");
            by_state_json.push(json!({"motion_state": st, "frames": count, "mean_abs": means}));
        }
        println!();
    }
    if have_speed {
        println!("== |dI_t| vs ego speed at frame t (frames with ego_speed_mps) ==");
        println!(
            "{:<10} {:>7} {:>9} {:>9}",
            "size", "frames", "pearson", "spearman"
        );
        for (k, &s) in sizes.iter().enumerate() {
            let (sp, d): (Vec<f64>, Vec<f64>) = per_frame[k]
                .iter()
                .filter_map(|f| f.1.map(|v| (v, f.2)))
                .unzip();
            let p = pearson(&sp, &d);
            let r = spearman(&sp, &d);
            println!(
                "{:<10} {:>7} {:>9} {:>9}",
                size_name(s),
                sp.len(),
                fmt_opt(p, 4),
                fmt_opt(r, 4)
            );
            corr_json.push(
                json!({"size": size_name(s), "frames": sp.len(), "pearson": p, "spearman": r}),
            );
        }
        println!();
    } else {
        println!("the image records carry no \"ego_speed_mps\": no speed correlation\n");
    }

    let doc = json!({
        "annotations": ann.display().to_string(),
        "split": a.split,
        "sizes": sizes.iter().map(|&s| size_name(s)).collect::<Vec<_>>(),
        "definition": {
            "signed": "per frame t >= 1: mean over all pixels and channels of I_t - I_(t-1), frame values 0..255 (BGR u8 as decoded)",
            "abs": "per frame t >= 1: mean over all pixels and channels of |I_t - I_(t-1)|",
            "index": "entry k of a curve is frame t = k + 1 (position in the sequence, annotation order)",
            "resize": "SxS: both frames resized with the cv2-compatible INTER_LINEAR resize (u8), aspect ratio not kept",
        },
        "sequences": seq_json,
        "by_motion_state": by_state_json,
        "speed_correlation": corr_json,
    });
    write_json(&a.out.join("frame_diff.json"), &doc)?;
    let png = a.out.join("frame_diff.png");
    frame_diff_plot(
        &format!("Mean frame difference I(t) - I(t-1), {}", a.split),
        &all,
        DiffValue::Signed,
        &png,
    )?;
    eprintln!("wrote {}", png.display());
    let png = a.out.join("frame_diff_abs.png");
    frame_diff_plot(
        &format!("Mean absolute frame difference, {}", a.split),
        &all,
        DiffValue::Abs,
        &png,
    )?;
    eprintln!("wrote {}", png.display());
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Factors

/// `NAME=FILE` or `FILE` (named after its stem).
fn parse_named(spec: &str) -> anyhow::Result<(String, PathBuf)> {
    if let Some((name, file)) = spec.split_once('=') {
        if !name.is_empty() && !name.contains('/') {
            if file.is_empty() {
                bail!("--results {spec}: no file after \"{name}=\"");
            }
            return Ok((name.to_string(), PathBuf::from(file)));
        }
    }
    let path = PathBuf::from(spec);
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .filter(|s| !s.is_empty())
        .with_context(|| format!("--results {spec}: cannot name it; write NAME={spec}"))?;
    Ok((name, path))
}

/// One `--results` file, read.
struct NamedResults {
    name: String,
    path: PathBuf,
    origin: String,
    results: StreamResults,
}

/// Read every `--results` file, refusing a name used twice.
fn read_runs(specs: &[String]) -> anyhow::Result<Vec<NamedResults>> {
    let mut runs: Vec<NamedResults> = Vec::new();
    for spec in specs {
        let (name, path) = parse_named(spec)?;
        if runs.iter().any(|r| r.name == name) {
            bail!(
                "--results: the name \"{name}\" is used twice (write NAME=FILE to tell them apart)"
            );
        }
        let results = read_results(&path)?;
        let origin = path.display().to_string();
        runs.push(NamedResults {
            name,
            path,
            origin,
            results,
        });
    }
    Ok(runs)
}

/// Whole-split sAP per run: the number `dyronet eval stream` prints; also checks every results
/// file against the annotations (unknown sequences, lengths) once, with the toolkit's warnings.
fn split_saps(
    gt: &CocoGt,
    runs: &[NamedResults],
    opts: &StreamOptions,
) -> anyhow::Result<BTreeMap<String, f64>> {
    let mut overall = BTreeMap::new();
    for r in runs {
        let ev = crate::eval::stream_eval(gt, &r.results, opts, &r.origin)
            .with_context(|| format!("streaming evaluation of {}", r.path.display()))?;
        overall.insert(r.name.clone(), ev.stats[0]);
    }
    Ok(overall)
}

fn print_clip_table(t: &FactorTable, names: &[&str]) {
    let nw = t
        .clips
        .iter()
        .map(|r| r.name.len())
        .max()
        .unwrap_or(0)
        .max(4);
    let mut head = format!(
        "{:<4} {:<nw$} {:>6} {:<8} {:<6} {:<9} {:>8} {:>8} {:>7}",
        "sid", "clip", "frames", "weather", "time", "motion", "obj/frm", "var", "small"
    );
    for rname in names {
        head += &format!(" {rname:>10}");
    }
    println!("{head}");
    for r in &t.clips {
        let mut line = format!(
            "{:<4} {:<nw$} {:>6} {:<8} {:<6} {:<9} {:>8} {:>8} {:>7}",
            r.sid,
            r.name,
            r.frames,
            r.weather,
            r.time_of_day,
            r.motion_state,
            fmt_opt(r.objects_per_frame_mean, 2),
            fmt_opt(r.objects_per_frame_var, 2),
            fmt_opt(r.small_share, 3),
        );
        for &rname in names {
            let mark = if r.no_outputs.iter().any(|n| n == rname) {
                "*"
            } else {
                ""
            };
            let v = r.sap.get(rname).copied().flatten();
            line += &format!(" {:>10}", format!("{}{mark}", fmt_opt(v, 4)));
        }
        println!("{line}");
    }
    if t.clips.iter().any(|r| !r.no_outputs.is_empty()) {
        println!("* no outputs for this clip in that results file: all frames miss");
    }
    println!(
        "\nobjects per frame over the split: variance {} (population), {} frames",
        fmt_opt(t.objects_per_frame_var_split, 2),
        t.frames
    );
}

fn print_correlations(t: &FactorTable, names: &[&str], overall: &BTreeMap<String, f64>) {
    println!("\n== objects per frame vs per-clip sAP ==");
    println!(
        "{:<16} {:>5} {:>9} {:>9} {:>10} {:>10}",
        "results", "clips", "spearman", "pearson", "split sAP", "clip mean"
    );
    for &rname in names {
        let c = &t.correlation[rname];
        let clip_vals: Vec<f64> = t
            .clips
            .iter()
            .filter_map(|r| r.sap.get(rname).copied().flatten())
            .collect();
        println!(
            "{:<16} {:>5} {:>9} {:>9} {:>10} {:>10}",
            rname,
            c.clips,
            fmt_opt(c.spearman, 3),
            fmt_opt(c.pearson, 3),
            fmt_opt(Some(overall[rname]).filter(|v| *v >= 0.0), 4),
            fmt_opt(mean_std(&clip_vals).map(|v| v.0), 4),
        );
    }
}

fn print_groups(t: &FactorTable, names: &[&str]) {
    println!("\n== mean per-clip sAP by weather + time of day ==");
    let mut head = format!("{:<20} {:>5} {:>8}", "group", "clips", "obj/frm");
    for rname in names {
        head += &format!(" {rname:>10}");
    }
    println!("{head}");
    for g in &t.groups {
        let mut line = format!(
            "{:<20} {:>5} {:>8}",
            g.group,
            g.clips.len(),
            fmt_opt(g.objects_per_frame_mean, 2)
        );
        for &rname in names {
            line += &format!(" {:>10}", fmt_opt(g.sap_mean[rname], 4));
        }
        println!("{line}");
    }
}

/// Objects per frame against sAP, a point per clip and results file, a colour per results file.
fn factors_scatter(
    t: &FactorTable,
    names: &[&str],
    split: &str,
    path: &Path,
) -> anyhow::Result<()> {
    let mut points = Vec::new();
    let mut groups_of = Vec::new();
    for (k, &rname) in names.iter().enumerate() {
        for r in &t.clips {
            if let (Some(x), Some(y)) = (
                r.objects_per_frame_mean,
                r.sap.get(rname).copied().flatten(),
            ) {
                // Argoverse clip names are UUIDs: their first 8 characters tell them apart.
                points.push((r.name.chars().take(8).collect(), x, y));
                groups_of.push(k);
            }
        }
    }
    let legend = names
        .iter()
        .map(|&n| format!("{n} (Spearman {})", fmt_opt(t.correlation[n].spearman, 3)))
        .collect();
    dyronet_plot::scatter_with(
        &format!("Objects per frame vs sAP per clip, {split}"),
        "mean objects per frame",
        "sAP (0..1)",
        &points,
        &ChartOptions {
            groups: Some(groups_of),
            legend,
            no_point_labels: points.len() > 60,
            ..ChartOptions::default()
        },
        path,
    )?;
    Ok(())
}

fn run_factors(a: &FactorsArgs) -> anyhow::Result<()> {
    let (ann, gt, positions) = read_split(&a.root, &a.split)?;
    let fps = match a.fps {
        Some(f) => f,
        None => stated_fps(&ann)?.unwrap_or(30.0),
    };
    let opts = StreamOptions {
        fps,
        eta: a.eta,
        ..StreamOptions::default()
    };
    let runs = read_runs(&a.results)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let overall = split_saps(&gt, &runs, &opts)?;

    let bar = crate::progress::bar(
        (positions.len() * runs.len()) as u64,
        "factors",
        "evaluations",
    );
    let eval_runs: Vec<Run<'_>> = runs
        .iter()
        .map(|r| Run {
            name: &r.name,
            origin: &r.origin,
            results: &r.results,
        })
        .collect();
    let table = factors::factor_table(&gt, &positions, &eval_runs, &opts, &mut || bar.inc(1))
        .with_context(|| format!("factor analysis of {}", ann.display()))?;
    bar.finish();
    let names: Vec<&str> = runs.iter().map(|r| r.name.as_str()).collect();

    println!(
        "== per-clip factors and sAP ({} split, fps {fps}, eta {}) ==",
        a.split, a.eta
    );
    print_clip_table(&table, &names);
    print_correlations(&table, &names, &overall);
    print_groups(&table, &names);

    let doc = json!({
        "annotations": ann.display().to_string(),
        "split": a.split,
        "fps": fps,
        "eta": a.eta,
        "results": runs.iter().map(|r| json!({"name": r.name, "file": r.origin, "split_sap": (overall[&r.name] >= 0.0).then_some(overall[&r.name])})).collect::<Vec<_>>(),
        "definitions": {
            "sap": "stats[0] of the streaming evaluation (fraction 0..1) on the clip's images only; null when the clip has no ground truth",
            "no_outputs": "results files without outputs for the clip: every frame is a miss (the sAP toolkit's rule)",
            "small_share": "share of the clip's ground-truth boxes with COCO area < 32^2",
            "objects_per_frame_var": "population variance (ddof 0) over the clip's frames",
            "motion_state": "most frequent per-frame motion_state (ties: alphabetical); n/a when not recorded",
        },
        "clips": table.clips,
        "objects_per_frame_var_split": table.objects_per_frame_var_split,
        "correlation": table.correlation,
        "groups": table.groups,
    });
    write_json(&a.out.join("factors.json"), &doc)?;
    let png = a.out.join("factors_scatter.png");
    factors_scatter(&table, &names, &a.split, &png)?;
    eprintln!("wrote {}", png.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_and_sequences_parse_with_clear_errors() {
        assert_eq!(
            parse_sizes("full,200,100x100, 50").expect("test step"),
            vec![None, Some(200), Some(100), Some(50)]
        );
        for bad in ["0", "big", "100x50", "full,full", ""] {
            assert!(parse_sizes(bad).is_err(), "{bad}");
        }
        let e = parse_sizes("100x50").expect_err("must fail").to_string();
        assert!(e.contains("--sizes") && e.contains("100x50"), "{e}");
        let ann = Path::new("val.json");
        assert_eq!(
            parse_sequences("all", 3, ann).expect("test step"),
            vec![0, 1, 2]
        );
        assert_eq!(
            parse_sequences("2,0,2", 3, ann).expect("test step"),
            vec![2, 0]
        );
        let e = parse_sequences("3", 3, ann)
            .expect_err("must fail")
            .to_string();
        assert!(e.contains("val.json") && e.contains("3 sequences"), "{e}");
        assert!(parse_sequences("a", 3, ann).is_err());
    }

    #[test]
    fn named_results() {
        assert_eq!(
            parse_named("lsn=runs/a.json").expect("test step"),
            ("lsn".to_string(), PathBuf::from("runs/a.json"))
        );
        assert_eq!(
            parse_named("runs/x=1/b.json").expect("test step"),
            ("b".to_string(), PathBuf::from("runs/x=1/b.json"))
        );
        assert!(parse_named("a=").is_err());
    }

    #[test]
    fn frame_difference_of_two_written_frames() {
        let dir = std::env::temp_dir().join(format!("dyronet-fd-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("test step");
        // PNG (lossless, decode_file reads it too): a 4x2 frame of 10s, then one of 10s and 40s.
        let a = dir.join("a.png");
        let b = dir.join("b.png");
        image::RgbImage::from_pixel(4, 2, image::Rgb([10, 10, 10]))
            .save(&a)
            .expect("test step");
        let mut im = image::RgbImage::from_pixel(4, 2, image::Rgb([10, 10, 10]));
        for x in 0..2 {
            im.put_pixel(x, 0, image::Rgb([40, 40, 0]));
        }
        im.save(&b).expect("test step");
        let c = frame_diff_curves(&[a.clone(), b.clone(), a.clone()], &[None, Some(1)])
            .expect("test step");
        // 24 values; two pixels change by (+30, +30, -10): signed 2 * 50 / 24, absolute 2 * 70 / 24.
        assert_eq!(c[0].signed.len(), 2);
        assert!((c[0].signed[0] - 100.0 / 24.0).abs() < 1e-12);
        assert!((c[0].abs[0] - 140.0 / 24.0).abs() < 1e-12);
        assert!((c[0].signed[1] + 100.0 / 24.0).abs() < 1e-12);
        assert!((c[0].abs[1] - 140.0 / 24.0).abs() < 1e-12);
        assert_eq!(c[1].size, Some(1));
        assert_eq!(c[1].signed.len(), 2);
        // A frame of another size cannot be differenced at full size, and the error names it.
        let small = dir.join("s.png");
        image::RgbImage::new(2, 2).save(&small).expect("test step");
        let e = format!(
            "{:#}",
            frame_diff_curves(&[a, small], &[None]).expect_err("must fail")
        );
        assert!(e.contains("s.png") && e.contains("a.png"), "{e}");
        assert!(frame_diff_curves(&[], &[Some(0)]).is_err());
        assert_eq!(
            frame_diff_curves(&[], &[None]).expect("test step")[0]
                .signed
                .len(),
            0
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
