//! What serving can fail with; the API maps it to gRPC status codes (`api::status`).
use prr_engine::Error as EngineError;

/// Everything a serving request (an action query, a registry change) can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An engine failure (loading, validation, inference).
    #[error(transparent)]
    Engine(#[from] EngineError),
    /// A request field that is missing or malformed.
    #[error("invalid `{field}`: {reason}")]
    InvalidArgument { field: String, reason: String },
    /// A model name that the registry does not serve.
    #[error("model `{0}` is not loaded")]
    UnknownModel(String),
    /// A version of a served model that is not loaded.
    #[error("model `{model}` has no version {version} loaded (loaded: {loaded})")]
    UnknownVersion { model: String, version: u32, loaded: String },
    /// A version on disk that is not loaded on purpose: unloaded, or older than the versions
    /// `--keep-versions` keeps.
    #[error("model `{model}` version {version} is not loaded: {why} (loaded: {loaded})")]
    NotLoaded { model: String, version: u32, why: String, loaded: String },
    /// A task the model version does not have.
    #[error("model `{model}` version {version} has no task `{task}` (tasks: {known})")]
    UnknownTask { model: String, version: u32, task: String, known: String },
    /// The one version asked for could not be loaded; what was served is untouched.
    #[error("model `{model}` version {version} cannot be loaded: {reason}")]
    LoadFailed { model: String, version: u32, reason: String },
    /// A model folder that has no loadable version.
    #[error("model `{model}`: nothing could be loaded: {reason}")]
    NothingLoaded { model: String, reason: String },
    /// The model's inference queue holds as many rows as it may.
    #[error("the inference queue of `{model}` is full ({capacity} rows); retry later")]
    QueueFull { model: String, capacity: usize },
    /// The request's deadline passed before it was answered.
    #[error("deadline exceeded {0}")]
    DeadlineExceeded(&'static str),
    /// The daemon is shutting down and takes no new work.
    #[error("prrd is shutting down")]
    ShuttingDown,
    /// A server bug or an unexpected runtime state; the detail is logged, not sent.
    #[error("internal error: {0}")]
    Internal(String),
}

impl Error {
    /// Shorthand for [`Error::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidArgument { field: field.into(), reason: reason.into() }
    }
}

/// The result alias of serving.
pub type Result<T, E = Error> = std::result::Result<T, E>;
