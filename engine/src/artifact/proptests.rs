//! Property tests of the artifact loader: random and mutated manifests and ONNX files are
//! refused with an error that names the file, or load; never a panic (proptest fails a case that
//! panics). Few cases per property, so that the suite runs them in seconds.
use std::fs;
use std::path::Path;

use proptest::prelude::*;

use super::manifest::sha256_hex;
use super::tests::{edit_manifest, saved};
use super::*;
use crate::error::Error;

fn config() -> ProptestConfig {
    ProptestConfig { cases: 48, failure_persistence: None, ..ProptestConfig::default() }
}

/// Reads `dir`; an error must be an artifact or I/O error on a file of the folder, named in its
/// message.
fn check(dir: &Path) -> std::result::Result<(), TestCaseError> {
    match read(dir, &ReadLimits::default()) {
        Ok(_) => Ok(()),
        Err(e) => {
            let path = match &e {
                Error::Artifact { path, .. } | Error::Io { path, .. } => path.clone(),
                other => return Err(TestCaseError::fail(format!("not an error about a file: {other:?}"))),
            };
            prop_assert!(path.starts_with(dir), "{} is not in the folder", path.display());
            let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
            prop_assert!(e.to_string().contains(&name), "`{e}` does not name {name}");
            Ok(())
        }
    }
}

/// One edit of a byte string: flip a bit, overwrite, insert, delete or truncate at a position
/// (taken modulo the length).
#[derive(Clone, Debug)]
enum Edit {
    Flip(usize, u8),
    Set(usize, u8),
    Insert(usize, Vec<u8>),
    Delete(usize, usize),
    Truncate(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<usize>(), 0u8..8).prop_map(|(i, b)| Edit::Flip(i, b)),
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Edit::Set(i, b)),
        (any::<usize>(), proptest::collection::vec(any::<u8>(), 1..8)).prop_map(|(i, v)| Edit::Insert(i, v)),
        (any::<usize>(), 1usize..16).prop_map(|(i, n)| Edit::Delete(i, n)),
        any::<usize>().prop_map(Edit::Truncate),
    ]
}

fn apply(bytes: &mut Vec<u8>, edits: &[Edit]) {
    for e in edits {
        let len = bytes.len().max(1);
        match e {
            Edit::Flip(i, b) => {
                if let Some(x) = bytes.get_mut(i % len) {
                    *x ^= 1 << b;
                }
            }
            Edit::Set(i, b) => {
                if let Some(x) = bytes.get_mut(i % len) {
                    *x = *b;
                }
            }
            Edit::Insert(i, v) => {
                let at = i % (bytes.len() + 1);
                bytes.splice(at..at, v.iter().copied());
            }
            Edit::Delete(i, n) => {
                let at = i % len;
                let end = (at + n).min(bytes.len());
                if at < end {
                    bytes.drain(at..end);
                }
            }
            Edit::Truncate(i) => bytes.truncate(i % len),
        }
    }
}

/// Random JSON values, hostile ones included: huge and negative numbers, NaN-like strings,
/// long strings, nesting.
fn json_value() -> impl Strategy<Value = serde_json::Value> {
    let leaf = prop_oneof![
        Just(serde_json::Value::Null),
        any::<bool>().prop_map(serde_json::Value::from),
        any::<i64>().prop_map(serde_json::Value::from),
        any::<u64>().prop_map(serde_json::Value::from),
        any::<f64>().prop_map(serde_json::Value::from),
        Just(serde_json::Value::from(u64::MAX)),
        Just(serde_json::Value::from(1e300)),
        "[a-zA-Z0-9./_-]{0,12}".prop_map(serde_json::Value::from),
        Just(serde_json::Value::from("../../etc/passwd")),
        Just(serde_json::Value::from("x".repeat(5000))),
    ];
    leaf.prop_recursive(3, 16, 4, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..4).prop_map(serde_json::Value::from),
            proptest::collection::btree_map("[a-z_]{1,8}", inner, 0..4)
                .prop_map(|m| serde_json::Value::Object(m.into_iter().collect())),
        ]
    })
}

/// Paths into the manifest that a mutation may replace.
const FIELDS: &[&[&str]] = &[
    &["format_version"],
    &["name"],
    &["version"],
    &["observation_size"],
    &["action_space"],
    &["action_space", "n"],
    &["action_space", "kind"],
    &["modules"],
    &["modules", "0"],
    &["modules", "0", "file"],
    &["modules", "0", "hidden"],
    &["modules", "1", "hidden", "0"],
    &["modules", "1", "level"],
    &["modules", "2", "mask"],
    &["modules", "2", "activation"],
    &["modules", "0", "sha256"],
    &["tasks"],
    &["tasks", "0", "weights"],
    &["tasks", "1", "weights", "2"],
    &["tasks", "0", "log_std"],
    &["tasks", "1", "name"],
    &["provenance"],
    &["provenance", "seeds"],
];

fn replace(v: &mut serde_json::Value, path: &[&str], with: serde_json::Value) {
    let mut at = v;
    for (k, key) in path.iter().enumerate() {
        let next = match at {
            serde_json::Value::Object(m) => m.get_mut(*key),
            serde_json::Value::Array(a) => key.parse::<usize>().ok().and_then(|i| a.get_mut(i)),
            _ => None,
        };
        match next {
            Some(n) if k + 1 == path.len() => {
                *n = with;
                return;
            }
            Some(n) => at = n,
            None => return,
        }
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn random_manifest_bytes_are_refused(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        let (_root, dir) = saved(false);
        fs::write(dir.join(MANIFEST), &bytes).unwrap();
        let e = read(&dir, &ReadLimits::default()).expect_err("random bytes are no manifest");
        prop_assert!(matches!(&e, Error::Artifact { path, .. } if *path == dir.join(MANIFEST)), "{e:?}");
    }

    #[test]
    fn mutated_manifest_bytes_load_or_are_refused_naming_a_file(edits in proptest::collection::vec(edit(), 1..6)) {
        let (_root, dir) = saved(false);
        let mut bytes = fs::read(dir.join(MANIFEST)).unwrap();
        apply(&mut bytes, &edits);
        fs::write(dir.join(MANIFEST), &bytes).unwrap();
        check(&dir)?;
    }

    #[test]
    fn manifest_fields_replaced_by_random_values_load_or_are_refused_naming_a_file(
        changes in proptest::collection::vec((0..FIELDS.len(), json_value()), 1..4),
        continuous in any::<bool>(),
    ) {
        let (_root, dir) = saved(continuous);
        edit_manifest(&dir, |v| {
            for (field, value) in changes {
                replace(v, FIELDS[field], value);
            }
        });
        check(&dir)?;
    }

    #[test]
    fn random_and_mutated_onnx_bytes_are_refused_naming_the_file(
        module in 0usize..3,
        random in proptest::option::of(proptest::collection::vec(any::<u8>(), 0..512)),
        edits in proptest::collection::vec(edit(), 1..6),
    ) {
        let (_root, dir) = saved(false);
        let file = format!("{}.onnx", ["L0", "L1.1", "L1.2"][module]);
        let original = fs::read(dir.join(&file)).unwrap();
        let mut bytes = original.clone();
        match random {
            Some(r) => bytes = r,
            None => apply(&mut bytes, &edits),
        }
        fs::write(dir.join(&file), &bytes).unwrap();
        // The manifest's hash follows the file, so that the ONNX parser is reached.
        let digest = sha256_hex(&bytes);
        edit_manifest(&dir, |v| v["modules"][module]["sha256"] = digest.into());
        check(&dir)?;
        // And with the hash left as it was, the file is refused on it.
        let (_root, dir) = saved(false);
        fs::write(dir.join(&file), &bytes).unwrap();
        if bytes != original {
            let e = read(&dir, &ReadLimits::default()).expect_err("a changed file");
            prop_assert!(e.to_string().contains(&file), "{e}");
        }
    }
}
