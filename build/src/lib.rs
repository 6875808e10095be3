//! rpath for libtorch and MuJoCo (prr-engine links both), so that `prrd` (and `prrctl` and the integration tests' binaries, whose Cargo.toml files name this script) run without `LD_LIBRARY_PATH`.
use std::path::PathBuf;

fn main() {
    for (var, sub) in [("LIBTORCH", "lib"), ("MUJOCO_DYNAMIC_LINK_DIR", "")] {
        println!("cargo:rerun-if-env-changed={var}");
        if let Ok(dir) = std::env::var(var) {
            let lib = PathBuf::from(dir).join(sub);
            let lib = std::fs::canonicalize(&lib).unwrap_or(lib);
            println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
        }
    }
}
