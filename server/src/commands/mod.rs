//! `prrd` subcommands that run engine work locally (no daemon): `experiment`, `env`, `bench`,
//! `plot`, and `eval` of a model folder. What asks a running daemon is prrctl's.
use clap::Subcommand;

use prr_engine::env::EnvSpec;

pub mod bench;
pub mod env;
pub mod eval;
pub mod experiment;
pub mod plot;

use bench::BenchCommand;

/// Engine subcommands of `prrd`.
#[derive(Debug, Subcommand)]
pub enum EngineCommand {
    /// Runs one of the paper's experiments: `prrd experiment fetch-the-key` (section 4.1) or
    /// `prrd experiment swimmer-gather` (section 4.2).
    Experiment(experiment::ExperimentArgs),
    /// Environment tools: `prrd env render fetch-the-key --keys 3 --seed 1`.
    #[command(subcommand)]
    Env(env::EnvCommand),
    /// Benchmarks: `prrd bench train` prints PPO training throughput, `prrd bench pendulum`
    /// continuous PPO's learning (remote games: `prrctl bench remote`).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Plays episodes of a model folder's task in-process and prints the mean return:
    /// `prrd eval --dir models/fetch-the-key/2 --task key2` (against a daemon: `prrctl eval`).
    Eval(eval::EvalArgs),
    /// Draws a PNG line chart from a CSV of series (`series,x,mean,spread`):
    /// `prrd plot --csv curves.csv --out curves.png --title T --x-label X --y-label Y`.
    Plot(plot::PlotArgs),
}

/// Runs an engine subcommand; the returned code is the process exit code.
pub fn run(cmd: EngineCommand) -> anyhow::Result<i32> {
    match cmd {
        EngineCommand::Experiment(a) => experiment::run(a),
        EngineCommand::Env(cmd) => env::run(cmd),
        EngineCommand::Bench(BenchCommand::Train(a)) => bench::train(a),
        EngineCommand::Bench(BenchCommand::Pendulum(a)) => bench::pendulum(a),
        EngineCommand::Eval(a) => eval::run(a),
        EngineCommand::Plot(a) => plot::run(a),
    }
}

/// An environment from its id and `name=value` parameters, checked.
pub fn env_spec(id: &str, params: &[String]) -> anyhow::Result<EnvSpec> {
    let spec = EnvSpec::new(id).with_params("--param", params)?;
    spec.make()?;
    Ok(spec)
}
