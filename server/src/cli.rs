//! The `prrd` command line: `serve` plus the engine subcommands (`commands`).
use std::process::ExitCode;
use std::sync::LazyLock;

use clap::{Parser, Subcommand};

#[cfg(feature = "train")]
use crate::commands::{self, EngineCommand};
use crate::config::ServeArgs;
use crate::daemon::{Daemon, StartError};

/// `EX_USAGE`: the exit code of configuration errors.
pub const EXIT_CONFIG: u8 = 64;

/// The cargo features of prr-server this binary was built with.
pub const FEATURES: &[&str] = &[
    #[cfg(feature = "train")]
    "train",
];

/// What `prrd --version` prints after the name: the version, the git revision of the build and
/// its features (`none: serving only` for a build without `train`).
pub static VERSION: LazyLock<String> = LazyLock::new(|| {
    let features = if FEATURES.is_empty() { "none: serving only".to_string() } else { FEATURES.join(",") };
    format!("{} ({}; features: {features})", env!("CARGO_PKG_VERSION"), prr_engine::artifact::GIT_REVISION)
});

/// prrd: the Policy Residual Representation daemon.
#[derive(Debug, Parser)]
#[command(name = "prrd", version = VERSION.as_str(), about)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// How duration options are written, under `prrd serve --help`.
const DURATIONS: &str = "Options ending in _secs, _ms or _us take a plain number in that unit or a duration such as \
                         500ms, 2m or 1h30m; --job-retention takes a duration such as 30d, or 0.";

/// prrd's subcommands.
// The engine commands' arguments (the experiments') are larger than `Serve`'s box: one value,
// parsed once per process, so its size does not matter (clap cannot flatten a boxed enum).
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serves PRR models over gRPC (prr.v1.Policy, prr.v1.Models, health, reflection) and
    /// Prometheus metrics. Options come from flags, then PRRD_* variables, then --config.
    // Boxed: the options are far larger than the other variants (clippy::large_enum_variant).
    #[command(after_help = DURATIONS)]
    Serve(Box<ServeArgs>),
    /// Prints the configuration reference (docs/configuration.md) in Markdown.
    #[command(hide = true)]
    ConfigReference,
    /// Engine work run locally, without a daemon.
    #[cfg(feature = "train")]
    #[command(flatten)]
    Engine(EngineCommand),
}

/// Parses the process arguments and runs; usage and configuration errors exit with 64.
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) if e.use_stderr() => {
            let _ = e.print();
            return ExitCode::from(EXIT_CONFIG);
        }
        Err(e) => {
            // --help and --version.
            let _ = e.print();
            return ExitCode::SUCCESS;
        }
    };
    match cli.command {
        Command::Serve(args) => serve(*args),
        Command::ConfigReference => {
            print!("{}", crate::config::reference::markdown());
            ExitCode::SUCCESS
        }
        #[cfg(feature = "train")]
        Command::Engine(cmd) => match commands::run(cmd) {
            Ok(code) => ExitCode::from(u8::try_from(code).unwrap_or(1)),
            Err(e) => {
                eprintln!("prrd: {e:#}");
                ExitCode::FAILURE
            }
        },
    }
}

/// `prrd serve`.
pub fn serve(args: ServeArgs) -> ExitCode {
    let config = match args.resolve() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("prrd: {e}");
            return ExitCode::from(EXIT_CONFIG);
        }
    };
    if let Err(e) = crate::telemetry::logging::init(&config.log, config.log_format) {
        eprintln!("prrd: {e}");
        return ExitCode::from(EXIT_CONFIG);
    }
    let runtime = match tokio::runtime::Builder::new_multi_thread().enable_all().thread_name("prrd-io").build() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("prrd: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    let outcome = runtime.block_on(async move {
        // Signals are registered before loading so that an early SIGTERM is not lost.
        let shutdown = shutdown_signal().map_err(|e| StartError::Other(e.into()))?;
        let daemon = Daemon::bind(config).await?;
        tracing::info!(listen = %daemon.local_addr(), "prrd serving");
        daemon.run(shutdown).await.map_err(StartError::Other)
    });
    match outcome {
        Ok(()) => ExitCode::SUCCESS,
        Err(StartError::Config(e)) => {
            eprintln!("prrd: {e}");
            ExitCode::from(EXIT_CONFIG)
        }
        Err(StartError::Other(e)) => {
            // Logging is set up by now; JSON log collectors get this too.
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Resolves on the first SIGTERM or SIGINT.
fn shutdown_signal() -> std::io::Result<impl std::future::Future<Output = ()> + Send> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = signal(SignalKind::terminate())?;
    let mut int = signal(SignalKind::interrupt())?;
    Ok(async move {
        tokio::select! {
            _ = term.recv() => tracing::info!("SIGTERM"),
            _ = int.recv() => tracing::info!("SIGINT"),
        }
    })
}
