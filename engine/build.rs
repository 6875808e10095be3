//! Links the native libraries found by scripts/setup.sh (through `.cargo/config.toml`) with an
//! rpath, bakes in the default ONNX Runtime path, compiles the ONNX schema subset, and records
//! the git revision of the source tree.
use std::path::PathBuf;

fn main() {
    native_paths();
    onnx_schema();
    git_revision();
}

/// `VERGEN_GIT_SHA`: `git rev-parse HEAD` (through vergen-gitcl), or `unknown` where the build has
/// no git (a source tarball, no `git` on PATH).
fn git_revision() {
    // `sha(false)`: not `--short`, the full hash.
    let record = || -> Result<(), Box<dyn std::error::Error>> {
        let git = vergen_gitcl::GitclBuilder::default().sha(false).build()?;
        vergen_gitcl::Emitter::default().fail_on_error().add_instructions(&git)?.emit()?;
        Ok(())
    };
    if record().is_err() {
        println!("cargo:rustc-env=VERGEN_GIT_SHA=unknown");
        return;
    }
    // vergen watches `<git dir>/HEAD` and the ref file beside it, which a checkout whose refs
    // live in a shared common dir does not have; HEAD's reflog moves with every commit, checkout
    // and reset in either layout.
    let reflog = std::process::Command::new("git").args(["rev-parse", "--git-path", "logs/HEAD"]).output();
    if let Some(out) = reflog.ok().filter(|o| o.status.success()) {
        println!("cargo:rerun-if-changed={}", String::from_utf8_lossy(&out.stdout).trim());
    }
}

/// Generates `$OUT_DIR/onnx.rs` from `proto/onnx/onnx.proto` (prr's subset of the ONNX schema),
/// with the protoc binary that `protoc-bin-vendored` ships, so that no system protoc is needed.
fn onnx_schema() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"))
        .parent()
        .expect("engine/ lives inside the workspace")
        .join("proto");
    let proto = root.join("onnx").join("onnx.proto");
    println!("cargo:rerun-if-changed={}", proto.display());
    println!("cargo:rerun-if-changed=build.rs");
    let protoc = protoc_bin_vendored::protoc_bin_path().expect("protoc-bin-vendored has no protoc for this platform");
    let mut config = prost_build::Config::new();
    config.protoc_executable(protoc);
    config.compile_protos(&[&proto], &[&root]).unwrap_or_else(|e| panic!("compiling {}: {e}", proto.display()));
}

/// rpath for libtorch and MuJoCo (with feature `train`) and a compile-time default for the ONNX
/// Runtime library, so the built binaries run without any environment variable.
fn native_paths() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=ORT_DYLIB_PATH");
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    // Without feature `train` nothing links libtorch or MuJoCo.
    if std::env::var_os("CARGO_FEATURE_TRAIN").is_some() {
        if let Ok(libtorch) = std::env::var("LIBTORCH") {
            let lib = canonical(PathBuf::from(libtorch).join("lib"));
            println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
        }
        if let Ok(mujoco) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
            println!("cargo:rustc-link-arg=-Wl,-rpath,{}", canonical(PathBuf::from(mujoco)).display());
        }
    }
    if let Ok(ort) = std::env::var("ORT_DYLIB_PATH") {
        println!("cargo:rustc-env=PRR_ORT_DYLIB_DEFAULT={}", canonical(PathBuf::from(ort)).display());
    } else {
        println!("cargo:rustc-env=PRR_ORT_DYLIB_DEFAULT=libonnxruntime.so");
    }
}

fn canonical(p: PathBuf) -> PathBuf {
    std::fs::canonicalize(&p).unwrap_or(p)
}
