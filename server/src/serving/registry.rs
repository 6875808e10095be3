//! The model registry: every served model version, loaded from `<models root>/<name>/<version>/`.
//!
//! The served set is an immutable [`Snapshot`] behind a lock; a change builds a new snapshot and
//! swaps it in whole, so "latest" moves atomically, and a request that resolved a version holds
//! an `Arc` to it and finishes on it even if it is unloaded meanwhile. A version that fails to
//! load changes nothing and is reported.
//!
//! Loading reads each version's files once, carefully ([`artifact::read`] with the models root
//! and the file size limit), and builds its ONNX Runtime sessions from the bytes read, all with
//! no lock held: only the swap of the snapshot takes the lock, for a moment. Loads of one model
//! are serialised (one per-model lock), loads of different models are not, so a slow file holds
//! up nothing but its own model: not Load, Reload or SIGHUP of other models, not job saves, not
//! requests. Unloading never waits for a load; a load that finishes after its model or version
//! was unloaded publishes nothing.
//!
//! With `keep_versions` N > 0, whenever a version newer than every served one of its model is
//! loaded (Load, Reload, SIGHUP, a job's save), only the newest N stay loaded; older ones are
//! dropped from memory (never from disk), and scans do not load versions that would be dropped.
//! A version loaded by number with LoadModel stays until the next newer version arrives.
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};

use prr_engine::artifact::{self, Model, ReadLimits};
use prr_engine::runtime::StackSession;

use crate::config::check::ConfigError;
use crate::serving::batcher::{BatchConfig, Batcher, Head};
use crate::serving::error::{Error, Result};
use crate::telemetry::metrics::Metrics;

/// Default largest model file, in MiB, that the registry reads.
pub const DEFAULT_MAX_MODEL_FILE_MB: u64 = 256;
/// The largest `--max-model-file-mb` accepted (1 TiB).
const MAX_MODEL_FILE_MB: u64 = 1 << 20;

/// How the registry loads model folders.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadingConfig {
    /// Largest file read from a model folder, in bytes.
    pub max_file_bytes: u64,
    /// Versions of a model that stay loaded (the newest ones); 0 keeps every version.
    pub keep_versions: usize,
}

impl Default for LoadingConfig {
    fn default() -> Self {
        LoadingConfig { max_file_bytes: DEFAULT_MAX_MODEL_FILE_MB << 20, keep_versions: 0 }
    }
}

impl LoadingConfig {
    /// The options as given (`None`: the default), checked: a file size limit of at least 1 MiB.
    pub fn new(max_model_file_mb: Option<u64>, keep_versions: Option<usize>) -> Result<Self, ConfigError> {
        let mb = max_model_file_mb.unwrap_or(DEFAULT_MAX_MODEL_FILE_MB);
        if !(1..=MAX_MODEL_FILE_MB).contains(&mb) {
            return Err(ConfigError(format!("max_model_file_mb is {mb}, must be in [1, {MAX_MODEL_FILE_MB}]")));
        }
        Ok(LoadingConfig { max_file_bytes: mb << 20, keep_versions: keep_versions.unwrap_or(0) })
    }
}

/// One loaded model version, with its inference queue and threads.
#[derive(Debug)]
pub struct ServedModel {
    /// The folder it was loaded from.
    pub dir: PathBuf,
    /// The model (manifest, stack, provenance) as loaded.
    pub model: Model,
    /// The task weights serving applies.
    pub head: Head,
    /// Its inference queue.
    pub batcher: Batcher,
}

impl ServedModel {
    /// The model's name.
    pub fn name(&self) -> &str {
        &self.model.name
    }

    /// The model's version.
    pub fn version(&self) -> u32 {
        self.model.version
    }

    /// The index of `task`, or NOT_FOUND naming the tasks there are.
    pub fn task_index(&self, task: &str) -> Result<usize> {
        self.head.tasks.iter().position(|t| t.name == task).ok_or_else(|| {
            let known: Vec<&str> = self.head.tasks.iter().map(|t| t.name.as_str()).collect();
            Error::UnknownTask {
                model: self.name().to_string(),
                version: self.version(),
                task: task.to_string(),
                known: known.join(", "),
            }
        })
    }
}

/// The served versions of every model, and what scans leave alone.
#[derive(Clone, Debug, Default)]
pub struct Snapshot {
    /// Versions by model name; a model's latest is its highest version.
    pub models: BTreeMap<String, BTreeMap<u32, Arc<ServedModel>>>,
    /// Models and versions unloaded on purpose.
    unloaded: Unloaded,
}

impl Snapshot {
    /// Number of served model versions.
    pub fn version_count(&self) -> usize {
        self.models.values().map(BTreeMap::len).sum()
    }

    /// Inserts loaded versions of `name`, except those unloaded meanwhile; when one is newer
    /// than every served version of the model, keeps only the newest `keep` (0: all). Returns
    /// the versions dropped by the policy.
    fn insert(&mut self, name: &str, ready: Vec<Arc<ServedModel>>, keep: usize) -> Vec<u32> {
        if self.unloaded.names.contains(name) {
            return Vec::new();
        }
        let versions = self.models.entry(name.to_string()).or_default();
        let newest = versions.keys().next_back().copied().unwrap_or(0);
        let mut newer = false;
        for m in ready {
            if self.unloaded.versions.contains(&(name.to_string(), m.version())) {
                continue;
            }
            newer |= m.version() > newest;
            versions.insert(m.version(), m);
        }
        let mut dropped = Vec::new();
        if keep > 0 && newer {
            while versions.len() > keep {
                if let Some((v, _)) = versions.pop_first() {
                    dropped.push(v);
                }
            }
        }
        if versions.is_empty() {
            self.models.remove(name);
        }
        dropped
    }
}

/// A version that failed to load.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Failure {
    /// The version (0 when the failure is about the model folder).
    pub version: u32,
    /// Why.
    pub reason: String,
}

/// The served state of one model after a change.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ModelStatus {
    /// The model's name.
    pub name: String,
    /// Every loaded version, ascending.
    pub versions: Vec<u32>,
    /// Versions loaded by this change.
    pub loaded: Vec<u32>,
    /// Versions that failed to load in this change.
    pub failures: Vec<Failure>,
}

impl ModelStatus {
    /// The version `0` resolves to, or 0 when nothing is served.
    pub fn latest(&self) -> u32 {
        self.versions.last().copied().unwrap_or(0)
    }
}

/// What rescans leave alone: models and versions that were unloaded on purpose.
#[derive(Clone, Debug, Default)]
struct Unloaded {
    names: BTreeSet<String>,
    versions: BTreeSet<(String, u32)>,
}

/// Called with a model's name and version on the loading thread before the version's files
/// are read: lets tests make a load slow.
pub type ReadHook = Arc<dyn Fn(&str, u32) + Send + Sync>;

/// The registry of served models.
pub struct Registry {
    root: PathBuf,
    batch: BatchConfig,
    loading: LoadingConfig,
    metrics: Arc<Metrics>,
    served: RwLock<Arc<Snapshot>>,
    /// One lock per model name: loads of one model run one at a time.
    model_locks: Mutex<BTreeMap<String, Arc<tokio::sync::Mutex<()>>>>,
    read_hook: RwLock<Option<ReadHook>>,
}

impl Registry {
    /// An empty registry over `root`, with the default [`LoadingConfig`].
    pub fn new(root: &Path, batch: BatchConfig, metrics: Arc<Metrics>) -> Self {
        Registry {
            root: root.to_path_buf(),
            batch,
            loading: LoadingConfig::default(),
            metrics,
            served: RwLock::new(Arc::new(Snapshot::default())),
            model_locks: Mutex::new(BTreeMap::new()),
            read_hook: RwLock::new(None),
        }
    }

    /// The registry with `loading` instead of the default.
    pub fn with_loading(self, loading: LoadingConfig) -> Self {
        Registry { loading, ..self }
    }

    /// Sets (or clears) the hook called before each version's files are read. For tests.
    #[doc(hidden)]
    pub fn set_read_hook(&self, hook: Option<ReadHook>) {
        *self.read_hook.write().unwrap_or_else(|p| p.into_inner()) = hook;
    }

    /// The models root.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// How versions are loaded and how many stay loaded.
    pub fn loading(&self) -> LoadingConfig {
        self.loading
    }

    /// The current served set.
    pub fn snapshot(&self) -> Arc<Snapshot> {
        self.served.read().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// The served version `version` of `name` (0: latest).
    pub fn resolve(&self, name: &str, version: u32) -> Result<Arc<ServedModel>> {
        let snapshot = self.served.read().unwrap_or_else(|p| p.into_inner());
        let versions = snapshot.models.get(name).ok_or_else(|| Error::UnknownModel(name.to_string()))?;
        let found = if version == 0 { versions.values().next_back() } else { versions.get(&version) };
        if let Some(found) = found {
            return Ok(found.clone());
        }
        let loaded = versions.keys().map(u32::to_string).collect::<Vec<_>>().join(", ");
        let newer = versions.range(version + 1..).count();
        let why = if snapshot.unloaded.versions.contains(&(name.to_string(), version)) {
            Some("it was unloaded with UnloadModel".to_string())
        } else if self.loading.keep_versions > 0
            && newer >= self.loading.keep_versions
            && artifact::version_dir(&self.root, name, version).is_dir()
        {
            let keep = self.loading.keep_versions;
            Some(format!("only the newest {keep} versions of a model stay loaded (--keep-versions {keep})"))
        } else {
            None
        };
        Err(match why {
            Some(why) => Error::NotLoaded { model: name.to_string(), version, why, loaded },
            None => Error::UnknownVersion { model: name.to_string(), version, loaded },
        })
    }

    /// Applies `change` to a copy of the served set and swaps it in; returns what `change` did.
    fn publish<T>(&self, change: impl FnOnce(&mut Snapshot) -> T) -> T {
        let mut guard = self.served.write().unwrap_or_else(|p| p.into_inner());
        let mut next = Snapshot::clone(&guard);
        let out = change(&mut next);
        self.metrics.models_loaded.set(next.version_count() as i64);
        *guard = Arc::new(next);
        out
    }

    fn status(&self, name: &str, loaded: Vec<u32>, failures: Vec<Failure>) -> ModelStatus {
        let versions: Vec<u32> =
            self.snapshot().models.get(name).map(|v| v.keys().copied().collect()).unwrap_or_default();
        let loaded = loaded.into_iter().filter(|v| versions.contains(v)).collect();
        ModelStatus { name: name.to_string(), versions, loaded, failures }
    }

    /// The lock that serialises loads of `name`.
    fn model_lock(&self, name: &str) -> Arc<tokio::sync::Mutex<()>> {
        let mut locks = self.model_locks.lock().unwrap_or_else(|p| p.into_inner());
        locks.entry(name.to_string()).or_default().clone()
    }

    /// Reads one version from disk and starts its inference threads, off the async workers and
    /// with no lock held.
    async fn load_version(&self, name: &str, version: u32) -> Result<Arc<ServedModel>> {
        let dir = artifact::version_dir(&self.root, name, version);
        let (batch, metrics) = (self.batch, self.metrics.clone());
        let limits = ReadLimits { max_file_bytes: self.loading.max_file_bytes, root: Some(self.root.clone()) };
        let hook = self.read_hook.read().unwrap_or_else(|p| p.into_inner()).clone();
        let label = format!("{name}/{version}");
        let task = tokio::task::spawn_blocking(move || -> Result<ServedModel> {
            if let Some(hook) = hook {
                hook(&label, version);
            }
            // Every file read once; the sessions are built from the bytes that were checked.
            let folder = Arc::new(artifact::read(&dir, &limits)?);
            let model = folder.model.clone();
            let head = Head::new(&model.stack);
            // One ONNX Runtime session per inference thread, each with one intra-op thread.
            let batcher =
                Batcher::start(label, head.clone(), batch, metrics, move || StackSession::from_folder(&folder, 1))?;
            Ok(ServedModel { dir, model, head, batcher })
        });
        let served = task.await.map_err(|e| Error::Internal(format!("loading {name}/{version}: {e}")))??;
        Ok(Arc::new(served))
    }

    /// Loads versions of `name` (the caller holds its model lock), newest first, then publishes
    /// every success at once. With `keep_versions` N, stops at a version that N newer served or
    /// loaded versions would drop at once.
    async fn load_versions(&self, name: &str, mut versions: Vec<u32>) -> (Vec<u32>, Vec<Failure>) {
        versions.sort_unstable_by(|a, b| b.cmp(a));
        let keep = self.loading.keep_versions;
        let served: Vec<u32> =
            self.snapshot().models.get(name).map(|v| v.keys().copied().collect()).unwrap_or_default();
        let (mut loaded, mut failures, mut ready) = (Vec::new(), Vec::new(), Vec::new());
        for v in versions {
            if keep > 0 && served.iter().filter(|s| **s > v).count() + loaded.len() >= keep {
                break;
            }
            match self.load_version(name, v).await {
                Ok(m) => {
                    tracing::info!(model = name, version = v, dir = %m.dir.display(), "loaded");
                    loaded.push(v);
                    ready.push(m);
                }
                Err(e) => {
                    tracing::warn!(model = name, version = v, error = %e, "cannot load; what was served is untouched");
                    failures.push(Failure { version: v, reason: e.to_string() });
                }
            }
        }
        loaded.sort_unstable();
        failures.sort_by_key(|f| f.version);
        if !ready.is_empty() {
            let dropped = self.publish(|s| s.insert(name, ready, keep));
            if !dropped.is_empty() {
                tracing::info!(model = name, unloaded = ?dropped, keep_versions = keep, "older versions unloaded (--keep-versions)");
            }
        }
        (loaded, failures)
    }

    /// Versions of `name` on disk that are not served and not unloaded on purpose.
    fn new_versions(&self, name: &str) -> Result<Vec<u32>> {
        let served = self.snapshot();
        let have = served.models.get(name);
        Ok(artifact::versions(&self.root, name)?
            .into_iter()
            .filter(|v| have.is_none_or(|h| !h.contains_key(v)))
            .filter(|v| !served.unloaded.versions.contains(&(name.to_string(), *v)))
            .collect())
    }

    /// Loads the new versions of `name`, waiting for its model lock.
    async fn rescan_one(&self, name: &str, lock: tokio::sync::OwnedMutexGuard<()>) -> ModelStatus {
        let (loaded, failures) = match self.new_versions(name) {
            Ok(v) => self.load_versions(name, v).await,
            Err(e) => (Vec::new(), vec![Failure { version: 0, reason: e.to_string() }]),
        };
        drop(lock);
        self.status(name, loaded, failures)
    }

    /// Rescans the models root: `Some(name)` for one model (which also brings back a model
    /// unloaded as a whole), `None` for every model folder except those unloaded on purpose.
    /// Loads new versions; failures are reported and logged, never applied. Every model that no
    /// load holds is scanned first; those being loaded are scanned once their load is done.
    pub async fn rescan(&self, name: Option<&str>) -> Result<Vec<ModelStatus>> {
        let names = match name {
            Some(n) => {
                artifact::validate_name(n).map_err(|r| Error::invalid("name", r))?;
                if !self.snapshot().models.contains_key(n) && artifact::versions(&self.root, n)?.is_empty() {
                    return Err(Error::UnknownModel(n.to_string()));
                }
                self.publish(|s| s.unloaded.names.remove(n));
                vec![n.to_string()]
            }
            None => {
                let snapshot = self.snapshot();
                let mut all: BTreeSet<String> = artifact::names(&self.root)?.into_iter().collect();
                all.extend(snapshot.models.keys().cloned());
                all.into_iter().filter(|n| !snapshot.unloaded.names.contains(n)).collect()
            }
        };
        let mut out = BTreeMap::new();
        let mut busy = Vec::new();
        for n in names {
            match self.model_lock(&n).try_lock_owned() {
                Ok(lock) => {
                    let status = self.rescan_one(&n, lock).await;
                    out.insert(n, status);
                }
                Err(_) => busy.push(n),
            }
        }
        for n in busy {
            tracing::info!(model = %n, "a load of this model is in progress; it is rescanned after it");
            let lock = self.model_lock(&n).lock_owned().await;
            let status = self.rescan_one(&n, lock).await;
            out.insert(n, status);
        }
        Ok(out.into_values().collect())
    }

    /// Loads the new versions of `name` on disk, after any load of it in progress, unless the
    /// model was unloaded on purpose (`None` then): what a repository's poll does for a model it
    /// fetched versions of.
    pub async fn refresh(&self, name: &str) -> Option<ModelStatus> {
        if self.snapshot().unloaded.names.contains(name) {
            return None;
        }
        let lock = self.model_lock(name).lock_owned().await;
        Some(self.rescan_one(name, lock).await)
    }

    /// Loads `name` (every new version, or just `version`), also after an unload. Fails when
    /// nothing of it is served afterwards, or when the one version asked for fails.
    pub async fn load(&self, name: &str, version: u32) -> Result<ModelStatus> {
        artifact::validate_name(name).map_err(|r| Error::invalid("name", r))?;
        // Checked before the model lock is taken, so that names with nothing on disk create none.
        let on_disk = artifact::versions(&self.root, name)?;
        if on_disk.is_empty() && !self.snapshot().models.contains_key(name) {
            return Err(Error::UnknownModel(name.to_string()));
        }
        if version != 0 && !on_disk.contains(&version) && self.resolve(name, version).is_err() {
            return Err(Error::UnknownVersion {
                model: name.to_string(),
                version,
                loaded: "none on disk with that number".into(),
            });
        }
        let lock = self.model_lock(name).lock_owned().await;
        if version == 0 {
            self.publish(|s| {
                s.unloaded.names.remove(name);
                s.unloaded.versions.retain(|(n, _)| n != name);
            });
            let new = self.new_versions(name)?;
            let (loaded, failures) = self.load_versions(name, new).await;
            drop(lock);
            let status = self.status(name, loaded, failures);
            if status.versions.is_empty() {
                let reasons: Vec<String> = status.failures.iter().map(|f| f.reason.clone()).collect();
                return Err(Error::NothingLoaded { model: name.to_string(), reason: reasons.join("; ") });
            }
            return Ok(status);
        }
        self.publish(|s| {
            s.unloaded.names.remove(name);
            s.unloaded.versions.remove(&(name.to_string(), version));
        });
        if self.resolve(name, version).is_ok() {
            return Ok(self.status(name, Vec::new(), Vec::new()));
        }
        // The one version asked for is loaded whatever the keep policy would say of it.
        let (loaded, mut failures) = match self.load_version(name, version).await {
            Ok(m) => {
                tracing::info!(model = name, version, dir = %m.dir.display(), "loaded");
                let dropped = self.publish(|s| s.insert(name, vec![m], self.loading.keep_versions));
                if !dropped.is_empty() {
                    tracing::info!(model = name, unloaded = ?dropped, "older versions unloaded (--keep-versions)");
                }
                (vec![version], Vec::new())
            }
            Err(e) => (Vec::new(), vec![Failure { version, reason: e.to_string() }]),
        };
        drop(lock);
        match failures.pop() {
            Some(f) => Err(Error::LoadFailed { model: name.to_string(), version, reason: f.reason }),
            None => {
                let status = self.status(name, loaded, failures);
                if !status.versions.contains(&version) {
                    return Err(Error::LoadFailed {
                        model: name.to_string(),
                        version,
                        reason: "it was unloaded while it was loading".into(),
                    });
                }
                Ok(status)
            }
        }
    }

    /// Stops serving `name` (every version, or just `version`); rescans of every model leave it
    /// alone until it is loaded again. Requests holding the version finish on it. Never waits for
    /// a load in progress: one of what was unloaded publishes nothing.
    pub async fn unload(&self, name: &str, version: u32) -> Result<ModelStatus> {
        self.resolve(name, version)?;
        if version == 0 {
            self.publish(|s| {
                s.unloaded.names.insert(name.to_string());
                s.models.remove(name);
            });
        } else {
            self.publish(|s| {
                s.unloaded.versions.insert((name.to_string(), version));
                if let Some(v) = s.models.get_mut(name) {
                    v.remove(&version);
                    if v.is_empty() {
                        s.models.remove(name);
                    }
                }
            });
        }
        tracing::info!(model = name, version, "unloaded");
        Ok(self.status(name, Vec::new(), Vec::new()))
    }
}
