//! Model folders: `models/<name>/<version>/` holding the manifest [`MANIFEST`] (`prr.json`) and
//! one ONNX file per module (`L0.onnx`, `L1.2.onnx`, ...).
//!
//! - `manifest`: the manifest's schema ([`Manifest`], [`Provenance`]) and the names it allows.
//! - `save`: [`save`] writes a new version atomically: everything goes into a temporary sibling
//!   folder `<name>/.tmp-<version>-<pid>-<nanos>` (every file and the folder fsynced), which is
//!   then renamed to `<name>/<version>` and the parent fsynced. A folder named like a version is
//!   thus always complete; an interrupted save leaves at most a `.tmp-*` folder, which
//!   [`versions`] and [`names`] ignore.
//! - `read`: [`read`] (and [`load`], which keeps only the model) checks everything: the
//!   manifest's format version, name and version against the folder, every module file's path,
//!   SHA-256 and ONNX structure, the shapes against the manifest, and finally
//!   [`Stack::validate`](crate::stack::Stack::validate). Every refusal is an
//!   [`Error::Artifact`](crate::error::Error::Artifact) naming the offending file.
//!
//!   Each file is read once, carefully ([`ReadLimits`]): what is not a regular file (a FIFO, a
//!   socket, a device) is refused from its metadata before it is opened, and opened without
//!   blocking, so it cannot hang the reader; so is a file over the size limit, and, given a
//!   models root, a path whose symlinks resolve outside it. The bytes hashed and parsed are the
//!   bytes [`read`] returns ([`Folder::modules`]), which ONNX Runtime sessions are built from
//!   (`runtime::StackSession::from_folder`): nothing is read twice.
//! - `list`: the [`names`] under a models root and their [`versions`].
//! - `revision`: [`git_revision`], the build's git revision that provenance records.
mod list;
mod manifest;
mod read;
mod revision;
mod save;

pub use list::{names, version_dir, versions};
pub use manifest::{
    FORMAT_VERSION, MANIFEST, MAX_NAME_LEN, Manifest, Model, ModuleEntry, Provenance, TaskEntry, module_file_name,
    validate_name,
};
pub use read::{
    DEFAULT_MAX_FILE_BYTES, Folder, ModuleFile, ReadLimits, load, module_path, parse_manifest, read, read_manifest,
    read_manifest_with, read_module_file,
};
pub use revision::{GIT_REVISION, git_revision};
pub use save::{TMP_PREFIX, save};

#[cfg(test)]
mod proptests;
#[cfg(test)]
mod reading_tests;
#[cfg(test)]
pub(crate) mod tests;
