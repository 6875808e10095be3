//! prr's gRPC API, package `prr.v1`: the generated messages and services (`Policy`, `Models`,
//! `Training`, `Environments`), and the encoded file descriptor set that server reflection serves; and what server and client both need beside
//! the generated code: [`json`] (`google.protobuf.Value` and JSON) and [`job_state`] (the names
//! of the job states). Conversions to and from engine types live in the server.

/// Package `prr.v1`: `Policy` (actions), `Models` (registry administration), `Training` (jobs) and
/// `Environments` (games that step a job's environments).
pub mod v1 {
    #![allow(missing_docs, clippy::all, clippy::pedantic)]
    tonic::include_proto!("prr.v1");
}

/// The encoded `FileDescriptorSet` of `prr.v1` and its imports, for `tonic-reflection`.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("prr_v1_descriptor");

pub mod job_state;
pub mod json;
