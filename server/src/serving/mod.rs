//! Serving: the [`registry`] of model versions, the [`batcher`] that runs their inference on
//! dedicated threads, the action query ([`actions`]) that the Policy service answers, and the
//! [`repository`] the models come from (a folder, or the mirror of an object store).
pub mod actions;
pub mod batcher;
pub mod error;
pub mod registry;
pub mod repository;

pub use error::{Error, Result};
