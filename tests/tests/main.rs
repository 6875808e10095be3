//! Integration tests of prrd: one test binary (link time), one module per area. Each test starts
//! its own daemon on an ephemeral port and talks to it with real clients.
mod auth;
mod campaign;
mod cli;
mod configuration;
mod correctness;
mod determinism;
mod errors;
mod failover;
mod fuzz;
mod grpcurl;
mod jobs;
mod loading;
mod models;
mod policy;
mod process;
mod reload;
mod remote;
mod remote_recovery;
mod replicas;
mod repository;
mod serving_build;
mod shutdown;
mod tls;
mod transport;
