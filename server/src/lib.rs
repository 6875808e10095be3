//! prr-server: `prrd`, the daemon that serves PRR policies over gRPC.
//!
//! - [`config`]: options of `prrd serve` (flags, `PRRD_*` variables, TOML file, defaults).
//! - [`registry`]: the served model versions; [`batcher`]: micro-batched inference threads.
//! - [`actions`]: the Policy domain; [`api`]: the gRPC handlers, conversions and call layer.
//! - [`jobs`]: training jobs (pool, SQLite job store, checkpoints, new versions).
//! - [`daemon`]: serving, health, reflection, metrics, SIGHUP rescans and draining shutdown.
pub mod actions;
pub mod api;
pub mod auth;
pub mod batcher;
pub mod cli;
pub mod config;
pub mod daemon;
pub mod engine_cmds;
pub mod error;
pub mod jobs;
pub mod logging;
pub mod metrics;
pub mod registry;
pub mod tls;
