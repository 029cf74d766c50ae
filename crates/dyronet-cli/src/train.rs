//! `dyronet train detector`.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use dyronet_train::config::TrainConfig;
use dyronet_train::trainer::{train_on, EvalPoint, Observer, Progress};

#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// Train or fine-tune one detector (fully or with LoRA) with its family's streaming loss.
    #[command(after_long_help = DETECTOR_HELP)]
    Detector(DetectorArgs),
    /// DyRoNet: alternating router (E²) and branch (LoRA) epochs over a model bank, and the MoE
    /// gate baseline.
    #[command(after_long_help = crate::dyronet_cmd::TRAIN_HELP)]
    Dyronet(crate::dyronet_cmd::TrainDyronetArgs),
}

const DETECTOR_HELP: &str = "\
The recipe (TOML) names the model, the data and the schedule; see configs/train/*.toml. The run
directory receives config.toml (the resolved recipe), metrics.jsonl (loss components, lr,
throughput per iteration; offline-proxy AP at every evaluation), state.safetensors (the last
snapshot, written atomically), model.safetensors (the EMA weights as a plain state_dict, LoRA
merged: `dyronet detect --weights RUN/model.safetensors`) and, for LoRA runs, lora.safetensors
(adapters, biases and BatchNorm statistics in DyRoNet's LoRA-checkpoint layout). Logs people
already read: tensorboard/ (event files: every loss component, lr, throughput, the 12 COCO stats
at each evaluation; `tensorboard --logdir RUN/tensorboard`), results.csv (one row per evaluation)
and results.png (loss, AP and lr curves), redrawn at every evaluation.

An interrupted run (Ctrl-C, kill -9, power loss) continues from its last snapshot with --resume and
produces exactly the numbers the uninterrupted run would have produced. A NaN/Inf loss stops the
run with a message and leaves the last good snapshot in place.

Examples:
  dyronet data synth --out /tmp/synth --sequences 10 --frames 300 --size 320x512
  dyronet train detector --config configs/train/streamyolo_nano_synth.toml --out runs/nano
  dyronet train detector --config configs/train/streamyolo_nano_synth.toml --print-config
  dyronet train detector --resume runs/nano";

#[derive(Debug, Args)]
pub struct DetectorArgs {
    /// The recipe (TOML). Not needed with --resume (the run directory keeps its resolved recipe).
    #[arg(long, value_name = "RECIPE.toml", required_unless_present = "resume")]
    pub config: Option<PathBuf>,
    /// Run directory for a new run (must not hold a run already).
    #[arg(
        long,
        value_name = "RUN_DIR",
        required_unless_present_any = ["resume", "print_config"],
        conflicts_with = "resume"
    )]
    pub out: Option<PathBuf>,
    /// Continue the run in RUN_DIR from its last snapshot, bit for bit.
    #[arg(long, value_name = "RUN_DIR")]
    pub resume: Option<PathBuf>,
    /// Print the fully resolved recipe (every default filled in, the text RUN_DIR/config.toml keeps)
    /// as TOML to stdout and exit without training.
    #[arg(long)]
    pub print_config: bool,
    /// Override the recipe's data root (e.g. to train the same recipe on another copy of the set).
    #[arg(long, value_name = "ROOT")]
    pub root: Option<PathBuf>,
    /// Override the recipe's iteration cap (0 = the full schedule).
    #[arg(long, value_name = "N")]
    pub max_iters: Option<u64>,
    /// Print one line per N iterations when stderr is not a terminal.
    #[arg(long, default_value_t = 10, value_name = "N")]
    pub log_every: u64,
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
}

struct Cli {
    tty: bool,
    log_every: u64,
    /// The terminal bar (ETA, it/s), opened at the first iteration.
    bar: Option<crate::progress::Bar>,
}

impl Observer for Cli {
    fn iteration(&mut self, p: &Progress) {
        let l = &p.loss;
        let line = format!(
            "iter {}/{} ep {} lr {:.2e} loss {:.3} (iou {:.3} obj {:.3} cls {:.3} l1 {:.3}) fg {:.1} {:.1} img/s",
            p.iter, p.total_iters, p.epoch, p.lr, l.total, l.iou, l.obj, l.cls, l.l1, l.fg_per_gt, p.images_per_s
        );
        if self.tty {
            let bar = self.bar.get_or_insert_with(|| {
                let b = crate::progress::bar(p.total_iters, "train", "it");
                b.start_at(p.iter.saturating_sub(1));
                b
            });
            // The bar shows "iter i/n" itself.
            bar.set_message(line.splitn(3, ' ').nth(2).unwrap_or("").to_string());
            bar.set_position(p.iter);
        } else if !crate::progress::quiet()
            && (p.iter.is_multiple_of(self.log_every.max(1)) || p.iter == p.total_iters)
        {
            eprintln!("{line}");
        }
    }

    fn evaluation(&mut self, e: &EvalPoint) {
        crate::progress::println(format!(
            "eval @ iter {} (epoch {}, {:.1} min): offline-proxy AP {:.4}, AP50 {:.4}, AP75 {:.4}",
            e.iter,
            e.epoch,
            e.elapsed_s / 60.0,
            e.ap,
            e.ap50,
            e.ap75
        ));
    }

    fn message(&mut self, m: &str) {
        crate::progress::println(m);
    }
}

pub fn run(cmd: &TrainCommand) -> anyhow::Result<()> {
    let a = match cmd {
        TrainCommand::Detector(a) => a,
        TrainCommand::Dyronet(a) => return crate::dyronet_cmd::run_train(a),
    };
    let (mut cfg, dir, resume) = match (&a.resume, &a.config, &a.out) {
        (Some(dir), _, _) => {
            let p = dir.join("config.toml");
            let cfg = TrainConfig::read(&p)
                .map_err(anyhow::Error::msg)
                .with_context(|| format!("{} is not a run directory", dir.display()))?;
            (cfg, dir.clone(), true)
        }
        (None, Some(c), out) if out.is_some() || a.print_config => (
            TrainConfig::read(c).map_err(anyhow::Error::msg)?,
            out.clone().unwrap_or_default(),
            false,
        ),
        _ => anyhow::bail!("give --config RECIPE.toml --out RUN_DIR, or --resume RUN_DIR"),
    };
    if let Some(r) = &a.root {
        cfg.data.root = r.clone();
    }
    if let Some(m) = a.max_iters {
        cfg.optim.max_iters = m;
    }
    if a.print_config {
        print!("{}", cfg.to_toml());
        return Ok(());
    }
    // Before anything else asks libtorch about CUDA (the trainer seeds every generator).
    let device = a.device.resolve()?;
    let mut obs = Cli {
        tty: std::io::stderr().is_terminal(),
        log_every: a.log_every,
        bar: None,
    };
    let s = train_on(
        &cfg,
        &dir,
        resume,
        device,
        &mut crate::results_png::Redraw {
            inner: &mut obs,
            run_dir: dir.clone(),
        },
    )?;
    // results.png from the final results.csv (also redrawn at every evaluation).
    crate::results_png::draw(&dir)?;
    if let Some(b) = &obs.bar {
        b.finish();
    }
    eprintln!(
        "done: {} iterations; {} of {} parameters trained; run directory {}",
        s.iters,
        s.trainable_params,
        s.total_params,
        dir.display()
    );
    if let Some(e) = s.evals.last() {
        eprintln!("final offline-proxy AP {:.4}, AP50 {:.4}", e.ap, e.ap50);
    }
    Ok(())
}
