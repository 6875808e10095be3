//! `prrd serve` configuration: flags, then `PRRD_*` environment variables, then an optional TOML
//! file, then built-in defaults that need no file. Every option is documented on [`ServeArgs`],
//! which is also what `prrd serve --help` prints.
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use clap::Args;
use serde::Deserialize;

/// Default gRPC listen address.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50051";
/// Default models root.
pub const DEFAULT_MODELS: &str = "models";
/// Default Prometheus metrics address.
pub const DEFAULT_METRICS_LISTEN: &str = "127.0.0.1:9090";
/// Default largest number of observation rows in one inference batch.
pub const DEFAULT_MAX_BATCH_ROWS: usize = 1024;
/// Default longest time, in microseconds, that a queued request waits for a batch to fill.
pub const DEFAULT_MAX_QUEUE_DELAY_US: u64 = 200;
/// Default number of observation rows an inference queue holds before refusing work.
pub const DEFAULT_QUEUE_CAPACITY_ROWS: usize = 65_536;
/// Default time, in microseconds, an idle inference thread spins before it sleeps.
pub const DEFAULT_INFERENCE_SPIN_US: u64 = 1000;
/// Default number of inference threads per model version.
pub const DEFAULT_INFERENCE_THREADS: usize = 1;
/// Default largest gRPC message, in bytes, that the daemon decodes or sends (16 MiB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 16 << 20;
/// Default grace period for calls in flight at shutdown, in seconds.
pub const DEFAULT_GRACE_PERIOD_SECS: f64 = 10.0;
/// Default log filter (h2, hyper and tower stay quiet unless asked for).
pub const DEFAULT_LOG: &str = "info";

/// Options of `prrd serve`. Each is a flag, a `PRRD_*` variable or a key of the TOML file given
/// with `--config` (the key is the flag's name with `_` for `-`), in that order of precedence.
#[derive(Debug, Clone, Default, Args)]
pub struct ServeArgs {
    /// TOML file with any of the options below (keys like `max_batch_rows`). Optional.
    #[arg(long, env = "PRRD_CONFIG", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// gRPC listen address [default: 127.0.0.1:50051].
    #[arg(long, env = "PRRD_LISTEN", value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// Models root, laid out as `<name>/<version>/` [default: models].
    #[arg(long, env = "PRRD_MODELS", value_name = "DIR")]
    pub models: Option<PathBuf>,
    /// Folder for state the daemon writes (tokens, job store)
    /// [default: $XDG_STATE_HOME/prrd, else ~/.local/state/prrd].
    #[arg(long, env = "PRRD_DATA_DIR", value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// Prometheus metrics address, served at /metrics; `off` disables it [default: 127.0.0.1:9090].
    #[arg(long, env = "PRRD_METRICS_LISTEN", value_name = "ADDR|off")]
    pub metrics_listen: Option<String>,
    /// The admin token, needed by LoadModel, UnloadModel, ReloadModel and Training calls; written
    /// with a fresh random token (mode 0600) when the file does not exist
    /// [default: <data_dir>/admin.token].
    #[arg(long, env = "PRRD_ADMIN_TOKEN_FILE", value_name = "FILE")]
    pub admin_token_file: Option<PathBuf>,
    /// A token that Policy calls then need (the admin token works too); without it Policy is open.
    #[arg(long, env = "PRRD_POLICY_TOKEN_FILE", value_name = "FILE")]
    pub policy_token_file: Option<PathBuf>,
    /// PEM certificate chain: the gRPC listener serves TLS (needs --tls-key). Metrics stay plain.
    #[arg(long, env = "PRRD_TLS_CERT", value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "PRRD_TLS_KEY", value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// Largest number of observation rows in one inference batch [default: 1024]. A single
    /// request with more rows runs as a batch of its own.
    #[arg(long, env = "PRRD_MAX_BATCH_ROWS", value_name = "ROWS")]
    pub max_batch_rows: Option<usize>,
    /// Longest time in microseconds a queued request waits for its batch to fill [default: 200].
    /// Only under heavy concurrent load: a request that finds the model idle runs at once.
    #[arg(long, env = "PRRD_MAX_QUEUE_DELAY_US", value_name = "US")]
    pub max_queue_delay_us: Option<u64>,
    /// Rows each model version's inference queue holds; past it calls get RESOURCE_EXHAUSTED
    /// [default: 65536].
    #[arg(long, env = "PRRD_QUEUE_CAPACITY_ROWS", value_name = "ROWS")]
    pub queue_capacity_rows: Option<usize>,
    /// Inference threads (each with its own ONNX Runtime session) per model version [default: 1].
    #[arg(long, env = "PRRD_INFERENCE_THREADS", value_name = "N")]
    pub inference_threads: Option<usize>,
    /// Microseconds an inference thread spins (yielding the core) before it sleeps, when the
    /// load is light (its last batch held one or two requests); 0 sleeps at once. Spinning spares a lone client in a request
    /// loop the thread's wake-up, tens of microseconds, at the cost of CPU while it runs
    /// [default: 1000].
    #[arg(long, env = "PRRD_INFERENCE_SPIN_US", value_name = "US")]
    pub inference_spin_us: Option<u64>,
    /// Largest gRPC message in bytes, received or sent; larger ones are refused with
    /// RESOURCE_EXHAUSTED [default: 16777216].
    #[arg(long, env = "PRRD_MAX_MESSAGE_BYTES", value_name = "BYTES")]
    pub max_message_bytes: Option<usize>,
    /// Seconds that calls in flight get to finish after SIGTERM or SIGINT [default: 10].
    #[arg(long, env = "PRRD_GRACE_PERIOD_SECS", value_name = "SECS")]
    pub grace_period_secs: Option<f64>,
    /// Log filter, in `tracing` EnvFilter syntax (e.g. `info,prr_server=debug`) [default: info].
    #[arg(long, env = "PRRD_LOG", value_name = "FILTER")]
    pub log: Option<String>,
    /// Log format: `plain` or `json` [default: plain].
    #[arg(long, env = "PRRD_LOG_FORMAT", value_name = "FORMAT")]
    pub log_format: Option<LogFormat>,
    /// Training jobs that run at the same time, each on its own thread [default: 1].
    #[arg(long, env = "PRRD_MAX_CONCURRENT_JOBS", value_name = "N")]
    pub max_concurrent_jobs: Option<usize>,
    /// Queued jobs beyond which SubmitJob answers RESOURCE_EXHAUSTED [default: 16].
    #[arg(long, env = "PRRD_MAX_QUEUED_JOBS", value_name = "N")]
    pub max_queued_jobs: Option<usize>,
    /// Largest episode budget of a job, or of one mask of an acquisition [default: 1000000].
    #[arg(long, env = "PRRD_MAX_JOB_EPISODES", value_name = "EPISODES")]
    pub max_job_episodes: Option<u64>,
    /// Seconds between checkpoints of a running job; a restart loses at most this much training
    /// [default: 10].
    #[arg(long, env = "PRRD_JOB_CHECKPOINT_SECS", value_name = "SECS")]
    pub job_checkpoint_secs: Option<f64>,
    /// Nice value (0-19) of job threads, so that serving threads come first [default: 10].
    #[arg(long, env = "PRRD_JOB_NICE", value_name = "NICE")]
    pub job_nice: Option<i32>,
    /// Largest fraction of the time a job trains while serving is busy, in (0, 1]: after an
    /// update during which inference ran, the job pauses so long that it trained at most this
    /// fraction of the time; 1 never pauses [default: 0.25].
    #[arg(long, env = "PRRD_JOB_DUTY_WHILE_SERVING", value_name = "FRACTION")]
    pub job_duty_while_serving: Option<f64>,
}

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Plain,
    /// One JSON object per line.
    Json,
}

/// The optional TOML file: the same options as the flags.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    listen: Option<SocketAddr>,
    models: Option<PathBuf>,
    data_dir: Option<PathBuf>,
    metrics_listen: Option<String>,
    admin_token_file: Option<PathBuf>,
    policy_token_file: Option<PathBuf>,
    tls_cert: Option<PathBuf>,
    tls_key: Option<PathBuf>,
    max_batch_rows: Option<usize>,
    max_queue_delay_us: Option<u64>,
    queue_capacity_rows: Option<usize>,
    inference_threads: Option<usize>,
    inference_spin_us: Option<u64>,
    max_message_bytes: Option<usize>,
    grace_period_secs: Option<f64>,
    log: Option<String>,
    log_format: Option<LogFormat>,
    max_concurrent_jobs: Option<usize>,
    max_queued_jobs: Option<usize>,
    max_job_episodes: Option<u64>,
    job_checkpoint_secs: Option<f64>,
    job_nice: Option<i32>,
    job_duty_while_serving: Option<f64>,
}

/// How requests are batched for inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchConfig {
    /// Largest number of rows in a batch.
    pub max_batch_rows: usize,
    /// Longest wait for a batch to fill under load.
    pub max_queue_delay: Duration,
    /// Rows the queue holds before refusing work.
    pub queue_capacity_rows: usize,
    /// Inference threads per model version.
    pub inference_threads: usize,
    /// How long an idle inference thread spins before it sleeps.
    pub spin: Duration,
}

impl Default for BatchConfig {
    fn default() -> Self {
        BatchConfig {
            max_batch_rows: DEFAULT_MAX_BATCH_ROWS,
            max_queue_delay: Duration::from_micros(DEFAULT_MAX_QUEUE_DELAY_US),
            queue_capacity_rows: DEFAULT_QUEUE_CAPACITY_ROWS,
            inference_threads: DEFAULT_INFERENCE_THREADS,
            spin: Duration::from_micros(DEFAULT_INFERENCE_SPIN_US),
        }
    }
}

/// The resolved configuration of `prrd serve`.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// gRPC listen address.
    pub listen: SocketAddr,
    /// Models root.
    pub models: PathBuf,
    /// Folder for state the daemon writes.
    pub data_dir: PathBuf,
    /// Metrics address, or `None` when disabled.
    pub metrics_listen: Option<SocketAddr>,
    /// The admin token file (created on start if missing).
    pub admin_token_file: PathBuf,
    /// The policy token file, if Policy calls need a token.
    pub policy_token_file: Option<PathBuf>,
    /// TLS certificate and key of the gRPC listener, if it serves TLS.
    pub tls: Option<crate::tls::TlsFiles>,
    /// Batching of inference.
    pub batch: BatchConfig,
    /// Largest gRPC message in bytes.
    pub max_message_bytes: usize,
    /// Time given to calls in flight at shutdown.
    pub grace_period: Duration,
    /// Log filter.
    pub log: String,
    /// Log format.
    pub log_format: LogFormat,
    /// Training jobs.
    pub jobs: crate::jobs::JobsConfig,
}

/// A configuration that cannot be used; `prrd` exits with code 64 on it.
#[derive(Debug, thiserror::Error)]
#[error("configuration: {0}")]
pub struct ConfigError(pub String);

impl ServeConfig {
    /// Defaults for everything, for tests and embedding: models from `models`, data in `data_dir`,
    /// an ephemeral gRPC port and no metrics endpoint.
    pub fn for_tests(models: &Path, data_dir: &Path) -> Self {
        ServeConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            models: models.to_path_buf(),
            data_dir: data_dir.to_path_buf(),
            metrics_listen: None,
            admin_token_file: data_dir.join(crate::auth::ADMIN_TOKEN_FILE),
            policy_token_file: None,
            tls: None,
            batch: BatchConfig::default(),
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            grace_period: Duration::from_secs_f64(DEFAULT_GRACE_PERIOD_SECS),
            log: DEFAULT_LOG.to_string(),
            log_format: LogFormat::Plain,
            jobs: crate::jobs::JobsConfig { checkpoint_every: Duration::from_millis(200), ..Default::default() },
        }
    }
}

impl ServeArgs {
    /// Resolves flags and environment (already merged by clap), the TOML file and defaults.
    pub fn resolve(self) -> Result<ServeConfig, ConfigError> {
        let file = match &self.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| ConfigError(format!("cannot read {}: {e}", path.display())))?;
                toml::from_str::<FileConfig>(&text).map_err(|e| ConfigError(format!("{}: {e}", path.display())))?
            }
            None => FileConfig::default(),
        };
        let listen = match self.listen.or(file.listen) {
            Some(a) => a,
            None => DEFAULT_LISTEN.parse().map_err(|e| ConfigError(format!("default listen address: {e}")))?,
        };
        let metrics_listen = parse_metrics_listen(
            &self.metrics_listen.or(file.metrics_listen).unwrap_or(DEFAULT_METRICS_LISTEN.into()),
        )?;
        let batch = BatchConfig {
            max_batch_rows: positive(
                "max_batch_rows",
                self.max_batch_rows.or(file.max_batch_rows),
                DEFAULT_MAX_BATCH_ROWS,
            )?,
            max_queue_delay: Duration::from_micros(
                self.max_queue_delay_us.or(file.max_queue_delay_us).unwrap_or(DEFAULT_MAX_QUEUE_DELAY_US),
            ),
            queue_capacity_rows: positive(
                "queue_capacity_rows",
                self.queue_capacity_rows.or(file.queue_capacity_rows),
                DEFAULT_QUEUE_CAPACITY_ROWS,
            )?,
            inference_threads: positive(
                "inference_threads",
                self.inference_threads.or(file.inference_threads),
                DEFAULT_INFERENCE_THREADS,
            )?,
            spin: Duration::from_micros(
                self.inference_spin_us.or(file.inference_spin_us).unwrap_or(DEFAULT_INFERENCE_SPIN_US),
            ),
        };
        if batch.inference_threads > 64 {
            return Err(ConfigError(format!("inference_threads is {}, at most 64", batch.inference_threads)));
        }
        let max_message_bytes = positive(
            "max_message_bytes",
            self.max_message_bytes.or(file.max_message_bytes),
            DEFAULT_MAX_MESSAGE_BYTES,
        )?;
        let grace = self.grace_period_secs.or(file.grace_period_secs).unwrap_or(DEFAULT_GRACE_PERIOD_SECS);
        let grace_period = Duration::try_from_secs_f64(grace)
            .map_err(|_| ConfigError(format!("grace_period_secs is {grace}, must be a number of seconds >= 0")))?;
        let data_dir = match self.data_dir.or(file.data_dir) {
            Some(d) => d,
            None => default_data_dir()?,
        };
        let admin_token_file = self
            .admin_token_file
            .or(file.admin_token_file)
            .unwrap_or_else(|| data_dir.join(crate::auth::ADMIN_TOKEN_FILE));
        let tls = match (self.tls_cert.or(file.tls_cert), self.tls_key.or(file.tls_key)) {
            (Some(cert), Some(key)) => Some(crate::tls::TlsFiles { cert, key }),
            (None, None) => None,
            (Some(_), None) => return Err(ConfigError("tls_cert is given without tls_key (--tls-key)".into())),
            (None, Some(_)) => return Err(ConfigError("tls_key is given without tls_cert (--tls-cert)".into())),
        };
        let jobs = jobs_config(
            self.max_concurrent_jobs.or(file.max_concurrent_jobs),
            self.max_queued_jobs.or(file.max_queued_jobs),
            self.max_job_episodes.or(file.max_job_episodes),
            self.job_checkpoint_secs.or(file.job_checkpoint_secs),
            self.job_nice.or(file.job_nice),
            self.job_duty_while_serving.or(file.job_duty_while_serving),
        )?;
        Ok(ServeConfig {
            listen,
            models: self.models.or(file.models).unwrap_or_else(|| PathBuf::from(DEFAULT_MODELS)),
            data_dir,
            metrics_listen,
            admin_token_file,
            policy_token_file: self.policy_token_file.or(file.policy_token_file),
            tls,
            batch,
            max_message_bytes,
            grace_period,
            log: self.log.or(file.log).unwrap_or_else(|| DEFAULT_LOG.to_string()),
            log_format: self.log_format.or(file.log_format).unwrap_or_default(),
            jobs,
        })
    }
}

/// `$XDG_STATE_HOME/prrd`, else `$HOME/.local/state/prrd`.
fn default_data_dir() -> Result<PathBuf, ConfigError> {
    if let Some(state) = std::env::var_os("XDG_STATE_HOME").filter(|s| !s.is_empty()) {
        return Ok(PathBuf::from(state).join("prrd"));
    }
    match std::env::var_os("HOME").filter(|s| !s.is_empty()) {
        Some(home) => Ok(PathBuf::from(home).join(".local/state/prrd")),
        None => Err(ConfigError("no --data-dir given and neither XDG_STATE_HOME nor HOME is set".into())),
    }
}

fn parse_metrics_listen(s: &str) -> Result<Option<SocketAddr>, ConfigError> {
    if s.eq_ignore_ascii_case("off") || s.is_empty() {
        return Ok(None);
    }
    s.parse().map(Some).map_err(|e| ConfigError(format!("metrics_listen `{s}`: {e} (an address or `off`)")))
}

fn jobs_config(
    concurrent: Option<usize>,
    queued: Option<usize>,
    episodes: Option<u64>,
    checkpoint_secs: Option<f64>,
    nice: Option<i32>,
    duty: Option<f64>,
) -> Result<crate::jobs::JobsConfig, ConfigError> {
    use crate::jobs::*;
    let secs = checkpoint_secs.unwrap_or(DEFAULT_JOB_CHECKPOINT_SECS);
    let checkpoint_every = Duration::try_from_secs_f64(secs)
        .ok()
        .filter(|d| !d.is_zero())
        .ok_or_else(|| ConfigError(format!("job_checkpoint_secs is {secs}, must be a number of seconds > 0")))?;
    let nice = nice.unwrap_or(DEFAULT_JOB_NICE);
    if !(0..=19).contains(&nice) {
        return Err(ConfigError(format!("job_nice is {nice}, must be in 0..=19")));
    }
    let max_episodes = episodes.unwrap_or(DEFAULT_MAX_JOB_EPISODES);
    if max_episodes == 0 {
        return Err(ConfigError("max_job_episodes must be at least 1".into()));
    }
    let duty_while_serving = duty.unwrap_or(DEFAULT_JOB_DUTY_WHILE_SERVING);
    if !(duty_while_serving > 0.0 && duty_while_serving <= 1.0) {
        return Err(ConfigError(format!("job_duty_while_serving is {duty_while_serving}, must be in (0, 1]")));
    }
    Ok(JobsConfig {
        max_concurrent: positive("max_concurrent_jobs", concurrent, DEFAULT_MAX_CONCURRENT_JOBS)?,
        max_queued: positive("max_queued_jobs", queued, DEFAULT_MAX_QUEUED_JOBS)?,
        max_episodes,
        checkpoint_every,
        nice,
        duty_while_serving,
    })
}

fn positive(name: &str, v: Option<usize>, default: usize) -> Result<usize, ConfigError> {
    match v {
        Some(0) => Err(ConfigError(format!("{name} must be at least 1"))),
        Some(n) => Ok(n),
        None => Ok(default),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_beat_file_beats_defaults() {
        let dir = std::env::temp_dir().join(format!("prrd-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("prrd.toml");
        std::fs::write(&file, "max_batch_rows = 64\nmax_queue_delay_us = 7\nmetrics_listen = \"off\"\n").unwrap();
        let args = ServeArgs {
            config: Some(file.clone()),
            max_batch_rows: Some(32),
            data_dir: Some(dir.clone()),
            ..ServeArgs::default()
        };
        let c = args.resolve().unwrap();
        assert_eq!(c.batch.max_batch_rows, 32);
        assert_eq!(c.batch.max_queue_delay, Duration::from_micros(7));
        assert_eq!(c.metrics_listen, None);
        assert_eq!(c.listen, DEFAULT_LISTEN.parse().unwrap());
        assert_eq!(c.batch.queue_capacity_rows, DEFAULT_QUEUE_CAPACITY_ROWS);
        std::fs::write(&file, "max_batch = 64\n").unwrap();
        let err = ServeArgs { config: Some(file), data_dir: Some(dir.clone()), ..ServeArgs::default() }.resolve();
        assert!(err.unwrap_err().0.contains("max_batch"));
        let err = ServeArgs { max_batch_rows: Some(0), data_dir: Some(dir.clone()), ..ServeArgs::default() }.resolve();
        assert!(err.unwrap_err().0.contains("at least 1"));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn token_files_default_to_the_data_dir_and_tls_needs_both_files() {
        let dir = PathBuf::from("/nonexistent/prrd-data");
        let c = ServeArgs { data_dir: Some(dir.clone()), ..ServeArgs::default() }.resolve().unwrap();
        assert_eq!(c.admin_token_file, dir.join("admin.token"));
        assert_eq!((c.policy_token_file, c.tls), (None, None));
        let cert = Some(PathBuf::from("cert.pem"));
        let err = ServeArgs { data_dir: Some(dir.clone()), tls_cert: cert.clone(), ..ServeArgs::default() }.resolve();
        assert!(err.unwrap_err().0.contains("--tls-key"));
        let key = Some(PathBuf::from("key.pem"));
        let err = ServeArgs { data_dir: Some(dir.clone()), tls_key: key.clone(), ..ServeArgs::default() }.resolve();
        assert!(err.unwrap_err().0.contains("--tls-cert"));
        let c = ServeArgs { data_dir: Some(dir), tls_cert: cert, tls_key: key, ..ServeArgs::default() }.resolve();
        assert_eq!(c.unwrap().tls.unwrap().key, PathBuf::from("key.pem"));
    }
}
