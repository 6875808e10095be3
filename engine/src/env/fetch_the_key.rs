//! FetchTheKey (paper section 4.1). Placeholder: being written.
use std::collections::BTreeMap;

use crate::env::{Environment, Rng, Step};
use crate::error::Result;
use crate::space::{Action, ActionSpace};

/// The environment id.
pub const ID: &str = "fetch-the-key";

/// Parameters.
#[derive(Clone, Debug)]
pub struct Config {
    /// Number of keys.
    pub keys: usize,
}

impl Config {
    /// From string parameters.
    pub fn from_params(_p: &BTreeMap<String, String>) -> Result<Self> {
        Ok(Config { keys: 1 })
    }
}

/// The environment.
pub struct FetchTheKey {
    _cfg: Config,
}

impl FetchTheKey {
    /// A new environment.
    pub fn new(cfg: Config) -> Self {
        FetchTheKey { _cfg: cfg }
    }
}

impl Environment for FetchTheKey {
    fn observation_size(&self) -> usize {
        27
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 4 }
    }
    fn reset(&mut self, _rng: &mut Rng, _obs: &mut [f32]) {
        todo!()
    }
    fn step(&mut self, _action: &Action, _rng: &mut Rng, _obs: &mut [f32]) -> Step {
        todo!()
    }
}
