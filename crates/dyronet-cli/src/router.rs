//! `dyronet router`: model banks (K branches + the speed router).

use std::path::PathBuf;

use clap::{Args, Subcommand};
use dyronet_device::device_name;
use dyronet_router::bank::scale_label;
use dyronet_router::router::ROUTER_SIZE;

#[derive(Debug, Subcommand)]
pub enum RouterCommand {
    /// Load a bank file and print its branches (family, scale, classes, history, parameters,
    /// LoRA) and the router layout. Every checkpoint is loaded, so this also checks the bank.
    #[command(after_long_help = "Example:
  dyronet router inspect examples/bank/bank.toml")]
    Inspect(InspectArgs),
}

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// Bank file (TOML): `[[branch]]` tables with family, scale, weights and optional
    /// `lora = { rank = 32, alpha = 2, weights = "..." }`, a `[router]` table (weights, input =
    /// diff|frame|concat, antialias, feed = paper|upstream, batch_rule) and optionally a
    /// bank-level upstream DyRoNet `checkpoint` / `lora_checkpoint`. Paths are relative to the file.
    #[arg(value_name = "BANK.toml")]
    pub bank: PathBuf,
    #[command(flatten)]
    pub device: crate::device::DeviceArg,
}

pub fn run(cmd: &RouterCommand) -> anyhow::Result<()> {
    let RouterCommand::Inspect(a) = cmd;
    let bank = a.device.load_bank(&a.bank)?;
    println!(
        "{}: {} branches, {} classes",
        a.bank.display(),
        bank.k(),
        bank.num_classes()
    );
    println!(
        "  {:<3} {:<24} {:<14} {:<10} {:>7} {:>12} {:<24} source",
        "#", "name", "family", "scale", "history", "params", "lora"
    );
    for (i, b) in bank.branches.iter().enumerate() {
        let s = b.detector.spec.scale;
        let lora = match &b.lora {
            Some(set) => format!(
                "r {} α {} (+{} params)",
                set.spec.rank,
                set.spec.alpha,
                set.num_params()
            ),
            None => "-".into(),
        };
        println!(
            "  {:<3} {:<24} {:<14} {:<10} {:>7} {:>12} {:<24} {}",
            i,
            b.name,
            b.detector.spec.family.name(),
            scale_label(s),
            b.history(),
            b.num_params() - b.lora_params(),
            lora,
            b.source
        );
        if !b.report.is_exact() {
            print!(
                "      not loaded (strict = false):\n{}",
                b.report.describe()
            );
        }
        if !b.ignored.is_empty() {
            println!(
                "      {} teacher key(s) ignored (backbone_t.*, head_t.*)",
                b.ignored.len()
            );
        }
    }
    let c = bank.router_config;
    println!(
        "router: input {} ({} channels) → resize {ROUTER_SIZE}×{ROUTER_SIZE}{} → conv 3×3 {}→8 → maxpool 4 → 4608 → linear → {} (softmax, argmax)",
        c.input.name(),
        c.input.channels(),
        if c.antialias { " (antialias)" } else { "" },
        c.input.channels(),
        c.k
    );
    println!(
        "  feed {}, batch rule {}",
        bank.feed.name(),
        bank.batch_rule.name()
    );
    let devices: Vec<String> = bank
        .branches
        .iter()
        .map(|b| device_name(b.detector.vs.device()))
        .collect();
    println!(
        "devices: router {}, branches {}",
        device_name(bank.home_device()),
        devices.join(", ")
    );
    match &bank.router {
        Some(r) => println!(
            "  weights: {} ({} params, keys speed_detector.extractor.0.*, speed_detector.head.0.*)",
            r.source,
            r.net.num_params()
        ),
        None => println!(
            "  weights: none (the router policy is unavailable; fixed, random, mean-diff work)"
        ),
    }
    Ok(())
}
