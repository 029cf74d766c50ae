//! `dyronet data synth` and `dyronet data preview`.

use std::path::PathBuf;

use clap::Args;

#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output root (gets Argoverse-HD/annotations/ and Argoverse-1.1/tracking/).
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Args)]
pub struct PreviewArgs {
    /// Dataset root.
    #[arg(long)]
    pub root: PathBuf,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run_synth(_a: &SynthArgs) -> anyhow::Result<()> {
    anyhow::bail!("dyronet data synth is not built yet")
}

pub fn run_preview(_a: &PreviewArgs) -> anyhow::Result<()> {
    anyhow::bail!("dyronet data preview is not built yet")
}
