//! PPO's hyperparameters and budgets.
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::mlp::Activation;

/// PPO hyperparameters. Defaults follow CleanRL's `ppo.py` where it has one.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Environments stepped in lock-step (default 8).
    pub num_envs: usize,
    /// Steps per environment per rollout (default 128).
    pub num_steps: usize,
    /// Discount factor (default 0.99).
    pub gamma: f64,
    /// GAE lambda (default 0.95).
    pub gae_lambda: f64,
    /// Surrogate clipping coefficient (default 0.2).
    pub clip: f64,
    /// Clip the value loss around the old values as CleanRL does (default true).
    pub clip_value_loss: bool,
    /// Entropy bonus coefficient (default 0.01).
    pub entropy_coef: f64,
    /// Value loss coefficient (default 0.5).
    pub value_coef: f64,
    /// Adam learning rate (default 2.5e-4).
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0 over the budget (default true).
    pub anneal_lr: bool,
    /// Learning-rate multiplier for the weight vector `w` (default 1.0).
    pub weight_lr_scale: f64,
    /// Passes over each rollout (default 4).
    pub epochs: usize,
    /// Minibatches per pass (default 4).
    pub minibatches: usize,
    /// Global gradient-norm clip (default 0.5).
    pub max_grad_norm: f64,
    /// Normalise advantages per minibatch (default true).
    pub normalize_advantages: bool,
    /// Hidden layer sizes of new modules and of the critic (default [64, 64]).
    pub hidden: Vec<usize>,
    /// Nonlinearity of new modules and of the critic (default tanh).
    pub activation: Activation,
    /// Initial log-std of a new continuous task (default 0).
    pub init_log_std: f32,
    /// Floor of the trained module's weight after each projection (default 0.01). The new
    /// module's weight starts at 0 (Algorithm 1), but a weight held at exactly 0 passes no
    /// gradient to the module, so the residual could never start to learn; 0 disables the floor.
    pub min_trained_weight: f32,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            num_envs: 8,
            num_steps: 128,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            clip_value_loss: true,
            entropy_coef: 0.01,
            value_coef: 0.5,
            learning_rate: 2.5e-4,
            anneal_lr: true,
            weight_lr_scale: 1.0,
            epochs: 4,
            minibatches: 4,
            max_grad_norm: 0.5,
            normalize_advantages: true,
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            init_log_std: 0.0,
            min_trained_weight: 0.01,
        }
    }
}

impl PpoConfig {
    /// Rejects values that cannot train, naming the field.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("num_envs", self.num_envs),
            ("num_steps", self.num_steps),
            ("epochs", self.epochs),
            ("minibatches", self.minibatches),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(Error::param(name, "must be at least 1"));
            }
        }
        if self.minibatches > self.num_envs * self.num_steps {
            return Err(Error::param("minibatches", "more minibatches than samples per rollout"));
        }
        let unit = [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)];
        for (name, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::param(name, "must be in [0, 1]"));
            }
        }
        let nonneg = [
            ("clip", self.clip),
            ("entropy_coef", self.entropy_coef),
            ("value_coef", self.value_coef),
            ("max_grad_norm", self.max_grad_norm),
            ("weight_lr_scale", self.weight_lr_scale),
        ];
        for (name, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::param(name, "must be a finite number >= 0"));
            }
        }
        if !(0.0..=1.0).contains(&self.min_trained_weight) {
            return Err(Error::param("min_trained_weight", "must be in [0, 1]"));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(Error::param("learning_rate", "must be > 0"));
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(Error::param("hidden", "needs at least one layer, all sizes >= 1"));
        }
        Ok(())
    }
}

/// When training stops.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Budget {
    /// After this many finished episodes (over all environments).
    Episodes(u64),
    /// After this many environment steps.
    Steps(u64),
}

impl Budget {
    /// Whether a run with `episodes` finished episodes and `steps` steps has used it up.
    pub(crate) fn reached(self, episodes: u64, steps: u64) -> bool {
        match self {
            Budget::Episodes(x) => episodes >= x,
            Budget::Steps(x) => steps >= x,
        }
    }

    /// The fraction of it used, in [0, 1].
    pub(crate) fn fraction(self, episodes: u64, steps: u64) -> f64 {
        let (done, total) = match self {
            Budget::Episodes(x) => (episodes, x),
            Budget::Steps(x) => (steps, x),
        };
        (done as f64 / total.max(1) as f64).min(1.0)
    }
}
