//! `prrd` subcommands that run engine work locally (no daemon): `experiment`, `env`, `bench`.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;

use prr_engine::artifact::{self, Model, Provenance};
use prr_engine::bench;
use prr_engine::env::{EnvSpec, Rng};
use prr_engine::ppo::Budget;
use prr_engine::runner::{self, Protocol};

/// Engine subcommands of `prrd`.
#[derive(Debug, Subcommand)]
pub enum EngineCommand {
    /// Runs the paper's FetchTheKey experiment (section 4.1): `prrd experiment fetch-the-key`.
    Experiment(ExperimentArgs),
    /// Environment tools: `prrd env render fetch-the-key --keys 3 --seed 1`.
    #[command(subcommand)]
    Env(EnvCommand),
    /// Benchmarks: `prrd bench train` prints PPO training throughput.
    #[command(subcommand)]
    Bench(BenchCommand),
}

/// Arguments of `prrd experiment`.
#[derive(Debug, Args)]
pub struct ExperimentArgs {
    /// The experiment: `fetch-the-key`.
    pub name: String,
    /// Number of seeds (0..seeds).
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Multiplies every episode budget (1.0 = the paper's; 0.05 for a smoke run).
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Output folder for CSVs, plots and the summary.
    #[arg(long, default_value = "runs/fetch-the-key")]
    pub out: PathBuf,
    /// Also save seed 0's acquired stack (tasks key1, key2) as a model under this models folder.
    #[arg(long)]
    pub save_model: Option<PathBuf>,
    /// Version number for `--save-model`.
    #[arg(long, default_value_t = 1)]
    pub model_version: u32,
    /// Worker threads (default: the number of cores).
    #[arg(long)]
    pub workers: Option<usize>,
    /// PPO hyperparameter overrides as JSON, e.g. '{"weight_lr_scale": 10}' (names as in PpoConfig).
    #[arg(long, value_name = "JSON")]
    pub ppo: Option<String>,
}

/// `prrd env ...`.
#[derive(Debug, Subcommand)]
pub enum EnvCommand {
    /// Prints an environment's map after a reset, as ASCII.
    Render {
        /// Environment id: `fetch-the-key` or `cartpole`.
        id: String,
        /// Number of keys (FetchTheKey).
        #[arg(long)]
        keys: Option<usize>,
        /// Further parameters, `name=value`.
        #[arg(long = "param", value_name = "NAME=VALUE")]
        params: Vec<String>,
        /// Reset seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

/// `prrd bench ...`.
#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// PPO training throughput on CartPole (CleanRL's batch shape and a wide one) and FetchTheKey key=3.
    Train(BenchTrainArgs),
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

/// Runs an engine subcommand; the returned code is the process exit code.
pub fn run(cmd: EngineCommand) -> anyhow::Result<i32> {
    match cmd {
        EngineCommand::Experiment(a) => experiment(a),
        EngineCommand::Env(EnvCommand::Render { id, keys, params, seed }) => {
            let mut spec = EnvSpec::new(&id);
            if let Some(k) = keys {
                spec = spec.with("keys", k);
            }
            for p in params {
                let (k, v) = p.split_once('=').with_context(|| format!("--param {p}: expected NAME=VALUE"))?;
                spec = spec.with(k, v);
            }
            let mut env = spec.make()?;
            let mut obs = vec![0.0; env.observation_size()];
            env.reset(&mut Rng::seed_from_u64(seed), &mut obs);
            println!("{}", env.render());
            Ok(0)
        }
        EngineCommand::Bench(BenchCommand::Train(a)) => bench_train(a),
    }
}

fn experiment(a: ExperimentArgs) -> anyhow::Result<i32> {
    if a.name != "fetch-the-key" {
        bail!("unknown experiment `{}`; known: fetch-the-key", a.name);
    }
    let mut p = Protocol::paper(a.seeds, a.scale)?;
    if let Some(w) = a.workers {
        p.workers = w.max(1);
    }
    if let Some(json) = &a.ppo {
        let mut v = serde_json::to_value(&p.ppo)?;
        let overrides: serde_json::Value = serde_json::from_str(json).context("--ppo: not JSON")?;
        let (Some(base), Some(over)) = (v.as_object_mut(), overrides.as_object()) else {
            bail!("--ppo: expected a JSON object");
        };
        for (k, x) in over {
            base.insert(k.clone(), x.clone());
        }
        p.ppo = serde_json::from_value(v).context("--ppo")?;
        p.ppo.validate()?;
    }
    let total = p.seeds * p.episodes_per_seed();
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} episodes, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    eprintln!(
        "FetchTheKey: {} seeds x {} episodes on {} workers -> {}",
        p.seeds,
        p.episodes_per_seed(),
        p.workers,
        a.out.display()
    );
    let t0 = Instant::now();
    let results = runner::run_all(&p, &|n| bar.inc(n))?;
    bar.finish();
    let wall = t0.elapsed().as_secs_f64();
    let files = runner::write_report(&p, &results, &a.out, wall)?;
    println!("{}", runner::summary_markdown(&p, &results, wall));
    for f in files {
        println!("wrote {}", f.display());
    }
    if let (Some(root), Some(first)) = (a.save_model, results.first()) {
        let model = Model {
            name: "fetch-the-key".into(),
            version: a.model_version,
            stack: first.stack.clone(),
            provenance: Provenance {
                environments: runner::acquisition_phases(&p)
                    .iter()
                    .flat_map(|ph| ph.tasks.iter().map(|t| (t.name.clone(), t.env.clone())))
                    .collect(),
                episodes: [("L0", p.l0_episodes), ("L1.1", p.l11_episodes), ("L1.2", p.l12_episodes)]
                    .into_iter()
                    .map(|(k, v)| (k.to_string(), v))
                    .collect(),
                seeds: vec![first.seed],
                hyperparameters: serde_json::to_value(&p.ppo)?,
                git_revision: artifact::git_revision(),
                created_unix: std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_secs()),
                notes: format!(
                    "prrd experiment fetch-the-key --seeds {} --scale {}: acquisition of seed {} (Algorithm 2, masks m0=[1,1], m11=[1,0], m12=[0,1])",
                    a.seeds, a.scale, first.seed
                ),
            },
        };
        let dir = artifact::save(&model, &root)?;
        println!("saved model {}", dir.display());
    }
    Ok(0)
}

fn bench_train(a: BenchTrainArgs) -> anyhow::Result<i32> {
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
    let key3 = runner::key_task(3);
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
