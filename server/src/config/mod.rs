//! `prrd serve` configuration: flags, then `PRRD_*` environment variables, then an optional TOML
//! file, then built-in defaults that need no file. Every option is documented on [`ServeArgs`],
//! which is also what `prrd serve --help` prints. Each component checks its own options
//! ([`BatchConfig::new`], [`JobsConfig::new`], [`AuthConfig`], [`TlsFiles::from_options`]); this
//! module only assembles them.
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

pub mod args;
pub mod check;

use args::FileConfig;
pub use args::ServeArgs;
pub use check::{ConfigError, DEFAULT_MAX_MESSAGE_BYTES};

use crate::api::auth::{ADMIN_TOKEN_FILE, AuthConfig};
use crate::api::tls::TlsFiles;
use crate::api::transport::{TransportConfig, TransportOptions};
use crate::jobs::config::{JobsConfig, JobsOptions};
use crate::remote::{RemoteConfig, RemoteOptions};
use crate::serving::batcher::BatchConfig;
use crate::serving::registry::LoadingConfig;
use crate::telemetry::logging::{DEFAULT_LOG, LogFormat};
use check::{duration_or_never, positive};

/// Default gRPC listen address.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50051";
/// Default models root.
pub const DEFAULT_MODELS: &str = "models";
/// Default Prometheus metrics address.
pub const DEFAULT_METRICS_LISTEN: &str = "127.0.0.1:9090";
/// Default grace period for calls in flight at shutdown, in seconds.
pub const DEFAULT_GRACE_PERIOD_SECS: f64 = 10.0;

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
    /// The token files.
    pub auth: AuthConfig,
    /// TLS certificate and key of the gRPC listener, if it serves TLS.
    pub tls: Option<TlsFiles>,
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
    pub jobs: JobsConfig,
    /// Remote environments.
    pub remote: RemoteConfig,
    /// Transport limits of the gRPC listener.
    pub transport: TransportConfig,
    /// How model folders are read and how many versions stay loaded.
    pub loading: LoadingConfig,
}

impl ServeConfig {
    /// Defaults for everything, for tests and embedding: models from `models`, data in `data_dir`,
    /// an ephemeral gRPC port and no metrics endpoint.
    pub fn for_tests(models: &Path, data_dir: &Path) -> Self {
        ServeConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            models: models.to_path_buf(),
            data_dir: data_dir.to_path_buf(),
            metrics_listen: None,
            auth: AuthConfig {
                admin_token_file: data_dir.join(ADMIN_TOKEN_FILE),
                policy_token_file: None,
                env_token_file: None,
            },
            tls: None,
            batch: BatchConfig::default(),
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            grace_period: Duration::from_secs_f64(DEFAULT_GRACE_PERIOD_SECS),
            log: DEFAULT_LOG.to_string(),
            log_format: LogFormat::Plain,
            jobs: JobsConfig { checkpoint_every: Duration::from_millis(200), ..Default::default() },
            remote: RemoteConfig::default(),
            transport: TransportConfig::default(),
            loading: LoadingConfig::default(),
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
        let batch = BatchConfig::new(
            self.max_batch_rows.or(file.max_batch_rows),
            self.max_queue_delay_us.or(file.max_queue_delay_us),
            self.queue_capacity_rows.or(file.queue_capacity_rows),
            self.inference_threads.or(file.inference_threads),
            self.inference_spin_us.or(file.inference_spin_us),
        )?;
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
        let auth = AuthConfig {
            admin_token_file: self
                .admin_token_file
                .or(file.admin_token_file)
                .unwrap_or_else(|| data_dir.join(ADMIN_TOKEN_FILE)),
            policy_token_file: self.policy_token_file.or(file.policy_token_file),
            env_token_file: self.env_token_file.or(file.env_token_file),
        };
        let remote = RemoteConfig::new(
            RemoteOptions {
                step_timeout_ms: self.remote_step_timeout_ms.or(file.remote_step_timeout_ms),
                wait_secs: self.remote_wait_secs.or(file.remote_wait_secs),
                per_connection: self.max_remote_instances_per_connection.or(file.max_remote_instances_per_connection),
                per_job: self.max_remote_instances_per_job.or(file.max_remote_instances_per_job),
            },
            max_message_bytes,
        )?;
        let tls = TlsFiles::from_options(self.tls_cert.or(file.tls_cert), self.tls_key.or(file.tls_key))?;
        let retention = self.job_retention.or(file.job_retention);
        let retention = retention.map(|r| duration_or_never("job_retention", &r)).transpose()?;
        let jobs = JobsConfig::new(JobsOptions {
            concurrent: self.max_concurrent_jobs.or(file.max_concurrent_jobs),
            queued: self.max_queued_jobs.or(file.max_queued_jobs),
            episodes: self.max_job_episodes.or(file.max_job_episodes),
            checkpoint_secs: self.job_checkpoint_secs.or(file.job_checkpoint_secs),
            nice: self.job_nice.or(file.job_nice),
            duty: self.job_duty_while_serving.or(file.job_duty_while_serving),
            max_restarts: self.job_max_restarts.or(file.job_max_restarts),
            restart_backoff_secs: self.job_restart_backoff_secs.or(file.job_restart_backoff_secs),
            max_memory_mb: self.max_job_memory_mb.or(file.max_job_memory_mb),
            retention,
        })?;
        let transport = TransportConfig::new(TransportOptions {
            http2_max_concurrent_streams: self.http2_max_concurrent_streams.or(file.http2_max_concurrent_streams),
            http2_keepalive_secs: self.http2_keepalive_secs.or(file.http2_keepalive_secs),
            http2_keepalive_timeout_secs: self.http2_keepalive_timeout_secs.or(file.http2_keepalive_timeout_secs),
            tcp_keepalive_secs: self.tcp_keepalive_secs.or(file.tcp_keepalive_secs),
            idle_timeout_secs: self.idle_timeout_secs.or(file.idle_timeout_secs),
            max_action_streams_per_connection: self
                .max_action_streams_per_connection
                .or(file.max_action_streams_per_connection),
            max_action_streams: self.max_action_streams.or(file.max_action_streams),
        })?;
        let loading = LoadingConfig::new(
            self.max_model_file_mb.or(file.max_model_file_mb),
            self.keep_versions.or(file.keep_versions),
        )?;
        Ok(ServeConfig {
            listen,
            models: self.models.or(file.models).unwrap_or_else(|| PathBuf::from(DEFAULT_MODELS)),
            data_dir,
            metrics_listen,
            auth,
            tls,
            batch,
            max_message_bytes,
            grace_period,
            log: self.log.or(file.log).unwrap_or_else(|| DEFAULT_LOG.to_string()),
            log_format: self.log_format.or(file.log_format).unwrap_or_default(),
            jobs,
            remote,
            transport,
            loading,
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
        assert_eq!(c.batch.queue_capacity_rows, crate::serving::batcher::DEFAULT_QUEUE_CAPACITY_ROWS);
        std::fs::write(&file, "max_batch = 64\n").unwrap();
        let err = ServeArgs { config: Some(file), data_dir: Some(dir.clone()), ..ServeArgs::default() }.resolve();
        assert!(err.unwrap_err().0.contains("max_batch"));
        let err = ServeArgs { max_batch_rows: Some(0), data_dir: Some(dir.clone()), ..ServeArgs::default() }.resolve();
        assert!(err.unwrap_err().0.contains("at least 1"));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn transport_and_loading_options_from_flags_and_file() {
        let dir = std::env::temp_dir().join(format!("prrd-config-transport-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("prrd.toml");
        std::fs::write(
            &file,
            "keep_versions = 3\nidle_timeout_secs = 0\nhttp2_keepalive_secs = 5\nmax_model_file_mb = 8\n",
        )
        .unwrap();
        let args = ServeArgs {
            config: Some(file.clone()),
            data_dir: Some(dir.clone()),
            max_action_streams: Some(10),
            max_action_streams_per_connection: Some(4),
            tcp_keepalive_secs: Some(0),
            ..ServeArgs::default()
        };
        let c = args.resolve().unwrap();
        assert_eq!((c.loading.keep_versions, c.loading.max_file_bytes), (3, 8 << 20));
        assert_eq!(c.transport.idle_timeout, None);
        assert_eq!(c.transport.tcp_keepalive, None);
        assert_eq!(c.transport.http2_keepalive_interval, Some(Duration::from_secs(5)));
        assert_eq!((c.transport.max_action_streams_per_connection, c.transport.max_action_streams), (4, 10));
        let defaults = ServeArgs { data_dir: Some(dir.clone()), ..ServeArgs::default() }.resolve().unwrap();
        assert_eq!(defaults.transport, crate::api::transport::TransportConfig::default());
        assert_eq!(defaults.loading, crate::serving::registry::LoadingConfig::default());
        let err =
            ServeArgs { data_dir: Some(dir.clone()), max_model_file_mb: Some(0), ..ServeArgs::default() }.resolve();
        assert!(err.unwrap_err().0.contains("max_model_file_mb"));
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn token_files_default_to_the_data_dir_and_tls_needs_both_files() {
        let dir = PathBuf::from("/nonexistent/prrd-data");
        let c = ServeArgs { data_dir: Some(dir.clone()), ..ServeArgs::default() }.resolve().unwrap();
        assert_eq!(c.auth.admin_token_file, dir.join("admin.token"));
        assert_eq!((c.auth.policy_token_file, c.tls), (None, None));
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
