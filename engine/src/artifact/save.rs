//! [`save`]: writing a new version folder atomically (see the [module docs](super)).
use std::collections::BTreeSet;
use std::fs;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use super::manifest::{
    FORMAT_VERSION, MANIFEST, Manifest, Model, ModuleEntry, TaskEntry, module_file_name, sha256_hex,
    validate_module_id, validate_name,
};
use crate::error::{Error, Result};
use crate::files::{sync_dir, write_synced};
use crate::onnx::module_to_onnx;

/// Prefix of the temporary folders [`save`] writes into.
pub const TMP_PREFIX: &str = ".tmp-";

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
