//! Collecting rollouts: the environments behind one narrow interface ([`EnvBatch`]), the local
//! implementation ([`LocalEnvs`]) and the rollout buffer.
use rand::Rng as _;

use super::checkpoint::{EnvState, SlotState, bad_checkpoint};
use super::normalisers::Normalisers;
use super::{Episode, TaskEnv, Trainer};
use crate::env::Environment;
use crate::error::{Error, Result};
use crate::mlp::{Mlp, Scratch};
use crate::rng::{Rng, Stream};
use crate::space::{Action, ActionSpace};
use crate::stack::{Distribution, combine};

/// What one step of every environment of an [`EnvBatch`] returned, in environment order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StepBatch {
    /// Each environment's (task-scaled) reward.
    pub rewards: Vec<f32>,
    /// Whether each environment's episode ended in a terminal state (no bootstrapping).
    pub terminated: Vec<bool>,
    /// Whether each environment's episode was cut off by a step limit.
    pub truncated: Vec<bool>,
    /// Row `i` (of `observation_size` numbers) is the observation environment `i` was cut off
    /// at when it was truncated, so that PPO can bootstrap from its value; other rows are
    /// unspecified.
    pub final_observations: Vec<f32>,
    /// The episodes that ended with this step.
    pub finished: Vec<Episode>,
    /// Whether each environment's step happened: a remote environment whose game detached
    /// steps no more in this rollout, and its rows from then on are left out of the update (its
    /// last valid step is bootstrapped as truncated). Always true for local environments.
    pub valid: Vec<bool>,
}

impl StepBatch {
    /// Room for `n` environments with observations of `observation_size`.
    pub fn new(n: usize, observation_size: usize) -> Self {
        StepBatch {
            rewards: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            final_observations: vec![0.0; n * observation_size],
            finished: Vec::new(),
            valid: vec![true; n],
        }
    }
}

/// A batch of environments stepped in lock-step: everything PPO needs to collect a rollout.
/// An environment whose episode ends starts the next one within the same [`step`](Self::step)
/// (its observation is then the new episode's first), choosing the episode's task itself.
pub trait EnvBatch: Send {
    /// How many environments step together (fixed between two [`begin_rollout`](Self::begin_rollout)s).
    fn num_envs(&self) -> usize;
    /// Called before each rollout, `updates` PPO updates into the run: a batch whose size
    /// changes (remote games attaching and leaving) settles it here, waiting if it must and
    /// stopping with [`Error::Cancelled`] within 100 ms once `cancelled` says so. Local
    /// environments have nothing to do.
    fn begin_rollout(&mut self, updates: u64, cancelled: &dyn Fn() -> bool) -> Result<()> {
        let _ = (updates, cancelled);
        Ok(())
    }
    /// Whether the batch always has `PpoConfig::num_envs` environments and checkpoints their
    /// state. A batch that is not (remote games) checkpoints nothing: episodes in flight are
    /// discarded at a resume.
    fn fixed_size(&self) -> bool {
        true
    }
    /// After [`begin_rollout`](Self::begin_rollout): for each environment of the rollout
    /// beginning, where it was in the rollout before (`None`: it is new), so that state kept per
    /// environment (reward scaling's running returns) follows it. `None`, the default: every
    /// environment kept its place.
    fn moved(&self) -> Option<Vec<Option<usize>>> {
        None
    }
    /// Length of one observation.
    fn observation_size(&self) -> usize;
    /// The action space every environment shares.
    fn action_space(&self) -> ActionSpace;
    /// The current observation of every environment, `num_envs * observation_size` numbers.
    fn observations(&self) -> &[f32];
    /// Applies one action per environment; an error stops the run.
    fn step(&mut self, actions: &[Action]) -> Result<&StepBatch>;
    /// The batch's state for a [`Checkpoint`](super::Checkpoint), one record per environment
    /// (the observations are [`observations`](Self::observations)).
    fn snapshot(&self) -> Vec<SlotState>;
    /// Puts the batch into the state `snapshot` returned, with these observations; refuses one it
    /// cannot be in with [`Error::InvalidInput`].
    fn restore(&mut self, slots: &[SlotState], observations: &[f32]) -> Result<()>;
}

/// One local environment slot: one environment per task, the current task, the episode so far.
struct Slot {
    envs: Vec<Box<dyn Environment>>,
    task: usize,
    ret: f32,
    len: u32,
    rng: Rng,
}

/// The local [`EnvBatch`]: `num_envs` slots, each holding one environment per task, drawing the
/// task of every episode uniformly; slot `i` draws from [`Stream::EnvSlot`]`(i)` of the seed.
pub struct LocalEnvs {
    slots: Vec<Slot>,
    observation_size: usize,
    action_space: ActionSpace,
    obs: Vec<f32>,
    out: StepBatch,
}

impl LocalEnvs {
    /// `num_envs` slots over `tasks` (which must share their spaces), each starting an episode.
    pub fn new(tasks: &[TaskEnv], num_envs: usize, seed: u64) -> Result<Self> {
        let first = tasks.first().ok_or_else(|| Error::param("tasks", "at least one task is needed"))?;
        let probe = first.env.make()?;
        let (observation_size, action_space) = (probe.observation_size(), probe.action_space());
        for t in tasks {
            let e = t.env.make()?;
            if e.observation_size() != observation_size || e.action_space() != action_space {
                return Err(Error::FailedPrecondition(format!(
                    "task {} has other spaces than task {}",
                    t.name, first.name
                )));
            }
        }
        let mut obs = vec![0.0f32; num_envs * observation_size];
        let mut slots = Vec::with_capacity(num_envs);
        for i in 0..num_envs {
            let o = &mut obs[i * observation_size..(i + 1) * observation_size];
            let envs = tasks.iter().map(|t| t.env.make()).collect::<Result<Vec<_>>>()?;
            let mut slot = Slot { envs, task: 0, ret: 0.0, len: 0, rng: Stream::EnvSlot(i as u64).rng(seed) };
            slot.task = slot.rng.random_range(0..tasks.len());
            slot.envs[slot.task].reset(&mut slot.rng, o);
            slots.push(slot);
        }
        let out = StepBatch::new(num_envs, observation_size);
        Ok(LocalEnvs { slots, observation_size, action_space, obs, out })
    }
}

impl EnvBatch for LocalEnvs {
    fn num_envs(&self) -> usize {
        self.slots.len()
    }

    fn observation_size(&self) -> usize {
        self.observation_size
    }

    fn action_space(&self) -> ActionSpace {
        self.action_space
    }

    fn observations(&self) -> &[f32] {
        &self.obs
    }

    fn step(&mut self, actions: &[Action]) -> Result<&StepBatch> {
        let size = self.observation_size;
        let out = &mut self.out;
        out.finished.clear();
        for (e, (slot, action)) in self.slots.iter_mut().zip(actions).enumerate() {
            // The trainer samples from the batch's own space; the environments would take
            // anything else as an idle move.
            debug_assert!(self.action_space.contains(action), "{action:?} is not in {:?}", self.action_space);
            let o = &mut self.obs[e * size..(e + 1) * size];
            let step = slot.envs[slot.task].step(action, &mut slot.rng, o);
            slot.ret += step.reward;
            slot.len += 1;
            out.rewards[e] = step.reward;
            out.terminated[e] = step.terminated;
            out.truncated[e] = step.truncated;
            if step.truncated {
                out.final_observations[e * size..(e + 1) * size].copy_from_slice(o);
            }
            if step.terminated || step.truncated {
                out.finished.push(Episode { task: slot.task, ret: slot.ret, length: slot.len });
                slot.ret = 0.0;
                slot.len = 0;
                slot.task = slot.rng.random_range(0..slot.envs.len());
                slot.envs[slot.task].reset(&mut slot.rng, o);
            }
        }
        Ok(&self.out)
    }

    fn snapshot(&self) -> Vec<SlotState> {
        self.slots
            .iter()
            .map(|s| SlotState {
                task: s.task,
                ret: s.ret,
                len: s.len,
                rng: s.rng.clone(),
                envs: s.envs.iter().map(|e| EnvState(e.snapshot())).collect(),
            })
            .collect()
    }

    fn restore(&mut self, slots: &[SlotState], observations: &[f32]) -> Result<()> {
        if slots.len() != self.slots.len() {
            return Err(bad_checkpoint(format!("{} slots for {} environments", slots.len(), self.slots.len())));
        }
        if observations.len() != self.obs.len() {
            let reason =
                format!("{} observation numbers where the environments have {}", observations.len(), self.obs.len());
            return Err(bad_checkpoint(reason));
        }
        for (i, (slot, st)) in self.slots.iter_mut().zip(slots).enumerate() {
            if st.envs.len() != slot.envs.len() || st.task >= slot.envs.len() {
                return Err(bad_checkpoint(format!("slot {i} is of another number of tasks")));
            }
            for (j, (env, snap)) in slot.envs.iter_mut().zip(&st.envs).enumerate() {
                env.restore(&snap.0).map_err(|e| bad_checkpoint(format!("slot {i}, task {j}: {e}")))?;
            }
            (slot.task, slot.ret, slot.len, slot.rng) = (st.task, st.ret, st.len, st.rng.clone());
        }
        self.obs.copy_from_slice(observations);
        Ok(())
    }
}

/// The rollout buffer (all row-major, `T * N` rows, step-major).
pub(super) struct Buffer {
    pub(super) obs: Vec<f32>,
    /// The frozen modules' outputs, `kf * width` numbers per row (cached: they never change).
    pub(super) frozen: Vec<f32>,
    pub(super) actions_i: Vec<i64>,
    pub(super) actions_f: Vec<f32>,
    pub(super) logp: Vec<f32>,
    pub(super) values: Vec<f32>,
    pub(super) rewards: Vec<f32>,
    pub(super) dones: Vec<f32>,
    /// Whether the row's step happened ([`StepBatch::valid`]).
    pub(super) valid: Vec<bool>,
}

impl Buffer {
    /// Room for `rows` samples.
    pub(super) fn new(rows: usize, obs_size: usize, frozen: usize, width: usize, continuous: bool) -> Self {
        Buffer {
            obs: vec![0.0; rows * obs_size],
            frozen: vec![0.0; rows * frozen * width],
            actions_i: vec![0; rows],
            actions_f: vec![0.0; if continuous { rows * width } else { 0 }],
            logp: vec![0.0; rows],
            values: vec![0.0; rows],
            rewards: vec![0.0; rows],
            dones: vec![0.0; rows],
            valid: vec![true; rows],
        }
    }
}

/// Reused room for the rollout's forward passes.
#[derive(Default)]
pub(super) struct Work {
    outs: Vec<Vec<f32>>,
    /// The step's observations as the trained module and the critic see them.
    normed: Vec<f32>,
    values: Vec<f32>,
    combined: Vec<f32>,
    actions: Vec<Action>,
    scratch: Scratch,
}

/// How a rollout ended.
pub(super) struct Collected {
    /// Steps (per environment) in the buffer.
    pub(super) filled: usize,
    /// The budget ran out.
    pub(super) budget_reached: bool,
}

impl Trainer {
    /// Collects up to `num_steps` steps of every environment with the current policy and
    /// weights `w_hat` into the buffer, stopping early once the budget is reached, and with
    /// [`Error::Cancelled`] (the buffer then half written) once `cancelled` says so.
    /// A step that no environment took (every remote game left) ends the rollout: it is
    /// collected again from [`EnvBatch::begin_rollout`], which waits for games, and no update is
    /// made of rows that did not happen.
    pub(super) fn collect_rollout(&mut self, w_hat: &[f32], cancelled: &dyn Fn() -> bool) -> Result<Collected> {
        let t_len = self.setup.config.num_steps;
        'rollout: loop {
            self.envs.begin_rollout(self.weight_curve.samples(), cancelled)?;
            if let Some(from) = self.envs.moved() {
                self.norm.follow(&from);
            }
            self.fit_buffer();
            for t in 0..t_len {
                super::stop_if(cancelled)?;
                self.act(t, w_hat);
                let step = self.envs.step(&self.work.actions)?;
                if !step.valid.iter().any(|v| *v) {
                    continue 'rollout;
                }
                let gamma = self.setup.config.gamma as f32;
                record_step(&mut self.buf, t, step, &self.policy.critic, &mut self.norm, gamma);
                let taken = self.episodes.add(&step.finished, self.setup.budget.episode_cap());
                self.finished.extend_from_slice(&step.finished[..taken]);
                self.steps += step.valid.iter().filter(|v| **v).count() as u64;
                if self.setup.budget.reached(self.episodes.count(), self.steps) {
                    return Ok(Collected { filled: t + 1, budget_reached: true });
                }
            }
            return Ok(Collected { filled: t_len, budget_reached: false });
        }
    }

    /// A buffer of `num_envs * num_steps` rows for the rollout starting (the batch's size may
    /// have changed since the last one; local batches keep theirs).
    fn fit_buffer(&mut self) {
        let rows = self.envs.num_envs() * self.setup.config.num_steps;
        if self.buf.valid.len() != rows {
            let continuous = matches!(self.space, ActionSpace::Continuous { .. });
            let (obs_size, kf) = (self.envs.observation_size(), self.setup.frozen.len());
            self.buf = Buffer::new(rows, obs_size, kf, self.width(), continuous);
        }
    }

    /// Step `t`'s observations, frozen outputs, values and sampled actions (into `work.actions`).
    fn act(&mut self, t: usize, w_hat: &[f32]) {
        let (n, obs_size, width) = (self.envs.num_envs(), self.envs.observation_size(), self.width());
        let (kf, base) = (self.setup.frozen.len(), t * n);
        let obs = self.envs.observations();
        let (buf, work, policy) = (&mut self.buf, &mut self.work, &self.policy);
        // Frozen modules see the observations as they are (through their own input
        // normalisation); the trained module and the critic see them through the run's.
        work.normed.clear();
        work.normed.extend_from_slice(obs);
        // A row whose last step did not happen (its game detached) repeats a stale observation:
        // it stays out of the running statistics. A rollout's first step has only live rows.
        let last = t.checked_sub(1).map(|p| &buf.valid[p * n..(p + 1) * n]);
        self.norm.observe(&mut work.normed, |e| last.is_none_or(|v| v[e]));
        buf.obs[base * obs_size..(base + n) * obs_size].copy_from_slice(&work.normed);
        work.outs.resize(kf + usize::from(policy.module.is_some()), Vec::new());
        for (k, m) in self.setup.frozen.iter().enumerate() {
            m.forward(obs, n, &mut work.outs[k], &mut work.scratch);
        }
        if let Some(m) = &policy.module {
            m.forward(&work.normed, n, &mut work.outs[kf], &mut work.scratch);
        }
        for (k, out_k) in work.outs.iter().enumerate().take(kf) {
            for e in 0..n {
                let dst = ((base + e) * kf + k) * width;
                buf.frozen[dst..dst + width].copy_from_slice(&out_k[e * width..(e + 1) * width]);
            }
        }
        let refs: Vec<&[f32]> = work.outs.iter().map(Vec::as_slice).collect();
        work.combined.resize(n * width, 0.0);
        combine(w_hat, &refs, &mut work.combined);
        policy.critic.forward(&work.normed, n, &mut work.values, &mut work.scratch);
        work.actions.clear();
        for e in 0..n {
            let row = base + e;
            let dist = Distribution::for_space(self.space, &work.combined[e * width..(e + 1) * width], &policy.log_std);
            let action = dist.sample(&mut self.policy_rng);
            buf.logp[row] = dist.log_prob(&action);
            buf.values[row] = work.values[e];
            match &action {
                Action::Discrete(a) => buf.actions_i[row] = *a as i64,
                Action::Continuous(x) => buf.actions_f[row * width..(row + 1) * width].copy_from_slice(x),
            }
            work.actions.push(action);
        }
    }
}

/// Step `t`'s (scaled) rewards and episode ends, bootstrapping through time limits.
fn record_step(buf: &mut Buffer, t: usize, step: &StepBatch, critic: &Mlp, norm: &mut Normalisers, gamma: f32) {
    let n = step.rewards.len();
    let obs_size = step.final_observations.len() / n.max(1);
    let (mut v, mut scratch) = (Vec::new(), Scratch::default());
    let mut rewards = step.rewards.clone();
    let ended: Vec<bool> = step.terminated.iter().zip(&step.truncated).map(|(a, b)| *a || *b).collect();
    norm.scale_rewards(&mut rewards, &ended, &step.valid, gamma);
    for (e, mut reward) in rewards.into_iter().enumerate() {
        let row = t * n + e;
        if step.truncated[e] && !step.terminated[e] {
            // Bootstrap through a time limit: the episode did not really end.
            let mut last = step.final_observations[e * obs_size..(e + 1) * obs_size].to_vec();
            norm.normalise(&mut last);
            critic.forward(&last, 1, &mut v, &mut scratch);
            reward += gamma * v[0];
        }
        buf.rewards[row] = reward;
        buf.dones[row] = if step.terminated[e] || step.truncated[e] { 1.0 } else { 0.0 };
        buf.valid[row] = step.valid[e];
    }
}
