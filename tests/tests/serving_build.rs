//! The serving build (`prr-server` without feature `train`) carries no libtorch and no MuJoCo: its
//! dependency tree, as cargo resolves it from the lock file, has none of their crates, while the
//! default build's has them (so the check itself can fail).
use std::collections::BTreeSet;
use std::process::Command;

/// Crates that link libtorch or MuJoCo.
const NATIVE_TRAINING: [&str; 3] = ["tch", "torch-sys", "mujoco-rs"];

/// The names of the crates `prr-server` depends on at run time (no build or dev dependencies),
/// with `features` given to `cargo tree`.
fn normal_dependencies(features: &[&str]) -> BTreeSet<String> {
    let out = Command::new(env!("CARGO"))
        .args([
            "tree",
            "-p",
            "prr-server",
            "-e",
            "normal",
            "--prefix",
            "none",
            "--format",
            "{p}",
            "--locked",
            "--offline",
        ])
        .args(features)
        .current_dir(prr_tests::workspace())
        .output()
        .expect("cargo runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "cargo tree {features:?} failed: {stderr}");
    let tree = String::from_utf8(out.stdout).expect("utf-8 output");
    tree.lines().filter_map(|l| l.split_whitespace().next()).map(str::to_string).collect()
}

#[test]
fn the_serving_build_has_no_libtorch_or_mujoco() {
    let default = normal_dependencies(&[]);
    for name in NATIVE_TRAINING {
        assert!(default.contains(name), "the default build does not depend on {name}: {default:?}");
    }
    let serving = normal_dependencies(&["--no-default-features"]);
    assert!(serving.contains("ort") && serving.contains("prr-engine"), "{serving:?}");
    let native: Vec<_> = NATIVE_TRAINING.iter().filter(|n| serving.contains(**n)).collect();
    assert!(native.is_empty(), "prr-server --no-default-features depends on {native:?}");
}
