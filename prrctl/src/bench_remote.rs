//! `prrd bench remote`: PPO training throughput on CartPole stepped by remote games (the engine's
//! CartPole attached through `prr_client::attach` over gRPC on loopback, in this process) next to
//! the same training on local environments, in one run. The daemon's job thread runs at nice 0,
//! as the in-process training does (`--job-nice` 10 would compare a niced thread with one that
//! is not, which on a machine with other load measures the load). `--json` prints one object per
//! shape (client/python/bench_remote.py reads them to put Python games in the same table).
use std::time::{Duration, Instant};

use clap::Args;
use prr_client::attach::{AttachOptions, attach};
use prr_client::game::BuiltinEnvs;
use prr_client::{BearerToken, Remote};
use prr_engine::algo::TransferKind;
use prr_engine::bench;
use prr_engine::env::EnvSpec;
use prr_engine::ppo::{Budget, PpoConfig};

use crate::config::ServeConfig;
use crate::daemon::Daemon;
use crate::jobs::spec::{Kind, Submission};

/// Arguments of `prrd bench remote`.
#[derive(Debug, Args)]
pub struct BenchRemoteArgs {
    /// Episodes of each remote run (CartPole episodes lengthen as the policy learns).
    #[arg(long, default_value_t = 1000)]
    pub episodes: u64,
    /// Environment steps of each in-process run.
    #[arg(long, default_value_t = 100_000)]
    pub steps: u64,
    /// One JSON object per shape instead of a sentence.
    #[arg(long)]
    pub json: bool,
}

/// One remote run: whole-loop steps/s and the games' own stepping time.
struct RemoteRun {
    steps: u64,
    seconds: f64,
    stepping: f64,
    batches: u64,
}

/// `prrd bench remote`.
pub fn remote(a: BenchRemoteArgs) -> anyhow::Result<i32> {
    let cart = bench::cartpole_task();
    let runtime = tokio::runtime::Runtime::new()?;
    for (connections, instances) in [(1usize, 8usize), (4, 8)] {
        let n = connections * instances;
        let cfg = PpoConfig { num_envs: n, ..PpoConfig::default() };
        let cpu = process_cpu_seconds();
        let local = bench::time_training(&cart, &cfg, Budget::Steps(a.steps), 1)?;
        let local_cpu_us = cpu.zip(process_cpu_seconds()).map(|(a, b)| (b - a) * 1e6 / local.steps.max(1) as f64);
        let r = runtime.block_on(remote_run(connections, instances, a.episodes))?;
        let (local_sps, remote_sps) = (local.steps_per_sec(), r.steps as f64 / r.seconds);
        // Per lock-step batch of all instances: what the remote loop costs beyond the local one.
        let extra_us = (1.0 / remote_sps - 1.0 / local_sps) * n as f64 * 1e6;
        let stepping_us = r.stepping / r.batches.max(1) as f64 * connections as f64 * 1e6;
        if a.json {
            let figures = serde_json::json!({
                "connections": connections, "instances": instances,
                "in_process_steps_per_second": local_sps, "remote_steps_per_second": remote_sps,
                "remote_steps": r.steps, "remote_seconds": r.seconds,
                "extra_us_per_batch": extra_us, "stepping_us_per_batch": stepping_us,
                "in_process_cpu_us_per_step": local_cpu_us,
            });
            println!("{figures}");
            continue;
        }
        println!(
            "cartpole ppo {n:>2} envs x 128 steps: in-process {local_sps:>7.0} env steps/s; remote {connections} x {instances} \
             {remote_sps:>7.0} env steps/s ({:.2} of in-process; {} steps in {:.2} s); per batch of {n}: {extra_us:.0} µs \
             more than in-process, of it {stepping_us:.0} µs the games' own stepping",
            remote_sps / local_sps,
            r.steps,
            r.seconds
        );
    }
    Ok(0)
}

/// CPU seconds (user and system) of this process so far, from /proc/self/stat (Linux; `None`
/// elsewhere). Its clock ticks are 10 ms: over a run of seconds, 1% or better.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which may hold spaces) end with ')': utime and stime are
    // fields 14 and 15 of the line, 12 and 13 after it.
    let rest = stat.rsplit_once(')')?.1;
    let mut fields = rest.split_whitespace().skip(11);
    let (utime, stime): (f64, f64) = (fields.next()?.parse().ok()?, fields.next()?.parse().ok()?);
    Some((utime + stime) / 100.0)
}

/// A daemon in this process, a PPO_SCRATCH job on a remote CartPole, and `connections` games of
/// `instances` CartPoles each, to the job's end.
async fn remote_run(connections: usize, instances: usize, episodes: u64) -> anyhow::Result<RemoteRun> {
    let dir = std::env::temp_dir().join(format!("prrd-bench-remote-{}-{connections}", std::process::id()));
    let models = dir.join("models");
    std::fs::create_dir_all(&models)?;
    let mut config =
        ServeConfig { remote: crate::remote::RemoteConfig::default(), ..ServeConfig::for_tests(&models, &dir) };
    config.jobs.nice = 0;
    let daemon = Daemon::bind(config).await?;
    let (addr, state) = (daemon.local_addr(), daemon.state());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(daemon.run(async move {
        let _ = stopped.await;
    }));
    let env = EnvSpec::new("remote").with("name", "bench").with("observation_size", 4).with("actions", 2);
    let submission = Submission {
        kind: Kind::Transfer(TransferKind::Scratch),
        base_model: String::new(),
        base_version: 0,
        environment: Some(env),
        task: "pole".into(),
        episodes,
        seed: 1,
        hyperparameters: Default::default(),
        model: String::new(),
        tasks: vec![],
        masks: vec![],
    };
    let jobs = state.jobs.clone();
    let record = tokio::task::spawn_blocking(move || jobs.validate(&submission).and_then(|s| jobs.submit(s))).await??;
    let token = std::fs::read_to_string(dir.join(crate::api::auth::ADMIN_TOKEN_FILE))?;
    let started = Instant::now();
    let mut games = Vec::new();
    for c in 0..connections {
        let remote = Remote::with(&addr.to_string(), None, BearerToken::new(&token)?)?;
        let opts = AttachOptions { job_id: record.id.to_string(), ..AttachOptions::default() };
        games.push(tokio::spawn(async move {
            let mut envs = BuiltinEnvs::new(&EnvSpec::new("cartpole"), instances, c as u64)?;
            let report = attach(&remote, &mut envs, &opts).await?;
            anyhow::Ok((report.batches, envs.stepping))
        }));
    }
    let mut watch = state.jobs.watch(record.id)?;
    let done = watch.wait_for(|r| r.state.is_final()).await?.clone();
    let seconds = started.elapsed().as_secs_f64();
    let (mut stepping, mut batches) = (Duration::ZERO, 0);
    for g in games {
        let (b, s) = g.await??;
        (batches, stepping) = (batches + b, stepping + s);
    }
    let _ = stop.send(());
    server.await??;
    let _ = std::fs::remove_dir_all(&dir);
    anyhow::ensure!(done.error.is_empty(), "the remote job failed: {}", done.error);
    let steps = done.progress.map_or(0, |p| p.steps);
    Ok(RemoteRun { steps, seconds, stepping: stepping.as_secs_f64(), batches })
}
