//! Logging through `tracing`: one filter (EnvFilter syntax) and a plain or JSON format. h2,
//! hyper, tower and tonic's transport stay at `warn` unless the filter names them.
use serde::{Deserialize, Serialize};
use tracing_subscriber::EnvFilter;

use crate::config::check::ConfigError;

/// Default log filter (h2, hyper and tower stay quiet unless asked for).
pub const DEFAULT_LOG: &str = "info";

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Plain,
    /// One JSON object per line.
    Json,
}

/// Targets that are noisy at `info` and below.
const QUIET: [&str; 5] = ["h2", "hyper", "hyper_util", "tower", "tonic"];

/// Installs the global subscriber (writing to stderr); a no-op if one is already installed.
pub fn init(filter: &str, format: LogFormat) -> Result<(), ConfigError> {
    let mut directives: Vec<String> =
        QUIET.iter().filter(|t| !filter.contains(*t)).map(|t| format!("{t}=warn")).collect();
    directives.push(filter.to_string());
    let filter =
        EnvFilter::try_new(directives.join(",")).map_err(|e| ConfigError(format!("log filter `{filter}`: {e}")))?;
    // Colours only on a terminal: log files and collectors get plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    // Already initialised (tests, embedding) is fine.
    let _ = match format {
        LogFormat::Plain => builder.try_init(),
        LogFormat::Json => builder.json().try_init(),
    };
    Ok(())
}
