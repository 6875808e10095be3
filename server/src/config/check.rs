//! [`ConfigError`] and the checks that every component's configuration shares. A leaf module:
//! components check their own options with it, and `config` assembles them.

/// Default largest gRPC message, in bytes, that the daemon decodes or sends (16 MiB); remote
/// environments bound their messages by it too.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 16 << 20;

/// A configuration that cannot be used; `prrd` exits with code 64 on it.
#[derive(Debug, thiserror::Error)]
#[error("configuration: {0}")]
pub struct ConfigError(pub String);

/// A count that must be at least 1; `default` when not given.
pub fn positive(name: &str, v: Option<usize>, default: usize) -> Result<usize, ConfigError> {
    match v {
        Some(0) => Err(ConfigError(format!("{name} must be at least 1"))),
        Some(n) => Ok(n),
        None => Ok(default),
    }
}
