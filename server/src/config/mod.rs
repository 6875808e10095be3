//! `prrd serve` configuration: flags, then `PRRD_*` environment variables, then an optional TOML
//! file, then built-in defaults that need no file. Every option is declared once, on
//! [`ServeArgs`] (see [`args`] for how to add one), which is also what `prrd serve --help` and
//! `docs/configuration.md` ([`reference`]) print. Duration options take a plain number in their
//! unit or a humantime duration ([`duration`]). Each component checks its own options
//! ([`BatchConfig::new`], [`JobsConfig::new`], [`AuthConfig`], [`TlsFiles::from_options`]); this
//! module only assembles them.
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};

pub mod args;
pub mod check;
pub mod duration;
pub mod reference;

pub use args::ServeArgs;
pub use check::{ConfigError, DEFAULT_MAX_MESSAGE_BYTES};
use duration::Secs;

use crate::api::auth::{ADMIN_TOKEN_FILE, AuthConfig};
use crate::api::tls::TlsFiles;
use crate::api::transport::{TransportConfig, TransportOptions};
#[cfg(feature = "train")]
use crate::jobs::config::{JobsConfig, JobsOptions};
#[cfg(feature = "train")]
use crate::remote::{RemoteConfig, RemoteOptions};
use crate::serving::batcher::BatchConfig;
use crate::serving::registry::LoadingConfig;
use crate::telemetry::logging::{DEFAULT_LOG, LogFormat};
use check::positive;

/// Default gRPC listen address.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:50051";
/// Default models root.
pub const DEFAULT_MODELS: &str = "models";
/// Default Prometheus metrics address.
pub const DEFAULT_METRICS_LISTEN: &str = "127.0.0.1:9090";
/// Default grace period for calls in flight at shutdown, in seconds.
pub const DEFAULT_GRACE_PERIOD_SECS: f64 = 10.0;
/// Default interval between polls of the models root (docs/serving.md gives the LIST cost).
pub const DEFAULT_REPOSITORY_POLL: Duration = Duration::from_secs(5);
/// Default age past which the trainer sweeps an uncommitted version folder.
pub const DEFAULT_REPOSITORY_SWEEP_AFTER: Duration = Duration::from_secs(3600);
/// The mirror's folder in the data folder, for roles `all` and `train`.
pub const MODELS_CACHE: &str = "models-cache";

/// Which services a prrd runs (`--role`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Every service: serving and training, as one daemon (the default where the build has
    /// feature `train`).
    #[cfg_attr(feature = "train", default)]
    All,
    /// Policy and Models (and health): a serving replica, with no job store and no data folder
    /// (the default and only role of a build without `train`).
    #[cfg_attr(not(feature = "train"), default)]
    Serve,
    /// Training and Environments: runs jobs and writes their versions to the repository.
    Train,
}

impl Role {
    /// The flag's value: `all`, `serve` or `train`.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::All => "all",
            Role::Serve => "serve",
            Role::Train => "train",
        }
    }

    /// Whether this role serves Policy and Models.
    pub fn serves(self) -> bool {
        self != Role::Train
    }

    /// Whether this role runs jobs (Training and Environments).
    pub fn trains(self) -> bool {
        self != Role::Serve
    }

    /// Why a call to the gRPC service `service` (`prr.v1.Training`, ...) is not answered by this
    /// role, or `None` when the role runs it. Health and reflection run in every role.
    pub fn refusal(self, service: &str) -> Option<String> {
        let (runs, elsewhere) = match service {
            "prr.v1.Policy" | "prr.v1.Models" => (self.serves(), "serve or all"),
            "prr.v1.Training" | "prr.v1.Environments" => (self.trains(), "train or all"),
            _ => return None,
        };
        let name = service.trim_start_matches("prr.v1.");
        if !cfg!(feature = "train") && elsewhere == "train or all" {
            return Some(format!(
                "this prrd was built without the `train` feature: {name} is run by a prrd built with it (--role train or all)"
            ));
        }
        (!runs).then(|| {
            format!("this prrd runs --role {}: {name} is run by a prrd with --role {elsewhere}", self.as_str())
        })
    }
}

/// Where the models come from and how they are watched.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RepositoryConfig {
    /// The object-store URL of `--models` (`s3://bucket/prefix`); `None`: the models root is a
    /// plain folder, served in place.
    pub url: Option<String>,
    /// Interval between polls.
    pub poll: Duration,
    /// Age past which the trainer sweeps an uncommitted version; `None`: never.
    pub sweep_after: Option<Duration>,
    /// object_store options (`aws_endpoint`, ...) over the environment's, for embedding and
    /// tests; no flag sets them (the `AWS_*` variables do).
    pub store_options: Vec<(String, String)>,
}

impl Default for RepositoryConfig {
    fn default() -> Self {
        RepositoryConfig {
            url: None,
            poll: DEFAULT_REPOSITORY_POLL,
            sweep_after: Some(DEFAULT_REPOSITORY_SWEEP_AFTER),
            store_options: Vec::new(),
        }
    }
}

/// The resolved configuration of `prrd serve`.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// The services this daemon runs.
    pub role: Role,
    /// gRPC listen address.
    pub listen: SocketAddr,
    /// Models root the registry serves from: the folder of `--models`, or the mirror of its
    /// object-store repository.
    pub models: PathBuf,
    /// The repository behind the models root, and its polling.
    pub repository: RepositoryConfig,
    /// A folder the daemon creates and removes at exit, for what a `serve` replica writes (the
    /// default mirror, the admin token when the data folder has none).
    pub scratch: Option<PathBuf>,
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
    #[cfg(feature = "train")]
    pub jobs: JobsConfig,
    /// Remote environments.
    #[cfg(feature = "train")]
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
            role: Role::All,
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            models: models.to_path_buf(),
            repository: RepositoryConfig::default(),
            scratch: None,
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
            #[cfg(feature = "train")]
            jobs: JobsConfig { checkpoint_every: Duration::from_millis(200), ..Default::default() },
            #[cfg(feature = "train")]
            remote: RemoteConfig::default(),
            transport: TransportConfig::default(),
            loading: LoadingConfig::default(),
        }
    }
}

impl ServeArgs {
    /// Resolves the options: flags and `PRRD_*` variables (already merged by clap) over the TOML
    /// file, then defaults; each component checks its own.
    pub fn resolve(self) -> Result<ServeConfig, ConfigError> {
        let o = match &self.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| ConfigError(format!("cannot read {}: {e}", path.display())))?;
                let file = ServeArgs::from_toml(path, &text)?;
                self.over(file)?
            }
            None => self,
        };
        let listen = match o.listen {
            Some(a) => a,
            None => DEFAULT_LISTEN.parse().map_err(|e| ConfigError(format!("default listen address: {e}")))?,
        };
        let metrics_listen = parse_metrics_listen(o.metrics_listen.as_deref().unwrap_or(DEFAULT_METRICS_LISTEN))?;
        let batch = BatchConfig::new(
            o.max_batch_rows,
            o.max_queue_delay_us.map(|d| d.whole_units("max_queue_delay_us")).transpose()?,
            o.queue_capacity_rows,
            o.inference_threads,
            o.inference_spin_us.map(|d| d.whole_units("inference_spin_us")).transpose()?,
        )?;
        let max_message_bytes = positive("max_message_bytes", o.max_message_bytes, DEFAULT_MAX_MESSAGE_BYTES)?;
        let grace_period = o.grace_period_secs.map_or(Duration::from_secs_f64(DEFAULT_GRACE_PERIOD_SECS), |d| d.0);
        let data_dir = match o.data_dir {
            Some(d) => d,
            None => default_data_dir()?,
        };
        let role = o.role.unwrap_or_default();
        if !cfg!(feature = "train") && role.trains() {
            return Err(ConfigError(format!(
                "role is {}, but this prrd was built without the `train` feature: it runs only --role serve",
                role.as_str()
            )));
        }
        // A serving replica needs no data folder: what it must write goes into a fresh temporary
        // folder instead, removed at exit.
        let scratch = (role == Role::Serve).then(|| {
            let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
            std::env::temp_dir().join(format!("prrd-serve-{}-{nanos}", std::process::id()))
        });
        let admin_token_file = match (o.admin_token_file, &scratch) {
            (Some(f), _) => f,
            (None, Some(scratch)) if !data_dir.join(ADMIN_TOKEN_FILE).exists() => scratch.join(ADMIN_TOKEN_FILE),
            (None, _) => data_dir.join(ADMIN_TOKEN_FILE),
        };
        let auth =
            AuthConfig { admin_token_file, policy_token_file: o.policy_token_file, env_token_file: o.env_token_file };
        // A build without `train` takes the training options (one file serves every build) and
        // leaves them to the prrd that trains.
        #[cfg(feature = "train")]
        let remote = RemoteConfig::new(
            RemoteOptions {
                step_timeout_ms: o
                    .remote_step_timeout_ms
                    .map(|d| d.whole_units("remote_step_timeout_ms"))
                    .transpose()?,
                wait_secs: o.remote_wait_secs.map(Secs::secs_f64),
                per_connection: o.max_remote_instances_per_connection,
                per_job: o.max_remote_instances_per_job,
            },
            max_message_bytes,
        )?;
        let tls = TlsFiles::from_options(o.tls_cert, o.tls_key)?;
        #[cfg(feature = "train")]
        let jobs = JobsConfig::new(JobsOptions {
            concurrent: o.max_concurrent_jobs,
            queued: o.max_queued_jobs,
            episodes: o.max_job_episodes,
            checkpoint_secs: o.job_checkpoint_secs.map(Secs::secs_f64),
            nice: o.job_nice,
            duty: o.job_duty_while_serving,
            max_restarts: o.job_max_restarts,
            restart_backoff_secs: o.job_restart_backoff_secs.map(Secs::secs_f64),
            max_memory_mb: o.max_job_memory_mb,
            // 0 keeps finished jobs for ever.
            retention: o.job_retention.map(|d| Some(d.0).filter(|d| !d.is_zero())),
        })?;
        let transport = TransportConfig::new(TransportOptions {
            http2_max_concurrent_streams: o.http2_max_concurrent_streams,
            http2_keepalive_secs: o.http2_keepalive_secs.map(Secs::secs_f64),
            http2_keepalive_timeout_secs: o.http2_keepalive_timeout_secs.map(Secs::secs_f64),
            tcp_keepalive_secs: o.tcp_keepalive_secs.map(|d| d.whole_units("tcp_keepalive_secs")).transpose()?,
            idle_timeout_secs: o.idle_timeout_secs.map(Secs::secs_f64),
            max_action_streams_per_connection: o.max_action_streams_per_connection,
            max_action_streams: o.max_action_streams,
        })?;
        let loading = LoadingConfig::new(o.max_model_file_mb, o.keep_versions)?;
        let (models, repository) = resolve_models(
            scratch.as_deref(),
            o.models.as_deref().unwrap_or(DEFAULT_MODELS),
            o.models_cache,
            &data_dir,
            o.repository_poll_secs.map(|d| d.0),
            o.repository_sweep_after.map(|d| d.0),
        )?;
        Ok(ServeConfig {
            role,
            listen,
            models,
            repository,
            scratch,
            data_dir,
            metrics_listen,
            auth,
            tls,
            batch,
            max_message_bytes,
            grace_period,
            log: o.log.unwrap_or_else(|| DEFAULT_LOG.to_string()),
            log_format: o.log_format.unwrap_or_default(),
            #[cfg(feature = "train")]
            jobs,
            #[cfg(feature = "train")]
            remote,
            transport,
            loading,
        })
    }
}

/// The models root and its repository from `--models` (a folder or an object-store URL),
/// `--models-cache` and the polling options. The URL's scheme and bucket are checked here; the
/// store is first asked at start.
fn resolve_models(
    scratch: Option<&Path>,
    models: &str,
    cache: Option<PathBuf>,
    data_dir: &Path,
    poll: Option<Duration>,
    sweep_after: Option<Duration>,
) -> Result<(PathBuf, RepositoryConfig), ConfigError> {
    let poll = poll.unwrap_or(DEFAULT_REPOSITORY_POLL);
    if poll.is_zero() {
        return Err(ConfigError("repository_poll_secs must be more than 0".into()));
    }
    let sweep_after = sweep_after.map_or(Some(DEFAULT_REPOSITORY_SWEEP_AFTER), |d| Some(d).filter(|d| !d.is_zero()));
    let mut repository = RepositoryConfig { url: None, poll, sweep_after, store_options: Vec::new() };
    if !models.contains("://") {
        if cache.is_some() {
            return Err(ConfigError(format!(
                "models_cache applies to an object-store --models (s3://...), not to the folder `{models}`"
            )));
        }
        return Ok((PathBuf::from(models), repository));
    }
    crate::serving::repository::check_location(models)?;
    repository.url = Some(models.trim_end_matches('/').to_string());
    let root = match (cache, scratch) {
        (Some(dir), _) => dir,
        (None, Some(scratch)) => scratch.join(MODELS_CACHE),
        (None, None) => data_dir.join(MODELS_CACHE),
    };
    Ok((root, repository))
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
            tcp_keepalive_secs: Some(duration::Dur(Duration::ZERO)),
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

    #[cfg(feature = "train")]
    #[test]
    fn durations_in_either_form_and_flags_beat_the_file() {
        let dir = std::env::temp_dir().join(format!("prrd-config-durations-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("prrd.toml");
        let text = "grace_period_secs = \"1m\"\njob_checkpoint_secs = 0.5\nremote_step_timeout_ms = \"2s\"\n\
                    job_retention = \"12h\"\nmax_queue_delay_us = 50\nidle_timeout_secs = 5\n";
        std::fs::write(&file, text).unwrap();
        let args = ServeArgs {
            config: Some(file.clone()),
            data_dir: Some(dir.clone()),
            idle_timeout_secs: Some("90s".parse().unwrap()),
            job_retention: Some("0".parse().unwrap()),
            ..ServeArgs::default()
        };
        let c = args.resolve().unwrap();
        assert_eq!(c.grace_period, Duration::from_secs(60));
        assert_eq!(c.jobs.checkpoint_every, Duration::from_millis(500));
        assert_eq!(c.remote.step_timeout, Duration::from_secs(2));
        assert_eq!(c.batch.max_queue_delay, Duration::from_micros(50));
        // The flags' values, not the file's.
        assert_eq!((c.transport.idle_timeout, c.jobs.retention), (Some(Duration::from_secs(90)), None));
        // `config` names the file and is no key of it.
        std::fs::write(&file, "config = \"other.toml\"\n").unwrap();
        let err = ServeArgs { config: Some(file), data_dir: Some(dir.clone()), ..ServeArgs::default() }.resolve();
        assert!(err.unwrap_err().0.contains("unknown field `config`"));
        std::fs::remove_dir_all(dir).unwrap();
    }

    // The default build's defaults (role `all`); a build without `train` defaults to `serve`.
    #[cfg(feature = "train")]
    #[test]
    fn models_take_a_folder_or_an_object_store_url() {
        let dir = PathBuf::from("/nonexistent/prrd-data");
        let with = |role: Option<Role>, models: &str| {
            ServeArgs { data_dir: Some(dir.clone()), role, models: Some(models.into()), ..ServeArgs::default() }
                .resolve()
        };
        let c = with(None, "models").unwrap();
        assert_eq!((c.role, c.models.as_path(), c.repository.url.as_deref()), (Role::All, Path::new("models"), None));
        assert_eq!(c.repository.poll, DEFAULT_REPOSITORY_POLL);
        let c = with(Some(Role::Train), "s3://studio/prod/").unwrap();
        assert_eq!((c.repository.url.as_deref(), c.models), (Some("s3://studio/prod"), dir.join(MODELS_CACHE)));
        // A serving replica mirrors into a temporary folder of its own, with its admin token.
        let c = with(Some(Role::Serve), "s3://studio/prod").unwrap();
        let scratch = c.scratch.clone().unwrap();
        assert!(scratch.starts_with(std::env::temp_dir()), "{}", scratch.display());
        assert_eq!((c.models, c.auth.admin_token_file), (scratch.join(MODELS_CACHE), scratch.join(ADMIN_TOKEN_FILE)));
        let err = |models: &str| with(None, models).unwrap_err().0;
        assert!(err("s3://").contains("no bucket"), "{}", err("s3://"));
        assert!(err("s3:///prefix").contains("no bucket"), "{}", err("s3:///prefix"));
        assert!(err("ftp://host/models").contains("unknown scheme `ftp://`"), "{}", err("ftp://host/models"));
        let cache =
            ServeArgs { data_dir: Some(dir.clone()), models_cache: Some("cache".into()), ..ServeArgs::default() };
        assert!(cache.resolve().unwrap_err().0.contains("models_cache applies to an object-store"));
        let poll =
            ServeArgs { data_dir: Some(dir), repository_poll_secs: Some("0".parse().unwrap()), ..ServeArgs::default() };
        assert!(poll.resolve().unwrap_err().0.contains("repository_poll_secs"));
    }

    #[cfg(feature = "train")]
    #[test]
    fn roles_refuse_the_services_they_do_not_run_naming_the_role() {
        assert_eq!(Role::All.refusal("prr.v1.Training"), None);
        assert_eq!(
            Role::Serve.refusal("prr.v1.Training").unwrap(),
            "this prrd runs --role serve: Training is run by a prrd with --role train or all"
        );
        assert!(Role::Serve.refusal("prr.v1.Environments").unwrap().contains("Environments"));
        assert_eq!(Role::Serve.refusal("prr.v1.Policy"), None);
        assert!(Role::Train.refusal("prr.v1.Policy").unwrap().contains("--role serve or all"));
        assert!(Role::Train.refusal("prr.v1.Models").is_some());
        assert_eq!(Role::Train.refusal("grpc.health.v1.Health"), None);
    }

    // The default build's defaults (role `all`); a build without `train` defaults to `serve`.
    #[cfg(feature = "train")]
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
