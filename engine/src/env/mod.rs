//! Environments behind one trait, so that training can step built-in tasks and, later, external
//! simulators through the same interface.
use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

pub use prr_types::params::ParamError;

use crate::error::{Error, Result};
use crate::space::{Action, ActionSpace};

pub mod cartpole;
pub mod fetch_the_key;
pub mod pendulum;
pub mod remote;
#[cfg(feature = "train")]
pub mod swimmer_gather;

pub use crate::rng::Rng;

/// What one step returned.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// The (already task-scaled) reward.
    pub reward: f32,
    /// The episode ended in a terminal state (no bootstrapping).
    pub terminated: bool,
    /// The episode was cut off by a step limit (bootstrapping from the value is right).
    pub truncated: bool,
}

/// An episodic environment with a fixed observation size and action space.
pub trait Environment: Send {
    /// Length of the observation vector.
    fn observation_size(&self) -> usize;
    /// The action space.
    fn action_space(&self) -> ActionSpace;
    /// Starts a new episode and writes its first observation into `obs`.
    fn reset(&mut self, rng: &mut Rng, obs: &mut [f32]);
    /// Applies `action` and writes the following observation into `obs`. An action outside
    /// [`action_space`](Environment::action_space) must not panic: the built-in environments
    /// take it as an idle move (documented on each). Callers with actions from outside (a
    /// served policy, a user) refuse them first with [`check_action`](Environment::check_action).
    fn step(&mut self, action: &Action, rng: &mut Rng, obs: &mut [f32]) -> Step;
    /// Refuses an action outside the action space with [`Error::InvalidInput`] (`action`).
    fn check_action(&self, action: &Action) -> Result<()> {
        let space = self.action_space();
        if space.contains(action) {
            Ok(())
        } else {
            Err(Error::InvalidInput { field: "action".into(), reason: format!("{action:?} is not in {space:?}") })
        }
    }
    /// The environment's whole mutable state, mid-episode or not, as numbers (for checkpoints):
    /// an environment of the same configuration given it by [`restore`](Environment::restore)
    /// steps exactly as this one would from here, with the same random numbers.
    fn snapshot(&self) -> Vec<f64>;
    /// Puts the environment into a state that [`snapshot`](Environment::snapshot) of an
    /// environment of the same configuration returned. Rejects a state of the wrong length or one
    /// the environment cannot be in with [`Error::InvalidInput`], leaving the environment as it was.
    fn restore(&mut self, state: &[f64]) -> Result<()>;
    /// The largest return an episode can have (after reward scaling), if known.
    fn max_return(&self) -> Option<f32> {
        None
    }
    /// A human-readable picture of the current state.
    fn render(&self) -> String {
        String::new()
    }
}

/// A built-in environment and its parameters, e.g. `fetch-the-key` with `keys=3`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// `fetch-the-key`, `cartpole`, `pendulum` or `swimmer-gather` (or `remote`).
    pub id: String,
    /// Parameters by name, as strings (`keys = "3"`).
    #[serde(default)]
    pub params: BTreeMap<String, String>,
}

impl EnvSpec {
    /// A spec with no parameters.
    pub fn new(id: &str) -> Self {
        EnvSpec { id: id.to_string(), params: BTreeMap::new() }
    }
    /// Adds a parameter.
    pub fn with(mut self, name: &str, value: impl ToString) -> Self {
        self.params.insert(name.to_string(), value.to_string());
        self
    }
    /// Adds the `NAME=VALUE` parameters given to `flag` (e.g. `--param keys=3`); a later one
    /// of the same name wins. The parameters are checked by [`make`](EnvSpec::make).
    pub fn with_params<S: AsRef<str>>(mut self, flag: &str, args: &[S]) -> std::result::Result<Self, ParamError> {
        for (k, v) in prr_types::params::name_values(flag, args)? {
            self.params.insert(k, v);
        }
        Ok(self)
    }
    /// Builds the environment, checking every parameter.
    pub fn make(&self) -> Result<Box<dyn Environment>> {
        match self.id.as_str() {
            fetch_the_key::ID => {
                Ok(Box::new(fetch_the_key::FetchTheKey::new(fetch_the_key::Config::from_params(&self.params)?)))
            }
            cartpole::ID => Ok(Box::new(cartpole::CartPole::new(cartpole::Config::from_params(&self.params)?))),
            pendulum::ID => Ok(Box::new(pendulum::Pendulum::new(pendulum::Config::from_params(&self.params)?))),
            #[cfg(feature = "train")]
            swimmer_gather::ID => {
                Ok(Box::new(swimmer_gather::SwimmerGather::new(swimmer_gather::Config::from_params(&self.params)?)?))
            }
            remote::ID => {
                let r = remote::RemoteSpec::from_params(&self.params)?;
                Err(Error::FailedPrecondition(format!(
                    "remote environment `{}` is stepped by the games that attach to prrd, not built here",
                    r.name
                )))
            }
            other => Err(Error::UnknownEnvironment(other.to_string())),
        }
    }

    /// Whether games outside the process step this environment ([`remote`]).
    pub fn is_remote(&self) -> bool {
        self.id == remote::ID
    }

    /// The observation size and action space, checking every parameter: a built-in
    /// environment's, or those a remote spec names (refused when it does not name both).
    pub fn spaces(&self) -> Result<(usize, ActionSpace)> {
        if self.is_remote() {
            return remote::RemoteSpec::from_params(&self.params)?.spaces();
        }
        let env = self.make()?;
        Ok((env.observation_size(), env.action_space()))
    }
}

/// The longest episode step limit (`max_steps`) a built-in environment accepts: an episode
/// budget counts finished episodes, so a run must not wait on one for ever.
pub const MAX_EPISODE_STEPS: usize = 100_000;

/// Refuses a `max_steps` outside 1..=[`MAX_EPISODE_STEPS`], naming it.
pub(crate) fn check_max_steps(max_steps: usize) -> Result<()> {
    if !(1..=MAX_EPISODE_STEPS).contains(&max_steps) {
        return Err(Error::param("max_steps", format!("must be in 1..={MAX_EPISODE_STEPS}, got {max_steps}")));
    }
    Ok(())
}

/// Parameters of a built-in environment whose only parameter is `max_steps`, the steps after
/// which an episode is truncated, 1..=[`MAX_EPISODE_STEPS`] (default `DEFAULT`): CartPole's
/// and Pendulum's `Config`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StepLimit<const DEFAULT: usize> {
    /// Steps after which an episode is truncated.
    pub max_steps: usize,
}

impl<const DEFAULT: usize> Default for StepLimit<DEFAULT> {
    fn default() -> Self {
        StepLimit { max_steps: DEFAULT }
    }
}

impl<const DEFAULT: usize> StepLimit<DEFAULT> {
    /// The parameter names `from_params` accepts.
    pub const PARAMS: &'static [&'static str] = &["max_steps"];

    /// From string parameters; rejects unknown names and bad values, naming the parameter.
    pub fn from_params(p: &BTreeMap<String, String>) -> Result<Self> {
        check_param_names(p, Self::PARAMS)?;
        let cfg = StepLimit { max_steps: parse_param(p, "max_steps")?.unwrap_or(DEFAULT) };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks that `max_steps` is in 1..=[`MAX_EPISODE_STEPS`].
    pub fn validate(&self) -> Result<()> {
        check_max_steps(self.max_steps)
    }
}

/// Reads an optional parameter, parsing it; unknown names are the caller's check.
pub fn parse_param<T: std::str::FromStr>(params: &BTreeMap<String, String>, name: &str) -> Result<Option<T>>
where
    T::Err: std::fmt::Display,
{
    params.get(name).map(|v| v.parse::<T>().map_err(|e| Error::param(name, format!("`{v}`: {e}")))).transpose()
}

/// Rejects parameter names outside `known`.
pub fn check_param_names(params: &BTreeMap<String, String>, known: &[&str]) -> Result<()> {
    match params.keys().find(|k| !known.contains(&k.as_str())) {
        Some(k) => Err(Error::param(k, format!("unknown parameter; known: {}", known.join(", ")))),
        None => Ok(()),
    }
}

/// Reads entry `i` of a snapshot as a count or coordinate: a whole number in 0..=2^53.
pub(crate) fn snapshot_count(state: &[f64], i: usize) -> Result<usize> {
    let v = state[i];
    if v.is_finite() && v >= 0.0 && v.fract() == 0.0 && v <= 9_007_199_254_740_992.0 {
        Ok(v as usize)
    } else {
        Err(Error::InvalidInput {
            field: "state".into(),
            reason: format!("entry {i} ({v}) is not a whole number >= 0"),
        })
    }
}

/// Rejects a snapshot whose length is not `expected`, naming the environment.
pub(crate) fn check_snapshot_len(env: &str, state: &[f64], expected: usize) -> Result<()> {
    if state.len() == expected {
        Ok(())
    } else {
        Err(Error::InvalidInput {
            field: "state".into(),
            reason: format!("a {env} state has {expected} numbers, got {}", state.len()),
        })
    }
}

/// Test helper: `n` steps with actions drawn by `action` from `r`, resetting after every episode;
/// the reward of every step, then the observation (and the reset's observation after an episode).
#[cfg(test)]
pub(crate) fn random_walk(
    e: &mut dyn Environment,
    r: &mut Rng,
    obs: &mut [f32],
    n: usize,
    mut action: impl FnMut(&mut Rng) -> Action,
) -> Vec<f32> {
    let mut trace = Vec::new();
    for _ in 0..n {
        let a = action(r);
        let s = e.step(&a, r, obs);
        trace.push(s.reward);
        trace.extend_from_slice(obs);
        if s.terminated || s.truncated {
            e.reset(r, obs);
            trace.extend_from_slice(obs);
        }
    }
    trace
}
