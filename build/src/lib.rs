//! The rpath of the native libraries that prr-engine links (libtorch and MuJoCo), for the build
//! scripts of the crates that link them into a binary (prrd, prrctl with `builtin-envs`, the
//! integration tests), so that those binaries run without `LD_LIBRARY_PATH`.
use std::path::PathBuf;

/// Prints the `cargo:` lines that add an rpath for `$LIBTORCH/lib` and
/// `$MUJOCO_DYNAMIC_LINK_DIR` (each when set) to every binary of the calling crate.
pub fn rpath() {
    for (var, sub) in [("LIBTORCH", "lib"), ("MUJOCO_DYNAMIC_LINK_DIR", "")] {
        println!("cargo:rerun-if-env-changed={var}");
        if let Ok(dir) = std::env::var(var) {
            let lib = PathBuf::from(dir).join(sub);
            let lib = std::fs::canonicalize(&lib).unwrap_or(lib);
            println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
        }
    }
}
