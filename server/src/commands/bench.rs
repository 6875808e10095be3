//! `prrd bench train`: PPO training throughput; `prrd bench pendulum`: continuous PPO's learning.
//! (Remote games' throughput against a daemon is `prrctl bench remote`.)
use std::path::PathBuf;

use clap::{Args, Subcommand};

use prr_engine::artifact;
use prr_engine::bench;
use prr_engine::ppo::Budget;
use prr_engine::runner;

/// `prrd bench ...`.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// PPO training throughput on CartPole (CleanRL's batch shape and a wide one) and FetchTheKey key=3.
    Train(BenchTrainArgs),
    /// Continuous PPO on the engine's Pendulum-v1 with the continuous defaults, over seeds: the
    /// last-100-episode mean return of each and their mean and spread.
    Pendulum(BenchPendulumArgs),
}

/// Arguments of `prrd bench pendulum`.
#[derive(Debug, Args)]
pub struct BenchPendulumArgs {
    /// Environment steps per seed.
    #[arg(long, default_value_t = 200_000)]
    pub steps: u64,
    /// Seeds 1..=N.
    #[arg(long, default_value_t = 5)]
    pub seeds: u64,
    /// Without observation normalisation and reward scaling (to see what they do).
    #[arg(long)]
    pub no_normalisation: bool,
}

/// `prrd bench pendulum`.
pub fn pendulum(a: BenchPendulumArgs) -> anyhow::Result<i32> {
    let task = bench::pendulum_task();
    let mut cfg = prr_engine::ppo::PpoConfig::continuous();
    if a.no_normalisation {
        (cfg.normalize_observations, cfg.scale_rewards) = (Some(false), Some(false));
    }
    let mut finals = Vec::new();
    for seed in 1..=a.seeds {
        let t = bench::time_training(&task, &cfg, Budget::Steps(a.steps), seed)?;
        let last = prr_engine::ppo::recent_mean(&t.episodes, 100);
        println!(
            "pendulum seed {seed}: last-100-episode mean return {last:.1} after {} steps ({:.1} s)",
            t.steps, t.seconds
        );
        finals.push(f64::from(last));
    }
    let n = finals.len().max(1) as f64;
    let mean = finals.iter().sum::<f64>() / n;
    let sd = (finals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
    let (lo, hi) = finals.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| (l.min(*x), h.max(*x)));
    println!("pendulum {} seeds: mean {mean:.1}, sd {sd:.1}, min {lo:.1}, max {hi:.1}", finals.len());
    Ok(0)
}

/// Arguments of `prrd bench train`.
#[derive(Debug, Args)]
pub struct BenchTrainArgs {
    /// Environment steps per throughput run.
    #[arg(long, default_value_t = 100_000)]
    pub steps: u64,
    /// Also run CartPole to a 475 moving mean in 3 seeds (CleanRL's 500k-step schedule).
    #[arg(long)]
    pub convergence: bool,
    /// Model to transfer from for the FetchTheKey key=3 figure.
    #[arg(long, default_value = "models/fetch-the-key/1")]
    pub model: PathBuf,
}

/// `prrd bench train`.
pub fn train(a: BenchTrainArgs) -> anyhow::Result<i32> {
    let cart = bench::cartpole_task();
    let narrow = bench::cleanrl_cartpole();
    let t = bench::time_training(&cart, &narrow, Budget::Steps(a.steps), 1)?;
    println!(
        "cartpole  ppo  4 envs x 128 steps, 4 epochs x 4 minibatches: {:>9.0} env steps/s ({} steps in {:.2} s)",
        t.steps_per_sec(),
        t.steps,
        t.seconds
    );
    let wide = prr_engine::ppo::PpoConfig { num_envs: 64, ..narrow.clone() };
    let t = bench::time_training(&cart, &wide, Budget::Steps(a.steps.max(64 * 128)), 1)?;
    println!(
        "cartpole  ppo 64 envs x 128 steps, 4 epochs x 4 minibatches: {:>9.0} env steps/s ({} steps in {:.2} s)",
        t.steps_per_sec(),
        t.steps,
        t.seconds
    );
    // The row layout: the shipped model version 1 was trained on it.
    let key3 = runner::key_task(3, prr_engine::env::fetch_the_key::Layout::Row);
    let cfg = prr_engine::ppo::PpoConfig::default();
    let t = bench::time_training(&key3, &cfg, Budget::Steps(a.steps), 1)?;
    println!(
        "fetch-the-key key=3 ppo from scratch, 8 envs x 128 steps:     {:>9.0} env steps/s ({} steps in {:.2} s)",
        t.steps_per_sec(),
        t.steps,
        t.seconds
    );
    match artifact::load(&a.model) {
        Ok(model) => {
            let t = bench::time_transfer(&model.stack, &key3, &cfg, Budget::Steps(a.steps), 1)?;
            println!(
                "fetch-the-key key=3 prr residual transfer ({} frozen modules): {:>9.0} env steps/s ({} steps in {:.2} s)",
                model.stack.modules.len(),
                t.steps_per_sec(),
                t.steps,
                t.seconds
            );
        }
        Err(e) => println!("fetch-the-key key=3 prr residual transfer: skipped ({e})"),
    }
    if a.convergence {
        for seed in 1..=3 {
            let t = bench::time_training(&cart, &narrow, Budget::Steps(500_000), seed)?;
            let reached = bench::steps_to_mean(&t.episodes, 475.0);
            println!(
                "cartpole convergence seed {seed}: 100-episode mean reached 475 at {} env steps",
                reached.map_or("never (within 500k)".to_string(), |s| s.to_string())
            );
        }
    }
    Ok(0)
}
