//! The model registry: every served model version, loaded from `<models root>/<name>/<version>/`.
//!
//! The served set is an immutable [`Snapshot`] behind a lock; a change builds a new snapshot and
//! swaps it in whole, so "latest" moves atomically, and a request that resolved a version holds
//! an `Arc` to it and finishes on it even if it is unloaded meanwhile. Changes are serialised by
//! one async mutex. A version that fails to load changes nothing and is reported.
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

use prr_engine::artifact::{self, Model};
use prr_engine::runtime::StackSession;

use crate::serving::batcher::{BatchConfig, Batcher, Head};
use crate::serving::error::{Error, Result};
use crate::telemetry::metrics::Metrics;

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

/// The served versions of every model.
#[derive(Clone, Debug, Default)]
pub struct Snapshot {
    /// Versions by model name; a model's latest is its highest version.
    pub models: BTreeMap<String, BTreeMap<u32, Arc<ServedModel>>>,
}

impl Snapshot {
    /// Number of served model versions.
    pub fn version_count(&self) -> usize {
        self.models.values().map(BTreeMap::len).sum()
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
#[derive(Debug, Default)]
struct Unloaded {
    names: BTreeSet<String>,
    versions: BTreeSet<(String, u32)>,
}

/// The registry of served models.
pub struct Registry {
    root: PathBuf,
    batch: BatchConfig,
    metrics: Arc<Metrics>,
    served: RwLock<Arc<Snapshot>>,
    changes: tokio::sync::Mutex<Unloaded>,
}

impl Registry {
    /// An empty registry over `root`.
    pub fn new(root: &Path, batch: BatchConfig, metrics: Arc<Metrics>) -> Self {
        Registry {
            root: root.to_path_buf(),
            batch,
            metrics,
            served: RwLock::new(Arc::new(Snapshot::default())),
            changes: tokio::sync::Mutex::new(Unloaded::default()),
        }
    }

    /// The models root.
    pub fn root(&self) -> &Path {
        &self.root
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
        found.cloned().ok_or_else(|| Error::UnknownVersion {
            model: name.to_string(),
            version,
            loaded: versions.keys().map(u32::to_string).collect::<Vec<_>>().join(", "),
        })
    }

    fn publish(&self, change: impl FnOnce(&mut Snapshot)) {
        let mut guard = self.served.write().unwrap_or_else(|p| p.into_inner());
        let mut next = Snapshot::clone(&guard);
        change(&mut next);
        self.metrics.models_loaded.set(next.version_count() as i64);
        *guard = Arc::new(next);
    }

    fn status(&self, name: &str, loaded: Vec<u32>, failures: Vec<Failure>) -> ModelStatus {
        let versions = self.snapshot().models.get(name).map(|v| v.keys().copied().collect()).unwrap_or_default();
        ModelStatus { name: name.to_string(), versions, loaded, failures }
    }

    /// Loads one version from disk, off the async workers.
    async fn load_version(&self, name: &str, version: u32) -> Result<Arc<ServedModel>> {
        let dir = artifact::version_dir(&self.root, name, version);
        let (batch, metrics) = (self.batch, self.metrics.clone());
        let task = tokio::task::spawn_blocking(move || -> Result<ServedModel> {
            let model = Arc::new(artifact::load(&dir)?);
            let head = Head::new(&model.stack);
            let label = format!("{}/{}", model.name, model.version);
            let (session_dir, session_model) = (dir.clone(), model.clone());
            // One ONNX Runtime session per inference thread, each with one intra-op thread.
            let batcher = Batcher::start(label, head.clone(), batch, metrics, move || {
                StackSession::load(&session_dir, &session_model, 1)
            })?;
            let model = Arc::unwrap_or_clone(model);
            Ok(ServedModel { dir, model, head, batcher })
        });
        let served = task.await.map_err(|e| Error::Internal(format!("loading {name}/{version}: {e}")))??;
        Ok(Arc::new(served))
    }

    /// Loads the given versions of `name`, then publishes every success at once.
    async fn load_versions(&self, name: &str, versions: Vec<u32>) -> (Vec<u32>, Vec<Failure>) {
        let (mut loaded, mut failures, mut ready) = (Vec::new(), Vec::new(), Vec::new());
        for v in versions {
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
        if !ready.is_empty() {
            self.publish(|s| {
                let versions = s.models.entry(name.to_string()).or_default();
                for m in ready {
                    versions.insert(m.version(), m);
                }
            });
        }
        (loaded, failures)
    }

    /// Versions of `name` on disk that are not served and not skipped.
    fn new_versions(&self, name: &str, skip: &Unloaded) -> Result<Vec<u32>> {
        let served = self.snapshot();
        let have = served.models.get(name);
        Ok(artifact::versions(&self.root, name)?
            .into_iter()
            .filter(|v| have.is_none_or(|h| !h.contains_key(v)))
            .filter(|v| !skip.versions.contains(&(name.to_string(), *v)))
            .collect())
    }

    /// Rescans the models root: `Some(name)` for one model (which also brings back a model
    /// unloaded as a whole), `None` for every model folder except those unloaded on purpose.
    /// Loads new versions; failures are reported and logged, never applied.
    pub async fn rescan(&self, name: Option<&str>) -> Result<Vec<ModelStatus>> {
        let mut unloaded = self.changes.lock().await;
        let names = match name {
            Some(n) => {
                artifact::validate_name(n).map_err(|r| Error::invalid("name", r))?;
                if !self.snapshot().models.contains_key(n) && artifact::versions(&self.root, n)?.is_empty() {
                    return Err(Error::UnknownModel(n.to_string()));
                }
                unloaded.names.remove(n);
                vec![n.to_string()]
            }
            None => {
                let mut all: BTreeSet<String> = artifact::names(&self.root)?.into_iter().collect();
                all.extend(self.snapshot().models.keys().cloned());
                all.into_iter().filter(|n| !unloaded.names.contains(n)).collect()
            }
        };
        let mut out = Vec::new();
        for n in names {
            let (loaded, failures) = match self.new_versions(&n, &unloaded) {
                Ok(v) => self.load_versions(&n, v).await,
                Err(e) => (Vec::new(), vec![Failure { version: 0, reason: e.to_string() }]),
            };
            out.push(self.status(&n, loaded, failures));
        }
        Ok(out)
    }

    /// Loads `name` (every new version, or just `version`), also after an unload. Fails when
    /// nothing of it is served afterwards, or when the one version asked for fails.
    pub async fn load(&self, name: &str, version: u32) -> Result<ModelStatus> {
        artifact::validate_name(name).map_err(|r| Error::invalid("name", r))?;
        let mut unloaded = self.changes.lock().await;
        unloaded.names.remove(name);
        if version == 0 {
            unloaded.versions.retain(|(n, _)| n != name);
            let on_disk = artifact::versions(&self.root, name)?;
            if on_disk.is_empty() && !self.snapshot().models.contains_key(name) {
                return Err(Error::UnknownModel(name.to_string()));
            }
            let new = self.new_versions(name, &unloaded)?;
            let (loaded, failures) = self.load_versions(name, new).await;
            let status = self.status(name, loaded, failures);
            if status.versions.is_empty() {
                let reasons: Vec<String> = status.failures.iter().map(|f| f.reason.clone()).collect();
                return Err(Error::NothingLoaded { model: name.to_string(), reason: reasons.join("; ") });
            }
            return Ok(status);
        }
        unloaded.versions.remove(&(name.to_string(), version));
        if self.resolve(name, version).is_ok() {
            return Ok(self.status(name, Vec::new(), Vec::new()));
        }
        if !artifact::versions(&self.root, name)?.contains(&version) {
            return Err(Error::UnknownVersion {
                model: name.to_string(),
                version,
                loaded: "none on disk with that number".into(),
            });
        }
        let (loaded, mut failures) = self.load_versions(name, vec![version]).await;
        match failures.pop() {
            Some(f) => Err(Error::LoadFailed { model: name.to_string(), version, reason: f.reason }),
            None => Ok(self.status(name, loaded, failures)),
        }
    }

    /// Stops serving `name` (every version, or just `version`); rescans of every model leave it
    /// alone until it is loaded again. Requests holding the version finish on it.
    pub async fn unload(&self, name: &str, version: u32) -> Result<ModelStatus> {
        let mut unloaded = self.changes.lock().await;
        self.resolve(name, version)?;
        if version == 0 {
            unloaded.names.insert(name.to_string());
            self.publish(|s| {
                s.models.remove(name);
            });
        } else {
            unloaded.versions.insert((name.to_string(), version));
            self.publish(|s| {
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
