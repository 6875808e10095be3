//! The models root behind the registry: a folder served in place, or the local mirror of an
//! object-store repository ([`Mirror`]), and the loop that polls either one.
//!
//! A mirror polls the repository with [`Watcher::poll`] (one LIST when nothing changed), fetches
//! the versions it would keep loaded (`--keep-versions`) with [`Repository::fetch`], which checks
//! every SHA-256 before the version folder appears, and has the registry load them. Fetches run
//! in the background, one task per model, so a slow model holds up neither the poll loop nor
//! other models. A version refused (a bad manifest, a file that does not match it) or that fails
//! to load is logged and counted, what was served keeps serving, and it is not fetched again
//! until its manifest changes. An unreachable store is logged once per outage and shown in the
//! `prrd_repository_*` metrics; the next poll that succeeds catches up.
use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use prr_engine::artifact;
use prr_repository::{Error as RepoError, Options, Repository, VersionRef, Watcher};
use tokio::task::JoinHandle;

use crate::config::check::ConfigError;
use crate::serving::registry::Registry;
use crate::telemetry::metrics::Metrics;

/// Checks an object-store `--models` URL (scheme, bucket) without asking the store.
pub fn check_location(url: &str) -> Result<(), ConfigError> {
    open(url, &[], Options::default().max_file_bytes).map(drop)
}

/// Opens the repository at `url`; store options come from the environment, then `store`.
pub fn open(url: &str, store: &[(String, String)], max_file_bytes: u64) -> Result<Repository, ConfigError> {
    Repository::open(url, Options { store: store.to_vec(), max_file_bytes, ..Options::default() })
        .map_err(|e| ConfigError(format!("--models {e}")))
}

/// Seconds since the Unix epoch.
fn unix_now() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs() as i64)
}

/// The local mirror of an object-store repository (see the module docs).
pub struct Mirror {
    repository: Repository,
    registry: Arc<Registry>,
    metrics: Arc<Metrics>,
    watcher: tokio::sync::Mutex<Watcher>,
    /// Versions refused or failed to load, not fetched again until their manifest changes.
    failed: Mutex<BTreeSet<VersionRef>>,
    /// Models whose fetch task is running.
    fetching: Mutex<BTreeSet<String>>,
    /// Whether the last poll reached the store (`None` before the first).
    up: Mutex<Option<bool>>,
    /// Wakes the poll loop at once (SIGHUP, ReloadModel).
    now: tokio::sync::Notify,
    stopped: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Mirror {
    /// A mirror of `repository` into the registry's models root.
    pub fn new(repository: Repository, registry: Arc<Registry>, metrics: Arc<Metrics>) -> Arc<Mirror> {
        Arc::new(Mirror {
            watcher: tokio::sync::Mutex::new(Watcher::new(repository.clone())),
            repository,
            registry,
            metrics,
            failed: Mutex::default(),
            fetching: Mutex::default(),
            up: Mutex::new(None),
            now: tokio::sync::Notify::new(),
            stopped: AtomicBool::new(false),
        })
    }

    /// The repository mirrored.
    pub fn repository(&self) -> &Repository {
        &self.repository
    }

    /// Polls once and starts the fetches of what is new; returns their tasks. An unreachable
    /// store is an error, logged once per outage and counted.
    pub async fn poll(self: &Arc<Self>) -> Result<Vec<JoinHandle<()>>, RepoError> {
        let mut watcher = self.watcher.lock().await;
        let polled = watcher.poll().await;
        self.record_poll(polled.as_ref().err());
        let changes = polled?;
        for r in &changes.refused {
            // An upload in progress has no manifest yet: not a fault of the repository.
            if r.reason.starts_with("no manifest") {
                tracing::debug!(model = %r.model, version = r.version, "uncommitted version in the repository");
            } else {
                self.refused(&VersionRef { model: r.model.clone(), version: r.version }, &r.to_string());
            }
        }
        {
            let mut failed = lock(&self.failed);
            for v in &changes.added {
                failed.remove(v);
            }
        }
        let mut wanted: BTreeMap<String, Vec<u32>> = BTreeMap::new();
        for v in watcher.served() {
            wanted.entry(v.model).or_default().push(v.version);
        }
        drop(watcher);
        let keep = self.registry.loading().keep_versions;
        let mut tasks = Vec::new();
        for (model, mut versions) in wanted {
            versions.sort_unstable_by(|a, b| b.cmp(a));
            if keep > 0 {
                versions.truncate(keep);
            }
            let root = self.registry.root();
            let failed = lock(&self.failed);
            versions.retain(|&v| {
                !artifact::version_dir(root, &model, v).exists()
                    && !failed.contains(&VersionRef { model: model.clone(), version: v })
            });
            drop(failed);
            if versions.is_empty() || !lock(&self.fetching).insert(model.clone()) {
                continue;
            }
            let me = self.clone();
            tasks.push(tokio::spawn(async move {
                me.fetch_model(&model, &versions).await;
                lock(&me.fetching).remove(&model);
            }));
        }
        Ok(tasks)
    }

    /// Polls and waits for the fetches and loads it started.
    pub async fn sync(self: &Arc<Self>) -> Result<(), RepoError> {
        for t in self.poll().await? {
            let _ = t.await;
        }
        Ok(())
    }

    /// Wakes the poll loop at once.
    pub fn poll_now(&self) {
        self.now.notify_one();
    }

    /// Stops the poll loop at its next wake-up.
    pub fn stop(&self) {
        self.stopped.store(true, Ordering::SeqCst);
        self.now.notify_one();
    }

    /// Polls every `interval` (and at once on [`Mirror::poll_now`]) until [`Mirror::stop`];
    /// `ready` is called once the first successful poll's versions are fetched and loaded.
    pub async fn run(self: Arc<Self>, interval: Duration, ready: impl FnOnce()) {
        let mut ready = Some(ready);
        while !self.stopped.load(Ordering::SeqCst) {
            // An error is logged and counted by the poll; the next one tries again.
            if let Ok(tasks) = self.poll().await
                && let Some(ready) = ready.take()
            {
                for t in tasks {
                    let _ = t.await;
                }
                ready();
            }
            let _ = tokio::time::timeout(interval, self.now.notified()).await;
        }
    }

    /// Removes the uncommitted versions older than `older_than` every `older_than`, from now.
    pub async fn sweep_every(self: Arc<Self>, older_than: Duration) {
        while !self.stopped.load(Ordering::SeqCst) {
            match self.repository.sweep(older_than).await {
                Ok(s) if !s.removed.is_empty() => {
                    let removed: Vec<String> = s.removed.iter().map(ToString::to_string).collect();
                    tracing::info!(?removed, objects = s.objects, "swept uncommitted versions from the repository");
                }
                Ok(_) => {}
                Err(e) => tracing::warn!(error = %e, "cannot sweep the repository"),
            }
            tokio::time::sleep(older_than).await;
        }
    }

    fn record_poll(&self, error: Option<&RepoError>) {
        let m = &self.metrics;
        let mut up = lock(&self.up);
        match error {
            None => {
                m.repository_up.set(1);
                m.repository_last_success.set(unix_now());
                if *up == Some(false) {
                    tracing::info!(repository = self.repository.location(), "the model repository answers again");
                }
                *up = Some(true);
            }
            Some(e) => {
                m.repository_up.set(0);
                m.repository_poll_errors.inc();
                if *up != Some(false) {
                    tracing::warn!(repository = self.repository.location(), error = %e, "cannot poll the model repository; serving what is loaded until it answers");
                }
                *up = Some(false);
            }
        }
    }

    fn refused(&self, v: &VersionRef, reason: &str) {
        self.metrics.repository_versions_refused.inc();
        lock(&self.failed).insert(v.clone());
        tracing::warn!(model = %v.model, version = v.version, reason, "version refused; what was served keeps serving");
    }

    /// Fetches `versions` of `model` (newest first) into the mirror, then loads them.
    async fn fetch_model(&self, model: &str, versions: &[u32]) {
        let mut fetched = Vec::new();
        for &version in versions {
            let dest = artifact::version_dir(self.registry.root(), model, version);
            let v = VersionRef { model: model.to_string(), version };
            match self.repository.fetch(model, version, &dest).await {
                Ok(f) => {
                    self.metrics.repository_versions_fetched.inc();
                    tracing::info!(model, version, files = f.files, bytes = f.bytes, "fetched from the repository");
                    fetched.push(version);
                }
                // Another fetch (a job's publish on this daemon) put it there first.
                Err(RepoError::DestinationExists { .. }) => fetched.push(version),
                Err(RepoError::Refused(r)) => self.refused(&v, &r.to_string()),
                // The store went away meanwhile: the next poll tries again.
                Err(e) => {
                    tracing::warn!(model, version, error = %e, "cannot fetch from the repository; trying again at the next poll");
                    break;
                }
            }
        }
        if fetched.is_empty() {
            return;
        }
        if let Some(status) = self.registry.refresh(model).await {
            for f in &status.failures {
                self.refused(&VersionRef { model: model.to_string(), version: f.version }, &f.reason);
            }
        }
    }
}

/// Polls a plain models folder: a rescan of every model every `interval`, as SIGHUP does, so that
/// replicas can share a mounted volume.
pub async fn rescan_every(registry: Arc<Registry>, metrics: Arc<Metrics>, interval: Duration) {
    let mut failing = false;
    loop {
        tokio::time::sleep(interval).await;
        match registry.rescan(None).await {
            Ok(_) => {
                metrics.repository_up.set(1);
                metrics.repository_last_success.set(unix_now());
                if std::mem::take(&mut failing) {
                    tracing::info!(root = %registry.root().display(), "the models root can be read again");
                }
            }
            Err(e) => {
                metrics.repository_up.set(0);
                metrics.repository_poll_errors.inc();
                if !std::mem::replace(&mut failing, true) {
                    tracing::warn!(root = %registry.root().display(), error = %e, "cannot rescan the models root");
                }
            }
        }
    }
}

/// The committed version of `model`, from `from` on, whose manifest's provenance has `note`: a
/// job's own version, found again after a publish whose answer was lost.
pub async fn find_published(repository: &Repository, model: &str, from: u32, note: &str) -> Option<u32> {
    let listing = repository.list().await.ok()?;
    for v in listing.served.iter().filter(|v| v.model == model && v.version >= from) {
        let Ok(Some(bytes)) = repository.manifest(model, v.version).await else { continue };
        let manifest: serde_json::Value = serde_json::from_slice(&bytes).unwrap_or_default();
        if manifest.pointer("/provenance/notes").and_then(serde_json::Value::as_str) == Some(note) {
            return Some(v.version);
        }
    }
    None
}
