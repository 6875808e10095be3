//! Remote environments: games dial in (`prr.v1.Environments.Attach`) and step the environment
//! of a training job, in lock-step with its PPO rollout.
//!
//! - [`hub`]: the jobs that wait for games ([`Hub::register`]) and the games attached to them
//!   that no rollout uses right now; the handshake's checks ([`Hub::attach`]).
//! - [`session`]: one game's stream, from the handshake to its end, in domain messages (the API
//!   converts them from and to `prr.v1`).
//! - [`envs`]: [`RemoteEnvs`], the engine's `EnvBatch` over every game attached to a job: one
//!   forward pass for all their instances, each game sent its slice of the actions.
//! - `check`: the validation of what games send, naming the field.
//!
//! No tonic type appears here; [`Error`] becomes a status in `api::status`.
use std::time::Duration;

use prr_engine::space::{Action, ActionSpace};

use crate::config::check::{ConfigError, DEFAULT_MAX_MESSAGE_BYTES};

mod check;
pub mod envs;
pub mod hub;
pub mod session;

pub use envs::RemoteEnvs;
pub use hub::{Hub, JobEnvs, RemoteTask};

/// The protocol versions this daemon speaks.
pub const PROTOCOL_VERSIONS: &[u32] = &[1];

/// Why a game was refused or detached.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A malformed message, with the field.
    #[error("invalid `{field}`: {reason}")]
    InvalidArgument {
        /// The field, e.g. `steps[3].observation`.
        field: String,
        /// Why.
        reason: String,
    },
    /// No such job, or no job waits for that remote environment.
    #[error("{0}")]
    NotFound(String),
    /// The job cannot take this game (its spaces, its state, the protocol version).
    #[error("{0}")]
    FailedPrecondition(String),
    /// Beyond the instance limits.
    #[error("{0}")]
    ResourceExhausted(String),
    /// The game did not answer in time.
    #[error("{0}")]
    DeadlineExceeded(String),
    /// The daemon is shutting down: attach again after the restart.
    #[error("prrd is shutting down; the job resumes from its checkpoint after the restart: attach again then")]
    ShuttingDown,
}

impl Error {
    /// Shorthand for [`Error::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidArgument { field: field.into(), reason: reason.into() }
    }
}

/// The `Result` of this module.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The limits of remote environments (`prrd serve --remote-*`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RemoteConfig {
    /// Longest wait for a game's answer to an `ActionBatch` (or for its `Reset`).
    pub step_timeout: Duration,
    /// Longest wait of a rollout for games, before the job fails.
    pub wait: Duration,
    /// Most instances one stream may carry.
    pub max_instances_per_connection: u32,
    /// Most instances attached to one job.
    pub max_instances_per_job: u32,
    /// Largest message, in bytes (the daemon's `--max-message-bytes`).
    pub max_message_bytes: usize,
}

/// Default `--remote-step-timeout-ms`.
pub const DEFAULT_STEP_TIMEOUT_MS: u64 = 10_000;
/// Default `--remote-wait-secs`.
pub const DEFAULT_WAIT_SECS: f64 = 600.0;
/// Default `--max-remote-instances-per-connection`.
pub const DEFAULT_MAX_INSTANCES_PER_CONNECTION: u32 = 256;
/// Default `--max-remote-instances-per-job` (the engine's largest `num_envs`).
pub const DEFAULT_MAX_INSTANCES_PER_JOB: u32 = prr_engine::ppo::MAX_NUM_ENVS as u32;

impl Default for RemoteConfig {
    fn default() -> Self {
        RemoteConfig {
            step_timeout: Duration::from_millis(DEFAULT_STEP_TIMEOUT_MS),
            wait: Duration::from_secs_f64(DEFAULT_WAIT_SECS),
            max_instances_per_connection: DEFAULT_MAX_INSTANCES_PER_CONNECTION,
            max_instances_per_job: DEFAULT_MAX_INSTANCES_PER_JOB,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
        }
    }
}

/// The remote options as given (`None`: the default), before [`RemoteConfig::new`] checks them.
#[derive(Clone, Copy, Debug, Default)]
pub struct RemoteOptions {
    /// `remote_step_timeout_ms`.
    pub step_timeout_ms: Option<u64>,
    /// `remote_wait_secs`.
    pub wait_secs: Option<f64>,
    /// `max_remote_instances_per_connection`.
    pub per_connection: Option<u32>,
    /// `max_remote_instances_per_job`.
    pub per_job: Option<u32>,
}

impl RemoteConfig {
    /// The options as given, checked; messages are bounded by `max_message_bytes`.
    pub fn new(o: RemoteOptions, max_message_bytes: usize) -> Result<RemoteConfig, ConfigError> {
        let ms = o.step_timeout_ms.unwrap_or(DEFAULT_STEP_TIMEOUT_MS);
        if ms == 0 {
            return Err(ConfigError("remote_step_timeout_ms must be at least 1".into()));
        }
        let secs = o.wait_secs.unwrap_or(DEFAULT_WAIT_SECS);
        let wait = Duration::try_from_secs_f64(secs)
            .map_err(|_| ConfigError(format!("remote_wait_secs is {secs}, must be a number of seconds >= 0")))?;
        let per_job = o.per_job.unwrap_or(DEFAULT_MAX_INSTANCES_PER_JOB);
        if !(1..=DEFAULT_MAX_INSTANCES_PER_JOB).contains(&per_job) {
            let max = DEFAULT_MAX_INSTANCES_PER_JOB;
            return Err(ConfigError(format!("max_remote_instances_per_job is {per_job}, must be in 1..={max}")));
        }
        let per_connection = o.per_connection.unwrap_or(DEFAULT_MAX_INSTANCES_PER_CONNECTION);
        if per_connection == 0 {
            return Err(ConfigError("max_remote_instances_per_connection must be at least 1".into()));
        }
        Ok(RemoteConfig {
            step_timeout: Duration::from_millis(ms),
            wait,
            max_instances_per_connection: per_connection,
            max_instances_per_job: per_job,
            max_message_bytes,
        })
    }
}

/// Which job a game asks for.
#[derive(Clone, Debug, PartialEq)]
pub enum Target {
    /// A job by id.
    Job(u64),
    /// The oldest running or waiting job naming this remote environment.
    Environment(String),
}

/// A game's first message (`AttachRequest`).
#[derive(Clone, Debug, PartialEq)]
pub struct AttachRequest {
    /// The protocol version the game speaks.
    pub protocol_version: u32,
    /// The job it feeds.
    pub target: Target,
    /// The task its instances are episodes of (empty: the job's only remote task).
    pub task: String,
    /// Its observation size.
    pub observation_size: usize,
    /// Its action space.
    pub action_space: ActionSpace,
    /// How many instances it steps.
    pub instances: u32,
    /// The game's name and version, for logs.
    pub client: String,
}

/// The daemon's answer to an attach (`Attached`).
#[derive(Clone, Debug, PartialEq)]
pub struct Attached {
    /// The job.
    pub job_id: u64,
    /// The task the game's episodes count for.
    pub task: String,
    /// This attachment's id.
    pub connection_id: u64,
    /// Instances accepted.
    pub instances: u32,
    /// The step timeout.
    pub step_timeout: Duration,
    /// The largest message.
    pub max_message_bytes: usize,
}

/// Every instance's first observation (`Reset`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Reset {
    /// `instances * observation_size` numbers.
    pub observations: Vec<f32>,
}

/// One instance's step (`InstanceStep`), the type games and the daemon share.
pub use prr_types::remote::InstanceStep;

/// The answer to an action batch (`StepBatch`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepReply {
    /// The batch answered.
    pub batch: u64,
    /// One per instance.
    pub steps: Vec<InstanceStep>,
}

/// What a game sends after its `AttachRequest`.
#[derive(Clone, Debug, PartialEq)]
pub enum FromGame {
    /// The first observations.
    Reset(Reset),
    /// An answer to an action batch.
    Step(StepReply),
    /// A message out of order (a second `AttachRequest`), or one the API could not read.
    Unexpected(Error),
}

/// What the daemon sends a game.
#[derive(Clone, Debug, PartialEq)]
pub enum ToGame {
    /// The handshake's answer.
    Attached(Attached),
    /// Actions for every instance.
    Actions {
        /// The batch's number, 1, 2, 3, ...
        batch: u64,
        /// One per instance.
        actions: Vec<Action>,
        /// PPO updates done in the job's phase.
        policy_version: u64,
    },
    /// The last message: the stream ends with OK (the job ended).
    Detached(String),
}
