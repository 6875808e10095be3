//! How jobs run ([`JobsConfig`]), its defaults and its checks.
use std::time::Duration;

use crate::config::check::{ConfigError, positive};

/// How jobs run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JobsConfig {
    /// Jobs that train at the same time, each on its own thread.
    pub max_concurrent: usize,
    /// Queued jobs beyond which `SubmitJob` answers RESOURCE_EXHAUSTED.
    pub max_queued: usize,
    /// Largest episode budget of a job (or of one mask).
    pub max_episodes: u64,
    /// Time between checkpoints of a running job.
    pub checkpoint_every: Duration,
    /// Nice value of job threads (0-19): the kernel favours serving threads over them.
    pub nice: i32,
    /// The largest fraction of the time a job trains while serving is busy (some inference
    /// batch ran since its last update): after such an update it pauses so long that it trained
    /// at most this fraction of the time. 1 never pauses.
    pub duty_while_serving: f64,
    /// Runs in a row that the daemon may stop during (crash, `kill -9`) without a checkpoint
    /// between them before the job is HELD at the next start instead of resumed.
    pub max_restarts: u32,
    /// The wait before the first automatic resume of a job whose last run the daemon stopped
    /// during without a checkpoint; each further such resume in a row waits twice as long as the
    /// one before, at most [`MAX_JOB_RESTART_BACKOFF`].
    pub restart_backoff: Duration,
    /// Largest memory, in MiB, a job may need by the engine's estimate; more is refused at
    /// submission.
    pub max_memory_mb: u64,
    /// How long finished jobs are kept (then deleted with their history); `None`: for ever.
    pub retention: Option<Duration>,
    /// How often finished jobs past `retention` are looked for (and once at the start).
    pub retention_check_every: Duration,
}

/// Default number of concurrent jobs.
pub const DEFAULT_MAX_CONCURRENT_JOBS: usize = 1;
/// Default number of queued jobs.
pub const DEFAULT_MAX_QUEUED_JOBS: usize = 16;
/// Default largest episode budget.
pub const DEFAULT_MAX_JOB_EPISODES: u64 = 1_000_000;
/// Default seconds between checkpoints.
pub const DEFAULT_JOB_CHECKPOINT_SECS: f64 = 10.0;
/// Default nice value of job threads.
pub const DEFAULT_JOB_NICE: i32 = 10;
/// Default largest fraction of the time a job trains while serving is busy.
pub const DEFAULT_JOB_DUTY_WHILE_SERVING: f64 = 0.25;
/// Smallest fraction of the time a job trains while serving is busy: the pause after an update
/// is (1 - duty) / duty times the update's time, which smaller fractions overflow (and a pause
/// of a thousand updates is already a stopped job).
pub const MIN_JOB_DUTY_WHILE_SERVING: f64 = 0.001;
/// Default largest memory of a job, in MiB: a sixth of a 24 GB machine shared with serving.
pub const DEFAULT_MAX_JOB_MEMORY_MB: u64 = 4096;
/// Default runs in a row cut short by the daemon stopping before a job is held.
pub const DEFAULT_JOB_MAX_RESTARTS: u32 = 2;
/// Default seconds before the first automatic resume without progress.
pub const DEFAULT_JOB_RESTART_BACKOFF_SECS: f64 = 1.0;
/// Longest wait before an automatic resume, however many runs in a row were cut short.
pub const MAX_JOB_RESTART_BACKOFF: Duration = Duration::from_secs(300);
/// Default time finished jobs are kept: 30 days.
pub const DEFAULT_JOB_RETENTION: Duration = Duration::from_secs(30 * 86_400);
/// How often finished jobs past their retention are deleted: hourly.
pub const RETENTION_CHECK_EVERY: Duration = Duration::from_secs(3600);

impl Default for JobsConfig {
    fn default() -> Self {
        JobsConfig {
            max_concurrent: DEFAULT_MAX_CONCURRENT_JOBS,
            max_queued: DEFAULT_MAX_QUEUED_JOBS,
            max_episodes: DEFAULT_MAX_JOB_EPISODES,
            checkpoint_every: Duration::from_secs_f64(DEFAULT_JOB_CHECKPOINT_SECS),
            nice: DEFAULT_JOB_NICE,
            duty_while_serving: DEFAULT_JOB_DUTY_WHILE_SERVING,
            max_restarts: DEFAULT_JOB_MAX_RESTARTS,
            restart_backoff: Duration::from_secs_f64(DEFAULT_JOB_RESTART_BACKOFF_SECS),
            max_memory_mb: DEFAULT_MAX_JOB_MEMORY_MB,
            retention: Some(DEFAULT_JOB_RETENTION),
            retention_check_every: RETENTION_CHECK_EVERY,
        }
    }
}

/// The job options as given (`None`: the default), before [`JobsConfig::new`] checks them.
#[derive(Clone, Copy, Debug, Default)]
pub struct JobsOptions {
    /// `max_concurrent_jobs`.
    pub concurrent: Option<usize>,
    /// `max_queued_jobs`.
    pub queued: Option<usize>,
    /// `max_job_episodes`.
    pub episodes: Option<u64>,
    /// `job_checkpoint_secs`.
    pub checkpoint_secs: Option<f64>,
    /// `job_nice`.
    pub nice: Option<i32>,
    /// `job_duty_while_serving`.
    pub duty: Option<f64>,
    /// `job_max_restarts`.
    pub max_restarts: Option<u32>,
    /// `job_restart_backoff_secs`.
    pub restart_backoff_secs: Option<f64>,
    /// `max_job_memory_mb`.
    pub max_memory_mb: Option<u64>,
    /// `job_retention`, parsed (`Some(None)`: for ever).
    pub retention: Option<Option<Duration>>,
}

impl JobsConfig {
    /// The wait before the automatic resume of a job whose last `restarts` runs in a row the
    /// daemon stopped during without a checkpoint: none after progress, then the backoff,
    /// doubling with each further run, at most [`MAX_JOB_RESTART_BACKOFF`].
    pub fn resume_delay(&self, restarts: u32) -> Duration {
        match restarts {
            0 => Duration::ZERO,
            n => self.restart_backoff.saturating_mul(1 << (n - 1).min(20)).min(MAX_JOB_RESTART_BACKOFF),
        }
    }

    /// The options as given, checked.
    pub fn new(options: JobsOptions) -> Result<JobsConfig, ConfigError> {
        let JobsOptions {
            concurrent,
            queued,
            episodes,
            checkpoint_secs,
            nice,
            duty,
            max_restarts,
            restart_backoff_secs,
            max_memory_mb,
            retention,
        } = options;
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
        if !(MIN_JOB_DUTY_WHILE_SERVING..=1.0).contains(&duty_while_serving) {
            return Err(ConfigError(format!(
                "job_duty_while_serving is {duty_while_serving}, must be in [{MIN_JOB_DUTY_WHILE_SERVING}, 1]"
            )));
        }
        let max_memory_mb = max_memory_mb.unwrap_or(DEFAULT_MAX_JOB_MEMORY_MB);
        if max_memory_mb == 0 || max_memory_mb > u64::MAX >> 20 {
            return Err(ConfigError(format!(
                "max_job_memory_mb is {max_memory_mb}, must be in 1..={}",
                u64::MAX >> 20
            )));
        }
        let max_restarts = max_restarts.unwrap_or(DEFAULT_JOB_MAX_RESTARTS);
        if max_restarts == 0 {
            return Err(ConfigError("job_max_restarts must be at least 1".into()));
        }
        let backoff = restart_backoff_secs.unwrap_or(DEFAULT_JOB_RESTART_BACKOFF_SECS);
        let restart_backoff =
            Duration::try_from_secs_f64(backoff).ok().filter(|d| *d <= MAX_JOB_RESTART_BACKOFF).ok_or_else(|| {
                let max = MAX_JOB_RESTART_BACKOFF.as_secs();
                ConfigError(format!("job_restart_backoff_secs is {backoff}, must be a number of seconds in [0, {max}]"))
            })?;
        Ok(JobsConfig {
            max_concurrent: positive("max_concurrent_jobs", concurrent, DEFAULT_MAX_CONCURRENT_JOBS)?,
            max_queued: positive("max_queued_jobs", queued, DEFAULT_MAX_QUEUED_JOBS)?,
            max_episodes,
            checkpoint_every,
            nice,
            duty_while_serving,
            max_restarts,
            restart_backoff,
            max_memory_mb,
            retention: retention.unwrap_or(Some(DEFAULT_JOB_RETENTION)),
            retention_check_every: RETENTION_CHECK_EVERY,
        })
    }
}
