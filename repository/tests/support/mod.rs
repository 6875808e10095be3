//! Test fixtures: moto's S3 server on a loopback port ([`moto`]), and the two kinds of
//! repository.
#![allow(dead_code)]
use std::path::{Path, PathBuf};

use prr_repository::{Options, Repository};

mod moto;
pub use moto::Moto;

/// Where a test's repository lives.
pub enum Backend {
    /// A bucket of a moto server, under a prefix.
    S3(Moto),
    /// A local folder.
    Local(tempfile::TempDir),
}

impl Backend {
    /// A new moto server.
    pub fn s3() -> Backend {
        Backend::S3(Moto::start())
    }

    /// A new temporary folder.
    pub fn local() -> Backend {
        Backend::Local(tempfile::tempdir().unwrap())
    }

    /// A repository on it, with a client of its own.
    pub fn repository(&self) -> Repository {
        match self {
            Backend::S3(moto) => moto.repository("prod/models"),
            Backend::Local(dir) => Repository::open(dir.path().to_str().unwrap(), Options::default()).unwrap(),
        }
    }

    /// Writes one object straight to the store (a crashed writer, a corruption).
    pub async fn put_raw(&self, key: &str, bytes: &[u8]) {
        use object_store::ObjectStoreExt as _;
        let repo = self.repository();
        repo.object_store().put(&object_store::path::Path::from(key), bytes.to_vec().into()).await.unwrap();
    }
}

/// Writes a version folder as prr-engine saves it into `dir`: `prr.json` naming `model` version 1
/// (with fields the repository does not read), and one module file per `(id, bytes)`.
pub fn version_folder(dir: &Path, model: &str, modules: &[(&str, &[u8])]) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let entries: Vec<_> = modules
        .iter()
        .enumerate()
        .map(|(level, (id, bytes))| {
            std::fs::write(dir.join(format!("{id}.onnx")), bytes).unwrap();
            serde_json::json!({
                "level": level, "id": id, "mask": ["task"], "file": format!("{id}.onnx"),
                "sha256": prr_repository::manifest::sha256_hex(bytes), "hidden": [8], "activation": "tanh",
            })
        })
        .collect();
    let manifest = serde_json::json!({
        "format_version": 1, "name": model, "version": 1, "observation_size": 4,
        "action_space": {"kind": "discrete", "n": 2}, "modules": entries,
        "tasks": [{"name": "task", "weights": vec![1.0; modules.len()]}], "provenance": {},
    });
    std::fs::write(dir.join("prr.json"), serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
    dir.to_path_buf()
}
