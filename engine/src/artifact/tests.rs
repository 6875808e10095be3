//! Round trips, atomic saves and the refusals of [`super::load`].
use std::fs;
use std::path::{Path, PathBuf};

use super::manifest::sha256_hex;
use super::*;
use crate::env::{EnvSpec, Rng};
use crate::error::Error;
use crate::mlp::Activation;
use crate::mlp::Mlp;
use crate::onnx::module_to_onnx;
use crate::space::ActionSpace;
use crate::stack::{Module, Stack, Task};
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
    for k in ["format_version", "name", "version", "observation_size", "action_space", "modules", "tasks", "provenance"]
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
fn git_revision_is_the_head_it_was_built_from() {
    let r = git_revision();
    let hex = matches!(r.len(), 40 | 64) && r.chars().all(|c| c.is_ascii_hexdigit());
    assert!(r == "unknown" || hex, "`{r}` is neither a commit hash nor `unknown`");
    // Built in a git checkout (as the tests are), it is the checkout's HEAD: the build script
    // reruns when HEAD moves.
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
