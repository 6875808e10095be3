//! rpath for libtorch and MuJoCo when `builtin-envs` links the engine: see [`prr_build::rpath`].
fn main() {
    if std::env::var_os("CARGO_FEATURE_BUILTIN_ENVS").is_some() {
        prr_build::rpath();
    }
}
