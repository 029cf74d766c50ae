//! `dyronet data check | synth | preview`.

use clap::Subcommand;

use crate::data_synth;

#[derive(Debug, Subcommand)]
pub enum DataCommand {
    /// Generate the synthetic driving world in the Argoverse-HD layout.
    Synth(data_synth::SynthArgs),
    /// Tile a few frames of one sequence with their boxes and metadata into a PNG.
    Preview(data_synth::PreviewArgs),
}

pub fn run(cmd: DataCommand) -> anyhow::Result<()> {
    match cmd {
        DataCommand::Synth(a) => data_synth::run_synth(&a),
        DataCommand::Preview(a) => data_synth::run_preview(&a),
    }
}
