//! The crate's one error type.
use std::path::PathBuf;

/// A result of this crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Why a version of the repository is not served: the object at fault and the reason.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{object}: {reason}")]
pub struct Refusal {
    /// The model.
    pub model: String,
    /// The version.
    pub version: u32,
    /// The object at fault, as a URL or path (the manifest, or a module file).
    pub object: String,
    /// What is wrong with it.
    pub reason: String,
}

/// What can go wrong with a model repository.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The repository's location or its options cannot be used.
    #[error("model repository `{location}`: {reason}")]
    Location {
        /// The location as given (`./models`, `s3://bucket/prefix`, ...).
        location: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A request to the store failed: unreachable, denied, throttled, ...
    #[error("{object}: {operation} failed: {source}")]
    Store {
        /// The object or prefix, as a URL.
        object: String,
        /// `LIST`, `GET`, `PUT` or `DELETE`.
        operation: &'static str,
        /// The store's error.
        #[source]
        source: object_store::Error,
    },
    /// A version that is not served (no manifest, a bad manifest, a missing or altered file).
    #[error(transparent)]
    Refused(#[from] Refusal),
    /// A local file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The error.
        #[source]
        source: std::io::Error,
    },
    /// A local version folder that cannot be published as it is.
    #[error("cannot publish {}: {reason}", dir.display())]
    Publish {
        /// The folder.
        dir: PathBuf,
        /// Why.
        reason: String,
    },
    /// The store cannot create an object only where none exists, which publishing relies on.
    #[error(
        "{object}: the store has no conditional create (PutMode::Create), which publishing needs so \
         that two writers never share a version: {source}"
    )]
    NoConditionalCreate {
        /// The object whose creation was refused.
        object: String,
        /// The store's error.
        #[source]
        source: object_store::Error,
    },
    /// [`crate::Repository::fetch`] into a folder that exists: fetch never replaces a folder.
    #[error("{} already exists; fetch never replaces a folder", dest.display())]
    DestinationExists {
        /// The destination.
        dest: PathBuf,
    },
    /// A model name that is not `[a-z0-9][a-z0-9._-]*` of at most 64 characters.
    #[error("model name `{name}`: {reason}")]
    InvalidName {
        /// The name.
        name: String,
        /// Why.
        reason: String,
    },
}

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}
