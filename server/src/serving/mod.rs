//! Serving: the [`registry`] of model versions, the [`batcher`] that runs their inference on
//! dedicated threads, and the action query ([`actions`]) that the Policy service answers.
pub mod actions;
pub mod batcher;
pub mod error;
pub mod registry;

pub use error::{Error, Result};
