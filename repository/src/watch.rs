//! Polling the repository: what changed since the last poll, at the cost of one LIST when
//! nothing did.
use std::collections::BTreeMap;

use object_store::ObjectMeta;

use crate::error::{Refusal, Result};
use crate::manifest::{MANIFEST, Manifest};
use crate::store::Got;
use crate::{Repository, VersionRef};

/// What a poll found changed.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Changes {
    /// Versions served from now on: newly committed, or whose manifest changed; in order.
    pub added: Vec<VersionRef>,
    /// Versions no longer served: gone from the store, or now refused; in order.
    pub removed: Vec<VersionRef>,
    /// Versions refused that were not refused for this reason at the last poll.
    pub refused: Vec<Refusal>,
}

impl Changes {
    /// Whether nothing changed.
    pub fn is_empty(&self) -> bool {
        self.added.is_empty() && self.removed.is_empty() && self.refused.is_empty()
    }
}

/// What identifies a manifest object without reading it: its listing's ETag and size, or its
/// size and time where the store gives no ETag.
#[derive(Clone, Debug, PartialEq, Eq)]
struct ManifestKey {
    e_tag: Option<String>,
    size: u64,
    last_modified_ms: Option<i64>,
}

impl ManifestKey {
    fn of(meta: &ObjectMeta) -> Self {
        let time = meta.e_tag.is_none().then(|| meta.last_modified.timestamp_millis());
        ManifestKey { e_tag: meta.e_tag.clone(), size: meta.size, last_modified_ms: time }
    }
}

/// One version as the last poll saw it.
#[derive(Clone, Debug)]
struct Seen {
    /// The manifest's key, when there is one.
    key: Option<ManifestKey>,
    /// The manifest as read under that key (kept, so that an unchanged key costs no GET).
    parsed: Option<Result<Manifest, Refusal>>,
    /// Why it is not served; `None`: served.
    refusal: Option<Refusal>,
}

/// Watches a repository: each [`Watcher::poll`] reports what changed since the previous one.
///
/// A poll LISTs the whole repository once (all pages) and GETs only the manifests that are new or
/// whose ETag, size or time changed; an idle poll costs one LIST and no GET. A version is served
/// when its manifest parses, names its own model and version, and every module file it lists is
/// in the listing. The files' SHA-256 are checked by [`Repository::fetch`], which reads them.
#[derive(Debug)]
pub struct Watcher {
    repository: Repository,
    seen: BTreeMap<VersionRef, Seen>,
}

impl Watcher {
    /// A watcher that has seen nothing yet: its first poll reports every version.
    pub fn new(repository: Repository) -> Self {
        Watcher { repository, seen: BTreeMap::new() }
    }

    /// The repository watched.
    pub fn repository(&self) -> &Repository {
        &self.repository
    }

    /// The versions served as of the last successful poll, in order.
    pub fn served(&self) -> Vec<VersionRef> {
        self.seen.iter().filter(|(_, s)| s.refusal.is_none()).map(|(v, _)| v.clone()).collect()
    }

    /// The versions refused as of the last successful poll, in order.
    pub fn refused(&self) -> Vec<Refusal> {
        self.seen.values().filter_map(|s| s.refusal.clone()).collect()
    }

    /// Lists the repository and reports what changed since the last successful poll. If the store
    /// cannot be reached this returns the error and keeps the state of the last successful poll,
    /// so the next successful poll reports everything that changed meanwhile.
    pub async fn poll(&mut self) -> Result<Changes> {
        let store = &self.repository.store;
        let max = self.repository.options.max_file_bytes;
        let layout = self.repository.scan().await?;
        let mut next = BTreeMap::new();
        let mut changes = Changes::default();
        for (v, objects) in &layout {
            let prev = self.seen.get(v);
            let refuse = |object: &str, reason: String| Refusal {
                model: v.model.clone(),
                version: v.version,
                object: store.url(&v.path(object)),
                reason,
            };
            let mut seen = Seen { key: None, parsed: None, refusal: None };
            if let Some(meta) = objects.get(MANIFEST) {
                let key = ManifestKey::of(meta);
                seen.parsed = match prev {
                    Some(p) if p.key.as_ref() == Some(&key) => p.parsed.clone(),
                    _ => match store.get(&meta.location, max).await? {
                        // Deleted between the LIST and the GET: as if it had not been listed.
                        Got::Missing => None,
                        got => Some(
                            got.bytes("the manifest", max)
                                .and_then(|bytes| Manifest::parse(&bytes, &v.model, v.version))
                                .map_err(|reason| refuse(MANIFEST, reason)),
                        ),
                    },
                };
                if seen.parsed.is_some() {
                    seen.key = Some(key);
                }
            }
            seen.refusal =
                match &seen.parsed {
                    None => Some(refuse(
                        MANIFEST,
                        format!(
                            "no manifest {MANIFEST}: an upload in progress or interrupted (the sweep removes it \
                         after its grace period)"
                        ),
                    )),
                    Some(Err(r)) => Some(r.clone()),
                    Some(Ok(m)) => m.modules.iter().find(|e| !objects.contains_key(e.file.as_str())).map(|e| {
                        refuse(&e.file, format!("module file of `{}` is missing (the manifest lists it)", e.id))
                    }),
                };
            let served_before = prev.is_some_and(|p| p.refusal.is_none());
            match &seen.refusal {
                None if !served_before || prev.and_then(|p| p.key.as_ref()) != seen.key.as_ref() => {
                    changes.added.push(v.clone())
                }
                None => {}
                Some(r) => {
                    if served_before {
                        changes.removed.push(v.clone());
                    }
                    if prev.and_then(|p| p.refusal.as_ref()) != Some(r) {
                        changes.refused.push(r.clone());
                    }
                }
            }
            next.insert(v.clone(), seen);
        }
        for (v, s) in &self.seen {
            if s.refusal.is_none() && !next.contains_key(v) {
                changes.removed.push(v.clone());
            }
        }
        changes.removed.sort();
        self.seen = next;
        Ok(changes)
    }
}
