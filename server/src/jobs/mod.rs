//! Training jobs in the daemon: a bounded pool of job threads that run the engine's algorithms
//! (the same `runner`/`algo` code as `prrd experiment`), a durable SQLite job store, periodic
//! checkpoints, resumption after a restart, and the new model version served when a job ends.
//!
//! Life of a job: `QUEUED` (in the store, waiting for a pool slot) → `RUNNING` → `SUCCEEDED`,
//! `FAILED` or `CANCELLED`. A job that was `RUNNING` when the daemon stopped (cleanly or by
//! `kill -9`) is queued again at the next start and continues from its last checkpoint, after a
//! backoff when that run made no progress (took no checkpoint); after `--job-max-restarts` such
//! runs in a row it is `HELD` instead, until an operator resumes it ([`Jobs::resume`]). Only
//! SUCCEEDED drops a job's checkpoint. The model
//! version is written atomically (a `.tmp-*` folder renamed into place); the version it will have
//! is stored first, so that a restart between the rename and the final state change finds the
//! version and marks the job done instead of training it again. With an object-store repository
//! the version is published instead (`train`), which may give it a later number; a restart finds
//! it in the synced mirror by the job's note, from the stored number on ([`recovery`]).
//!
//! Modules: [`spec`] (what a job is asked, validated), [`hyperparameters`] (resolved at
//! submission and stored with the job), [`store`] (SQLite), [`progress`] (reports
//! and checkpoints of a running phase), `train` (running the engine's algorithms, writing the
//! version), [`recovery`] (after a restart), `retention` (deleting old finished jobs),
//! [`config`] and [`error`]. No gRPC type appears
//! here: the API converts requests and answers, and maps [`Error`] to statuses.
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, Weak};
use std::time::{Duration, Instant};

use prr_engine::stack::Stack;
use tokio::sync::watch;

pub mod config;
pub mod error;
mod finite;
pub mod hyperparameters;
pub mod progress;
pub mod recovery;
mod remote;
mod retention;
pub mod spec;
pub mod store;
mod train;

pub use config::JobsConfig;
pub use error::{Error, Result};
use spec::{JobSpec, Limits, Submission};
use store::{JobRecord, State, Store, now_ms};

use crate::remote::{self as games, Hub};
use crate::serving::registry::Registry;
use crate::telemetry::metrics::{JobStateLabels, Metrics};

/// File name of the job store in the data folder.
pub const STORE_FILE: &str = "jobs.sqlite3";
/// Folder of the data folder where versions are saved before they are published.
pub const STAGING: &str = "publishing";

struct Entry {
    record: JobRecord,
    watch: watch::Sender<JobRecord>,
    /// Stops the training (cancel or shutdown).
    stop: Arc<AtomicBool>,
    /// A user asked for the cancellation (not the shutdown).
    cancel_requested: bool,
    /// A queued job is not started before this (the backoff after runs without progress).
    not_before: Option<Instant>,
}

impl Entry {
    fn new(record: JobRecord, not_before: Option<Instant>) -> Entry {
        let (watch, _) = watch::channel(record.clone());
        Entry { record, watch, stop: Arc::default(), cancel_requested: false, not_before }
    }
}

#[derive(Default)]
struct Inner {
    jobs: BTreeMap<u64, Entry>,
    queue: VecDeque<u64>,
}

/// The jobs of the daemon.
pub struct Jobs {
    /// This pool, for callbacks that outlive a borrow (a remote batch's status reports).
    me: Weak<Jobs>,
    inner: Mutex<Inner>,
    wake: Condvar,
    /// Wakes the retention thread (at the shutdown); waited on with `inner`.
    retention_wake: Condvar,
    store: Mutex<Store>,
    config: JobsConfig,
    models_root: PathBuf,
    registry: Arc<Registry>,
    runtime: tokio::runtime::Handle,
    shutting_down: AtomicBool,
    workers: Mutex<Vec<std::thread::JoinHandle<()>>>,
    /// Serialises the choice and the writing of new model versions.
    writing: Mutex<()>,
    metrics: Arc<Metrics>,
    /// The remote environments: games attach to the jobs registered there.
    hub: Arc<Hub>,
    /// The object-store repository new versions are published to (`None`: they are saved into
    /// the models folder).
    repository: Option<prr_repository::Repository>,
    /// Where a version is saved before it is published.
    staging: PathBuf,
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
    /// pool; jobs on remote environments wait for games at `hub`; with a `repository`, new
    /// versions are published to it (the registry's root is then its mirror, synced before).
    /// Must be called inside a tokio runtime (new versions are registered through it).
    pub fn open(
        data_dir: &Path,
        registry: Arc<Registry>,
        metrics: Arc<Metrics>,
        config: JobsConfig,
        hub: Arc<Hub>,
        repository: Option<prr_repository::Repository>,
    ) -> anyhow::Result<Arc<Jobs>> {
        let mut store = Store::open(&data_dir.join(STORE_FILE))?;
        let models_root = registry.root().to_path_buf();
        recovery::remove_stale_tmp(&models_root);
        let mut inner = Inner::default();
        let now = Instant::now();
        for mut record in store.jobs()? {
            if record.state == State::Running {
                recovery::recover(&mut store, &models_root, &mut record, config.max_restarts)?;
            }
            let mut not_before = None;
            if record.state == State::Queued {
                inner.queue.push_back(record.id);
                let delay = config.resume_delay(record.restarts);
                if !delay.is_zero() {
                    tracing::info!(
                        job = record.id,
                        restarts = record.restarts,
                        delay_secs = delay.as_secs_f64(),
                        "job resumes after a backoff"
                    );
                    not_before = Some(now + delay);
                }
            }
            inner.jobs.insert(record.id, Entry::new(record, not_before));
        }
        let queued = inner.queue.len();
        for e in inner.jobs.values().filter(|e| e.record.state.takes_games()) {
            if let Some(envs) = e.record.spec.remote_envs() {
                hub.register(e.record.id, envs);
            }
        }
        let jobs = Arc::new_cyclic(|me| Jobs {
            me: me.clone(),
            inner: Mutex::new(inner),
            wake: Condvar::new(),
            retention_wake: Condvar::new(),
            store: Mutex::new(store),
            config,
            models_root,
            registry,
            runtime: tokio::runtime::Handle::current(),
            shutting_down: AtomicBool::new(false),
            workers: Mutex::new(Vec::new()),
            writing: Mutex::new(()),
            metrics,
            hub,
            repository,
            staging: data_dir.join(STAGING),
        });
        jobs.count_states(&lock(&jobs.inner));
        for i in 0..config.max_concurrent.max(1) {
            let me = jobs.clone();
            let handle = std::thread::Builder::new().name(format!("prrd-job-{i}")).spawn(move || me.worker())?;
            lock(&jobs.workers).push(handle);
        }
        let me = jobs.clone();
        let handle =
            std::thread::Builder::new().name("prrd-job-retention".into()).spawn(move || me.retention_loop())?;
        lock(&jobs.workers).push(handle);
        tracing::info!(queued, pool = config.max_concurrent, "job pool started");
        Ok(jobs)
    }

    /// Sets the jobs-by-state gauge from `inner`.
    fn count_states(&self, inner: &Inner) {
        for s in State::ALL {
            let n = inner.jobs.values().filter(|e| e.record.state == s).count();
            self.metrics.jobs.get_or_create(&JobStateLabels { state: s.as_str() }).set(n as i64);
        }
    }

    /// The configuration.
    pub fn config(&self) -> &JobsConfig {
        &self.config
    }

    /// Validates a submission into a job spec, against the served models and the daemon's
    /// limits.
    pub fn validate(&self, submission: &Submission) -> Result<JobSpec> {
        let limits = Limits {
            max_episodes: self.config.max_episodes,
            max_memory_bytes: self.config.max_memory_mb << 20,
            max_remote_instances: self.hub.config().max_instances_per_job as usize,
        };
        spec::validate(submission, &RegistryModels(&self.registry), limits)
    }

    /// Queues a validated job; [`Error::QueueFull`] when the queue is full,
    /// [`Error::ShuttingDown`] during shutdown. Blocks on the store's write: call it off the
    /// async threads.
    pub fn submit(&self, spec: JobSpec) -> Result<JobRecord> {
        if self.shutting_down.load(Ordering::SeqCst) {
            return Err(Error::ShuttingDown);
        }
        let mut inner = lock(&self.inner);
        if inner.queue.len() >= self.config.max_queued {
            return Err(Error::QueueFull { queued: inner.queue.len() });
        }
        // Under the lock: two submissions cannot both pass.
        if let Some((other, task)) = inner.jobs.values().find_map(|e| {
            let r = &e.record;
            let task = (!r.state.is_final() && r.spec.model == spec.model)
                .then(|| r.spec.new_tasks().find(|t| spec.new_tasks().any(|u| u == *t)))
                .flatten()?;
            Some((r, task))
        }) {
            return Err(Error::FailedPrecondition(format!(
                "job {} ({}) already trains task `{task}` into model `{}`; wait for it or cancel it",
                other.id,
                other.state.as_str(),
                spec.model
            )));
        }
        let created_ms = now_ms();
        let id = lock(&self.store).insert(&spec, created_ms).map_err(Error::Store)?;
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
            restarts: 0,
            evaluations: Vec::new(),
            held_reason: String::new(),
        };
        inner.jobs.insert(id, Entry::new(record.clone(), None));
        inner.queue.push_back(id);
        self.register_remote(id, &record.spec);
        self.count_states(&inner);
        drop(inner);
        self.wake.notify_one();
        tracing::info!(job = id, kind = ?record.spec.kind, model = %record.spec.model, "job queued");
        Ok(record)
    }

    /// One job, if there is one with this id (see also [`Jobs::find`]).
    pub fn get(&self, id: u64) -> Option<JobRecord> {
        lock(&self.inner).jobs.get(&id).map(|e| e.record.clone())
    }

    /// One page of the jobs in `states` (every job when empty), newest first: at most `size`
    /// of those with an id below `before` (every id when `None`), and, when more follow, the
    /// `before` of the next page (the last id of this one).
    pub fn list(&self, states: &[State], size: usize, before: Option<u64>) -> (Vec<JobRecord>, Option<u64>) {
        let inner = lock(&self.inner);
        let mut matching = inner
            .jobs
            .range(..before.unwrap_or(u64::MAX))
            .rev()
            .map(|(_, e)| &e.record)
            .filter(|r| states.is_empty() || states.contains(&r.state));
        let page: Vec<JobRecord> = matching.by_ref().take(size).cloned().collect();
        let next = page.last().filter(|_| matching.next().is_some()).map(|r| r.id);
        (page, next)
    }

    /// One job, or [`Error::NoSuchJob`].
    pub fn find(&self, id: u64) -> Result<JobRecord> {
        self.get(id).ok_or(Error::NoSuchJob(id))
    }

    /// Follows a job: the receiver holds its latest record.
    pub fn watch(&self, id: u64) -> Result<watch::Receiver<JobRecord>> {
        lock(&self.inner).jobs.get(&id).map(|e| e.watch.subscribe()).ok_or(Error::NoSuchJob(id))
    }

    /// Cancels a job: a queued or held one at once, a running one at its next rollout (the
    /// returned record may still say RUNNING; watch it). A finished job is returned unchanged.
    pub fn cancel(&self, id: u64) -> Result<JobRecord> {
        let mut inner = lock(&self.inner);
        let queued_at = inner.queue.iter().position(|q| *q == id);
        let entry = inner.jobs.get_mut(&id).ok_or(Error::NoSuchJob(id))?;
        match entry.record.state {
            was @ (State::Queued | State::Held) => {
                entry.record.state = State::Cancelled;
                entry.record.finished_ms = Some(now_ms());
                entry.record.held_reason.clear();
                let event = if was == State::Held { "cancelled while held" } else { "cancelled while queued" };
                lock(&self.store).update(&entry.record, Some(event)).map_err(Error::Store)?;
                entry.watch.send_replace(entry.record.clone());
                let record = entry.record.clone();
                if let Some(i) = queued_at {
                    inner.queue.remove(i);
                }
                self.count_states(&inner);
                self.close_remote(id, Ok(format!("job {id} was cancelled")));
                tracing::info!(job = id, "job {event}");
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

    /// Runs a HELD job again from its checkpoint (queued, with its count of runs without
    /// progress reset); [`Error::FailedPrecondition`] for a job in any other state. Blocks on the
    /// store's write: call it off the async threads.
    pub fn resume(&self, id: u64) -> Result<JobRecord> {
        if self.shutting_down.load(Ordering::SeqCst) {
            return Err(Error::ShuttingDown);
        }
        let mut inner = lock(&self.inner);
        let entry = inner.jobs.get_mut(&id).ok_or(Error::NoSuchJob(id))?;
        if entry.record.state != State::Held {
            return Err(Error::FailedPrecondition(format!(
                "job {id} is {}: only a held job can be resumed",
                entry.record.state.as_str()
            )));
        }
        let mut record = entry.record.clone();
        let checkpoint = lock(&self.store).checkpoint(id).map_err(Error::Store)?;
        record.state = State::Queued;
        record.restarts = 0;
        record.held_reason.clear();
        record.resumes += u32::from(checkpoint.is_some());
        let event = match &checkpoint {
            Some(c) => format!("resumed by an operator; continues from its checkpoint in phase {}", c.phase),
            None => "resumed by an operator; starts over (no checkpoint)".to_string(),
        };
        lock(&self.store).update(&record, Some(&event)).map_err(Error::Store)?;
        entry.record = record.clone();
        entry.not_before = None;
        entry.watch.send_replace(record.clone());
        inner.queue.push_back(id);
        self.register_remote(id, &record.spec);
        self.count_states(&inner);
        drop(inner);
        self.wake.notify_one();
        tracing::info!(job = id, "{event}");
        Ok(record)
    }

    /// Stores a checkpoint of job `id`: progress, so its count of runs without progress is reset
    /// (in the store, in the same transaction, and here).
    fn save_checkpoint(&self, id: u64, c: &store::Checkpoint) -> anyhow::Result<()> {
        let mut inner = lock(&self.inner);
        lock(&self.store).save_checkpoint(id, c)?;
        if let Some(e) = inner.jobs.get_mut(&id) {
            e.record.restarts = 0;
        }
        Ok(())
    }

    /// Stops the pool: running jobs write a checkpoint and stop (they stay RUNNING in the store
    /// and resume at the next start); waits at most `timeout` for the job threads.
    pub fn shutdown(&self, timeout: Duration) {
        self.shutting_down.store(true, Ordering::SeqCst);
        // Taken and released: a thread between its check of the flag and its wait (both under
        // this lock) is then waiting, and is woken.
        drop(lock(&self.inner));
        self.wake.notify_all();
        self.retention_wake.notify_all();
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
                    // Jobs that ended (cancelled) or were held while queued leave the queue.
                    let Inner { jobs, queue } = &mut *inner;
                    queue.retain(|id| jobs.get(id).is_some_and(|e| e.record.state == State::Queued));
                    // The first queued job past its backoff, else the soonest end of one.
                    let now = Instant::now();
                    let due = queue.iter().position(|id| jobs[id].not_before.is_none_or(|t| t <= now));
                    if let Some(at) = due {
                        // Taken under the lock `cancel` takes: a job cancelled before this point
                        // is final and skipped; one cancelled after it is RUNNING to `cancel`,
                        // which then stops it (before, a cancel in between was lost and the job
                        // ran to its budget).
                        let Some(id) = queue.remove(at) else { continue };
                        let Some(entry) = jobs.get_mut(&id) else { continue };
                        entry.record.state = State::Running;
                        entry.not_before = None;
                        break id;
                    }
                    let next = queue.iter().filter_map(|id| jobs[id].not_before).min();
                    inner = match next {
                        Some(t) => {
                            let wait = t.saturating_duration_since(now);
                            self.wake.wait_timeout(inner, wait).unwrap_or_else(|e| e.into_inner()).0
                        }
                        None => self.wake.wait(inner).unwrap_or_else(|e| e.into_inner()),
                    };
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
        if record.state.is_final() {
            remote::no_games(&mut record);
        }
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
        // Counted before the run: a run that takes the daemon down is counted too.
        if let Err(e) = self.change(id, Some(event), |r| {
            r.state = State::Running;
            r.started_ms = Some(now_ms());
            r.restarts += 1;
        }) {
            tracing::error!(job = id, error = %e, "cannot mark the job running");
            return;
        }
        tracing::info!(job = id, kind = ?spec.kind, "job running");
        // tch raises panics on libtorch errors: one job's panic fails that job, not the pool.
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            #[cfg(test)]
            tests::maybe_panic(id);
            self.train(id, &spec, &stop)
        }))
        .unwrap_or_else(|panic| Err(Stop::Failed(format!("the job panicked: {}", panic_message(&*panic)))));
        let cancel_requested = lock(&self.inner).jobs.get(&id).is_some_and(|e| e.cancel_requested);
        let result = match outcome {
            Ok(done) => self.change(id, Some("succeeded"), |r| {
                r.state = State::Succeeded;
                r.result_version = done.version;
                r.final_return = Some(done.final_return);
                r.evaluations = done.evaluations;
                r.finished_ms = Some(now_ms());
            }),
            Err(Stop::Cancelled) if !cancel_requested && self.shutting_down.load(Ordering::SeqCst) => {
                // Stays RUNNING in the store: the next start resumes it from the checkpoint, which
                // it wrote on the way out, so this run does not count against the restarts.
                let event = Some("interrupted by shutdown; resumes at the next start");
                if let Err(e) = self.change(id, event, |r| r.restarts = 0) {
                    tracing::error!(job = id, error = %e, "cannot record the job's interruption");
                }
                self.close_remote(id, Err(games::Error::ShuttingDown));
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
        let state = result.as_ref().map_or("ended", |r| r.state.as_str());
        self.close_remote(id, Ok(format!("job {id} {state}")));
        match result {
            Ok(r) => {
                tracing::info!(job = id, state = r.state.as_str(), model = %r.result_model, version = r.result_version, "job ended")
            }
            Err(e) => tracing::error!(job = id, error = %e, "cannot record the job's end"),
        }
    }
}

/// The message of a caught panic (a `&str` or `String` payload, as `panic!` makes).
fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    match (payload.downcast_ref::<&str>(), payload.downcast_ref::<String>()) {
        (Some(s), _) => (*s).to_string(),
        (_, Some(s)) => s.clone(),
        _ => "a panic without a message".to_string(),
    }
}

#[cfg(test)]
mod tests;

/// Served models, as job validation sees them.
struct RegistryModels<'a>(&'a Registry);

impl spec::Models for RegistryModels<'_> {
    fn stack(&self, name: &str, version: u32) -> Result<(Stack, u32)> {
        let served = self.0.resolve(name, version).map_err(Error::BaseModel)?;
        Ok((served.model.stack.clone(), served.version()))
    }
}
