//! Model folders: `models/<name>/<version>/` holding the manifest [`MANIFEST`] (`prr.json`) and
//! one ONNX file per module (`L0.onnx`, `L1.2.onnx`, ...).
//!
//! [`save`] writes a new version atomically: everything goes into a temporary sibling folder
//! `<name>/.tmp-<version>-<pid>-<nanos>` (every file and the folder fsynced), which is then
//! renamed to `<name>/<version>` and the parent fsynced. A folder named like a version is thus
//! always complete; an interrupted save leaves at most a `.tmp-*` folder, which [`versions`] and
//! [`names`] ignore.
//!
//! [`read`] (and [`load`], which keeps only the model) checks everything: the manifest's format
//! version, name and version against the folder, every module file's path, SHA-256 and ONNX
//! structure, the shapes against the manifest, and finally [`Stack::validate`]. Every refusal is
//! an [`Error::Artifact`] naming the offending file.
//!
//! Each file is read once, carefully ([`ReadLimits`]): what is not a regular file (a FIFO, a
//! socket, a device) is refused from its metadata before it is opened, and opened without
//! blocking, so it cannot hang the reader; so is a file over the size limit, and, given a models
//! root, a path whose symlinks resolve outside it. The bytes hashed and parsed are the bytes
//! [`read`] returns ([`Folder::modules`]), which ONNX Runtime sessions are built from
//! (`runtime::StackSession::from_folder`): nothing is read twice.
use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Component, Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::env::EnvSpec;
use crate::error::{Error, Result};
use crate::files::{sync_dir, write_synced};
use crate::mlp::Activation;
use crate::onnx::{module_from_onnx, module_to_onnx};
use crate::space::ActionSpace;
use crate::stack::{Module, Stack, Task};

/// The manifest format this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// The manifest's file name inside a version folder.
pub const MANIFEST: &str = "prr.json";
/// Longest model name.
pub const MAX_NAME_LEN: usize = 64;
/// Prefix of the temporary folders [`save`] writes into.
pub const TMP_PREFIX: &str = ".tmp-";
/// Default largest file [`read`] accepts: 256 MiB.
pub const DEFAULT_MAX_FILE_BYTES: u64 = 256 << 20;

/// How carefully [`read`] reads a model folder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReadLimits {
    /// Largest file, in bytes, that is read (the manifest and each module file).
    pub max_file_bytes: u64,
    /// When set, every file read (and the version folder itself) must resolve, symlinks
    /// followed, to a path inside this folder.
    pub root: Option<PathBuf>,
}

impl Default for ReadLimits {
    fn default() -> Self {
        ReadLimits { max_file_bytes: DEFAULT_MAX_FILE_BYTES, root: None }
    }
}

impl ReadLimits {
    /// The default limits, confined to `root`.
    pub fn within(root: &Path) -> Self {
        ReadLimits { root: Some(root.to_path_buf()), ..ReadLimits::default() }
    }
}

/// A model folder read into memory by [`read`]: the model, and the bytes of its module files that
/// were checked.
#[derive(Clone, Debug)]
pub struct Folder {
    /// The model.
    pub model: Model,
    /// One per module, in stack order.
    pub modules: Vec<ModuleFile>,
}

/// One module file as read and checked.
#[derive(Clone, Debug)]
pub struct ModuleFile {
    /// The file (for error messages).
    pub path: PathBuf,
    /// Its bytes: the ones whose SHA-256 matched the manifest and that parsed as the module.
    pub bytes: Vec<u8>,
}

/// What a file that is not a regular file is, for the refusal.
fn file_kind(t: fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt as _;
    if t.is_dir() {
        "a folder"
    } else if t.is_fifo() {
        "a FIFO"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else if t.is_symlink() {
        "a symlink"
    } else {
        "not a regular file"
    }
}

/// `path` resolved (every symlink followed), refused (naming it) when it leaves `limits.root`.
/// `Ok(None)`: it does not exist.
fn confined(path: &Path, limits: &ReadLimits) -> Result<Option<PathBuf>> {
    let resolved = match fs::canonicalize(path) {
        Ok(p) => p,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    if let Some(root) = &limits.root {
        let root = fs::canonicalize(root).map_err(|e| Error::io(root, e))?;
        if !resolved.starts_with(&root) {
            return Err(Error::artifact(
                path,
                format!("resolves to {}, outside the models root {}", resolved.display(), root.display()),
            ));
        }
    }
    Ok(Some(resolved))
}

/// Reads one file of a model folder, carefully (see the module docs). `Ok(None)`: it does not
/// exist.
fn read_file(path: &Path, limits: &ReadLimits) -> Result<Option<Vec<u8>>> {
    use std::io::Read as _;
    use std::os::unix::fs::{MetadataExt as _, OpenOptionsExt as _};
    let Some(resolved) = confined(path, limits)? else { return Ok(None) };
    let check = |meta: &fs::Metadata| -> Result<()> {
        if !meta.file_type().is_file() {
            return Err(Error::artifact(path, format!("is {}, not a regular file", file_kind(meta.file_type()))));
        }
        if meta.len() > limits.max_file_bytes {
            return Err(Error::artifact(
                path,
                format!(
                    "is {} bytes, over the limit of {} bytes (--max-model-file-mb)",
                    meta.len(),
                    limits.max_file_bytes
                ),
            ));
        }
        Ok(())
    };
    // Metadata first: a FIFO or a device is refused without being opened.
    let before = match fs::metadata(&resolved) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    check(&before)?;
    // Non-blocking, so that a file swapped for a FIFO meanwhile cannot hang the open or the
    // read; not following a symlink swapped in meanwhile; never a controlling terminal.
    let flags = rustix::fs::OFlags::NONBLOCK | rustix::fs::OFlags::NOFOLLOW | rustix::fs::OFlags::NOCTTY;
    let mut file = match fs::OpenOptions::new().read(true).custom_flags(flags.bits() as i32).open(&resolved) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(Error::io(path, e)),
    };
    let opened = file.metadata().map_err(|e| Error::io(path, e))?;
    check(&opened)?;
    if (opened.dev(), opened.ino()) != (before.dev(), before.ino()) {
        return Err(Error::artifact(path, "changed while it was being opened"));
    }
    // At most one byte past the limit: a file that grew after the check is refused too.
    let mut bytes = Vec::with_capacity(opened.len() as usize);
    (&mut file).take(limits.max_file_bytes + 1).read_to_end(&mut bytes).map_err(|e| Error::io(path, e))?;
    if bytes.len() as u64 > limits.max_file_bytes {
        return Err(Error::artifact(
            path,
            format!("grew past the limit of {} bytes (--max-model-file-mb) while it was read", limits.max_file_bytes),
        ));
    }
    Ok(Some(bytes))
}

/// Where a model came from: enough to reproduce or audit it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, Default)]
pub struct Provenance {
    /// The environment each task was trained on, by task name.
    #[serde(default)]
    pub environments: BTreeMap<String, EnvSpec>,
    /// Training episodes spent per phase or module, e.g. `"L0" -> 3000`.
    #[serde(default)]
    pub episodes: BTreeMap<String, u64>,
    /// The random seeds used.
    #[serde(default)]
    pub seeds: Vec<u64>,
    /// The training hyperparameters, free-form.
    #[serde(default)]
    pub hyperparameters: serde_json::Value,
    /// `git rev-parse HEAD` of the code that trained it (see [`git_revision`]).
    #[serde(default)]
    pub git_revision: String,
    /// Creation time, seconds since the Unix epoch.
    #[serde(default)]
    pub created_unix: u64,
    /// Free-form notes.
    #[serde(default)]
    pub notes: String,
}

/// A named, versioned stack with its provenance: what a model folder holds.
#[derive(Clone, Debug, PartialEq)]
pub struct Model {
    /// The model name, `[a-z0-9][a-z0-9._-]*`, at most [`MAX_NAME_LEN`] characters.
    pub name: String,
    /// The version, at least 1.
    pub version: u32,
    /// The PRR stack.
    pub stack: Stack,
    /// Where it came from.
    pub provenance: Provenance,
}

/// The manifest `prr.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// [`FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// The model name; must equal the name of the folder's parent.
    pub name: String,
    /// The version; must equal the folder's name.
    pub version: u32,
    /// Length of the observation vector (every module's input width).
    pub observation_size: usize,
    /// The action space (every module's output width is its size).
    pub action_space: ActionSpace,
    /// The modules, in stack order.
    pub modules: Vec<ModuleEntry>,
    /// The tasks, in the order they were learned.
    pub tasks: Vec<TaskEntry>,
    /// Where the model came from.
    pub provenance: Provenance,
}

/// One module in the manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModuleEntry {
    /// Its level: 0 for `L0`, 1 for `L1.j`, ...
    pub level: u32,
    /// `L0`, `L1.1`, ...
    pub id: String,
    /// Names of the tasks it was trained on.
    pub mask: Vec<String>,
    /// Its ONNX file, a plain file name inside the version folder (e.g. `L1.2.onnx`).
    pub file: String,
    /// Lower-case hex SHA-256 of the file's bytes.
    pub sha256: String,
    /// Widths of its hidden layers.
    pub hidden: Vec<usize>,
    /// The nonlinearity between its layers.
    pub activation: Activation,
}

/// One task in the manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskEntry {
    /// The task's name.
    pub name: String,
    /// Its weight vector, one entry per module, each in [0, 1].
    pub weights: Vec<f32>,
    /// Per-dimension log standard deviation (continuous action spaces only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub log_std: Option<Vec<f32>>,
}

/// The ONNX file name of a module: `<id>.onnx`.
pub fn module_file_name(id: &str) -> String {
    format!("{id}.onnx")
}

/// Checks a model name: `[a-z0-9][a-z0-9._-]*`, at most [`MAX_NAME_LEN`] characters.
pub fn validate_name(name: &str) -> std::result::Result<(), String> {
    let mut chars = name.chars();
    let Some(first) = chars.next() else {
        return Err("a model name must not be empty".into());
    };
    if name.len() > MAX_NAME_LEN {
        return Err(format!("model name `{name}` is longer than {MAX_NAME_LEN} characters"));
    }
    let lower_digit = |c: char| c.is_ascii_lowercase() || c.is_ascii_digit();
    if !lower_digit(first) || !chars.all(|c| lower_digit(c) || matches!(c, '.' | '_' | '-')) {
        return Err(format!("model name `{name}` does not match [a-z0-9][a-z0-9._-]*"));
    }
    Ok(())
}

/// Module ids become file names: `[A-Za-z0-9][A-Za-z0-9._-]*`, at most 64 characters.
fn validate_module_id(id: &str) -> std::result::Result<(), String> {
    let ok = id.len() <= MAX_NAME_LEN
        && id.chars().next().is_some_and(|c| c.is_ascii_alphanumeric())
        && id.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    if ok { Ok(()) } else { Err(format!("module id `{id}` is not usable as a file name")) }
}

fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// The folder a version lives in: `models_root/name/version`.
pub fn version_dir(models_root: &Path, name: &str, version: u32) -> PathBuf {
    models_root.join(name).join(version.to_string())
}

/// Module files to write: (file name, contents).
type ModuleFiles = Vec<(String, Vec<u8>)>;

/// Builds the manifest and the module files' contents.
fn encode(model: &Model) -> Result<(Manifest, ModuleFiles)> {
    validate_name(&model.name).map_err(|r| Error::param("name", r))?;
    if model.version == 0 {
        return Err(Error::param("version", "versions start at 1"));
    }
    let stack = &model.stack;
    stack.validate().map_err(|r| Error::param("stack", r))?;
    let mut files = Vec::with_capacity(stack.modules.len());
    let mut modules = Vec::with_capacity(stack.modules.len());
    let mut ids = BTreeSet::new();
    for m in &stack.modules {
        validate_module_id(&m.id).map_err(|r| Error::param("stack", r))?;
        if !ids.insert(m.id.as_str()) {
            return Err(Error::param("stack", format!("module id `{}` appears twice", m.id)));
        }
        let file = module_file_name(&m.id);
        let bytes = module_to_onnx(&m.mlp, &m.id);
        modules.push(ModuleEntry {
            level: m.level,
            id: m.id.clone(),
            mask: m.mask.clone(),
            file: file.clone(),
            sha256: sha256_hex(&bytes),
            hidden: m.mlp.hidden_sizes(),
            activation: m.mlp.activation,
        });
        files.push((file, bytes));
    }
    let mut task_names = BTreeSet::new();
    for t in &stack.tasks {
        if !task_names.insert(t.name.as_str()) {
            return Err(Error::param("stack", format!("task `{}` appears twice", t.name)));
        }
    }
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        name: model.name.clone(),
        version: model.version,
        observation_size: stack.observation_size,
        action_space: stack.action_space,
        modules,
        tasks: stack
            .tasks
            .iter()
            .map(|t| TaskEntry { name: t.name.clone(), weights: t.weights.clone(), log_std: t.log_std.clone() })
            .collect(),
        provenance: model.provenance.clone(),
    };
    Ok((manifest, files))
}

/// Writes `model` to `models_root/<name>/<version>/` atomically (see the module docs) and returns
/// that folder. Refuses with [`Error::FailedPrecondition`] if the version already exists, and
/// with [`Error::InvalidParameter`] if the name, version or stack is invalid.
pub fn save(model: &Model, models_root: &Path) -> Result<PathBuf> {
    let (manifest, files) = encode(model)?;
    let parent = models_root.join(&model.name);
    let dir = parent.join(model.version.to_string());
    let exists = || {
        Error::FailedPrecondition(format!(
            "model `{}` version {} already exists at {}",
            model.name,
            model.version,
            dir.display()
        ))
    };
    if dir.exists() {
        return Err(exists());
    }
    fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
    let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    let tmp = parent.join(format!("{TMP_PREFIX}{}-{}-{nanos}", model.version, std::process::id()));
    fs::create_dir(&tmp).map_err(|e| Error::io(&tmp, e))?;
    let written = (|| -> Result<()> {
        for (file, bytes) in &files {
            write_synced(&tmp.join(file), bytes)?;
        }
        let mut json = serde_json::to_vec_pretty(&manifest)
            .map_err(|e| Error::Runtime(format!("serialising the manifest: {e}")))?;
        json.push(b'\n');
        write_synced(&tmp.join(MANIFEST), &json)?;
        sync_dir(&tmp)?;
        if dir.exists() {
            return Err(exists());
        }
        // rename(2) refuses a non-empty target, and a version folder is never empty.
        fs::rename(&tmp, &dir).map_err(|e| if dir.exists() { exists() } else { Error::io(&dir, e) })
    })();
    if let Err(e) = written {
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    sync_dir(&parent)?;
    sync_dir(models_root)?;
    Ok(dir)
}

/// Reads and parses `dir/prr.json` with the default [`ReadLimits`], checking its format version
/// first. Does not look at the module files (see [`load`]).
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    read_manifest_with(dir, &ReadLimits::default())
}

/// [`read_manifest`] with the given limits.
pub fn read_manifest_with(dir: &Path, limits: &ReadLimits) -> Result<Manifest> {
    let path = dir.join(MANIFEST);
    let Some(bytes) = read_file(&path, limits)? else {
        return Err(Error::artifact(&path, format!("missing manifest {MANIFEST}")));
    };
    parse_manifest(&path, &bytes)
}

/// Parses the bytes of the manifest `path`, checking its format version first.
pub fn parse_manifest(path: &Path, bytes: &[u8]) -> Result<Manifest> {
    let text = std::str::from_utf8(bytes)
        .map_err(|e| Error::artifact(path, format!("unparsable manifest: not UTF-8 ({e})")))?;
    let value: serde_json::Value =
        serde_json::from_str(text).map_err(|e| Error::artifact(path, format!("unparsable manifest: {e}")))?;
    match value.get("format_version").and_then(serde_json::Value::as_u64) {
        Some(v) if v == u64::from(FORMAT_VERSION) => {}
        Some(v) => {
            return Err(Error::artifact(
                path,
                format!("unknown format version {v} (this build reads version {FORMAT_VERSION})"),
            ));
        }
        None => {
            return Err(Error::artifact(path, "unparsable manifest: no numeric `format_version` field"));
        }
    }
    serde_json::from_value(value).map_err(|e| Error::artifact(path, format!("unparsable manifest: {e}")))
}

/// Checks that a manifest file entry is one plain file name inside the folder.
fn safe_file(file: &str) -> std::result::Result<&Path, String> {
    let p = Path::new(file);
    let mut components = p.components();
    match (components.next(), components.next()) {
        (Some(Component::Normal(_)), None) if !file.contains(['/', '\\']) => Ok(p),
        _ => Err(format!("module file `{file}` escapes the model folder (only plain file names are allowed)")),
    }
}

/// The path of a module's file inside the version folder `dir`, refusing (as an error on the
/// manifest) a file entry that is not one plain file name.
pub fn module_path(dir: &Path, entry: &ModuleEntry) -> Result<PathBuf> {
    let file = safe_file(&entry.file).map_err(|r| Error::artifact(dir.join(MANIFEST), r))?;
    Ok(dir.join(file))
}

/// Reads a module file (carefully, with `limits`) and checks it against the manifest entry's
/// SHA-256.
pub fn read_module_file(path: &Path, entry: &ModuleEntry, limits: &ReadLimits) -> Result<Vec<u8>> {
    let Some(bytes) = read_file(path, limits)? else {
        return Err(Error::artifact(path, format!("module file of `{}` is missing", entry.id)));
    };
    let digest = sha256_hex(&bytes);
    if !digest.eq_ignore_ascii_case(&entry.sha256) {
        return Err(Error::artifact(
            path,
            format!("sha256 mismatch: the manifest says {}, the file has {digest}", entry.sha256),
        ));
    }
    Ok(bytes)
}

/// `(name, version)` from the last two components of a `.../<name>/<version>` path.
fn folder_names(dir: &Path) -> Option<(String, String)> {
    let mut rev = dir.components().rev();
    match (rev.next(), rev.next()) {
        (Some(Component::Normal(v)), Some(Component::Normal(n))) => {
            Some((n.to_str()?.to_string(), v.to_str()?.to_string()))
        }
        _ => None,
    }
}

/// Loads and validates the model in `dir` (a `models_root/<name>/<version>` folder), with the
/// default [`ReadLimits`]; see [`read`].
pub fn load(dir: &Path) -> Result<Model> {
    read(dir, &ReadLimits::default()).map(|f| f.model)
}

/// Reads the model folder `dir` (a `models_root/<name>/<version>` folder) once, with `limits`,
/// and validates it: the model, and the module files' bytes that were checked.
pub fn read(dir: &Path, limits: &ReadLimits) -> Result<Folder> {
    let manifest_path = dir.join(MANIFEST);
    if confined(dir, limits)?.is_none() {
        return Err(Error::artifact(&manifest_path, format!("missing manifest {MANIFEST}")));
    }
    let manifest = read_manifest_with(dir, limits)?;
    let bad = |reason: String| Error::artifact(&manifest_path, reason);

    // The manifest must describe the folder it is in.
    validate_name(&manifest.name).map_err(bad)?;
    if manifest.version == 0 {
        return Err(bad("version 0 in the manifest; versions start at 1".into()));
    }
    // The folder's own path names it; `.`, `..` or a bare version need the canonical path.
    let (folder_name, folder_version) =
        folder_names(dir).or_else(|| fs::canonicalize(dir).ok().as_deref().and_then(folder_names)).unwrap_or_default();
    if folder_version != manifest.version.to_string() || folder_name != manifest.name {
        return Err(bad(format!(
            "the manifest names model `{}` version {}, but the folder is `{folder_name}/{folder_version}`",
            manifest.name, manifest.version
        )));
    }

    let mut modules = Vec::with_capacity(manifest.modules.len());
    let mut module_files = Vec::with_capacity(manifest.modules.len());
    let (mut ids, mut files) = (BTreeSet::new(), BTreeSet::new());
    for entry in &manifest.modules {
        if !ids.insert(entry.id.as_str()) {
            return Err(bad(format!("module id `{}` appears twice", entry.id)));
        }
        if !files.insert(entry.file.as_str()) || entry.file == MANIFEST {
            return Err(bad(format!("module file `{}` is used twice", entry.file)));
        }
        let (module, file) = load_module(dir, &manifest, entry, limits)?;
        modules.push(module);
        module_files.push(file);
    }

    let mut task_names = BTreeSet::new();
    for t in &manifest.tasks {
        if !task_names.insert(t.name.as_str()) {
            return Err(bad(format!("task `{}` appears twice", t.name)));
        }
    }
    let stack = Stack {
        observation_size: manifest.observation_size,
        action_space: manifest.action_space,
        modules,
        tasks: manifest
            .tasks
            .iter()
            .map(|t| Task { name: t.name.clone(), weights: t.weights.clone(), log_std: t.log_std.clone() })
            .collect(),
    };
    stack.validate().map_err(|r| bad(format!("invalid stack: {r}")))?;
    let model = Model { name: manifest.name, version: manifest.version, stack, provenance: manifest.provenance };
    Ok(Folder { model, modules: module_files })
}

/// Module `entry` of the folder `dir`: its file read, checked against its SHA-256 and parsed,
/// and its shapes checked against the manifest.
fn load_module(
    dir: &Path,
    manifest: &Manifest,
    entry: &ModuleEntry,
    limits: &ReadLimits,
) -> Result<(Module, ModuleFile)> {
    let width = manifest.action_space.output_size();
    let path = module_path(dir, entry)?;
    let bytes = read_module_file(&path, entry, limits)?;
    let mlp =
        module_from_onnx(&bytes).map_err(|r| Error::artifact(&path, format!("not a valid prr ONNX module: {r}")))?;
    let shape_err = |what: String| Error::artifact(&path, format!("shape mismatch with the manifest: {what}"));
    if mlp.input_size() != manifest.observation_size {
        return Err(shape_err(format!(
            "the module takes {} inputs, observation_size is {}",
            mlp.input_size(),
            manifest.observation_size
        )));
    }
    if mlp.output_size() != width {
        return Err(shape_err(format!("the module outputs {} numbers, the action size is {width}", mlp.output_size())));
    }
    if mlp.hidden_sizes() != entry.hidden {
        return Err(shape_err(format!(
            "hidden sizes are {:?}, the manifest says {:?}",
            mlp.hidden_sizes(),
            entry.hidden
        )));
    }
    if mlp.activation != entry.activation {
        return Err(shape_err(format!("activation is {:?}, the manifest says {:?}", mlp.activation, entry.activation)));
    }
    let module = Module { level: entry.level, id: entry.id.clone(), mask: entry.mask.clone(), mlp };
    Ok((module, ModuleFile { path, bytes }))
}

/// The versions of model `name` under `models_root`, ascending: only folders whose name is a
/// canonical decimal number >= 1 (temporary `.tmp-*` folders and anything else are ignored).
/// A model that does not exist has no versions.
pub fn versions(models_root: &Path, name: &str) -> Result<Vec<u32>> {
    validate_name(name).map_err(|r| Error::param("name", r))?;
    let dir = models_root.join(name);
    let entries = match fs::read_dir(&dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(Error::io(&dir, e)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(&dir, e))?;
        let Some(s) = entry.file_name().to_str().map(str::to_string) else { continue };
        let Ok(v) = s.parse::<u32>() else { continue };
        if v == 0 || v.to_string() != s || !entry.path().is_dir() {
            continue;
        }
        out.push(v);
    }
    out.sort_unstable();
    Ok(out)
}

/// The model names under `models_root` that have at least one version, sorted. A missing
/// `models_root` has none.
pub fn names(models_root: &Path) -> Result<Vec<String>> {
    let entries = match fs::read_dir(models_root) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(Error::io(models_root, e)),
    };
    let mut out = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(models_root, e))?;
        let Some(s) = entry.file_name().to_str().map(str::to_string) else { continue };
        if validate_name(&s).is_err() || !entry.path().is_dir() {
            continue;
        }
        if !versions(models_root, &s)?.is_empty() {
            out.push(s);
        }
    }
    out.sort();
    Ok(out)
}

/// Best-effort `git rev-parse HEAD`: in the current directory, else in the source tree this crate
/// was built from; `"unknown"` if neither works.
pub fn git_revision() -> String {
    let try_in = |dir: Option<&Path>| -> Option<String> {
        let mut cmd = std::process::Command::new("git");
        cmd.args(["rev-parse", "HEAD"]).stderr(std::process::Stdio::null());
        if let Some(d) = dir {
            cmd.current_dir(d);
        }
        let out = cmd.output().ok().filter(|o| o.status.success())?;
        let rev = String::from_utf8(out.stdout).ok()?.trim().to_string();
        (matches!(rev.len(), 40 | 64) && rev.chars().all(|c| c.is_ascii_hexdigit())).then_some(rev)
    };
    try_in(None)
        .or_else(|| try_in(Some(Path::new(env!("CARGO_MANIFEST_DIR")))))
        .unwrap_or_else(|| "unknown".to_string())
}

#[cfg(test)]
mod proptests;
#[cfg(test)]
mod reading_tests;

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::env::Rng;
    use crate::mlp::Mlp;
    use rand::{Rng as _, SeedableRng};

    fn mlp(rng: &mut Rng, sizes: &[usize], activation: Activation) -> Mlp {
        let mut m = Mlp::orthogonal(sizes, 0.01, activation, rng);
        for l in &mut m.layers {
            l.bias.iter_mut().for_each(|b| *b = rng.random_range(-0.5..0.5));
        }
        m
    }

    /// A 3-module, 2-task stack over 27 observations: discrete (4 actions) or continuous (dim 2).
    pub(crate) fn sample_model(name: &str, version: u32, continuous: bool) -> Model {
        let mut rng = Rng::seed_from_u64(11);
        let space = if continuous { ActionSpace::Continuous { dim: 2 } } else { ActionSpace::Discrete { n: 4 } };
        let w = space.output_size();
        let mut stack = Stack::new(27, space);
        let log_std = |v: f32| continuous.then(|| vec![v; w]);
        stack.tasks.push(Task { name: "key1".into(), weights: vec![], log_std: log_std(-0.5) });
        stack.tasks.push(Task { name: "key2".into(), weights: vec![], log_std: log_std(-1.0) });
        let specs: [(u32, &str, &[usize], Activation); 3] = [
            (0, "L0", &[27, 64, 64, w], Activation::Tanh),
            (1, "L1.1", &[27, 32, w], Activation::Relu),
            (1, "L1.2", &[27, 16, 16, w], Activation::Tanh),
        ];
        for (level, id, sizes, act) in specs {
            let mut mlp = mlp(&mut rng, sizes, act);
            // Continuous modules carry their own input normalisation (L1.1 none), as training
            // with normalised observations leaves them.
            if continuous && id != "L1.1" {
                let mean = (0..27).map(|i| (i % 5) as f32 * 0.2 - 0.4).collect();
                let std = (0..27).map(|i| 0.05 + (i % 7) as f32 * 0.3).collect();
                mlp.input_norm = Some(crate::mlp::InputNorm { mean, std, clip: 10.0 });
            }
            stack.push_module(Module { level, id: id.into(), mask: vec!["key1".into(), "key2".into()], mlp });
        }
        stack.tasks[0].weights = vec![1.0, 0.25, 0.0];
        stack.tasks[1].weights = vec![0.5, 0.0, 0.75];
        stack.validate().unwrap();
        let mut provenance = Provenance {
            seeds: vec![1, 2, 3],
            hyperparameters: serde_json::json!({"lr": 3e-4, "gamma": 0.99}),
            git_revision: git_revision(),
            created_unix: 1_700_000_000,
            notes: "test".into(),
            ..Default::default()
        };
        provenance.environments.insert("key1".into(), EnvSpec::new("fetch-the-key").with("keys", 1));
        provenance.episodes.insert("L0".into(), 3000);
        Model { name: name.into(), version, stack, provenance }
    }

    fn tmp_names(dir: &Path) -> Vec<String> {
        fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .filter(|n| n.starts_with(TMP_PREFIX))
            .collect()
    }

    #[test]
    fn artifact_round_trip_discrete_and_continuous() {
        let root = tempfile::tempdir().unwrap();
        for (name, continuous) in [("fetch", false), ("swim.v2_x-y", true)] {
            let model = sample_model(name, 1, continuous);
            let dir = save(&model, root.path()).unwrap();
            assert_eq!(dir, root.path().join(name).join("1"));
            for f in [MANIFEST, "L0.onnx", "L1.1.onnx", "L1.2.onnx"] {
                assert!(dir.join(f).is_file(), "{f}");
            }
            assert_eq!(load(&dir).unwrap(), model);
            let m2 = Model { version: 3, ..model.clone() };
            save(&m2, root.path()).unwrap();
            assert_eq!(load(&root.path().join(name).join("3")).unwrap(), m2);
            assert_eq!(versions(root.path(), name).unwrap(), vec![1, 3]);
        }
        assert_eq!(names(root.path()).unwrap(), vec!["fetch".to_string(), "swim.v2_x-y".to_string()]);
        assert_eq!(versions(root.path(), "absent").unwrap(), Vec::<u32>::new());
        // The manifest has the documented fields.
        let json: serde_json::Value =
            serde_json::from_str(&fs::read_to_string(root.path().join("fetch/1").join(MANIFEST)).unwrap()).unwrap();
        for k in
            ["format_version", "name", "version", "observation_size", "action_space", "modules", "tasks", "provenance"]
        {
            assert!(json.get(k).is_some(), "{k}");
        }
        assert_eq!(json["modules"][2]["file"], "L1.2.onnx");
        assert_eq!(json["modules"][2]["hidden"], serde_json::json!([16, 16]));
        assert_eq!(json["modules"][1]["activation"], "relu");
        assert_eq!(json["action_space"], serde_json::json!({"kind": "discrete", "n": 4}));
        assert!(json["tasks"][0].get("log_std").is_none());
    }

    #[test]
    fn save_refuses_existing_version_and_bad_names() {
        let root = tempfile::tempdir().unwrap();
        let model = sample_model("m", 2, false);
        save(&model, root.path()).unwrap();
        assert!(matches!(save(&model, root.path()), Err(Error::FailedPrecondition(_))));
        for bad in ["", "Upper", "-x", ".hidden", "a/b", "x y", &"a".repeat(65)] {
            let m = Model { name: bad.to_string(), ..model.clone() };
            assert!(matches!(save(&m, root.path()), Err(Error::InvalidParameter { .. })), "{bad}");
        }
        let m = Model { version: 0, ..model.clone() };
        assert!(matches!(save(&m, root.path()), Err(Error::InvalidParameter { .. })));
        let mut m = model.clone();
        m.stack.tasks[0].weights[0] = 2.0;
        m.version = 5;
        assert!(matches!(save(&m, root.path()), Err(Error::InvalidParameter { .. })));
        assert_eq!(versions(root.path(), "m").unwrap(), vec![2]);
        assert!(tmp_names(&root.path().join("m")).is_empty());
    }

    #[test]
    fn atomic_save_leaves_no_tmp_and_ignores_stale_tmp() {
        let root = tempfile::tempdir().unwrap();
        let model = sample_model("atomic", 1, false);
        save(&model, root.path()).unwrap();
        let parent = root.path().join("atomic");
        assert!(tmp_names(&parent).is_empty());
        // A crashed save: a half-written temporary folder, plus other junk.
        let stale = parent.join(format!("{TMP_PREFIX}2-999-123"));
        fs::create_dir(&stale).unwrap();
        fs::write(stale.join("L0.onnx"), b"half").unwrap();
        fs::create_dir(parent.join("007")).unwrap();
        fs::create_dir(parent.join("0")).unwrap();
        fs::write(parent.join("4"), b"a file").unwrap();
        assert_eq!(versions(root.path(), "atomic").unwrap(), vec![1]);
        // A model folder with only a stale temporary folder has no versions and is not listed.
        fs::create_dir_all(root.path().join("crashed").join(format!("{TMP_PREFIX}1-1-1"))).unwrap();
        assert_eq!(names(root.path()).unwrap(), vec!["atomic".to_string()]);
        // Saving version 2 still works next to the stale folder.
        save(&Model { version: 2, ..model }, root.path()).unwrap();
        assert_eq!(versions(root.path(), "atomic").unwrap(), vec![1, 2]);
        assert_eq!(tmp_names(&parent), vec![format!("{TMP_PREFIX}2-999-123")]);
    }

    /// Saves the sample model and returns (tempdir guard, version folder).
    pub(super) fn saved(continuous: bool) -> (tempfile::TempDir, PathBuf) {
        let root = tempfile::tempdir().unwrap();
        let dir = save(&sample_model("corrupt", 1, continuous), root.path()).unwrap();
        (root, dir)
    }

    pub(super) fn edit_manifest(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
        let path = dir.join(MANIFEST);
        let mut v: serde_json::Value = serde_json::from_str(&fs::read_to_string(&path).unwrap()).unwrap();
        f(&mut v);
        fs::write(&path, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
    }

    /// Asserts that loading fails with an artifact error on `file` whose reason contains `want`.
    fn assert_rejects(dir: &Path, file: &str, want: &str) {
        match load(dir) {
            Err(Error::Artifact { path, reason }) => {
                assert_eq!(path, dir.join(file), "reason: {reason}");
                assert!(reason.contains(want), "expected `{want}` in `{reason}`");
            }
            other => panic!("expected an artifact error on {file}, got {other:?}"),
        }
    }

    #[test]
    fn load_rejects_missing_manifest() {
        let (_root, dir) = saved(false);
        fs::remove_file(dir.join(MANIFEST)).unwrap();
        assert_rejects(&dir, MANIFEST, "missing manifest");
    }

    #[test]
    fn load_rejects_unparsable_manifest() {
        let (_root, dir) = saved(false);
        fs::write(dir.join(MANIFEST), b"{ \"format_version\": 1, ").unwrap();
        assert_rejects(&dir, MANIFEST, "unparsable manifest");
        let (_root, dir) = saved(false);
        edit_manifest(&dir, |v| v["modules"] = serde_json::json!("nope"));
        assert_rejects(&dir, MANIFEST, "unparsable manifest");
    }

    #[test]
    fn load_rejects_unknown_format_version() {
        let (_root, dir) = saved(false);
        edit_manifest(&dir, |v| v["format_version"] = 99.into());
        assert_rejects(&dir, MANIFEST, "unknown format version 99");
    }

    #[test]
    fn load_rejects_missing_module_file() {
        let (_root, dir) = saved(false);
        fs::remove_file(dir.join("L1.1.onnx")).unwrap();
        assert_rejects(&dir, "L1.1.onnx", "missing");
    }

    #[test]
    fn load_rejects_wrong_sha256() {
        let (_root, dir) = saved(false);
        let path = dir.join("L1.2.onnx");
        let mut bytes = fs::read(&path).unwrap();
        let mid = bytes.len() / 2;
        bytes[mid] ^= 0x01;
        fs::write(&path, bytes).unwrap();
        assert_rejects(&dir, "L1.2.onnx", "sha256 mismatch");
    }

    /// Replaces a module file and fixes its sha256 in the manifest, so later checks are reached.
    fn replace_module(dir: &Path, index: usize, bytes: &[u8]) {
        let file = format!("{}.onnx", ["L0", "L1.1", "L1.2"][index]);
        fs::write(dir.join(&file), bytes).unwrap();
        let digest = sha256_hex(bytes);
        edit_manifest(dir, |v| v["modules"][index]["sha256"] = digest.into());
    }

    #[test]
    fn load_rejects_unparsable_onnx() {
        let (_root, dir) = saved(false);
        replace_module(&dir, 0, b"\x08\x08\x12\xff garbage");
        assert_rejects(&dir, "L0.onnx", "not a valid prr ONNX module");
    }

    #[test]
    fn load_rejects_onnx_shapes_that_disagree() {
        let mut rng = Rng::seed_from_u64(5);
        let cases: [(&[usize], &str); 3] =
            [(&[26, 64, 64, 4], "takes 26 inputs"), (&[27, 64, 64, 5], "outputs 5 numbers"), (&[27, 64, 4], "hidden")];
        for (sizes, want) in cases {
            let (_root, dir) = saved(false);
            replace_module(&dir, 0, &module_to_onnx(&mlp(&mut rng, sizes, Activation::Tanh), "L0"));
            assert_rejects(&dir, "L0.onnx", want);
        }
        // The manifest's hidden sizes edited instead of the file.
        let (_root, dir) = saved(false);
        edit_manifest(&dir, |v| v["modules"][2]["hidden"] = serde_json::json!([16, 17]));
        assert_rejects(&dir, "L1.2.onnx", "hidden sizes are [16, 16], the manifest says [16, 17]");
    }

    #[test]
    fn load_rejects_weight_out_of_range() {
        let (_root, dir) = saved(false);
        edit_manifest(&dir, |v| v["tasks"][1]["weights"][0] = 1.5.into());
        assert_rejects(&dir, MANIFEST, "outside [0, 1]");
    }

    #[test]
    fn load_rejects_wrong_weight_count() {
        let (_root, dir) = saved(false);
        edit_manifest(&dir, |v| v["tasks"][0]["weights"] = serde_json::json!([0.5, 0.5]));
        assert_rejects(&dir, MANIFEST, "2 weights for 3 modules");
    }

    #[test]
    fn load_rejects_missing_log_std_for_continuous() {
        let (_root, dir) = saved(true);
        edit_manifest(&dir, |v| {
            v["tasks"][0].as_object_mut().unwrap().remove("log_std").unwrap();
        });
        assert_rejects(&dir, MANIFEST, "log-std");
    }

    #[test]
    fn load_rejects_path_escape() {
        for bad in ["../x.onnx", "/etc/passwd", "sub/L0.onnx", "..", "."] {
            let (_root, dir) = saved(false);
            edit_manifest(&dir, |v| v["modules"][0]["file"] = bad.into());
            assert_rejects(&dir, MANIFEST, "escapes the model folder");
        }
    }

    #[test]
    fn load_rejects_name_or_version_mismatch() {
        let (_root, dir) = saved(false);
        edit_manifest(&dir, |v| v["name"] = "other".into());
        assert_rejects(&dir, MANIFEST, "the folder is `corrupt/1`");
        let (_root, dir) = saved(false);
        edit_manifest(&dir, |v| v["version"] = 2.into());
        assert_rejects(&dir, MANIFEST, "version 2, but the folder is `corrupt/1`");
        // A folder copied under another name is refused too.
        let (root, dir) = saved(false);
        let moved = root.path().join("corrupt").join("9");
        fs::rename(&dir, &moved).unwrap();
        assert_rejects(&moved, MANIFEST, "the folder is `corrupt/9`");
    }

    #[test]
    fn git_revision_is_hex_or_unknown() {
        let r = git_revision();
        let hex = matches!(r.len(), 40 | 64) && r.chars().all(|c| c.is_ascii_hexdigit());
        assert!(r == "unknown" || hex, "`{r}` is neither a commit hash nor `unknown`");
        // In a git checkout (as the tests run from) it is the checkout's HEAD.
        let head = std::process::Command::new("git")
            .args(["rev-parse", "HEAD"])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
        if let Some(head) = head {
            assert_eq!(r, head);
        }
    }
}
