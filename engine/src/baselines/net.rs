//! What the three baselines share: policies as lists of `tch` leaf tensors (so that MAML can
//! differentiate through an inner step), whole-episode rollouts with a plain-Rust copy of a
//! policy, discounted returns and the policy-gradient loss.
use tch::{Kind, Tensor};

use crate::env::{Environment, Rng};
use crate::error::{Error, Result};
use crate::mlp::{Activation, Layer, Mlp};
use crate::ppo::{Episode, TaskEnv};
use crate::space::{Action, ActionSpace};
use crate::stack::Distribution;
use crate::torch::to_vec;

/// An MLP's parameters as `[w0, b0, w1, b1, ...]` (`w` is `[output, input]`), tanh between layers.
pub type Params = Vec<Tensor>;

/// Orthogonal initialisation (as every module of the engine), as trainable leaf tensors.
pub fn init(sizes: &[usize], out_gain: f32, rng: &mut Rng) -> Params {
    from_mlp(&Mlp::orthogonal(sizes, out_gain, Activation::Tanh, rng))
}

/// `mlp` as trainable leaf tensors.
pub fn from_mlp(mlp: &Mlp) -> Params {
    mlp.layers
        .iter()
        .flat_map(|l| {
            let w = Tensor::from_slice(&l.weight).view([l.output as i64, l.input as i64]);
            [w.set_requires_grad(true), Tensor::from_slice(&l.bias).set_requires_grad(true)]
        })
        .collect()
}

/// Forward pass of `[batch, input]` rows through `params`, with gradients.
pub fn forward(params: &[Tensor], x: &Tensor) -> Tensor {
    let n = params.len() / 2;
    let mut h = x.shallow_clone();
    for i in 0..n {
        h = h.linear(&params[2 * i], Some(&params[2 * i + 1]));
        if i + 1 < n {
            h = h.tanh();
        }
    }
    h
}

/// A plain-Rust copy of `params` (the fast path for rollouts).
pub fn to_mlp(params: &[Tensor]) -> Mlp {
    let layers = params
        .chunks_exact(2)
        .map(|wb| {
            let (output, input) = (wb[0].size()[0] as usize, wb[0].size()[1] as usize);
            Layer { input, output, weight: to_vec(&wb[0].detach()), bias: to_vec(&wb[1].detach()) }
        })
        .collect();
    Mlp { layers, activation: Activation::Tanh, input_norm: None }
}

/// Every number of `params`, bit for bit (for tests of what changed).
pub fn bits(params: &[Tensor]) -> Vec<u32> {
    params.iter().flat_map(|p| to_vec(&p.detach())).map(f32::to_bits).collect()
}

/// Detached copies of `params` that are trainable leaves again.
pub fn leaves(params: &[Tensor]) -> Params {
    params.iter().map(|p| p.detach().copy().set_requires_grad(true)).collect()
}

/// Samples an index from `logits` and returns it with its log-probability.
pub fn sample(logits: &[f32], rng: &mut Rng) -> (usize, f32) {
    let d = Distribution::Categorical { logits };
    let a = match d.sample(rng) {
        Action::Discrete(i) => i,
        Action::Continuous(_) => 0,
    };
    (a, d.log_prob(&Action::Discrete(a)))
}

/// log pi(a | s) per row of `[batch, n]` logits and `[batch]` actions.
pub fn log_probs(logits: &Tensor, actions: &Tensor) -> Tensor {
    logits.log_softmax(-1, Kind::Float).gather(1, &actions.unsqueeze(1), false).squeeze_dim(1)
}

/// One task's environment and the generator of its resets.
pub struct TaskRunner {
    /// The task.
    pub task: TaskEnv,
    env: Box<dyn Environment>,
    rng: Rng,
    /// The observation size.
    pub obs_size: usize,
    /// The action space.
    pub space: ActionSpace,
    /// Environment steps played so far.
    pub steps: u64,
}

impl TaskRunner {
    /// The environment of `task`, its resets drawn from `rng`; only discrete action spaces
    /// (MAML's and MAESN's policies are categorical).
    pub fn new(task: &TaskEnv, rng: Rng) -> Result<Self> {
        let r = Self::any_space(task, rng)?;
        if !matches!(r.space, ActionSpace::Discrete { .. }) {
            return Err(Error::FailedPrecondition(format!(
                "task {}: this meta-learning baseline needs a discrete action space",
                task.name
            )));
        }
        Ok(r)
    }

    /// The environment of `task`, its resets drawn from `rng`, whatever its action space (MLSH:
    /// categorical or Gaussian sub-policies).
    pub fn any_space(task: &TaskEnv, rng: Rng) -> Result<Self> {
        let env = task.env.make()?;
        let space = env.action_space();
        Ok(TaskRunner { task: task.clone(), obs_size: env.observation_size(), env, rng, space, steps: 0 })
    }

    /// Plays one episode, `act(observation, step)` choosing every action; returns the rewards.
    pub fn play(&mut self, mut act: impl FnMut(&[f32], usize) -> Action) -> Vec<f32> {
        let mut obs = vec![0.0f32; self.obs_size];
        self.env.reset(&mut self.rng, &mut obs);
        let mut rewards = Vec::new();
        loop {
            let a = act(&obs, rewards.len());
            let step = self.env.step(&a, &mut self.rng, &mut obs);
            self.steps += 1;
            rewards.push(step.reward);
            if step.terminated || step.truncated {
                return rewards;
            }
        }
    }

    /// Plays one episode of discrete actions, `act(observation, step)` choosing every action.
    pub fn episode(&mut self, mut act: impl FnMut(&[f32], usize) -> usize) -> Trajectory {
        let mut t = Trajectory::default();
        let (obs, actions) = (&mut t.obs, &mut t.actions);
        t.rewards = self.play(|o, step| {
            let a = act(o, step);
            obs.extend_from_slice(o);
            actions.push(a as i64);
            Action::Discrete(a)
        });
        t
    }

    /// Plays `n` episodes with the policy `mlp` (actions sampled from `rng`), optionally with
    /// `extra` numbers appended to every observation (MAESN's latent; one vector per episode).
    pub fn sample_episodes(&mut self, mlp: &Mlp, n: usize, extra: &[Vec<f32>], rng: &mut Rng) -> Vec<Trajectory> {
        let mut input = Vec::new();
        (0..n)
            .map(|e| {
                let z = extra.get(e).map_or(&[][..], Vec::as_slice);
                self.episode(|obs, _| {
                    input.clear();
                    input.extend_from_slice(obs);
                    input.extend_from_slice(z);
                    sample(&mlp.forward_vec(&input, 1), rng).0
                })
            })
            .collect()
    }
}

/// One episode's observations, actions and rewards.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    /// `len * obs_size` observations.
    pub obs: Vec<f32>,
    /// One action per step.
    pub actions: Vec<i64>,
    /// One (task-scaled) reward per step.
    pub rewards: Vec<f32>,
}

impl Trajectory {
    /// Its record for the learning curve.
    pub fn record(&self, task: usize) -> Episode {
        Episode { task, ret: self.rewards.iter().sum(), length: self.actions.len() as u32 }
    }
}

/// A batch of steps for a policy-gradient loss: observations, actions and advantages.
pub struct PgBatch {
    /// `[rows, obs_size]`.
    pub obs: Tensor,
    /// `[rows]`, i64.
    pub actions: Tensor,
    /// `[rows]` advantages.
    pub adv: Tensor,
    /// The episode of each row, `[rows]` i64 (MAESN selects each episode's latent with it).
    pub episode: Tensor,
}

/// The policy-gradient batch of `trajs`: discounted returns-to-go (`gamma`), centred and scaled
/// to unit variance over the batch (rllab's `center_adv`; the mean stands in for its linear
/// feature baseline).
pub fn pg_batch(trajs: &[Trajectory], obs_size: usize, gamma: f32) -> PgBatch {
    let (mut obs, mut actions, mut adv, mut episode) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (e, t) in trajs.iter().enumerate() {
        obs.extend_from_slice(&t.obs);
        actions.extend_from_slice(&t.actions);
        episode.extend(std::iter::repeat_n(e as i64, t.actions.len()));
        let start = adv.len();
        adv.resize(start + t.rewards.len(), 0.0f32);
        let mut g = 0.0f32;
        for (i, r) in t.rewards.iter().enumerate().rev() {
            g = r + gamma * g;
            adv[start + i] = g;
        }
    }
    let n = adv.len().max(1) as f32;
    let mean = adv.iter().sum::<f32>() / n;
    let std = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f32>() / n).sqrt();
    adv.iter_mut().for_each(|a| *a = (*a - mean) / (std + 1e-8));
    let rows = actions.len() as i64;
    PgBatch {
        obs: Tensor::from_slice(&obs).view([rows, obs_size as i64]),
        actions: Tensor::from_slice(&actions),
        adv: Tensor::from_slice(&adv),
        episode: Tensor::from_slice(&episode),
    }
}

/// The vanilla policy-gradient loss `-mean(log pi(a | s) A)` of `[rows, n]` logits.
pub fn pg_loss(logits: &Tensor, b: &PgBatch) -> Tensor {
    -(log_probs(logits, &b.actions) * &b.adv).mean(Kind::Float)
}

/// The gradient of `loss` with respect to `params`; with `create_graph` it can itself be
/// differentiated (second-order MAML).
pub fn grads(loss: &Tensor, params: &[Tensor], create_graph: bool) -> Vec<Tensor> {
    Tensor::run_backward(&[loss], params, create_graph, create_graph)
}

/// `params - lr * g`, one gradient step (the inner step of MAML and MAESN).
pub fn sgd_step(params: &[Tensor], g: &[Tensor], lr: &[Tensor]) -> Params {
    params.iter().zip(g).zip(lr.iter().cycle()).map(|((p, g), lr)| p - lr * g).collect()
}

/// Episodes still to play out of a budget of `total`, at most `batch`.
pub fn take(total: u64, done: u64, batch: usize) -> usize {
    total.saturating_sub(done).min(batch as u64) as usize
}

/// Shallow copies of `params` (the same storage and graph).
pub fn shallow(params: &[Tensor]) -> Params {
    params.iter().map(Tensor::shallow_clone).collect()
}

/// The rows of a `[rows, dim]` tensor.
pub fn to_vec_rows(t: &Tensor, dim: usize) -> Vec<Vec<f32>> {
    to_vec(t).chunks(dim.max(1)).map(<[f32]>::to_vec).collect()
}
