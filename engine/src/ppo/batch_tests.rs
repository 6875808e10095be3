//! PPO on a batch whose size changes between rollouts and whose environments can stop stepping
//! in the middle of one (remote games attaching and detaching).
use std::sync::Arc;

use super::*;
use crate::bench::cartpole_task;
use crate::space::Action;

/// Local CartPoles of which `sizes[k]` step in rollout `k` (cycling); from step `cut` of each
/// rollout on, environment 0 does not step (invalid, with a NaN reward that must not be used).
struct Varying {
    inner: LocalEnvs,
    sizes: Vec<usize>,
    n: usize,
    t: usize,
    cut: usize,
    out: StepBatch,
    /// (valid steps, the `updates` of each `begin_rollout`), for the test to read.
    seen: std::sync::Arc<std::sync::Mutex<(u64, Vec<u64>)>>,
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
        &self.inner.observations()[..self.n * 4]
    }
    fn begin_rollout(&mut self, updates: u64, _: &dyn Fn() -> bool) -> Result<()> {
        let mut seen = self.seen.lock().unwrap();
        seen.1.push(updates);
        self.n = self.sizes[seen.1.len() % self.sizes.len()];
        self.t = 0;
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
        if self.t >= self.cut {
            out.valid[0] = false;
            out.rewards[0] = f32::NAN;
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

#[test]
fn a_batch_may_change_size_and_lose_environments_mid_rollout() {
    let cfg =
        PpoConfig { num_envs: 3, num_steps: 16, epochs: 2, minibatches: 4, hidden: vec![8], ..PpoConfig::default() };
    let setup = Setup {
        frozen: vec![],
        trainable: Some(Mlp::orthogonal(&[4, 8, 2], 0.01, cfg.activation, &mut Stream::ModuleInit.rng(1))),
        weights: vec![1.0],
        train_weights: false,
        log_std: None,
        tasks: vec![cartpole_task()],
        budget: Budget::Steps(300),
        seed: 1,
        config: cfg.clone(),
    };
    let inner = LocalEnvs::new(&setup.tasks, 3, 1).unwrap();
    let seen = std::sync::Arc::default();
    let sizes = vec![2, 3, 1];
    let envs = Varying { inner, sizes, n: 0, t: 0, cut: 5, out: StepBatch::default(), seen: Arc::clone(&seen) };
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
