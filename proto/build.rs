//! Compiles `prr/v1/*.proto` into tonic services and prost messages, with the protoc binary that
//! `protoc-bin-vendored` ships (no system protoc needed), and writes the encoded file descriptor
//! set that server reflection serves.
use std::path::PathBuf;

fn main() {
    let out = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let protoc = protoc_bin_vendored::protoc_bin_path().expect("protoc-bin-vendored has no protoc for this platform");
    let protos = [
        "prr/v1/common.proto",
        "prr/v1/policy.proto",
        "prr/v1/models.proto",
        "prr/v1/training.proto",
        "prr/v1/environments.proto",
    ];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    println!("cargo:rerun-if-changed=build.rs");
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("prr_v1_descriptor.bin"))
        .compile_with_config(config, &protos, &["."])
        .unwrap_or_else(|e| panic!("compiling prr/v1: {e}"));
}
