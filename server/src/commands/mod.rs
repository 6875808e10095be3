//! `prrd` subcommands that run engine work locally (no daemon): `experiment`, `env`, `bench`,
//! `plot`, and `eval` (which asks a daemon through `prr_client`, or runs in-process).
use anyhow::Context;
use clap::Subcommand;

use prr_engine::env::EnvSpec;

pub mod bench;
pub mod bench_remote;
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
    /// Benchmarks: `prrd bench train` prints PPO training throughput, `prrd bench remote` the
    /// same with remote games.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Plays episodes of an environment with a served task's actions (GetAction over gRPC) and
    /// prints the mean return: `prrd eval --model fetch-the-key --task key3 --param keys=3`.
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
        EngineCommand::Bench(BenchCommand::Remote(a)) => bench_remote::remote(a),
        EngineCommand::Bench(BenchCommand::Pendulum(a)) => bench::pendulum(a),
        EngineCommand::Eval(a) => eval::run(a),
        EngineCommand::Plot(a) => plot::run(a),
    }
}

/// An environment from its id and `name=value` parameters, checked.
pub fn env_spec(id: &str, params: &[String]) -> anyhow::Result<EnvSpec> {
    let mut spec = EnvSpec::new(id);
    for p in params {
        let (k, v) = p.split_once('=').with_context(|| format!("--param {p}: expected NAME=VALUE"))?;
        spec = spec.with(k, v);
    }
    spec.make()?;
    Ok(spec)
}
