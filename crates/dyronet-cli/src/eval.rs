//! `dyronet eval coco | stream | proxy`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use dyronet_data::coco::{check_detections, read_detections, DropReport};
use dyronet_data::streaming::read_results;
use dyronet_data::{CocoGt, Detection};
use dyronet_eval::bootstrap::{self, BootstrapOptions, Clips, Intervals, Replicates};
use dyronet_eval::proxy::{rekey, ProxyReport, ProxyRule};
use dyronet_eval::stream::{self, BoxPrecision, StreamEvaluation, StreamOptions};
use dyronet_eval::{CocoIndex, Summary};
use serde_json::{json, Value};

use crate::report::{print_summary, summary_json, warn, write_json};

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// COCO bbox AP of a results list, identical to pycocotools' COCOeval (12 stats, per-class AP).
    ///
    /// GT is a COCO detection file (Argoverse-HD files work as they are); DETS is a JSON list of
    /// {image_id, category_id, bbox: [x, y, w, h], score}. An empty list evaluates as "no
    /// detections" (pycocotools crashes there).
    #[command(after_long_help = "Examples:
  dyronet eval coco --gt data/synth/Argoverse-HD/annotations/val.json --dets dets.json
  dyronet eval coco --gt val.json --dets dets.json --lenient --json coco.json")]
    Coco(CocoArgs),
    /// Streaming AP: pair every annotated frame with the latest output finished by (i - eta) / fps,
    /// then COCO-evaluate the whole annotation file.
    ///
    /// ANN needs "sequences" and per-image "sid" (Argoverse-HD layout). RESULTS is a results.json
    /// mapping each sequence name to {timestamps, input_fidx, results: [{bboxes_ltrb, scores,
    /// labels}]}, or an sAP-toolkit results directory (one <seq>.pkl per sequence, as mtli/sAP's
    /// streaming runs and `stream simulate|run --out-sap` write them; read without running
    /// anything from the files: only plain data and numpy arrays). Prints the 12 stats, the
    /// per-class AP and the association diagnostics (miss, in_time, mismatch).
    #[command(after_long_help = STREAM_EXAMPLES)]
    Stream(StreamArgs),
    /// The offline next-frame proxy the StreamYOLO / LongShortNet / DAMO-StreamNet / DyRoNet papers
    /// report: predictions made on input frame t are scored against frame t+1.
    ///
    /// DETS are keyed by the *input* image id. The default (clean) rule gives every frame that has a
    /// predecessor in its sequence the predictions made on that predecessor. --upstream-quirks
    /// reproduces the upstream evaluator exactly.
    #[command(after_long_help = "Examples:
  dyronet eval proxy --annotations data/synth/Argoverse-HD/annotations/val.json --dets dets.json
  dyronet eval proxy --annotations val.json --dets dets.json --upstream-quirks --json proxy.json")]
    Proxy(ProxyArgs),
    /// DyRoNet strategies on a model bank (router, fixed:K, random, moe, mean-diff, oracle):
    /// offline-proxy COCO stats, selection statistics and latency per frame, as the paper's table.
    #[command(after_long_help = crate::dyronet_cmd::EVAL_HELP)]
    Dyronet(crate::dyronet_cmd::EvalDyronetArgs),
}

const STREAM_EXAMPLES: &str = "Examples:
  dyronet eval stream --annotations val.json --results results.json --json sap.json
  # an sAP-toolkit output directory (mtli/sAP det/rt_det.py --out-dir DIR, or --out-sap DIR)
  dyronet eval stream --annotations val.json --results DIR
  # sAP(this) - sAP(other) with 95 % paired bootstrap intervals over 2 s clips (runnable from the
  # repository root; a run compared with itself gives exactly 0 [0, 0])
  dyronet eval stream --annotations examples/stream_3seq/annotations.json \\
      --results examples/stream_3seq/results.json \\
      --compare examples/stream_3seq/results.json --bootstrap 500 --seed 1";

#[derive(Debug, Args)]
pub struct Common {
    /// Write the results as JSON to this file ({"stats": [...], "per_category": {...}, ...}).
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Drop and count invalid detections (unknown image or category, NaN/inf, negative size)
    /// instead of stopping at the first one.
    #[arg(long)]
    pub lenient: bool,
    // Printing only the 12 summary lines is the global `--quiet` (`-q`), see `main.rs`.
}

#[derive(Debug, Args)]
pub struct CocoArgs {
    /// Ground truth, COCO detection JSON.
    #[arg(long, value_name = "GT.json")]
    pub gt: PathBuf,
    /// Detections, COCO results JSON list.
    #[arg(long, value_name = "DETS.json")]
    pub dets: PathBuf,
    /// Fail on an empty results list, as pycocotools does.
    #[arg(long)]
    pub strict_empty: bool,
    #[command(flatten)]
    pub common: Common,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Precision {
    /// f32 when every coordinate and score in the file is a float32 value (written from float32
    /// arrays), else f64: reproduces upstream whatever dtype the producer had.
    Auto,
    /// float32 box arithmetic, as the upstream evaluators do on float32 arrays.
    F32,
    /// f64 throughout.
    F64,
}

#[derive(Debug, Args)]
pub struct StreamArgs {
    /// Annotations with sequences (Argoverse-HD layout).
    #[arg(long, value_name = "ANN.json")]
    pub annotations: PathBuf,
    /// Timestamped per-sequence outputs: a results.json file, or a directory with one
    /// <seq>.pkl per annotated sequence (sAP toolkit layout).
    #[arg(long, value_name = "RESULTS.json|DIR")]
    pub results: PathBuf,
    /// Frame rate of the annotated stream [default: the annotation file's "fps" (12 for a
    /// converted nuScenes-H split), else 30 (Argoverse-HD)].
    #[arg(long)]
    pub fps: Option<f64>,
    /// Query offset in frames: frame i is queried at (i - eta) / fps; -1 removes the one-frame lag.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub eta: f64,
    /// Box arithmetic of the ltrb -> ltwh conversion.
    #[arg(long, value_enum, default_value_t = Precision::Auto)]
    pub box_precision: Precision,
    /// Another run on the same annotations (repeatable): prints sAP(this) - sAP(other) for AP,
    /// AP50, AP75, APs, APm and APl with a paired bootstrap interval (both runs on the same
    /// resampled clips), also with --quiet, and adds them to --json.
    #[arg(long, value_name = "OTHER_RESULTS.json|DIR")]
    pub compare: Vec<PathBuf>,
    /// Bootstrap replicates [default: 2000 with --compare]. Without --compare: the intervals of
    /// this run's own stats.
    #[arg(long, value_name = "N")]
    pub bootstrap: Option<usize>,
    /// Bootstrap clip length in seconds: each sequence is cut into consecutive clips of
    /// round(SECONDS * fps) frames (a last clip shorter than half a clip joins the previous one),
    /// and whole clips are resampled.
    #[arg(long, value_name = "SECONDS", default_value_t = bootstrap::DEFAULT_CLIP_S)]
    pub clip_s: f64,
    /// Seed of the bootstrap draws (the same seed gives the same intervals).
    #[arg(long, value_name = "S", default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub common: Common,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum Rule {
    /// Every frame with a predecessor in its sequence gets the predecessor's predictions.
    Clean,
    /// The upstream evaluator exactly (skip ids, fid 0 and 1 frames get nothing, last frame dropped).
    Upstream,
    /// Upstream, but fid-0 inputs are keyed to themselves (SPEC's offline_proxy_fixed).
    Fid0Self,
}

#[derive(Debug, Args)]
pub struct ProxyArgs {
    /// Annotations with sid / fid per image (Argoverse-HD layout).
    #[arg(long, value_name = "ANN.json")]
    pub annotations: PathBuf,
    /// Predictions keyed by the INPUT image id (COCO results list).
    #[arg(long, value_name = "DETS.json")]
    pub dets: PathBuf,
    /// Reproduce the upstream evaluator exactly (same as --rule upstream).
    #[arg(long, conflicts_with = "rule")]
    pub upstream_quirks: bool,
    /// Re-keying rule.
    #[arg(long, value_enum, default_value_t = Rule::Clean)]
    pub rule: Rule,
    /// Input ids the upstream rules drop (default: 15060,15061 where they exist).
    #[arg(long, value_delimiter = ',', value_name = "ID,ID")]
    pub skip_ids: Option<Vec<i64>>,
    #[command(flatten)]
    pub common: Common,
}

pub fn run(cmd: EvalCommand) -> anyhow::Result<()> {
    match cmd {
        EvalCommand::Coco(a) => coco(&a),
        EvalCommand::Stream(a) => stream_cmd(&a),
        EvalCommand::Proxy(a) => proxy(&a),
        EvalCommand::Dyronet(a) => crate::dyronet_cmd::run_eval(&a),
    }
}

fn load_dets(
    gt: &CocoGt,
    path: &Path,
    lenient: bool,
) -> anyhow::Result<(Vec<Detection>, DropReport)> {
    let mut dets = read_detections(path)?;
    let report = check_detections(gt, &mut dets, lenient, &path.display().to_string())?;
    report_drops(&report);
    Ok((dets, report))
}

fn report_drops(report: &DropReport) {
    for (reason, n) in &report.dropped {
        warn(&format!(
            "--lenient: dropped {n} detection(s): {}",
            reason.describe()
        ));
    }
}

fn drops_json(report: &DropReport) -> Value {
    json!(report
        .dropped
        .iter()
        .map(|(r, n)| (
            serde_json::to_value(r)
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default(),
            *n
        ))
        .collect::<std::collections::BTreeMap<_, _>>())
}

fn print_or_quiet(title: &str, s: &Summary, gt: &CocoGt, quiet: bool) {
    if quiet {
        for l in s.lines() {
            println!("{l}");
        }
    } else {
        print_summary(title, s, &gt.category_names());
    }
}

/// COCO evaluation of already-loaded data (shared with the demo).
pub fn coco_eval(gt: &CocoGt, dets: &[Detection]) -> anyhow::Result<Summary> {
    if dets.is_empty() {
        warn("the results list is empty: evaluating as \"no detections\" (pycocotools would raise here)");
    }
    let index = CocoIndex::new(gt)?;
    Ok(Summary::from_eval(&index.evaluate(dets)))
}

fn coco(a: &CocoArgs) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let gt = CocoGt::read(&a.gt)?;
    let (dets, drops) = load_dets(&gt, &a.dets, a.common.lenient)?;
    if dets.is_empty() && a.strict_empty {
        anyhow::bail!(
            "{}: the results list is empty (--strict-empty)",
            a.dets.display()
        );
    }
    let t_load = t0.elapsed();
    let s = coco_eval(&gt, &dets)?;
    eprintln!(
        "{} images, {} GT, {} detections; load {:.2}s, evaluate {:.2}s",
        gt.images.len(),
        gt.annotations.len(),
        dets.len(),
        t_load.as_secs_f64(),
        (t0.elapsed() - t_load).as_secs_f64()
    );
    print_or_quiet("COCO bbox evaluation", &s, &gt, crate::progress::quiet());
    if let Some(out) = &a.common.json {
        let mut m = summary_json(&s, &gt.category_names());
        m.insert("num_images".into(), json!(gt.images.len()));
        m.insert("num_detections".into(), json!(dets.len()));
        m.insert("dropped".into(), drops_json(&drops));
        write_json(out, &Value::Object(m))?;
    }
    Ok(())
}

/// Streaming evaluation of already-loaded data (shared with the demo).
pub fn stream_eval(
    gt: &CocoGt,
    results: &dyronet_data::StreamResults,
    opts: &StreamOptions,
    origin: &str,
) -> anyhow::Result<StreamEvaluation> {
    let index = CocoIndex::new(gt)?;
    let ev = stream::evaluate(gt, &index, results, opts, origin)?;
    for w in &ev.warnings {
        warn(w);
    }
    report_drops(&ev.dropped);
    Ok(ev)
}

pub fn print_assoc(ev: &StreamEvaluation) {
    println!();
    println!(
        "frames {}  miss {}  in_time {}  mismatch {}  mean staleness {} frames  (fps {}, eta {}, boxes {:?})",
        ev.frames,
        ev.assoc.miss,
        ev.assoc.in_time,
        ev.assoc.mismatch,
        ev.mean_staleness_frames
            .map_or("n/a".to_string(), |v| format!("{v:.3}")),
        ev.options.fps,
        ev.options.eta,
        ev.options.box_precision
    );
}

/// Streaming results from a results.json file or an sAP-toolkit directory (`<seq>.pkl` for the
/// annotations' sequences).
pub fn read_stream_results(
    path: &Path,
    gt: &CocoGt,
) -> anyhow::Result<dyronet_data::StreamResults> {
    if !path.is_dir() {
        return Ok(read_results(path)?);
    }
    let seqs = gt.sequences.as_deref().unwrap_or_default();
    let (results, notes) = dyronet_ckpt::sap::read_dir(path, seqs)?;
    for n in &notes {
        warn(n);
    }
    eprintln!(
        "read {} sequence pickle(s) from {}",
        results.len(),
        path.display()
    );
    Ok(results)
}

/// Write `results` as an sAP-toolkit results directory (one `<seq>.pkl` per sequence of the
/// results and of the annotations).
pub fn write_sap_dir(
    dir: &Path,
    results: &dyronet_data::StreamResults,
    gt: &CocoGt,
) -> anyhow::Result<()> {
    let seqs = gt.sequences.as_deref().unwrap_or_default();
    let report = dyronet_ckpt::sap::write_dir(dir, results, seqs)?;
    if !report.empty.is_empty() {
        warn(&format!(
            "{} sequence(s) without outputs written as empty pickles: {}",
            report.empty.len(),
            report.empty.join(", ")
        ));
    }
    eprintln!(
        "wrote {} ({} <seq>.pkl, {})",
        dir.display(),
        report.files.len(),
        report.types.describe()
    );
    Ok(())
}

fn stream_cmd(a: &StreamArgs) -> anyhow::Result<()> {
    let gt = CocoGt::read(&a.annotations)?;
    let results = read_stream_results(&a.results, &gt)?;
    let fps = match a.fps {
        Some(f) => f,
        None => dyronet_data::argoverse::stated_fps(&a.annotations)?.unwrap_or(30.0),
    };
    let opts = StreamOptions {
        fps,
        eta: a.eta,
        box_precision: match a.box_precision {
            Precision::Auto => BoxPrecision::Auto,
            Precision::F32 => BoxPrecision::F32,
            Precision::F64 => BoxPrecision::F64,
        },
        lenient: a.common.lenient,
    };
    let index = CocoIndex::new(&gt)?;
    let origin = a.results.display().to_string();
    let (ev, images) = stream::evaluate_with_images(&gt, &index, &results, &opts, &origin)?;
    for w in &ev.warnings {
        warn(w);
    }
    report_drops(&ev.dropped);
    print_or_quiet(
        "streaming AP (sAP)",
        &ev.summary,
        &gt,
        crate::progress::quiet(),
    );
    if !crate::progress::quiet() {
        print_assoc(&ev);
    }
    let boot = if a.compare.is_empty() && a.bootstrap.is_none() {
        None
    } else {
        Some(stream_bootstrap(a, &gt, &index, &images, &opts)?)
    };
    if let Some(out) = &a.common.json {
        let mut m = summary_json(&ev.summary, &gt.category_names());
        m.insert("assoc".into(), serde_json::to_value(ev.assoc)?);
        m.insert("frames".into(), json!(ev.frames));
        m.insert(
            "mean_staleness_frames".into(),
            json!(ev.mean_staleness_frames),
        );
        m.insert(
            "num_paired_detections".into(),
            json!(ev.num_paired_detections),
        );
        m.insert("fps".into(), json!(ev.options.fps));
        m.insert("eta".into(), json!(ev.options.eta));
        m.insert(
            "box_precision".into(),
            serde_json::to_value(ev.options.box_precision)?,
        );
        m.insert("warnings".into(), json!(ev.warnings));
        m.insert("dropped".into(), drops_json(&ev.dropped));
        if let Some(b) = boot {
            m.insert("bootstrap".into(), b);
        }
        write_json(out, &Value::Object(m))?;
    }
    Ok(())
}

/// `--compare` / `--bootstrap`: the paired intervals of every compared run (or this run's own),
/// printed, and as the `"bootstrap"` JSON object.
/// `opts` are the options as given (each run resolves an `auto` box precision on its own).
fn stream_bootstrap(
    a: &StreamArgs,
    gt: &CocoGt,
    index: &CocoIndex,
    this: &dyronet_eval::ImageEvaluation,
    opts: &StreamOptions,
) -> anyhow::Result<Value> {
    let bopts = BootstrapOptions {
        replicates: a
            .bootstrap
            .unwrap_or(BootstrapOptions::default().replicates),
        seed: a.seed,
        ..BootstrapOptions::default()
    };
    let clip_frames = bootstrap::clip_frames(a.clip_s, opts.fps).context("--clip-s")?;
    let clips = Clips::from_sequences(gt, index, clip_frames)?;
    let mut evals = vec![this.clone()];
    for other in &a.compare {
        let results = read_stream_results(other, gt)?;
        let origin = other.display().to_string();
        let paired = stream::pair(gt, &results, opts, &origin)
            .with_context(|| format!("--compare {origin}"))?;
        for w in &paired.warnings {
            warn(w);
        }
        report_drops(&paired.dropped);
        evals.push(stream::image_evaluation(index, &paired));
    }
    let t0 = Instant::now();
    let refs: Vec<&dyronet_eval::ImageEvaluation> = evals.iter().collect();
    let reps = Replicates::compute(&refs, &clips, &bopts)?;
    eprintln!(
        "bootstrap: {} replicates over {} clips, {} run(s), {:.2}s",
        bopts.replicates,
        clips.len(),
        evals.len(),
        t0.elapsed().as_secs_f64()
    );
    let own = reps.single(0);
    println!();
    if a.compare.is_empty() {
        println!(
            "== bootstrap intervals of this run ({}) ==",
            a.results.display()
        );
        for i in &own.stats {
            println!(
                "{:<5} sAP = {}  ({})",
                i.stat,
                interval_text(i, false),
                about(&own, i)
            );
        }
    }
    let mut compared = Vec::new();
    for (j, other) in a.compare.iter().enumerate() {
        let d = reps.difference(0, j + 1);
        println!("== sAP(this) - sAP(other), other = {} ==", other.display());
        for i in &d.stats {
            println!(
                "{:<5} sAP(this) - sAP(other) = {}  ({})",
                i.stat,
                interval_text(i, true),
                about(&d, i)
            );
        }
        compared.push(json!({
            "other": other.display().to_string(),
            "difference": d,
            "other_intervals": reps.single(j + 1),
        }));
    }
    Ok(json!({
        "clip_s": a.clip_s,
        "this": own,
        "compare": compared,
    }))
}

/// `d [lo, hi]` of one interval (`+` signs for differences), or why it is missing.
fn interval_text(i: &bootstrap::Interval, signed: bool) -> String {
    let f = |v: f64| {
        if signed {
            format!("{v:+.4}")
        } else {
            format!("{v:.4}")
        }
    };
    match (i.estimate, i.lo, i.hi) {
        (Some(e), Some(lo), Some(hi)) => format!("{} [{}, {}]", f(e), f(lo), f(hi)),
        (Some(e), _, _) => format!("{} [n/a]", f(e)),
        _ => "n/a (no ground truth in this area range)".to_string(),
    }
}

/// "95 % bootstrap over K clips of F frames, B replicates", and how many replicates were left
/// out of this stat (none of its area range's ground truth drawn).
fn about(iv: &Intervals, i: &bootstrap::Interval) -> String {
    let mut s = format!(
        "{} % bootstrap over {} clips of {} frames, {} replicates",
        iv.level_percent, iv.clips, iv.clip_frames, iv.replicates
    );
    if i.estimate.is_some() && i.replicates_used < iv.replicates {
        s.push_str(&format!(
            "; {} without ground truth of this range left out",
            iv.replicates - i.replicates_used
        ));
    }
    s
}

/// Proxy evaluation of already-loaded data (shared with the demo).
pub fn proxy_eval(
    gt: &CocoGt,
    preds: &[Detection],
    rule: &ProxyRule,
) -> anyhow::Result<(Summary, ProxyReport)> {
    let (dets, report) = rekey(gt, preds, rule)?;
    let index = CocoIndex::new(gt)?;
    Ok((Summary::from_eval(&index.evaluate(&dets)), report))
}

pub fn print_proxy_report(r: &ProxyReport) {
    println!();
    println!(
        "predictions {}  submitted {}  images receiving {}  dropped: last frame {}, skip ids {}, fid-0 (upstream bug) {}",
        r.num_predictions, r.num_submitted, r.images_receiving, r.dropped_last_frame, r.dropped_skip_id, r.dropped_fid0
    );
}

fn proxy(a: &ProxyArgs) -> anyhow::Result<()> {
    let gt = CocoGt::read(&a.annotations)?;
    let (preds, drops) = load_dets(&gt, &a.dets, a.common.lenient)?;
    let rule_kind = if a.upstream_quirks {
        Rule::Upstream
    } else {
        a.rule
    };
    let skip_ids = a
        .skip_ids
        .clone()
        .unwrap_or_else(|| ProxyRule::default_skip_ids(&gt));
    let rule = match rule_kind {
        Rule::Clean => {
            if a.skip_ids.is_some() {
                warn("--skip-ids only applies to the upstream rules; ignored");
            }
            ProxyRule::Clean
        }
        Rule::Upstream => ProxyRule::Upstream { skip_ids },
        Rule::Fid0Self => ProxyRule::FidZeroToSelf { skip_ids },
    };
    let (s, report) = proxy_eval(&gt, &preds, &rule)
        .with_context(|| format!("proxy evaluation of {}", a.dets.display()))?;
    print_or_quiet(
        "offline next-frame proxy",
        &s,
        &gt,
        crate::progress::quiet(),
    );
    if !crate::progress::quiet() {
        print_proxy_report(&report);
    }
    if let Some(out) = &a.common.json {
        let mut m = summary_json(&s, &gt.category_names());
        m.insert("rule".into(), serde_json::to_value(&rule)?);
        m.insert("report".into(), serde_json::to_value(&report)?);
        m.insert("dropped".into(), drops_json(&drops));
        write_json(out, &Value::Object(m))?;
    }
    Ok(())
}
