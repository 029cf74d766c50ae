//! `dyronet train dyronet` and `dyronet eval dyronet`.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use dyronet_runtime::evaluate::{Gate, Strategy};
use dyronet_runtime::FrameSet;
use dyronet_train::dyronet::{train_on, DyronetConfig, DyronetObserver, Phase};
use dyronet_train::oracle::evaluate_with_progress;

use crate::report::write_json;

pub const TRAIN_HELP: &str = "\
The config (TOML, see configs/dyronet/*.toml) names the bank file (branches with their weights,
optional LoRA rank/alpha, router settings), the data, the phases (one per epoch: router | branch
| moe), the E² options and optionally a latency table [latency_s] (seconds per branch name;
branches it lacks are measured at the start: median of repeated batch-1 forwards at the input
size, saved in RUN_DIR/latency.json).

Defaults are SPEC §2.3's: 5 epochs router, branch, router, branch, router; SGD momentum 0.9
Nesterov with one warm-up + cosine schedule (lr 0.001/64 per image, 6.25e-5 at batch 4) and the
EMA of the branch weights (exported). Router epochs: every branch frozen, BatchNorm in inference
mode (e2.bn); per sample each branch's detection loss and the latency vector give the E² target
argmin softmax(latency/τ)·loss; the router trains on KL(onehot ‖ p). Branch epochs: the router
frozen; each sample passes alone through its routed branch (BatchNorm in training mode), its loss
normalised by its own foreground count, the batch mean trained (LoRA adapters and biases by
default, train.lora_bias; every weight with train.finetune = \"full\"). The MoE baseline's gate
is the trained router (moe.gate = \"router\"); with moe.gate = \"separate\", MoE epochs train an
independent gate on the loss of the weighted mixture of every branch's output. --print-config
shows every option with its value.

RUN_DIR receives config.toml, latency.json, metrics.jsonl (per iteration; per epoch the share of
samples per branch, overall and per motion_state), tensorboard/ (the same as event files),
results.csv (one row per epoch) and results.png, state.safetensors (after every epoch, atomic)
and bank.toml + router.safetensors + branch<i>.safetensors (+ moe_gate.safetensors with
moe.gate = \"separate\") for
`dyronet eval dyronet --bank RUN_DIR/bank.toml`. --resume RUN_DIR continues after the last
completed epoch with the same numbers.

Examples:
  dyronet train dyronet --config configs/dyronet/fixtures_nano.toml --out runs/dyronet-fix
  dyronet train dyronet --config configs/dyronet/fixtures_nano.toml --print-config
  dyronet train dyronet --resume runs/dyronet-fix";

#[derive(Debug, Args)]
pub struct TrainDyronetArgs {
    /// The DyRoNet training config (TOML). Not needed with --resume.
    #[arg(long, value_name = "CONFIG.toml", required_unless_present = "resume")]
    pub config: Option<PathBuf>,
    /// Run directory for a new run (must not hold a run already).
    #[arg(
        long,
        value_name = "RUN_DIR",
        required_unless_present_any = ["resume", "print_config"],
        conflicts_with = "resume"
    )]
    pub out: Option<PathBuf>,
    /// Continue the run in RUN_DIR after its last completed epoch.
    #[arg(long, value_name = "RUN_DIR")]
    pub resume: Option<PathBuf>,
    /// Print the fully resolved config (every default filled in, the text RUN_DIR/config.toml keeps)
    /// as TOML to stdout and exit without training.
    #[arg(long)]
    pub print_config: bool,
    /// Override the config's data root.
    #[arg(long, value_name = "ROOT")]
    pub root: Option<PathBuf>,
    /// Override train.max_iters_per_epoch (0 = the whole split).
    #[arg(long, value_name = "N")]
    pub max_iters_per_epoch: Option<usize>,
    // Training puts every network of the bank on this one device; the bank's per-branch
    // `device` fields are for inference.
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
}

/// Progress: one bar per epoch, over its iterations.
#[derive(Default)]
struct Cli {
    bar: Option<(usize, crate::progress::Bar)>,
}

impl DyronetObserver for Cli {
    fn message(&mut self, m: &str) {
        crate::progress::println(m);
    }
    fn iteration(&mut self, epoch: usize, phase: Phase, iter: usize, per_epoch: usize, loss: f64) {
        if self.bar.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let label = format!("epoch {epoch} ({})", phase.name());
            self.bar = Some((epoch, crate::progress::bar(per_epoch as u64, &label, "it")));
        }
        if let Some((_, b)) = &self.bar {
            b.set_message(format!("loss {loss:.4}"));
            b.set_position(iter as u64);
        }
    }
    fn epoch(&mut self, epoch: usize, phase: Phase, s: &serde_json::Value) {
        if let Some((_, b)) = self.bar.take() {
            b.finish();
        }
        eprintln!(
            "epoch {epoch} ({}): selection {}",
            phase.name(),
            s["selection"]
        );
        if let Some(t) = s.get("e2_targets") {
            eprintln!("  E² targets {t}");
        }
    }
}

pub fn run_train(a: &TrainDyronetArgs) -> anyhow::Result<()> {
    let (mut cfg, dir, resume) = match (&a.resume, &a.config, &a.out) {
        (Some(dir), _, _) => (
            DyronetConfig::read(&dir.join("config.toml"))
                .with_context(|| format!("{} is not a DyRoNet run directory", dir.display()))?,
            dir.clone(),
            true,
        ),
        (None, Some(c), out) if out.is_some() || a.print_config => (
            DyronetConfig::read(c)?,
            out.clone().unwrap_or_default(),
            false,
        ),
        _ => anyhow::bail!("give --config CONFIG.toml --out RUN_DIR, or --resume RUN_DIR"),
    };
    if let Some(r) = &a.root {
        cfg.data.root = r.clone();
    }
    if let Some(m) = a.max_iters_per_epoch {
        cfg.train.max_iters_per_epoch = m;
    }
    if a.print_config {
        print!("{}", cfg.to_toml());
        return Ok(());
    }
    let device = a.device.resolve()?;
    let s = train_on(&cfg, &dir, resume, None, device, &mut Cli::default())?;
    crate::results_png::draw(&dir)?;
    eprintln!(
        "done: {} epochs; latency table {:?} s; run directory {} (evaluate with --bank {}/bank.toml)",
        s.epochs,
        s.latency_s,
        dir.display(),
        dir.display()
    );
    Ok(())
}

pub const EVAL_HELP: &str = "\
Every branch runs once over the validation frames (through the dispatcher, each with its own
history); a strategy then picks a branch per frame (router: argmax of the speed router on ΔI;
fixed:K; random[:SEED]; mean-diff: the largest branch when E[ΔI] > 0, else the smallest; oracle:
the branch with the lowest detection loss on that frame, an upper bound) or, for moe, mixes every
branch's decoded output by the gate's softmax weights before NMS. Reported per strategy:
offline-proxy COCO stats, the share of frames per branch (overall and per motion_state), the mean
latency per frame including the decision (router / gate / mean difference), and the mean loss of
what ran (the oracle's criterion). The table follows the paper's Tab. \"inference time\".

Examples:
  dyronet eval dyronet --bank runs/dyronet/bank.toml --root data/synth --all --json table.json
  dyronet eval dyronet --bank configs/banks/fixtures_nano.toml --root data/synth --size 64x96 --strategy fixed:1";

#[derive(Debug, Args)]
pub struct EvalDyronetArgs {
    /// The bank file (e.g. RUN_DIR/bank.toml written by `dyronet train dyronet`).
    #[arg(long, value_name = "BANK.toml")]
    pub bank: PathBuf,
    /// Dataset root in the Argoverse-HD layout.
    #[arg(long, value_name = "ROOT")]
    pub root: PathBuf,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// router | fixed:K | random[:SEED] | moe | mean-diff | oracle (repeatable).
    #[arg(long, value_name = "S")]
    pub strategy: Vec<String>,
    /// Every strategy the bank supports (moe needs a gate).
    #[arg(long)]
    pub all: bool,
    /// Network input HxW (default: the training run's input when the bank sits in a run
    /// directory, else 320x512).
    #[arg(long, value_name = "HxW")]
    pub size: Option<String>,
    /// The MoE gate weights (default: moe_gate.safetensors next to the bank file, if present,
    /// else the bank's router, SPEC §2.3).
    #[arg(long, value_name = "FILE")]
    pub moe_gate: Option<PathBuf>,
    /// Evaluate the first N validation frames (0 = all).
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub frames: usize,
    /// Seed of the random strategy under --all.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// libtorch threads.
    #[arg(long, default_value_t = 1)]
    pub threads: i32,
    /// Write the report (table rows, selection, latencies) as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
    #[command(flatten)]
    pub precision: crate::precision::PrecisionArgs,
}

fn default_size(bank: &Path) -> (usize, usize) {
    let cfg = bank.parent().map(|d| d.join("config.toml"));
    cfg.and_then(|p| DyronetConfig::read(&p).ok())
        .map_or((320, 512), |c| (c.data.input[0], c.data.input[1]))
}

pub fn run_eval(a: &EvalDyronetArgs) -> anyhow::Result<()> {
    tch::set_num_threads(a.threads.max(1));
    let bank = a.device.load_bank(&a.bank)?;
    let bank = a.precision.prepare_bank(bank)?;
    let size = match &a.size {
        Some(s) => crate::detect::parse_size(s)?,
        None => default_size(&a.bank),
    };
    // The MoE gate: --moe-gate, else moe_gate.safetensors beside the bank, else the router.
    let beside = a
        .bank
        .parent()
        .is_some_and(|d| d.join("moe_gate.safetensors").is_file());
    let gate: Option<Gate> = if a.moe_gate.is_some() || beside || bank.router.is_some() {
        Some(crate::stream_run::load_gate(
            a.moe_gate.as_deref(),
            &a.bank,
            &bank,
        )?)
    } else {
        None
    };
    let names: Vec<String> = bank.branches.iter().map(|b| b.name.clone()).collect();
    let mut strategies: Vec<Strategy> = a
        .strategy
        .iter()
        .map(|s| Strategy::parse(s, &names))
        .collect::<Result<_, _>>()?;
    if a.all {
        for s in Strategy::all(bank.k(), bank.router.is_some(), gate.is_some(), a.seed) {
            if !strategies.contains(&s) {
                strategies.push(s);
            }
        }
    }
    if strategies.is_empty() {
        anyhow::bail!(
            "give --strategy S (router, fixed:K, random, moe, mean-diff, oracle) or --all"
        );
    }
    let limit = a.frames;
    let val = FrameSet::load(&a.root, &a.split, size, |_, i| limit == 0 || i < limit)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{} split {}", a.root.display(), a.split))?;
    let bar = crate::progress::bar(0, "eval dyronet", "frames");
    let report = evaluate_with_progress(&bank, &val, limit, &strategies, gate.as_ref(), &|d, t| {
        bar.set_length(t as u64);
        bar.set_position(d as u64);
    });
    bar.finish();
    let report = report?;
    println!(
        "{} frames at {}x{}; branch forward ms/frame: {}",
        report.frames,
        size.0,
        size.1,
        report
            .branches
            .iter()
            .zip(&report.branch_ms)
            .map(|(b, t)| format!("{b} {t:.2}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    if let (Some(r), Some(f)) = (report.router_ms, report.router_overhead) {
        println!(
            "router {r:.3} ms/frame = {:.2} % of the fastest branch",
            100.0 * f
        );
    }
    print!("{}", report.table());
    for r in &report.results {
        if let Some(m) = r.selection["by_motion_state"].as_object() {
            if !m.is_empty() && r.strategy != "moe" {
                println!(
                    "{} by motion_state: {}",
                    r.strategy,
                    serde_json::Value::Object(m.clone())
                );
            }
        }
    }
    if let Some(p) = &a.json {
        write_json(p, &serde_json::to_value(&report)?)?;
    }
    Ok(())
}
