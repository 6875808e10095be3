//! rpath for libtorch and MuJoCo: see [`prr_build::rpath`]. A build without feature `train` links
//! neither.
fn main() {
    if std::env::var_os("CARGO_FEATURE_TRAIN").is_some() {
        prr_build::rpath();
    }
}
