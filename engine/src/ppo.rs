//! PPO (Schulman et al. 2017) for a PRR stack: clipped surrogate, GAE, value loss, entropy
//! bonus, advantage normalisation, Adam with gradient-norm clipping, minibatches and epochs, and
//! N environments stepped in lock-step with one batched forward pass.
//!
//! What is trained: at most one module (always the last in module order), the weight vector `w`
//! (optionally), a per-task log-std for continuous actions, and a separate critic. Every other
//! module is frozen: it lives only as a plain [`Mlp`], never enters the `tch` variable store, and
//! its outputs are computed once per sample during the rollout and cached in the buffer.
//!
//! A run can hand out a [`Checkpoint`] after any update (see [`Hooks`]); a run resumed from it
//! gives bit for bit the [`Outcome`] of the uninterrupted run, so training survives restarts.
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use rand::seq::SliceRandom;
use rand::{Rng as _, SeedableRng};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{Kind, Tensor};

use crate::env::{EnvSpec, Environment, Rng};
use crate::error::{Error, Result};
use crate::mlp::{Activation, Mlp, Scratch};
use crate::space::{Action, ActionSpace};
use crate::stack::{Distribution, combine, normalise, project};
use crate::torch::{self, FlatBuilder, FlatMlp, gaussian_log_prob, to_vec};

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

/// A task that training samples from: its name and environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskEnv {
    /// The task's name.
    pub name: String,
    /// Its environment.
    pub env: EnvSpec,
}

/// Everything one PPO run needs.
#[derive(Clone, Debug)]
pub struct Setup {
    /// Frozen modules, in module order (they come first).
    pub frozen: Vec<Mlp>,
    /// The trainable module's initial parameters (last in module order), or none (weights only).
    pub trainable: Option<Mlp>,
    /// Initial weight vector over frozen modules then the trainable one.
    pub weights: Vec<f32>,
    /// Whether `w` is learned.
    pub train_weights: bool,
    /// Initial log-std (continuous action spaces).
    pub log_std: Option<Vec<f32>>,
    /// The tasks of the mask; each episode samples one uniformly.
    pub tasks: Vec<TaskEnv>,
    /// When to stop.
    pub budget: Budget,
    /// Seed of every random choice (initialisation is the caller's).
    pub seed: u64,
    /// Hyperparameters.
    pub config: PpoConfig,
}

/// One finished episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Index into [`Setup::tasks`].
    pub task: usize,
    /// Undiscounted return (task-scaled rewards).
    pub ret: f32,
    /// Steps taken.
    pub length: u32,
}

/// A progress report, sent after every update.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Progress {
    /// Episodes finished so far.
    pub episodes: u64,
    /// Environment steps so far.
    pub steps: u64,
    /// Fraction of the budget done, in [0, 1].
    pub fraction: f64,
    /// Mean return of the last 100 episodes.
    pub recent_return: f32,
    /// The current normalised weight vector.
    pub weights: Vec<f32>,
    /// Last minibatch's surrogate loss.
    pub policy_loss: f32,
    /// Last minibatch's value loss.
    pub value_loss: f32,
    /// Last minibatch's entropy.
    pub entropy: f32,
    /// Environment steps per second so far (rollouts and updates together).
    pub steps_per_sec: f64,
}

/// What a run returns.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// The trained module, if one was trained.
    pub trainable: Option<Mlp>,
    /// The final (projected, not normalised) weight vector.
    pub weights: Vec<f32>,
    /// The final log-std (continuous action spaces).
    pub log_std: Option<Vec<f32>>,
    /// Every finished episode, in order of completion (exactly the budget for episode budgets).
    pub episodes: Vec<Episode>,
    /// (episodes finished, normalised weights) after every update.
    pub weight_history: Vec<(u64, Vec<f32>)>,
    /// Environment steps taken.
    pub steps: u64,
    /// The trained critic.
    pub critic: Mlp,
}

/// Callbacks into a running training, and where it starts from.
#[derive(Default)]
pub struct Hooks<'a> {
    /// Called after every update.
    pub progress: Option<&'a mut dyn FnMut(&Progress)>,
    /// Checked before every rollout: set it to stop with [`Error::Cancelled`].
    pub cancel: Option<&'a AtomicBool>,
    /// Called after an update once `checkpoint_every` has passed since the run started or since
    /// the last call (never after the last update: the run is then finished).
    pub checkpoint: Option<&'a mut dyn FnMut(&Checkpoint)>,
    /// How often `checkpoint` is called (`Duration::ZERO` = after every update).
    pub checkpoint_every: Duration,
    /// Continue from this checkpoint instead of starting fresh (it must come from a run with the
    /// same [`Setup`]; another is refused with [`Error::InvalidInput`]).
    pub resume: Option<Checkpoint>,
}

/// The checkpoint format this build writes and reads.
pub const CHECKPOINT_FORMAT: u32 = 1;

/// The first bytes of an encoded [`Checkpoint`]; then the format (u32, little-endian), the
/// SHA-256 of the rest, and the rest: the checkpoint as JSON.
const CHECKPOINT_MAGIC: &[u8; 8] = b"PRR-CKPT";

/// Everything a PPO run needs to continue exactly where it was after an update: resumed from it,
/// [`train`] gives bit for bit the [`Outcome`] of the uninterrupted run. It holds the trainable
/// parameters (the trained module, the critic, the log-std: one flat vector) and the weight
/// vector `w`, the Adam moments, every random number generator, each environment slot's task,
/// episode so far and environment state, the current observations, the episodes, the weight
/// history, the step count and the training time so far, and a fingerprint of the [`Setup`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Checkpoint {
    /// [`CHECKPOINT_FORMAT`] when written.
    format: u32,
    /// What the resuming setup must agree on.
    fingerprint: Fingerprint,
    /// The flat trainable vector (critic, trained module, log-std; see `FlatBuilder`).
    #[serde(with = "packed::f32s")]
    theta: Vec<f32>,
    /// The (projected, not normalised) weight vector `w`.
    #[serde(with = "packed::f32s")]
    weights: Vec<f32>,
    /// The optimiser's state.
    adam: AdamState,
    /// The generator of actions and minibatch shuffles.
    policy_rng: Rng,
    /// The environment slots, in order.
    slots: Vec<SlotState>,
    /// The current observation of every slot, `num_envs * observation size` numbers.
    #[serde(with = "packed::f32s")]
    obs: Vec<f32>,
    /// The finished episodes.
    #[serde(with = "packed::episodes")]
    episodes: Vec<Episode>,
    /// (episodes finished, normalised weights) after every update so far.
    #[serde(with = "packed::history")]
    weight_history: Vec<(u64, Vec<f32>)>,
    /// Environment steps so far.
    steps: u64,
    /// Training time so far (over every resumed part).
    elapsed: Duration,
}

impl Checkpoint {
    /// The encoded checkpoint: a magic number, the format version, a SHA-256 checksum and the
    /// checkpoint as JSON with every float vector packed as base64 of its little-endian bytes
    /// (about 0.4 MB for a FetchTheKey transfer with 64x64 modules after 7000 episodes).
    pub fn to_bytes(&self) -> Vec<u8> {
        // Serialising plain numbers, strings and sequences into JSON cannot fail.
        let json = serde_json::to_vec(self).expect("a checkpoint serialises to JSON");
        let mut out = Vec::with_capacity(CHECKPOINT_MAGIC.len() + 4 + 32 + json.len());
        out.extend_from_slice(CHECKPOINT_MAGIC);
        out.extend_from_slice(&self.format.to_le_bytes());
        out.extend_from_slice(&Sha256::digest(&json));
        out.extend_from_slice(&json);
        out
    }

    /// Decodes [`to_bytes`](Self::to_bytes); refuses anything else (other bytes, a truncated or
    /// corrupted checkpoint, another format version, inconsistent contents) with
    /// [`Error::InvalidInput`].
    pub fn from_bytes(bytes: &[u8]) -> Result<Checkpoint> {
        let head = CHECKPOINT_MAGIC.len();
        if bytes.len() < head + 4 + 32 || &bytes[..head] != CHECKPOINT_MAGIC {
            return Err(bad_checkpoint("not a PPO checkpoint"));
        }
        let format = u32::from_le_bytes([bytes[head], bytes[head + 1], bytes[head + 2], bytes[head + 3]]);
        if format != CHECKPOINT_FORMAT {
            return Err(bad_checkpoint(format!("format version {format}; this build reads {CHECKPOINT_FORMAT}")));
        }
        let (sum, json) = bytes[head + 4..].split_at(32);
        if Sha256::digest(json).as_slice() != sum {
            return Err(bad_checkpoint("checksum mismatch: the checkpoint is truncated or corrupted"));
        }
        let ck: Checkpoint = serde_json::from_slice(json).map_err(|e| bad_checkpoint(e.to_string()))?;
        ck.check()?;
        Ok(ck)
    }

    /// Episodes finished when it was taken.
    pub fn episodes(&self) -> u64 {
        self.episodes.len() as u64
    }

    /// Environment steps taken when it was taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Training time (rollouts and updates, over every resumed part) when it was taken.
    pub fn elapsed(&self) -> Duration {
        self.elapsed
    }

    /// The format version and that the parts agree with each other and with the fingerprint.
    fn check(&self) -> Result<()> {
        let f = &self.fingerprint;
        if self.format != CHECKPOINT_FORMAT {
            return Err(bad_checkpoint(format!(
                "format version {}; this build reads {CHECKPOINT_FORMAT}",
                self.format
            )));
        }
        let mut lengths = vec![
            ("theta", self.theta.len(), f.theta),
            ("weights", self.weights.len(), f.modules),
            ("slots", self.slots.len(), f.num_envs),
            ("obs", self.obs.len(), f.num_envs * f.observation_size),
            ("adam moments", self.adam.moments.len(), 1 + usize::from(f.learn_w)),
        ];
        for (k, m) in self.adam.moments.iter().enumerate() {
            let want = if k == 0 { f.theta } else { f.modules };
            lengths.push(("adam first moment", m.m.len(), want));
            lengths.push(("adam second moment", m.v.len(), want));
        }
        for s in &self.slots {
            lengths.push(("slot environments", s.envs.len(), f.tasks));
        }
        for (_, w) in &self.weight_history {
            lengths.push(("weight history entry", w.len(), f.modules));
        }
        if let Some((what, got, want)) = lengths.into_iter().find(|(_, got, want)| got != want) {
            return Err(bad_checkpoint(format!("{what}: {got} numbers where the fingerprint says {want}")));
        }
        if self.slots.iter().map(|s| s.task).chain(self.episodes.iter().map(|e| e.task)).any(|t| t >= f.tasks) {
            return Err(bad_checkpoint(format!("a task index beyond the {} tasks", f.tasks)));
        }
        Ok(())
    }

    /// Refuses a checkpoint of another setup, naming what differs.
    fn check_fits(&self, setup: &Fingerprint) -> Result<()> {
        self.check()?;
        let diffs = self.fingerprint.differences(setup);
        if !diffs.is_empty() {
            return Err(bad_checkpoint(format!("it is from another setup: {}", diffs.join("; "))));
        }
        if budget_reached(setup.budget, self.episodes(), self.steps) {
            return Err(bad_checkpoint("its run had already used up its budget"));
        }
        Ok(())
    }
}

fn bad_checkpoint(reason: impl Into<String>) -> Error {
    Error::InvalidInput { field: "checkpoint".into(), reason: reason.into() }
}

/// What a checkpoint and the setup that resumes it must agree on: the sizes, the budget, the
/// seed, and digests of the hyperparameters and of the initial parameters and tasks.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Fingerprint {
    /// Modules in the stack (frozen ones and the trained one).
    modules: usize,
    /// Frozen modules.
    frozen: usize,
    /// Whether a module is trained.
    trainable: bool,
    /// Length of the flat trainable vector.
    theta: usize,
    /// Whether `w` is learned.
    learn_w: bool,
    /// [`PpoConfig::num_envs`].
    num_envs: usize,
    /// [`PpoConfig::num_steps`].
    num_steps: usize,
    /// Tasks of the mask.
    tasks: usize,
    /// Length of an observation.
    observation_size: usize,
    /// Width of a module's output.
    action_size: usize,
    /// [`Setup::budget`].
    budget: Budget,
    /// [`Setup::seed`].
    seed: u64,
    /// SHA-256 (hex) of the hyperparameters as JSON.
    config: String,
    /// SHA-256 (hex) of the frozen modules, the initial trainable module, weights and log-std,
    /// `train_weights` and the tasks, as JSON.
    initial: String,
}

impl Fingerprint {
    fn of(setup: &Setup, theta: usize, learn_w: bool, observation_size: usize, action_size: usize) -> Self {
        let initial =
            (&setup.frozen, &setup.trainable, &setup.weights, &setup.log_std, setup.train_weights, &setup.tasks);
        Fingerprint {
            modules: setup.frozen.len() + usize::from(setup.trainable.is_some()),
            frozen: setup.frozen.len(),
            trainable: setup.trainable.is_some(),
            theta,
            learn_w,
            num_envs: setup.config.num_envs,
            num_steps: setup.config.num_steps,
            tasks: setup.tasks.len(),
            observation_size,
            action_size,
            budget: setup.budget,
            seed: setup.seed,
            config: digest(&setup.config),
            initial: digest(&initial),
        }
    }

    /// One line per field that differs (`name: checkpoint value vs setup value`).
    fn differences(&self, setup: &Fingerprint) -> Vec<String> {
        let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
            (serde_json::to_value(self), serde_json::to_value(setup))
        else {
            return vec!["the fingerprints cannot be compared".into()];
        };
        a.iter()
            .filter(|(k, v)| b.get(*k) != Some(*v))
            .map(|(k, v)| match k.as_str() {
                "config" => "the hyperparameters differ".to_string(),
                "initial" => "the initial modules, weights, log-std or tasks differ".to_string(),
                _ => {
                    format!("{k}: {v} in the checkpoint, {} in the setup", b.get(k).unwrap_or(&serde_json::Value::Null))
                }
            })
            .collect()
    }
}

/// SHA-256 (hex) of `v` as JSON.
fn digest<T: Serialize + ?Sized>(v: &T) -> String {
    hex::encode(Sha256::digest(serde_json::to_vec(v).unwrap_or_default()))
}

/// One environment slot in a [`Checkpoint`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SlotState {
    /// The current episode's task.
    task: usize,
    /// Its return so far.
    #[serde(with = "packed::f32_bits")]
    ret: f32,
    /// Its length so far.
    len: u32,
    /// The slot's generator (resets and task draws).
    rng: Rng,
    /// [`Environment::snapshot`] of each task's environment.
    envs: Vec<EnvState>,
}

/// One [`Environment::snapshot`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct EnvState(#[serde(with = "packed::f64s")] Vec<f64>);

/// The Adam state in a [`Checkpoint`]: the step count and the moments of `theta`, then of `w`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AdamState {
    step: u64,
    moments: Vec<AdamMoments>,
}

/// The first (`m`) and second (`v`) moment estimates of one variable.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct AdamMoments {
    #[serde(with = "packed::f32s")]
    m: Vec<f32>,
    #[serde(with = "packed::f32s")]
    v: Vec<f32>,
}

/// Adam's decay rates of the first and second moment estimates.
const ADAM_BETAS: (f64, f64) = (0.9, 0.999);
/// Adam's denominator term (CleanRL's 1e-5 rather than PyTorch's default 1e-8).
const ADAM_EPS: f64 = 1e-5;

/// Adam (Kingma and Ba 2015) computed as PyTorch's `torch.optim.Adam` does (no weight decay, no
/// AMSGrad), over the flat vector `theta` and, when it is learned, the weight vector `w` with
/// its own learning-rate multiplier. Written out with tensor operations (rather than
/// `tch::nn::Adam`) so that its moments can go into a [`Checkpoint`].
struct Adam {
    /// Steps taken (the bias corrections' exponent).
    step: u64,
    vars: Vec<AdamVar>,
}

/// One variable Adam updates.
struct AdamVar {
    /// The variable (a shallow copy: the same storage and gradient).
    param: Tensor,
    /// First moment estimate.
    m: Tensor,
    /// Second moment estimate.
    v: Tensor,
    /// Its learning rate relative to the base one.
    lr_scale: f64,
}

impl Adam {
    /// Zero moments for `vars`, each with its learning-rate multiplier.
    fn new(vars: &[(&Tensor, f64)]) -> Self {
        let vars = vars
            .iter()
            .map(|&(p, lr_scale)| AdamVar { param: p.shallow_clone(), m: p.zeros_like(), v: p.zeros_like(), lr_scale })
            .collect();
        Adam { step: 0, vars }
    }

    /// Takes over a checkpointed state (its lengths were checked against the variables).
    fn restore(&mut self, state: &AdamState) {
        self.step = state.step;
        tch::no_grad(|| {
            for (var, mo) in self.vars.iter_mut().zip(&state.moments) {
                var.m.copy_(&Tensor::from_slice(&mo.m));
                var.v.copy_(&Tensor::from_slice(&mo.v));
            }
        });
    }

    /// The state, for a checkpoint.
    fn state(&self) -> AdamState {
        AdamState {
            step: self.step,
            moments: self.vars.iter().map(|v| AdamMoments { m: to_vec(&v.m), v: to_vec(&v.v) }).collect(),
        }
    }

    /// Zeroes every variable's gradient.
    fn zero_grad(&mut self) {
        for var in &mut self.vars {
            var.param.zero_grad();
        }
    }

    /// Scales the gradients so that their global 2-norm is at most `max_norm`, as PyTorch's
    /// `clip_grad_norm_`: `g *= min(1, max_norm / (norm + 1e-6))`.
    fn clip_grad_norm(&mut self, max_norm: f64) {
        tch::no_grad(|| {
            let mut grads: Vec<Tensor> = self.vars.iter().map(|v| v.param.grad()).filter(Tensor::defined).collect();
            if grads.is_empty() {
                return;
            }
            let norms: Vec<Tensor> = grads.iter().map(Tensor::norm).collect();
            let total = Tensor::stack(&norms, 0).norm();
            let coef = ((total + 1e-6).reciprocal() * max_norm).clamp_max(1.0);
            for g in &mut grads {
                let _ = g.g_mul_(&coef);
            }
        });
    }

    /// One Adam step with base learning rate `lr`: `m = b1 m + (1 - b1) g`,
    /// `v = b2 v + (1 - b2) g^2`, `p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`.
    fn step(&mut self, lr: f64) {
        self.step += 1;
        let (b1, b2) = ADAM_BETAS;
        let t = self.step as f64;
        let bias_correction1 = 1.0 - b1.powf(t);
        let bias_correction2_sqrt = (1.0 - b2.powf(t)).sqrt();
        tch::no_grad(|| {
            for var in &mut self.vars {
                let g = var.param.grad();
                if !g.defined() {
                    continue;
                }
                // The same kernels, with the same roundings, as PyTorch's single-tensor Adam on
                // the CPU: `addcmul_(t1, t2, value=c)` is `self + c t1 t2` and
                // `addcdiv_(t1, t2, value=c)` is `self + c t1 / t2`, evaluated left to right.
                let _ = var.m.lerp_(&g, 1.0 - b1);
                let _ = var.v.g_mul_scalar_(b2).addcmul_(&(&g * (1.0 - b2)), &g);
                let mut denom = var.v.sqrt();
                let _ = denom.g_div_scalar_(bias_correction2_sqrt).g_add_scalar_(ADAM_EPS);
                let step_size = lr * var.lr_scale / bias_correction1;
                let _ = var.param.addcdiv_(&(&var.m * -step_size), &denom);
            }
        });
    }
}

/// Serde helpers that store numbers exactly and compactly in JSON: float vectors as base64 of
/// their little-endian bytes, episodes and the weight history as packed records.
mod packed {
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serializer};

    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

    /// Standard base64 with padding.
    pub fn encode(bytes: &[u8]) -> String {
        let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
        for c in bytes.chunks(3) {
            let n = (u32::from(c[0]) << 16)
                | (u32::from(*c.get(1).unwrap_or(&0)) << 8)
                | u32::from(*c.get(2).unwrap_or(&0));
            for k in 0..4 {
                if k <= c.len() {
                    out.push(char::from(ALPHABET[(n >> (18 - 6 * k)) as usize & 63]));
                } else {
                    out.push('=');
                }
            }
        }
        out
    }

    /// Decodes [`encode`]; refuses any other text.
    pub fn decode(s: &str) -> Result<Vec<u8>, String> {
        let b = s.as_bytes();
        if !b.len().is_multiple_of(4) {
            return Err("base64 length is not a multiple of 4".into());
        }
        let mut out = Vec::with_capacity(b.len() / 4 * 3);
        for (i, q) in b.chunks(4).enumerate() {
            let last = (i + 1) * 4 == b.len();
            let pad = q.iter().rev().take_while(|&&c| c == b'=').count();
            if pad > 2 || (pad > 0 && !last) {
                return Err("misplaced base64 padding".into());
            }
            let mut n = 0u32;
            for &c in &q[..4 - pad] {
                let d = ALPHABET.iter().position(|&a| a == c).ok_or("not base64")?;
                n = (n << 6) | d as u32;
            }
            n <<= 6 * pad as u32;
            let bytes = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
            out.extend_from_slice(&bytes[..3 - pad]);
        }
        Ok(out)
    }

    fn bytes_of<'de, D: Deserializer<'de>>(d: D, record: usize) -> Result<Vec<u8>, D::Error> {
        let b = decode(&String::deserialize(d)?).map_err(D::Error::custom)?;
        if !b.len().is_multiple_of(record) {
            return Err(D::Error::custom(format!("{} bytes are not whole {record}-byte records", b.len())));
        }
        Ok(b)
    }

    /// `Vec<f32>` as base64 of little-endian bytes.
    pub mod f32s {
        use super::*;
        pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
            s.serialize_str(&encode(&v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()))
        }
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
            let b = bytes_of(d, 4)?;
            Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
        }
    }

    /// `Vec<f64>` as base64 of little-endian bytes.
    pub mod f64s {
        use super::*;
        pub fn serialize<S: Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
            s.serialize_str(&encode(&v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()))
        }
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
            let b = bytes_of(d, 8)?;
            Ok(b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect())
        }
    }

    /// One `f32` as its bit pattern (a `u32`), so that it round-trips exactly.
    pub mod f32_bits {
        use super::*;
        pub fn serialize<S: Serializer>(v: &f32, s: S) -> Result<S::Ok, S::Error> {
            s.serialize_u32(v.to_bits())
        }
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
            Ok(f32::from_bits(u32::deserialize(d)?))
        }
    }

    /// Episodes as base64 of 12-byte records: task (u32), return (f32), length (u32).
    pub mod episodes {
        use super::*;
        use crate::ppo::Episode;
        use serde::ser::Error as _;
        pub fn serialize<S: Serializer>(v: &[Episode], s: S) -> Result<S::Ok, S::Error> {
            let mut b = Vec::with_capacity(v.len() * 12);
            for e in v {
                b.extend_from_slice(&u32::try_from(e.task).map_err(S::Error::custom)?.to_le_bytes());
                b.extend_from_slice(&e.ret.to_le_bytes());
                b.extend_from_slice(&e.length.to_le_bytes());
            }
            s.serialize_str(&encode(&b))
        }
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Episode>, D::Error> {
            let b = bytes_of(d, 12)?;
            let u = |c: &[u8]| [c[0], c[1], c[2], c[3]];
            Ok(b.chunks_exact(12)
                .map(|c| Episode {
                    task: u32::from_le_bytes(u(&c[0..4])) as usize,
                    ret: f32::from_le_bytes(u(&c[4..8])),
                    length: u32::from_le_bytes(u(&c[8..12])),
                })
                .collect())
        }
    }

    /// The weight history as base64 of records: episodes (u64), length k (u32), k f32s.
    pub mod history {
        use super::*;
        use serde::ser::Error as _;
        pub fn serialize<S: Serializer>(v: &[(u64, Vec<f32>)], s: S) -> Result<S::Ok, S::Error> {
            let mut b = Vec::new();
            for (e, w) in v {
                b.extend_from_slice(&e.to_le_bytes());
                b.extend_from_slice(&u32::try_from(w.len()).map_err(S::Error::custom)?.to_le_bytes());
                w.iter().for_each(|x| b.extend_from_slice(&x.to_le_bytes()));
            }
            s.serialize_str(&encode(&b))
        }
        pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<(u64, Vec<f32>)>, D::Error> {
            let b = bytes_of(d, 1)?;
            let mut out = Vec::new();
            let mut rest = &b[..];
            while !rest.is_empty() {
                if rest.len() < 12 {
                    return Err(D::Error::custom("a truncated weight history record"));
                }
                let e = u64::from_le_bytes(rest[..8].try_into().unwrap_or([0; 8]));
                let k = u32::from_le_bytes(rest[8..12].try_into().unwrap_or([0; 4])) as usize;
                rest = &rest[12..];
                if rest.len() / 4 < k {
                    return Err(D::Error::custom("a truncated weight history record"));
                }
                let w = rest[..4 * k].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
                rest = &rest[4 * k..];
                out.push((e, w));
            }
            Ok(out)
        }
    }
}

/// Per-environment-slot state: one environment per task, the current task, episode counters.
struct Slot {
    envs: Vec<Box<dyn Environment>>,
    task: usize,
    ret: f32,
    len: u32,
    rng: Rng,
}

/// The rollout buffer (all row-major, `T * N` rows, step-major).
struct Buffer {
    obs: Vec<f32>,
    frozen: Vec<f32>,
    actions_i: Vec<i64>,
    actions_f: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<f32>,
}

/// Runs PPO as `setup` says.
pub fn train(setup: Setup, mut hooks: Hooks<'_>) -> Result<Outcome> {
    let cfg = setup.config.clone();
    cfg.validate()?;
    if setup.tasks.is_empty() {
        return Err(Error::param("tasks", "at least one task is needed"));
    }
    if matches!(setup.budget, Budget::Episodes(0) | Budget::Steps(0)) {
        return Err(Error::param("budget", "must be at least 1"));
    }
    let n_modules = setup.frozen.len() + usize::from(setup.trainable.is_some());
    if n_modules == 0 || setup.weights.len() != n_modules {
        return Err(Error::param("weights", format!("{} weights for {n_modules} modules", setup.weights.len())));
    }
    let probe = setup.tasks[0].env.make()?;
    let (obs_size, space) = (probe.observation_size(), probe.action_space());
    for t in &setup.tasks {
        let e = t.env.make()?;
        if e.observation_size() != obs_size || e.action_space() != space {
            return Err(Error::FailedPrecondition(format!(
                "task {} has other spaces than task {}",
                t.name, setup.tasks[0].name
            )));
        }
    }
    for m in setup.frozen.iter().chain(&setup.trainable) {
        if m.input_size() != obs_size || m.output_size() != space.output_size() {
            return Err(Error::FailedPrecondition(format!(
                "a module maps {} -> {}, the environment needs {obs_size} -> {}",
                m.input_size(),
                m.output_size(),
                space.output_size()
            )));
        }
    }
    let width = space.output_size();
    let continuous = matches!(space, ActionSpace::Continuous { .. });
    let (n, t_len, kf) = (cfg.num_envs, cfg.num_steps, setup.frozen.len());

    tch::set_num_threads(1);
    let mut master = Rng::seed_from_u64(setup.seed);
    let critic_init = Mlp::orthogonal(&[&[obs_size][..], &cfg.hidden, &[1]].concat(), 1.0, cfg.activation, &mut master);
    // Every trainable number but `w` lives in one flat variable (see `FlatMlp`).
    let mut flat = FlatBuilder::default();
    let critic = flat.push_mlp(&critic_init);
    let module = setup.trainable.as_ref().map(|m| flat.push_mlp(m));
    let log_std_at = continuous.then(|| {
        let init = setup.log_std.clone().unwrap_or_else(|| vec![cfg.init_log_std; width]);
        flat.push_vec(&init)
    });
    // A single module needs no weight vector: w_hat = [1] whatever w is.
    let learn_w = setup.train_weights && n_modules > 1;
    let fingerprint = Fingerprint::of(&setup, flat.values.len(), learn_w, obs_size, width);
    let resume = hooks.resume.take();
    if let Some(ck) = &resume {
        ck.check_fits(&fingerprint)?;
    }
    let mut theta_host = resume.as_ref().map_or_else(|| flat.values.clone(), |ck| ck.theta.clone());
    let mut w = resume.as_ref().map_or_else(|| setup.weights.clone(), |ck| ck.weights.clone());
    let theta = Tensor::from_slice(&theta_host).set_requires_grad(true);
    let w_var = learn_w.then(|| Tensor::from_slice(&w).set_requires_grad(true));
    let mut opt_vars = vec![(&theta, 1.0)];
    opt_vars.extend(w_var.as_ref().map(|wv| (wv, cfg.weight_lr_scale)));
    let mut opt = Adam::new(&opt_vars);
    if let Some(ck) = &resume {
        opt.restore(&ck.adam);
    }

    // Plain-Rust copies used for rollouts, refreshed after every update.
    let mut cur_module = setup.trainable.clone();
    let mut cur_critic = critic_init.clone();
    if let (Some(m), Some(cur)) = (&module, cur_module.as_mut()) {
        m.copy_into(&theta_host, cur);
    }
    critic.copy_into(&theta_host, &mut cur_critic);
    let mut log_std = log_std_at.map(|(o, l)| theta_host[o..o + l].to_vec()).unwrap_or_default();

    let mut slots = Vec::with_capacity(n);
    let mut obs = vec![0.0f32; n * obs_size];
    for i in 0..n {
        let envs = setup.tasks.iter().map(|t| t.env.make()).collect::<Result<Vec<_>>>()?;
        let slot = match &resume {
            Some(ck) => {
                let st = &ck.slots[i];
                let mut envs = envs;
                for (j, (env, snap)) in envs.iter_mut().zip(&st.envs).enumerate() {
                    env.restore(&snap.0).map_err(|e| bad_checkpoint(format!("slot {i}, task {j}: {e}")))?;
                }
                Slot { envs, task: st.task, ret: st.ret, len: st.len, rng: st.rng.clone() }
            }
            None => {
                let mut rng = Rng::seed_from_u64(setup.seed);
                rng.set_stream(1 + i as u64);
                let mut slot = Slot { envs, task: 0, ret: 0.0, len: 0, rng };
                slot.task = slot.rng.random_range(0..setup.tasks.len());
                slot.envs[slot.task].reset(&mut slot.rng, &mut obs[i * obs_size..(i + 1) * obs_size]);
                slot
            }
        };
        slots.push(slot);
    }
    let mut policy_rng = Rng::seed_from_u64(setup.seed);
    policy_rng.set_stream(1 << 40);

    let rows = n * t_len;
    let mut buf = Buffer {
        obs: vec![0.0; rows * obs_size],
        frozen: vec![0.0; rows * kf * width],
        actions_i: vec![0; rows],
        actions_f: vec![0.0; if continuous { rows * width } else { 0 }],
        logp: vec![0.0; rows],
        values: vec![0.0; rows],
        rewards: vec![0.0; rows],
        dones: vec![0.0; rows],
    };
    let mut outs: Vec<Vec<f32>> = vec![Vec::new(); n_modules];
    let (mut value_out, mut scratch, mut combined) = (Vec::new(), Scratch::default(), vec![0.0f32; n * width]);
    let mut episodes: Vec<Episode> = Vec::new();
    let mut weight_history = Vec::new();
    let mut steps: u64 = 0;
    let mut elapsed_before = Duration::ZERO;
    if let Some(ck) = resume {
        obs = ck.obs;
        policy_rng = ck.policy_rng;
        episodes = ck.episodes;
        weight_history = ck.weight_history;
        steps = ck.steps;
        elapsed_before = ck.elapsed;
    }
    let started = Instant::now();
    let mut last_checkpoint = started;
    let mut done_budget = false;

    while !done_budget {
        if hooks.cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
            return Err(Error::Cancelled);
        }
        let fraction = budget_fraction(setup.budget, episodes.len() as u64, steps);
        let lr = if cfg.anneal_lr { cfg.learning_rate * (1.0 - fraction).max(0.0) } else { cfg.learning_rate };
        let w_hat = normalise(&w);
        // ---- rollout ----
        let mut filled = 0;
        for t in 0..t_len {
            let base = t * n;
            buf.obs[base * obs_size..(base + n) * obs_size].copy_from_slice(&obs);
            for (k, m) in setup.frozen.iter().chain(cur_module.as_ref()).enumerate() {
                m.forward(&obs, n, &mut outs[k], &mut scratch);
            }
            for (k, out_k) in outs.iter().enumerate().take(kf) {
                for e in 0..n {
                    let dst = ((base + e) * kf + k) * width;
                    buf.frozen[dst..dst + width].copy_from_slice(&out_k[e * width..(e + 1) * width]);
                }
            }
            let refs: Vec<&[f32]> = outs.iter().map(Vec::as_slice).collect();
            combine(&w_hat, &refs, &mut combined);
            cur_critic.forward(&obs, n, &mut value_out, &mut scratch);
            for (e, slot) in slots.iter_mut().enumerate() {
                let row = base + e;
                let head = &combined[e * width..(e + 1) * width];
                let dist = if continuous {
                    Distribution::Gaussian { mean: head, log_std: &log_std }
                } else {
                    Distribution::Categorical { logits: head }
                };
                let action = dist.sample(&mut policy_rng);
                buf.logp[row] = dist.log_prob(&action);
                buf.values[row] = value_out[e];
                match &action {
                    Action::Discrete(a) => buf.actions_i[row] = *a as i64,
                    Action::Continuous(x) => buf.actions_f[row * width..(row + 1) * width].copy_from_slice(x),
                }
                let o = &mut obs[e * obs_size..(e + 1) * obs_size];
                let step = slot.envs[slot.task].step(&action, &mut slot.rng, o);
                let mut reward = step.reward;
                slot.ret += step.reward;
                slot.len += 1;
                if step.truncated && !step.terminated {
                    // Bootstrap through a time limit: the episode did not really end.
                    let mut v = Vec::new();
                    cur_critic.forward(o, 1, &mut v, &mut scratch);
                    reward += (cfg.gamma as f32) * v[0];
                }
                buf.rewards[row] = reward;
                let done = step.terminated || step.truncated;
                buf.dones[row] = if done { 1.0 } else { 0.0 };
                if done {
                    episodes.push(Episode { task: slot.task, ret: slot.ret, length: slot.len });
                    slot.ret = 0.0;
                    slot.len = 0;
                    slot.task = slot.rng.random_range(0..setup.tasks.len());
                    slot.envs[slot.task].reset(&mut slot.rng, o);
                }
            }
            steps += n as u64;
            filled = t + 1;
            if budget_reached(setup.budget, episodes.len() as u64, steps) {
                done_budget = true;
                break;
            }
        }
        if let Budget::Episodes(b) = setup.budget {
            episodes.truncate(b as usize);
        }
        if done_budget && filled < t_len {
            // The budget ran out mid-rollout: the partial rollout is not used for an update.
            break;
        }
        // ---- advantages ----
        cur_critic.forward(&obs, n, &mut value_out, &mut scratch);
        let (adv, ret) = gae(&buf, &value_out, n, t_len, cfg.gamma as f32, cfg.gae_lambda as f32);
        // ---- update ----
        let stats = update(
            &cfg,
            &buf,
            &adv,
            &ret,
            UpdateVars {
                theta: &theta,
                module: module.as_ref(),
                critic: &critic,
                w: w_var.as_ref(),
                fixed_w: &w,
                log_std: log_std_at,
            },
            Dims { rows, obs_size, kf, width, continuous },
            &mut opt,
            lr,
            &mut policy_rng,
        )?;
        if let Some(wv) = &w_var {
            w = to_vec(wv);
            let trained = module.is_some().then_some(kf);
            project(&mut w, trained, cfg.min_trained_weight, &w_hat);
            tch::no_grad(|| wv.shallow_clone().copy_(&Tensor::from_slice(&w)));
        }
        let n_theta = theta_host.len();
        theta.copy_data(&mut theta_host, n_theta);
        if let (Some(m), Some(cur)) = (&module, cur_module.as_mut()) {
            m.copy_into(&theta_host, cur);
        }
        critic.copy_into(&theta_host, &mut cur_critic);
        if let Some((o, l)) = log_std_at {
            log_std.copy_from_slice(&theta_host[o..o + l]);
        }
        let w_hat = normalise(&w);
        weight_history.push((episodes.len() as u64, w_hat.clone()));
        let progress = Progress {
            episodes: episodes.len() as u64,
            steps,
            fraction: budget_fraction(setup.budget, episodes.len() as u64, steps),
            recent_return: recent_mean(&episodes, 100),
            weights: w_hat,
            policy_loss: stats.0,
            value_loss: stats.1,
            entropy: stats.2,
            steps_per_sec: steps as f64 / (elapsed_before + started.elapsed()).as_secs_f64().max(1e-9),
        };
        if let Some(cb) = hooks.progress.as_mut() {
            cb(&progress);
        }
        // The next rollout is the resume point; a finished run has none.
        if let Some(cb) = hooks.checkpoint.as_mut()
            && !done_budget
            && last_checkpoint.elapsed() >= hooks.checkpoint_every
        {
            let ck = Checkpoint {
                format: CHECKPOINT_FORMAT,
                fingerprint: fingerprint.clone(),
                theta: theta_host.clone(),
                weights: w.clone(),
                adam: opt.state(),
                policy_rng: policy_rng.clone(),
                slots: slots
                    .iter()
                    .map(|s| SlotState {
                        task: s.task,
                        ret: s.ret,
                        len: s.len,
                        rng: s.rng.clone(),
                        envs: s.envs.iter().map(|e| EnvState(e.snapshot())).collect(),
                    })
                    .collect(),
                obs: obs.clone(),
                episodes: episodes.clone(),
                weight_history: weight_history.clone(),
                steps,
                elapsed: elapsed_before + started.elapsed(),
            };
            cb(&ck);
            last_checkpoint = Instant::now();
        }
    }
    Ok(Outcome {
        trainable: cur_module,
        weights: w,
        log_std: log_std_at.map(|_| log_std),
        episodes,
        weight_history,
        steps,
        critic: cur_critic,
    })
}

/// Mean return of the last `k` episodes (0 when there are none).
pub fn recent_mean(episodes: &[Episode], k: usize) -> f32 {
    let tail = &episodes[episodes.len().saturating_sub(k)..];
    if tail.is_empty() { 0.0 } else { tail.iter().map(|e| e.ret).sum::<f32>() / tail.len() as f32 }
}

fn budget_reached(b: Budget, episodes: u64, steps: u64) -> bool {
    match b {
        Budget::Episodes(x) => episodes >= x,
        Budget::Steps(x) => steps >= x,
    }
}

fn budget_fraction(b: Budget, episodes: u64, steps: u64) -> f64 {
    let (done, total) = match b {
        Budget::Episodes(x) => (episodes, x),
        Budget::Steps(x) => (steps, x),
    };
    (done as f64 / total.max(1) as f64).min(1.0)
}

/// Generalised advantage estimation over a step-major buffer; `last_values` are V(s_T).
fn gae(buf: &Buffer, last_values: &[f32], n: usize, t_len: usize, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let mut adv = vec![0.0f32; n * t_len];
    for (e, &bootstrap) in last_values.iter().enumerate().take(n) {
        let mut last = 0.0f32;
        for t in (0..t_len).rev() {
            let row = t * n + e;
            let next_v = if t + 1 == t_len { bootstrap } else { buf.values[row + n] };
            let live = 1.0 - buf.dones[row];
            let delta = buf.rewards[row] + gamma * next_v * live - buf.values[row];
            last = delta + gamma * lambda * live * last;
            adv[row] = last;
        }
    }
    let ret = adv.iter().zip(&buf.values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

struct UpdateVars<'a> {
    theta: &'a Tensor,
    module: Option<&'a FlatMlp>,
    critic: &'a FlatMlp,
    w: Option<&'a Tensor>,
    fixed_w: &'a [f32],
    log_std: Option<(usize, usize)>,
}

#[derive(Clone, Copy)]
struct Dims {
    rows: usize,
    obs_size: usize,
    kf: usize,
    width: usize,
    continuous: bool,
}

/// Epochs of minibatch updates on one rollout at learning rate `lr`; returns the last (policy,
/// value, entropy) losses.
#[allow(clippy::too_many_arguments)]
fn update(
    cfg: &PpoConfig,
    buf: &Buffer,
    adv: &[f32],
    ret: &[f32],
    vars: UpdateVars<'_>,
    d: Dims,
    opt: &mut Adam,
    lr: f64,
    rng: &mut Rng,
) -> Result<(f32, f32, f32)> {
    let (rows, kf, width) = (d.rows as i64, d.kf as i64, d.width as i64);
    let act_cols = if d.continuous { width } else { 1 };
    // One table of every per-sample number, so that a minibatch is one row gather and views:
    // [obs | frozen outputs | action | logp_old | value_old | advantage | return].
    let cols = d.obs_size as i64 + kf * width + act_cols + 4;
    let mut table = Vec::with_capacity(d.rows * cols as usize);
    for r in 0..d.rows {
        table.extend_from_slice(&buf.obs[r * d.obs_size..(r + 1) * d.obs_size]);
        let fw = d.kf * d.width;
        table.extend_from_slice(&buf.frozen[r * fw..(r + 1) * fw]);
        if d.continuous {
            table.extend_from_slice(&buf.actions_f[r * d.width..(r + 1) * d.width]);
        } else {
            table.push(buf.actions_i[r] as f32);
        }
        table.extend_from_slice(&[buf.logp[r], buf.values[r], adv[r], ret[r]]);
    }
    let table = Tensor::from_slice(&table).view([rows, cols]);
    let (c_obs, c_frozen, c_act) = (0, d.obs_size as i64, d.obs_size as i64 + kf * width);
    let c_tail = c_act + act_cols;
    // Without a learned w the normalised weights are constants.
    let fixed_w_hat = Tensor::from_slice(&normalise(vars.fixed_w));
    let ls_t = vars.log_std.map(|(o, l)| vars.theta.narrow(0, o as i64, l as i64));
    let mb = d.rows / cfg.minibatches;
    let mut idx: Vec<i64> = (0..rows).collect();
    let mut last = None;
    for _ in 0..cfg.epochs {
        idx.shuffle(rng);
        let shuffled = table.index_select(0, &Tensor::from_slice(&idx));
        for k in 0..cfg.minibatches {
            let m = shuffled.narrow(0, (k * mb) as i64, mb as i64);
            let o = m.narrow(1, c_obs, d.obs_size as i64);
            let w_hat = match vars.w {
                Some(w) => torch::normalise(w),
                None => fixed_w_hat.shallow_clone(),
            };
            let frozen = (kf > 0).then(|| m.narrow(1, c_frozen, kf * width).view([mb as i64, kf, width]));
            let trained: Vec<Tensor> = vars.module.iter().map(|module| module.forward(vars.theta, &o)).collect();
            let out = torch::combine(&w_hat, frozen.as_ref(), &trained)?;
            let act = m.narrow(1, c_act, act_cols);
            let (logp, entropy) = match &ls_t {
                Some(ls) => {
                    let ls = ls.view([1, width]);
                    let lp = gaussian_log_prob(&out, &ls, &act);
                    let ent = ls.sum(Kind::Float) + 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln()) * width as f64;
                    (lp, ent)
                }
                None => {
                    let lsm = out.log_softmax(-1, Kind::Float);
                    let lp = lsm.gather(1, &act.to_kind(Kind::Int64), false).squeeze_dim(1);
                    let ent = -(lsm.exp() * &lsm).sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
                    (lp, ent)
                }
            };
            let tail = m.narrow(1, c_tail, 4);
            let (logp_old, v_old, mut a, r) =
                (tail.select(1, 0), tail.select(1, 1), tail.select(1, 2), tail.select(1, 3));
            if cfg.normalize_advantages && mb > 1 {
                a = (&a - a.mean(Kind::Float)) / (a.std(true) + 1e-8);
            }
            let ratio = (&logp - logp_old).exp();
            let pg1 = -&a * &ratio;
            let pg2 = -&a * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip);
            let pg_loss = pg1.maximum(&pg2).mean(Kind::Float);
            let v = vars.critic.forward(vars.theta, &o).squeeze_dim(1);
            let v_loss = if cfg.clip_value_loss {
                let v_clipped = &v_old + (&v - &v_old).clamp(-cfg.clip, cfg.clip);
                let l1 = (&v - &r).square();
                let l2 = (v_clipped - &r).square();
                l1.maximum(&l2).mean(Kind::Float) * 0.5
            } else {
                (&v - &r).square().mean(Kind::Float) * 0.5
            };
            let loss = &pg_loss - &entropy * cfg.entropy_coef + &v_loss * cfg.value_coef;
            opt.zero_grad();
            loss.backward();
            opt.clip_grad_norm(cfg.max_grad_norm);
            opt.step(lr);
            last = Some((pg_loss, v_loss, entropy));
        }
    }
    match last {
        Some((p, v, e)) => Ok((f32::try_from(&p)?, f32::try_from(&v)?, f32::try_from(&e)?)),
        None => Ok((0.0, 0.0, 0.0)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::{cartpole_task, cleanrl_cartpole};
    use crate::mlp::Activation;

    #[test]
    fn ppo_learns_cartpole_within_a_small_budget() {
        let (_, o) =
            crate::algo::ppo_scratch(&cartpole_task(), Budget::Steps(80_000), 1, &cleanrl_cartpole(), Hooks::default())
                .unwrap();
        let last = recent_mean(&o.episodes, 50);
        assert!(last >= 195.0, "mean return of the last 50 episodes: {last}");
        // Returns climbed from the random policy's ~20.
        assert!(recent_mean(&o.episodes[..20], 20) < 60.0);
    }

    #[test]
    fn progress_is_reported_and_budget_is_exact() {
        let mut seen = Vec::new();
        let mut cb = |p: &Progress| seen.push(p.clone());
        let cfg = PpoConfig { num_envs: 2, num_steps: 64, hidden: vec![8], ..PpoConfig::default() };
        let hooks = Hooks { progress: Some(&mut cb), ..Hooks::default() };
        let (_, o) = crate::algo::ppo_scratch(&cartpole_task(), Budget::Episodes(30), 3, &cfg, hooks).unwrap();
        assert_eq!(o.episodes.len(), 30);
        assert!(!seen.is_empty());
        assert!(seen.windows(2).all(|w| w[0].episodes <= w[1].episodes && w[0].steps < w[1].steps));
        assert!(seen.iter().all(|p| p.weights == vec![1.0] && p.fraction <= 1.0));
    }

    impl Checkpoint {
        /// Equal but for the training time.
        fn same_state(&self, other: &Checkpoint) -> bool {
            *self == Checkpoint { elapsed: self.elapsed, ..other.clone() }
        }
    }

    fn key_task(k: usize) -> TaskEnv {
        TaskEnv { name: format!("key{k}"), env: crate::env::EnvSpec::new("fetch-the-key").with("keys", k) }
    }

    fn tiny() -> PpoConfig {
        PpoConfig { num_envs: 4, num_steps: 32, epochs: 2, minibatches: 2, hidden: vec![16], ..PpoConfig::default() }
    }

    /// Algorithm 3's shape: a frozen module, a new trainable residual (weight 0), `w` learned;
    /// two tasks, so that slots switch tasks and environments.
    fn residual_setup(cfg: &PpoConfig, budget: Budget) -> Setup {
        let mut rng = Rng::seed_from_u64(5);
        let frozen = Mlp::orthogonal(&[27, 16, 4], 1.0, Activation::Tanh, &mut rng);
        let trainable = Mlp::orthogonal(&[27, 16, 4], 0.01, Activation::Tanh, &mut rng);
        Setup {
            frozen: vec![frozen],
            trainable: Some(trainable),
            weights: vec![1.0, 0.0],
            train_weights: true,
            log_std: None,
            tasks: vec![key_task(1), key_task(2)],
            budget,
            seed: 11,
            config: cfg.clone(),
        }
    }

    /// PPO from scratch on CartPole with a step budget that ends mid-rollout.
    fn cartpole_setup() -> Setup {
        let empty = crate::stack::Stack::new(0, ActionSpace::Discrete { n: 1 });
        crate::algo::module_setup(&empty, &[cartpole_task()], Budget::Steps(3000), 3, &tiny()).unwrap().1
    }

    fn mlp_bits(m: &Mlp) -> Vec<u32> {
        m.layers.iter().flat_map(|l| l.weight.iter().chain(&l.bias)).map(|x| x.to_bits()).collect()
    }

    /// Every number of an outcome, floats as bits.
    type OutcomeBits =
        (Option<Vec<u32>>, Vec<u32>, Option<Vec<u32>>, Vec<(usize, u32, u32)>, Vec<(u64, Vec<u32>)>, u64, Vec<u32>);

    fn outcome_bits(o: &Outcome) -> OutcomeBits {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
        (
            o.trainable.as_ref().map(mlp_bits),
            bits(&o.weights),
            o.log_std.as_deref().map(bits),
            o.episodes.iter().map(|e| (e.task, e.ret.to_bits(), e.length)).collect(),
            o.weight_history.iter().map(|(e, w)| (*e, bits(w))).collect(),
            o.steps,
            mlp_bits(&o.critic),
        )
    }

    /// Runs `setup` (resuming `resume` if given) until its `k`-th checkpoint (1-based), cancels
    /// it there and returns that checkpoint's bytes.
    fn interrupt_at(setup: &Setup, resume: Option<Checkpoint>, k: usize) -> Vec<u8> {
        let flag = AtomicBool::new(false);
        let mut taken = Vec::new();
        let mut cb = |c: &Checkpoint| {
            taken.push(c.to_bytes());
            if taken.len() == k {
                flag.store(true, Ordering::Relaxed);
            }
        };
        let hooks = Hooks { cancel: Some(&flag), checkpoint: Some(&mut cb), resume, ..Hooks::default() };
        assert!(matches!(train(setup.clone(), hooks), Err(Error::Cancelled)));
        assert_eq!(taken.len(), k);
        taken.pop().unwrap()
    }

    #[test]
    fn resume_from_a_checkpoint_is_exact() {
        for setup in [residual_setup(&tiny(), Budget::Episodes(60)), cartpole_setup()] {
            let a = outcome_bits(&train(setup.clone(), Hooks::default()).unwrap());
            // Taking checkpoints does not disturb the run; they come after every update but the last.
            let mut all = Vec::new();
            let mut cb = |c: &Checkpoint| all.push(c.clone());
            let hooks = Hooks { checkpoint: Some(&mut cb), ..Hooks::default() };
            let o = train(setup.clone(), hooks).unwrap();
            assert_eq!(outcome_bits(&o), a);
            assert!(all.len() >= 10, "{} checkpoints", all.len());
            // (The last update has none unless the budget then ran out mid-rollout.)
            assert!(all.len() + 1 >= o.weight_history.len() && all.len() <= o.weight_history.len());
            assert!(all.windows(2).all(|w| w[0].steps() < w[1].steps() && w[0].episodes() <= w[1].episodes()));
            assert!(all.last().unwrap().steps() < o.steps);
            assert!(all.windows(2).all(|w| w[0].elapsed() <= w[1].elapsed()));
            // Interrupted at the 3rd checkpoint, resumed, interrupted again 5 updates later,
            // resumed again: the same outcome, bit for bit.
            let first = Checkpoint::from_bytes(&interrupt_at(&setup, None, 3)).unwrap();
            assert!(first.same_state(&all[2]));
            let second = Checkpoint::from_bytes(&interrupt_at(&setup, Some(first), 5)).unwrap();
            assert!(second.same_state(&all[7]), "checkpoints of a resumed run are those of the uninterrupted one");
            let mut reported = Vec::new();
            let mut progress = |p: &Progress| reported.push(p.clone());
            let hooks = Hooks { progress: Some(&mut progress), resume: Some(second), ..Hooks::default() };
            let c = train(setup.clone(), hooks).unwrap();
            assert_eq!(outcome_bits(&c), a);
            assert_eq!(reported.len() + 8, c.weight_history.len(), "progress continues from the checkpoint");
            assert!(reported[0].steps > all[7].steps() && reported.iter().all(|p| p.steps_per_sec > 0.0));
            // Every other checkpoint, through bytes, resumes to the same outcome too.
            for k in [0, all.len() / 2, all.len() - 1] {
                let back = Checkpoint::from_bytes(&all[k].to_bytes()).unwrap();
                assert_eq!(back, all[k]);
                let hooks = Hooks { resume: Some(back), ..Hooks::default() };
                assert_eq!(outcome_bits(&train(setup.clone(), hooks).unwrap()), a, "resumed at checkpoint {k}");
            }
        }
    }

    #[test]
    fn checkpoint_of_another_setup_is_refused() {
        let cfg = tiny();
        let setup = residual_setup(&cfg, Budget::Episodes(60));
        let ck = Checkpoint::from_bytes(&interrupt_at(&setup, None, 2)).unwrap();
        let refused = |other: Setup, needle: &str| {
            let hooks = Hooks { resume: Some(ck.clone()), ..Hooks::default() };
            match train(other, hooks) {
                Err(Error::InvalidInput { field, reason }) => {
                    assert_eq!(field, "checkpoint");
                    assert!(reason.contains(needle), "`{reason}` does not name {needle}");
                }
                Err(e) => panic!("{needle}: {e}"),
                Ok(_) => panic!("{needle}: accepted"),
            }
        };
        refused(
            residual_setup(&PpoConfig { num_envs: 8, ..cfg.clone() }, Budget::Episodes(60)),
            "num_envs: 4 in the checkpoint, 8 in the setup",
        );
        refused(residual_setup(&PpoConfig { num_steps: 16, ..cfg.clone() }, Budget::Episodes(60)), "num_steps");
        refused(residual_setup(&cfg, Budget::Episodes(61)), "budget");
        refused(
            residual_setup(&PpoConfig { learning_rate: 1e-3, ..cfg.clone() }, Budget::Episodes(60)),
            "hyperparameters",
        );
        refused(residual_setup(&PpoConfig { hidden: vec![8], ..cfg.clone() }, Budget::Episodes(60)), "hyperparameters");
        refused(Setup { seed: 12, ..setup.clone() }, "seed");
        refused(Setup { tasks: vec![key_task(1)], ..setup.clone() }, "tasks: 2 in the checkpoint, 1 in the setup");
        refused(Setup { tasks: vec![key_task(1), key_task(3)], ..setup.clone() }, "initial modules");
        refused(Setup { weights: vec![0.5, 0.0], ..setup.clone() }, "initial modules");
        refused(Setup { train_weights: false, ..setup.clone() }, "learn_w");
        let mut other_frozen = setup.clone();
        other_frozen.frozen[0].layers[0].bias[0] = 0.5;
        refused(other_frozen, "initial modules");
        refused(cartpole_setup(), "observation_size");
        // The same setup is accepted.
        train(setup, Hooks { resume: Some(ck), ..Hooks::default() }).unwrap();
    }

    #[test]
    fn garbage_is_not_a_checkpoint() {
        let setup = residual_setup(&tiny(), Budget::Episodes(60));
        let good = interrupt_at(&setup, None, 1);
        let rejected = |bytes: &[u8], needle: &str| match Checkpoint::from_bytes(bytes) {
            Err(Error::InvalidInput { field, reason }) => {
                assert_eq!(field, "checkpoint");
                assert!(reason.contains(needle), "`{reason}` does not say {needle}");
            }
            other => panic!("{needle}: {other:?}"),
        };
        rejected(b"", "not a PPO checkpoint");
        rejected(b"{\"theta\": []}", "not a PPO checkpoint");
        rejected(&good[..20], "not a PPO checkpoint");
        let mut v2 = good.clone();
        v2[8] = 2;
        rejected(&v2, "format version 2");
        rejected(&good[..good.len() - 1], "checksum");
        let mut flipped = good.clone();
        let mid = flipped.len() / 2;
        flipped[mid] ^= 1;
        rejected(&flipped, "checksum");
        // Well-formed but inconsistent contents, or JSON that is not a checkpoint.
        let mut ck = Checkpoint::from_bytes(&good).unwrap();
        ck.theta.pop();
        rejected(&ck.to_bytes(), "theta");
        let mut ck = Checkpoint::from_bytes(&good).unwrap();
        ck.slots[0].task = 2;
        rejected(&ck.to_bytes(), "task index");
        let mut ck = Checkpoint::from_bytes(&good).unwrap();
        ck.format = 7;
        rejected(&ck.to_bytes(), "format version 7");
        let json = b"{}";
        let forged = [&CHECKPOINT_MAGIC[..], &CHECKPOINT_FORMAT.to_le_bytes(), &Sha256::digest(json), json].concat();
        rejected(&forged, "missing field");
        // An impossible environment state is refused when resuming.
        let mut ck = Checkpoint::from_bytes(&good).unwrap();
        ck.slots[1].envs[0].0[0] = 0.0;
        let err = train(setup, Hooks { resume: Some(ck), ..Hooks::default() }).unwrap_err();
        assert!(
            matches!(err, Error::InvalidInput { ref field, ref reason } if field == "checkpoint"
                && reason.contains("slot 1, task 0") && reason.contains("not a free cell")),
            "{err}"
        );
    }

    #[test]
    fn packed_numbers_round_trip_exactly() {
        for n in 0..7 {
            let bytes: Vec<u8> = (0..n).map(|i| (i * 97 + 13) as u8).collect();
            assert_eq!(packed::decode(&packed::encode(&bytes)).unwrap(), bytes);
        }
        assert_eq!(packed::encode(b"Man"), "TWFu");
        assert_eq!(packed::encode(b"Ma"), "TWE=");
        assert_eq!(packed::encode(b"M"), "TQ==");
        for bad in ["TWF", "TW=u", "TQ==TWFu", "T===", "TW!u"] {
            assert!(packed::decode(bad).is_err(), "{bad}");
        }
        let setup = cartpole_setup();
        let ck = Checkpoint::from_bytes(&interrupt_at(&setup, None, 4)).unwrap();
        let mut odd = ck.clone();
        odd.slots[0].ret = f32::from_bits(0x3f80_0001);
        odd.slots[0].envs[0].0[1] = f64::from_bits(0x3ff0_0000_0000_0001);
        odd.episodes.push(Episode { task: 0, ret: -0.0, length: u32::MAX });
        odd.weight_history.push((u64::MAX, vec![1e-45]));
        let back = Checkpoint::from_bytes(&odd.to_bytes()).unwrap();
        assert_eq!(back, odd);
        assert_eq!(back.episodes.last().unwrap().ret.to_bits(), (-0.0f32).to_bits());
        assert_eq!(back.slots[0].envs[0].0[1].to_bits(), 0x3ff0_0000_0000_0001);
        // The serde form is plain JSON too (for callers that embed checkpoints in records).
        let json = serde_json::to_string(&ck).unwrap();
        assert_eq!(serde_json::from_str::<Checkpoint>(&json).unwrap(), ck);
    }

    #[test]
    fn checkpoint_of_a_long_transfer_stays_small() {
        // The FetchTheKey key=3 transfer of section 4.1 with the default hyperparameters: three
        // frozen 64x64 modules and a residual; taken after one update and grown to 7000 episodes
        // and 1400 updates (every episode running to the 200-step limit gives 1367).
        let cfg = PpoConfig::default();
        let mut rng = Rng::seed_from_u64(1);
        let mut mlp = || Mlp::orthogonal(&[27, 64, 64, 4], 1.0, Activation::Tanh, &mut rng);
        let setup = Setup {
            frozen: vec![mlp(), mlp(), mlp()],
            trainable: Some(mlp()),
            weights: vec![0.4, 0.3, 0.3, 0.0],
            train_weights: true,
            log_std: None,
            tasks: vec![key_task(3)],
            budget: Budget::Episodes(7000),
            seed: 1,
            config: cfg,
        };
        let mut ck = Checkpoint::from_bytes(&interrupt_at(&setup, None, 1)).unwrap();
        let ep = Episode { task: 0, ret: 3.3333333, length: 200 };
        ck.episodes.resize(7000, ep);
        let h = ck.weight_history[0].clone();
        ck.weight_history.resize(1400, h);
        let size = ck.to_bytes().len();
        println!("checkpoint of a 7000-episode key=3 transfer: {size} bytes");
        assert!(size < 600_000, "{size} bytes");
        assert_eq!(Checkpoint::from_bytes(&ck.to_bytes()).unwrap(), ck);
    }

    #[test]
    fn bad_config_is_rejected_with_the_field() {
        let cfg = PpoConfig { minibatches: 0, ..PpoConfig::default() };
        assert!(matches!(cfg.validate(), Err(Error::InvalidParameter { ref name, .. }) if name == "minibatches"));
        let cfg = PpoConfig { gamma: 1.5, ..PpoConfig::default() };
        assert!(matches!(cfg.validate(), Err(Error::InvalidParameter { ref name, .. }) if name == "gamma"));
        let cfg: std::result::Result<PpoConfig, _> = serde_json::from_str(r#"{"learning_rat": 1}"#);
        assert!(cfg.is_err(), "unknown hyperparameter names are refused");
    }
}
