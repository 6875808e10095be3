//! `prrctl bench`: closed-loop load on a running daemon. `concurrency` workers each keep one call
//! in flight over `connections` HTTP/2 connections; first a bare `grpc.health.v1.Health/Check`
//! phase (the floor: the cost of a gRPC round trip with no work), then the action phase, each
//! with a warm-up that is not counted. A benchmark, not a test: it asserts nothing.
use std::collections::BTreeMap;
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use clap::Args;
use prr_proto::v1 as pb;
use prr_proto::v1::models_client::ModelsClient;
use prr_proto::v1::policy_client::PolicyClient;
use rand::{Rng as _, SeedableRng};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;

use crate::{connect, status_error};

/// Options of `prrctl bench`.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Calls kept in flight at once (one per worker).
    #[arg(long, default_value_t = 1)]
    pub concurrency: usize,
    /// Seconds measured per phase (after the warm-up).
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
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
    /// Seconds of warm-up per phase, not counted.
    #[arg(long, default_value_t = 1.0)]
    pub warmup: f64,
    /// Greedy actions instead of samples.
    #[arg(long)]
    pub greedy: bool,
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

impl Tally {
    fn record(&mut self, started: Instant, measure_from: Instant, result: Result<(), tonic::Status>) {
        if started < measure_from {
            return;
        }
        match result {
            Ok(()) => self.latencies.push(started.elapsed().as_nanos() as u64),
            Err(s) => *self.errors.entry(format!("{:?}", s.code())).or_default() += 1,
        }
    }
}

/// Everything a worker needs.
#[derive(Clone)]
struct Target {
    channels: Vec<Channel>,
    model: String,
    task: String,
    observations: std::sync::Arc<Vec<Vec<f32>>>,
    greedy: bool,
}

/// Runs the benchmark and prints its report.
pub async fn run(addr: &str, as_json: bool, args: BenchArgs, out: &mut dyn Write) -> anyhow::Result<i32> {
    anyhow::ensure!(args.concurrency >= 1, "--concurrency must be at least 1");
    anyhow::ensure!(args.duration > 0.0 && args.warmup >= 0.0, "--duration must be positive, --warmup >= 0");
    let load = match (args.batch, args.stream) {
        (Some(0), _) => anyhow::bail!("--batch must be at least 1"),
        (Some(b), _) => Load::Batch(b),
        (None, true) => Load::Stream,
        (None, false) => Load::Unary,
    };
    let n_conn = args.connections.unwrap_or(args.concurrency.min(4)).max(1);
    let mut channels = Vec::with_capacity(n_conn);
    for _ in 0..n_conn {
        channels.push(connect(addr).await?);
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
    let target = Target { channels, model, task, observations: std::sync::Arc::new(observations), greedy: args.greedy };
    let floor = phase(&target, Load::Health, &args).await?;
    let main = phase(&target, load, &args).await?;
    let ratio = main.latency_us[0] / floor.latency_us[0].max(1e-9);
    if as_json {
        let v = serde_json::json!({
            "addr": addr, "model": target.model, "version": manifest.version, "task": target.task,
            "concurrency": args.concurrency, "connections": n_conn,
            "floor": floor.json(), "load": main.json(), "p50_ratio": ratio,
        });
        writeln!(out, "{}", serde_json::to_string_pretty(&v)?)?;
    } else {
        writeln!(
            out,
            "prrd at {addr}: model {} v{} task {}, concurrency {}, {} connection(s), {:.1}s per phase",
            target.model, manifest.version, target.task, args.concurrency, n_conn, args.duration
        )?;
        writeln!(
            out,
            "{:<18} {:>9} {:>11} {:>12} {:>9} {:>9} {:>9} {:>9}  errors",
            "call", "calls", "calls/s", "actions/s", "p50 us", "p90 us", "p99 us", "max us"
        )?;
        for p in [&floor, &main] {
            let errors = if p.errors.is_empty() { "0".to_string() } else { format!("{:?}", p.errors) };
            let actions = if p.actions == 0 { "-".to_string() } else { format!("{:.0}", p.actions_per_sec()) };
            writeln!(
                out,
                "{:<18} {:>9} {:>11.0} {:>12} {:>9.1} {:>9.1} {:>9.1} {:>9.1}  {errors}",
                p.name,
                p.calls,
                p.calls_per_sec(),
                actions,
                p.latency_us[0],
                p.latency_us[1],
                p.latency_us[2],
                p.latency_us[3]
            )?;
        }
        writeln!(out, "p50 {} / p50 health floor = {ratio:.2}", main.name)?;
    }
    Ok(0)
}

async fn phase(target: &Target, load: Load, args: &BenchArgs) -> anyhow::Result<Phase> {
    let measure_from = Instant::now() + Duration::from_secs_f64(args.warmup);
    let until = measure_from + Duration::from_secs_f64(args.duration);
    let workers: Vec<_> =
        (0..args.concurrency).map(|i| tokio::spawn(worker(target.clone(), load, i, measure_from, until))).collect();
    let mut tally = Tally::default();
    for w in workers {
        let t = w.await.context("a bench worker panicked")??;
        tally.latencies.extend(t.latencies);
        for (k, v) in t.errors {
            *tally.errors.entry(k).or_default() += v;
        }
    }
    tally.latencies.sort_unstable();
    let pct = |q: f64| {
        let v = &tally.latencies;
        if v.is_empty() {
            return 0.0;
        }
        let i = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
        v[i] as f64 / 1000.0
    };
    let calls = tally.latencies.len() as u64;
    Ok(Phase {
        name: load.name(),
        calls,
        actions: calls * load.actions_per_call(),
        errors: tally.errors,
        seconds: args.duration,
        latency_us: [pct(0.5), pct(0.9), pct(0.99), pct(1.0)],
    })
}

async fn worker(t: Target, load: Load, index: usize, measure_from: Instant, until: Instant) -> anyhow::Result<Tally> {
    let channel = t.channels[index % t.channels.len()].clone();
    let mut tally = Tally::default();
    let mut k = index;
    let mut next_obs = || {
        k = k.wrapping_add(1);
        t.observations[k % t.observations.len()].clone()
    };
    match load {
        Load::Health => {
            let mut client = HealthClient::new(channel);
            while Instant::now() < until {
                let started = Instant::now();
                let r = client.check(HealthCheckRequest { service: String::new() }).await.map(|_| ());
                tally.record(started, measure_from, r);
            }
        }
        Load::Unary => {
            let mut client = PolicyClient::new(channel);
            while Instant::now() < until {
                let request = pb::GetActionRequest {
                    model: t.model.clone(),
                    task: t.task.clone(),
                    observation: next_obs(),
                    greedy: t.greedy,
                    ..Default::default()
                };
                let started = Instant::now();
                let r = client.get_action(request).await.map(|_| ());
                tally.record(started, measure_from, r);
            }
        }
        Load::Batch(_) => {
            let mut client = PolicyClient::new(channel).max_decoding_message_size(64 << 20);
            while Instant::now() < until {
                let request = pb::GetActionsRequest {
                    model: t.model.clone(),
                    task: t.task.clone(),
                    observations: next_obs(),
                    greedy: t.greedy,
                    ..Default::default()
                };
                let started = Instant::now();
                let r = client.get_actions(request).await.map(|_| ());
                tally.record(started, measure_from, r);
            }
        }
        Load::Stream => {
            let mut client = PolicyClient::new(channel);
            let (tx, rx) = mpsc::channel(4);
            let mut responses = client
                .stream_actions(ReceiverStream::new(rx))
                .await
                .map_err(|s| status_error("StreamActions", s))?
                .into_inner();
            while Instant::now() < until {
                let request = pb::GetActionRequest {
                    model: t.model.clone(),
                    task: t.task.clone(),
                    observation: next_obs(),
                    greedy: t.greedy,
                    ..Default::default()
                };
                let started = Instant::now();
                if tx.send(request).await.is_err() {
                    break;
                }
                match responses.message().await {
                    Ok(Some(_)) => tally.record(started, measure_from, Ok(())),
                    Ok(None) => break,
                    Err(s) => {
                        tally.record(started, measure_from, Err(s));
                        break;
                    }
                }
            }
        }
    }
    Ok(tally)
}
