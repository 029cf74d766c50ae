//! `dyronet`: DyRoNet streaming perception in one binary.

mod analyze;
mod bench;
mod data;
mod data_nuscenes;
mod data_synth;
mod demo;
mod demo_stream;
mod detect;
mod device;
mod dyronet_cmd;
mod env_cmd;
mod eval;
mod models;
mod precision;
mod progress;
mod report;
mod results_png;
mod router;
mod state_table;
mod stream;
mod stream_run;
mod train;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

/// DyRoNet streaming perception in one binary: streaming detectors that load the official
/// checkpoints, the speed router and LoRA branches, training, simulated and real-time streaming, and
/// the evaluation truth (COCO AP identical to pycocotools, streaming AP, the offline proxy).
#[derive(Debug, Parser)]
#[command(
    name = "dyronet",
    version,
    about,
    long_about = None,
    propagate_version = true,
    after_help = WORKFLOW
)]
struct Cli {
    /// Quiet: no progress bars or progress lines on stderr (results, warnings and errors still
    /// print); `eval coco | stream | proxy` print only the 12 summary lines.
    #[arg(long, short, global = true, display_order = 900)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

/// The workflow, shown under the top-level help.
const WORKFLOW: &str = "Workflow (`dyronet <command> --help` has examples for each step):
  data synth | data convert-nuscenes   a dataset in the Argoverse-HD layout (or bring Argoverse-HD)
  data check --root R --decode         statistics and problems, named by file and entry
  train detector --config C --out D    one branch (full or LoRA); `train dyronet` trains the router
  bench latency --bank B --out P       per-branch latency profile of this machine
  stream run --bank B --profile P      a bank under the streaming protocol -> results.json
  eval stream | eval coco | eval proxy streaming AP, COCO AP, the offline next-frame proxy
  analyze factors | analyze frame-diff the paper's appendix analyses
  demo                                 all of it on the embedded example and the bundled bank";

#[derive(Debug, Subcommand)]
enum Command {
    /// Datasets: check an Argoverse-HD (or COCO video) set, generate the synthetic driving world,
    /// preview a sequence, convert nuScenes(-H) to 2D.
    #[command(
        subcommand,
        after_long_help = "Examples:
  dyronet data synth --out data/synth --sequences 10 --frames 300 --size 320x512
  dyronet data check --root data/synth --split val --decode"
    )]
    Data(data::DataCommand),
    /// Evaluate detections: COCO AP, streaming AP (sAP) or the offline next-frame proxy.
    #[command(
        subcommand,
        after_long_help = "Examples:
  dyronet eval coco --gt val.json --dets dets.json
  dyronet eval stream --annotations val.json --results results.json"
    )]
    Eval(eval::EvalCommand),
    /// Run a detector checkpoint, or a DyRoNet bank (--bank), on frames (a directory, or an
    /// Argoverse-HD split) and write COCO results in original-image pixels, ready for `dyronet eval`.
    #[command(after_long_help = "Examples:
  dyronet detect --weights runs/nano/model.safetensors --frames my_frames/ --size 320x512 --out dets.json --draw drawn/
  dyronet detect --weights streamyolo_s.pth --annotations data/Argoverse-HD/annotations/val.json --root data --streaming --out dets.json
  dyronet detect --bank examples/bank/bank.toml --policy router --annotations A.json --root R --size 320x512 --out dets.json")]
    Detect(detect::DetectArgs),
    /// Check a model fixture: rebuild the model its manifest names, load its checkpoint(s), run the
    /// stored inputs and compare every stored tensor with the upstream PyTorch outputs; where the
    /// manifest has loss data, also the SimOTA assignments and every loss component.
    #[command(after_long_help = "Examples:
  dyronet verify ../shared/fixtures/streamyolo_nano
  dyronet verify ../shared/fixtures/yolox_nano --weights my_yolox_nano.pth --json report.json")]
    Verify(models::VerifyArgs),
    /// Training: one detector (full or LoRA fine-tuning) with its family's streaming loss.
    #[command(
        subcommand,
        after_long_help = "Examples:
  dyronet train detector --config configs/train/streamyolo_nano_synth.toml --out runs/nano
  dyronet train dyronet --config configs/dyronet/synth_nano_tiny_streaming.toml --out runs/dyronet"
    )]
    Train(train::TrainCommand),
    /// Checkpoint tools.
    #[command(
        subcommand,
        after_long_help = "Examples:
  dyronet weights inspect streamyolo_s.pth
  dyronet weights convert streamyolo_s.pth streamyolo_s.safetensors"
    )]
    Weights(models::WeightsCommand),
    /// Streaming runs: simulate one from cached per-frame detections of every branch, or run a bank
    /// live on a split (simulated clock with measured latencies, or real time).
    #[command(
        subcommand,
        after_long_help = "Examples:
  dyronet stream run --bank examples/bank/bank.toml --root data/synth --size 320x512 --strategy router --profile profile.json --out r.json --evaluate"
    )]
    Stream(stream::StreamCommand),
    /// DyRoNet model banks: K branches (any family and scale, optionally LoRA) and the speed
    /// router. Run a bank on frames with `dyronet detect --bank BANK.toml`.
    #[command(
        subcommand,
        after_long_help = "Example:
  dyronet router inspect examples/bank/bank.toml"
    )]
    Router(router::RouterCommand),
    /// Benchmarks: per-branch latency profiles of a bank on this machine.
    #[command(
        subcommand,
        after_long_help = "Example:
  dyronet bench latency --bank examples/bank/bank.toml --size 320x512 --out profile.json"
    )]
    Bench(bench::BenchCommand),
    /// Run the embedded example end to end (no files needed): sAP of a 3-sequence streaming run,
    /// the offline AP of the same outputs and the next-frame proxy; then every DyRoNet strategy
    /// under simulated streaming on a generated synthetic world with the bundled weights.
    #[command(after_long_help = "Examples:
  dyronet demo                       # about 6 minutes on 2 cores; writes runs/demo/
  dyronet demo --quick --out /tmp/demo
  dyronet demo --bank runs/dyronet/bank.toml
  dyronet demo --video my_drive.mp4 --out runs/my_drive   # DyRoNet on your own video -> video.mp4")]
    Demo(demo::DemoArgs),
    /// Analyses of the paper's appendix on any split in the Argoverse-HD layout: per-clip factors
    /// against sAP (weather, time of day, motion, object count, small objects) and the mean
    /// frame-difference curves (Fig. 3); tables, JSON and PNG plots.
    #[command(
        subcommand,
        after_long_help = "Examples:
  dyronet analyze frame-diff --root data/synth --split val --out runs/frame_diff
  dyronet analyze factors --root data/synth --split val --results router=r.json --out runs/factors"
    )]
    Analyze(analyze::AnalyzeCommand),
    /// The environment for a bug report: libtorch version and location, whether CUDA is compiled
    /// in, loads and is available (or why not), the GPUs (name, memory, compute capability), CUDA
    /// runtime and driver, cuDNN, libtorch's thread count, ATEN_CPU_CAPABILITY and
    /// ONEDNN_MAX_CPU_ISA, and what `--device auto` picks.
    #[command(after_long_help = "Examples:
  dyronet env
  dyronet env --json > env.json")]
    Env(env_cmd::EnvArgs),
}

fn main() -> std::process::ExitCode {
    // `dyronet ... | head` closes stdout early: end quietly (like a shell tool) instead of a panic.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .unwrap_or("");
        if msg.contains("failed printing to stdout") && msg.contains("Broken pipe") {
            std::process::exit(141);
        }
        default_hook(info);
    }));
    // `--version` also names the libtorch in use (read from its installation; no CUDA loading).
    let long_version: &'static str = Box::leak(env_cmd::long_version().into_boxed_str());
    let matches = Cli::command().long_version(long_version).get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    progress::set_quiet(cli.quiet);
    let res = match cli.command {
        Command::Data(cmd) => data::run(cmd),
        Command::Eval(cmd) => eval::run(cmd),
        Command::Demo(args) => demo::run(&args),
        Command::Detect(a) => detect::run(&a),
        Command::Verify(a) => models::run_verify(&a),
        Command::Weights(c) => models::run_weights(&c),
        Command::Stream(c) => stream::run(c),
        Command::Train(c) => train::run(&c),
        Command::Router(c) => router::run(&c),
        Command::Bench(c) => bench::run(&c),
        Command::Analyze(c) => analyze::run(&c),
        Command::Env(a) => env_cmd::run(&a),
    };
    match res {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
