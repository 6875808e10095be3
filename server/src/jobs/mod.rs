//! Training jobs in the daemon: a bounded pool of job threads that run the engine's algorithms
//! (the same `runner`/`algo` code as `prrd experiment`), a durable SQLite job store, periodic
//! checkpoints, resumption after a restart, and the new model version served when a job ends.
//!
//! Life of a job: `QUEUED` (in the store, waiting for a pool slot) → `RUNNING` → `SUCCEEDED`,
//! `FAILED` or `CANCELLED`. A job that was `RUNNING` when the daemon stopped (cleanly or by
//! `kill -9`) is queued again at the next start and continues from its last checkpoint. The model
//! version is written atomically (a `.tmp-*` folder renamed into place); the version it will have
//! is stored first, so that a restart between the rename and the final state change finds the
//! version and marks the job done instead of training it again.
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use prr_engine::algo::{self, TransferKind, phase_seed};
use prr_engine::artifact::{self, Model, Provenance};
use prr_engine::ppo::{self, Budget, Hooks};
use prr_engine::runner;
use prr_engine::space::ActionSpace;
use prr_engine::stack::Stack;
use tokio::sync::watch;
use tonic::Status;

pub mod spec;
pub mod store;

use spec::{JobSpec, Kind};
use store::{Checkpoint, JobRecord, Progress, State, Store, now_ms};

/// File name of the job store in the data folder.
pub const STORE_FILE: &str = "jobs.sqlite3";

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

impl Default for JobsConfig {
    fn default() -> Self {
        JobsConfig {
            max_concurrent: DEFAULT_MAX_CONCURRENT_JOBS,
            max_queued: DEFAULT_MAX_QUEUED_JOBS,
            max_episodes: DEFAULT_MAX_JOB_EPISODES,
            checkpoint_every: Duration::from_secs_f64(DEFAULT_JOB_CHECKPOINT_SECS),
            nice: DEFAULT_JOB_NICE,
            duty_while_serving: DEFAULT_JOB_DUTY_WHILE_SERVING,
        }
    }
}

/// Progress reports closer together than this reach watchers as one.
const WATCH_INTERVAL: Duration = Duration::from_millis(100);
/// Progress history rows closer together than this are not stored.
const HISTORY_INTERVAL: Duration = Duration::from_secs(1);

struct Entry {
    record: JobRecord,
    watch: watch::Sender<JobRecord>,
    /// Stops the training (cancel or shutdown).
    stop: Arc<AtomicBool>,
    /// A user asked for the cancellation (not the shutdown).
    cancel_requested: bool,
}

#[derive(Default)]
struct Inner {
    jobs: BTreeMap<u64, Entry>,
    queue: VecDeque<u64>,
}

/// The jobs of the daemon.
pub struct Jobs {
    inner: Mutex<Inner>,
    wake: Condvar,
    store: Mutex<Store>,
    config: JobsConfig,
    models_root: PathBuf,
    registry: Arc<crate::registry::Registry>,
    runtime: tokio::runtime::Handle,
    shutting_down: AtomicBool,
    workers: Mutex<Vec<std::thread::JoinHandle<()>>>,
    /// Serialises the choice and the writing of new model versions.
    writing: Mutex<()>,
    metrics: Arc<crate::metrics::Metrics>,
}

/// Why a job's training stopped early.
enum Stop {
    /// Cancelled (by a user or by the shutdown).
    Cancelled,
    /// Failed, with the reason.
    Failed(String),
}

impl From<prr_engine::Error> for Stop {
    fn from(e: prr_engine::Error) -> Self {
        match e {
            prr_engine::Error::Cancelled => Stop::Cancelled,
            other => Stop::Failed(other.to_string()),
        }
    }
}

impl From<anyhow::Error> for Stop {
    fn from(e: anyhow::Error) -> Self {
        Stop::Failed(format!("{e:#}"))
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Jobs {
    /// Opens the job store in `data_dir`, recovers the jobs that were running, and starts the
    /// pool. Must be called inside a tokio runtime (new versions are registered through it).
    pub fn open(
        data_dir: &Path,
        registry: Arc<crate::registry::Registry>,
        metrics: Arc<crate::metrics::Metrics>,
        config: JobsConfig,
    ) -> anyhow::Result<Arc<Jobs>> {
        let mut store = Store::open(&data_dir.join(STORE_FILE))?;
        let models_root = registry.root().to_path_buf();
        remove_stale_tmp(&models_root);
        let mut inner = Inner::default();
        for mut record in store.jobs()? {
            if record.state == State::Running {
                recover(&mut store, &models_root, &mut record)?;
            }
            if record.state == State::Queued {
                inner.queue.push_back(record.id);
            }
            let (watch, _) = watch::channel(record.clone());
            inner.jobs.insert(record.id, Entry { record, watch, stop: Arc::default(), cancel_requested: false });
        }
        let queued = inner.queue.len();
        let jobs = Arc::new(Jobs {
            inner: Mutex::new(inner),
            wake: Condvar::new(),
            store: Mutex::new(store),
            config,
            models_root,
            registry,
            runtime: tokio::runtime::Handle::current(),
            shutting_down: AtomicBool::new(false),
            workers: Mutex::new(Vec::new()),
            writing: Mutex::new(()),
            metrics,
        });
        jobs.count_states(&lock(&jobs.inner));
        for i in 0..config.max_concurrent.max(1) {
            let me = jobs.clone();
            let handle = std::thread::Builder::new().name(format!("prrd-job-{i}")).spawn(move || me.worker())?;
            lock(&jobs.workers).push(handle);
        }
        tracing::info!(queued, pool = config.max_concurrent, "job pool started");
        Ok(jobs)
    }

    /// Sets the jobs-by-state gauge from `inner`.
    fn count_states(&self, inner: &Inner) {
        for s in [State::Queued, State::Running, State::Succeeded, State::Failed, State::Cancelled] {
            let n = inner.jobs.values().filter(|e| e.record.state == s).count();
            self.metrics.jobs.get_or_create(&crate::metrics::JobStateLabels { state: s.as_str() }).set(n as i64);
        }
    }

    /// The configuration.
    pub fn config(&self) -> &JobsConfig {
        &self.config
    }

    /// Queues a validated job; RESOURCE_EXHAUSTED when the queue is full, UNAVAILABLE during
    /// shutdown. Blocks on the store's write: call it off the async threads.
    pub fn submit(&self, spec: JobSpec) -> Result<JobRecord, Status> {
        if self.shutting_down.load(Ordering::SeqCst) {
            return Err(Status::unavailable("prrd is shutting down"));
        }
        let mut inner = lock(&self.inner);
        if inner.queue.len() >= self.config.max_queued {
            return Err(Status::resource_exhausted(format!(
                "the job queue is full ({} queued, the daemon's max_queued_jobs); retry when a job has started",
                inner.queue.len()
            )));
        }
        let created_ms = now_ms();
        let id = lock(&self.store).insert(&spec, created_ms).map_err(internal)?;
        let record = JobRecord {
            id,
            spec,
            state: State::Queued,
            progress: None,
            error: String::new(),
            result_model: String::new(),
            result_version: 0,
            created_ms,
            started_ms: None,
            finished_ms: None,
            resumes: 0,
            final_return: None,
        };
        let (watch, _) = watch::channel(record.clone());
        inner.jobs.insert(id, Entry { record: record.clone(), watch, stop: Arc::default(), cancel_requested: false });
        inner.queue.push_back(id);
        self.count_states(&inner);
        drop(inner);
        self.wake.notify_one();
        tracing::info!(job = id, kind = ?record.spec.kind, model = %record.spec.model, "job queued");
        Ok(record)
    }

    /// One job.
    pub fn get(&self, id: u64) -> Option<JobRecord> {
        lock(&self.inner).jobs.get(&id).map(|e| e.record.clone())
    }

    /// Jobs in `states` (every job when empty), newest first.
    pub fn list(&self, states: &[State]) -> Vec<JobRecord> {
        let inner = lock(&self.inner);
        inner
            .jobs
            .values()
            .rev()
            .filter(|e| states.is_empty() || states.contains(&e.record.state))
            .map(|e| e.record.clone())
            .collect()
    }

    /// Follows a job: the receiver holds its latest record.
    pub fn watch(&self, id: u64) -> Option<watch::Receiver<JobRecord>> {
        lock(&self.inner).jobs.get(&id).map(|e| e.watch.subscribe())
    }

    /// Cancels a job: a queued one at once, a running one at its next rollout (the returned
    /// record may still say RUNNING; watch it). A finished job is returned unchanged.
    pub fn cancel(&self, id: u64) -> Result<JobRecord, Status> {
        let mut inner = lock(&self.inner);
        let queued_at = inner.queue.iter().position(|q| *q == id);
        let entry = inner.jobs.get_mut(&id).ok_or_else(|| not_found(id))?;
        match entry.record.state {
            State::Queued => {
                entry.record.state = State::Cancelled;
                entry.record.finished_ms = Some(now_ms());
                lock(&self.store).update(&entry.record, Some("cancelled while queued")).map_err(internal)?;
                entry.watch.send_replace(entry.record.clone());
                let record = entry.record.clone();
                if let Some(i) = queued_at {
                    inner.queue.remove(i);
                }
                self.count_states(&inner);
                tracing::info!(job = id, "job cancelled while queued");
                Ok(record)
            }
            State::Running => {
                entry.cancel_requested = true;
                entry.stop.store(true, Ordering::SeqCst);
                Ok(entry.record.clone())
            }
            _ => Ok(entry.record.clone()),
        }
    }

    /// Stops the pool: running jobs write a checkpoint and stop (they stay RUNNING in the store
    /// and resume at the next start); waits at most `timeout` for the job threads.
    pub fn shutdown(&self, timeout: Duration) {
        self.shutting_down.store(true, Ordering::SeqCst);
        self.wake.notify_all();
        let deadline = Instant::now() + timeout;
        let handles: Vec<_> = lock(&self.workers).drain(..).collect();
        for h in handles {
            while !h.is_finished() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(10));
            }
            if h.is_finished() {
                let _ = h.join();
            } else {
                tracing::warn!("a job thread did not stop in time; its job resumes from its last checkpoint");
            }
        }
    }

    /// The store's state changes of a job (for tests and diagnostics).
    pub fn events(&self, id: u64) -> anyhow::Result<Vec<(i64, String, String)>> {
        lock(&self.store).events(id)
    }

    /// How many progress reports the store holds for a job.
    pub fn progress_count(&self, id: u64) -> anyhow::Result<u64> {
        lock(&self.store).progress_count(id)
    }

    fn worker(self: Arc<Self>) {
        if self.config.nice > 0
            && let Err(e) = rustix::process::setpriority_process(Some(rustix::thread::gettid()), self.config.nice)
        {
            tracing::warn!(error = %e, "cannot lower the job thread's priority");
        }
        loop {
            let id = {
                let mut inner = lock(&self.inner);
                loop {
                    if self.shutting_down.load(Ordering::SeqCst) {
                        return;
                    }
                    if let Some(id) = inner.queue.pop_front() {
                        break id;
                    }
                    inner = self.wake.wait(inner).unwrap_or_else(|e| e.into_inner());
                }
            };
            self.run(id);
        }
    }

    /// Applies `change` to a job's record, stores it (with `event` as a state change) and tells
    /// the watchers.
    fn change(&self, id: u64, event: Option<&str>, change: impl FnOnce(&mut JobRecord)) -> anyhow::Result<JobRecord> {
        let mut inner = lock(&self.inner);
        let entry = inner.jobs.get_mut(&id).ok_or_else(|| anyhow::anyhow!("job {id} vanished"))?;
        let mut record = entry.record.clone();
        change(&mut record);
        lock(&self.store).update(&record, event)?;
        entry.record = record.clone();
        entry.watch.send_replace(record.clone());
        self.count_states(&inner);
        Ok(record)
    }

    fn run(&self, id: u64) {
        let (spec, stop, resumes) = {
            let inner = lock(&self.inner);
            let Some(e) = inner.jobs.get(&id) else { return };
            (e.record.spec.clone(), e.stop.clone(), e.record.resumes)
        };
        let event = if resumes > 0 { "running (resumed)" } else { "running" };
        if let Err(e) = self.change(id, Some(event), |r| {
            r.state = State::Running;
            r.started_ms = Some(now_ms());
        }) {
            tracing::error!(job = id, error = %e, "cannot mark the job running");
            return;
        }
        tracing::info!(job = id, kind = ?spec.kind, "job running");
        let outcome = self.train(id, &spec, &stop);
        let cancel_requested = lock(&self.inner).jobs.get(&id).is_some_and(|e| e.cancel_requested);
        let result = match outcome {
            Ok((version, final_return)) => self.change(id, Some("succeeded"), |r| {
                r.state = State::Succeeded;
                r.result_version = version;
                r.final_return = Some(final_return);
                r.finished_ms = Some(now_ms());
            }),
            Err(Stop::Cancelled) if !cancel_requested && self.shutting_down.load(Ordering::SeqCst) => {
                // Stays RUNNING in the store: the next start resumes it from the checkpoint.
                if let Some(r) = self.get(id) {
                    let _ = lock(&self.store).update(&r, Some("interrupted by shutdown; resumes at the next start"));
                }
                tracing::info!(job = id, "job interrupted by shutdown; it resumes at the next start");
                return;
            }
            Err(Stop::Cancelled) => self.change(id, Some("cancelled"), |r| {
                r.state = State::Cancelled;
                r.finished_ms = Some(now_ms());
            }),
            Err(Stop::Failed(reason)) => {
                tracing::warn!(job = id, %reason, "job failed");
                self.change(id, Some("failed"), |r| {
                    r.state = State::Failed;
                    r.error = reason.clone();
                    r.finished_ms = Some(now_ms());
                })
            }
        };
        match result {
            Ok(r) => {
                tracing::info!(job = id, state = r.state.as_str(), model = %r.result_model, version = r.result_version, "job ended")
            }
            Err(e) => tracing::error!(job = id, error = %e, "cannot record the job's end"),
        }
    }

    /// Trains the job (from its checkpoint if it has one) and writes its model version; returns
    /// the version and the final mean return.
    fn train(&self, id: u64, spec: &JobSpec, stop: &Arc<AtomicBool>) -> Result<(u32, f32), Stop> {
        let cfg = spec.ppo_config().map_err(Stop::Failed)?;
        let checkpoint = lock(&self.store).checkpoint(id)?;
        let budgets = spec.phase_budgets();
        let empty = || Stack::new(0, ActionSpace::Discrete { n: 1 });
        let (stack, final_return) = match spec.kind {
            Kind::Acquire => {
                let phases = spec.phases();
                let (start, mut stack) = match &checkpoint {
                    Some(c) => (c.phase as usize, c.stack.clone().unwrap_or_else(empty)),
                    None => (0, empty()),
                };
                let mut final_return = 0.0;
                for (i, ph) in phases.iter().enumerate().skip(start) {
                    let resume = checkpoint.as_ref().filter(|c| c.phase as usize == i).and_then(|c| c.ppo.clone());
                    let (s, o) = self.with_hooks(id, i, &budgets, Some(&stack), resume, stop, |hooks| {
                        algo::train_module(
                            &stack,
                            ph.level,
                            &ph.tasks,
                            ph.budget,
                            phase_seed(spec.seed, i as u64),
                            &cfg,
                            hooks,
                        )
                    })?;
                    self.phase_done(id, &o);
                    stack = s;
                    final_return = ppo::recent_mean(&o.episodes, 100);
                    lock(&self.store).save_checkpoint(
                        id,
                        &Checkpoint { phase: i as u32 + 1, stack: Some(stack.clone()), ppo: None },
                    )?;
                }
                (stack, final_return)
            }
            Kind::Transfer(kind) => {
                let base = if spec.base_model.is_empty() {
                    empty()
                } else {
                    let dir = artifact::version_dir(&self.models_root, &spec.base_model, spec.base_version);
                    artifact::load(&dir)?.stack
                };
                let task = spec.task.as_ref().ok_or_else(|| Stop::Failed("the job has no task".into()))?;
                let resume = checkpoint.and_then(|c| c.ppo);
                let (s, o) = self.with_hooks(id, 0, &budgets, None, resume, stop, |hooks| {
                    runner::run_transfer(kind, &base, task, Budget::Episodes(spec.episodes), spec.seed, &cfg, hooks)
                })?;
                self.phase_done(id, &o);
                (s, ppo::recent_mean(&o.episodes, 100))
            }
        };
        // A cancellation that came with the last update wins; a shutdown does not stop a job
        // whose training is done.
        if lock(&self.inner).jobs.get(&id).is_some_and(|e| e.cancel_requested) {
            return Err(Stop::Cancelled);
        }
        let version = self.write_model(id, spec, stack, &cfg)?;
        Ok((version, final_return))
    }

    /// The last progress report of a phase: PPO reports after each update, and the last
    /// episodes of the budget finish in a rollout that no update follows.
    fn phase_done(&self, id: u64, o: &ppo::Outcome) {
        let mut inner = lock(&self.inner);
        if let Some(entry) = inner.jobs.get_mut(&id) {
            let p = entry.record.progress.get_or_insert_with(Progress::default);
            p.episodes = o.episodes.len() as u64;
            p.steps = o.steps;
            p.recent_return = ppo::recent_mean(&o.episodes, 100);
            p.weights = prr_engine::stack::normalise(&o.weights);
            p.eta_seconds = 0.0;
            entry.watch.send_replace(entry.record.clone());
        }
    }

    /// Runs one phase with progress, checkpoint and cancel hooks.
    #[allow(clippy::too_many_arguments)]
    fn with_hooks<T>(
        &self,
        id: u64,
        phase: usize,
        budgets: &[u64],
        stack: Option<&Stack>,
        resume: Option<Vec<u8>>,
        stop: &Arc<AtomicBool>,
        f: impl FnOnce(Hooks<'_>) -> prr_engine::Result<T>,
    ) -> Result<T, Stop> {
        let resume = resume.map(|b| ppo::Checkpoint::from_bytes(&b)).transpose()?;
        if let Some(c) = &resume {
            tracing::info!(job = id, phase, episodes = c.episodes(), steps = c.steps(), "resuming from the checkpoint");
        }
        let later: u64 = budgets.iter().skip(phase + 1).sum();
        let total = budgets.get(phase).copied().unwrap_or(0);
        let (mut last_watch, mut last_history) = (Instant::now() - WATCH_INTERVAL, Instant::now());
        let (mut last_update, mut last_batches) = (Instant::now(), self.metrics.inference_batches.get());
        let mut on_progress = |p: &ppo::Progress| {
            // Serving first: after an update during which inference ran, pause for a while.
            let batches = self.metrics.inference_batches.get();
            let duty = self.config.duty_while_serving;
            if batches != last_batches && duty < 1.0 {
                let worked = last_update.elapsed();
                std::thread::sleep(worked.mul_f64((1.0 - duty) / duty).min(Duration::from_secs(1)));
            }
            (last_update, last_batches) = (Instant::now(), self.metrics.inference_batches.get());
            let steps_per_episode = if p.episodes > 0 { p.steps as f64 / p.episodes as f64 } else { 0.0 };
            let remaining = total.saturating_sub(p.episodes) + later;
            let eta = if p.steps_per_sec > 0.0 && p.episodes > 0 {
                remaining as f64 * steps_per_episode / p.steps_per_sec
            } else {
                0.0
            };
            let progress = Progress {
                phase: phase as u32,
                phases: budgets.len() as u32,
                episodes: p.episodes,
                total_episodes: total,
                steps: p.steps,
                recent_return: p.recent_return,
                weights: p.weights.clone(),
                policy_loss: p.policy_loss,
                value_loss: p.value_loss,
                entropy: p.entropy,
                steps_per_second: p.steps_per_sec,
                eta_seconds: eta,
            };
            if last_history.elapsed() >= HISTORY_INTERVAL {
                last_history = Instant::now();
                if let Err(e) = lock(&self.store).add_progress(id, &progress) {
                    tracing::warn!(job = id, error = %e, "cannot store the job's progress");
                }
            }
            let mut inner = lock(&self.inner);
            if let Some(entry) = inner.jobs.get_mut(&id) {
                entry.record.progress = Some(progress);
                if last_watch.elapsed() >= WATCH_INTERVAL || p.fraction >= 1.0 {
                    last_watch = Instant::now();
                    entry.watch.send_replace(entry.record.clone());
                }
            }
        };
        let mut last_checkpoint = Instant::now();
        let mut on_checkpoint = |c: &ppo::Checkpoint| {
            let shutting_down = self.shutting_down.load(Ordering::SeqCst);
            if !shutting_down && last_checkpoint.elapsed() < self.config.checkpoint_every {
                return;
            }
            last_checkpoint = Instant::now();
            let saved = lock(&self.store).save_checkpoint(
                id,
                &Checkpoint { phase: phase as u32, stack: stack.cloned(), ppo: Some(c.to_bytes()) },
            );
            match saved {
                Ok(()) => {
                    self.metrics.job_checkpoints.inc();
                    tracing::debug!(job = id, phase, episodes = c.episodes(), "checkpoint");
                }
                Err(e) => tracing::warn!(job = id, error = %e, "cannot store the job's checkpoint"),
            }
            if shutting_down {
                stop.store(true, Ordering::SeqCst);
            }
        };
        let hooks = Hooks {
            progress: Some(&mut on_progress),
            cancel: Some(stop),
            checkpoint: Some(&mut on_checkpoint),
            checkpoint_every: Duration::ZERO,
            resume,
        };
        Ok(f(hooks)?)
    }

    /// Writes the job's model as the next free version of its model name, atomically, and serves
    /// it. The version is stored with the job first (see the module documentation).
    fn write_model(&self, id: u64, spec: &JobSpec, stack: Stack, cfg: &ppo::PpoConfig) -> Result<u32, Stop> {
        let _writing = lock(&self.writing);
        let name = spec.model.clone();
        let version = artifact::versions(&self.models_root, &name)?.last().copied().unwrap_or(0) + 1;
        self.change(id, Some(&format!("writing {name} version {version}")), |r| {
            r.result_model = name.clone();
            r.result_version = version;
        })?;
        let provenance = self.provenance(id, spec, cfg)?;
        let model = Model { name: name.clone(), version, stack, provenance };
        artifact::save(&model, &self.models_root)?;
        let status = self.runtime.block_on(self.registry.load(&name, version));
        match status {
            Ok(s) if s.versions.contains(&version) => Ok(version),
            Ok(s) => Err(Stop::Failed(format!(
                "{name} version {version} was written but not served: {}",
                s.failures.iter().map(|f| f.reason.as_str()).collect::<Vec<_>>().join("; ")
            ))),
            Err(e) => Err(Stop::Failed(format!("{name} version {version} was written but not served: {e}"))),
        }
    }

    fn provenance(&self, id: u64, spec: &JobSpec, cfg: &ppo::PpoConfig) -> anyhow::Result<Provenance> {
        let mut p = Provenance::default();
        if spec.kind.extends_base() {
            let dir = artifact::version_dir(&self.models_root, &spec.base_model, spec.base_version);
            p = artifact::read_manifest(&dir).map_err(|e| anyhow::anyhow!("{e}"))?.provenance;
        }
        match spec.kind {
            Kind::Acquire => {
                for t in &spec.tasks {
                    p.environments.insert(t.name.clone(), t.env.clone());
                }
                for (i, m) in spec.masks.iter().enumerate() {
                    p.episodes.insert(format!("mask{i}:L{}:{}", m.level, m.tasks.join("+")), m.episodes);
                }
            }
            Kind::Transfer(_) => {
                if let Some(t) = &spec.task {
                    p.environments.insert(t.name.clone(), t.env.clone());
                    p.episodes.insert(t.name.clone(), spec.episodes);
                }
            }
        }
        p.seeds.push(spec.seed);
        p.hyperparameters = serde_json::to_value(cfg)?;
        p.git_revision = artifact::git_revision();
        p.created_unix = (now_ms() / 1000) as u64;
        p.notes = job_note(id, spec);
        Ok(p)
    }
}

/// The note a job leaves in its model's provenance; recovery looks for it.
fn job_note(id: u64, spec: &JobSpec) -> String {
    let what = match spec.kind {
        Kind::Acquire => "acquisition (Algorithm 2)".to_string(),
        Kind::Transfer(k) => {
            let method = match k {
                TransferKind::Residual => "residual transfer (Algorithm 3)",
                TransferKind::WeightsOnly => "weights-only transfer",
                TransferKind::FinetuneL0 => "L0-only baseline",
                TransferKind::Scratch => "PPO-from-scratch baseline",
            };
            let base = if spec.base_model.is_empty() {
                String::new()
            } else {
                format!(" from {} version {}", spec.base_model, spec.base_version)
            };
            format!("{method}{base}")
        }
    };
    format!("prrd job {id}: {what}")
}

/// Removes the `.tmp-<version>-<pid>-<nanos>` folders that a save interrupted by a crash left
/// under `<models>/<name>/`: those whose writing process is gone. Never a version folder.
fn remove_stale_tmp(models_root: &Path) {
    let Ok(names) = artifact::names(models_root) else { return };
    for name in names {
        let Ok(entries) = std::fs::read_dir(models_root.join(&name)) else { continue };
        for entry in entries.flatten() {
            let file_name = entry.file_name().to_string_lossy().into_owned();
            let Some(rest) = file_name.strip_prefix(artifact::TMP_PREFIX) else { continue };
            let pid = rest.split('-').nth(1).and_then(|p| p.parse::<u32>().ok());
            let alive = pid.is_none_or(|p| Path::new(&format!("/proc/{p}")).exists());
            if !alive {
                match std::fs::remove_dir_all(entry.path()) {
                    Ok(()) => tracing::info!(path = %entry.path().display(), "removed an interrupted save"),
                    Err(e) => {
                        tracing::warn!(path = %entry.path().display(), error = %e, "cannot remove an interrupted save")
                    }
                }
            }
        }
    }
}

/// A job found RUNNING at start: the daemon stopped while it ran. If its model version was
/// already written, it is done; otherwise it is queued again to resume from its checkpoint.
fn recover(store: &mut Store, models_root: &Path, record: &mut JobRecord) -> anyhow::Result<()> {
    if record.result_version > 0 {
        let dir = artifact::version_dir(models_root, &record.result_model, record.result_version);
        let written =
            artifact::read_manifest(&dir).is_ok_and(|m| m.provenance.notes == job_note(record.id, &record.spec));
        if written {
            record.state = State::Succeeded;
            record.finished_ms = Some(now_ms());
            store.update(record, Some("succeeded (its model version was written before the restart)"))?;
            tracing::info!(job = record.id, model = %record.result_model, version = record.result_version, "job had finished before the restart");
            return Ok(());
        }
        record.result_model.clear();
        record.result_version = 0;
    }
    let checkpoint = store.checkpoint(record.id)?;
    record.state = State::Queued;
    record.resumes += u32::from(checkpoint.is_some());
    let event = match &checkpoint {
        Some(c) => format!("queued after a restart; resumes from its checkpoint in phase {}", c.phase),
        None => "queued after a restart; starts over (no checkpoint yet)".to_string(),
    };
    store.update(record, Some(&event))?;
    tracing::info!(job = record.id, "{event}");
    Ok(())
}

fn not_found(id: u64) -> Status {
    Status::not_found(format!("no job with id `{id}`"))
}

fn internal(e: anyhow::Error) -> Status {
    tracing::error!(error = %format!("{e:#}"), "job store");
    Status::internal("the job store failed; see the prrd log")
}

/// A job id from a request field: a decimal number.
pub fn parse_id(field: &str, id: &str) -> Result<u64, Status> {
    id.trim().parse::<u64>().map_err(|_| Status::invalid_argument(format!("invalid `{field}`: `{id}` is not a job id")))
}

/// Served models, as job validation sees them.
pub struct RegistryModels<'a>(pub &'a crate::registry::Registry);

impl spec::Models for RegistryModels<'_> {
    fn stack(&self, name: &str, version: u32) -> Result<(Stack, u32), Status> {
        let served = self.0.resolve(name, version).map_err(|e| {
            let s = Status::from(e);
            Status::new(s.code(), format!("`base_model`: {}", s.message()))
        })?;
        Ok((served.model.stack.clone(), served.version()))
    }
}
