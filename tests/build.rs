//! rpath for libtorch and MuJoCo: see [`prr_build::rpath`].
fn main() {
    prr_build::rpath();
}
