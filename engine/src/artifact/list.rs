//! Listing what a models root holds: [`names`] and their [`versions`].
use std::fs;
use std::path::{Path, PathBuf};

use super::manifest::validate_name;
use crate::error::{Error, Result};

/// The folder a version lives in: `models_root/name/version`.
pub fn version_dir(models_root: &Path, name: &str, version: u32) -> PathBuf {
    models_root.join(name).join(version.to_string())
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
