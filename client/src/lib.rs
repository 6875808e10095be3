//! prr-client: the Rust client library of prrd, with no engine and no native library. It holds
//! the connection ([`Remote`]: the address or the replicas, TLS and the bearer token; [`balance`]),
//! the policy calls ([`Policy`], retried on another replica: [`retry`]; [`ActionStream`]), [`attach`] (a game's environments feeding a training job) and the protocol's
//! domain types (re-exported from prr-types). prrctl, the command line, is built on it.
use tonic::transport::Channel;

pub mod attach;
pub mod balance;
pub mod policy;
pub mod remote;
pub mod retry;
pub mod stream;

pub use policy::Policy;
pub use prr_types::remote::InstanceStep;
pub use prr_types::space::{Action, ActionSpace};
pub use remote::{AuthedChannel, BearerToken, Remote, RemoteOptions, TlsOptions};
pub use retry::{Counters, RetryPolicy};
pub use stream::ActionStream;

/// The daemon's default address.
pub const DEFAULT_ADDR: &str = "http://127.0.0.1:50051";

/// Opens a channel to the daemon, without a token (`https://` trusts the system's roots). Most
/// callers use [`Remote::connect`] instead, which sends the token.
pub async fn connect(addr: &str) -> anyhow::Result<Channel> {
    Remote::new(addr)?.channel().await
}

/// Turns a failed call into an error that says which call and why.
pub fn status_error(what: &str, s: tonic::Status) -> anyhow::Error {
    let hint = if s.code() == tonic::Code::Unauthenticated {
        "; give prrctl the token with --token or --token-file (or PRRCTL_TOKEN, PRRCTL_TOKEN_FILE)"
    } else {
        ""
    };
    anyhow::anyhow!("{what}: {} ({:?}){hint}", s.message(), s.code())
}
