//! PPO's hyperparameters and budgets.
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::mlp::Activation;
use crate::space::ActionSpace;

/// PPO hyperparameters. Defaults follow CleanRL's `ppo.py` where it has one, except the learning
/// rates ([`learning_rate`](Self::learning_rate), [`weight_lr_scale`](Self::weight_lr_scale)) and
/// the passes over each rollout ([`epochs`](Self::epochs)): chosen so that PRR's policies play
/// well greedily (README, "Greedy play").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Environments stepped in lock-step, 1..=[`MAX_NUM_ENVS`] (default 8).
    pub num_envs: usize,
    /// Steps per environment per rollout, 1..=[`MAX_NUM_STEPS`] (default 128); `num_envs *
    /// num_steps`, the rows of a rollout, at most [`MAX_ROLLOUT_ROWS`].
    pub num_steps: usize,
    /// Discount factor, in [0, 1] (default 0.99).
    pub gamma: f64,
    /// GAE lambda, in [0, 1] (default 0.95).
    pub gae_lambda: f64,
    /// Surrogate clipping coefficient, in [0, 10] (default 0.2).
    pub clip: f64,
    /// Clip the value loss around the old values as CleanRL does (default true).
    pub clip_value_loss: bool,
    /// Entropy bonus coefficient at the start of a run, in [0, 10] (default 0.01).
    pub entropy_coef: f64,
    /// Fraction of the budget over which the entropy coefficient falls linearly from
    /// `entropy_coef` to 0, staying 0 for the rest of the run, in [0, 1] (default 0.5); 0 keeps
    /// the coefficient constant (no annealing). The bonus keeps exploration up early; without it
    /// at the end the policy turns nearly deterministic, so that its most likely action (greedy
    /// play, `GetAction` with `greedy`) plays as well as sampling from it. Left out of the JSON
    /// when 0, so that a constant coefficient has the digest it had before this field existed
    /// (checkpoints of such runs still resume; a run with another schedule is another run); read
    /// as 0 when missing, so that the JSON form reads back as it was written.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub entropy_anneal: f64,
    /// Value loss coefficient, in [0, 100] (default 0.5).
    pub value_coef: f64,
    /// Adam learning rate, in (0, 1] (default 2e-3, [`DEFAULT_LEARNING_RATE`]; CleanRL's
    /// 2.5e-4, [`CLEANRL_LEARNING_RATE`], is what the CartPole benchmark keeps).
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0 over the budget (default true).
    pub anneal_lr: bool,
    /// Learning-rate multiplier for the weight vector `w`, in [0, 100] (default 0.25,
    /// [`DEFAULT_WEIGHT_LR_SCALE`]; 1.0 in [`continuous`](Self::continuous)).
    pub weight_lr_scale: f64,
    /// Passes over each rollout, 1..=[`MAX_EPOCHS`] (default 10, [`DEFAULT_EPOCHS`]; CleanRL's
    /// `ppo.py` 4).
    pub epochs: usize,
    /// Minibatches per pass, 1..=[`MAX_MINIBATCHES`] and at most the rows of a rollout
    /// (default 4).
    pub minibatches: usize,
    /// Global gradient-norm clip, in [0, 1000] (default 0.5).
    pub max_grad_norm: f64,
    /// Normalise advantages per minibatch (default true).
    pub normalize_advantages: bool,
    /// Hidden layer sizes of new modules and of the critic: 1..=[`MAX_HIDDEN_LAYERS`] layers of
    /// 1..=[`MAX_HIDDEN_SIZE`] units (default [64, 64]).
    pub hidden: Vec<usize>,
    /// Nonlinearity of new modules and of the critic (default tanh).
    pub activation: Activation,
    /// Initial log-std of a new continuous task, in [-20, 2] (default 0).
    pub init_log_std: f32,
    /// Floor of the trained module's weight after each projection, in [0, 1] (default 0.01). The new
    /// module's weight starts at 0 (Algorithm 1), but a weight held at exactly 0 passes no
    /// gradient to the module, so the residual could never start to learn; 0 disables the floor.
    pub min_trained_weight: f32,
    /// Normalise observations with running statistics for the trained module and the critic
    /// (Gymnasium's `NormalizeObservation`, clip 10); the trained module keeps them, frozen, as
    /// its input normalisation ([`InputNorm`](crate::mlp::InputNorm)). Unset (the default): on
    /// for continuous action spaces (as CleanRL's `ppo_continuous_action`), off for discrete
    /// ones (as CleanRL's `ppo.py`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub normalize_observations: Option<bool>,
    /// Divide rewards by the running standard deviation of each environment's discounted
    /// return, then clip them to [-10, 10] (Gymnasium's `NormalizeReward`, CleanRL's clip);
    /// training only, the returns reported are the environment's. Unset (the default): on for
    /// continuous action spaces, off for discrete ones.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scale_rewards: Option<bool>,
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
            entropy_anneal: 0.5,
            value_coef: 0.5,
            learning_rate: DEFAULT_LEARNING_RATE,
            anneal_lr: true,
            weight_lr_scale: DEFAULT_WEIGHT_LR_SCALE,
            epochs: DEFAULT_EPOCHS,
            minibatches: 4,
            max_grad_norm: 0.5,
            normalize_advantages: true,
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            init_log_std: 0.0,
            min_trained_weight: 0.01,
            normalize_observations: None,
            scale_rewards: None,
        }
    }
}

/// The default learning rate, 8x CleanRL's, with [`DEFAULT_EPOCHS`] passes over each rollout.
/// Why: a game asks for the most likely action (greedy play, `GetAction` with `greedy`), and
/// that action must play as well as sampling. The entropy bonus anneals to 0 by half of a run
/// ([`entropy_anneal`](PpoConfig::entropy_anneal)), but with CleanRL's 2.5e-4 and 4 epochs the
/// policy is still under-fitted where the reward is sparse: on FetchTheKey's grid it circles the
/// key room and passes by a key it sees, which sampling escapes and argmax does not. Measured on
/// the acquisition (Algorithm 2, the paper's budgets, 8 seeds; README, "Greedy play"): key1
/// greedy 4.26 +- 3.46 at 1e-3 and 4 epochs (the defaults before), 7.33 +- 1.55 at 2e-3,
/// 8.10 +- 1.06 at 10 epochs, 8.98 +- 0.85 at both (sampled 9.78 +- 0.26).
pub const DEFAULT_LEARNING_RATE: f64 = 2e-3;

/// The default passes over each rollout ([`PpoConfig::epochs`]): 10, CleanRL's MuJoCo value
/// (its `ppo.py` has 4); why, with the measurements: [`DEFAULT_LEARNING_RATE`].
pub const DEFAULT_EPOCHS: usize = 10;

/// CleanRL's `ppo.py` learning rate (the CartPole benchmark's, [`crate::bench::cleanrl_cartpole`]).
pub const CLEANRL_LEARNING_RATE: f64 = 2.5e-4;

/// The default [`weight_lr_scale`](PpoConfig::weight_lr_scale): `w` learns at a quarter of the
/// module's rate. Why: at 1e-3 for both, a residual transfer's weight vector collapsed onto the
/// new residual ([0, 0, 0.03-0.05, 0.95-0.98], README), so the base modules were no longer
/// reused; at a quarter it kept them (`w_hat` about [0.5, 0, 0.1, 0.4]) and played as well.
pub const DEFAULT_WEIGHT_LR_SCALE: f64 = 0.25;

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

/// The most environments a run steps ([`PpoConfig::num_envs`]): stepping is serial on one core.
pub const MAX_NUM_ENVS: usize = 1024;
/// The most steps per environment in a rollout ([`PpoConfig::num_steps`]).
pub const MAX_NUM_STEPS: usize = 8192;
/// The most rows of a rollout (`num_envs * num_steps`): 2^18, about 100 MB of sample table and
/// shuffled copy for FetchTheKey with a few modules (see [`PpoConfig::memory_estimate_bytes`]).
pub const MAX_ROLLOUT_ROWS: usize = 1 << 18;
/// The most passes over a rollout ([`PpoConfig::epochs`]).
pub const MAX_EPOCHS: usize = 64;
/// The most minibatches per pass ([`PpoConfig::minibatches`]).
pub const MAX_MINIBATCHES: usize = 4096;
/// The most hidden layers of a new module or the critic ([`PpoConfig::hidden`]).
pub const MAX_HIDDEN_LAYERS: usize = 8;
/// The widest hidden layer ([`PpoConfig::hidden`]): 2048 x 2048 is 16 MB of f32 per layer, and
/// a run holds about seven copies of what it trains.
pub const MAX_HIDDEN_SIZE: usize = 2048;

/// The most memory one run may need by [`PpoConfig::memory_estimate_bytes`]: 8 GiB, a third
/// of the machine, so that a second job and the server still fit. Each limit above allows more
/// on its own (e.g. one minibatch of 2^18 rows through eight 2048-wide layers).
pub const MAX_RUN_BYTES: u64 = 8 << 30;

/// Bytes of one f32.
const F32: u64 = 4;

impl PpoConfig {
    /// The fields that are left out of the JSON form while unset (so that the hyperparameters
    /// of runs from before they existed, and their checkpoints' fingerprints, stay the same).
    pub const UNSET_FIELDS: [&'static str; 2] = ["normalize_observations", "scale_rewards"];

    /// The defaults for continuous action spaces: CleanRL's `ppo_continuous_action` (its
    /// MuJoCo defaults: rollouts of 2048 rows, 32 minibatches, 10 epochs, learning rate 3e-4
    /// annealed, gamma 0.99, GAE lambda 0.95, no entropy bonus, log-std starting at 0), the
    /// 2048 rows as 8 environments x 256 steps; observations normalised and rewards scaled; the
    /// weight vector at the module's learning rate (the discrete default's quarter was measured
    /// on FetchTheKey only).
    /// [`default`](Self::default) is CleanRL's `ppo.py` (discrete) with our learning rates: on
    /// Pendulum CleanRL's discrete shape does not learn (README, "Continuous actions").
    pub fn continuous() -> Self {
        PpoConfig {
            num_steps: 256,
            learning_rate: 3e-4,
            weight_lr_scale: 1.0,
            minibatches: 32,
            epochs: 10,
            entropy_coef: 0.0,
            ..PpoConfig::default()
        }
    }

    /// The defaults for `space`: [`continuous`](Self::continuous) or [`default`](Self::default).
    pub fn defaults_for(space: ActionSpace) -> Self {
        match space {
            ActionSpace::Continuous { .. } => Self::continuous(),
            ActionSpace::Discrete { .. } => Self::default(),
        }
    }

    /// The defaults of earlier releases for `space`, newest first, each different from
    /// [`defaults_for`](Self::defaults_for): what a run that did not store its resolved
    /// hyperparameters may have started from. Discrete: learning rate 1e-3 with 4 epochs; then
    /// CleanRL's learning rate with `w` at the module's rate, with the entropy schedule, then
    /// without it (a constant bonus); continuous:
    /// without the entropy schedule (whose field then was not in the JSON either).
    pub fn earlier_defaults_for(space: ActionSpace) -> Vec<Self> {
        let today = Self::defaults_for(space);
        let mut earlier = match space {
            ActionSpace::Continuous { .. } => vec![],
            ActionSpace::Discrete { .. } => {
                let before = PpoConfig { learning_rate: 1e-3, epochs: 4, ..today.clone() };
                let cleanrl =
                    PpoConfig { learning_rate: CLEANRL_LEARNING_RATE, weight_lr_scale: 1.0, ..before.clone() };
                vec![before, cleanrl]
            }
        };
        let constant_bonus = PpoConfig { entropy_anneal: 0.0, ..earlier.last().unwrap_or(&today).clone() };
        earlier.push(constant_bonus);
        earlier
    }

    /// Whether a run on `space` normalises observations ([`normalize_observations`](Self::normalize_observations)).
    pub fn normalizes_observations(&self, space: ActionSpace) -> bool {
        self.normalize_observations.unwrap_or(matches!(space, ActionSpace::Continuous { .. }))
    }

    /// Whether a run on `space` scales rewards ([`scale_rewards`](Self::scale_rewards)).
    pub fn scales_rewards(&self, space: ActionSpace) -> bool {
        self.scale_rewards.unwrap_or(matches!(space, ActionSpace::Continuous { .. }))
    }

    /// Rejects values that cannot train, that diverge at once, or that size an allocation or a
    /// loop beyond the limits above, naming the field and the limit.
    pub fn validate(&self) -> Result<()> {
        let counts = [
            ("num_envs", self.num_envs, MAX_NUM_ENVS),
            ("num_steps", self.num_steps, MAX_NUM_STEPS),
            ("epochs", self.epochs, MAX_EPOCHS),
            ("minibatches", self.minibatches, MAX_MINIBATCHES),
            ("hidden", self.hidden.len(), MAX_HIDDEN_LAYERS),
        ];
        for (name, v, max) in counts {
            if v == 0 {
                return Err(Error::param(name, "must be at least 1"));
            }
            if v > max {
                return Err(Error::param(name, format!("must be at most {max}, got {v}")));
            }
        }
        if let Some(&size) = self.hidden.iter().find(|&&h| h == 0 || h > MAX_HIDDEN_SIZE) {
            return Err(Error::param("hidden", format!("layer sizes must be in 1..={MAX_HIDDEN_SIZE}, got {size}")));
        }
        // Both factors are bounded above, so the product cannot overflow.
        let rows = self.num_envs * self.num_steps;
        if rows > MAX_ROLLOUT_ROWS {
            let reason =
                format!("num_envs * num_steps (rows of a rollout) must be at most {MAX_ROLLOUT_ROWS}, got {rows}");
            return Err(Error::param("num_steps", reason));
        }
        if self.minibatches > rows {
            return Err(Error::param("minibatches", "more minibatches than samples per rollout"));
        }
        let ranges = [
            ("gamma", self.gamma, 0.0, 1.0),
            ("gae_lambda", self.gae_lambda, 0.0, 1.0),
            ("clip", self.clip, 0.0, 10.0),
            ("entropy_coef", self.entropy_coef, 0.0, 10.0),
            ("entropy_anneal", self.entropy_anneal, 0.0, 1.0),
            ("value_coef", self.value_coef, 0.0, 100.0),
            ("max_grad_norm", self.max_grad_norm, 0.0, 1000.0),
            ("weight_lr_scale", self.weight_lr_scale, 0.0, 100.0),
            ("min_trained_weight", f64::from(self.min_trained_weight), 0.0, 1.0),
            ("init_log_std", f64::from(self.init_log_std), -20.0, 2.0),
        ];
        for (name, v, lo, hi) in ranges {
            // Also refuses NaN, which no range contains.
            if !(lo..=hi).contains(&v) {
                return Err(Error::param(name, format!("must be in [{lo}, {hi}], got {v}")));
            }
        }
        if !(self.learning_rate > 0.0 && self.learning_rate <= 1.0) {
            return Err(Error::param("learning_rate", format!("must be in (0, 1], got {}", self.learning_rate)));
        }
        Ok(())
    }

    /// An estimate of a run's peak memory in bytes, from these hyperparameters, the
    /// environment's `observation_size` and `action_width` (a module's output size) and the
    /// stack's `modules` (the trained one included; the others frozen, all taken as `hidden`
    /// wide). With `R = num_envs * num_steps` rows and `C = observation_size + (modules - 1)
    /// action_width + action_width + 4` numbers per row (observation, cached frozen outputs,
    /// action, old log-prob, old value, advantage, return), it adds, in f32s unless said:
    /// the rollout buffer, `R (C - 2)` plus an i64 action per row; advantages and returns, `2 R`;
    /// the sample table twice, `2 R C` (the host table and its tensor while it is built, then the
    /// tensor and one epoch's shuffled copy), and the shuffle's indices, two i64 per row; one
    /// minibatch's autograd graph, `(R / minibatches) (4 H + (modules + 4) action_width + 16 +
    /// 4 W)` with `H` the sum and `W` the largest of `hidden` (each layer's input and activation
    /// saved for the module and the critic, the combined output and the loss terms, and the
    /// backward pass's widest gradients); the trained numbers (critic, module, log-std) fourteen
    /// times (variable, gradient, Adam's two moments, the host copy, the rollouts' plain copy
    /// and the initial vector; a checkpoint's copy of the vector and the moments, and its
    /// encoding, about four more: see [`Checkpoint::to_bytes`](super::Checkpoint::to_bytes))
    /// and each frozen module once; and the rollout's per-step room.
    ///
    /// What a run keeps of its past does not grow with the budget: the last 100 episodes and
    /// two curves of at most [`MAX_CURVE_POINTS`](super::MAX_CURVE_POINTS) points (under
    /// 100 kB), in the run and in each checkpoint.
    pub fn memory_estimate_bytes(&self, observation_size: usize, action_width: usize, modules: usize) -> u64 {
        let n = |x: usize| x as u64;
        let (o, a, k) = (n(observation_size), n(action_width), n(modules.max(1)));
        let rows = n(self.num_envs).saturating_mul(n(self.num_steps));
        let cols = o.saturating_add((k - 1).saturating_mul(a)).saturating_add(a).saturating_add(4);
        let mlp = |out: u64| {
            let sizes: Vec<u64> = [o].into_iter().chain(self.hidden.iter().map(|&h| n(h))).chain([out]).collect();
            sizes.windows(2).fold(0u64, |acc, w| acc.saturating_add(w[0].saturating_mul(w[1]).saturating_add(w[1])))
        };
        let (module, critic) = (mlp(a), mlp(1));
        let theta = critic.saturating_add(module).saturating_add(a);
        let buffer = rows.saturating_mul(cols - 2).saturating_mul(F32).saturating_add(rows.saturating_mul(8));
        let advantages = rows.saturating_mul(2 * F32);
        let table = rows.saturating_mul(cols).saturating_mul(2 * F32).saturating_add(rows.saturating_mul(16));
        let hidden: u64 = self.hidden.iter().map(|&h| n(h)).sum();
        let widest = self.hidden.iter().map(|&h| n(h)).max().unwrap_or(0);
        let minibatch_rows = rows.div_ceil(n(self.minibatches.max(1)));
        let per_row = [hidden.saturating_mul(4), k.saturating_add(4).saturating_mul(a), 16, widest.saturating_mul(4)];
        let graph = minibatch_rows.saturating_mul(per_row.into_iter().fold(0, u64::saturating_add)).saturating_mul(F32);
        let parameters = theta.saturating_mul(14).saturating_add((k - 1).saturating_mul(module)).saturating_mul(F32);
        let step_room = [k.saturating_mul(a), a, widest.saturating_mul(2), o.saturating_mul(3)];
        let step =
            n(self.num_envs).saturating_mul(step_room.into_iter().fold(0, u64::saturating_add)).saturating_mul(F32);
        [buffer, advantages, table, graph, parameters, step].into_iter().fold(0u64, u64::saturating_add)
    }
}

impl PpoConfig {
    /// The entropy coefficient when `fraction` (in [0, 1]) of the budget is used: `entropy_coef`
    /// times `1 - fraction / entropy_anneal`, at least 0; `entropy_coef` throughout when
    /// `entropy_anneal` is 0.
    pub fn entropy_coef_at(&self, fraction: f64) -> f64 {
        if self.entropy_anneal > 0.0 {
            self.entropy_coef * (1.0 - fraction / self.entropy_anneal).max(0.0)
        } else {
            self.entropy_coef
        }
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

    /// Most episodes a run of it records: the budget's for an episode budget (the episodes beyond
    /// it that finish in the same step are not counted), none for a step budget.
    pub(crate) fn episode_cap(self) -> u64 {
        match self {
            Budget::Episodes(x) => x,
            Budget::Steps(_) => u64::MAX,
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The field `cfg` is refused on, and the reason.
    fn refused(cfg: &PpoConfig) -> (String, String) {
        match cfg.validate() {
            Err(Error::InvalidParameter { name, reason }) => (name, reason),
            other => panic!("{cfg:?}: {other:?}"),
        }
    }

    #[test]
    fn defaults_and_the_limits_themselves_pass() {
        PpoConfig::default().validate().unwrap();
        PpoConfig::continuous().validate().unwrap();
        crate::bench::cleanrl_cartpole().validate().unwrap();
        let edge = PpoConfig {
            num_envs: MAX_NUM_ENVS,
            num_steps: MAX_ROLLOUT_ROWS / MAX_NUM_ENVS,
            epochs: MAX_EPOCHS,
            minibatches: MAX_MINIBATCHES,
            hidden: vec![MAX_HIDDEN_SIZE; MAX_HIDDEN_LAYERS],
            learning_rate: 1.0,
            clip: 10.0,
            entropy_coef: 10.0,
            value_coef: 100.0,
            max_grad_norm: 1000.0,
            weight_lr_scale: 100.0,
            init_log_std: -20.0,
            ..PpoConfig::default()
        };
        edge.validate().unwrap();
        PpoConfig { num_envs: 1, num_steps: MAX_NUM_STEPS, init_log_std: 2.0, ..PpoConfig::default() }
            .validate()
            .unwrap();
    }

    #[test]
    fn values_beyond_the_limits_are_refused_with_field_and_limit() {
        let d = PpoConfig::default;
        let cases = [
            (PpoConfig { num_envs: MAX_NUM_ENVS + 1, ..d() }, "num_envs", "1024"),
            (PpoConfig { num_envs: usize::MAX, num_steps: usize::MAX, ..d() }, "num_envs", "1024"),
            (PpoConfig { num_steps: MAX_NUM_STEPS + 1, ..d() }, "num_steps", "8192"),
            (PpoConfig { num_envs: 1024, num_steps: 1024, ..d() }, "num_steps", "262144"),
            (PpoConfig { epochs: MAX_EPOCHS + 1, ..d() }, "epochs", "64"),
            (PpoConfig { minibatches: MAX_MINIBATCHES + 1, ..d() }, "minibatches", "4096"),
            (PpoConfig { hidden: vec![8; MAX_HIDDEN_LAYERS + 1], ..d() }, "hidden", "8"),
            (PpoConfig { hidden: vec![64, MAX_HIDDEN_SIZE + 1], ..d() }, "hidden", "2048"),
            (PpoConfig { hidden: vec![], ..d() }, "hidden", "at least 1"),
            (PpoConfig { learning_rate: 1.5, ..d() }, "learning_rate", "(0, 1]"),
            (PpoConfig { learning_rate: f64::NAN, ..d() }, "learning_rate", "(0, 1]"),
            (PpoConfig { weight_lr_scale: 1e3, ..d() }, "weight_lr_scale", "100"),
            (PpoConfig { entropy_coef: 11.0, ..d() }, "entropy_coef", "10"),
            (PpoConfig { entropy_anneal: 1.5, ..d() }, "entropy_anneal", "[0, 1]"),
            (PpoConfig { entropy_anneal: f64::NAN, ..d() }, "entropy_anneal", "[0, 1]"),
            (PpoConfig { value_coef: 1e3, ..d() }, "value_coef", "100"),
            (PpoConfig { clip: f64::INFINITY, ..d() }, "clip", "10"),
            (PpoConfig { max_grad_norm: 1e9, ..d() }, "max_grad_norm", "1000"),
            (PpoConfig { init_log_std: -21.0, ..d() }, "init_log_std", "-20"),
            (PpoConfig { init_log_std: 2.5, ..d() }, "init_log_std", "2]"),
            (PpoConfig { min_trained_weight: f32::NAN, ..d() }, "min_trained_weight", "[0, 1]"),
        ];
        for (cfg, field, limit) in cases {
            let (name, reason) = refused(&cfg);
            assert_eq!(name, field, "{reason}");
            assert!(reason.contains(limit), "{field}: `{reason}` does not name {limit}");
        }
    }

    #[test]
    fn entropy_coefficient_falls_to_zero_over_its_fraction_of_the_budget() {
        let c = PpoConfig { entropy_coef: 0.02, entropy_anneal: 0.5, ..PpoConfig::default() };
        assert_eq!(c.entropy_coef_at(0.0), 0.02);
        assert!((c.entropy_coef_at(0.25) - 0.01).abs() < 1e-12);
        assert_eq!(c.entropy_coef_at(0.5), 0.0);
        assert_eq!(c.entropy_coef_at(1.0), 0.0, "stays 0 after its fraction");
        let whole = PpoConfig { entropy_anneal: 1.0, ..c.clone() };
        assert!((whole.entropy_coef_at(0.5) - 0.01).abs() < 1e-12);
        assert_eq!(whole.entropy_coef_at(1.0), 0.0);
        let constant = PpoConfig { entropy_anneal: 0.0, ..c };
        assert_eq!(constant.entropy_coef_at(0.0), 0.02);
        assert_eq!(constant.entropy_coef_at(1.0), 0.02, "0 disables the schedule");
        assert_eq!(PpoConfig::default().entropy_anneal, 0.5);
    }

    #[test]
    fn earlier_defaults_differ_from_todays_and_read_back_as_written() {
        let discrete = ActionSpace::Discrete { n: 4 };
        for space in [discrete, ActionSpace::Continuous { dim: 1 }] {
            let today = PpoConfig::defaults_for(space);
            let earlier = PpoConfig::earlier_defaults_for(space);
            assert!(!earlier.is_empty());
            for e in &earlier {
                assert_ne!(e, &today);
                e.validate().unwrap();
                let back: PpoConfig = serde_json::from_value(serde_json::to_value(e).unwrap()).unwrap();
                assert_eq!(&back, e, "the JSON form reads back as written");
            }
        }
        // The release before: 1e-3 and 4 epochs; before it CleanRL's learning rate, `w` at the
        // module's; before that, a constant entropy bonus.
        let d = PpoConfig::earlier_defaults_for(discrete);
        assert_eq!((d[0].learning_rate, d[0].epochs, d[0].weight_lr_scale), (1e-3, 4, 0.25));
        assert_eq!((d[1].learning_rate, d[1].weight_lr_scale, d[1].entropy_anneal, d[1].epochs), (2.5e-4, 1.0, 0.5, 4));
        assert_eq!((d[2].learning_rate, d[2].entropy_anneal), (2.5e-4, 0.0));
        let today = PpoConfig::default();
        assert_eq!((today.learning_rate, today.weight_lr_scale), (DEFAULT_LEARNING_RATE, DEFAULT_WEIGHT_LR_SCALE));
    }

    #[test]
    fn memory_estimate_grows_with_the_rollout_and_the_default_is_small() {
        // FetchTheKey: 27 observation numbers, 4 logits; a stack of 4 modules.
        let d = PpoConfig::default();
        let default = d.memory_estimate_bytes(27, 4, 4);
        assert!(default < 8 << 20, "{default} bytes for the defaults");
        let more_envs = PpoConfig { num_envs: 64, ..d.clone() }.memory_estimate_bytes(27, 4, 4);
        let more_steps = PpoConfig { num_envs: 64, num_steps: 1024, ..d.clone() }.memory_estimate_bytes(27, 4, 4);
        assert!(default < more_envs && more_envs < more_steps);
        // The rows dominate: 8 times the rows (8192 -> 65536) is more than 5 times the memory.
        assert!(more_steps > 5 * more_envs && more_envs > 5 * default, "{default} -> {more_envs} -> {more_steps}");
        // The sample table alone, twice 4 bytes per number of a row, is a lower bound.
        let rows = (64 * 1024) as u64;
        assert!(more_steps > 2 * 4 * rows * (27 + 3 * 4 + 4 + 4));
        // Wider modules and more of them cost more; nothing overflows.
        assert!(PpoConfig { hidden: vec![512, 512], ..d.clone() }.memory_estimate_bytes(27, 4, 4) > default);
        assert!(d.memory_estimate_bytes(27, 4, 8) > default);
        assert_eq!(d.memory_estimate_bytes(usize::MAX, usize::MAX, usize::MAX), u64::MAX);
        // The largest rollout with FetchTheKey's sizes stays below the run limit; the widest
        // layers in one minibatch of it do not.
        let big = PpoConfig { num_envs: 1024, num_steps: 256, ..d.clone() };
        assert!(big.memory_estimate_bytes(27, 4, 8) < MAX_RUN_BYTES);
        let huge = PpoConfig { minibatches: 1, hidden: vec![MAX_HIDDEN_SIZE; MAX_HIDDEN_LAYERS], ..big };
        huge.validate().unwrap();
        assert!(huge.memory_estimate_bytes(27, 4, 8) > MAX_RUN_BYTES);
    }
}
