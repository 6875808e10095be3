//! Bearer tokens. `prrd serve` always has an admin token, read from `--admin-token-file` or, on
//! the first start, written there (32 random bytes, hex). Calls that change what is served
//! (`Models` Load/Unload/Reload) and every `Training` call need it; `Policy` calls need the policy
//! token (or the admin token) when `--policy-token-file` is given, and are open otherwise;
//! `ListModels`, `GetModel`, health and reflection are always open.
//!
//! The check runs in the call layer (`api::layer`), before any service sees the call, so that
//! refusals are counted like any other answer; a refusal is an [`AuthError`], which
//! `api::status` answers with UNAUTHENTICATED. Tokens are compared as SHA-256 digests in
//! constant time.
use std::io::Write as _;
use std::os::unix::fs::{OpenOptionsExt as _, PermissionsExt as _};
use std::path::{Path, PathBuf};

use rand::RngCore as _;
use sha2::{Digest as _, Sha256};

use crate::config::check::ConfigError;

/// The default admin token file's name in the data folder.
pub const ADMIN_TOKEN_FILE: &str = "admin.token";

/// Where the tokens are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AuthConfig {
    /// The admin token file (created on start if missing).
    pub admin_token_file: PathBuf,
    /// The policy token file, if Policy calls need a token.
    pub policy_token_file: Option<PathBuf>,
    /// The environment token file: games may attach with this token instead of the admin token.
    pub env_token_file: Option<PathBuf>,
}

/// Why a call was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    /// No `authorization` metadata. The message does not say where the token file is: that is
    /// the server's layout, which an unauthenticated caller has no business learning.
    #[error("missing `authorization: Bearer <token>` metadata; this call needs {needs}")]
    Missing {
        /// Which token the call needs, and who has it.
        needs: &'static str,
    },
    /// Metadata that is not `Bearer <token>`.
    #[error("invalid token: the `authorization` metadata must be `Bearer <token>`")]
    Malformed,
    /// A token that is not the one the call needs.
    #[error("invalid token")]
    Invalid,
}

/// What a call needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Nothing: health, reflection, `ListModels`, `GetModel`.
    Open,
    /// The policy token, if one is configured, or the admin token.
    Policy,
    /// The admin token.
    Admin,
    /// The environment token, if one is configured, or the admin token: games attaching.
    Environment,
}

/// What the call at `path` (`/package.Service/Method`, the leading `/` optional) needs.
///
/// Unknown methods of `prr.*` services other than Policy need the admin token, so that a method
/// added later is closed until it is listed here as open.
pub fn access(path: &str) -> Access {
    let path = path.trim_start_matches('/');
    let Some((service, method)) = path.split_once('/') else { return Access::Open };
    match service {
        "prr.v1.Policy" => Access::Policy,
        "prr.v1.Environments" => Access::Environment,
        "prr.v1.Models" if matches!(method, "ListModels" | "GetModel") => Access::Open,
        s if s.starts_with("prr.") => Access::Admin,
        _ => Access::Open,
    }
}

/// Whether the call at `path` needs the admin token.
pub fn needs_admin(path: &str) -> bool {
    access(path) == Access::Admin
}

type Digest = [u8; 32];

fn digest(token: &[u8]) -> Digest {
    Sha256::digest(token).into()
}

/// Compares two digests in time independent of where they differ.
fn same(a: &Digest, b: &Digest) -> bool {
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The daemon's tokens (as digests) and where the admin token lives.
pub struct Auth {
    admin: Digest,
    policy: Option<Digest>,
    env: Option<Digest>,
    admin_token_file: PathBuf,
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Auth")
            .field("admin_token_file", &self.admin_token_file)
            .field("policy_token", &self.policy.is_some())
            .finish_non_exhaustive()
    }
}

impl Auth {
    /// From tokens already known; `admin_token_file` is only named in error messages.
    pub fn new(admin_token: &str, policy_token: Option<&str>, admin_token_file: PathBuf) -> Auth {
        Auth {
            admin: digest(admin_token.as_bytes()),
            policy: policy_token.map(|t| digest(t.as_bytes())),
            env: None,
            admin_token_file,
        }
    }

    /// These tokens, and `env_token` for games attaching.
    pub fn with_env_token(self, env_token: &str) -> Auth {
        Auth { env: Some(digest(env_token.as_bytes())), ..self }
    }

    /// Reads the admin token file (writing a new token first if there is none) and the policy
    /// token file, if configured.
    pub fn load(config: &AuthConfig) -> Result<Auth, ConfigError> {
        let path = &config.admin_token_file;
        let admin = if path.exists() {
            read_token(path, "admin")?
        } else {
            let token = create_token_file(path)?;
            tracing::info!(file = %path.display(), "wrote a new admin token");
            token
        };
        let policy = match &config.policy_token_file {
            Some(p) => Some(read_token(p, "policy")?),
            None => None,
        };
        let auth = Auth::new(&admin, policy.as_deref(), path.clone());
        Ok(match &config.env_token_file {
            Some(p) => auth.with_env_token(&read_token(p, "environment")?),
            None => auth,
        })
    }

    /// Where the admin token is.
    pub fn admin_token_file(&self) -> &Path {
        &self.admin_token_file
    }

    /// Whether Policy calls need a token.
    pub fn policy_closed(&self) -> bool {
        self.policy.is_some()
    }

    /// Checks the `authorization` header of the call at `path`.
    pub fn check_http(&self, path: &str, headers: &http::HeaderMap) -> Result<(), AuthError> {
        self.check(access(path), headers.get(http::header::AUTHORIZATION).map(|v| v.as_bytes()))
    }

    /// Checks gRPC metadata for `access` (for a service that checks a call itself).
    pub fn check_metadata(&self, access: Access, metadata: &tonic::metadata::MetadataMap) -> Result<(), AuthError> {
        self.check(access, metadata.get("authorization").map(|v| v.as_bytes()))
    }

    /// Checks the value of an `authorization` header against what `access` needs.
    pub fn check(&self, access: Access, authorization: Option<&[u8]>) -> Result<(), AuthError> {
        let other = match access {
            Access::Open => return Ok(()),
            Access::Policy => match &self.policy {
                None => return Ok(()),
                Some(p) => Some(p),
            },
            Access::Environment => self.env.as_ref(),
            Access::Admin => None,
        };
        let Some(value) = authorization else {
            let needs = match access {
                Access::Policy => "the policy token or the admin token (the operator of prrd has them)",
                Access::Environment => "an environment token or the admin token (the operator of prrd has them)",
                _ => "the admin token (prrd writes it into its data folder; the operator has it)",
            };
            return Err(AuthError::Missing { needs });
        };
        let token = bearer(value).ok_or(AuthError::Malformed)?;
        let presented = digest(token);
        // Both comparisons run, whichever matches.
        let admin_ok = same(&presented, &self.admin);
        let other_ok = other.is_some_and(|p| same(&presented, p));
        if admin_ok | other_ok { Ok(()) } else { Err(AuthError::Invalid) }
    }
}

/// The token of `Bearer <token>` (scheme case-insensitive, surrounding spaces ignored).
fn bearer(value: &[u8]) -> Option<&[u8]> {
    let value = value.trim_ascii();
    let (scheme, rest) = value.split_at_checked(6)?;
    if !scheme.eq_ignore_ascii_case(b"bearer") || !rest.first().is_some_and(|c| *c == b' ' || *c == b'\t') {
        return None;
    }
    let token = rest.trim_ascii();
    (!token.is_empty()).then_some(token)
}

/// Reads a token file: its content without surrounding white space, which must be non-empty
/// printable ASCII (it travels in a header).
fn read_token(path: &Path, which: &str) -> Result<String, ConfigError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| ConfigError(format!("cannot read the {which} token file {}: {e}", path.display())))?;
    let token = text.trim();
    if token.is_empty() {
        return Err(ConfigError(format!(
            "the {which} token file {} is empty; put a token in it{}",
            path.display(),
            if which == "admin" { ", or delete it and prrd writes a new one" } else { "" }
        )));
    }
    if !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(ConfigError(format!(
            "the {which} token in {} has characters other than printable ASCII without spaces",
            path.display()
        )));
    }
    // A token that others on the machine can read is no secret: refuse to start on it.
    let mode = std::fs::metadata(path)
        .map_err(|e| ConfigError(format!("cannot read the {which} token file {}: {e}", path.display())))?
        .permissions()
        .mode();
    if mode & 0o077 != 0 {
        return Err(ConfigError(format!(
            "the {which} token file {} is readable or writable by group or others (mode {:o}); chmod 600 it",
            path.display(),
            mode & 0o777
        )));
    }
    Ok(token.to_string())
}

/// Writes a fresh token to `path` atomically, mode 0600: a temporary file in the same folder,
/// fsync, then a link to `path` that fails if another process wrote it first (whose token is then
/// used), and an fsync of the folder. Not `prr_engine::files::write_atomic`, which renames over
/// the target: here a racing writer's token must win.
fn create_token_file(path: &Path) -> Result<String, ConfigError> {
    let fail = |what: &str, e: std::io::Error| ConfigError(format!("cannot {what} {}: {e}", path.display()));
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let mut bytes = [0u8; 32];
    rand::rng().fill_bytes(&mut bytes);
    let token = hex::encode(bytes);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "token".into());
    let temp = dir.join(format!(".{name}.{}.{:016x}.tmp", std::process::id(), rand::rng().next_u64()));
    let written = (|| {
        let mut f = std::fs::OpenOptions::new().write(true).create_new(true).mode(0o600).open(&temp)?;
        f.write_all(format!("{token}\n").as_bytes())?;
        f.sync_all()
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&temp);
        return Err(fail("write the admin token file", e));
    }
    let linked = std::fs::hard_link(&temp, path);
    let outcome = match linked {
        Ok(()) => Ok(token),
        // Another prrd wrote it in the meantime: use its token.
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => read_token(path, "admin"),
        // A file system without hard links: rename (which would replace a racing writer's file).
        Err(_) => std::fs::rename(&temp, path).map(|()| token).map_err(|e| fail("write the admin token file", e)),
    };
    let _ = std::fs::remove_file(&temp);
    if let Ok(d) = std::fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    outcome
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn which_calls_need_which_token() {
        for p in [
            "/prr.v1.Models/LoadModel",
            "/prr.v1.Models/UnloadModel",
            "/prr.v1.Models/ReloadModel",
            "/prr.v1.Training/SubmitJob",
            "/prr.v1.Training/ListJobs",
            "prr.v1.Training/CancelJob",
            "/prr.v1.Training/ResumeJob",
        ] {
            assert!(needs_admin(p), "{p}");
        }
        for p in [
            "/prr.v1.Models/ListModels",
            "/prr.v1.Models/GetModel",
            "/grpc.health.v1.Health/Check",
            "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
            "/grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
        ] {
            assert_eq!(access(p), Access::Open, "{p}");
        }
        assert_eq!(access("/prr.v1.Policy/GetAction"), Access::Policy);
        assert_eq!(access("/prr.v1.Policy/StreamActions"), Access::Policy);
    }

    #[test]
    fn tokens_are_checked() {
        let open = Auth::new("admin-secret", None, PathBuf::from("/data/admin.token"));
        let closed = Auth::new("admin-secret", Some("policy-secret"), PathBuf::from("/data/admin.token"));
        let status = |e: AuthError| tonic::Status::from(crate::api::status::ApiError::from(e));
        let code = |r: Result<(), AuthError>| r.map_err(|e| status(e).code());
        let unauth = Err(tonic::Code::Unauthenticated);
        // A Training call without a token.
        let e = status(open.check(access("/prr.v1.Training/SubmitJob"), None).unwrap_err());
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        assert!(e.message().contains("admin token"), "{}", e.message());
        assert!(!e.message().contains("/data") && !e.message().contains(".token"), "{}", e.message());
        assert_eq!(code(open.check(Access::Admin, Some(b"Bearer admin-secret"))), Ok(()));
        assert_eq!(code(open.check(Access::Admin, Some(b"bearer  admin-secret "))), Ok(()));
        assert_eq!(code(open.check(Access::Admin, Some(b"Bearer admin-secreT"))), unauth);
        assert_eq!(code(open.check(Access::Admin, Some(b"admin-secret"))), unauth);
        assert_eq!(code(open.check(Access::Admin, Some(b"Bearer "))), unauth);
        assert_eq!(code(closed.check(Access::Admin, Some(b"Bearer policy-secret"))), unauth);
        assert_eq!(code(open.check(Access::Policy, None)), Ok(()));
        assert_eq!(code(closed.check(Access::Policy, None)), unauth);
        assert_eq!(code(closed.check(Access::Policy, Some(b"Bearer policy-secret"))), Ok(()));
        assert_eq!(code(closed.check(Access::Policy, Some(b"Bearer admin-secret"))), Ok(()));
        assert_eq!(code(closed.check(Access::Policy, Some(b"Bearer nope"))), unauth);
        assert_eq!(code(closed.check(Access::Open, None)), Ok(()));
        // Games: the environment token or the admin token, never the policy token.
        assert_eq!(access("/prr.v1.Environments/Attach"), Access::Environment);
        let games = Auth::new("admin-secret", Some("policy-secret"), PathBuf::new()).with_env_token("env-secret");
        assert_eq!(code(games.check(Access::Environment, Some(b"Bearer env-secret"))), Ok(()));
        assert_eq!(code(games.check(Access::Environment, Some(b"Bearer admin-secret"))), Ok(()));
        assert_eq!(code(games.check(Access::Environment, Some(b"Bearer policy-secret"))), unauth);
        assert_eq!(code(games.check(Access::Environment, None)), unauth);
        assert_eq!(code(games.check(Access::Admin, Some(b"Bearer env-secret"))), unauth);
        assert_eq!(code(open.check(Access::Environment, Some(b"Bearer env-secret"))), unauth);
        assert!(same(&digest(b"a"), &digest(b"a")) && !same(&digest(b"a"), &digest(b"b")));
    }

    #[test]
    fn the_token_file_is_written_once_with_mode_0600() {
        let dir = std::env::temp_dir().join(format!("prrd-auth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(ADMIN_TOKEN_FILE);
        let _ = std::fs::remove_file(&path);
        let token = create_token_file(&path).unwrap();
        assert_eq!(token.len(), 64);
        assert!(token.bytes().all(|b| b.is_ascii_hexdigit()));
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
        assert_eq!(read_token(&path, "admin").unwrap(), token);
        // A second writer keeps the first token.
        assert_eq!(create_token_file(&path).unwrap(), token);
        let leftovers = std::fs::read_dir(&dir).unwrap().filter(|e| e.is_ok()).count();
        assert_eq!(leftovers, 1, "only the token file remains");
        std::fs::write(&path, " \n").unwrap();
        assert!(read_token(&path, "admin").unwrap_err().0.contains("empty"));
        // Readable by others: not a secret, a configuration error.
        std::fs::write(&path, "a-token\n").unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o640)).unwrap();
        let err = read_token(&path, "admin").unwrap_err().0;
        assert!(err.contains("mode 640") && err.contains("chmod 600"), "{err}");
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(read_token(&path, "admin").unwrap(), "a-token");
        std::fs::remove_dir_all(dir).unwrap();
    }
}
