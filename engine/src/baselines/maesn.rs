//! MAESN (Gupta et al. 2018, as russellmendonca/maesn_suite does it), the paper's baseline: a
//! shared policy `pi(a | s, z)` and, per training task `i`, a latent distribution
//! `N(mu_i, sigma_i)` (dimension 2). Each episode draws one `z` (structured exploration). The
//! inner step adapts only the latent distribution, by one policy-gradient step (reparameterised,
//! `z = mu + sigma eps`) with learned per-parameter step sizes and a KL to the prior `N(0, I)`;
//! the outer step updates the policy, every task's latent and the step sizes on the
//! post-adaptation loss (plus the same KL). The outer optimiser is Adam instead of TRPO, as for
//! [`maml`](super::maml). Meta-testing gives the new task a fresh latent from the prior and keeps
//! adapting it with the learned step sizes; with `adapt_policy` (the default, the reference's
//! joint option) the policy is adapted too, with `fast_lr`.
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::net::{self, Params, PgBatch, TaskRunner, Trajectory};
use crate::env::Rng;
use crate::error::Result;
use crate::evaluate::Evaluation;
use crate::mlp::{Mlp, standard_normal};
use crate::ppo::adam::Adam;
use crate::ppo::{Episode, TaskEnv};
use crate::rng::Stream;
use crate::torch::to_vec;

/// MAESN's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MaesnConfig {
    /// Hidden layers of the shared policy.
    pub hidden: Vec<usize>,
    /// Dimension of the latent (the reference: 2).
    pub latent_dim: usize,
    /// Discount of the returns.
    pub gamma: f32,
    /// Initial inner step size of the latent (learned afterwards; the reference: 0.5 or 1).
    pub fast_lr: f64,
    /// Step size of the policy when meta-testing adapts it.
    pub policy_fast_lr: f64,
    /// Weight of the KL from the latent distribution to the prior (the reference: 0.1 or 0.5).
    pub kl_weight: f64,
    /// Episodes per task before and after the inner step (the reference: 20 or 50).
    pub fast_batch: usize,
    /// Adam's learning rate of the outer step.
    pub meta_lr: f64,
    /// Meta-testing adapts the policy as well as the latent.
    pub adapt_policy: bool,
    /// Global gradient-norm clip of the outer step.
    pub max_grad_norm: f64,
}

impl Default for MaesnConfig {
    fn default() -> Self {
        MaesnConfig {
            hidden: vec![64, 64],
            latent_dim: 2,
            gamma: 0.99,
            fast_lr: 0.5,
            policy_fast_lr: 0.1,
            kl_weight: 0.1,
            fast_batch: 20,
            meta_lr: 1e-3,
            adapt_policy: true,
            max_grad_norm: 0.5,
        }
    }
}

/// A latent distribution `N(mu, exp(log_sigma)^2)`.
pub struct Latent {
    /// Its mean, `[latent_dim]`.
    pub mu: Tensor,
    /// Its log standard deviation, `[latent_dim]`.
    pub log_sigma: Tensor,
}

impl Latent {
    /// The prior `N(0, I)` as trainable leaves.
    fn prior(dim: usize) -> Self {
        let zeros = || Tensor::zeros([dim as i64], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        Latent { mu: zeros(), log_sigma: zeros() }
    }

    /// `KL(N(mu, sigma) || N(0, I))`.
    fn kl_to_prior(&self) -> Tensor {
        let var = (&self.log_sigma * 2.0).exp();
        ((&var + self.mu.square() - 1.0) * 0.5 - &self.log_sigma).sum(Kind::Float)
    }

    /// One `z = mu + sigma eps` per row of `eps` (`[episodes, dim]`), with gradients.
    fn draw(&self, eps: &Tensor) -> Tensor {
        self.mu.unsqueeze(0) + self.log_sigma.exp().unsqueeze(0) * eps
    }

    /// Every number, bit for bit (for tests).
    pub fn bits(&self) -> Vec<u32> {
        net::bits(&[self.mu.shallow_clone(), self.log_sigma.shallow_clone()])
    }
}

/// Episodes played with latents drawn from one distribution, and their noise.
pub struct LatentBatch {
    /// The policy-gradient batch (observations without the latent).
    pub pg: PgBatch,
    /// The noise `eps` of each episode, `[episodes, dim]`.
    pub eps: Tensor,
}

/// A MAESN learner.
pub struct Maesn {
    /// The shared policy over `[observation, z]`.
    pub policy: Params,
    /// One latent distribution per training task.
    pub latents: Vec<Latent>,
    /// The learned inner step sizes of `mu` and `log_sigma`.
    pub alpha: [Tensor; 2],
    opt: Adam,
    cfg: MaesnConfig,
    runners: Vec<TaskRunner>,
    rng: Rng,
    obs_size: usize,
}

impl Maesn {
    /// A fresh policy, prior latents and step sizes `fast_lr` for `tasks`.
    pub fn new(tasks: &[TaskEnv], seed: u64, cfg: &MaesnConfig) -> Result<Self> {
        tch::set_num_threads(1);
        let runners = tasks
            .iter()
            .enumerate()
            .map(|(i, t)| TaskRunner::new(t, Stream::EnvSlot(i as u64).rng(seed)))
            .collect::<Result<Vec<_>>>()?;
        let (obs_size, space) = super::spaces(&runners)?;
        let actions = space.output_size();
        let sizes = [&[obs_size + cfg.latent_dim][..], &cfg.hidden, &[actions]].concat();
        let policy = net::init(&sizes, 0.01, &mut Stream::ModuleInit.rng(seed));
        let latents: Vec<Latent> = tasks.iter().map(|_| Latent::prior(cfg.latent_dim)).collect();
        let step = || Tensor::full([cfg.latent_dim as i64], cfg.fast_lr, (Kind::Float, tch::Device::Cpu));
        let alpha = [step().set_requires_grad(true), step().set_requires_grad(true)];
        let mut vars: Vec<(&Tensor, f64)> = policy.iter().map(|p| (p, 1.0)).collect();
        vars.extend(latents.iter().flat_map(|l| [(&l.mu, 1.0), (&l.log_sigma, 1.0)]));
        vars.extend(alpha.iter().map(|a| (a, 1.0)));
        let opt = Adam::new(&vars);
        Ok(Maesn { policy, latents, alpha, opt, cfg: cfg.clone(), runners, rng: Stream::Policy.rng(seed), obs_size })
    }

    /// `n` episodes on `runner` (task `i`'s when none) with the policy `policy`, one `z` from
    /// `latent` per episode; returns them and the noise of each `z`.
    fn play(
        &mut self,
        runner: Option<&mut TaskRunner>,
        i: usize,
        policy: &[Tensor],
        latent: &Latent,
        n: usize,
    ) -> (Vec<Trajectory>, Tensor) {
        let dim = self.cfg.latent_dim;
        let eps: Vec<f32> = (0..n * dim).map(|_| standard_normal(&mut self.rng)).collect();
        let eps = Tensor::from_slice(&eps).view([n as i64, dim as i64]);
        let z = net::to_vec_rows(&latent.draw(&eps).detach(), dim);
        let mlp = net::to_mlp(policy);
        let runner = match runner {
            Some(r) => r,
            None => &mut self.runners[i],
        };
        (runner.sample_episodes(&mlp, n, &z, &mut self.rng), eps)
    }

    /// The batch of episodes `trajs` played with the noise `eps`.
    pub fn batch(&self, trajs: &[Trajectory], eps: Tensor) -> LatentBatch {
        LatentBatch { pg: net::pg_batch(trajs, self.obs_size, self.cfg.gamma), eps }
    }

    /// The outer step: one Adam step of the policy, the latents and the step sizes on the mean of
    /// the tasks' post-adaptation `losses`.
    pub fn outer_step(&mut self, losses: &[Tensor]) {
        self.opt.zero_grad();
        Tensor::stack(losses, 0).mean(Kind::Float).backward();
        self.opt.clip_grad_norm(self.cfg.max_grad_norm);
        self.opt.step(self.cfg.meta_lr);
    }

    /// The post-adaptation loss of task latent `latent` adapted to `adapted`, on `post`: the
    /// policy-gradient loss with the adapted latent and both KLs to the prior.
    pub fn post_loss(&self, latent: &Latent, adapted: &Latent, post: &LatentBatch) -> Tensor {
        self.loss(&self.policy, adapted, post) + latent.kl_to_prior() * self.cfg.kl_weight
    }

    /// The policy-gradient loss of `b` with the policy `policy` and the latents of `latent`.
    fn loss(&self, policy: &[Tensor], latent: &Latent, b: &LatentBatch) -> Tensor {
        let z = latent.draw(&b.eps).index_select(0, &b.pg.episode);
        let x = Tensor::cat(&[b.pg.obs.shallow_clone(), z], 1);
        net::pg_loss(&net::forward(policy, &x), &b.pg) + latent.kl_to_prior() * self.cfg.kl_weight
    }

    /// The inner step of `latent` on `pre`: `mu - alpha_mu g_mu`, `log_sigma - alpha_sigma
    /// g_sigma`. The policy and `latent` are not changed; the result keeps the graph back to
    /// them and to the step sizes.
    pub fn inner_step(&self, latent: &Latent, pre: &LatentBatch) -> Latent {
        let loss = self.loss(&self.policy, latent, pre);
        let vars = [latent.mu.shallow_clone(), latent.log_sigma.shallow_clone()];
        let g = net::grads(&loss, &vars, true);
        Latent { mu: &latent.mu - &self.alpha[0] * &g[0], log_sigma: &latent.log_sigma - &self.alpha[1] * &g[1] }
    }

    /// Meta-training until `budget` episodes are played: per task, episodes with its latent,
    /// the inner step, episodes with the adapted latent; then one outer step on every task's
    /// post-adaptation loss.
    pub fn meta_train(&mut self, budget: u64, tick: &(dyn Fn(u64) + Sync)) {
        let mut done = 0u64;
        while done < budget {
            let mut losses = Vec::new();
            for i in 0..self.runners.len() {
                let r = net::take(budget, done, 2 * self.cfg.fast_batch);
                done += r as u64;
                tick(r as u64);
                let (policy, latent) = (net::shallow(&self.policy), self.latent(i));
                if r < 2 {
                    // Not enough budget left for an adaptation: the episodes are played and counted.
                    let _ = self.play(None, i, &policy, &latent, r);
                    break;
                }
                let (trajs, eps) = self.play(None, i, &policy, &latent, r / 2);
                let adapted = self.inner_step(&latent, &self.batch(&trajs, eps));
                let (trajs, eps) = self.play(None, i, &policy, &adapted, r - r / 2);
                losses.push(self.post_loss(&latent, &adapted, &self.batch(&trajs, eps)));
            }
            if !losses.is_empty() {
                self.outer_step(&losses);
            }
        }
    }

    /// Task `i`'s latent distribution (shallow: the same variables).
    fn latent(&self, i: usize) -> Latent {
        Latent { mu: self.latents[i].mu.shallow_clone(), log_sigma: self.latents[i].log_sigma.shallow_clone() }
    }

    /// Meta-testing on `test`: a fresh latent from the prior, adapted after every `fast_batch`
    /// episodes with the learned step sizes (and the policy with `policy_fast_lr` when
    /// `adapt_policy`), for `episodes` episodes; returns each episode, the adapted policy and
    /// the adapted latent's mean and standard deviation.
    pub fn adapt(
        &mut self,
        test: &mut TaskRunner,
        episodes: u64,
        tick: &(dyn Fn(u64) + Sync),
    ) -> (Vec<Episode>, Mlp, (Vec<f32>, Vec<f32>)) {
        let mut policy = net::leaves(&self.policy);
        let mut latent = Latent::prior(self.cfg.latent_dim);
        let alpha = [self.alpha[0].detach(), self.alpha[1].detach()];
        let mut out = Vec::new();
        while (out.len() as u64) < episodes {
            let n = net::take(episodes, out.len() as u64, self.cfg.fast_batch);
            let (trajs, eps) = self.play(Some(test), 0, &policy, &latent, n);
            let b = self.batch(&trajs, eps);
            out.extend(trajs.iter().map(|t| t.record(0)));
            tick(n as u64);
            let loss = self.loss(&policy, &latent, &b);
            let mut vars = vec![latent.mu.shallow_clone(), latent.log_sigma.shallow_clone()];
            vars.extend(net::shallow(&policy));
            let g = net::grads(&loss, &vars, false);
            let stepped = net::sgd_step(&vars[..2], &g[..2], &alpha);
            latent = Latent {
                mu: stepped[0].detach().set_requires_grad(true),
                log_sigma: stepped[1].detach().set_requires_grad(true),
            };
            if self.cfg.adapt_policy {
                policy = net::leaves(&net::sgd_step(&policy, &g[2..], &[Tensor::from(self.cfg.policy_fast_lr)]));
            }
        }
        let (mu, sigma) = (to_vec(&latent.mu.detach()), to_vec(&latent.log_sigma.detach().exp()));
        (out, net::to_mlp(&policy), (mu, sigma))
    }
}

/// MAESN meta-trained on `train` for `meta_episodes`, then adapted on `test` for `episodes`.
/// The adapted policy is evaluated for `eval` episodes: greedy with the latent's mean and the
/// most likely action, sampled with one latent drawn per episode (as in training) and sampled
/// actions.
pub fn run(
    train: &[TaskEnv],
    test: &TaskEnv,
    (meta_episodes, episodes, eval): (u64, u64, u64),
    seed: u64,
    cfg: &MaesnConfig,
    tick: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<Episode>, Evaluation, u64)> {
    let mut maesn = Maesn::new(train, seed, cfg)?;
    let mut runner = super::test_runner(test, train.len(), seed, (maesn.obs_size, maesn.runners[0].space))?;
    maesn.meta_train(meta_episodes, tick);
    let (out, policy, (mu, sigma)) = maesn.adapt(&mut runner, episodes, tick);
    let (mut z, mut episode, mut input) = (mu.clone(), None, Vec::new());
    let evaluation = super::evaluate_policy(&test.env, seed, eval, |obs, e, _, greedy, rng| {
        if !greedy && episode != Some(e) {
            z = mu.iter().zip(&sigma).map(|(m, s)| m + s * standard_normal(rng)).collect();
        }
        if greedy {
            z.clone_from(&mu);
        }
        episode = Some(e);
        input.clear();
        input.extend_from_slice(obs);
        input.extend_from_slice(&z);
        super::pick(&policy.forward_vec(&input, 1), greedy, rng)
    })?;
    let steps = maesn.runners.iter().map(|r| r.steps).sum::<u64>() + runner.steps;
    Ok((out, evaluation, steps))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::tests::{key, rewarded, tiny_hidden};

    fn tiny() -> MaesnConfig {
        MaesnConfig { hidden: tiny_hidden(), fast_batch: 2, ..MaesnConfig::default() }
    }

    #[test]
    fn inner_step_changes_only_the_latent() {
        let mut m = Maesn::new(&[key(1), key(2)], 3, &tiny()).unwrap();
        let policy0 = net::bits(&m.policy);
        let alpha0 = net::bits(&m.alpha);
        let latent0 = m.latents[0].bits();
        let (policy, latent) = (net::shallow(&m.policy), m.latent(0));
        let (trajs, eps) = m.play(None, 0, &policy, &latent, 3);
        let adapted = m.inner_step(&latent, &m.batch(&rewarded(trajs), eps));
        assert_eq!(net::bits(&m.policy), policy0, "the inner step changed the policy");
        assert_eq!(net::bits(&m.alpha), alpha0, "the inner step changed the step sizes");
        assert_eq!(m.latents[0].bits(), latent0, "the inner step changed the pre-update latent");
        assert_ne!(adapted.bits(), latent0, "the inner step did not move the latent");
        // The outer step moves the policy, the latent of the task and the step sizes, not the
        // latent of a task that had no episode.
        let (trajs, eps) = m.play(None, 0, &policy, &adapted, 3);
        let post = m.batch(&rewarded(trajs), eps);
        let loss = m.post_loss(&latent, &adapted, &post);
        m.outer_step(&[loss]);
        assert_ne!(net::bits(&m.policy), policy0);
        assert_ne!(m.latents[0].bits(), latent0);
        assert_ne!(net::bits(&m.alpha), alpha0);
        assert_eq!(m.latents[1].bits(), Latent::prior(2).bits());
    }

    #[test]
    fn small_run_has_the_budgets_and_is_deterministic() {
        let count = std::sync::atomic::AtomicU64::new(0);
        let tick = |n: u64| {
            count.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
        };
        let a = run(&[key(1), key(2)], &key(3), (9, 5, 3), 5, &tiny(), &tick).unwrap();
        assert_eq!(a.0.len(), 5);
        // The final policy's evaluation: 3 episodes each, plays no training episode (no tick).
        assert_eq!(a.1.episodes, 3);
        assert!((0.0..=10.0).contains(&a.1.greedy) && (0.0..=10.0).contains(&a.1.sampled), "{:?}", a.1);
        assert_eq!(count.load(std::sync::atomic::Ordering::Relaxed), 14);
        assert_eq!(a, run(&[key(1), key(2)], &key(3), (9, 5, 3), 5, &tiny(), &|_| {}).unwrap());
        assert_ne!(a, run(&[key(1), key(2)], &key(3), (9, 5, 3), 6, &tiny(), &|_| {}).unwrap());
    }
}
