//! `dyronet`: DyRoNet streaming perception in one binary.

mod analyze;
mod bench;
mod data;
mod data_nuscenes;
mod data_synth;
mod demo;
mod demo_stream;
mod detect;
mod dyronet_cmd;
mod eval;
mod live;
mod models;
mod plot;
mod report;
mod router;
mod stream;
mod stream_run;
mod train;

use clap::{Parser, Subcommand};

/// DyRoNet streaming perception: evaluation (COCO AP identical to pycocotools, streaming AP, the
/// offline next-frame proxy), and, as the project grows, detectors, router, training and streaming.
#[derive(Debug, Parser)]
#[command(name = "dyronet", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Datasets: check an Argoverse-HD (or COCO video) set, generate the synthetic driving world,
    /// preview a sequence, convert nuScenes(-H) to 2D.
    #[command(subcommand)]
    Data(data::DataCommand),
    /// Evaluate detections: COCO AP, streaming AP (sAP) or the offline next-frame proxy.
    #[command(subcommand)]
    Eval(eval::EvalCommand),
    /// Run a detector checkpoint, or a DyRoNet bank (--bank), on frames (a directory, or an
    /// Argoverse-HD split) and write COCO results in original-image pixels, ready for `dyronet eval`.
    Detect(detect::DetectArgs),
    /// Check a model fixture: rebuild the model its manifest names, load its checkpoint(s), run the
    /// stored inputs and compare every stored tensor with the upstream PyTorch outputs; where the
    /// manifest has loss data, also the SimOTA assignments and every loss component.
    Verify(models::VerifyArgs),
    /// Training: one detector (full or LoRA fine-tuning) with its family's streaming loss.
    #[command(subcommand)]
    Train(train::TrainCommand),
    /// Checkpoint tools.
    #[command(subcommand)]
    Weights(models::WeightsCommand),
    /// Streaming runs: simulate one from cached per-frame detections of every branch, or run a bank
    /// live on a split (simulated clock with measured latencies, or real time).
    #[command(subcommand)]
    Stream(stream::StreamCommand),
    /// DyRoNet model banks: K branches (any family and scale, optionally LoRA) and the speed
    /// router. Run a bank on frames with `dyronet detect --bank BANK.toml`.
    #[command(subcommand)]
    Router(router::RouterCommand),
    /// Benchmarks: per-branch latency profiles of a bank on this machine.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Run the embedded example end to end (no files needed): sAP of a 3-sequence streaming run,
    /// the offline AP of the same outputs and the next-frame proxy; then every DyRoNet strategy
    /// under simulated streaming on a generated synthetic world with the bundled weights.
    Demo(demo::DemoArgs),
    /// Analyses of the paper's appendix on any split in the Argoverse-HD layout: per-clip factors
    /// against sAP (weather, time of day, motion, object count, small objects) and the mean
    /// frame-difference curves (Fig. 3); tables, JSON and PNG plots.
    #[command(subcommand)]
    Analyze(analyze::AnalyzeCommand),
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
    let cli = Cli::parse();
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
    };
    match res {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
