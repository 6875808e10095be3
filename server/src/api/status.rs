//! The one place where errors become `tonic::Status`: every domain error ([`serving::Error`],
//! [`jobs::Error`], [`AuthError`]) and the API's own ([`ApiError`]) goes through the exhaustive
//! matches here. The codes are chosen on purpose; INTERNAL logs the detail and sends a short
//! message (it may hold paths or runtime state).
use prr_engine::Error as EngineError;
use tonic::{Code, Status};

use crate::api::auth::AuthError;
use crate::api::transport::StreamRefused;
#[cfg(feature = "train")]
use crate::jobs;
#[cfg(feature = "train")]
use crate::remote;
use crate::serving;

/// Everything a call can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// Serving: an action query or a registry change.
    #[error(transparent)]
    Serving(#[from] serving::Error),
    /// Training jobs.
    #[cfg(feature = "train")]
    #[error(transparent)]
    Jobs(#[from] jobs::Error),
    /// A refused token (the call layer).
    #[error(transparent)]
    Auth(#[from] AuthError),
    /// Remote environments: a refused or detached game.
    #[cfg(feature = "train")]
    #[error(transparent)]
    Remote(#[from] remote::Error),
    /// A request field that the conversions refuse.
    #[error("invalid `{field}`: {reason}")]
    InvalidArgument {
        /// The field.
        field: String,
        /// Why.
        reason: String,
    },
    /// The daemon is draining: new calls and open streams end with this.
    #[error("prrd is shutting down{hint}")]
    ShuttingDown {
        /// What the caller may do about it (empty, or starting with `; `).
        hint: &'static str,
    },
    /// A transport limit reached (the open action streams).
    #[error(transparent)]
    Streams(#[from] StreamRefused),
    /// A server bug or an unexpected runtime state; the detail is logged, not sent.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    /// Shorthand for [`ApiError::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ApiError::InvalidArgument { field: field.into(), reason: reason.into() }
    }
}

impl From<ApiError> for Status {
    fn from(e: ApiError) -> Status {
        let s = match e {
            ApiError::Serving(e) => serving_status(e),
            #[cfg(feature = "train")]
            ApiError::Jobs(e) => jobs_status(e),
            ApiError::Auth(e) => Status::unauthenticated(e.to_string()),
            #[cfg(feature = "train")]
            ApiError::Remote(e) => remote_status(e),
            e @ ApiError::InvalidArgument { .. } => Status::invalid_argument(e.to_string()),
            e @ ApiError::ShuttingDown { .. } => Status::unavailable(e.to_string()),
            ApiError::Streams(e) => Status::resource_exhausted(e.to_string()),
            ApiError::Internal(detail) => internal(&detail, "internal error; see the prrd log"),
        };
        Status::new(s.code(), capped(shorten_quoted(s.message())))
    }
}

/// Longest status message, in bytes (and an ellipsis): the backstop for echoed names that
/// [`shorten_quoted`] cannot find, such as a name that itself holds backquotes.
pub const MAX_MESSAGE_BYTES: usize = 1024;

/// `message` cut to [`MAX_MESSAGE_BYTES`] at a character boundary.
fn capped(mut message: String) -> String {
    if message.len() > MAX_MESSAGE_BYTES {
        let mut end = MAX_MESSAGE_BYTES;
        while !message.is_char_boundary(end) {
            end -= 1;
        }
        message.truncate(end);
        message.push('…');
    }
    message
}

/// Longest name, in characters, that an error message repeats back to the caller.
pub const MAX_ECHOED_CHARS: usize = 64;

/// `message` with every backquoted span (the names, fields and values it echoes: `model \`x\``)
/// cut to [`MAX_ECHOED_CHARS`] characters and an ellipsis: a caller's 10 kB name is not sent
/// back, nor logged by whoever prints the error. Every domain's message goes through here.
fn shorten_quoted(message: &str) -> String {
    let mut out = String::with_capacity(message.len().min(1024));
    for (i, part) in message.split('`').enumerate() {
        if i > 0 {
            out.push('`');
        }
        // Odd parts lie between backquotes.
        if i % 2 == 1 && part.chars().count() > MAX_ECHOED_CHARS {
            out.extend(part.chars().take(MAX_ECHOED_CHARS));
            out.push('…');
        } else {
            out.push_str(part);
        }
    }
    out
}

/// `Status` from each domain error, so that handlers can use `?`.
macro_rules! status_from {
    ($($t:ty),*) => {$(
        impl From<$t> for Status {
            fn from(e: $t) -> Status {
                ApiError::from(e).into()
            }
        }
    )*};
}
status_from!(serving::Error, AuthError, StreamRefused);
#[cfg(feature = "train")]
status_from!(jobs::Error, remote::Error);

/// Logs an internal error's detail and answers with `message`.
fn internal(detail: &str, message: &str) -> Status {
    tracing::error!(error = %detail, "internal error");
    Status::internal(message)
}

fn serving_status(e: serving::Error) -> Status {
    use serving::Error as E;
    let code = match &e {
        E::Engine(engine) => engine_code(engine),
        E::InvalidArgument { .. } => Code::InvalidArgument,
        E::UnknownModel(_) | E::UnknownVersion { .. } | E::NotLoaded { .. } | E::UnknownTask { .. } => Code::NotFound,
        E::NothingLoaded { .. } | E::LoadFailed { .. } => Code::FailedPrecondition,
        E::QueueFull { .. } => Code::ResourceExhausted,
        E::DeadlineExceeded(_) => Code::DeadlineExceeded,
        E::ShuttingDown => Code::Unavailable,
        E::Internal(_) => Code::Internal,
    };
    if code == Code::Internal {
        return internal(&e.to_string(), "internal error; see the prrd log");
    }
    Status::new(code, e.to_string())
}

#[cfg(feature = "train")]
fn jobs_status(e: jobs::Error) -> Status {
    use jobs::Error as E;
    let code = match &e {
        E::InvalidArgument { .. } => Code::InvalidArgument,
        E::NotFound(_) | E::NoSuchJob(_) => Code::NotFound,
        E::FailedPrecondition(_) => Code::FailedPrecondition,
        E::QueueFull { .. } | E::ResourceExhausted(_) => Code::ResourceExhausted,
        E::ShuttingDown => Code::Unavailable,
        E::BaseModel(_) | E::Store(_) => Code::Internal,
    };
    match e {
        // The base model's own status, with the field named.
        E::BaseModel(serving) => {
            let s = serving_status(serving);
            Status::new(s.code(), format!("`base_model`: {}", s.message()))
        }
        E::Store(detail) => internal(&format!("{detail:#}"), "the job store failed; see the prrd log"),
        e => Status::new(code, e.to_string()),
    }
}

#[cfg(feature = "train")]
fn remote_status(e: remote::Error) -> Status {
    use remote::Error as E;
    let code = match &e {
        E::InvalidArgument { .. } => Code::InvalidArgument,
        E::NotFound(_) => Code::NotFound,
        E::FailedPrecondition(_) => Code::FailedPrecondition,
        E::ResourceExhausted(_) => Code::ResourceExhausted,
        E::DeadlineExceeded(_) => Code::DeadlineExceeded,
        E::ShuttingDown => Code::Unavailable,
    };
    Status::new(code, e.to_string())
}

/// The status code of an engine error: chosen per variant, on purpose.
fn engine_code(e: &EngineError) -> Code {
    match e {
        EngineError::UnknownEnvironment(_) | EngineError::UnknownTask(_) => Code::NotFound,
        EngineError::InvalidParameter { .. } | EngineError::InvalidInput { .. } => Code::InvalidArgument,
        EngineError::FailedPrecondition(_) | EngineError::Artifact { .. } => Code::FailedPrecondition,
        EngineError::Cancelled => Code::Cancelled,
        EngineError::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => Code::NotFound,
        EngineError::Io { .. } | EngineError::Runtime(_) | EngineError::Physics(_) => Code::Internal,
        #[cfg(feature = "train")]
        EngineError::Torch(_) => Code::Internal,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serving::Error as ServeError;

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

    #[cfg(feature = "train")]
    #[test]
    fn job_errors_keep_their_codes_and_messages() {
        let s = Status::from(jobs::Error::BaseModel(ServeError::UnknownModel("nope".into())));
        assert_eq!((s.code(), s.message()), (Code::NotFound, "`base_model`: model `nope` is not loaded"));
        let s = Status::from(jobs::Error::Store(anyhow::anyhow!("/secret/jobs.sqlite3 is locked")));
        assert_eq!(s.code(), Code::Internal);
        assert!(!s.message().contains("secret"));
        let s = Status::from(jobs::Error::NoSuchJob(7));
        assert_eq!((s.code(), s.message()), (Code::NotFound, "no job with id `7`"));
        let s = Status::from(ApiError::ShuttingDown { hint: "" });
        assert_eq!((s.code(), s.message()), (Code::Unavailable, "prrd is shutting down"));
    }

    #[cfg(feature = "train")]
    #[test]
    fn echoed_names_are_cut_to_64_characters() {
        let long = "é".repeat(10_000);
        let s = Status::from(jobs::Error::BaseModel(ServeError::UnknownModel(long.clone())));
        let cut = format!("{}…", "é".repeat(MAX_ECHOED_CHARS));
        assert_eq!(s.message(), format!("`base_model`: model `{cut}` is not loaded"));
        let s = Status::from(jobs::Error::invalid(format!("hyperparameters.{long}"), "unknown"));
        assert!(s.message().len() < 200, "{}", s.message());
        let short = Status::from(ServeError::UnknownModel("x".repeat(MAX_ECHOED_CHARS)));
        assert!(!short.message().contains('…'), "{}", short.message());
        // A name holding backquotes hides from the quote rule; the whole message is still cut
        // (found by the fuzz test: 5 kB messages, 30 kB once percent-encoded in a header).
        for name in [format!("`{}`", "b".repeat(5000)), "`".repeat(3000), format!("`{}", "é".repeat(5000))] {
            let s = Status::from(ServeError::UnknownModel(name));
            assert!(s.message().len() <= MAX_MESSAGE_BYTES + '…'.len_utf8(), "{} bytes", s.message().len());
            assert!(s.message().starts_with("model `") && s.message().ends_with('…'), "{}", s.message());
        }
    }
}
