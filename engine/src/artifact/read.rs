//! Careful reads of model folders: [`read`] and [`load`] check everything, and each file is read
//! once, with [`ReadLimits`] (see the [module docs](super)).
use std::collections::BTreeSet;
use std::fs;
use std::path::{Component, Path, PathBuf};

use super::manifest::{FORMAT_VERSION, MANIFEST, Manifest, Model, ModuleEntry, sha256_hex, validate_name};
use crate::error::{Error, Result};
use crate::onnx::module_from_onnx;
use crate::stack::{Module, Stack, Task};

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
