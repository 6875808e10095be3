//! CartPole-v1. Placeholder: being written.
use std::collections::BTreeMap;

use crate::env::{Environment, Rng, Step};
use crate::error::Result;
use crate::space::{Action, ActionSpace};

/// The environment id.
pub const ID: &str = "cartpole";

/// Parameters.
#[derive(Clone, Debug)]
pub struct Config {}

impl Config {
    /// From string parameters.
    pub fn from_params(_p: &BTreeMap<String, String>) -> Result<Self> {
        Ok(Config {})
    }
}

/// The environment.
pub struct CartPole {
    _cfg: Config,
}

impl CartPole {
    /// A new environment.
    pub fn new(cfg: Config) -> Self {
        CartPole { _cfg: cfg }
    }
}

impl Environment for CartPole {
    fn observation_size(&self) -> usize {
        4
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 2 }
    }
    fn reset(&mut self, _rng: &mut Rng, _obs: &mut [f32]) {
        todo!()
    }
    fn step(&mut self, _action: &Action, _rng: &mut Rng, _obs: &mut [f32]) -> Step {
        todo!()
    }
}
