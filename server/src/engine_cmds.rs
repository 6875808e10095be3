//! `prrd` subcommands that run engine work locally (no daemon): `experiment`, `env`, `bench`.
use clap::Subcommand;

/// Engine subcommands of `prrd`.
#[derive(Debug, Subcommand)]
pub enum EngineCommand {
    /// Runs the paper's experiments (e.g. `prrd experiment fetch-the-key`).
    Experiment {
        /// Which experiment.
        name: String,
    },
}

/// Runs an engine subcommand; the returned code is the process exit code.
pub fn run(cmd: EngineCommand) -> anyhow::Result<i32> {
    match cmd {
        EngineCommand::Experiment { name } => anyhow::bail!("experiment {name}: not written yet"),
    }
}
