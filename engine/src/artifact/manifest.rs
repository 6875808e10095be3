//! The manifest `prr.json` of a model folder: its schema ([`Manifest`], [`ModuleEntry`],
//! [`TaskEntry`], [`Provenance`]) and the names it allows.
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::env::EnvSpec;
use crate::mlp::Activation;
use crate::space::ActionSpace;
use crate::stack::Stack;

/// The manifest format this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// The manifest's file name inside a version folder.
pub const MANIFEST: &str = "prr.json";
/// Longest model name.
pub const MAX_NAME_LEN: usize = 64;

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
    /// The git revision of the code that trained it (see [`super::git_revision`]).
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
pub(super) fn validate_module_id(id: &str) -> std::result::Result<(), String> {
    let ok = id.len() <= MAX_NAME_LEN
        && id.chars().next().is_some_and(|c| c.is_ascii_alphanumeric())
        && id.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    if ok { Ok(()) } else { Err(format!("module id `{id}` is not usable as a file name")) }
}

/// Lower-case hex SHA-256 of `bytes`, as the manifest records it.
pub(super) fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}
