//! The options of `prrd serve`, declared once: [`ServeArgs`] is both the clap arguments (flags,
//! and `PRRD_*` variables through clap's `env`) and the serde form of the TOML file given with
//! `--config`. [`ServeArgs::over`] lays the flags and variables over the file; then
//! [`ServeArgs::resolve`](super::ServeArgs::resolve) checks the values and fills in defaults.
//!
//! Adding an option takes one field here: an `Option`, with a doc comment (the help text, ending
//! in `[default: ...]` when it has one) and `#[arg(long, env = "PRRD_<NAME>", value_name = ...)]`.
//! The field's name is the TOML key and, with `-` for `_`, the flag. A duration takes
//! [`Secs`], [`Millis`] or [`Micros`] (plain numbers in that unit, or `500ms`, `2m`). Then read it
//! in `resolve` (`config/mod.rs`), and regenerate the reference page:
//! `prrd config-reference > docs/configuration.md` (a test compares the two).
use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Args;
use serde::{Deserialize, Serialize};

use super::Role;
use super::check::ConfigError;
use super::duration::{Micros, Millis, NeedsUnit, Secs};
use crate::telemetry::logging::LogFormat;

/// Options of `prrd serve`. Each is a flag, a `PRRD_*` variable or a key of the TOML file given
/// with `--config` (the key is the flag's name with `_` for `-`), in that order of precedence.
// `deny_unknown_fields`: a misspelt key in the file is refused, naming it.
#[derive(Debug, Clone, Default, Args, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServeArgs {
    /// TOML file with any of the options below (keys like `max_batch_rows`). Optional.
    // Not a key of the file itself.
    #[arg(long, env = "PRRD_CONFIG", value_name = "FILE")]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// gRPC listen address [default: 127.0.0.1:50051].
    #[arg(long, env = "PRRD_LISTEN", value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// Which services this prrd runs: `all` (every service), `serve` (Policy and Models; no job
    /// store, no data folder) or `train` (Training and Environments; writes versions to the
    /// repository). A call to a service the role does not run gets UNIMPLEMENTED [default: all].
    #[arg(long, env = "PRRD_ROLE", value_name = "ROLE")]
    pub role: Option<Role>,
    /// Models root: a folder laid out as `<name>/<version>/`, or a model repository in object
    /// storage, `s3://bucket/prefix` (`gs://`, `az://` with prr-server's `gcp`, `azure`
    /// features), whose credentials and endpoint come from the standard variables (`AWS_*`)
    /// [default: models].
    #[arg(long, env = "PRRD_MODELS", value_name = "DIR|URL")]
    pub models: Option<String>,
    /// The local mirror of an object-store `--models`: versions are fetched into it, checked,
    /// and served from it [default: <data_dir>/models-cache; with `--role serve` a fresh folder
    /// in the system's temporary folder, removed at exit].
    #[arg(long, env = "PRRD_MODELS_CACHE", value_name = "DIR")]
    pub models_cache: Option<PathBuf>,
    /// How often the models root is polled for new versions (an object store: one LIST when
    /// nothing changed; a folder: a rescan, as SIGHUP does) [default: 5s].
    #[arg(long, env = "PRRD_REPOSITORY_POLL_SECS", value_name = "SECS")]
    pub repository_poll_secs: Option<Secs>,
    /// How old an uncommitted version folder of an object-store repository (an interrupted
    /// upload: no manifest) must be before the trainer's sweep removes it; the sweep runs at the
    /// start and then every this long; 0 never sweeps [default: 1h].
    #[arg(long, env = "PRRD_REPOSITORY_SWEEP_AFTER", value_name = "DURATION")]
    pub repository_sweep_after: Option<NeedsUnit>,
    /// Folder for state the daemon writes (tokens, job store)
    /// [default: $XDG_STATE_HOME/prrd, else ~/.local/state/prrd].
    #[arg(long, env = "PRRD_DATA_DIR", value_name = "DIR")]
    pub data_dir: Option<PathBuf>,
    /// Prometheus metrics address, served at /metrics; `off` disables it [default: 127.0.0.1:9090].
    #[arg(long, env = "PRRD_METRICS_LISTEN", value_name = "ADDR|off")]
    pub metrics_listen: Option<String>,
    /// The admin token, needed by LoadModel, UnloadModel, ReloadModel and Training calls; written
    /// with a fresh random token (mode 0600) when the file does not exist
    /// [default: <data_dir>/admin.token; with `--role serve` and no such file, one in a fresh
    /// temporary folder, removed at exit].
    #[arg(long, env = "PRRD_ADMIN_TOKEN_FILE", value_name = "FILE")]
    pub admin_token_file: Option<PathBuf>,
    /// A token that Policy calls then need (the admin token works too); without it Policy is open.
    #[arg(long, env = "PRRD_POLICY_TOKEN_FILE", value_name = "FILE")]
    pub policy_token_file: Option<PathBuf>,
    /// A token that games attaching to jobs (`Environments.Attach`) may present instead of the
    /// admin token.
    #[arg(long, env = "PRRD_ENV_TOKEN_FILE", value_name = "FILE")]
    pub env_token_file: Option<PathBuf>,
    /// Milliseconds a game has to answer an ActionBatch (or to send its Reset) before it is
    /// detached with DEADLINE_EXCEEDED [default: 10000].
    #[arg(long, env = "PRRD_REMOTE_STEP_TIMEOUT_MS", value_name = "MS")]
    pub remote_step_timeout_ms: Option<Millis>,
    /// Seconds a job on a remote environment waits for games (at its start, or once all left)
    /// before it fails [default: 600].
    #[arg(long, env = "PRRD_REMOTE_WAIT_SECS", value_name = "SECS")]
    pub remote_wait_secs: Option<Secs>,
    /// Most environment instances one attached game may step [default: 256].
    #[arg(long, env = "PRRD_MAX_REMOTE_INSTANCES_PER_CONNECTION", value_name = "N")]
    pub max_remote_instances_per_connection: Option<u32>,
    /// Most environment instances attached to one job, at most 1024; the memory estimate of a
    /// remote job counts this many [default: 1024].
    #[arg(long, env = "PRRD_MAX_REMOTE_INSTANCES_PER_JOB", value_name = "N")]
    pub max_remote_instances_per_job: Option<u32>,
    /// PEM certificate chain: the gRPC listener serves TLS (needs --tls-key). Metrics stay plain.
    #[arg(long, env = "PRRD_TLS_CERT", value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "PRRD_TLS_KEY", value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// Largest number of observation rows in one inference batch [default: 1024]. A request
    /// with more rows is split into batches of at most this many, each queued once the previous
    /// one is answered, so that small requests are served between them.
    #[arg(long, env = "PRRD_MAX_BATCH_ROWS", value_name = "ROWS")]
    pub max_batch_rows: Option<usize>,
    /// Longest time in microseconds a queued request waits for its batch to fill [default: 200].
    /// Only under heavy concurrent load: a request that finds the model idle runs at once.
    #[arg(long, env = "PRRD_MAX_QUEUE_DELAY_US", value_name = "US")]
    pub max_queue_delay_us: Option<Micros>,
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
    pub inference_spin_us: Option<Micros>,
    /// Largest gRPC message in bytes, received or sent; larger ones are refused with
    /// RESOURCE_EXHAUSTED [default: 16777216].
    #[arg(long, env = "PRRD_MAX_MESSAGE_BYTES", value_name = "BYTES")]
    pub max_message_bytes: Option<usize>,
    /// Seconds that calls in flight get to finish after SIGTERM or SIGINT [default: 10].
    #[arg(long, env = "PRRD_GRACE_PERIOD_SECS", value_name = "SECS")]
    pub grace_period_secs: Option<Secs>,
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
    pub job_checkpoint_secs: Option<Secs>,
    /// Nice value (0-19) of job threads, so that serving threads come first [default: 10].
    #[arg(long, env = "PRRD_JOB_NICE", value_name = "NICE")]
    pub job_nice: Option<i32>,
    /// Largest fraction of the time a job trains while serving is busy, in [0.001, 1]: after an
    /// update during which inference ran, the job pauses so long that it trained at most this
    /// fraction of the time; 1 never pauses [default: 0.25].
    #[arg(long, env = "PRRD_JOB_DUTY_WHILE_SERVING", value_name = "FRACTION")]
    pub job_duty_while_serving: Option<f64>,
    /// Runs of one job in a row that the daemon may stop during (crash, `kill -9`, OOM kill)
    /// without a checkpoint between them; at the next start such a job is HELD (kept, with its
    /// checkpoint, until `prrctl jobs resume`) instead of resumed, so that a job that kills the
    /// daemon cannot crash-loop it [default: 2].
    #[arg(long, env = "PRRD_JOB_MAX_RESTARTS", value_name = "N")]
    pub job_max_restarts: Option<u32>,
    /// Seconds before a job's automatic resume after a run the daemon stopped during without a
    /// checkpoint; each further such run in a row doubles it, at most 300 [default: 1].
    #[arg(long, env = "PRRD_JOB_RESTART_BACKOFF_SECS", value_name = "SECS")]
    pub job_restart_backoff_secs: Option<Secs>,
    /// Largest memory, in MiB, that a job may need by the engine's estimate (rollout buffers,
    /// minibatch graphs, parameters and optimiser state); a bigger job is refused at SubmitJob
    /// with RESOURCE_EXHAUSTED [default: 4096].
    #[arg(long, env = "PRRD_MAX_JOB_MEMORY_MB", value_name = "MIB")]
    pub max_job_memory_mb: Option<u64>,
    /// How long finished jobs (SUCCEEDED, FAILED, CANCELLED) are kept, e.g. `30d`, `12h`, `90m`;
    /// then they are deleted with their history (at the start and hourly); 0 keeps them for
    /// ever [default: 30d].
    #[arg(long, env = "PRRD_JOB_RETENTION", value_name = "DURATION")]
    pub job_retention: Option<NeedsUnit>,

    // Transport limits and model loading.
    /// HTTP/2 streams (calls) that one connection may have open at once; a client's further
    /// calls wait for a free one [default: 256].
    #[arg(long, env = "PRRD_HTTP2_MAX_CONCURRENT_STREAMS", value_name = "N")]
    pub http2_max_concurrent_streams: Option<u32>,
    /// Seconds between HTTP/2 keepalive pings on each connection; 0 sends none [default: 60].
    #[arg(long, env = "PRRD_HTTP2_KEEPALIVE_SECS", value_name = "SECS")]
    pub http2_keepalive_secs: Option<Secs>,
    /// Seconds a keepalive ping may go unanswered before the connection is closed [default: 20].
    #[arg(long, env = "PRRD_HTTP2_KEEPALIVE_TIMEOUT_SECS", value_name = "SECS")]
    pub http2_keepalive_timeout_secs: Option<Secs>,
    /// Seconds a connection is idle before the kernel's TCP keepalive probes start; 0 turns
    /// them off [default: 60].
    #[arg(long, env = "PRRD_TCP_KEEPALIVE_SECS", value_name = "SECS")]
    pub tcp_keepalive_secs: Option<Secs>,
    /// Seconds a connection with no call in flight stays open (an open stream is a call); 0
    /// keeps idle connections for ever [default: 300].
    #[arg(long, env = "PRRD_IDLE_TIMEOUT_SECS", value_name = "SECS")]
    pub idle_timeout_secs: Option<Secs>,
    /// StreamActions streams that one connection may have open; beyond, RESOURCE_EXHAUSTED.
    /// At most --http2-max-concurrent-streams [default: 128].
    #[arg(long, env = "PRRD_MAX_ACTION_STREAMS_PER_CONNECTION", value_name = "N")]
    pub max_action_streams_per_connection: Option<usize>,
    /// StreamActions streams open in total; beyond, RESOURCE_EXHAUSTED [default: 1024].
    #[arg(long, env = "PRRD_MAX_ACTION_STREAMS", value_name = "N")]
    pub max_action_streams: Option<usize>,
    /// Largest file, in MiB, read from a model folder (the manifest and each ONNX file); a
    /// bigger one is refused, as are FIFOs, devices and symlinks leading out of the models root
    /// [default: 256].
    #[arg(long, env = "PRRD_MAX_MODEL_FILE_MB", value_name = "MIB")]
    pub max_model_file_mb: Option<u64>,
    /// Versions of each model that stay loaded: when a newer version is loaded (LoadModel,
    /// ReloadModel, SIGHUP, a job's save), all but the newest N are unloaded from memory (never
    /// deleted from disk); 0 keeps every version [default: 0].
    #[arg(long, env = "PRRD_KEEP_VERSIONS", value_name = "N")]
    pub keep_versions: Option<usize>,
}

impl ServeArgs {
    /// These options (flags and variables) over `file`'s: each option given here wins, the
    /// others come from the file. One generic merge through the TOML form, so that a new option
    /// needs no line here.
    pub fn over(self, file: ServeArgs) -> Result<ServeArgs, ConfigError> {
        let table = |args: &ServeArgs| match toml::Value::try_from(args) {
            Ok(toml::Value::Table(t)) => Ok(t),
            Ok(other) => Err(ConfigError(format!("options became {other}, not a table"))),
            Err(e) => Err(ConfigError(format!("options: {e}"))),
        };
        let mut merged = table(&file)?;
        // Options that are not set are left out of the table, so they do not hide the file's.
        merged.extend(table(&self)?);
        let config = self.config;
        let args: ServeArgs =
            toml::Value::Table(merged).try_into().map_err(|e| ConfigError(format!("options: {e}")))?;
        Ok(ServeArgs { config, ..args })
    }

    /// The options of the TOML file `text` (read from `path`); an unknown key or a bad value is
    /// refused, naming it.
    pub fn from_toml(path: &std::path::Path, text: &str) -> Result<ServeArgs, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError(format!("{}: {e}", path.display())))
    }
}
