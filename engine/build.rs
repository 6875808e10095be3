//! Links the native libraries found by scripts/setup.sh (through `.cargo/config.toml`) with an
//! rpath, bakes in the default ONNX Runtime path, and compiles the ONNX schema subset.
use std::path::PathBuf;

fn main() {
    native_paths();
}

/// rpath for libtorch and a compile-time default for the ONNX Runtime library, so the built
/// binaries run without any environment variable.
fn native_paths() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=ORT_DYLIB_PATH");
    if let Ok(libtorch) = std::env::var("LIBTORCH") {
        let lib = canonical(PathBuf::from(libtorch).join("lib"));
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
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
