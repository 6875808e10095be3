//! PPO on a batch whose size changes between rollouts and whose environments can stop stepping
//! in the middle of one (remote games attaching and detaching).
use std::sync::Arc;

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
    // Each rollout is told how many updates came before it.
    assert_eq!(updates, (0..updates.len() as u64).collect::<Vec<_>>());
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
