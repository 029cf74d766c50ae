//! `dyronet demo`: the embedded example, evaluated three ways.

use std::path::PathBuf;

use clap::Args;
use dyronet_data::{json, CocoGt, StreamResults};
use dyronet_eval::proxy::ProxyRule;
use dyronet_eval::stream::{outputs_as_offline_detections, BoxPrecision, StreamOptions};
use serde_json::json;

use crate::eval::{coco_eval, print_assoc, print_proxy_report, proxy_eval, stream_eval};
use crate::report::{print_summary, summary_json, write_json};

const ANNOTATIONS: &str = include_str!("../../../examples/stream_3seq/annotations.json");
const RESULTS: &str = include_str!("../../../examples/stream_3seq/results.json");

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Also write all three evaluations of the embedded example as JSON to this file.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Output folder of the streaming comparison: the generated world, profile.json,
    /// summary.txt / summary.json, sap.png, latency.png, choice_*.png and frames/.
    #[arg(long, default_value = "runs/demo", value_name = "DIR")]
    pub out: PathBuf,
    /// The bank of the streaming comparison (branches, router and, as moe_gate.safetensors next
    /// to it, the MoE gate; every branch runs at the world's size). Default: the bundled
    /// examples/bank/bank.toml (StreamYOLO-nano + -tiny, router and gate trained on the
    /// synthetic world; see examples/bank/README.md), or a `dyronet train dyronet` run's
    /// RUN/bank.toml.
    #[arg(long, value_name = "BANK.toml")]
    pub bank: Option<PathBuf>,
    /// A tiny setting (2 sequences x 24 frames at 160x256, 3 latency runs) for tests.
    #[arg(long)]
    pub quick: bool,
    /// Timed latency runs per branch (default 20, 3 with --quick).
    #[arg(long)]
    pub runs: Option<usize>,
    /// Only the embedded-example evaluation (no world, no networks).
    #[arg(long, conflicts_with = "video")]
    pub no_stream: bool,
    /// DyRoNet on your own video (mp4/avi/mkv, decoded by the system's ffmpeg) instead of the
    /// generated world: the bank's router picks a branch per frame, streamed at the video's own
    /// frame rate on the simulated clock of the latency profile (--latency-profile, default the
    /// router's), and OUT/video.mp4 shows every frame with the output the stream shows then
    /// (boxes with class names and scores, the branch that computed it, its latency and whether
    /// it was on time); OUT/video_results.json holds the streaming results. A video has no
    /// annotations, so nothing is scored. The bank's branches run at 320x512 (the bundled bank's
    /// size; 160x256 with --quick); the world's options do not apply.
    #[arg(long, value_name = "VIDEO")]
    pub video: Option<PathBuf>,
    /// Seed of the generated world (a world the bank never saw: the bundled bank was trained
    /// and tuned on other seeds, see examples/bank/README.md).
    #[arg(
        long,
        value_name = "N",
        default_value_t = 2026,
        conflicts_with = "video"
    )]
    pub world_seed: u64,
    /// Sequences of the generated world (default 6, 2 with --quick).
    #[arg(long, value_name = "N", conflicts_with = "video")]
    pub sequences: Option<usize>,
    /// Frames per sequence at 30 fps (default 120, 24 with --quick).
    #[arg(long, value_name = "N", conflicts_with = "video")]
    pub frames: Option<usize>,
    /// The simulated clock's latency profile: measured (the profile measured here), paper-gpu
    /// (branches at 21.3 .. 29.3 ms, inside one frame), edge (25 .. 50 ms: the fastest fits a
    /// frame, the slowest does not) — both derived from the measurement, see `dyronet bench
    /// derive` — or a PROFILE.json. Default: the profile the bank's router was trained for
    /// ([router] latency_profile in the bank file), else measured. A router is only meaningful
    /// for the latency table it was trained with: another profile is reported as a
    /// cross-profile evaluation.
    #[arg(long, value_name = "NAME|PROFILE.json")]
    pub latency_profile: Option<String>,
    /// Another router over the same branches, evaluated as strategy router[LABEL] (only that
    /// bank's router is used; e.g. one trained with another E² target). Repeatable.
    #[arg(long, value_name = "LABEL=BANK.toml", conflicts_with = "video")]
    pub extra_router: Vec<String>,
    /// Another strategy, evaluated as LABEL beside the others in the same runs and given the
    /// same paired bootstrap intervals as the routers (LABEL minus every other strategy; with
    /// the streaming oracle, the share of its headroom over the best fixed branch that LABEL
    /// captures, overall and per motion state). STRATEGY: fixed:K, random:SEED, table:FILE.json
    /// (a branch per image id) or state-table:FILE.json (a branch per motion state, read from
    /// each frame's "motion_state" in the generated world's annotations: {"branches": {"stop":
    /// "NAME", "straight": "NAME", "turning": "NAME"}}; `dyronet analyze state-table` derives one
    /// from the streaming oracle's decisions on a training world). Table strategies are charged
    /// no decision time. Repeatable. Example: --extra-strategy ego-state=state-table:T.json
    #[arg(long, value_name = "LABEL=STRATEGY", conflicts_with = "video")]
    pub extra_strategy: Vec<String>,
    /// Leave out the offline next-frame proxy (a second pass of every branch over every frame;
    /// the streaming comparison is unchanged).
    #[arg(long, conflicts_with = "video")]
    pub no_offline: bool,
    /// Clip length (seconds) of the 95 % paired bootstrap intervals: clips, not frames, are
    /// resampled, since frames a few seconds apart are dependent.
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 2.0,
        conflicts_with = "video"
    )]
    pub clip_s: f64,
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
    #[command(flatten)]
    pub precision: crate::precision::PrecisionArgs,
}

pub fn run(a: &DemoArgs) -> anyhow::Result<()> {
    // The streaming comparison's device, resolved before any work (a device error comes first).
    let device = if a.no_stream {
        tch::Device::Cpu
    } else {
        a.device.resolve()?
    };
    let stream_demo = || crate::demo_stream::StreamDemo {
        out: a.out.clone(),
        bank: a.bank.clone(),
        quick: a.quick,
        runs: a.runs.unwrap_or(if a.quick { 3 } else { 20 }),
        world_seed: a.world_seed,
        sequences: a.sequences.unwrap_or(if a.quick { 2 } else { 6 }),
        frames: a.frames.unwrap_or(if a.quick { 24 } else { 120 }),
        latency_profile: a.latency_profile.clone(),
        extra_routers: a.extra_router.clone(),
        extra_strategies: a.extra_strategy.clone(),
        no_offline: a.no_offline,
        clip_s: a.clip_s,
        device: a.device.clone(),
        resolved: device,
        precision: a.precision.clone(),
    };
    if let Some(v) = &a.video {
        return crate::demo_stream::run_video(&stream_demo(), v);
    }
    let gt = CocoGt::from_json_str("examples/stream_3seq/annotations.json", ANNOTATIONS)?;
    let results: StreamResults = json::from_str(
        std::path::Path::new("examples/stream_3seq/results.json"),
        RESULTS,
    )?;
    println!(
        "Embedded example: 3 sequences ({} frames, {} GT boxes, 8 Argoverse-HD classes) and a simulated real-time detector",
        gt.images.len(),
        gt.annotations.len()
    );
    println!(
        "that always takes the latest frame (runtime 12..75 ms). Files: examples/stream_3seq/.\n"
    );
    let names = gt.category_names();

    let ev = stream_eval(
        &gt,
        &results,
        &StreamOptions::default(),
        "examples/stream_3seq/results.json",
    )?;
    print_summary(
        "1. streaming AP (true protocol, fps 30, eta 0)",
        &ev.summary,
        &names,
    );
    print_assoc(&ev);

    let offline = outputs_as_offline_detections(&gt, &results, BoxPrecision::Auto)?;
    println!();
    let s_off = coco_eval(&gt, &offline)?;
    print_summary(
        "2. offline AP of the same outputs, each scored on the frame it was computed from",
        &s_off,
        &names,
    );

    println!();
    let (s_proxy, rep) = proxy_eval(&gt, &offline, &ProxyRule::Clean)?;
    print_summary(
        "3. offline next-frame proxy (clean rule): frame t's outputs scored on frame t+1",
        &s_proxy,
        &names,
    );
    print_proxy_report(&rep);
    println!(
        "\nsAP {:.4} vs offline AP {:.4} vs proxy {:.4}: the latency the offline numbers ignore.",
        ev.summary.stats[0], s_off.stats[0], s_proxy.stats[0]
    );
    if let Some(out) = &a.json {
        let mut sm = summary_json(&ev.summary, &names);
        sm.insert("assoc".into(), serde_json::to_value(ev.assoc)?);
        let v = json!({
            "stream": sm,
            "offline": summary_json(&s_off, &names),
            "proxy_clean": summary_json(&s_proxy, &names),
        });
        write_json(out, &v)?;
    }
    if !a.no_stream {
        println!(
            "\n4. DyRoNet strategies under simulated streaming on a generated synthetic world"
        );
        crate::demo_stream::run(&stream_demo())?;
    }
    Ok(())
}
