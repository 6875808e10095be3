//! What the job domain can fail with; the API maps it to gRPC status codes (`api::status`).
use crate::serving;

/// Everything submitting, finding or cancelling a job can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A request field that is missing or malformed.
    #[error("invalid `{field}`: {reason}")]
    InvalidArgument {
        /// The field, e.g. `masks[1].level`.
        field: String,
        /// Why.
        reason: String,
    },
    /// Something the request names does not exist (an environment).
    #[error("{0}")]
    NotFound(String),
    /// No job has this id.
    #[error("no job with id `{0}`")]
    NoSuchJob(u64),
    /// The request cannot work with what is served (spaces or tasks that do not fit).
    #[error("{0}")]
    FailedPrecondition(String),
    /// The base model cannot be resolved; the serving error says why.
    #[error("`base_model`: {0}")]
    BaseModel(#[source] serving::Error),
    /// The job would need more than the daemon allows (its memory estimate).
    #[error("{0}")]
    ResourceExhausted(String),
    /// The queue holds `max_queued_jobs` jobs.
    #[error("the job queue is full ({queued} queued, the daemon's max_queued_jobs); retry when a job has started")]
    QueueFull {
        /// Jobs queued.
        queued: usize,
    },
    /// The daemon is shutting down and takes no new job.
    #[error("prrd is shutting down")]
    ShuttingDown,
    /// The job store failed; the detail is logged, not sent.
    #[error("the job store failed: {0:#}")]
    Store(anyhow::Error),
}

impl Error {
    /// Shorthand for [`Error::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, reason: impl std::fmt::Display) -> Self {
        Error::InvalidArgument { field: field.into(), reason: reason.to_string() }
    }
}

/// The result alias of the job domain.
pub type Result<T, E = Error> = std::result::Result<T, E>;
