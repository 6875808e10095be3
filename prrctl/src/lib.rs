//! prrctl: the command-line client of prrd. Every command writes its output to a `Write` so that
//! tests can read it; `main` passes stdout.
use std::io::Write;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand};
use tonic::transport::Channel;

pub mod act;
pub mod attach;
pub mod bench;
pub mod game;
pub mod jobs;
pub mod json;
pub mod models;
pub mod remote;

pub use remote::{AuthedChannel, BearerToken, Remote};

/// The daemon's default address.
pub const DEFAULT_ADDR: &str = "http://127.0.0.1:50051";

/// prrctl: talk to a running prrd.
#[derive(Debug, Parser)]
#[command(name = "prrctl", version, about)]
pub struct Cli {
    /// The daemon's gRPC address (`host:port` or `http://host:port`).
    #[arg(long, global = true, env = "PRRCTL_ADDR", default_value = DEFAULT_ADDR)]
    pub addr: String,
    /// Prints JSON instead of readable text.
    #[arg(long, global = true)]
    pub json: bool,
    /// Token sent as `authorization: Bearer` (the admin token for models load/unload/reload;
    /// the policy token, if prrd needs one, for act and bench). Without --token and --token-file,
    /// prrctl reads prrd's default token file ($XDG_STATE_HOME/prrd/admin.token, else
    /// ~/.local/state/prrd/admin.token) for a daemon on a loopback address, if the file exists.
    #[arg(long, global = true, env = "PRRCTL_TOKEN", hide_env_values = true, value_name = "TOKEN")]
    pub token: Option<String>,
    /// File holding the token (e.g. prrd's admin.token); --token wins over it.
    #[arg(long, global = true, env = "PRRCTL_TOKEN_FILE", value_name = "FILE")]
    pub token_file: Option<PathBuf>,
    /// PEM certificate(s) to trust for TLS instead of the system's roots: a CA, or prrd's own
    /// self-signed certificate. A `host:port` address then means https://.
    #[arg(long, global = true, env = "PRRCTL_TLS_CA", value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// Name to check prrd's TLS certificate against, instead of the address's host.
    #[arg(long, global = true, env = "PRRCTL_TLS_DOMAIN", value_name = "NAME")]
    pub tls_domain: Option<String>,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// prrctl's commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// The model registry: ls, show, load, unload, reload.
    #[command(subcommand)]
    Models(ModelsCommand),
    /// Asks for an action (or one per line of --obs-file).
    Act(act::ActArgs),
    /// Checks the daemon's health (grpc.health.v1).
    Health {
        /// The service to check; empty for the whole daemon.
        #[arg(long, default_value = "")]
        service: String,
    },
    /// Puts load on the daemon and reports throughput and latency, with a bare health check
    /// measured in the same run as the floor.
    Bench(bench::BenchArgs),
    /// Training jobs: submit, ls, show, watch, cancel.
    #[command(subcommand)]
    Jobs(jobs::JobsCommand),
    /// Runs one of the engine's environments as a game attached to a job (remote environments).
    Attach(game::AttachArgs),
}

/// `prrctl models ...`.
#[derive(Debug, Subcommand)]
pub enum ModelsCommand {
    /// Lists the served models.
    Ls,
    /// Shows one model version's manifest: levels, modules, masks, tasks, weights, provenance.
    Show(NameVersion),
    /// Loads a model (every version, or one) from the daemon's models root.
    Load(NameVersion),
    /// Stops serving a model (every version, or one).
    Unload(NameVersion),
    /// Rescans the models root for new versions (of one model, or of all).
    Reload {
        /// The model; all models when absent.
        name: Option<String>,
    },
}

/// A model name and an optional version.
#[derive(Debug, Args)]
pub struct NameVersion {
    /// The model's name.
    pub name: String,
    /// The version; 0 means latest (for show) or all (for load and unload).
    #[arg(long, default_value_t = 0)]
    pub version: u32,
}

/// Opens a channel to the daemon, without a token (`https://` trusts the system's roots). The
/// commands use [`Remote::connect`] instead, which sends the token.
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

/// Runs a command, writing its output to `out`. The returned code is the process exit code.
pub async fn run(cli: Cli, out: &mut dyn Write) -> anyhow::Result<i32> {
    // Every command connects through `remote`: address, TLS and token.
    let remote = Remote::from_cli(&cli)?;
    match cli.command {
        Command::Models(cmd) => models::run(&remote, cli.json, cmd, out).await,
        Command::Act(args) => act::run(&remote, cli.json, args, out).await,
        Command::Health { service } => {
            let channel = remote.connect().await?;
            let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
            let r = health
                .check(tonic_health::pb::HealthCheckRequest { service: service.clone() })
                .await
                .map_err(|s| status_error("Health/Check", s))?
                .into_inner();
            let status = r.status().as_str_name();
            if cli.json {
                writeln!(out, "{}", serde_json::json!({ "service": service, "status": status }))?;
            } else {
                writeln!(out, "{status}")?;
            }
            Ok(if r.status() == tonic_health::pb::health_check_response::ServingStatus::Serving { 0 } else { 1 })
        }
        Command::Bench(args) => bench::run(&remote, cli.json, args, out).await,
        Command::Jobs(cmd) => jobs::run(&remote, cli.json, cmd, out).await,
        Command::Attach(args) => game::run(&remote, cli.json, args, out).await,
    }
}

/// Reads a file of numbers, or `-` for stdin: one observation per non-empty line, numbers
/// separated by commas or white space.
pub fn read_observations(path: &PathBuf) -> anyhow::Result<Vec<Vec<f32>>> {
    let text = if path.as_os_str() == "-" {
        std::io::read_to_string(std::io::stdin()).context("reading stdin")?
    } else {
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?
    };
    let rows: Vec<Vec<f32>> = text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.trim_start().starts_with('#'))
        .enumerate()
        .map(|(i, l)| parse_numbers(l).with_context(|| format!("{} line {}", path.display(), i + 1)))
        .collect::<anyhow::Result<_>>()?;
    anyhow::ensure!(!rows.is_empty(), "{} holds no observation", path.display());
    Ok(rows)
}

/// Parses `0.1,0.2 0.3` into numbers.
pub fn parse_numbers(s: &str) -> anyhow::Result<Vec<f32>> {
    s.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|t| !t.is_empty())
        .map(|t| t.parse::<f32>().with_context(|| format!("`{t}` is not a number")))
        .collect()
}
