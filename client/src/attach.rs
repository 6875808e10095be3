//! Attaching a game to a training job (`prr.v1.Environments.Attach`): a game implements
//! [`VectorEnv`] for its environment instances and calls [`attach`], which runs the protocol
//! (handshake, `Reset`, one `StepBatch` per `ActionBatch`) and reconnects after a broken stream
//! (a daemon restart) with backoff, until the daemon detaches the game (the job ended).
use std::time::Duration;

use prr_proto::v1 as pb;
use prr_proto::v1::environments_client::EnvironmentsClient;
pub use prr_types::remote::InstanceStep;
pub use prr_types::space::{Action, ActionSpace};
use tokio_stream::StreamExt;

use crate::Remote;

/// The protocol version this client speaks.
pub const PROTOCOL_VERSION: u32 = 1;

/// A game's environment instances, stepped together.
pub trait VectorEnv: Send {
    /// The number of instances.
    fn instances(&self) -> usize;
    /// The length of one observation.
    fn observation_size(&self) -> usize;
    /// The action space.
    fn action_space(&self) -> ActionSpace;
    /// Starts an episode in every instance: `instances * observation_size` numbers.
    fn reset(&mut self) -> Vec<f32>;
    /// Applies one action per instance; an instance whose episode ends starts the next one.
    fn step(&mut self, actions: &[Action]) -> Vec<InstanceStep>;
}

/// Which job to feed and how hard to try.
#[derive(Clone, Debug)]
pub struct AttachOptions {
    /// The job's id (or empty, with `environment`).
    pub job_id: String,
    /// The remote environment's name (`remote:NAME` of a job), when no `job_id` is given.
    pub environment: String,
    /// The task (needed for a job with several remote tasks).
    pub task: String,
    /// The game's name, for the daemon's logs.
    pub client_name: String,
    /// Attempts in a row that may fail to attach (or break before the daemon detaches) before
    /// `attach` gives up.
    pub max_attempts: u32,
    /// The wait after the first failed attempt; it doubles, up to 5 s.
    pub backoff: Duration,
}

impl Default for AttachOptions {
    fn default() -> Self {
        AttachOptions {
            job_id: String::new(),
            environment: String::new(),
            task: String::new(),
            client_name: "prr-client".into(),
            max_attempts: 10,
            backoff: Duration::from_millis(200),
        }
    }
}

/// How an attachment ended.
#[derive(Clone, Debug, PartialEq)]
pub struct AttachReport {
    /// The daemon's reason (`job 7 succeeded`).
    pub reason: String,
    /// Action batches answered, over every attachment.
    pub batches: u64,
    /// Successful handshakes.
    pub attachments: u32,
}

/// A broken stream is worth another attempt, and so is a game that was too slow once
/// (DEADLINE_EXCEEDED); a refusal is not.
fn retryable(s: &tonic::Status) -> bool {
    use tonic::Code::*;
    matches!(s.code(), Unavailable | Unknown | Cancelled | Internal | Aborted | DeadlineExceeded)
}

/// Runs `env` as the remote environment of the job `opts` names until the daemon detaches it
/// (Ok), refuses it (the status, as an error), or `max_attempts` attempts in a row fail.
pub async fn attach(remote: &Remote, env: &mut dyn VectorEnv, opts: &AttachOptions) -> anyhow::Result<AttachReport> {
    let mut report = AttachReport { reason: String::new(), batches: 0, attachments: 0 };
    let (mut failures, mut wait) = (0u32, opts.backoff);
    loop {
        let before = report.attachments;
        let error = match session(remote, env, opts, &mut report).await {
            Ok(Some(reason)) => {
                report.reason = reason;
                return Ok(report);
            }
            Ok(None) => anyhow::anyhow!("the stream from prrd ended without Detached"),
            Err(Failure::Refused(s)) => return Err(crate::status_error("Environments/Attach", s)),
            Err(Failure::Broken(e)) => e,
        };
        // An attempt that got through the handshake starts a new count.
        if report.attachments > before {
            (failures, wait) = (0, opts.backoff);
        }
        failures += 1;
        if failures >= opts.max_attempts {
            return Err(error.context(format!("gave up after {failures} failed attempts in a row")));
        }
        tokio::time::sleep(wait).await;
        wait = (wait * 2).min(Duration::from_secs(5));
    }
}

enum Failure {
    Refused(tonic::Status),
    Broken(anyhow::Error),
}

impl From<tonic::Status> for Failure {
    fn from(s: tonic::Status) -> Self {
        if retryable(&s) { Failure::Broken(crate::status_error("Environments/Attach", s)) } else { Failure::Refused(s) }
    }
}

fn attach_request(env: &dyn VectorEnv, opts: &AttachOptions) -> pb::GameMessage {
    let kind = match env.action_space() {
        ActionSpace::Discrete { n } => pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: n as u32 }),
        ActionSpace::Continuous { dim } => pb::action_space::Kind::Continuous(pb::ContinuousSpace { dim: dim as u32 }),
    };
    let r = pb::AttachRequest {
        protocol_version: PROTOCOL_VERSION,
        job_id: opts.job_id.clone(),
        environment: opts.environment.clone(),
        task: opts.task.clone(),
        observation_size: env.observation_size() as u32,
        action_space: Some(pb::ActionSpace { kind: Some(kind) }),
        instances: env.instances() as u32,
        client_name: opts.client_name.clone(),
        client_version: env!("CARGO_PKG_VERSION").into(),
    };
    pb::GameMessage { kind: Some(pb::game_message::Kind::Attach(r)) }
}

/// One attachment: `Some(reason)` when the daemon detached the game, `None` when the stream
/// ended without saying why.
async fn session(
    remote: &Remote,
    env: &mut dyn VectorEnv,
    opts: &AttachOptions,
    report: &mut AttachReport,
) -> Result<Option<String>, Failure> {
    let channel = remote.connect().await.map_err(Failure::Broken)?;
    let mut client = EnvironmentsClient::new(channel).max_decoding_message_size(64 << 20);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(attach_request(env, opts)).await.map_err(|_| Failure::Broken(anyhow::anyhow!("the stream closed")))?;
    let mut incoming = client.attach(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
    while let Some(m) = incoming.next().await {
        let answer = match m?.kind {
            Some(pb::trainer_message::Kind::Attached(_)) => {
                report.attachments += 1;
                pb::game_message::Kind::Reset(pb::Reset { observations: env.reset(), episode_ids: vec![] })
            }
            Some(pb::trainer_message::Kind::Actions(batch)) => {
                let steps = env.step(&actions(&batch.actions)).into_iter().map(instance_step).collect();
                report.batches += 1;
                pb::game_message::Kind::Step(pb::StepBatch { batch: batch.batch, steps })
            }
            Some(pb::trainer_message::Kind::Detached(d)) => return Ok(Some(d.reason)),
            None => continue,
        };
        if tx.send(pb::GameMessage { kind: Some(answer) }).await.is_err() {
            // The daemon ended the stream (e.g. this game was too slow): its status says why.
            return match incoming.next().await {
                Some(Err(s)) => Err(s.into()),
                _ => Err(Failure::Broken(anyhow::anyhow!("the stream to prrd closed"))),
            };
        }
    }
    Ok(None)
}

/// The batch's actions; one that holds neither kind (a daemon bug) is the first discrete action,
/// which the game's own checks take as any other.
fn actions(actions: &[pb::Action]) -> Vec<Action> {
    actions.iter().map(|a| crate::policy::action(a).unwrap_or(Action::Discrete(0))).collect()
}

fn instance_step(s: InstanceStep) -> pb::InstanceStep {
    pb::InstanceStep {
        observation: s.observation,
        reward: s.reward,
        terminated: s.terminated,
        truncated: s.truncated,
        final_observation: s.final_observation,
        episode_id: 0,
    }
}
