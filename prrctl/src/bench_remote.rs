//! `prrctl bench remote`: PPO training throughput on CartPole stepped by remote games (the
//! engine's CartPole in this process, attached through `prr_client::attach` to a daemon's
//! PPO_SCRATCH job) next to the same training on local environments in this process, in one run.
//! For a fair comparison the daemon's job thread should run at nice 0, as the in-process
//! training does (`prrd serve --job-nice 0`; the default 10 compares a niced thread with one
//! that is not, which on a machine with other load measures the load). `--json` prints one
//! object per shape (client/python/bench_remote.py reads them to put Python games in the same
//! table). A benchmark: it asserts nothing.
use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use prr_client::attach::{AttachOptions, attach};
use prr_engine::bench;
use prr_engine::env::EnvSpec;
use prr_engine::ppo::{Budget, PpoConfig};
use prr_proto::v1 as pb;
use prr_proto::v1::training_client::TrainingClient;
use tokio_stream::StreamExt as _;

use crate::bench::BenchRemoteArgs;
use crate::game::BuiltinEnvs;
use crate::{AuthedChannel, Remote, status_error};

/// One remote run: whole-loop steps/s and the games' own stepping time.
struct RemoteRun {
    steps: u64,
    seconds: f64,
    stepping: f64,
    batches: u64,
}

/// `prrctl bench remote`.
pub async fn run(remote: &Remote, json: bool, a: BenchRemoteArgs, out: &mut dyn Write) -> anyhow::Result<i32> {
    anyhow::ensure!(a.episodes >= 1 && a.steps >= 1, "--episodes and --steps must be at least 1");
    let mut training = TrainingClient::new(remote.connect().await?);
    for (k, (connections, instances)) in [(1usize, 8usize), (4, 8)].into_iter().enumerate() {
        let n = connections * instances;
        let cfg = PpoConfig { num_envs: n, ..PpoConfig::default() };
        let cpu = process_cpu_seconds();
        let steps = a.steps;
        let local = tokio::task::spawn_blocking(move || {
            bench::time_training(&bench::cartpole_task(), &cfg, Budget::Steps(steps), 1)
        })
        .await
        .context("the in-process training panicked")??;
        let local_cpu_us = cpu.zip(process_cpu_seconds()).map(|(a, b)| (b - a) * 1e6 / local.steps.max(1) as f64);
        let name = format!("bench-cartpole-{}-{k}", std::process::id());
        let r = remote_run(remote, &mut training, &name, connections, instances, a.episodes).await?;
        let (local_sps, remote_sps) = (local.steps_per_sec(), r.steps as f64 / r.seconds);
        // Per lock-step batch of all instances: what the remote loop costs beyond the local one.
        let extra_us = (1.0 / remote_sps - 1.0 / local_sps) * n as f64 * 1e6;
        let stepping_us = r.stepping / r.batches.max(1) as f64 * connections as f64 * 1e6;
        if json {
            let figures = serde_json::json!({
                "connections": connections, "instances": instances,
                "in_process_steps_per_second": local_sps, "remote_steps_per_second": remote_sps,
                "remote_steps": r.steps, "remote_seconds": r.seconds,
                "extra_us_per_batch": extra_us, "stepping_us_per_batch": stepping_us,
                "in_process_cpu_us_per_step": local_cpu_us,
            });
            writeln!(out, "{figures}")?;
            continue;
        }
        writeln!(
            out,
            "cartpole ppo {n:>2} envs x 128 steps: in-process {local_sps:>7.0} env steps/s; remote {connections} x {instances} \
             {remote_sps:>7.0} env steps/s ({:.2} of in-process; {} steps in {:.2} s); per batch of {n}: {extra_us:.0} µs \
             more than in-process, of it {stepping_us:.0} µs the games' own stepping",
            remote_sps / local_sps,
            r.steps,
            r.seconds
        )?;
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

/// A PPO_SCRATCH job on the remote CartPole `name`, and `connections` games of `instances`
/// CartPoles each, to the job's end.
async fn remote_run(
    remote: &Remote,
    training: &mut TrainingClient<AuthedChannel>,
    name: &str,
    connections: usize,
    instances: usize,
    episodes: u64,
) -> anyhow::Result<RemoteRun> {
    let params = [("name", name), ("observation_size", "4"), ("actions", "2")];
    let request = pb::SubmitJobRequest {
        kind: pb::JobKind::PpoScratch as i32,
        environment: Some(pb::Environment {
            id: "remote".into(),
            params: params.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
        }),
        task: "pole".into(),
        episodes,
        seed: 1,
        ..Default::default()
    };
    let id = training
        .submit_job(request)
        .await
        .map_err(|s| status_error("SubmitJob (bench remote submits a PPO_SCRATCH job: it needs the admin token)", s))?
        .into_inner()
        .id;
    // A queued job refuses games: wait until the daemon's pool runs it.
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        let j = training.get_job(pb::GetJobRequest { id: id.clone() }).await.map_err(|s| status_error("GetJob", s))?;
        match pb::JobState::try_from(j.into_inner().state) {
            Ok(pb::JobState::Queued) if Instant::now() < until => tokio::time::sleep(Duration::from_millis(50)).await,
            Ok(pb::JobState::Queued) => {
                let _ = training.cancel_job(pb::CancelJobRequest { id: id.clone() }).await;
                anyhow::bail!(
                    "job {id} was still queued after 60 s: the daemon runs other jobs (see `prrctl jobs ls`); \
                     bench remote needs a free job slot"
                );
            }
            _ => break,
        }
    }
    let started = Instant::now();
    let mut games = Vec::new();
    for c in 0..connections {
        let remote = remote.clone();
        let opts =
            AttachOptions { job_id: id.clone(), client_name: "prrctl bench remote".into(), ..Default::default() };
        games.push(tokio::spawn(async move {
            let mut envs = BuiltinEnvs::new(&EnvSpec::new("cartpole"), instances, c as u64)?;
            let report = attach(&remote, &mut envs, &opts).await?;
            anyhow::Ok((report.batches, envs.stepping))
        }));
    }
    let done = watch_to_end(training, &id).await;
    let seconds = started.elapsed().as_secs_f64();
    let (mut stepping, mut batches) = (Duration::ZERO, 0);
    for g in games {
        let (b, s) = g.await.context("a game panicked")?.with_context(|| format!("a game attached to job {id}"))?;
        (batches, stepping) = (batches + b, stepping + s);
    }
    let done = done?;
    anyhow::ensure!(
        done.state == pb::JobState::Succeeded as i32,
        "the remote job {id} ended {}: {}",
        prr_proto::job_state::name_of(done.state),
        done.error
    );
    let steps = done.progress.map_or(0, |p| p.steps);
    Ok(RemoteRun { steps, seconds, stepping: stepping.as_secs_f64(), batches })
}

/// Follows job `id` (WatchJob) to its final state.
async fn watch_to_end(training: &mut TrainingClient<AuthedChannel>, id: &str) -> anyhow::Result<pb::Job> {
    let mut stream = training
        .watch_job(pb::WatchJobRequest { id: id.to_string() })
        .await
        .map_err(|s| status_error("WatchJob", s))?
        .into_inner();
    let mut last = None;
    while let Some(j) = stream.next().await {
        last = Some(j.map_err(|s| status_error("WatchJob", s))?);
    }
    last.with_context(|| format!("the watch of job {id} ended before its first report"))
}
