//! MAML for reinforcement learning (Finn et al. 2017, as cbfinn/maml_rl does it), the paper's
//! baseline: one vanilla policy-gradient inner step per task with `fast_lr` from the
//! meta-parameters, then an outer step on the post-adaptation policy-gradient loss of every task.
//!
//! Two deviations from the reference: the outer update is Adam on the
//! post-adaptation loss instead of TRPO (no conjugate gradient or line search to write and test;
//! with 2 tasks and ~100 meta-iterations a trust region buys little), and advantages are centred
//! returns instead of a linear feature baseline. The gradient is second order (the reference's
//! default, `stop_grad=False`): the inner step is differentiated through, which `tch` does for the
//! price of one more backward pass; `first_order` drops that term.
use serde::{Deserialize, Serialize};
use tch::Tensor;

use super::net::{self, Params, PgBatch, TaskRunner, Trajectory};
use crate::env::Rng;
use crate::error::Result;
use crate::evaluate::Evaluation;
use crate::mlp::Mlp;
use crate::ppo::adam::Adam;
use crate::ppo::{Episode, TaskEnv};
use crate::rng::Stream;

/// MAML's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MamlConfig {
    /// Hidden layers of the policy (the engine's modules are 64-64; the reference's 100-100).
    pub hidden: Vec<usize>,
    /// Discount of the returns.
    pub gamma: f32,
    /// Inner (and meta-test) step size (the reference: 0.1 for its locomotion tasks).
    pub fast_lr: f64,
    /// Episodes per task before and after the inner step (the reference: 20).
    pub fast_batch: usize,
    /// Adam's learning rate of the outer step.
    pub meta_lr: f64,
    /// Drop the second-order term of the meta-gradient.
    pub first_order: bool,
    /// Global gradient-norm clip of the outer step.
    pub max_grad_norm: f64,
}

impl Default for MamlConfig {
    fn default() -> Self {
        MamlConfig {
            hidden: vec![64, 64],
            gamma: 0.99,
            fast_lr: 0.1,
            fast_batch: 20,
            meta_lr: 1e-3,
            first_order: false,
            max_grad_norm: 0.5,
        }
    }
}

/// A MAML learner: the meta-parameters, their optimiser and the tasks' environments.
pub struct Maml {
    /// The meta-parameters theta.
    pub params: Params,
    opt: Adam,
    cfg: MamlConfig,
    runners: Vec<TaskRunner>,
    rng: Rng,
    obs_size: usize,
}

impl Maml {
    /// Fresh meta-parameters for `tasks` (all of one observation size and action count).
    pub fn new(tasks: &[TaskEnv], seed: u64, cfg: &MamlConfig) -> Result<Self> {
        tch::set_num_threads(1);
        let runners = tasks
            .iter()
            .enumerate()
            .map(|(i, t)| TaskRunner::new(t, Stream::EnvSlot(i as u64).rng(seed)))
            .collect::<Result<Vec<_>>>()?;
        let (obs_size, space) = super::spaces(&runners)?;
        let actions = space.output_size();
        let sizes = [&[obs_size][..], &cfg.hidden, &[actions]].concat();
        let params = net::init(&sizes, 0.01, &mut Stream::ModuleInit.rng(seed));
        let opt = Adam::new(&params.iter().map(|p| (p, 1.0)).collect::<Vec<_>>());
        Ok(Maml { params, opt, cfg: cfg.clone(), runners, rng: Stream::Policy.rng(seed), obs_size })
    }

    /// `n` episodes of task `i` with the policy `params`.
    pub fn sample(&mut self, i: usize, params: &[Tensor], n: usize) -> Vec<Trajectory> {
        self.runners[i].sample_episodes(&net::to_mlp(params), n, &[], &mut self.rng)
    }

    /// The policy-gradient batch of `trajs`.
    pub fn batch(&self, trajs: &[Trajectory]) -> PgBatch {
        net::pg_batch(trajs, self.obs_size, self.cfg.gamma)
    }

    /// The inner step: fast weights `theta - fast_lr * grad L(theta)` on `pre`; theta itself is
    /// not changed. The fast weights keep the graph back to theta unless `first_order`.
    pub fn inner_step(&self, pre: &PgBatch) -> Params {
        let loss = net::pg_loss(&net::forward(&self.params, &pre.obs), pre);
        let mut g = net::grads(&loss, &self.params, !self.cfg.first_order);
        if self.cfg.first_order {
            g = g.iter().map(Tensor::detach).collect();
        }
        net::sgd_step(&self.params, &g, &[Tensor::from(self.cfg.fast_lr)])
    }

    /// The outer step: one Adam step of theta on the mean over tasks of the post-adaptation
    /// losses `(fast weights, post batch)`.
    pub fn outer_step(&mut self, adapted: &[(Params, PgBatch)]) {
        self.opt.zero_grad();
        let losses: Vec<Tensor> = adapted.iter().map(|(f, b)| net::pg_loss(&net::forward(f, &b.obs), b)).collect();
        let loss = Tensor::stack(&losses, 0).mean(tch::Kind::Float);
        loss.backward();
        self.opt.clip_grad_norm(self.cfg.max_grad_norm);
        self.opt.step(self.cfg.meta_lr);
    }

    /// Meta-training: meta-iterations over every task (inner step, post-adaptation episodes,
    /// outer step) until `budget` episodes (pre- and post-adaptation, all tasks) are played.
    pub fn meta_train(&mut self, budget: u64, tick: &(dyn Fn(u64) + Sync)) {
        let mut done = 0u64;
        while done < budget {
            let mut adapted = Vec::new();
            for i in 0..self.runners.len() {
                let r = net::take(budget, done, 2 * self.cfg.fast_batch);
                let theta = net::shallow(&self.params);
                if r < 2 {
                    // Not enough budget left for an adaptation: the episodes are played and counted.
                    let _ = self.sample(i, &theta, r);
                    done += r as u64;
                    tick(r as u64);
                    break;
                }
                let (n, m) = (r / 2, r - r / 2);
                let pre = self.sample(i, &theta, n);
                let fast = self.inner_step(&self.batch(&pre));
                let post = self.sample(i, &fast, m);
                done += r as u64;
                tick(r as u64);
                adapted.push((fast, self.batch(&post)));
            }
            if !adapted.is_empty() {
                self.outer_step(&adapted);
            }
        }
    }

    /// Meta-testing on `test`: from the meta-parameters, a policy-gradient step with `fast_lr`
    /// after every `fast_batch` episodes, for `episodes` episodes; returns each episode and the
    /// adapted policy.
    pub fn adapt(&mut self, test: &mut TaskRunner, episodes: u64, tick: &(dyn Fn(u64) + Sync)) -> (Vec<Episode>, Mlp) {
        let mut params = net::leaves(&self.params);
        let mut out = Vec::new();
        while (out.len() as u64) < episodes {
            let n = net::take(episodes, out.len() as u64, self.cfg.fast_batch);
            let trajs = test.sample_episodes(&net::to_mlp(&params), n, &[], &mut self.rng);
            out.extend(trajs.iter().map(|t| t.record(0)));
            tick(n as u64);
            let b = self.batch(&trajs);
            let loss = net::pg_loss(&net::forward(&params, &b.obs), &b);
            let g = net::grads(&loss, &params, false);
            params = net::leaves(&net::sgd_step(&params, &g, &[Tensor::from(self.cfg.fast_lr)]));
        }
        (out, net::to_mlp(&params))
    }
}

/// MAML meta-trained on `train` for `meta_episodes`, then adapted on `test` for `episodes`, its
/// adapted policy evaluated for `eval` episodes.
pub fn run(
    train: &[TaskEnv],
    test: &TaskEnv,
    (meta_episodes, episodes, eval): (u64, u64, u64),
    seed: u64,
    cfg: &MamlConfig,
    tick: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<Episode>, Evaluation, u64)> {
    let mut maml = Maml::new(train, seed, cfg)?;
    let mut runner = super::test_runner(test, train.len(), seed, (maml.obs_size, maml.runners[0].space))?;
    maml.meta_train(meta_episodes, tick);
    let (out, policy) = maml.adapt(&mut runner, episodes, tick);
    let evaluation = super::evaluate_policy(&test.env, seed, eval, |obs, _, _, greedy, rng| {
        super::pick(&policy.forward_vec(obs, 1), greedy, rng)
    })?;
    let steps = maml.runners.iter().map(|r| r.steps).sum::<u64>() + runner.steps;
    Ok((out, evaluation, steps))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::tests::{key, rewarded, tiny_hidden};

    fn tiny() -> MamlConfig {
        MamlConfig { hidden: tiny_hidden(), fast_batch: 2, ..MamlConfig::default() }
    }

    #[test]
    fn inner_step_changes_only_the_fast_weights_and_the_outer_step_the_meta_parameters() {
        let mut m = Maml::new(&[key(1), key(2)], 3, &tiny()).unwrap();
        let theta0 = net::bits(&m.params);
        let pre = rewarded(m.sample(0, &net::shallow(&m.params), 2));
        let fast = m.inner_step(&m.batch(&pre));
        assert_eq!(net::bits(&m.params), theta0, "the inner step changed theta");
        assert_ne!(net::bits(&fast), theta0, "the inner step did not move the fast weights");
        // Second order: the fast weights depend on theta through the graph.
        assert!(fast.iter().all(Tensor::requires_grad));
        let post = rewarded(m.sample(0, &fast, 2));
        let fast_bits = net::bits(&fast);
        let b = m.batch(&post);
        m.outer_step(&[(net::shallow(&fast), b)]);
        assert_ne!(net::bits(&m.params), theta0, "the outer step did not change theta");
        assert_eq!(net::bits(&fast), fast_bits, "the outer step changed the fast weights");
        // First order: the inner gradient is cut from the graph, theta still unchanged.
        let fo = Maml::new(&[key(1)], 3, &MamlConfig { first_order: true, ..tiny() }).unwrap();
        let before = net::bits(&fo.params);
        let _ = fo.inner_step(&fo.batch(&pre));
        assert_eq!(net::bits(&fo.params), before);
    }

    #[test]
    fn second_order_and_first_order_meta_gradients_differ() {
        let grad_of = |first_order: bool| {
            let m = Maml::new(&[key(1)], 4, &MamlConfig { first_order, ..tiny() }).unwrap();
            let mut rng = Stream::Policy.rng(9);
            let mut r = TaskRunner::new(&key(1), Stream::EnvSlot(0).rng(9)).unwrap();
            let trajs = rewarded(r.sample_episodes(&net::to_mlp(&m.params), 2, &[], &mut rng));
            let b = m.batch(&trajs);
            let fast = m.inner_step(&b);
            let loss = net::pg_loss(&net::forward(&fast, &b.obs), &b);
            net::bits(&net::grads(&loss, &m.params, false))
        };
        assert_ne!(grad_of(false), grad_of(true), "the second-order term is missing");
    }

    #[test]
    fn small_run_has_the_budgets_and_is_deterministic() {
        let count = std::sync::atomic::AtomicU64::new(0);
        let tick = |n: u64| {
            count.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
        };
        let a = run(&[key(1), key(2)], &key(3), (10, 7, 3), 5, &tiny(), &tick).unwrap();
        assert_eq!(a.0.len(), 7);
        // The final policy's evaluation: 3 episodes each, plays no training episode (no tick).
        assert_eq!(a.1.episodes, 3);
        assert!((0.0..=10.0).contains(&a.1.greedy) && (0.0..=10.0).contains(&a.1.sampled), "{:?}", a.1);
        assert_eq!(count.load(std::sync::atomic::Ordering::Relaxed), 17);
        assert_eq!(a, run(&[key(1), key(2)], &key(3), (10, 7, 3), 5, &tiny(), &|_| {}).unwrap());
        assert_ne!(a, run(&[key(1), key(2)], &key(3), (10, 7, 3), 6, &tiny(), &|_| {}).unwrap());
    }
}
