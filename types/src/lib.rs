//! The domain types that prr-engine, prrd and prr-client share, each defined once: the action
//! space and actions ([`space`]), what a remote environment's instance reports per step
//! ([`remote`]), `NAME=VALUE` parameters ([`params`]) and the options of an evaluation
//! ([`eval`], shared by `prrd eval` and `prrctl eval`).
//!
//! A crate of its own rather than part of prr-proto, because these are not wire types: the
//! engine uses them with no gRPC in sight, and prr-proto pulls tonic. What is about the wire
//! stays in prr-proto (e.g. `prr_proto::job_state`, the names of the `prr.v1.JobState` values).

pub mod eval;
pub mod params;
pub mod remote;
pub mod space;
