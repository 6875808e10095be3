//! The engine's one error type.
use std::path::PathBuf;

/// Everything that can go wrong in the engine.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An environment id that no built-in environment has.
    #[error("unknown environment `{0}`")]
    UnknownEnvironment(String),
    /// An environment or training parameter with a bad name or value.
    #[error("invalid parameter `{name}`: {reason}")]
    InvalidParameter { name: String, reason: String },
    /// A task name that the stack does not know.
    #[error("unknown task `{0}`")]
    UnknownTask(String),
    /// Input of the wrong shape or with non-finite values.
    #[error("invalid input `{field}`: {reason}")]
    InvalidInput { field: String, reason: String },
    /// A request that contradicts the model's state (e.g. a task that already exists).
    #[error("{0}")]
    FailedPrecondition(String),
    /// A model artifact that cannot be loaded: names the file and the reason.
    #[error("invalid artifact {}: {reason}", path.display())]
    Artifact { path: PathBuf, reason: String },
    /// Training was cancelled by its caller.
    #[error("cancelled")]
    Cancelled,
    /// An I/O failure on a named path.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    /// A libtorch failure.
    #[cfg(feature = "train")]
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// An ONNX Runtime failure.
    #[error("onnx runtime: {0}")]
    Runtime(String),
    /// A MuJoCo failure (the physics of SwimmerGather).
    #[error("mujoco: {0}")]
    Physics(String),
}

/// The engine's result alias.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// Shorthand for [`Error::InvalidParameter`].
    pub fn param(name: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::InvalidParameter { name: name.into(), reason: reason.into() }
    }
    /// Shorthand for [`Error::Artifact`].
    pub fn artifact(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Error::Artifact { path: path.into(), reason: reason.into() }
    }
    /// A run whose losses or parameters stopped being finite at `update` (counted from 1 over
    /// the run): [`Error::FailedPrecondition`] with the message `diverged at update N`. Not a
    /// variant of its own: `prr-server` matches the variants exhaustively, and a new one would
    /// not compile there until it chooses a status code for it.
    pub fn diverged(update: u64) -> Self {
        Error::FailedPrecondition(format!("diverged at update {update}"))
    }
    /// Wraps an I/O error with the path it happened on.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}
