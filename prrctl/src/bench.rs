//! `prrctl bench`: closed-loop load on a running daemon. `concurrency` workers each keep one call
//! in flight over `connections` HTTP/2 connections. Two kinds of calls are measured in the same
//! run: the action calls, and a bare `grpc.health.v1.Health/Check` (the floor: a gRPC round trip
//! with no work). They alternate in short slices, so that both see the same machine: on shared
//! cores the floor itself moves by a factor of two from one second to the next. A warm-up comes
//! first and is not counted. A benchmark, not a test: it asserts nothing. With several replicas
//! (`--addr a,b,c` or `dns:///`) each connection is a balanced channel over all of them, and the
//! report counts the action calls retried on another replica and the streams re-opened.
use std::collections::BTreeMap;
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::{Args, Subcommand};
use prr_proto::v1 as pb;
use prr_proto::v1::models_client::ModelsClient;
use prr_proto::v1::training_client::TrainingClient;
use rand::{Rng as _, SeedableRng};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

use crate::{AuthedChannel, Remote, status_error};

/// Options of `prrctl bench`.
#[derive(Debug, Clone, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct BenchArgs {
    /// Another benchmark instead of serving's.
    #[command(subcommand)]
    pub what: Option<BenchCommand>,
    /// Calls kept in flight at once (one per worker).
    #[arg(long, default_value_t = 1)]
    pub concurrency: usize,
    /// Seconds measured per kind of call (after the warm-up): the run takes twice this.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Seconds of one slice; action and health slices alternate.
    #[arg(long, default_value_t = 0.5)]
    pub slice: f64,
    /// Uses GetActions with this many observations per call instead of GetAction.
    #[arg(long, conflicts_with = "stream")]
    pub batch: Option<usize>,
    /// Uses StreamActions: one stream per worker, one request in flight on each.
    #[arg(long)]
    pub stream: bool,
    /// The model; the first served one when absent.
    #[arg(long)]
    pub model: Option<String>,
    /// The task; the model's first when absent.
    #[arg(long)]
    pub task: Option<String>,
    /// HTTP/2 connections shared by the workers [default: min(concurrency, 4)].
    #[arg(long)]
    pub connections: Option<usize>,
    /// Seconds of warm-up (action calls), not counted.
    #[arg(long, default_value_t = 1.0)]
    pub warmup: f64,
    /// Greedy actions instead of samples.
    #[arg(long)]
    pub greedy: bool,
    /// After the idle measurement, submits a TRANSFER_RESIDUAL job of this new task on the bench
    /// model, measures again while it trains, then cancels it: serving latency with and without
    /// a job, in one run. Needs the admin token.
    #[arg(long, value_name = "TASK")]
    pub job_task: Option<String>,
    /// The job's environment.
    #[arg(long, default_value = "fetch-the-key", requires = "job_task")]
    pub job_env: String,
    /// The job's environment parameters, `name=value`; repeatable.
    #[arg(long = "job-param", value_name = "NAME=VALUE", requires = "job_task")]
    pub job_params: Vec<String>,
    /// The job's episode budget (large: it is cancelled when the measurement ends).
    #[arg(long, default_value_t = 1_000_000, requires = "job_task")]
    pub job_episodes: u64,
    /// With `--job-env remote` (and `--job-param name=NAME`): the engine's environment that this
    /// process attaches as the job's game (`fetch-the-key`, `cartpole`), over the same address
    /// and token, so that serving is measured while a remote job trains.
    #[arg(long, value_name = "ENV", requires = "job_task")]
    pub job_game: Option<String>,
    /// The game's environment parameters, `name=value`; repeatable.
    #[arg(long = "job-game-param", value_name = "NAME=VALUE", requires = "job_game")]
    pub job_game_params: Vec<String>,
    /// Instances of the game.
    #[arg(long, default_value_t = 8, requires = "job_game")]
    pub job_game_instances: usize,
}

/// `prrctl bench <what>`.
#[derive(Debug, Clone, Subcommand)]
pub enum BenchCommand {
    /// PPO training throughput on CartPole stepped by remote games (this process's, over gRPC)
    /// next to the same training in this process (feature `builtin-envs`).
    Remote(BenchRemoteArgs),
}

/// Options of `prrctl bench remote`.
#[derive(Debug, Clone, Args)]
pub struct BenchRemoteArgs {
    /// Episodes of each remote run (CartPole episodes lengthen as the policy learns).
    #[arg(long, default_value_t = 1000)]
    pub episodes: u64,
    /// Environment steps of each in-process run.
    #[arg(long, default_value_t = 100_000)]
    pub steps: u64,
}

/// What the action phase calls.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Load {
    Health,
    Unary,
    Batch(usize),
    Stream,
}

impl Load {
    fn name(self) -> String {
        match self {
            Load::Health => "Health/Check".into(),
            Load::Unary => "GetAction".into(),
            Load::Batch(b) => format!("GetActions x{b}"),
            Load::Stream => "StreamActions".into(),
        }
    }
    fn actions_per_call(self) -> u64 {
        match self {
            Load::Health => 0,
            Load::Unary | Load::Stream => 1,
            Load::Batch(b) => b as u64,
        }
    }
}

/// The figures of one phase.
#[derive(Clone, Debug, Default)]
pub struct Phase {
    /// What was called.
    pub name: String,
    /// Successful calls counted.
    pub calls: u64,
    /// Actions received.
    pub actions: u64,
    /// Failed calls by status code.
    pub errors: BTreeMap<String, u64>,
    /// Seconds measured.
    pub seconds: f64,
    /// Latency percentiles of successful calls, in microseconds: p50, p90, p99, max.
    pub latency_us: [f64; 4],
}

impl Phase {
    /// Successful calls per second.
    pub fn calls_per_sec(&self) -> f64 {
        self.calls as f64 / self.seconds.max(1e-9)
    }
    /// Actions per second.
    pub fn actions_per_sec(&self) -> f64 {
        self.actions as f64 / self.seconds.max(1e-9)
    }
    /// One line of the text report (the header is written by [`run`]).
    fn write_row(&self, out: &mut dyn Write) -> std::io::Result<()> {
        let errors = if self.errors.is_empty() { "0".to_string() } else { format!("{:?}", self.errors) };
        let actions = if self.actions == 0 { "-".to_string() } else { format!("{:.0}", self.actions_per_sec()) };
        let [p50, p90, p99, max] = self.latency_us;
        writeln!(
            out,
            "{:<18} {:>9} {:>11.0} {:>12} {p50:>9.1} {p90:>9.1} {p99:>9.1} {max:>9.1}  {errors}",
            self.name,
            self.calls,
            self.calls_per_sec(),
            actions
        )
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "name": self.name, "calls": self.calls, "actions": self.actions, "errors": self.errors,
            "seconds": self.seconds, "calls_per_sec": self.calls_per_sec(), "actions_per_sec": self.actions_per_sec(),
            "p50_us": self.latency_us[0], "p90_us": self.latency_us[1], "p99_us": self.latency_us[2],
            "max_us": self.latency_us[3],
        })
    }
}

#[derive(Default)]
struct Tally {
    latencies: Vec<u64>,
    errors: BTreeMap<String, u64>,
}

/// Everything a worker needs.
#[derive(Clone)]
struct Target {
    channels: Vec<AuthedChannel>,
    /// The retries of every worker's calls.
    counters: std::sync::Arc<prr_client::Counters>,
    model: String,
    task: String,
    observations: std::sync::Arc<Vec<Vec<f32>>>,
    greedy: bool,
}

/// Runs the serving benchmark and prints its report (`bench remote` is [`crate::run`]'s).
pub async fn run(remote: &Remote, as_json: bool, args: BenchArgs, out: &mut dyn Write) -> anyhow::Result<i32> {
    // Before anything is submitted: a job with no game would wait for one.
    #[cfg(not(feature = "builtin-envs"))]
    if args.job_game.is_some() {
        return Err(crate::needs_builtin_envs("bench --job-game"));
    }
    anyhow::ensure!(args.concurrency >= 1, "--concurrency must be at least 1");
    anyhow::ensure!(args.duration > 0.0 && args.warmup >= 0.0, "--duration must be positive, --warmup >= 0");
    let load = match (args.batch, args.stream) {
        (Some(0), _) => anyhow::bail!("--batch must be at least 1"),
        (Some(b), _) => Load::Batch(b),
        (None, true) => Load::Stream,
        (None, false) => Load::Unary,
    };
    if args.job_task.is_some() {
        remote.require_one("prrctl bench --job-task")?;
    }
    let (target, version) = target(remote, &args).await?;
    let (floor, main) = measure(&target, load, &args).await?;
    let with_job = match &args.job_task {
        Some(task) => Some(measure_with_job(remote, &target, load, &args, task).await?),
        None => None,
    };
    let report = Report { addr: &remote.addr, target: &target, version, args: &args, floor, main, with_job };
    if as_json {
        report.write_json(out)?
    } else {
        report.write_text(out)?
    }
    Ok(0)
}

/// Connects and picks the model (the first served, unless `--model`), its task (the first,
/// unless `--task`) and random observations of its size; returns them and the model's version.
async fn target(remote: &Remote, args: &BenchArgs) -> anyhow::Result<(Target, u32)> {
    let n_conn = args.connections.unwrap_or(args.concurrency.min(4)).max(1);
    let mut channels = Vec::with_capacity(n_conn);
    for _ in 0..n_conn {
        channels.push(remote.connect().await?);
    }
    let mut models = ModelsClient::new(channels[0].clone());
    let model = match &args.model {
        Some(m) => m.clone(),
        None => {
            let list = models.list_models(pb::ListModelsRequest {}).await.map_err(|s| status_error("ListModels", s))?;
            list.into_inner().models.first().map(|m| m.name.clone()).context("the daemon serves no model")?
        }
    };
    let manifest = models
        .get_model(pb::GetModelRequest { name: model.clone(), version: 0 })
        .await
        .map_err(|s| status_error("GetModel", s))?
        .into_inner();
    let task = match &args.task {
        Some(t) => t.clone(),
        None => manifest.tasks.first().map(|t| t.name.clone()).context("the model has no task")?,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let rows = args.batch.unwrap_or(1);
    let observations: Vec<Vec<f32>> = (0..64)
        .map(|_| (0..rows * manifest.observation_size as usize).map(|_| rng.random_range(-1.0f32..1.0)).collect())
        .collect();
    let target = Target {
        channels,
        counters: Default::default(),
        model,
        task,
        observations: std::sync::Arc::new(observations),
        greedy: args.greedy,
    };
    Ok((target, manifest.version))
}

/// What a bench run measured, for its report.
struct Report<'a> {
    addr: &'a str,
    target: &'a Target,
    version: u32,
    args: &'a BenchArgs,
    /// The health-check floor and the load, idle.
    floor: Phase,
    main: Phase,
    /// The same with a job training, and the job's id.
    with_job: Option<(Phase, Phase, String)>,
}

impl Report<'_> {
    fn ratio(&self) -> f64 {
        self.main.latency_us[0] / self.floor.latency_us[0].max(1e-9)
    }

    fn write_json(&self, out: &mut dyn Write) -> anyhow::Result<()> {
        let (target, args) = (self.target, self.args);
        let mut v = serde_json::json!({
            "addr": self.addr, "model": target.model, "version": self.version, "task": target.task,
            "concurrency": args.concurrency, "connections": target.channels.len(),
            "floor": self.floor.json(), "load": self.main.json(), "p50_ratio": self.ratio(),
            "retries": target.counters.retries(), "stream_reopens": target.counters.reopens(),
        });
        if let Some((f, m, job)) = &self.with_job {
            v["with_job"] = serde_json::json!({
                "job": job, "floor": f.json(), "load": m.json(),
                "p99_ratio": p99_ratio(&self.main, m),
            });
        }
        writeln!(out, "{}", serde_json::to_string_pretty(&v)?)?;
        Ok(())
    }

    fn write_text(&self, out: &mut dyn Write) -> anyhow::Result<()> {
        let (target, args, main) = (self.target, self.args, &self.main);
        writeln!(
            out,
            "prrd at {}: model {} v{} task {}, concurrency {}, {} connection(s), {:.1}s of each call in {:.2}s slices",
            self.addr,
            target.model,
            self.version,
            target.task,
            args.concurrency,
            target.channels.len(),
            args.duration,
            args.slice
        )?;
        writeln!(
            out,
            "{:<18} {:>9} {:>11} {:>12} {:>9} {:>9} {:>9} {:>9}  errors",
            "call", "calls", "calls/s", "actions/s", "p50 us", "p90 us", "p99 us", "max us"
        )?;
        for p in [&self.floor, main] {
            p.write_row(out)?;
        }
        writeln!(out, "p50 {} / p50 health floor = {:.2}", main.name, self.ratio())?;
        writeln!(
            out,
            "retries on another replica: {}, stream re-opens: {}",
            target.counters.retries(),
            target.counters.reopens()
        )?;
        if let Some((f, m, job)) = &self.with_job {
            writeln!(out, "with transfer job {job} training:")?;
            for p in [f, m] {
                p.write_row(out)?;
            }
            writeln!(
                out,
                "p99 {} with a job / idle = {:.1} / {:.1} us = {:.2}",
                main.name,
                m.latency_us[2],
                main.latency_us[2],
                p99_ratio(main, m)
            )?;
        }
        Ok(())
    }
}

/// p99 with a job training over p99 idle.
fn p99_ratio(idle: &Phase, with_job: &Phase) -> f64 {
    with_job.latency_us[2] / idle.latency_us[2].max(1e-9)
}

/// Submits a residual transfer job on the bench model, waits until it trains, measures again,
/// and cancels it. Returns (floor, load, job id).
async fn measure_with_job(
    remote: &Remote,
    target: &Target,
    load: Load,
    args: &BenchArgs,
    task: &str,
) -> anyhow::Result<(Phase, Phase, String)> {
    let mut training = TrainingClient::new(target.channels[0].clone());
    let params = prr_types::params::name_values("--job-param", &args.job_params)?.into_iter().collect();
    let request = pb::SubmitJobRequest {
        kind: pb::JobKind::TransferResidual as i32,
        base_model: target.model.clone(),
        environment: Some(pb::Environment { id: args.job_env.clone(), params }),
        task: task.to_string(),
        episodes: args.job_episodes,
        ..Default::default()
    };
    let id = training.submit_job(request).await.map_err(|s| status_error("SubmitJob", s))?.into_inner().id;
    let game = match &args.job_game {
        Some(env) => Some(spawn_game(remote, env, args, &id)?),
        None => None,
    };
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        let j = training.get_job(pb::GetJobRequest { id: id.clone() }).await.map_err(|s| status_error("GetJob", s))?;
        let j = j.into_inner();
        if j.progress.is_some_and(|p| p.episodes > 0) {
            break;
        }
        anyhow::ensure!(j.state <= pb::JobState::Running as i32, "job {id} ended before the measurement: {}", j.error);
        anyhow::ensure!(Instant::now() < until, "job {id} did not start training within a minute");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let measured = measure(target, load, args).await;
    let cancelled = training.cancel_job(pb::CancelJobRequest { id: id.clone() }).await;
    if let Some(game) = game {
        // Detached by the cancellation; its own error (if any) is the measurement's business only
        // when the job ended early, which the check below reports.
        let _ = tokio::time::timeout(Duration::from_secs(30), game).await;
    }
    let (f, m) = measured?;
    let j = cancelled.map_err(|s| status_error("CancelJob", s))?.into_inner();
    anyhow::ensure!(
        j.state == pb::JobState::Running as i32 || j.state == pb::JobState::Cancelled as i32,
        "job {id} ended during the measurement (state {}): make --job-episodes larger",
        j.state
    );
    Ok((f, m, id))
}

/// A game `--job-game` starts: its task, if any.
type GameTask = tokio::task::JoinHandle<anyhow::Result<prr_client::attach::AttachReport>>;

/// The engine's environment `env` (`--job-game`) attached to job `id` as its remote game.
#[cfg(feature = "builtin-envs")]
fn spawn_game(remote: &Remote, env: &str, args: &BenchArgs, id: &str) -> anyhow::Result<GameTask> {
    let spec = prr_engine::env::EnvSpec::new(env).with_params("--job-game-param", &args.job_game_params)?;
    let mut envs = crate::game::BuiltinEnvs::new(&spec, args.job_game_instances, 1)?;
    let (remote, opts) = (
        remote.clone(),
        prr_client::attach::AttachOptions {
            job_id: id.to_string(),
            client_name: "prrctl-bench".into(),
            ..Default::default()
        },
    );
    Ok(tokio::spawn(async move { prr_client::attach::attach(&remote, &mut envs, &opts).await }))
}

#[cfg(not(feature = "builtin-envs"))]
fn spawn_game(_: &Remote, _: &str, _: &BenchArgs, _: &str) -> anyhow::Result<GameTask> {
    Err(crate::needs_builtin_envs("bench --job-game"))
}

/// The schedule every worker follows: a warm-up, then slices alternating action, health, ...
#[derive(Clone, Copy)]
struct Schedule {
    start: Instant,
    warmup: Duration,
    slice: Duration,
    slices: u32,
}

impl Schedule {
    /// What to call now (`None` when the run is over), and whether it counts.
    fn at(&self, now: Instant) -> Option<(Kind, bool)> {
        let t = now.saturating_duration_since(self.start);
        if t < self.warmup {
            return Some((Kind::Action, false));
        }
        let i = ((t - self.warmup).as_secs_f64() / self.slice.as_secs_f64()) as u32;
        if i >= 2 * self.slices {
            return None;
        }
        Some((if i.is_multiple_of(2) { Kind::Action } else { Kind::Health }, true))
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Action,
    Health,
}

/// Runs both kinds of calls and returns (floor, load).
async fn measure(target: &Target, load: Load, args: &BenchArgs) -> anyhow::Result<(Phase, Phase)> {
    let slice = Duration::from_secs_f64(args.slice.clamp(0.01, args.duration));
    let slices = ((args.duration / slice.as_secs_f64()).round() as u32).max(1);
    let schedule = Schedule { start: Instant::now(), warmup: Duration::from_secs_f64(args.warmup), slice, slices };
    let workers: Vec<_> =
        (0..args.concurrency).map(|i| tokio::spawn(worker(target.clone(), load, i, schedule))).collect();
    let (mut floor, mut main) = (Tally::default(), Tally::default());
    for w in workers {
        let (f, m) = w.await.context("a bench worker panicked")??;
        floor.merge(f);
        main.merge(m);
    }
    let seconds = slice.as_secs_f64() * f64::from(slices);
    Ok((floor.phase(Load::Health, seconds), main.phase(load, seconds)))
}

impl Tally {
    fn merge(&mut self, other: Tally) {
        self.latencies.extend(other.latencies);
        for (k, v) in other.errors {
            *self.errors.entry(k).or_default() += v;
        }
    }

    fn phase(mut self, load: Load, seconds: f64) -> Phase {
        self.latencies.sort_unstable();
        let v = &self.latencies;
        let pct = |q: f64| {
            if v.is_empty() {
                return 0.0;
            }
            let i = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
            v[i] as f64 / 1000.0
        };
        let calls = v.len() as u64;
        Phase {
            name: load.name(),
            calls,
            actions: calls * load.actions_per_call(),
            latency_us: [pct(0.5), pct(0.9), pct(0.99), pct(1.0)],
            errors: self.errors,
            seconds,
        }
    }

    fn record(&mut self, started: Instant, result: Result<(), tonic::Status>) {
        match result {
            Ok(()) => self.latencies.push(started.elapsed().as_nanos() as u64),
            Err(s) => *self.errors.entry(format!("{:?}", s.code())).or_default() += 1,
        }
    }
}

async fn worker(t: Target, load: Load, index: usize, schedule: Schedule) -> anyhow::Result<(Tally, Tally)> {
    let channel = t.channels[index % t.channels.len()].clone();
    let (mut floor, mut main) = (Tally::default(), Tally::default());
    let mut health = HealthClient::new(channel.clone());
    let policy = prr_client::Policy::new(channel).with_counters(t.counters.clone());
    let mut stream = (load == Load::Stream).then(|| policy.stream());
    let mut k = index;
    while let Some((kind, counted)) = schedule.at(Instant::now()) {
        k = k.wrapping_add(1);
        let obs = t.observations[k % t.observations.len()].clone();
        let started = Instant::now();
        let result = match (kind, load) {
            (Kind::Health, _) | (Kind::Action, Load::Health) => {
                health.check(HealthCheckRequest { service: String::new() }).await.map(|_| ())
            }
            (Kind::Action, Load::Unary) => {
                let r = pb::GetActionRequest {
                    model: t.model.clone(),
                    task: t.task.clone(),
                    observation: obs,
                    greedy: t.greedy,
                    ..Default::default()
                };
                policy.get_action(r).await.map(|_| ())
            }
            (Kind::Action, Load::Batch(_)) => {
                let r = pb::GetActionsRequest {
                    model: t.model.clone(),
                    task: t.task.clone(),
                    observations: obs,
                    greedy: t.greedy,
                    ..Default::default()
                };
                policy.get_actions(r).await.map(|_| ())
            }
            (Kind::Action, Load::Stream) => {
                let Some(s) = stream.as_mut() else { break };
                let r = pb::GetActionRequest {
                    model: t.model.clone(),
                    task: t.task.clone(),
                    observation: obs,
                    greedy: t.greedy,
                    ..Default::default()
                };
                s.act(r).await.map(|_| ())
            }
        };
        let stream_broke = load == Load::Stream && kind == Kind::Action && result.is_err();
        if counted {
            match kind {
                Kind::Health => floor.record(started, result),
                Kind::Action => main.record(started, result),
            }
        }
        if stream_broke {
            break;
        }
    }
    Ok((floor, main))
}
