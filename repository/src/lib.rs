//! The model repository: model versions in a local folder or an object store, behind the
//! [`object_store`] crate.
//!
//! The layout is the models folder's: `<model>/<version>/` holding the manifest `prr.json` and one
//! file per module. The same code serves `./models`, `s3://bucket/prefix` and, with the `gcp` and
//! `azure` features, `gs://bucket/prefix` and `az://container/prefix`; credentials and endpoints
//! come from the standard environment variables (`AWS_ENDPOINT_URL`, `AWS_REGION`,
//! `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_ALLOW_HTTP`, ...) as object_store reads
//! them, then from [`Options::store`].
//!
//! - [`Repository::publish`] writes a version: it claims `<model>/<N>/` with a conditional create
//!   of `.claim` (a loser takes N+1), uploads the module files, and creates `prr.json` last: that
//!   write is the commit point. Nothing is ever overwritten.
//! - [`Watcher::poll`] reports the versions committed or removed since the last poll, at one LIST
//!   when nothing changed; [`Repository::list`] is one full poll.
//! - [`Repository::fetch`] downloads a version, checks every SHA-256 and renames the folder into
//!   place: a version that does not match its manifest never reaches the destination.
//! - [`Repository::sweep`] removes what interrupted uploads left (no manifest) once it is older
//!   than a grace period.
//!
//! This crate does not depend on prr-engine (which links libtorch, and a serving build must not):
//! it reads only the manifest fields it needs ([`manifest::Manifest`]). docs/model-repository.md
//! states what a reader of the repository may see, and when.
use std::collections::BTreeMap;
use std::path::{Path as FsPath, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use bytes::Bytes;
use object_store::ObjectMeta;
use object_store::path::Path;

pub mod error;
pub mod manifest;
mod store;
mod watch;

pub use error::{Error, Refusal, Result};
pub use store::{Counters, Options};
pub use watch::{Changes, Watcher};

use manifest::{CLAIM, MANIFEST, Manifest, parse_version, sha256_hex, validate_name};
use store::{Created, Got, Store};

/// How many taken version numbers one publish skips before it gives up.
const MAX_CLAIM_ATTEMPTS: u32 = 1000;

/// One version of one model.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct VersionRef {
    /// The model.
    pub model: String,
    /// The version.
    pub version: u32,
}

impl std::fmt::Display for VersionRef {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.model, self.version)
    }
}

impl VersionRef {
    /// The object `file` of this version's folder.
    pub fn path(&self, file: &str) -> Path {
        Path::from_iter([self.model.as_str(), &self.version.to_string(), file])
    }
}

/// What [`Repository::list`] finds.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Listing {
    /// The versions served, in order.
    pub served: Vec<VersionRef>,
    /// The versions present but not served, with the reason.
    pub refused: Vec<Refusal>,
}

/// What [`Repository::fetch`] wrote.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Fetched {
    /// The version folder.
    pub dir: PathBuf,
    /// Module files written (the manifest not counted).
    pub files: usize,
    /// Bytes written, the manifest included.
    pub bytes: u64,
}

/// What [`Repository::sweep`] did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Swept {
    /// Uncommitted versions removed.
    pub removed: Vec<VersionRef>,
    /// Objects deleted.
    pub objects: usize,
    /// Uncommitted versions left alone: younger than the grace period (maybe uploading).
    pub kept: Vec<VersionRef>,
}

/// A model repository (see the crate docs). Cheap to clone: clones share the store and counters.
#[derive(Clone, Debug)]
pub struct Repository {
    store: Store,
    options: Options,
}

impl Repository {
    /// Opens `location`: a local folder (created if missing), `s3://bucket/prefix`, or with the
    /// `gcp`/`azure` features `gs://bucket/prefix` or `az://container/prefix`. Makes no request.
    pub fn open(location: &str, options: Options) -> Result<Repository> {
        // object_store's HTTP client uses rustls without a bundled provider (see Cargo.toml): ring,
        // unless the process installed one already. rustls deprecates ring's provider for lacking
        // post-quantum key exchange; ring is what the workspace's TLS (tonic) builds on.
        #[allow(deprecated)]
        let _ = rustls::crypto::ring::default_provider().install_default();
        Ok(Repository { store: Store::open(location, &options)?, options })
    }

    /// The location as given, without a trailing `/`.
    pub fn location(&self) -> &str {
        &self.store.location
    }

    /// The requests made so far by this repository and its clones.
    pub fn counters(&self) -> Counters {
        self.store.counters()
    }

    /// The underlying object store (its paths are relative to the repository's prefix), for
    /// tools and tests.
    pub fn object_store(&self) -> &std::sync::Arc<dyn object_store::ObjectStore> {
        self.store.inner()
    }

    /// Every object that belongs to a version folder, by version and file name: one LIST.
    async fn scan(&self) -> Result<BTreeMap<VersionRef, BTreeMap<String, ObjectMeta>>> {
        let mut layout: BTreeMap<VersionRef, BTreeMap<String, ObjectMeta>> = BTreeMap::new();
        for meta in self.store.list(None).await? {
            let parts: Vec<_> = meta.location.parts().collect();
            let [model, version, file] = parts.as_slice() else { continue };
            let Some(version) = parse_version(version.as_ref()) else { continue };
            if validate_name(model.as_ref()).is_err() {
                continue;
            }
            let v = VersionRef { model: model.as_ref().to_string(), version };
            layout.entry(v).or_default().insert(file.as_ref().to_string(), meta);
        }
        Ok(layout)
    }

    /// The versions served and the ones refused, with the reason: one full [`Watcher::poll`].
    pub async fn list(&self) -> Result<Listing> {
        let mut watcher = Watcher::new(self.clone());
        let changes = watcher.poll().await?;
        Ok(Listing { served: changes.added, refused: changes.refused })
    }

    /// Publishes the version folder `dir` (a `prr.json` and its module files, as prr-engine saves
    /// them) as the next version of `model`, and returns its number.
    ///
    /// The folder is checked first (its manifest names `model`, every file matches its SHA-256).
    /// Then: claim `<model>/<N>/.claim` by a conditional create, N one past the highest version
    /// folder listed, N+1 if another writer has it; upload the module files, each by a
    /// conditional create; create `prr.json` last, its `version` set to N. The manifest is the
    /// commit point: until it exists readers do not serve the version. A writer that finds any
    /// object of its version taken moves on to the next number and never overwrites it.
    /// A store without conditional create is refused ([`Error::NoConditionalCreate`]).
    pub async fn publish(&self, model: &str, dir: &FsPath) -> Result<u32> {
        validate_name(model).map_err(|reason| Error::InvalidName { name: model.into(), reason })?;
        let (mut manifest, files) = read_local_version(dir, model, self.options.max_file_bytes)?;
        let folders = self.store.list_folders(&Path::from(model)).await?;
        let highest = folders.iter().filter_map(|p| p.filename().and_then(parse_version)).max().unwrap_or(0);
        let writer = format!(
            "{{\"pid\":{},\"created_unix_ms\":{}}}\n",
            std::process::id(),
            SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis())
        );
        for n in (highest + 1..).take(MAX_CLAIM_ATTEMPTS as usize) {
            let v = VersionRef { model: model.into(), version: n };
            if self.store.create(&v.path(CLAIM), Bytes::from(writer.clone())).await? == Created::Exists {
                continue;
            }
            let mut lost = false;
            for (file, bytes) in &files {
                if self.store.create(&v.path(file), bytes.clone()).await? == Created::Exists {
                    lost = true;
                    break;
                }
            }
            if lost {
                continue;
            }
            manifest["version"] = n.into();
            let mut json = serde_json::to_vec_pretty(&manifest).expect("a JSON value serialises");
            json.push(b'\n');
            if self.store.create(&v.path(MANIFEST), Bytes::from(json)).await? == Created::Created {
                return Ok(n);
            }
        }
        Err(Error::Publish {
            dir: dir.to_path_buf(),
            reason: format!(
                "versions {} to {} of `{model}` were all taken by other writers",
                highest + 1,
                highest + MAX_CLAIM_ATTEMPTS
            ),
        })
    }

    /// The manifest of `model` version `version` as stored, unchecked, or `None` when the version
    /// has none (not committed, or gone): one GET. For a writer looking for its own version.
    pub async fn manifest(&self, model: &str, version: u32) -> Result<Option<Bytes>> {
        validate_name(model).map_err(|reason| Error::InvalidName { name: model.into(), reason })?;
        let v = VersionRef { model: model.into(), version };
        let max = self.options.max_file_bytes;
        match self.store.get(&v.path(MANIFEST), max).await? {
            Got::Missing => Ok(None),
            got => got.bytes("the manifest", max).map(Some).map_err(|reason| {
                Error::Refused(Refusal {
                    model: model.into(),
                    version,
                    object: self.store.url(&v.path(MANIFEST)),
                    reason,
                })
            }),
        }
    }

    /// Downloads `model` version `version` into the new folder `dest`: everything goes into a
    /// temporary sibling `.tmp-fetch-*`, every module file is checked against the manifest's
    /// SHA-256, and the folder is renamed to `dest` only then. A version that is not committed or
    /// does not match its manifest is an [`Error::Refused`] naming the object, and leaves nothing
    /// at `dest`.
    pub async fn fetch(&self, model: &str, version: u32, dest: &FsPath) -> Result<Fetched> {
        validate_name(model).map_err(|reason| Error::InvalidName { name: model.into(), reason })?;
        if dest.exists() {
            return Err(Error::DestinationExists { dest: dest.to_path_buf() });
        }
        let v = VersionRef { model: model.into(), version };
        let max = self.options.max_file_bytes;
        let refuse = |file: &str, reason: String| {
            Error::Refused(Refusal { model: model.into(), version, object: self.store.url(&v.path(file)), reason })
        };
        let manifest_bytes = match self.store.get(&v.path(MANIFEST), max).await? {
            Got::Missing => {
                return Err(refuse(MANIFEST, format!("no manifest {MANIFEST}: the version is not committed")));
            }
            got => got.bytes("the manifest", max).map_err(|r| refuse(MANIFEST, r))?,
        };
        let manifest = Manifest::parse(&manifest_bytes, model, version).map_err(|r| refuse(MANIFEST, r))?;
        let mut files = Vec::with_capacity(manifest.modules.len() + 1);
        for entry in &manifest.modules {
            let what = format!("module file of `{}`", entry.id);
            let got = self.store.get(&v.path(&entry.file), max).await?;
            let bytes = got.bytes(&what, max).map_err(|r| refuse(&entry.file, r))?;
            let digest = sha256_hex(&bytes);
            if !digest.eq_ignore_ascii_case(&entry.sha256) {
                return Err(refuse(
                    &entry.file,
                    format!("sha256 mismatch: the manifest says {}, the object has {digest}", entry.sha256),
                ));
            }
            files.push((entry.file.clone(), bytes));
        }
        let modules = files.len();
        // The manifest last, as on the store.
        files.push((MANIFEST.to_string(), manifest_bytes));
        let dest = dest.to_path_buf();
        tokio::task::spawn_blocking(move || write_folder(&dest, version, &files).map(|bytes| (dest, bytes)))
            .await
            .map_err(|e| Error::io("fetch", std::io::Error::other(e)))?
            .map(|(dir, bytes)| Fetched { dir, files: modules, bytes })
    }

    /// Removes the version folders that never got a manifest and whose newest object is older
    /// than `older_than`: what interrupted uploads left. Younger ones may be uploads in
    /// progress and are left alone ([`Swept::kept`]). Committed versions are never touched. The
    /// claim goes last, so its number is not free for another writer until its files are gone.
    pub async fn sweep(&self, older_than: Duration) -> Result<Swept> {
        let layout = self.scan().await?;
        let now_ms = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as i64);
        let mut swept = Swept::default();
        for (v, objects) in layout {
            if objects.contains_key(MANIFEST) {
                continue;
            }
            let newest = objects.values().map(|m| m.last_modified.timestamp_millis()).max().unwrap_or(now_ms);
            if now_ms.saturating_sub(newest) < older_than.as_millis() as i64 {
                swept.kept.push(v);
                continue;
            }
            let (claims, files): (Vec<_>, Vec<_>) =
                objects.values().partition(|m| m.location.filename() == Some(CLAIM));
            for m in files.into_iter().chain(claims) {
                self.store.delete(&m.location).await?;
                swept.objects += 1;
            }
            swept.removed.push(v);
        }
        Ok(swept)
    }
}

/// Reads and checks the local version folder `dir` for [`Repository::publish`]: its manifest as
/// JSON, and its module files (name, bytes) in manifest order.
fn read_local_version(dir: &FsPath, model: &str, max: u64) -> Result<(serde_json::Value, Vec<(String, Bytes)>)> {
    let bad = |reason: String| Error::Publish { dir: dir.to_path_buf(), reason };
    let read = |name: &str| -> Result<Vec<u8>> {
        let path = dir.join(name);
        let meta = std::fs::metadata(&path).map_err(|e| Error::io(&path, e))?;
        if !meta.is_file() || meta.len() > max {
            return Err(bad(format!("{name} is not a regular file of at most {max} bytes")));
        }
        std::fs::read(&path).map_err(|e| Error::io(&path, e))
    };
    let bytes = read(MANIFEST)?;
    let value: serde_json::Value =
        serde_json::from_slice(&bytes).map_err(|e| bad(format!("{MANIFEST}: unparsable manifest: {e}")))?;
    let version = value.get("version").and_then(serde_json::Value::as_u64).unwrap_or(0);
    let version = u32::try_from(version).map_err(|_| bad(format!("{MANIFEST}: version {version} is too large")))?;
    let manifest = Manifest::parse(&bytes, model, version).map_err(|r| bad(format!("{MANIFEST}: {r}")))?;
    let mut files = Vec::with_capacity(manifest.modules.len());
    for entry in &manifest.modules {
        let bytes = read(&entry.file)?;
        let digest = sha256_hex(&bytes);
        if !digest.eq_ignore_ascii_case(&entry.sha256) {
            return Err(bad(format!(
                "{}: sha256 mismatch: the manifest says {}, the file has {digest}",
                entry.file, entry.sha256
            )));
        }
        files.push((entry.file.clone(), Bytes::from(bytes)));
    }
    Ok((value, files))
}

/// Writes `files` into a temporary sibling of `dest`, fsynced, then renames it to `dest`; the
/// temporary folder is removed on any failure. Returns the bytes written.
fn write_folder(dest: &FsPath, version: u32, files: &[(String, Bytes)]) -> Result<u64> {
    use std::io::Write as _;
    let parent = match dest.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    let tmp = parent.join(format!(".tmp-fetch-{version}-{}-{nanos}", std::process::id()));
    std::fs::create_dir(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let written = (|| -> Result<u64> {
        let mut total = 0;
        for (name, bytes) in files {
            let path = tmp.join(name);
            let mut f = std::fs::File::create(&path).map_err(|e| Error::io(&path, e))?;
            f.write_all(bytes).and_then(|()| f.sync_all()).map_err(|e| Error::io(&path, e))?;
            total += bytes.len() as u64;
        }
        sync_dir(&tmp)?;
        if dest.exists() {
            return Err(Error::DestinationExists { dest: dest.to_path_buf() });
        }
        // rename(2) refuses a non-empty target: a folder that appeared meanwhile is not replaced.
        std::fs::rename(&tmp, dest).map_err(|e| {
            if dest.exists() { Error::DestinationExists { dest: dest.to_path_buf() } } else { Error::io(dest, e) }
        })?;
        Ok(total)
    })();
    match written {
        Ok(total) => {
            sync_dir(&parent)?;
            Ok(total)
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        }
    }
}

fn sync_dir(dir: &FsPath) -> Result<()> {
    std::fs::File::open(dir).and_then(|f| f.sync_all()).map_err(|e| Error::io(dir, e))
}
