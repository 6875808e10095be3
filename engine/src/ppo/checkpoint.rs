//! A PPO run's [`Checkpoint`]: its encoding, its consistency checks, the `Fingerprint` of the
//! setup it belongs to, and the conversion of format-1 checkpoints.
use std::collections::VecDeque;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::normalisers::Normalisers;
use super::packed;
use super::record::{Curve, EpisodeRecord};
use super::{Budget, Episode, PpoConfig, Setup};
use crate::env::Rng;
use crate::error::{Error, Result};

/// The checkpoint format this build writes. It reads it and format 1 (every episode and the
/// whole weight history), which it converts on load.
pub const CHECKPOINT_FORMAT: u32 = 2;

/// The first bytes of an encoded [`Checkpoint`]; then the format (u32, little-endian), the
/// SHA-256 of the rest, and the rest: the checkpoint as JSON.
pub(super) const CHECKPOINT_MAGIC: &[u8; 8] = b"PRR-CKPT";

/// Everything a PPO run needs to continue exactly where it was after an update: resumed from it,
/// [`train`](super::train) gives bit for bit the [`Outcome`](super::Outcome) of the uninterrupted run. It holds the trainable
/// parameters (the trained module, the critic, the log-std: one flat vector) and the weight
/// vector `w`, the Adam moments, every random number generator, each environment slot's task,
/// episode so far and environment state, the current observations, the [`EpisodeRecord`], the
/// weight curve, the step count and the training time so far, the observation and reward
/// normalisers' statistics, and a fingerprint of the
/// [`Setup`]. Its size does not grow with the run: the episodes and weights are kept downsampled
/// to at most [`MAX_CURVE_POINTS`](super::record::MAX_CURVE_POINTS) points each.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Checkpoint {
    /// [`CHECKPOINT_FORMAT`] when written.
    pub(super) format: u32,
    /// What the resuming setup must agree on.
    pub(super) fingerprint: Fingerprint,
    /// The flat trainable vector (critic, trained module, log-std; see `FlatBuilder`).
    #[serde(with = "packed::f32s")]
    pub(super) theta: Vec<f32>,
    /// The (projected, not normalised) weight vector `w`.
    #[serde(with = "packed::f32s")]
    pub(super) weights: Vec<f32>,
    /// The optimiser's state.
    pub(super) adam: AdamState,
    /// The generator of actions and minibatch shuffles.
    pub(super) policy_rng: Rng,
    /// The environment slots, in order.
    pub(super) slots: Vec<SlotState>,
    /// The current observation of every slot, `num_envs * observation size` numbers.
    #[serde(with = "packed::f32s")]
    pub(super) obs: Vec<f32>,
    /// The finished episodes: count, the last 100, the learning curve.
    pub(super) episodes: EpisodeRecord,
    /// The normalised weight vector after every update so far (x: episodes finished),
    /// downsampled; its samples are the updates.
    pub(super) weight_curve: Curve,
    /// Environment steps so far.
    pub(super) steps: u64,
    /// Training time so far (over every resumed part).
    pub(super) elapsed: Duration,
    /// The observation normaliser's statistics and the reward scale's (none in checkpoints of
    /// runs that normalise nothing, and of runs from before normalisation existed).
    #[serde(default)]
    pub(super) norms: Normalisers,
}

impl Checkpoint {
    /// The encoded checkpoint: a magic number, the format version, a SHA-256 checksum and the
    /// checkpoint as JSON with every float vector packed as base64 of its little-endian bytes
    /// (about 0.25 MB for a FetchTheKey transfer with 64x64 modules, whatever the episodes).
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
        if !(1..=CHECKPOINT_FORMAT).contains(&format) {
            return Err(bad_checkpoint(format!(
                "format version {format}; this build reads versions 1 to {CHECKPOINT_FORMAT}"
            )));
        }
        let (sum, json) = bytes[head + 4..].split_at(32);
        if Sha256::digest(json).as_slice() != sum {
            return Err(bad_checkpoint("checksum mismatch: the checkpoint is truncated or corrupted"));
        }
        let bad = |e: serde_json::Error| bad_checkpoint(e.to_string());
        let ck: Checkpoint = match format {
            1 => serde_json::from_slice::<CheckpointV1>(json).map_err(bad)?.converted()?,
            _ => serde_json::from_slice(json).map_err(bad)?,
        };
        ck.check()?;
        Ok(ck)
    }

    /// Episodes finished when it was taken.
    pub fn episodes(&self) -> u64 {
        self.episodes.count()
    }

    /// Environment steps taken when it was taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Training time (rollouts and updates, over every resumed part) when it was taken.
    pub fn elapsed(&self) -> Duration {
        self.elapsed
    }

    /// Whether the run it was taken of had the hyperparameters `config` (by their digest): a
    /// caller that does not know them (a job stored without them) can find them among candidates.
    pub fn was_taken_with(&self, config: &PpoConfig) -> bool {
        self.fingerprint.config == digest(config)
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
        lengths.push(("weight curve point", self.weight_curve.width(), f.modules));
        if let Some((what, got, want)) = lengths.into_iter().find(|(_, got, want)| got != want) {
            return Err(bad_checkpoint(format!("{what}: {got} numbers where the fingerprint says {want}")));
        }
        if self.slots.iter().any(|s| s.task >= f.tasks) {
            return Err(bad_checkpoint(format!("a task index beyond the {} tasks", f.tasks)));
        }
        match self.episodes.inconsistency(f.tasks) {
            Some(reason) => Err(bad_checkpoint(format!("episodes: {reason}"))),
            None => Ok(()),
        }
    }

    /// Refuses a checkpoint of another setup, naming what differs.
    pub(super) fn check_fits(&self, setup: &Fingerprint) -> Result<()> {
        self.check()?;
        let diffs = self.fingerprint.differences(setup);
        if !diffs.is_empty() {
            return Err(bad_checkpoint(format!("it is from another setup: {}", diffs.join("; "))));
        }
        if setup.budget.reached(self.episodes(), self.steps) {
            return Err(bad_checkpoint("its run had already used up its budget"));
        }
        Ok(())
    }
}

pub(super) fn bad_checkpoint(reason: impl Into<String>) -> Error {
    Error::InvalidInput { field: "checkpoint".into(), reason: reason.into() }
}

/// What a checkpoint and the setup that resumes it must agree on: the sizes, the budget, the
/// seed, and digests of the hyperparameters and of the initial parameters and tasks.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct Fingerprint {
    /// Modules in the stack (frozen ones and the trained one).
    pub(super) modules: usize,
    /// Frozen modules.
    pub(super) frozen: usize,
    /// Whether a module is trained.
    pub(super) trainable: bool,
    /// Length of the flat trainable vector.
    pub(super) theta: usize,
    /// Whether `w` is learned.
    pub(super) learn_w: bool,
    /// [`PpoConfig::num_envs`]: the environment slots checkpointed (0 for remote games).
    pub(super) num_envs: usize,
    /// [`PpoConfig::num_steps`].
    pub(super) num_steps: usize,
    /// Tasks of the mask.
    pub(super) tasks: usize,
    /// Length of an observation.
    pub(super) observation_size: usize,
    /// Width of a module's output.
    pub(super) action_size: usize,
    /// [`Setup::budget`].
    pub(super) budget: Budget,
    /// [`Setup::seed`].
    pub(super) seed: u64,
    /// SHA-256 (hex) of the hyperparameters as JSON.
    pub(super) config: String,
    /// SHA-256 (hex) of the frozen modules, the initial trainable module, weights and log-std,
    /// `train_weights` and the tasks, as JSON.
    pub(super) initial: String,
}

impl Fingerprint {
    /// `slots`: the environment slots a checkpoint holds (`num_envs`, or 0 for a batch that
    /// checkpoints none).
    pub(super) fn of(
        setup: &Setup,
        slots: usize,
        theta: usize,
        learn_w: bool,
        observation_size: usize,
        action_size: usize,
    ) -> Self {
        let initial =
            (&setup.frozen, &setup.trainable, &setup.weights, &setup.log_std, setup.train_weights, &setup.tasks);
        Fingerprint {
            modules: setup.frozen.len() + usize::from(setup.trainable.is_some()),
            frozen: setup.frozen.len(),
            trainable: setup.trainable.is_some(),
            theta,
            learn_w,
            num_envs: slots,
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

/// One environment slot in a [`Checkpoint`] (see [`EnvBatch::snapshot`](super::EnvBatch::snapshot)):
/// the episode so far (task, return, length), which every batch has, and the slot's generator
/// and environment states, which a batch without them (a remote game) fills as it can and
/// checks in its [`EnvBatch::restore`](super::EnvBatch::restore).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlotState {
    /// The current episode's task.
    pub task: usize,
    /// Its return so far.
    #[serde(with = "packed::f32_bits")]
    pub ret: f32,
    /// Its length so far.
    pub len: u32,
    /// The slot's generator (resets and task draws).
    pub rng: Rng,
    /// [`Environment::snapshot`](crate::env::Environment::snapshot) of each task's environment.
    pub envs: Vec<EnvState>,
}

/// One [`Environment::snapshot`](crate::env::Environment::snapshot).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvState(#[serde(with = "packed::f64s")] pub Vec<f64>);

/// The Adam state in a [`Checkpoint`]: the step count and the moments of `theta`, then of `w`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct AdamState {
    pub(super) step: u64,
    pub(super) moments: Vec<AdamMoments>,
}

/// The first (`m`) and second (`v`) moment estimates of one variable.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct AdamMoments {
    #[serde(with = "packed::f32s")]
    pub(super) m: Vec<f32>,
    #[serde(with = "packed::f32s")]
    pub(super) v: Vec<f32>,
}

/// A format-1 checkpoint: every episode and every update's weights.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CheckpointV1 {
    format: u32,
    fingerprint: Fingerprint,
    #[serde(with = "packed::f32s")]
    theta: Vec<f32>,
    #[serde(with = "packed::f32s")]
    weights: Vec<f32>,
    adam: AdamState,
    policy_rng: Rng,
    slots: Vec<SlotState>,
    #[serde(with = "packed::f32s")]
    obs: Vec<f32>,
    #[serde(with = "packed::episodes")]
    episodes: VecDeque<Episode>,
    #[serde(with = "packed::history")]
    weight_history: Vec<(u64, Vec<f32>)>,
    steps: u64,
    elapsed: Duration,
}

impl CheckpointV1 {
    /// The checkpoint the run would have taken in this format: the episodes and weights go into
    /// the record and the curve as the run adds them. (The rest is checked afterwards.)
    fn converted(mut self) -> Result<Checkpoint> {
        let modules = self.fingerprint.modules;
        if let Some((_, w)) = self.weight_history.iter().find(|(_, w)| w.len() != modules) {
            let reason = format!("weight history entry: {} numbers where the fingerprint says {modules}", w.len());
            return Err(bad_checkpoint(reason));
        }
        let mut episodes = EpisodeRecord::default();
        episodes.add(self.episodes.make_contiguous(), u64::MAX);
        let mut weight_curve = Curve::new(modules);
        for (x, w) in &self.weight_history {
            weight_curve.push(*x, w);
        }
        let format = if self.format == 1 { CHECKPOINT_FORMAT } else { self.format };
        Ok(Checkpoint {
            format,
            fingerprint: self.fingerprint,
            theta: self.theta,
            weights: self.weights,
            adam: self.adam,
            policy_rng: self.policy_rng,
            slots: self.slots,
            obs: self.obs,
            episodes,
            weight_curve,
            steps: self.steps,
            elapsed: self.elapsed,
            norms: Normalisers::default(),
        })
    }
}
