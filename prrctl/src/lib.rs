//! prrctl: the command-line client of prrd, on top of [`prr_client`]. Every command writes its
//! output to a `Write` so that tests can read it; `main` passes stdout.
//!
//! The commands that run one of the engine's environments in this process (`attach`, `eval`,
//! `bench remote`, `bench --job-game`) need the cargo feature `builtin-envs`, which links
//! prr-engine (and with it libtorch and MuJoCo); without it they fail with an error that names
//! the feature.
use std::io::Write;
use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Args, Parser, Subcommand};
pub use prr_client::{AuthedChannel, BearerToken, DEFAULT_ADDR, Remote, RemoteOptions, status_error};

pub mod act;
pub mod bench;
#[cfg(feature = "builtin-envs")]
pub mod bench_remote;
pub mod eval;
#[cfg(feature = "builtin-envs")]
pub mod game;
pub mod jobs;
pub mod json;
pub mod models;

/// prrctl: talk to a running prrd.
#[derive(Debug, Parser)]
#[command(name = "prrctl", version, about)]
pub struct Cli {
    /// The daemon's gRPC address (`host:port`, `http://host:port`, `https://host:port`); for
    /// serving replicas, several separated by commas or `dns:///host:port` (every address the
    /// name resolves to): act, eval and bench balance over them and retry on another replica,
    /// health checks each, models ls/show ask one; the commands that change one daemon (models
    /// load/unload/reload, jobs, attach) take one address.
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
    /// measured in the same run as the floor; `bench remote`: training throughput with remote
    /// games (feature `builtin-envs`).
    Bench(bench::BenchArgs),
    /// Training jobs: submit, ls, show, watch, cancel.
    #[command(subcommand)]
    Jobs(jobs::JobsCommand),
    /// Runs one of the engine's environments as a game attached to a job (remote environments;
    /// feature `builtin-envs`).
    Attach(AttachArgs),
    /// Plays episodes of an environment with a served task's actions (GetAction) and prints the
    /// mean return (feature `builtin-envs`).
    Eval(eval::EvalArgs),
}

/// Options of `prrctl attach`.
#[derive(Debug, Args)]
pub struct AttachArgs {
    /// The engine's environment to run (`cartpole` or `fetch-the-key`).
    #[arg(long, default_value = "cartpole")]
    pub builtin: String,
    /// An environment parameter `name=value`; repeatable.
    #[arg(long = "param", value_name = "NAME=VALUE")]
    pub params: Vec<String>,
    /// Instances stepped on this stream.
    #[arg(long, default_value_t = 8)]
    pub envs: usize,
    /// The job to feed.
    #[arg(long, default_value = "")]
    pub job: String,
    /// The remote environment to feed (`remote:NAME` of a job), instead of --job.
    #[arg(long, default_value = "")]
    pub environment: String,
    /// The task (for a job with several remote tasks).
    #[arg(long, default_value = "")]
    pub task: String,
    /// Seed of the instances' random numbers.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Failed attempts in a row before giving up.
    #[arg(long, default_value_t = 10)]
    pub max_attempts: u32,
}

/// `prrctl models ...`.
#[derive(Debug, Subcommand)]
pub enum ModelsCommand {
    /// Lists the served models.
    #[command(visible_alias = "list")]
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

impl Cli {
    /// How to reach the daemon, from the global flags.
    pub fn remote_options(&self) -> RemoteOptions {
        RemoteOptions {
            addr: self.addr.clone(),
            token: self.token.clone(),
            token_file: self.token_file.clone(),
            tls_ca: self.tls_ca.clone(),
            tls_domain: self.tls_domain.clone(),
        }
    }
}

/// The error of a command that runs one of the engine's environments in a prrctl built without
/// them.
#[cfg(not(feature = "builtin-envs"))]
pub fn needs_builtin_envs(command: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "`prrctl {command}` runs one of the engine's environments in this process, and this prrctl was built \
         without them: build it with `cargo build -p prrctl --features builtin-envs`"
    )
}

/// Runs a command, writing its output to `out`. The returned code is the process exit code.
pub async fn run(cli: Cli, out: &mut dyn Write) -> anyhow::Result<i32> {
    // Every command connects through `remote`: address, TLS and token.
    let remote = Remote::from_options(&cli.remote_options())?;
    match cli.command {
        Command::Models(cmd) => models::run(&remote, cli.json, cmd, out).await,
        Command::Act(args) => act::run(&remote, cli.json, args, out).await,
        Command::Health { service } => health(&remote, cli.json, &service, out).await,
        Command::Bench(bench::BenchArgs { what: Some(bench::BenchCommand::Remote(a)), .. }) => {
            remote.require_one("prrctl bench remote")?;
            remote_bench(&remote, cli.json, a, out).await
        }
        Command::Bench(args) => bench::run(&remote, cli.json, args, out).await,
        Command::Jobs(cmd) => {
            remote.require_one("prrctl jobs")?;
            jobs::run(&remote, cli.json, cmd, out).await
        }
        Command::Attach(args) => {
            remote.require_one("prrctl attach")?;
            attach(&remote, cli.json, args, out).await
        }
        Command::Eval(args) => eval::run(&remote, args, out).await,
    }
}

/// `prrctl health`: grpc.health.v1 of the daemon, or of each replica the address names (one line
/// each, `addr STATUS`); exits 0 when every one is SERVING.
async fn health(remote: &Remote, as_json: bool, service: &str, out: &mut dyn Write) -> anyhow::Result<i32> {
    use tonic_health::pb::health_check_response::ServingStatus;
    let several = remote.is_several();
    let mut all_serving = true;
    for replica in remote.replicas().await? {
        let checked = async {
            let mut health = tonic_health::pb::health_client::HealthClient::new(replica.connect().await?);
            let r = health
                .check(tonic_health::pb::HealthCheckRequest { service: service.to_string() })
                .await
                .map_err(|s| status_error("Health/Check", s))?;
            anyhow::Ok(r.into_inner().status())
        };
        let status = match checked.await {
            Ok(s) => s,
            // One replica down is that replica's line; with one address it is the error.
            Err(e) if several => {
                all_serving = false;
                writeln!(out, "{} UNREACHABLE {e:#}", replica.addr)?;
                continue;
            }
            Err(e) => return Err(e),
        };
        all_serving &= status == ServingStatus::Serving;
        let name = status.as_str_name();
        match (as_json, several) {
            (true, false) => writeln!(out, "{}", serde_json::json!({ "service": service, "status": name }))?,
            (true, true) => {
                writeln!(out, "{}", serde_json::json!({ "addr": replica.addr, "service": service, "status": name }))?
            }
            (false, false) => writeln!(out, "{name}")?,
            (false, true) => writeln!(out, "{} {name}", replica.addr)?,
        }
    }
    Ok(if all_serving { 0 } else { 1 })
}

#[cfg(feature = "builtin-envs")]
async fn attach(remote: &Remote, json: bool, args: AttachArgs, out: &mut dyn Write) -> anyhow::Result<i32> {
    game::run(remote, json, args, out).await
}

#[cfg(not(feature = "builtin-envs"))]
async fn attach(_: &Remote, _: bool, _: AttachArgs, _: &mut dyn Write) -> anyhow::Result<i32> {
    Err(needs_builtin_envs("attach"))
}

#[cfg(feature = "builtin-envs")]
async fn remote_bench(
    remote: &Remote,
    json: bool,
    a: bench::BenchRemoteArgs,
    out: &mut dyn Write,
) -> anyhow::Result<i32> {
    bench_remote::run(remote, json, a, out).await
}

#[cfg(not(feature = "builtin-envs"))]
async fn remote_bench(_: &Remote, _: bool, _: bench::BenchRemoteArgs, _: &mut dyn Write) -> anyhow::Result<i32> {
    Err(needs_builtin_envs("bench remote"))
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

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(argv: &[&str]) -> Cli {
        Cli::try_parse_from([&["prrctl"][..], argv].concat()).expect("valid prrctl arguments")
    }

    #[test]
    fn ls_subcommands_accept_list_too() {
        assert!(matches!(parse(&["models", "list"]).command, Command::Models(ModelsCommand::Ls)));
        assert!(matches!(parse(&["models", "ls"]).command, Command::Models(ModelsCommand::Ls)));
        let Command::Jobs(jobs::JobsCommand::Ls { states }) = parse(&["jobs", "list", "--state", "running"]).command
        else {
            panic!("`jobs list` is not `jobs ls`")
        };
        assert_eq!(states, ["running"]);
    }

    #[test]
    fn bench_keeps_its_flags_and_has_remote_as_a_subcommand() {
        let Command::Bench(b) = parse(&["bench", "--concurrency", "64"]).command else { panic!("not bench") };
        assert!(b.concurrency == 64 && b.what.is_none());
        let Command::Bench(b) = parse(&["bench", "remote", "--episodes", "5"]).command else { panic!("not bench") };
        assert!(matches!(b.what, Some(bench::BenchCommand::Remote(r)) if r.episodes == 5));
    }

    /// Without the feature, every command that needs the engine's environments says which
    /// feature it needs, before it connects to anything.
    #[cfg(not(feature = "builtin-envs"))]
    #[tokio::test]
    async fn engine_commands_name_the_feature_they_need() {
        let commands: [&[&str]; 4] = [
            &["attach", "--job", "1"],
            &["eval", "--model", "m", "--task", "t"],
            &["bench", "remote"],
            &["bench", "--job-task", "t", "--job-game", "cartpole"],
        ];
        for argv in commands {
            // A port nothing listens on: the error must come before any connection.
            let cli = parse(&[&["--addr", "127.0.0.1:9"][..], argv].concat());
            let err = run(cli, &mut Vec::new()).await.expect_err("refused").to_string();
            assert!(err.contains("builtin-envs") && err.contains(argv[0]), "{argv:?}: {err}");
        }
    }
}
