//! The server's error type and its one mapping to `tonic::Status`.
use prr_engine::Error as EngineError;
use tonic::{Code, Status};

/// Everything a request to the daemon can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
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

impl ServeError {
    /// Shorthand for [`ServeError::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ServeError::InvalidArgument { field: field.into(), reason: reason.into() }
    }
}

/// The result alias of the server.
pub type Result<T, E = ServeError> = std::result::Result<T, E>;

impl From<ServeError> for Status {
    fn from(e: ServeError) -> Status {
        let code = match &e {
            ServeError::Engine(engine) => engine_code(engine),
            ServeError::InvalidArgument { .. } => Code::InvalidArgument,
            ServeError::UnknownModel(_) | ServeError::UnknownVersion { .. } | ServeError::UnknownTask { .. } => {
                Code::NotFound
            }
            ServeError::NothingLoaded { .. } | ServeError::LoadFailed { .. } => Code::FailedPrecondition,
            ServeError::QueueFull { .. } => Code::ResourceExhausted,
            ServeError::DeadlineExceeded(_) => Code::DeadlineExceeded,
            ServeError::ShuttingDown => Code::Unavailable,
            ServeError::Internal(_) => Code::Internal,
        };
        if code == Code::Internal {
            // The detail may hold paths or runtime state: log it, send a short message.
            tracing::error!(error = %e, "internal error");
            return Status::internal("internal error; see the prrd log");
        }
        Status::new(code, e.to_string())
    }
}

/// The status code of an engine error: chosen per variant, on purpose.
fn engine_code(e: &EngineError) -> Code {
    match e {
        EngineError::UnknownEnvironment(_) | EngineError::UnknownTask(_) => Code::NotFound,
        EngineError::InvalidParameter { .. } | EngineError::InvalidInput { .. } => Code::InvalidArgument,
        EngineError::FailedPrecondition(_) | EngineError::Artifact { .. } => Code::FailedPrecondition,
        EngineError::Cancelled => Code::Cancelled,
        EngineError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => Code::NotFound,
        EngineError::Io { .. } | EngineError::Torch(_) | EngineError::Runtime(_) => Code::Internal,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_chosen_per_variant() {
        let s = Status::from(ServeError::Engine(EngineError::UnknownTask("key9".into())));
        assert_eq!(s.code(), Code::NotFound);
        assert!(s.message().contains("key9"));
        let s = Status::from(ServeError::invalid("observation", "26 values, expected 27"));
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().contains("observation") && s.message().contains("27"));
        let s = Status::from(ServeError::Internal("/secret/path broke".into()));
        assert_eq!(s.code(), Code::Internal);
        assert!(!s.message().contains("secret"));
        assert_eq!(
            Status::from(ServeError::QueueFull { model: "m".into(), capacity: 1 }).code(),
            Code::ResourceExhausted
        );
        assert_eq!(Status::from(ServeError::DeadlineExceeded("in queue")).code(), Code::DeadlineExceeded);
    }
}
