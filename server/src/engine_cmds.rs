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
    /// Plays episodes of an environment with a served task's actions (GetAction over gRPC) and
    /// prints the mean return: `prrd eval --model fetch-the-key --task key3 --param keys=3`.
    Eval(EvalArgs),
}

/// Arguments of `prrd eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The daemon's address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub addr: String,
    /// The served model.
    #[arg(long)]
    pub model: String,
    /// Its version; 0 means latest.
    #[arg(long, default_value_t = 0)]
    pub version: u32,
    /// The task.
    #[arg(long)]
    pub task: String,
    /// The environment.
    #[arg(long, default_value = "fetch-the-key")]
    pub env: String,
    /// Environment parameters, `name=value`; repeatable.
    #[arg(long = "param", value_name = "NAME=VALUE")]
    pub params: Vec<String>,
    /// Episodes to play.
    #[arg(long, default_value_t = 100)]
    pub episodes: u64,
    /// Seed of the environments' resets (and of sampled actions).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Samples actions instead of taking the most likely one.
    #[arg(long)]
    pub sample: bool,
    /// Evaluates this model folder (`<models>/<name>/<version>`) in-process with the engine's
    /// plain-Rust forward pass instead of asking a daemon.
    #[arg(long, value_name = "DIR")]
    pub dir: Option<PathBuf>,
    /// Bearer token, if the daemon's Policy service needs one.
    #[arg(long, env = "PRRD_EVAL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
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
        EngineCommand::Env(EnvCommand::Render { id, keys, mut params, seed }) => {
            if let Some(k) = keys {
                params.insert(0, format!("keys={k}"));
            }
            let mut env = env_spec(&id, &params)?.make()?;
            let mut obs = vec![0.0; env.observation_size()];
            env.reset(&mut Rng::seed_from_u64(seed), &mut obs);
            println!("{}", env.render());
            Ok(0)
        }
        EngineCommand::Bench(BenchCommand::Train(a)) => bench_train(a),
        EngineCommand::Eval(a) => eval(a),
    }
}

fn env_spec(id: &str, params: &[String]) -> anyhow::Result<EnvSpec> {
    let mut spec = EnvSpec::new(id);
    for p in params {
        let (k, v) = p.split_once('=').with_context(|| format!("--param {p}: expected NAME=VALUE"))?;
        spec = spec.with(k, v);
    }
    spec.make()?;
    Ok(spec)
}

fn eval(a: EvalArgs) -> anyhow::Result<i32> {
    use prr_engine::space::Action;
    use prr_engine::stack::Distribution;
    use prr_proto::v1 as pb;
    let spec = env_spec(&a.env, &a.params)?;
    anyhow::ensure!(a.episodes >= 1, "--episodes must be at least 1");
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let (returns, source) = match &a.dir {
        // In-process, with the engine's plain-Rust forward pass.
        Some(dir) => {
            let model = artifact::load(dir)?;
            let task = model.stack.task(&a.task)?.clone();
            let mut rng = Rng::seed_from_u64(a.seed ^ 0x5EED);
            let returns = runtime.block_on(play(&spec, &a, async |obs: &[f32], _| {
                let out = model.stack.forward(&a.task, obs, 1)?;
                let dist = match &task.log_std {
                    Some(ls) => Distribution::Gaussian { mean: &out, log_std: ls },
                    None => Distribution::Categorical { logits: &out },
                };
                Ok(if a.sample { dist.sample(&mut rng) } else { dist.mode() })
            }))?;
            (returns, format!("{} (in-process)", dir.display()))
        }
        // Served: one GetAction per step.
        None => {
            let addr = if a.addr.contains("://") { a.addr.clone() } else { format!("http://{}", a.addr) };
            let channel = runtime
                .block_on(tonic::transport::Endpoint::from_shared(addr.clone())?.connect())
                .with_context(|| format!("connecting to {addr}"))?;
            let mut policy = prr_proto::v1::policy_client::PolicyClient::new(channel);
            let mut version = 0;
            let returns = runtime.block_on(play(&spec, &a, async |obs: &[f32], step_seed| {
                let mut req = tonic::Request::new(pb::GetActionRequest {
                    model: a.model.clone(),
                    version: a.version,
                    task: a.task.clone(),
                    observation: obs.to_vec(),
                    greedy: !a.sample,
                    seed: a.sample.then_some(step_seed),
                    include_distribution: false,
                });
                if let Some(t) = &a.token {
                    req.metadata_mut().insert("authorization", format!("Bearer {t}").parse()?);
                }
                let r = policy
                    .get_action(req)
                    .await
                    .map_err(|s| anyhow::anyhow!("GetAction: {} ({:?})", s.message(), s.code()))?
                    .into_inner();
                version = r.version;
                match r.action.and_then(|x| x.kind) {
                    Some(pb::action::Kind::Discrete(i)) => Ok(Action::Discrete(i as usize)),
                    Some(pb::action::Kind::Continuous(c)) => Ok(Action::Continuous(c.values)),
                    None => bail!("GetAction returned no action"),
                }
            }))?;
            (returns, format!("{} v{version} at {addr}", a.model))
        }
    };
    let (mean, std) = runner::mean_std(&returns);
    let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "{source} task {} on {} {:?}: {} {} episodes, mean return {mean:.3} ± {std:.3} (min {min:.3})",
        a.task,
        spec.id,
        spec.params,
        a.episodes,
        if a.sample { "sampled" } else { "greedy" }
    );
    Ok(0)
}

/// Plays `a.episodes` episodes of `spec` (resets seeded with `a.seed`), asking `act` for each
/// step's action given the observation and a seed for that step; returns the episodes' returns.
async fn play(
    spec: &EnvSpec,
    a: &EvalArgs,
    mut act: impl AsyncFnMut(&[f32], u64) -> anyhow::Result<prr_engine::space::Action>,
) -> anyhow::Result<Vec<f64>> {
    let mut env = spec.make()?;
    let mut rng = Rng::seed_from_u64(a.seed);
    let mut obs = vec![0.0f32; env.observation_size()];
    let mut returns = Vec::new();
    for episode in 0..a.episodes {
        env.reset(&mut rng, &mut obs);
        let mut ret = 0.0f32;
        for step in 0u64.. {
            // A distinct seed per step: one seed for every step would draw the same number.
            let step_seed = prr_engine::algo::phase_seed(a.seed, episode.wrapping_mul(1 << 20).wrapping_add(step));
            let action = act(&obs, step_seed).await?;
            let s = env.step(&action, &mut rng, &mut obs);
            ret += s.reward;
            if s.terminated || s.truncated {
                break;
            }
        }
        returns.push(f64::from(ret));
    }
    Ok(returns)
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
