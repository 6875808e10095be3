//! Training benchmarks: PPO throughput and sample efficiency (printed by `prrd bench train`).
use std::time::Instant;

use crate::algo;
use crate::env::EnvSpec;
use crate::error::Result;
use crate::ppo::{Budget, Episode, Hooks, Outcome, PpoConfig, TaskEnv};
use crate::stack::Stack;

/// CleanRL's `ppo.py` CartPole defaults: 4 envs x 128 steps, 4 epochs of 4 minibatches.
pub fn cleanrl_cartpole() -> PpoConfig {
    // CleanRL's entropy coefficient is constant; its learning rate and epochs are not ours.
    PpoConfig {
        num_envs: 4,
        num_steps: 128,
        entropy_anneal: 0.0,
        learning_rate: crate::ppo::CLEANRL_LEARNING_RATE,
        weight_lr_scale: 1.0,
        epochs: 4,
        ..PpoConfig::default()
    }
}

/// The CartPole task.
pub fn cartpole_task() -> TaskEnv {
    TaskEnv { name: "cartpole".into(), env: EnvSpec::new(crate::env::cartpole::ID) }
}

/// The Pendulum task (Gymnasium's Pendulum-v1 dynamics, continuous torque).
pub fn pendulum_task() -> TaskEnv {
    TaskEnv { name: "pendulum".into(), env: EnvSpec::new(crate::env::pendulum::ID) }
}

/// Result of one timed training run.
#[derive(Clone, Debug)]
pub struct Throughput {
    /// Environment steps taken.
    pub steps: u64,
    /// Wall time in seconds.
    pub seconds: f64,
    /// The episodes it finished.
    pub episodes: Vec<Episode>,
}

impl Throughput {
    /// Environment steps per second over the whole training loop.
    pub fn steps_per_sec(&self) -> f64 {
        self.steps as f64 / self.seconds.max(1e-9)
    }
}

/// Times a from-scratch PPO run of `budget` on `task` (whole loop: rollouts and updates).
pub fn time_training(task: &TaskEnv, cfg: &PpoConfig, budget: Budget, seed: u64) -> Result<Throughput> {
    timed(|hooks| algo::ppo_scratch(task, budget, seed, cfg, hooks))
}

/// Times a residual transfer of `stack` to `task` (frozen modules cached in the buffer).
pub fn time_transfer(stack: &Stack, task: &TaskEnv, cfg: &PpoConfig, budget: Budget, seed: u64) -> Result<Throughput> {
    timed(|hooks| algo::transfer_residual(stack, task, budget, seed, cfg, hooks))
}

/// Times one training, keeping its episodes.
fn timed(train: impl FnOnce(Hooks<'_>) -> Result<(Stack, Outcome)>) -> Result<Throughput> {
    let mut episodes = Vec::new();
    let mut keep = |finished: &[Episode]| episodes.extend_from_slice(finished);
    let t0 = Instant::now();
    let (_, o) = train(Hooks { episodes: Some(&mut keep), ..Hooks::default() })?;
    Ok(Throughput { steps: o.steps, seconds: t0.elapsed().as_secs_f64(), episodes })
}

/// Environment steps after which the 100-episode moving mean return first reaches `target`.
pub fn steps_to_mean(episodes: &[Episode], target: f32) -> Option<u64> {
    let mut steps = 0u64;
    let mut window = std::collections::VecDeque::with_capacity(100);
    let mut sum = 0.0f32;
    for e in episodes {
        steps += e.length as u64;
        window.push_back(e.ret);
        sum += e.ret;
        if window.len() > 100 {
            sum -= window.pop_front().unwrap_or(0.0);
        }
        if window.len() == 100 && sum / 100.0 >= target {
            return Some(steps);
        }
    }
    None
}
