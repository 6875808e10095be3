//! prr-server: `prrd`, the daemon that serves PRR policies over gRPC and trains new ones.
//!
//! - [`config`]: options of `prrd serve` (flags, `PRRD_*` variables, TOML file, defaults),
//!   assembled from each component's own configuration.
//! - [`serving`]: the served model versions, micro-batched inference and the action query.
//! - [`jobs`]: training jobs (pool, SQLite job store, checkpoints, recovery, new versions).
//! - [`api`]: the gRPC handlers, their conversions, the one mapping of errors to statuses, the
//!   call layer, tokens, deadlines and TLS.
//! - [`telemetry`]: metrics and logging.
//! - [`commands`]: `prrd experiment`, `env`, `bench` and `eval`.
//! - [`datadir`]: the lock that keeps one daemon per data folder.
//! - [`daemon`]: the wiring of `prrd serve`; [`cli`]: the command line.
pub mod api;
pub mod cli;
pub mod commands;
pub mod config;
pub mod daemon;
pub mod datadir;
pub mod jobs;
pub mod remote;
pub mod serving;
pub mod telemetry;
