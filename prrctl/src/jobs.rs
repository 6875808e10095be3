//! `prrctl jobs ...`: submit, list, show, watch, cancel and resume training jobs.
use std::collections::HashMap;
use std::io::Write;

use anyhow::Context as _;
use clap::{Args, Subcommand};
use prr_proto::job_state;
use prr_proto::v1 as pb;
use prr_proto::v1::training_client::TrainingClient;
use prr_types::params::name_values;
use tokio_stream::StreamExt as _;

use crate::models::table;
use crate::{Remote, status_error};

/// `prrctl jobs ...`.
#[derive(Debug, Subcommand)]
pub enum JobsCommand {
    /// Submits a job; prints its id (and follows it with --watch).
    #[command(subcommand)]
    Submit(SubmitCommand),
    /// Lists jobs, newest first.
    #[command(visible_alias = "list")]
    Ls {
        /// Only jobs in this state (queued, running, succeeded, failed, cancelled, held);
        /// repeatable.
        #[arg(long = "state", value_name = "STATE")]
        states: Vec<String>,
    },
    /// Shows one job.
    Show {
        /// The job's id.
        id: String,
    },
    /// Follows a job until it ends or is held: a progress bar with the mean return and the
    /// weights. Exits 0 when it succeeded, 1 otherwise.
    Watch {
        /// The job's id.
        id: String,
    },
    /// Cancels a queued, running or held job.
    Cancel {
        /// The job's id.
        id: String,
    },
    /// Runs a held job again from its checkpoint (ResumeJob).
    Resume {
        /// The job's id.
        id: String,
    },
}

/// `prrctl jobs submit <kind>`.
#[derive(Debug, Subcommand)]
pub enum SubmitCommand {
    /// Algorithm 3: a residual module for a new task on a served model (TRANSFER_RESIDUAL).
    Transfer(TransferArgs),
    /// Only a weight vector for a new task on a served model (TRANSFER_WEIGHTS).
    Weights(TransferArgs),
    /// Baseline: the model's L0 trained further on the new task (FINETUNE_L0).
    FinetuneL0(TransferArgs),
    /// Baseline: PPO from scratch on the new task (PPO_SCRATCH); --base is optional.
    Scratch(TransferArgs),
    /// Algorithm 2: a new model from tasks and masks (ACQUIRE).
    Acquire(AcquireArgs),
}

/// Options every kind has.
#[derive(Debug, Args)]
pub struct CommonArgs {
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// A PPO hyperparameter override, `name=value` (e.g. `learning_rate=0.0005`); repeatable.
    #[arg(long = "hp", value_name = "NAME=VALUE")]
    pub hyperparameters: Vec<String>,
    /// Follows the job after submitting it, as `prrctl jobs watch` does.
    #[arg(long)]
    pub watch: bool,
}

/// Options of the transfer kinds and baselines.
#[derive(Debug, Args)]
pub struct TransferArgs {
    /// The served model to reuse.
    #[arg(long, default_value = "")]
    pub base: String,
    /// Its version; 0 means latest.
    #[arg(long, default_value_t = 0)]
    pub base_version: u32,
    /// The new task's environment (`fetch-the-key`, `cartpole`, `swimmer-gather`, or `remote:NAME` for games that
    /// attach: give its spaces with `--param observation_size=4 --param actions=2` or
    /// `action_dim=N` when no base model has them).
    #[arg(long)]
    pub env: String,
    /// An environment parameter `name=value` (e.g. `keys=4`); repeatable.
    #[arg(long = "param", value_name = "NAME=VALUE")]
    pub params: Vec<String>,
    /// The new task's name.
    #[arg(long)]
    pub task: String,
    /// The episode budget.
    #[arg(long)]
    pub episodes: u64,
    /// The model to write (baselines only; transfers write the base's next version).
    #[arg(long, default_value = "")]
    pub model: String,
    #[command(flatten)]
    pub common: CommonArgs,
}

/// Options of an acquisition.
#[derive(Debug, Args)]
pub struct AcquireArgs {
    /// The model to write.
    #[arg(long)]
    pub model: String,
    /// A task, `name:env[:param=value,...]` (e.g. `key1:fetch-the-key:keys=1`, or
    /// `hx:remote:duel,observation_size=4,actions=2` for games that attach); repeatable.
    #[arg(long = "task", value_name = "TASK", required = true)]
    pub tasks: Vec<String>,
    /// A mask, `level:task,task,...:episodes` (e.g. `0:key1,key2:3000`), in training order;
    /// repeatable.
    #[arg(long = "mask", value_name = "MASK", required = true)]
    pub masks: Vec<String>,
    #[command(flatten)]
    pub common: CommonArgs,
}

/// `name=value` overrides as a Struct: numbers and booleans as such, `[..]` lists as JSON.
fn hyperparameters(items: &[String]) -> anyhow::Result<Option<prost_types::Struct>> {
    if items.is_empty() {
        return Ok(None);
    }
    let mut fields = std::collections::BTreeMap::new();
    for (k, v) in name_values("--hp", items)? {
        let json: serde_json::Value = serde_json::from_str(&v).unwrap_or(serde_json::Value::String(v));
        fields.insert(k, prr_proto::json::to_value(&json));
    }
    Ok(Some(prost_types::Struct { fields }))
}

/// An environment: `id` with `params`; `remote:NAME` is the remote environment `NAME`.
fn environment(id: &str, params: &[(String, String)]) -> pb::Environment {
    let mut params = params.iter().cloned().collect::<HashMap<_, _>>();
    let id = match id.split_once(':') {
        Some(("remote", name)) => {
            params.insert("name".into(), name.to_string());
            "remote"
        }
        _ => id,
    };
    pb::Environment { id: id.to_string(), params }
}

fn request(cmd: SubmitCommand) -> anyhow::Result<(pb::SubmitJobRequest, bool)> {
    let transfer = |kind: pb::JobKind, a: TransferArgs| -> anyhow::Result<(pb::SubmitJobRequest, bool)> {
        Ok((
            pb::SubmitJobRequest {
                kind: kind as i32,
                base_model: a.base,
                base_version: a.base_version,
                environment: Some(environment(&a.env, &name_values("--param", &a.params)?)),
                task: a.task,
                episodes: a.episodes,
                seed: a.common.seed,
                hyperparameters: hyperparameters(&a.common.hyperparameters)?,
                model: a.model,
                ..Default::default()
            },
            a.common.watch,
        ))
    };
    match cmd {
        SubmitCommand::Transfer(a) => transfer(pb::JobKind::TransferResidual, a),
        SubmitCommand::Weights(a) => transfer(pb::JobKind::TransferWeights, a),
        SubmitCommand::FinetuneL0(a) => transfer(pb::JobKind::FinetuneL0, a),
        SubmitCommand::Scratch(a) => transfer(pb::JobKind::PpoScratch, a),
        SubmitCommand::Acquire(a) => {
            let mut tasks = Vec::new();
            for t in &a.tasks {
                let mut parts = t.splitn(3, ':');
                let (name, env) = match (parts.next(), parts.next()) {
                    (Some(n), Some(e)) if !n.is_empty() && !e.is_empty() => (n, e),
                    _ => anyhow::bail!("--task `{t}` is not `name:env[:param=value,...]`"),
                };
                let mut params: Vec<String> =
                    parts.next().map(|p| p.split(',').map(str::to_string).collect()).unwrap_or_default();
                // `name:remote:NAME,param=value,...`: the remote environment's name comes first.
                if env == "remote" && params.first().is_some_and(|p| !p.contains('=')) {
                    params[0] = format!("name={}", params[0]);
                }
                tasks.push(pb::TaskSpec {
                    name: name.to_string(),
                    environment: Some(environment(env, &name_values("--task parameter", &params)?)),
                });
            }
            let mut masks = Vec::new();
            for m in &a.masks {
                let parts: Vec<&str> = m.split(':').collect();
                let [level, names, episodes] = parts[..] else {
                    anyhow::bail!("--mask `{m}` is not `level:task,task,...:episodes`")
                };
                masks.push(pb::MaskSpec {
                    level: level.parse().with_context(|| format!("--mask `{m}`: `{level}` is not a level"))?,
                    tasks: names.split(',').filter(|s| !s.is_empty()).map(str::to_string).collect(),
                    episodes: episodes
                        .parse()
                        .with_context(|| format!("--mask `{m}`: `{episodes}` is not a number"))?,
                });
            }
            Ok((
                pb::SubmitJobRequest {
                    kind: pb::JobKind::Acquire as i32,
                    seed: a.common.seed,
                    hyperparameters: hyperparameters(&a.common.hyperparameters)?,
                    model: a.model,
                    tasks,
                    masks,
                    ..Default::default()
                },
                a.common.watch,
            ))
        }
    }
}

fn state_name(s: i32) -> &'static str {
    job_state::name_of(s)
}

fn parse_state(s: &str) -> anyhow::Result<i32> {
    match job_state::parse(s) {
        Some(state) => Ok(state as i32),
        None => anyhow::bail!("--state `{}`: one of {}", s.to_ascii_lowercase(), job_state::names_list()),
    }
}

fn kind_name(k: i32) -> &'static str {
    match pb::JobKind::try_from(k) {
        Ok(pb::JobKind::Acquire) => "acquire",
        Ok(pb::JobKind::TransferResidual) => "transfer",
        Ok(pb::JobKind::TransferWeights) => "weights",
        Ok(pb::JobKind::FinetuneL0) => "finetune-l0",
        Ok(pb::JobKind::PpoScratch) => "scratch",
        _ => "unknown",
    }
}

fn weights_text(w: &[f32]) -> String {
    let parts: Vec<String> = w.iter().map(|x| format!("{x:.3}")).collect();
    format!("[{}]", parts.join(", "))
}

/// A job as JSON.
pub fn job_json(j: &pb::Job) -> serde_json::Value {
    let spec = j.spec.clone().unwrap_or_default();
    let p = j.progress.clone().unwrap_or_default();
    serde_json::json!({
        "id": j.id, "kind": kind_name(spec.kind), "state": state_name(j.state),
        "base_model": spec.base_model, "base_version": spec.base_version, "task": spec.task,
        "episodes": spec.episodes, "seed": spec.seed, "model": spec.model,
        "error": j.error, "held_reason": j.held_reason, "result_model": j.result_model, "result_version": j.result_version,
        "resumes": j.resumes, "final_return": j.final_return,
        "evaluations": j.evaluations.iter().map(|e| serde_json::json!({
            "task": e.task, "greedy_return": e.greedy_return, "sampled_return": e.sampled_return, "episodes": e.episodes,
        })).collect::<Vec<_>>(),
        "created_unix": j.created.map(|t| t.seconds), "started_unix": j.started.map(|t| t.seconds),
        "finished_unix": j.finished.map(|t| t.seconds),
        "progress": {
            "phase": p.phase, "phases": p.phases, "episodes": p.episodes, "total_episodes": p.total_episodes,
            "steps": p.steps, "recent_return": p.recent_return, "weights": p.weights,
            "policy_loss": p.policy_loss, "value_loss": p.value_loss, "entropy": p.entropy,
            "steps_per_second": p.steps_per_second, "eta_seconds": p.eta_seconds,
            "attached_instances": p.attached_instances, "waiting_for_environment": p.waiting_for_environment,
        },
    })
}

fn what(j: &pb::Job) -> String {
    let s = j.spec.clone().unwrap_or_default();
    match pb::JobKind::try_from(s.kind) {
        Ok(pb::JobKind::Acquire) => format!("{} ({} masks)", s.model, s.masks.len()),
        _ if s.base_model.is_empty() => format!("{} -> {}", s.task, s.model),
        _ => format!("{} v{} + {} -> {}", s.base_model, s.base_version, s.task, s.model),
    }
}

fn show(out: &mut dyn Write, j: &pb::Job) -> anyhow::Result<()> {
    writeln!(
        out,
        "job {}: {} {} — {}",
        j.id,
        kind_name(j.spec.as_ref().map_or(0, |s| s.kind)),
        what(j),
        state_name(j.state)
    )?;
    if let Some(p) = &j.progress {
        writeln!(
            out,
            "  phase {}/{}: {}/{} episodes, mean return {:.2}, weights {}, {:.0} steps/s",
            p.phase + 1,
            p.phases,
            p.episodes,
            p.total_episodes,
            p.recent_return,
            weights_text(&p.weights),
            p.steps_per_second
        )?;
        if let Some(games) = games_text(p) {
            writeln!(out, "  {games}")?;
        }
    }
    if j.resumes > 0 {
        writeln!(out, "  resumed {} time(s) from a checkpoint", j.resumes)?;
    }
    if !j.error.is_empty() {
        writeln!(out, "  error: {}", j.error)?;
    }
    if !j.held_reason.is_empty() {
        writeln!(out, "  held: {}", j.held_reason)?;
    }
    if j.state == pb::JobState::Succeeded as i32 {
        writeln!(
            out,
            "  wrote {} version {} (final mean return {:.2})",
            j.result_model, j.result_version, j.final_return
        )?;
        for e in &j.evaluations {
            writeln!(
                out,
                "  {}: greedy {:.2}, sampled {:.2} (mean return over {} episodes each)",
                e.task, e.greedy_return, e.sampled_return, e.episodes
            )?;
        }
    }
    Ok(())
}

/// Remote environments: the games attached and whether the job waits for them.
fn games_text(p: &pb::JobProgress) -> Option<String> {
    match (p.attached_instances, p.waiting_for_environment) {
        (0, false) => None,
        (n, true) => Some(format!("waiting for games ({n} instances attached)")),
        (n, false) => Some(format!("{n} game instances attached")),
    }
}

/// Follows a job to its end; returns the exit code (0 when it succeeded).
async fn watch(
    client: &mut TrainingClient<crate::AuthedChannel>,
    id: String,
    as_json: bool,
    out: &mut dyn Write,
) -> anyhow::Result<i32> {
    let mut stream =
        client.watch_job(pb::WatchJobRequest { id }).await.map_err(|s| status_error("WatchJob", s))?.into_inner();
    let bar = indicatif::ProgressBar::new(1);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} episodes  {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut last_state = -1;
    let mut last: Option<pb::Job> = None;
    while let Some(item) = stream.next().await {
        let j = item.map_err(|s| status_error("WatchJob", s))?;
        if as_json {
            writeln!(out, "{}", job_json(&j))?;
        }
        if let Some(p) = &j.progress {
            bar.set_length(p.total_episodes.max(1));
            bar.set_position(p.episodes);
            bar.set_message(format!(
                "phase {}/{}  mean return {:.2}  w {}  {:.0} steps/s  eta {:.0}s{}",
                p.phase + 1,
                p.phases,
                p.recent_return,
                weights_text(&p.weights),
                p.steps_per_second,
                p.eta_seconds,
                games_text(p).map(|g| format!("  {g}")).unwrap_or_default()
            ));
        }
        if j.state != last_state && !as_json {
            bar.suspend(|| writeln!(out, "job {}: {}", j.id, state_name(j.state)))?;
            last_state = j.state;
        }
        last = Some(j);
    }
    bar.finish_and_clear();
    let j = last.context("the watch ended before the job's first report")?;
    if !as_json {
        show(out, &j)?;
    }
    Ok(if j.state == pb::JobState::Succeeded as i32 { 0 } else { 1 })
}

/// Every job in `states` (every job when empty), newest first: `ListJobs` page by page.
async fn list_all(client: &mut TrainingClient<crate::AuthedChannel>, states: Vec<i32>) -> anyhow::Result<Vec<pb::Job>> {
    let mut jobs = Vec::new();
    let mut page_token = String::new();
    loop {
        let request = pb::ListJobsRequest { states: states.clone(), page_size: 0, page_token: page_token.clone() };
        let page = client.list_jobs(request).await.map_err(|s| status_error("ListJobs", s))?.into_inner();
        jobs.extend(page.jobs);
        if page.next_page_token.is_empty() {
            return Ok(jobs);
        }
        // A daemon that answers the same token again would keep this loop going for ever.
        anyhow::ensure!(page.next_page_token != page_token, "ListJobs answered the page token it was given");
        page_token = page.next_page_token;
    }
}

/// `prrctl jobs ls`: a table, or a JSON array.
async fn ls(
    client: &mut TrainingClient<crate::AuthedChannel>,
    states: Vec<i32>,
    as_json: bool,
    out: &mut dyn Write,
) -> anyhow::Result<i32> {
    let jobs = list_all(client, states).await?;
    if as_json {
        writeln!(out, "{}", serde_json::to_string_pretty(&jobs.iter().map(job_json).collect::<Vec<_>>())?)?;
        return Ok(0);
    }
    if jobs.is_empty() {
        writeln!(out, "no jobs")?;
        return Ok(0);
    }
    let rows: Vec<[String; 6]> = jobs
        .iter()
        .map(|j| {
            let p = j.progress.clone().unwrap_or_default();
            let result = if j.result_version > 0 {
                format!("{} v{}", j.result_model, j.result_version)
            } else if !j.held_reason.is_empty() {
                j.held_reason.chars().take(40).collect()
            } else {
                j.error.chars().take(40).collect()
            };
            [
                j.id.clone(),
                kind_name(j.spec.as_ref().map_or(0, |s| s.kind)).to_string(),
                state_name(j.state).to_string(),
                format!("{}/{}", p.episodes, p.total_episodes),
                format!("{:.2}", p.recent_return),
                result,
            ]
        })
        .collect();
    table(out, &["ID", "KIND", "STATE", "EPISODES", "RETURN", "RESULT"], &rows)?;
    Ok(0)
}

/// The answer of a cancel or a resume: the job's state, or the job as JSON.
fn print_state(out: &mut dyn Write, j: &pb::Job, as_json: bool) -> anyhow::Result<i32> {
    if as_json {
        writeln!(out, "{}", job_json(j))?;
    } else {
        writeln!(out, "job {}: {}", j.id, state_name(j.state))?;
    }
    Ok(0)
}

/// Runs a `jobs` command.
pub async fn run(remote: &Remote, as_json: bool, cmd: JobsCommand, out: &mut dyn Write) -> anyhow::Result<i32> {
    // Arguments are checked before connecting: a bad one needs no daemon to be reported.
    let client = async || anyhow::Ok(TrainingClient::new(remote.connect().await?));
    match cmd {
        JobsCommand::Submit(s) => {
            let (req, follow) = request(s)?;
            let mut client = client().await?;
            let r = client.submit_job(req).await.map_err(|s| status_error("SubmitJob", s))?.into_inner();
            if as_json && !follow {
                writeln!(out, "{}", r.job.as_ref().map(job_json).unwrap_or(serde_json::json!({ "id": r.id })))?;
            } else if !as_json {
                writeln!(out, "{}", r.id)?;
            }
            if follow {
                return watch(&mut client, r.id, as_json, out).await;
            }
            Ok(0)
        }
        JobsCommand::Ls { states } => {
            let states = states.iter().map(|s| parse_state(s)).collect::<anyhow::Result<Vec<_>>>()?;
            ls(&mut client().await?, states, as_json, out).await
        }
        JobsCommand::Show { id } => {
            let j = client()
                .await?
                .get_job(pb::GetJobRequest { id })
                .await
                .map_err(|s| status_error("GetJob", s))?
                .into_inner();
            if as_json {
                writeln!(out, "{}", serde_json::to_string_pretty(&job_json(&j))?)?;
            } else {
                show(out, &j)?;
            }
            Ok(0)
        }
        JobsCommand::Watch { id } => watch(&mut client().await?, id, as_json, out).await,
        JobsCommand::Cancel { id } => {
            let j = client()
                .await?
                .cancel_job(pb::CancelJobRequest { id })
                .await
                .map_err(|s| status_error("CancelJob", s))?;
            print_state(out, &j.into_inner(), as_json)
        }
        JobsCommand::Resume { id } => {
            let j = client()
                .await?
                .resume_job(pb::ResumeJobRequest { id })
                .await
                .map_err(|s| status_error("ResumeJob", s))?;
            print_state(out, &j.into_inner(), as_json)
        }
    }
}
