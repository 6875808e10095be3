//! Evaluation of a task: episodes played with its most likely action (greedy, what a game asking
//! `GetAction` with `greedy` gets) or with actions sampled from its distribution, as `prrd eval`
//! plays them and as every experiment and training job reports at its end.
use serde::{Deserialize, Serialize};

use crate::env::{EnvSpec, Rng};
use crate::error::{Error, Result};
use crate::rng::Stream;
use crate::space::Action;
use crate::stack::{Distribution, Stack};

/// Episodes each of the evaluations that end an experiment's run or a job.
pub const EPISODES: u64 = 100;

/// Plays `episodes` episodes of `spec`, the environment's resets seeded with `seed`, asking `act`
/// for each step's action given the observation, the episode and the step (both from 0);
/// returns the episodes' returns.
pub fn play<E: From<Error>>(
    spec: &EnvSpec,
    episodes: u64,
    seed: u64,
    mut act: impl FnMut(&[f32], u64, u64) -> std::result::Result<Action, E>,
) -> std::result::Result<Vec<f64>, E> {
    use rand::SeedableRng as _;
    let mut env = spec.make()?;
    let mut rng = Rng::seed_from_u64(seed);
    let mut obs = vec![0.0f32; env.observation_size()];
    let mut returns = Vec::new();
    for episode in 0..episodes {
        env.reset(&mut rng, &mut obs);
        let mut ret = 0.0f32;
        for step in 0u64.. {
            let action = act(&obs, episode, step)?;
            let s = env.step(&action, &mut rng, &mut obs);
            ret += s.reward;
            if s.terminated || s.truncated {
                break;
            }
        }
        returns.push(f64::from(ret));
    }
    Ok(returns)
}

/// The environment to evaluate a task on: the one the model's provenance `recorded` for it,
/// unless `env` names another; `params` (`NAME=VALUE` of the flag `--param`) over the recorded
/// parameters (those of `env`'s alone when it names another environment). Checked.
pub fn environment(recorded: Option<&EnvSpec>, env: Option<&str>, params: &[String]) -> Result<EnvSpec> {
    let base = match (recorded, env) {
        (Some(r), None) => r.clone(),
        (Some(r), Some(id)) if r.id == id => r.clone(),
        (_, Some(id)) => EnvSpec::new(id),
        (None, None) => {
            return Err(Error::InvalidInput {
                field: "--env".into(),
                reason: "the model's provenance records no environment for the task: give --env".into(),
            });
        }
    };
    let spec = base
        .with_params("--param", params)
        .map_err(|e| Error::InvalidInput { field: format!("{} {}", e.flag, e.arg), reason: e.reason.into() })?;
    spec.make()?;
    Ok(spec)
}

/// The returns of `episodes` episodes of `task` of `stack` on `spec` with the engine's forward
/// pass: greedy, or sampled (from [`Stream::Evaluation`] of `seed`).
pub fn returns(stack: &Stack, task: &str, spec: &EnvSpec, episodes: u64, seed: u64, greedy: bool) -> Result<Vec<f64>> {
    policy_returns(spec, episodes, seed, greedy, &mut stack_policy(stack, task)?)
}

/// A policy's step: `act(observation, episode, step, greedy, rng)` gives the action, the most
/// likely one when `greedy`, else one sampled with `rng`.
pub trait Policy: FnMut(&[f32], u64, u64, bool, &mut Rng) -> Result<Action> {}
impl<F: FnMut(&[f32], u64, u64, bool, &mut Rng) -> Result<Action>> Policy for F {}

/// `task` of `stack` with the engine's forward pass, as a [`Policy`].
fn stack_policy<'a>(stack: &'a Stack, task: &'a str) -> Result<impl Policy + 'a> {
    let log_std = stack.task(task)?.log_std.clone().unwrap_or_default();
    Ok(move |obs: &[f32], _: u64, _: u64, greedy: bool, rng: &mut Rng| {
        let out = stack.forward(task, obs, 1)?;
        let dist = Distribution::for_space(stack.action_space, &out, &log_std);
        Ok(if greedy { dist.mode() } else { dist.sample(rng) })
    })
}

/// The returns of `episodes` episodes of `spec` played by `act`, greedy or sampled (from
/// [`Stream::Evaluation`] of `seed`).
fn policy_returns(spec: &EnvSpec, episodes: u64, seed: u64, greedy: bool, act: &mut impl Policy) -> Result<Vec<f64>> {
    let mut rng = Stream::Evaluation.rng(seed);
    play(spec, episodes, seed, |obs, e, t| act(obs, e, t, greedy, &mut rng))
}

/// Greedy and sampled mean returns of any policy `act` over `episodes` episodes each (the
/// same resets for both): what [`evaluate_episodes`] does for a stack's task, and the
/// experiment for the baselines' final policies.
pub fn evaluate_policy(spec: &EnvSpec, seed: u64, episodes: u64, mut act: impl Policy) -> Result<Evaluation> {
    let mut mean = |greedy| -> Result<f64> {
        let r = policy_returns(spec, episodes, seed, greedy, &mut act)?;
        Ok(r.iter().sum::<f64>() / r.len().max(1) as f64)
    };
    Ok(Evaluation { greedy: mean(true)?, sampled: mean(false)?, episodes })
}

/// Greedy and sampled mean returns of one task.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// Mean return with the most likely action.
    pub greedy: f64,
    /// Mean return with sampled actions.
    pub sampled: f64,
    /// Episodes each.
    pub episodes: u64,
}

/// Both evaluations of `task` over [`EPISODES`] episodes each (the same resets for both).
pub fn evaluate(stack: &Stack, task: &str, spec: &EnvSpec, seed: u64) -> Result<Evaluation> {
    evaluate_episodes(stack, task, spec, seed, EPISODES)
}

/// Both evaluations of `task` over `episodes` episodes each (the same resets for both).
pub fn evaluate_episodes(stack: &Stack, task: &str, spec: &EnvSpec, seed: u64, episodes: u64) -> Result<Evaluation> {
    evaluate_policy(spec, seed, episodes, stack_policy(stack, task)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::fetch_the_key;
    use crate::space::ActionSpace;
    use crate::stack::{Module, Task};

    /// A one-module stack whose only module always prefers `action` (a zero network with a bias).
    fn always(action: usize) -> Stack {
        let mut stack = Stack::new(fetch_the_key::OBS_SIZE, ActionSpace::Discrete { n: 4 });
        let mut bias = vec![0.0; 4];
        bias[action] = 3.0;
        let (input, output) = (fetch_the_key::OBS_SIZE, 4);
        let layer = crate::mlp::Layer { input, output, weight: vec![0.0; input * output], bias };
        let mlp = crate::mlp::Mlp { layers: vec![layer], activation: crate::mlp::Activation::Tanh, input_norm: None };
        stack.push_module(Module { level: 0, id: "L0".into(), mask: vec!["t".into()], mlp });
        stack.set_task(Task { name: "t".into(), weights: vec![1.0], log_std: None });
        stack
    }

    #[test]
    fn greedy_follows_the_mode_and_sampling_does_not() {
        let spec = EnvSpec::new(fetch_the_key::ID).with("keys", 1).with("max_steps", 30);
        // Always up: the agent ends against the top wall, never scoring.
        let up = always(fetch_the_key::UP);
        let greedy = returns(&up, "t", &spec, 20, 3, true).unwrap();
        assert_eq!(greedy, vec![0.0; 20]);
        // Sampled, softmax(3, 0, 0, 0) still moves the other ways now and then: the agent leaves
        // the top row, which greedy never does; the same seed gives the same returns.
        let mut seen_moves = std::collections::HashSet::new();
        let mut rng = Stream::Evaluation.rng(3);
        let logits = up.forward("t", &[0.0; fetch_the_key::OBS_SIZE], 1).unwrap();
        for _ in 0..200 {
            seen_moves.insert(format!("{:?}", Distribution::for_space(up.action_space, &logits, &[]).sample(&mut rng)));
        }
        assert!(seen_moves.len() > 1);
        assert_eq!(returns(&up, "t", &spec, 5, 9, false).unwrap(), returns(&up, "t", &spec, 5, 9, false).unwrap());
        let e = evaluate(&up, "t", &spec, 0).unwrap();
        assert_eq!((e.greedy, e.episodes), (0.0, EPISODES));
        assert!(returns(&up, "missing", &spec, 1, 0, true).is_err(), "an unknown task is an error");
    }
}
