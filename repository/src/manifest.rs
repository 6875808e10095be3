//! The fields of a version's manifest `prr.json` that the repository needs.
//!
//! prr-engine owns the manifest format (`artifact::Manifest`); this crate does not depend on it, so
//! that a serving build need not link libtorch. It reads only `format_version`, `name`, `version`
//! and each module's `id`, `file` and `sha256`, and ignores the rest, which the engine checks when
//! it loads the fetched folder.
use serde::Deserialize;
use sha2::{Digest, Sha256};

/// The manifest's file name inside a version folder.
pub const MANIFEST: &str = "prr.json";
/// The manifest format this crate reads (prr-engine's `FORMAT_VERSION`).
pub const FORMAT_VERSION: u32 = 1;
/// The claim object a writer creates first in a version folder (see [`crate::Repository::publish`]).
pub const CLAIM: &str = ".claim";
/// Longest model name.
pub const MAX_NAME_LEN: usize = 64;

/// The part of `prr.json` the repository reads.
#[derive(Clone, Debug, PartialEq, Eq, Deserialize)]
pub struct Manifest {
    /// The manifest format.
    pub format_version: u32,
    /// The model name: the version folder's parent.
    pub name: String,
    /// The version: the version folder's name.
    pub version: u32,
    /// The modules, in stack order.
    pub modules: Vec<ModuleEntry>,
}

/// One module of the manifest, as far as the repository reads it.
#[derive(Clone, Debug, PartialEq, Eq, Deserialize)]
pub struct ModuleEntry {
    /// `L0`, `L1.1`, ...
    pub id: String,
    /// Its file: a plain file name inside the version folder.
    pub file: String,
    /// Lower-case hex SHA-256 of the file's bytes.
    pub sha256: String,
}

/// Checks a model name: `[a-z0-9][a-z0-9._-]*`, at most [`MAX_NAME_LEN`] characters (as
/// prr-engine's `artifact::validate_name`).
pub fn validate_name(name: &str) -> Result<(), String> {
    let lower_digit = |c: char| c.is_ascii_lowercase() || c.is_ascii_digit();
    match name.chars().next() {
        None => Err("a model name must not be empty".into()),
        Some(_) if name.len() > MAX_NAME_LEN => Err(format!("longer than {MAX_NAME_LEN} characters")),
        Some(first) if lower_digit(first) && name.chars().all(|c| lower_digit(c) || matches!(c, '.' | '_' | '-')) => {
            Ok(())
        }
        Some(_) => Err("does not match [a-z0-9][a-z0-9._-]*".into()),
    }
}

/// A version folder's name as a version: a decimal number from 1, no leading zero.
pub fn parse_version(part: &str) -> Option<u32> {
    if part.starts_with('0') || !part.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    part.parse().ok().filter(|&v| v > 0)
}

/// Lower-case hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

impl Manifest {
    /// Parses `bytes` as the manifest of `model` version `version`, checking what the repository
    /// relies on: the format version, the name and version, and every module's file name and
    /// digest. The error is the reason, for a [`crate::Refusal`].
    pub fn parse(bytes: &[u8], model: &str, version: u32) -> Result<Manifest, String> {
        let value: serde_json::Value =
            serde_json::from_slice(bytes).map_err(|e| format!("unparsable manifest: {e}"))?;
        match value.get("format_version").and_then(serde_json::Value::as_u64) {
            Some(v) if v == u64::from(FORMAT_VERSION) => {}
            Some(v) => return Err(format!("unknown format version {v} (this build reads version {FORMAT_VERSION})")),
            None => return Err("unparsable manifest: no numeric `format_version` field".into()),
        }
        let manifest: Manifest = serde_json::from_value(value).map_err(|e| format!("unparsable manifest: {e}"))?;
        if manifest.name != model || manifest.version != version {
            return Err(format!(
                "the manifest names model `{}` version {}, but it is stored as `{model}/{version}`",
                manifest.name, manifest.version
            ));
        }
        let mut files = std::collections::BTreeSet::new();
        for m in &manifest.modules {
            let plain = m.file.chars().next().is_some_and(|c| c.is_ascii_alphanumeric())
                && m.file.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
            if !plain || m.file == MANIFEST {
                return Err(format!("module `{}`: file `{}` is not a plain module file name", m.id, m.file));
            }
            if !files.insert(m.file.as_str()) {
                return Err(format!("module file `{}` is listed twice", m.file));
            }
            if m.sha256.len() != 64 || !m.sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(format!("module `{}`: sha256 `{}` is not 64 hex digits", m.id, m.sha256));
            }
        }
        Ok(manifest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn manifest(name: &str, version: u32, file: &str, sha: &str) -> Vec<u8> {
        format!(
            r#"{{"format_version":1,"name":"{name}","version":{version},"observation_size":4,
            "modules":[{{"level":0,"id":"L0","mask":["a"],"file":"{file}","sha256":"{sha}","hidden":[8],"activation":"tanh"}}]}}"#
        )
        .into_bytes()
    }

    #[test]
    fn parses_the_engine_fields_and_ignores_the_rest() {
        let sha = sha256_hex(b"x");
        let m = Manifest::parse(&manifest("cart", 3, "L0.onnx", &sha), "cart", 3).unwrap();
        assert_eq!(m.modules, vec![ModuleEntry { id: "L0".into(), file: "L0.onnx".into(), sha256: sha }]);
    }

    #[test]
    fn refuses_what_the_repository_relies_on() {
        let sha = sha256_hex(b"x");
        let reason = |bytes: Vec<u8>| Manifest::parse(&bytes, "cart", 3).unwrap_err();
        assert!(reason(manifest("cart", 4, "L0.onnx", &sha)).contains("stored as `cart/3`"));
        assert!(reason(manifest("other", 3, "L0.onnx", &sha)).contains("names model `other`"));
        assert!(reason(manifest("cart", 3, "../L0.onnx", &sha)).contains("not a plain module file name"));
        assert!(reason(manifest("cart", 3, "prr.json", &sha)).contains("not a plain module file name"));
        assert!(reason(manifest("cart", 3, "L0.onnx", "abc")).contains("not 64 hex digits"));
        assert!(reason(b"{\"format_version\":2}".to_vec()).contains("unknown format version 2"));
        assert!(reason(b"not json".to_vec()).contains("unparsable manifest"));
    }

    #[test]
    fn names_and_versions() {
        assert!(validate_name("fetch-the-key").is_ok());
        assert!(validate_name("").is_err());
        assert!(validate_name(".tmp").is_err());
        assert!(validate_name("Cart").is_err());
        assert!(validate_name(&"a".repeat(65)).is_err());
        assert_eq!(parse_version("12"), Some(12));
        for bad in ["0", "012", "x1", "", ".tmp-3-1-2", "99999999999"] {
            assert_eq!(parse_version(bad), None, "{bad}");
        }
    }
}
