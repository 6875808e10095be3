//! MLSH, Meta Learning Shared Hierarchies (Frans et al. 2018, as openai/mlsh does it), the
//! paper's baseline: a master policy picks one of `subs` sub-policies every `macro_duration`
//! steps (a tenth of the picks uniformly at random), and the picked sub-policy acts. Each
//! meta-iteration resets the master, samples a training task and runs `warmup` mini-episodes
//! that update only the master, then `joint` mini-episodes that update the master and the
//! sub-policies. Both levels learn with PPO (clip 0.2, no entropy bonus, 10 epochs, clipped value
//! loss, GAE with lambda 0.98), each network with its own critic. The new task gets a new master;
//! the sub-policies are kept and fine-tuned in the joint phase.
//!
//! Sub-policies act in the tasks' action space: logits over discrete actions (FetchTheKey), or,
//! for continuous actions (SwimmerGather), the means of a diagonal Gaussian with a learned
//! state-independent log-std per sub-policy, as openai/mlsh's policies are; the sampled action
//! is given to the environment as drawn (SwimmerGather clips the torque itself), as the engine's
//! PPO does. The master always picks a sub-policy from logits.
//!
//! A mini-episode here is `mini_episode` whole episodes rather than the reference's fixed
//! number of steps, so that the budgets count episodes as the paper's do. An episode's end (goal
//! or step limit) ends its GAE trace.
use super::net::{self, TaskRunner};
use super::stacked::{ActorCritics, Head, MemberBatch, PpoStep};
use crate::env::Rng;
use crate::error::Result;
use crate::evaluate::Evaluation;
use crate::mlp::{InputNorm, Mlp};
use crate::ppo::normalisers::RunningMeanStd;
use crate::ppo::{Episode, TaskEnv};
use crate::rng::Stream;
use crate::space::{Action, ActionSpace};
use crate::stack::Distribution;
use rand::Rng as _;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

/// MLSH's hyperparameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct MlshConfig {
    /// Hidden layers of the master, the sub-policies and their critics (the reference's 2x32:
    /// on FetchTheKey the master and four sub-policies, critics included, then have 20,345
    /// numbers, about the acquired PRR stack's three 64x64 modules, 18,636; at 2x64 they had
    /// 61,145, and MLSH took 40% of the experiment's time).
    pub hidden: Vec<usize>,
    /// Number of sub-policies (the paper: four skills).
    pub subs: usize,
    /// Steps between two picks of the master. 10: a room is 5x5 cells, so a pick lasts about
    /// one crossing of a room (to its key or its door), the granularity of a FetchTheKey skill
    /// (SwimmerGather's protocol sets its own: see `runner::Protocol::swimmer_gather`).
    pub macro_duration: usize,
    /// Probability that a pick is uniform instead of the master's (the reference: 0.1).
    pub random_pick: f64,
    /// Mini-episodes per meta-iteration that update only the master.
    pub warmup: usize,
    /// Mini-episodes per meta-iteration that update the master and the sub-policies.
    pub joint: usize,
    /// Episodes per mini-episode.
    pub mini_episode: usize,
    /// Adam's learning rate of the master (the reference: 0.01).
    pub master_lr: f64,
    /// Adam's learning rate of the sub-policies (the reference: 3e-5; see the README).
    pub sub_lr: f64,
    /// Discount, per step for the sub-policies and per pick for the master.
    pub gamma: f32,
    /// GAE's lambda.
    pub gae_lambda: f32,
    /// PPO's clip range.
    pub clip: f64,
    /// PPO epochs per update.
    pub epochs: usize,
    /// Rows per minibatch of the master's update (the reference: 64).
    pub master_minibatch: usize,
    /// Minibatches per epoch of a sub-policy's update (the reference: 15).
    pub sub_minibatches: usize,
    /// Global gradient-norm clip of every update.
    pub max_grad_norm: f64,
    /// Normalise observations with running statistics before the master, the sub-policies and
    /// their critics see them, clipped to +-[`OBS_CLIP`] (openai/mlsh's `ob_rms`). Off by default:
    /// the FetchTheKey figures were measured without, and on SwimmerGather it lowered MLSH's
    /// returns (README, "The SwimmerGather experiment"); `prrd experiment --mlsh` turns it on.
    pub normalize_observations: bool,
}

/// Normalised observations are clipped to [-OBS_CLIP, OBS_CLIP] (openai/mlsh's 5).
pub const OBS_CLIP: f32 = 5.0;

impl Default for MlshConfig {
    fn default() -> Self {
        MlshConfig {
            hidden: vec![32, 32],
            subs: 4,
            macro_duration: 10,
            random_pick: 0.1,
            warmup: 8,
            joint: 16,
            mini_episode: 8,
            master_lr: 0.01,
            sub_lr: 3e-4,
            gamma: 0.99,
            gae_lambda: 0.98,
            clip: 0.2,
            epochs: 10,
            master_minibatch: 64,
            sub_minibatches: 15,
            max_grad_norm: 0.5,
            normalize_observations: false,
        }
    }
}

/// The PPO samples of one network, its advantages and returns, as one member of an update;
/// the rows' order per epoch is drawn from `rng` as a shuffle of the previous epoch's (none
/// for no rows).
fn member_batch(
    s: &Samples,
    (adv, ret): (&[f32], &[f32]),
    minibatch: usize,
    epochs: usize,
    rng: &mut Rng,
) -> MemberBatch {
    let n = s.logp.len();
    let mut orders = Vec::new();
    if n > 0 {
        let mut idx: Vec<usize> = (0..n).collect();
        for _ in 0..epochs {
            idx.shuffle(rng);
            orders.push(idx.clone());
        }
    }
    MemberBatch {
        obs: s.obs.clone(),
        actions: s.actions.clone(),
        logp: s.logp.clone(),
        values: s.values.clone(),
        adv: normalised(adv),
        ret: ret.to_vec(),
        minibatch,
        orders,
    }
}

fn normalised(xs: &[f32]) -> Vec<f32> {
    let n = xs.len().max(1) as f32;
    let mean = xs.iter().sum::<f32>() / n;
    let std = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n).sqrt();
    xs.iter().map(|x| (x - mean) / (std + 1e-8)).collect()
}

/// PPO samples of one network, in the order they were taken.
#[derive(Clone, Debug, Default)]
pub struct Samples {
    obs: Vec<f32>,
    /// The actions, row after row: a discrete action (or the master's pick) as its index, a
    /// continuous one as its numbers.
    actions: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    /// The sample is the last of its episode.
    last: Vec<bool>,
}

impl Samples {
    fn push(&mut self, obs: &[f32], action: &Action, logp: f32, value: f32) {
        self.obs.extend_from_slice(obs);
        match action {
            Action::Discrete(i) => self.actions.push(*i as f32),
            Action::Continuous(x) => self.actions.extend_from_slice(x),
        }
        self.logp.push(logp);
        self.values.push(value);
        self.rewards.push(0.0);
        self.last.push(false);
    }

    /// GAE advantages and returns; every episode's end ends the trace.
    fn gae(&self, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
        let n = self.values.len();
        let mut adv = vec![0.0f32; n];
        let mut next = (0.0f32, 0.0f32);
        for i in (0..n).rev() {
            if self.last[i] {
                next = (0.0, 0.0);
            }
            let delta = self.rewards[i] + gamma * next.0 - self.values[i];
            adv[i] = delta + gamma * lambda * next.1;
            next = (self.values[i], adv[i]);
        }
        let ret = adv.iter().zip(&self.values).map(|(a, v)| a + v).collect();
        (adv, ret)
    }

    /// The samples at `rows`, in order (rewards and episode ends are left out: the advantages
    /// are traced before).
    fn select(&self, rows: &[usize], obs_size: usize, action_width: usize) -> Samples {
        let mut s = Samples::default();
        for &i in rows {
            s.obs.extend_from_slice(&self.obs[i * obs_size..(i + 1) * obs_size]);
            s.actions.extend_from_slice(&self.actions[i * action_width..(i + 1) * action_width]);
            s.logp.push(self.logp[i]);
            s.values.push(self.values[i]);
        }
        s
    }
}

/// What one mini-episode played.
#[derive(Clone, Debug, Default)]
pub struct Rollout {
    /// The master's picks: the observation, the sub-policy, the reward until the next pick.
    pub master: Samples,
    /// Every step of the sub-policies, with the advantages of the acting sub-policy's critic.
    pub steps: Samples,
    /// The sub-policy acting at each step.
    pub acting: Vec<usize>,
    /// Per episode, the steps at which the master picked.
    pub picks: Vec<Vec<usize>>,
    /// The episodes.
    pub episodes: Vec<Episode>,
}

/// An MLSH learner: the master and the shared sub-policies.
pub struct Mlsh {
    /// The master policy over sub-policies (one member).
    pub master: ActorCritics,
    /// The sub-policies over actions, one member each, updated together.
    pub subs: ActorCritics,
    /// The tasks' action space.
    space: ActionSpace,
    cfg: MlshConfig,
    obs_size: usize,
    /// The running observation statistics (with `normalize_observations`), updated with every
    /// observation played in training.
    obs_stats: Option<RunningMeanStd>,
    init_rng: Rng,
    rng: Rng,
}

impl Mlsh {
    /// A master and `cfg.subs` fresh sub-policies for observations of `obs_size` and actions
    /// in `space`.
    pub fn new(obs_size: usize, space: ActionSpace, seed: u64, cfg: &MlshConfig) -> Self {
        tch::set_num_threads(1);
        let mut init_rng = Stream::ModuleInit.rng(seed);
        let head = match space {
            ActionSpace::Discrete { .. } => Head::Categorical,
            ActionSpace::Continuous { dim } => Head::Gaussian { dims: dim },
        };
        let subs = ActorCritics::new(
            cfg.subs,
            &sizes(obs_size, &cfg.hidden, space.output_size()),
            &sizes(obs_size, &cfg.hidden, 1),
            head,
            &mut init_rng,
        );
        let master = actor_critics(1, obs_size, cfg.subs, &cfg.hidden, &mut init_rng);
        let obs_stats = cfg.normalize_observations.then(|| RunningMeanStd::new(obs_size));
        Mlsh { master, subs, space, cfg: cfg.clone(), obs_size, obs_stats, init_rng, rng: Stream::Policy.rng(seed) }
    }

    /// A new master (fresh parameters and optimiser), as at the start of every meta-iteration.
    pub fn reset_master(&mut self) {
        let c = &self.cfg;
        self.master = actor_critics(1, self.obs_size, c.subs, &c.hidden, &mut self.init_rng);
    }

    /// Plays `n` episodes on `runner`: the master picks every `macro_duration` steps.
    pub fn play(&mut self, runner: &mut TaskRunner, n: usize) -> Rollout {
        let master = self.master.member(0);
        let subs = self.sub_policies();
        let (cfg, rng, stats) = (&self.cfg, &mut self.rng, &mut self.obs_stats);
        let mut r = Rollout::default();
        let mut seen = Vec::new();
        for _ in 0..n {
            let (mut sub, mut picks) = (0usize, Vec::new());
            let rewards = runner.play(|raw, t| {
                let norm = stats.as_mut().map(|stats| {
                    stats.update(raw, |_| true);
                    input_norm(stats)
                });
                let obs = normalised_obs(norm.as_ref(), raw, &mut seen);
                if t % cfg.macro_duration == 0 {
                    let (choice, logp) = net::sample(&master.0.forward_vec(obs, 1), rng);
                    sub = if rng.random::<f64>() < cfg.random_pick { rng.random_range(0..cfg.subs) } else { choice };
                    let logp = if sub == choice { logp } else { log_prob_of(&master.0, obs, sub) };
                    r.master.push(obs, &Action::Discrete(sub), logp, master.1.forward_vec(obs, 1)[0]);
                    picks.push(t);
                }
                let (a, logp) = subs[sub].sample(obs, rng);
                r.steps.push(obs, &a, logp, subs[sub].critic.forward_vec(obs, 1)[0]);
                r.acting.push(sub);
                a
            });
            // Rewards go to the steps, and to the master's pick that was acting.
            let first = r.steps.rewards.len() - rewards.len();
            r.steps.rewards[first..].copy_from_slice(&rewards);
            let first_pick = r.master.rewards.len() - picks.len();
            for (t, rew) in rewards.iter().enumerate() {
                r.master.rewards[first_pick + t / cfg.macro_duration] += rew;
            }
            for last in [r.steps.last.last_mut(), r.master.last.last_mut()].into_iter().flatten() {
                *last = true;
            }
            r.episodes.push(Episode { task: 0, ret: rewards.iter().sum(), length: rewards.len() as u32 });
            r.picks.push(picks);
        }
        r
    }

    /// The observation normalisation as it stands (None without `normalize_observations`).
    pub fn obs_norm(&self) -> Option<InputNorm> {
        self.obs_stats.as_ref().map(input_norm)
    }

    /// Every sub-policy as plain-Rust networks (the fast path for rollouts).
    pub fn sub_policies(&self) -> Vec<SubPolicy> {
        (0..self.subs.len())
            .map(|k| {
                let (actor, critic) = self.subs.member(k);
                SubPolicy { actor, critic, log_std: self.subs.log_std(k), space: self.space }
            })
            .collect()
    }

    /// One mini-episode of `n` episodes: the master is updated, the sub-policies too when
    /// `joint` (all of them in one batched update, each on the steps it acted in).
    pub fn mini_episode(&mut self, runner: &mut TaskRunner, n: usize, joint: bool) -> Rollout {
        let r = self.play(runner, n);
        let (cfg, obs) = (self.cfg.clone(), self.obs_size);
        let (adv, ret) = r.master.gae(cfg.gamma, cfg.gae_lambda);
        let batch = member_batch(&r.master, (&adv, &ret), cfg.master_minibatch, cfg.epochs, &mut self.rng);
        self.master.update(&[batch], &ppo_step(&cfg, cfg.master_lr));
        if joint {
            // Advantages are traced along each episode, whichever sub-policy acted.
            let (adv, ret) = r.steps.gae(cfg.gamma, cfg.gae_lambda);
            let width = self.subs.head().action_width();
            let batches: Vec<MemberBatch> = (0..self.subs.len())
                .map(|k| {
                    let rows: Vec<usize> = (0..r.acting.len()).filter(|&i| r.acting[i] == k).collect();
                    let s = r.steps.select(&rows, obs, width);
                    let (a, g): (Vec<f32>, Vec<f32>) = rows.iter().map(|&i| (adv[i], ret[i])).unzip();
                    let minibatch = rows.len().div_ceil(cfg.sub_minibatches.max(1));
                    member_batch(&s, (&a, &g), minibatch, cfg.epochs, &mut self.rng)
                })
                .collect();
            self.subs.update(&batches, &ppo_step(&cfg, cfg.sub_lr));
        }
        r
    }

    /// Mini-episodes on `runner` from a new master until `budget` episodes are played (or
    /// `warmup + joint` mini-episodes when `one_iteration`); returns the episodes.
    pub fn train_master(
        &mut self,
        runner: &mut TaskRunner,
        budget: u64,
        one_iteration: bool,
        tick: &(dyn Fn(u64) + Sync),
    ) -> Vec<Episode> {
        self.reset_master();
        let mut out = Vec::new();
        for mini in 0.. {
            let n = net::take(budget, out.len() as u64, self.cfg.mini_episode);
            if n == 0 || (one_iteration && mini >= self.cfg.warmup + self.cfg.joint) {
                break;
            }
            out.extend(self.mini_episode(runner, n, mini >= self.cfg.warmup).episodes);
            tick(n as u64);
        }
        out
    }
}

/// A sub-policy's networks, copied out of the stacked parameters.
pub struct SubPolicy {
    /// Logits, or the Gaussian's means.
    pub actor: Mlp,
    /// The value.
    pub critic: Mlp,
    /// The Gaussian's log-std (empty for logits).
    pub log_std: Vec<f32>,
    /// The tasks' action space: the actor gives logits (discrete) or the Gaussian's means.
    pub space: ActionSpace,
}

impl SubPolicy {
    /// An action sampled at `obs`, with its log-probability.
    pub fn sample(&self, obs: &[f32], rng: &mut Rng) -> (Action, f32) {
        let out = self.actor.forward_vec(obs, 1);
        if let ActionSpace::Discrete { .. } = self.space {
            // The draws of a categorical sample, as every baseline takes them.
            let (a, logp) = net::sample(&out, rng);
            return (Action::Discrete(a), logp);
        }
        let d = Distribution::for_space(self.space, &out, &self.log_std);
        let a = d.sample(rng);
        let logp = d.log_prob(&a);
        (a, logp)
    }

    /// The most likely action at `obs` when `greedy`, else a sampled one.
    pub fn act(&self, obs: &[f32], greedy: bool, rng: &mut Rng) -> Action {
        let out = self.actor.forward_vec(obs, 1);
        let d = Distribution::for_space(self.space, &out, &self.log_std);
        if greedy { d.mode() } else { d.sample(rng) }
    }
}

/// The normalisation of `stats`, clipped to +-[`OBS_CLIP`].
fn input_norm(stats: &RunningMeanStd) -> InputNorm {
    InputNorm { clip: OBS_CLIP, ..stats.input_norm() }
}

/// `raw` through `norm` (in `buf`), or `raw` itself without one.
fn normalised_obs<'a>(norm: Option<&InputNorm>, raw: &'a [f32], buf: &'a mut Vec<f32>) -> &'a [f32] {
    let Some(norm) = norm else { return raw };
    buf.clear();
    buf.extend_from_slice(raw);
    norm.apply(buf);
    buf
}

/// The layer sizes of a network from `obs_size` inputs through `hidden` to `outputs`.
fn sizes(obs_size: usize, hidden: &[usize], outputs: usize) -> Vec<usize> {
    [&[obs_size][..], hidden, &[outputs]].concat()
}

/// `k` actor-critics over `obs_size` observations with `outputs` logits.
fn actor_critics(k: usize, obs_size: usize, outputs: usize, hidden: &[usize], rng: &mut Rng) -> ActorCritics {
    ActorCritics::new(k, &sizes(obs_size, hidden, outputs), &sizes(obs_size, hidden, 1), Head::Categorical, rng)
}

/// The PPO settings of an update with learning rate `lr`.
fn ppo_step(cfg: &MlshConfig, lr: f64) -> PpoStep {
    PpoStep { clip: cfg.clip, epochs: cfg.epochs, max_grad_norm: cfg.max_grad_norm, lr }
}

/// log pi(sub | obs) of the master `mlp`.
fn log_prob_of(mlp: &Mlp, obs: &[f32], sub: usize) -> f32 {
    let logits = mlp.forward_vec(obs, 1);
    crate::stack::Distribution::Categorical { logits: &logits }.log_prob(&crate::space::Action::Discrete(sub))
}

/// MLSH meta-trained on `train` (a task sampled per meta-iteration) for `meta_episodes`, then
/// a new master with the sub-policies kept on `test` for `episodes`. The final master and
/// sub-policies are evaluated for `eval` episodes: the master picks every `macro_duration`
/// steps as in training, without the uniform picks (those are exploration); greedy takes the
/// most likely pick and action, sampled samples both.
pub fn run(
    train: &[TaskEnv],
    test_task: &TaskEnv,
    (meta_episodes, episodes, eval): (u64, u64, u64),
    seed: u64,
    cfg: &MlshConfig,
    tick: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<Episode>, Evaluation, u64)> {
    let mut runners = train
        .iter()
        .enumerate()
        .map(|(i, t)| TaskRunner::any_space(t, Stream::EnvSlot(i as u64).rng(seed)))
        .collect::<Result<Vec<_>>>()?;
    let (obs_size, space) = super::spaces(&runners)?;
    let mut test = super::test_runner(test_task, train.len(), seed, (obs_size, space))?;
    let mut mlsh = Mlsh::new(obs_size, space, seed, cfg);
    let mut task_rng = Stream::EnvSlot(train.len() as u64 + 1).rng(seed);
    let mut done = 0u64;
    while done < meta_episodes {
        let i = task_rng.random_range(0..runners.len());
        done += mlsh.train_master(&mut runners[i], meta_episodes - done, true, tick).len() as u64;
    }
    let out = mlsh.train_master(&mut test, episodes, false, tick);
    let master = mlsh.master.member(0).0;
    let subs = mlsh.sub_policies();
    // The statistics are frozen as they ended training.
    let norm = mlsh.obs_norm();
    let (mut sub, mut seen) = (0, Vec::new());
    let evaluation = crate::evaluate::evaluate_policy(&test_task.env, seed, eval, |raw, _, t, greedy, rng| {
        let obs = normalised_obs(norm.as_ref(), raw, &mut seen);
        if t % cfg.macro_duration as u64 == 0 {
            sub = super::pick(&master.forward_vec(obs, 1), greedy, rng);
        }
        Ok(subs[sub].act(obs, greedy, rng))
    })?;
    let steps = runners.iter().map(|r| r.steps).sum::<u64>() + test.steps;
    Ok((out, evaluation, steps))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baselines::tests::{key, tiny_hidden};

    fn tiny() -> MlshConfig {
        MlshConfig {
            hidden: tiny_hidden(),
            macro_duration: 3,
            warmup: 1,
            joint: 1,
            mini_episode: 2,
            epochs: 2,
            ..MlshConfig::default()
        }
    }

    fn setup(seed: u64) -> (Mlsh, TaskRunner) {
        let runner = TaskRunner::new(&key(1), Stream::EnvSlot(0).rng(seed)).unwrap();
        (Mlsh::new(runner.obs_size, runner.space, seed, &tiny()), runner)
    }

    #[test]
    fn the_master_picks_exactly_every_macro_duration_steps() {
        let (mut m, mut runner) = setup(1);
        let r = m.play(&mut runner, 3);
        let mut step = 0;
        for (e, picks) in r.episodes.iter().zip(&r.picks) {
            let len = e.length as usize;
            assert_eq!(picks, &(0..len).step_by(3).collect::<Vec<_>>());
            // The acting sub-policy changes only at a pick.
            for t in 1..len {
                if t % 3 != 0 {
                    assert_eq!(r.acting[step + t], r.acting[step + t - 1], "switched at step {t}");
                }
            }
            step += len;
        }
        assert_eq!(r.acting.len(), step);
        assert_eq!(r.master.actions.len(), r.picks.iter().map(Vec::len).sum::<usize>());
        // Four sub-policies, all of them picked at some point in 3 long random episodes.
        assert!((0..4).all(|k| r.acting.contains(&k)), "{:?}", r.acting);
        // The master's rewards add up to the episodes' returns.
        let total: f32 = r.episodes.iter().map(|e| e.ret).sum();
        assert!((r.master.rewards.iter().sum::<f32>() - total).abs() < 1e-4);
    }

    #[test]
    fn warm_up_updates_only_the_master_and_the_joint_phase_the_sub_policies() {
        let (mut m, mut runner) = setup(2);
        let subs_bits = |m: &Mlsh| (0..m.subs.len()).map(|k| m.subs.bits(k)).collect::<Vec<_>>();
        let subs0 = subs_bits(&m);
        let master0 = m.master.bits(0);
        let r = m.mini_episode(&mut runner, 2, false);
        assert_ne!(m.master.bits(0), master0, "warm-up did not update the master");
        assert_eq!(subs_bits(&m), subs0, "warm-up changed a sub-policy");
        let master1 = m.master.bits(0);
        let r2 = m.mini_episode(&mut runner, 2, true);
        assert_ne!(m.master.bits(0), master1, "the joint phase updates the master too");
        for (k, before) in subs0.iter().enumerate() {
            let acted = r2.acting.contains(&k);
            assert_eq!(&m.subs.bits(k) != before, acted, "sub-policy {k} (acted: {acted})");
        }
        assert_eq!(r.episodes.len(), 2);
        // A reset master is new; the sub-policies stay.
        let subs2 = subs_bits(&m);
        m.reset_master();
        assert_ne!(m.master.bits(0), master1);
        assert_eq!(subs_bits(&m), subs2);
    }

    /// SwimmerGather with `green` balls and no red ones, 30-step episodes.
    fn swimmer(green: usize) -> TaskEnv {
        let env = crate::env::EnvSpec::new(crate::env::swimmer_gather::ID)
            .with("green", green)
            .with("red", 0)
            .with("max_steps", 30);
        TaskEnv { name: format!("g{green}"), env }
    }

    #[test]
    fn normalised_observations_are_what_every_network_sees() {
        let cfg = MlshConfig { normalize_observations: true, ..tiny() };
        let runner = || TaskRunner::any_space(&swimmer(20), Stream::EnvSlot(0).rng(4)).unwrap();
        let mut played = runner();
        let mut m = Mlsh::new(played.obs_size, played.space, 4, &cfg);
        assert!(Mlsh::new(played.obs_size, played.space, 4, &tiny()).obs_norm().is_none(), "off by default");
        let r = m.play(&mut played, 2);
        let width = r.steps.obs.len() / r.acting.len();
        // The raw observations: the same episodes replayed with the actions taken.
        let (mut replay, mut raw, mut actions) = (runner(), Vec::new(), r.steps.actions.chunks(2));
        for _ in 0..2 {
            replay.play(|obs, _| {
                raw.extend_from_slice(obs);
                Action::Continuous(actions.next().unwrap().to_vec())
            });
        }
        // The stored observations are the raw ones through the running statistics as they stood
        // at each step, clipped to +-5; the statistics end at the whole episode's mean.
        let mut stats = RunningMeanStd::new(width);
        for (raw_row, row) in raw.chunks(width).zip(r.steps.obs.chunks(width)) {
            stats.update(raw_row, |_| true);
            let mut want = raw_row.to_vec();
            input_norm(&stats).apply(&mut want);
            assert_eq!(row, &want[..]);
            assert!(row.iter().all(|v| v.abs() <= OBS_CLIP));
        }
        assert_eq!(m.obs_norm(), Some(input_norm(&stats)));
        let mean = |col: usize| raw.chunks(width).map(|r| f64::from(r[col])).sum::<f64>() / 60.0;
        let norm = m.obs_norm().unwrap();
        for col in [0, 5, 10] {
            assert!((f64::from(norm.mean[col]) - mean(col)).abs() < 1e-4, "column {col}");
        }
        // The master's picks see the same normalised observation as the step they start.
        let starts = r.picks.iter().enumerate().flat_map(|(e, p)| p.iter().map(move |t| 30 * e + t));
        let steps: Vec<&[f32]> = r.steps.obs.chunks(width).collect();
        for (start, row) in starts.zip(r.master.obs.chunks(width)) {
            assert_eq!(row, steps[start], "pick at step {start}");
        }
    }

    #[test]
    fn gaussian_sub_policies_act_in_a_continuous_space_and_learn_their_log_std() {
        let mut runner = TaskRunner::any_space(&swimmer(20), Stream::EnvSlot(0).rng(3)).unwrap();
        let mut m = Mlsh::new(runner.obs_size, runner.space, 3, &tiny());
        assert_eq!(m.subs.head(), Head::Gaussian { dims: 2 });
        assert_eq!(m.master.head(), Head::Categorical, "the master picks a sub-policy");
        let subs = m.sub_policies();
        assert!(subs.iter().all(|s| s.log_std == [0.0, 0.0]), "the log-std starts at 0 (std 1)");
        let r = m.play(&mut runner, 2);
        let steps: usize = r.episodes.iter().map(|e| e.length as usize).sum();
        assert_eq!(steps, 60);
        assert_eq!(r.steps.actions.len(), 2 * steps, "two numbers per action");
        assert_eq!(r.master.actions.len(), 2 * 10, "a pick every 3 steps of 30");
        // Each step's log-probability is the acting sub-policy's Gaussian density of the action.
        let width = r.steps.obs.len() / steps;
        for i in 0..steps {
            let (obs, a) = (&r.steps.obs[i * width..(i + 1) * width], &r.steps.actions[2 * i..2 * i + 2]);
            let sub = &subs[r.acting[i]];
            let mean = sub.actor.forward_vec(obs, 1);
            let want =
                Distribution::Gaussian { mean: &mean, log_std: &sub.log_std }.log_prob(&Action::Continuous(a.to_vec()));
            assert!((r.steps.logp[i] - want).abs() < 1e-5, "step {i}: {} against {want}", r.steps.logp[i]);
        }
        // Sampled with std 1 around means near 0 (an output gain of 0.01): spread actions.
        let spread = r.steps.actions.iter().map(|x| x * x).sum::<f32>() / r.steps.actions.len() as f32;
        assert!((0.5..2.0).contains(&spread), "mean square action {spread}");
        // Warm-up leaves the sub-policies (their log-std too); the joint phase moves the log-std
        // of every sub-policy that acted.
        let log_stds = |m: &Mlsh| (0..m.subs.len()).map(|k| m.subs.log_std(k)).collect::<Vec<_>>();
        let before = log_stds(&m);
        m.mini_episode(&mut runner, 2, false);
        assert_eq!(log_stds(&m), before);
        let r = m.mini_episode(&mut runner, 2, true);
        for (k, ls) in log_stds(&m).iter().enumerate() {
            assert_eq!(ls != &before[k], r.acting.contains(&k), "sub-policy {k}: {ls:?}");
        }
        // Greedy play is the mean, sampled play is not.
        let obs = &r.steps.obs[..width];
        let sub = &m.sub_policies()[0];
        let mean = sub.actor.forward_vec(obs, 1);
        let mut rng = Stream::Policy.rng(0);
        assert_eq!(sub.act(obs, true, &mut rng), Action::Continuous(mean.clone()));
        assert_ne!(sub.act(obs, false, &mut rng), Action::Continuous(mean));
    }

    #[test]
    fn a_continuous_run_is_deterministic_and_refuses_a_discrete_new_task() {
        let cfg = MlshConfig { macro_duration: 5, ..tiny() };
        let run_it = |seed| run(&[swimmer(22), swimmer(20)], &swimmer(18), (4, 3, 2), seed, &cfg, &|_| {}).unwrap();
        let a = run_it(4);
        assert_eq!(a.0.len(), 3);
        assert!(a.0.iter().all(|e| e.length == 30), "{:?}", a.0);
        assert_eq!(a.1.episodes, 2);
        assert_eq!(a.2, (4 + 3) * 30, "the steps of meta-training and of the new task");
        assert_eq!(a, run_it(4));
        // The returns of so short episodes are mostly 0: determinism is shown on what learned.
        let learned = |seed| {
            let mut runner = TaskRunner::any_space(&swimmer(20), Stream::EnvSlot(0).rng(seed)).unwrap();
            let mut m = Mlsh::new(runner.obs_size, runner.space, seed, &cfg);
            m.mini_episode(&mut runner, 2, true);
            ((0..m.subs.len()).map(|k| m.subs.bits(k)).collect::<Vec<_>>(), m.master.bits(0))
        };
        assert_eq!(learned(4), learned(4));
        assert_ne!(learned(4), learned(5));
        let err = run(&[swimmer(22)], &key(3), (1, 1, 1), 0, &cfg, &|_| {}).unwrap_err();
        assert!(matches!(err, crate::error::Error::FailedPrecondition(ref r) if r.contains("observation")), "{err}");
        let err = run(&[swimmer(22), key(1)], &key(3), (1, 1, 1), 0, &cfg, &|_| {}).unwrap_err();
        assert!(matches!(err, crate::error::Error::FailedPrecondition(ref r) if r.contains("key1")), "{err}");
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
