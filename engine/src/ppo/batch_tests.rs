//! PPO on a batch whose size changes between rollouts and whose environments can stop stepping
//! in the middle of one (remote games attaching and detaching).
use std::sync::Arc;
use std::time::Duration;

use super::*;
use crate::bench::cartpole_task;
use crate::space::Action;

/// What a [`Varying`] batch saw: (valid steps, the `updates` of each `begin_rollout`).
type Seen = Arc<std::sync::Mutex<(u64, Vec<u64>)>>;

/// Local CartPoles of which `sizes[k]` step in rollout `k` (cycling); from step `cut` of each
/// rollout on, environment 0 does not step (invalid, with a NaN reward that must not be used,
/// and, with `stale`, an observation of that value, as a detached game's row keeps one).
struct Varying {
    inner: LocalEnvs,
    stale: Option<f32>,
    obs: Vec<f32>,
    sizes: Vec<usize>,
    n: usize,
    t: usize,
    cut: usize,
    out: StepBatch,
    /// (valid steps, the `updates` of each `begin_rollout`), for the test to read.
    seen: Seen,
}

impl EnvBatch for Varying {
    fn num_envs(&self) -> usize {
        self.n
    }
    fn observation_size(&self) -> usize {
        4
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 2 }
    }
    fn observations(&self) -> &[f32] {
        &self.obs[..self.n * 4]
    }
    fn begin_rollout(&mut self, updates: u64, _: &dyn Fn() -> bool) -> Result<()> {
        let mut seen = self.seen.lock().unwrap();
        seen.1.push(updates);
        self.n = self.sizes[seen.1.len() % self.sizes.len()];
        self.t = 0;
        self.obs = self.inner.observations().to_vec();
        Ok(())
    }
    fn fixed_size(&self) -> bool {
        false
    }
    fn step(&mut self, actions: &[Action]) -> Result<&StepBatch> {
        assert_eq!(actions.len(), self.n, "one action per environment of this rollout");
        let mut all = actions.to_vec();
        all.resize(self.inner.num_envs(), Action::Discrete(0));
        let step = self.inner.step(&all)?;
        let mut out = StepBatch::new(self.n, 4);
        out.rewards.copy_from_slice(&step.rewards[..self.n]);
        out.terminated.copy_from_slice(&step.terminated[..self.n]);
        out.truncated.copy_from_slice(&step.truncated[..self.n]);
        out.final_observations.copy_from_slice(&step.final_observations[..self.n * 4]);
        out.finished = step.finished.clone();
        self.obs = self.inner.observations().to_vec();
        if self.t >= self.cut {
            out.valid[0] = false;
            out.rewards[0] = f32::NAN;
            if let Some(v) = self.stale {
                self.obs[..4].fill(v);
            }
        }
        self.seen.lock().unwrap().0 += out.valid.iter().filter(|v| **v).count() as u64;
        self.t += 1;
        self.out = out;
        Ok(&self.out)
    }
    fn snapshot(&self) -> Vec<SlotState> {
        Vec::new()
    }
    fn restore(&mut self, _: &[SlotState], _: &[f32]) -> Result<()> {
        Ok(())
    }
}

/// A run's setup on CartPole over 3 environments, of `cfg`, for 300 steps.
fn setup(cfg: &PpoConfig) -> Setup {
    Setup {
        frozen: vec![],
        trainable: Some(Mlp::orthogonal(&[4, 8, 2], 0.01, cfg.activation, &mut Stream::ModuleInit.rng(1))),
        weights: vec![1.0],
        train_weights: false,
        log_std: None,
        tasks: vec![cartpole_task()],
        budget: Budget::Steps(300),
        seed: 1,
        config: cfg.clone(),
    }
}

/// Environments of `setup` of which 2, 3, 1 step in turn, environment 0 stopping at step 5.
fn varying(setup: &Setup, stale: Option<f32>) -> (Varying, Seen) {
    let inner = LocalEnvs::new(&setup.tasks, 3, 1).unwrap();
    let seen: Seen = Arc::default();
    let (sizes, obs, out) = (vec![2, 3, 1], Vec::new(), StepBatch::default());
    (Varying { inner, stale, obs, sizes, n: 0, t: 0, cut: 5, out, seen: Arc::clone(&seen) }, seen)
}

#[test]
fn a_batch_may_change_size_and_lose_environments_mid_rollout() {
    let cfg =
        PpoConfig { num_envs: 3, num_steps: 16, epochs: 2, minibatches: 4, hidden: vec![8], ..PpoConfig::default() };
    let setup = setup(&cfg);
    let (envs, seen) = varying(&setup, None);
    let mut checkpoints = Vec::new();
    let mut on_checkpoint = |c: &Checkpoint| checkpoints.push(c.clone());
    let hooks = Hooks { checkpoint: Some(&mut on_checkpoint), ..Hooks::default() };
    // NaN rewards of the rows that did not happen must never reach the update: the run would
    // end with `diverged`.
    let outcome = Trainer::with_envs(setup, Box::new(envs)).unwrap().run(hooks).unwrap();
    let (valid_steps, updates) = seen.lock().unwrap().clone();
    // Steps are the valid ones only, and the budget stops the run within one step.
    assert_eq!(outcome.steps, valid_steps);
    assert!((300..303).contains(&outcome.steps), "{}", outcome.steps);
    // Each rollout is told how many updates came before it: a rollout that lost its only
    // environment (a size of 1, cut at step 5) is collected again, after no update.
    assert_eq!(updates[0], 0);
    assert!(updates.windows(2).all(|w| w[1] == w[0] || w[1] == w[0] + 1), "{updates:?}");
    assert!(updates.windows(2).any(|w| w[1] == w[0]), "{updates:?}");
    assert!(updates.len() > 5);
    // A batch of changing size checkpoints no slot and no observation.
    assert!(!checkpoints.is_empty());
    assert!(checkpoints.iter().all(|c| c.slots.is_empty() && c.obs.is_empty()));
}

#[test]
fn the_stale_observations_of_environments_that_stopped_stay_out_of_the_normalisation() {
    let cfg = PpoConfig {
        num_envs: 3,
        num_steps: 16,
        epochs: 2,
        minibatches: 4,
        hidden: vec![8],
        normalize_observations: Some(true),
        ..PpoConfig::default()
    };
    let setup = setup(&cfg);
    // A detached game's rows keep its last observation; here a value no CartPole reaches.
    let (envs, _) = varying(&setup, Some(1.0e6));
    let outcome = Trainer::with_envs(setup, Box::new(envs)).unwrap().run(Hooks::default()).unwrap();
    let norm = outcome.trainable.and_then(|m| m.input_norm).expect("observations are normalised");
    assert!(norm.mean.iter().all(|m| m.abs() < 10.0), "stale rows entered the statistics: mean {:?}", norm.mean);
    assert!(norm.std.iter().all(|s| *s < 10.0), "stale rows entered the statistics: std {:?}", norm.std);
}

/// Environments that never end an episode, environment `id` paying `10^id` a step, with zero
/// observations. The batch steps the environments `layouts[k]` (by id) in rollout `k` (the
/// last layout from then on), and says where each was before ([`EnvBatch::moved`]); in rollout
/// `k`, environment `id` stops stepping at step `cut[k]` when given (a detached game).
struct Scripted {
    layouts: Vec<Vec<usize>>,
    cuts: Vec<Option<(usize, usize)>>,
    rollout: usize,
    live: Vec<usize>,
    before: Vec<usize>,
    t: usize,
    obs: Vec<f32>,
    out: StepBatch,
    /// Steps taken in each rollout, for the test to read.
    steps: Arc<std::sync::Mutex<Vec<usize>>>,
}

impl Scripted {
    fn new(layouts: Vec<Vec<usize>>, cuts: Vec<Option<(usize, usize)>>) -> (Self, Arc<std::sync::Mutex<Vec<usize>>>) {
        let steps = Arc::default();
        let s = Scripted {
            layouts,
            cuts,
            rollout: 0,
            live: Vec::new(),
            before: Vec::new(),
            t: 0,
            obs: Vec::new(),
            out: StepBatch::default(),
            steps: Arc::clone(&steps),
        };
        (s, steps)
    }
}

impl EnvBatch for Scripted {
    fn num_envs(&self) -> usize {
        self.live.len()
    }
    fn observation_size(&self) -> usize {
        4
    }
    fn action_space(&self) -> ActionSpace {
        ActionSpace::Discrete { n: 2 }
    }
    fn observations(&self) -> &[f32] {
        &self.obs
    }
    fn begin_rollout(&mut self, _: u64, _: &dyn Fn() -> bool) -> Result<()> {
        self.before = std::mem::take(&mut self.live);
        self.live = self.layouts[self.rollout.min(self.layouts.len() - 1)].clone();
        self.obs = vec![0.0; self.live.len() * 4];
        self.steps.lock().unwrap().push(0);
        self.rollout += 1;
        self.t = 0;
        Ok(())
    }
    fn fixed_size(&self) -> bool {
        false
    }
    fn moved(&self) -> Option<Vec<Option<usize>>> {
        Some(self.live.iter().map(|id| self.before.iter().position(|b| b == id)).collect())
    }
    fn step(&mut self, actions: &[Action]) -> Result<&StepBatch> {
        assert_eq!(actions.len(), self.live.len());
        let mut out = StepBatch::new(self.live.len(), 4);
        for (e, id) in self.live.iter().enumerate() {
            out.rewards[e] = 10f32.powi(*id as i32);
        }
        if let Some((id, at)) = self.cuts.get(self.rollout - 1).copied().flatten()
            && self.t >= at
            && let Some(e) = self.live.iter().position(|l| *l == id)
        {
            out.valid[e] = false;
            out.rewards[e] = 0.0;
        }
        self.t += 1;
        *self.steps.lock().unwrap().last_mut().unwrap() += 1;
        self.out = out;
        Ok(&self.out)
    }
    fn snapshot(&self) -> Vec<SlotState> {
        Vec::new()
    }
    fn restore(&mut self, _: &[SlotState], _: &[f32]) -> Result<()> {
        Ok(())
    }
}

/// The running discounted return of `n` steps of reward `r`, as reward scaling computes it.
fn discounted(r: f64, n: usize, gamma: f64) -> f64 {
    (0..n).fold(0.0, |g, _| g * gamma + r)
}

#[test]
fn reward_scaling_follows_each_environment_when_one_in_the_middle_leaves() {
    let cfg = PpoConfig {
        num_envs: 3,
        num_steps: 8,
        epochs: 1,
        minibatches: 1,
        hidden: vec![8],
        scale_rewards: Some(true),
        ..PpoConfig::default()
    };
    // As the rollout applies it: in f32.
    let gamma = f64::from(cfg.gamma as f32);
    let setup = Setup { budget: Budget::Steps(3 * 8 + 2 * 8 * 2), ..setup(&cfg) };
    // Environments 0, 1, 2, then 1 (in the middle) leaves: 0 and 2 step on, at new places.
    let (envs, _) = Scripted::new(vec![vec![0, 1, 2], vec![0, 2]], vec![]);
    let mut checkpoints = Vec::new();
    let mut on_checkpoint = |c: &Checkpoint| checkpoints.push(c.clone());
    let hooks = Hooks { checkpoint: Some(&mut on_checkpoint), checkpoint_every: Duration::ZERO, ..Hooks::default() };
    Trainer::with_envs(setup, Box::new(envs)).unwrap().run(hooks).unwrap();
    let returns = |k: usize| checkpoints[k].norms.rewards.as_ref().expect("rewards are scaled").returns().to_vec();
    let want = [discounted(1.0, 8, gamma), discounted(10.0, 8, gamma), discounted(100.0, 8, gamma)];
    assert_eq!(returns(0), want);
    // After the second rollout each environment's return is its own, 16 steps long.
    let want = [discounted(1.0, 16, gamma), discounted(100.0, 16, gamma)];
    let got = returns(1);
    assert_eq!(got.len(), 2);
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() <= 1e-9 * w, "returns {got:?}, each environment's own {want:?}");
    }
}

#[test]
fn a_rollout_that_lost_every_environment_is_collected_again_and_makes_no_update() {
    let cfg =
        PpoConfig { num_envs: 1, num_steps: 8, epochs: 1, minibatches: 1, hidden: vec![8], ..PpoConfig::default() };
    let setup = Setup { budget: Budget::Steps(3 + 8 * 3), ..setup(&cfg) };
    // The only environment leaves at step 3 of the first rollout; the next rollout has it again.
    let (envs, steps) = Scripted::new(vec![vec![0]], vec![Some((0, 3))]);
    let mut reports = Vec::new();
    let mut on_progress = |p: &Progress| reports.push(p.steps);
    let hooks = Hooks { progress: Some(&mut on_progress), ..Hooks::default() };
    let outcome = Trainer::with_envs(setup, Box::new(envs)).unwrap().run(hooks).unwrap();
    let steps = steps.lock().unwrap().clone();
    // The rollout stopped at the first step no environment took, and began again.
    assert_eq!(steps[0], 4, "steps of each rollout: {steps:?}");
    // Every update had a whole rollout of steps taken: none was made of the empty one.
    assert!(reports.first().is_some_and(|s| *s >= 3 + 8), "steps at each update: {reports:?}");
    assert_eq!(outcome.steps, 3 + 8 * 3);
}
