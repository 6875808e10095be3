//! prr-server: `prrd`, the daemon that serves PRR policies over gRPC, trains new ones and hosts
//! the games whose environments feed training jobs.
//!
//! - [`config`]: options of `prrd serve` (flags, `PRRD_*` variables, TOML file, defaults),
//!   assembled from each component's own configuration.
//! - [`serving`]: the served model versions, micro-batched inference and the action query.
//! - [`jobs`]: training jobs (pool, SQLite job store, progress, checkpoints, recovery,
//!   retention, new versions; jobs on remote environments).
//! - [`remote`]: remote environments: the hub of waiting jobs and attached games, a game's
//!   session, the jobs' `RemoteEnvs`, and the checks of what games send.
//! - [`api`]: the gRPC handlers of `Policy`, `Models`, `Training` and `Environments`, their
//!   conversions, the one mapping of errors to statuses, the call layer, tokens, deadlines,
//!   transport limits and TLS.
//! - [`telemetry`]: metrics and logging.
//! - [`commands`]: `prrd experiment`, `env render`, `bench` (`train`, `pendulum`, `remote`),
//!   `eval` and `plot`.
//! - [`datadir`]: the lock that keeps one daemon per data folder.
//! - [`daemon`]: the wiring of `prrd serve`; [`cli`]: the command line.
//!
//! Feature `train` (on by default) brings [`jobs`], [`remote`], the Training and Environments
//! services and [`commands`], on libtorch and MuJoCo. Without it `prrd` is a serving build on
//! ONNX Runtime alone: Policy, Models, health, reflection and metrics.
pub mod api;
pub mod cli;
#[cfg(feature = "train")]
pub mod commands;
pub mod config;
pub mod daemon;
pub mod datadir;
#[cfg(feature = "train")]
pub mod jobs;
#[cfg(feature = "train")]
pub mod remote;
pub mod serving;
pub mod telemetry;
