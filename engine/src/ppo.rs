//! PPO (Schulman et al. 2017) for a PRR stack: clipped surrogate, GAE, value loss, entropy
//! bonus, advantage normalisation, Adam with gradient-norm clipping, minibatches and epochs, and
//! N environments stepped in lock-step with one batched forward pass.
//!
//! What is trained: at most one module (always the last in module order), the weight vector `w`
//! (optionally), a per-task log-std for continuous actions, and a separate critic. Every other
//! module is frozen: it lives only as a plain [`Mlp`], never enters the `tch` variable store, and
//! its outputs are computed once per sample during the rollout and cached in the buffer.
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::{Rng as _, SeedableRng};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn, nn::OptimizerConfig};

use crate::env::{EnvSpec, Environment, Rng};
use crate::error::{Error, Result};
use crate::mlp::{Activation, Mlp, Scratch};
use crate::space::{Action, ActionSpace};
use crate::stack::{Distribution, combine, normalise};
use crate::torch::{FlatBuilder, FlatMlp, gaussian_log_prob, to_vec};

/// PPO hyperparameters. Defaults follow CleanRL's `ppo.py` where it has one.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PpoConfig {
    /// Environments stepped in lock-step (default 8).
    pub num_envs: usize,
    /// Steps per environment per rollout (default 128).
    pub num_steps: usize,
    /// Discount factor (default 0.99).
    pub gamma: f64,
    /// GAE lambda (default 0.95).
    pub gae_lambda: f64,
    /// Surrogate clipping coefficient (default 0.2).
    pub clip: f64,
    /// Clip the value loss around the old values as CleanRL does (default true).
    pub clip_value_loss: bool,
    /// Entropy bonus coefficient (default 0.01).
    pub entropy_coef: f64,
    /// Value loss coefficient (default 0.5).
    pub value_coef: f64,
    /// Adam learning rate (default 2.5e-4).
    pub learning_rate: f64,
    /// Anneal the learning rate linearly to 0 over the budget (default true).
    pub anneal_lr: bool,
    /// Learning-rate multiplier for the weight vector `w` (default 1.0).
    pub weight_lr_scale: f64,
    /// Passes over each rollout (default 4).
    pub epochs: usize,
    /// Minibatches per pass (default 4).
    pub minibatches: usize,
    /// Global gradient-norm clip (default 0.5).
    pub max_grad_norm: f64,
    /// Normalise advantages per minibatch (default true).
    pub normalize_advantages: bool,
    /// Hidden layer sizes of new modules and of the critic (default [64, 64]).
    pub hidden: Vec<usize>,
    /// Nonlinearity of new modules and of the critic (default tanh).
    pub activation: Activation,
    /// Initial log-std of a new continuous task (default 0).
    pub init_log_std: f32,
    /// Floor of the trained module's weight after each projection (default 0.01). The new
    /// module's weight starts at 0 (Algorithm 1), but a weight held at exactly 0 passes no
    /// gradient to the module, so the residual could never start to learn; 0 disables the floor.
    pub min_trained_weight: f32,
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            num_envs: 8,
            num_steps: 128,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip: 0.2,
            clip_value_loss: true,
            entropy_coef: 0.01,
            value_coef: 0.5,
            learning_rate: 2.5e-4,
            anneal_lr: true,
            weight_lr_scale: 1.0,
            epochs: 4,
            minibatches: 4,
            max_grad_norm: 0.5,
            normalize_advantages: true,
            hidden: vec![64, 64],
            activation: Activation::Tanh,
            init_log_std: 0.0,
            min_trained_weight: 0.01,
        }
    }
}

impl PpoConfig {
    /// Rejects values that cannot train, naming the field.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("num_envs", self.num_envs),
            ("num_steps", self.num_steps),
            ("epochs", self.epochs),
            ("minibatches", self.minibatches),
        ];
        for (name, v) in positive {
            if v == 0 {
                return Err(Error::param(name, "must be at least 1"));
            }
        }
        if self.minibatches > self.num_envs * self.num_steps {
            return Err(Error::param("minibatches", "more minibatches than samples per rollout"));
        }
        let unit = [("gamma", self.gamma), ("gae_lambda", self.gae_lambda)];
        for (name, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                return Err(Error::param(name, "must be in [0, 1]"));
            }
        }
        let nonneg = [
            ("clip", self.clip),
            ("entropy_coef", self.entropy_coef),
            ("value_coef", self.value_coef),
            ("max_grad_norm", self.max_grad_norm),
            ("weight_lr_scale", self.weight_lr_scale),
        ];
        for (name, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::param(name, "must be a finite number >= 0"));
            }
        }
        if !(0.0..=1.0).contains(&self.min_trained_weight) {
            return Err(Error::param("min_trained_weight", "must be in [0, 1]"));
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(Error::param("learning_rate", "must be > 0"));
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(Error::param("hidden", "needs at least one layer, all sizes >= 1"));
        }
        Ok(())
    }
}

/// When training stops.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Budget {
    /// After this many finished episodes (over all environments).
    Episodes(u64),
    /// After this many environment steps.
    Steps(u64),
}

/// A task that training samples from: its name and environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskEnv {
    /// The task's name.
    pub name: String,
    /// Its environment.
    pub env: EnvSpec,
}

/// Everything one PPO run needs.
#[derive(Clone, Debug)]
pub struct Setup {
    /// Frozen modules, in module order (they come first).
    pub frozen: Vec<Mlp>,
    /// The trainable module's initial parameters (last in module order), or none (weights only).
    pub trainable: Option<Mlp>,
    /// Initial weight vector over frozen modules then the trainable one.
    pub weights: Vec<f32>,
    /// Whether `w` is learned.
    pub train_weights: bool,
    /// Initial log-std (continuous action spaces).
    pub log_std: Option<Vec<f32>>,
    /// The tasks of the mask; each episode samples one uniformly.
    pub tasks: Vec<TaskEnv>,
    /// When to stop.
    pub budget: Budget,
    /// Seed of every random choice (initialisation is the caller's).
    pub seed: u64,
    /// Hyperparameters.
    pub config: PpoConfig,
}

/// One finished episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Index into [`Setup::tasks`].
    pub task: usize,
    /// Undiscounted return (task-scaled rewards).
    pub ret: f32,
    /// Steps taken.
    pub length: u32,
}

/// A progress report, sent after every update.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Progress {
    /// Episodes finished so far.
    pub episodes: u64,
    /// Environment steps so far.
    pub steps: u64,
    /// Fraction of the budget done, in [0, 1].
    pub fraction: f64,
    /// Mean return of the last 100 episodes.
    pub recent_return: f32,
    /// The current normalised weight vector.
    pub weights: Vec<f32>,
    /// Last minibatch's surrogate loss.
    pub policy_loss: f32,
    /// Last minibatch's value loss.
    pub value_loss: f32,
    /// Last minibatch's entropy.
    pub entropy: f32,
    /// Environment steps per second so far (rollouts and updates together).
    pub steps_per_sec: f64,
}

/// What a run returns.
#[derive(Clone, Debug)]
pub struct Outcome {
    /// The trained module, if one was trained.
    pub trainable: Option<Mlp>,
    /// The final (projected, not normalised) weight vector.
    pub weights: Vec<f32>,
    /// The final log-std (continuous action spaces).
    pub log_std: Option<Vec<f32>>,
    /// Every finished episode, in order of completion (exactly the budget for episode budgets).
    pub episodes: Vec<Episode>,
    /// (episodes finished, normalised weights) after every update.
    pub weight_history: Vec<(u64, Vec<f32>)>,
    /// Environment steps taken.
    pub steps: u64,
    /// The trained critic.
    pub critic: Mlp,
}

/// Callbacks into a running training.
#[derive(Default)]
pub struct Hooks<'a> {
    /// Called after every update.
    pub progress: Option<&'a mut dyn FnMut(&Progress)>,
    /// Checked before every rollout: set it to stop with [`Error::Cancelled`].
    pub cancel: Option<&'a AtomicBool>,
}

/// Per-environment-slot state: one environment per task, the current task, episode counters.
struct Slot {
    envs: Vec<Box<dyn Environment>>,
    task: usize,
    ret: f32,
    len: u32,
    rng: Rng,
}

/// The rollout buffer (all row-major, `T * N` rows, step-major).
struct Buffer {
    obs: Vec<f32>,
    frozen: Vec<f32>,
    actions_i: Vec<i64>,
    actions_f: Vec<f32>,
    logp: Vec<f32>,
    values: Vec<f32>,
    rewards: Vec<f32>,
    dones: Vec<f32>,
}

/// Runs PPO as `setup` says.
pub fn train(setup: Setup, mut hooks: Hooks<'_>) -> Result<Outcome> {
    let cfg = setup.config.clone();
    cfg.validate()?;
    if setup.tasks.is_empty() {
        return Err(Error::param("tasks", "at least one task is needed"));
    }
    if matches!(setup.budget, Budget::Episodes(0) | Budget::Steps(0)) {
        return Err(Error::param("budget", "must be at least 1"));
    }
    let n_modules = setup.frozen.len() + usize::from(setup.trainable.is_some());
    if n_modules == 0 || setup.weights.len() != n_modules {
        return Err(Error::param("weights", format!("{} weights for {n_modules} modules", setup.weights.len())));
    }
    let probe = setup.tasks[0].env.make()?;
    let (obs_size, space) = (probe.observation_size(), probe.action_space());
    for t in &setup.tasks {
        let e = t.env.make()?;
        if e.observation_size() != obs_size || e.action_space() != space {
            return Err(Error::FailedPrecondition(format!(
                "task {} has other spaces than task {}",
                t.name, setup.tasks[0].name
            )));
        }
    }
    for m in setup.frozen.iter().chain(&setup.trainable) {
        if m.input_size() != obs_size || m.output_size() != space.output_size() {
            return Err(Error::FailedPrecondition(format!(
                "a module maps {} -> {}, the environment needs {obs_size} -> {}",
                m.input_size(),
                m.output_size(),
                space.output_size()
            )));
        }
    }
    let width = space.output_size();
    let continuous = matches!(space, ActionSpace::Continuous { .. });
    let (n, t_len, kf) = (cfg.num_envs, cfg.num_steps, setup.frozen.len());

    tch::set_num_threads(1);
    let mut master = Rng::seed_from_u64(setup.seed);
    let vs = nn::VarStore::new(Device::Cpu);
    let critic_init = Mlp::orthogonal(&[&[obs_size][..], &cfg.hidden, &[1]].concat(), 1.0, cfg.activation, &mut master);
    // Every trainable number but `w` lives in one flat variable (see `FlatMlp`).
    let mut flat = FlatBuilder::default();
    let critic = flat.push_mlp(&critic_init);
    let module = setup.trainable.as_ref().map(|m| flat.push_mlp(m));
    let log_std_at = continuous.then(|| {
        let init = setup.log_std.clone().unwrap_or_else(|| vec![cfg.init_log_std; width]);
        flat.push_vec(&init)
    });
    let theta = vs.root().var_copy("theta", &Tensor::from_slice(&flat.values));
    let mut theta_host = flat.values.clone();
    // A single module needs no weight vector: w_hat = [1] whatever w is.
    let learn_w = setup.train_weights && n_modules > 1;
    let w_var = learn_w.then(|| vs.root().set_group(1).var_copy("w", &Tensor::from_slice(&setup.weights)));
    let mut opt = nn::Adam::default().eps(1e-5).build(&vs, cfg.learning_rate)?;

    // Plain-Rust copies used for rollouts, refreshed after every update.
    let mut cur_module = setup.trainable.clone();
    let mut cur_critic = critic_init.clone();
    let mut w = setup.weights.clone();
    let mut log_std = log_std_at.map(|(o, l)| theta_host[o..o + l].to_vec()).unwrap_or_default();

    let mut slots = Vec::with_capacity(n);
    let mut obs = vec![0.0f32; n * obs_size];
    for i in 0..n {
        let mut rng = Rng::seed_from_u64(setup.seed);
        rng.set_stream(1 + i as u64);
        let envs = setup.tasks.iter().map(|t| t.env.make()).collect::<Result<Vec<_>>>()?;
        let mut slot = Slot { envs, task: 0, ret: 0.0, len: 0, rng };
        slot.task = slot.rng.random_range(0..setup.tasks.len());
        slot.envs[slot.task].reset(&mut slot.rng, &mut obs[i * obs_size..(i + 1) * obs_size]);
        slots.push(slot);
    }
    let mut policy_rng = Rng::seed_from_u64(setup.seed);
    policy_rng.set_stream(1 << 40);

    let rows = n * t_len;
    let mut buf = Buffer {
        obs: vec![0.0; rows * obs_size],
        frozen: vec![0.0; rows * kf * width],
        actions_i: vec![0; rows],
        actions_f: vec![0.0; if continuous { rows * width } else { 0 }],
        logp: vec![0.0; rows],
        values: vec![0.0; rows],
        rewards: vec![0.0; rows],
        dones: vec![0.0; rows],
    };
    let mut outs: Vec<Vec<f32>> = vec![Vec::new(); n_modules];
    let (mut value_out, mut scratch, mut combined) = (Vec::new(), Scratch::default(), vec![0.0f32; n * width]);
    let mut episodes: Vec<Episode> = Vec::new();
    let mut weight_history = Vec::new();
    let mut steps: u64 = 0;
    let started = Instant::now();
    let mut done_budget = false;

    while !done_budget {
        if hooks.cancel.is_some_and(|c| c.load(Ordering::Relaxed)) {
            return Err(Error::Cancelled);
        }
        let fraction = budget_fraction(setup.budget, episodes.len() as u64, steps);
        let lr = if cfg.anneal_lr { cfg.learning_rate * (1.0 - fraction).max(0.0) } else { cfg.learning_rate };
        opt.set_lr_group(0, lr);
        if learn_w {
            opt.set_lr_group(1, lr * cfg.weight_lr_scale);
        }
        let w_hat = normalise(&w);
        // ---- rollout ----
        let mut filled = 0;
        for t in 0..t_len {
            let base = t * n;
            buf.obs[base * obs_size..(base + n) * obs_size].copy_from_slice(&obs);
            for (k, m) in setup.frozen.iter().chain(cur_module.as_ref()).enumerate() {
                m.forward(&obs, n, &mut outs[k], &mut scratch);
            }
            for (k, out_k) in outs.iter().enumerate().take(kf) {
                for e in 0..n {
                    let dst = ((base + e) * kf + k) * width;
                    buf.frozen[dst..dst + width].copy_from_slice(&out_k[e * width..(e + 1) * width]);
                }
            }
            let refs: Vec<&[f32]> = outs.iter().map(Vec::as_slice).collect();
            combine(&w_hat, &refs, &mut combined);
            cur_critic.forward(&obs, n, &mut value_out, &mut scratch);
            for (e, slot) in slots.iter_mut().enumerate() {
                let row = base + e;
                let head = &combined[e * width..(e + 1) * width];
                let dist = if continuous {
                    Distribution::Gaussian { mean: head, log_std: &log_std }
                } else {
                    Distribution::Categorical { logits: head }
                };
                let action = dist.sample(&mut policy_rng);
                buf.logp[row] = dist.log_prob(&action);
                buf.values[row] = value_out[e];
                match &action {
                    Action::Discrete(a) => buf.actions_i[row] = *a as i64,
                    Action::Continuous(x) => buf.actions_f[row * width..(row + 1) * width].copy_from_slice(x),
                }
                let o = &mut obs[e * obs_size..(e + 1) * obs_size];
                let step = slot.envs[slot.task].step(&action, &mut slot.rng, o);
                let mut reward = step.reward;
                slot.ret += step.reward;
                slot.len += 1;
                if step.truncated && !step.terminated {
                    // Bootstrap through a time limit: the episode did not really end.
                    let mut v = Vec::new();
                    cur_critic.forward(o, 1, &mut v, &mut scratch);
                    reward += (cfg.gamma as f32) * v[0];
                }
                buf.rewards[row] = reward;
                let done = step.terminated || step.truncated;
                buf.dones[row] = if done { 1.0 } else { 0.0 };
                if done {
                    episodes.push(Episode { task: slot.task, ret: slot.ret, length: slot.len });
                    slot.ret = 0.0;
                    slot.len = 0;
                    slot.task = slot.rng.random_range(0..setup.tasks.len());
                    slot.envs[slot.task].reset(&mut slot.rng, o);
                }
            }
            steps += n as u64;
            filled = t + 1;
            if budget_reached(setup.budget, episodes.len() as u64, steps) {
                done_budget = true;
                break;
            }
        }
        if let Budget::Episodes(b) = setup.budget {
            episodes.truncate(b as usize);
        }
        if done_budget && filled < t_len {
            // The budget ran out mid-rollout: the partial rollout is not used for an update.
            break;
        }
        // ---- advantages ----
        cur_critic.forward(&obs, n, &mut value_out, &mut scratch);
        let (adv, ret) = gae(&buf, &value_out, n, t_len, cfg.gamma as f32, cfg.gae_lambda as f32);
        // ---- update ----
        let stats = update(
            &cfg,
            &buf,
            &adv,
            &ret,
            UpdateVars {
                theta: &theta,
                module: module.as_ref(),
                critic: &critic,
                w: w_var.as_ref(),
                fixed_w: &w,
                log_std: log_std_at,
            },
            Dims { rows, obs_size, kf, width, continuous },
            &mut opt,
            &mut policy_rng,
        )?;
        tch::no_grad(|| {
            if let Some(wv) = &w_var {
                let _ = wv.shallow_clone().clamp_(0.0, 1.0);
                if module.is_some() && cfg.min_trained_weight > 0.0 {
                    let _ = wv.narrow(0, kf as i64, 1).clamp_min_(cfg.min_trained_weight as f64);
                }
            }
        });
        if let Some(wv) = &w_var {
            w = to_vec(wv);
            if w.iter().all(|x| *x == 0.0) {
                // Never let the weight vector collapse to zero: keep the pre-update vector.
                tch::no_grad(|| wv.shallow_clone().copy_(&Tensor::from_slice(&w_hat)));
                w = w_hat.clone();
            }
        }
        let n_theta = theta_host.len();
        theta.copy_data(&mut theta_host, n_theta);
        if let (Some(m), Some(cur)) = (&module, cur_module.as_mut()) {
            m.copy_into(&theta_host, cur);
        }
        critic.copy_into(&theta_host, &mut cur_critic);
        if let Some((o, l)) = log_std_at {
            log_std.copy_from_slice(&theta_host[o..o + l]);
        }
        let w_hat = normalise(&w);
        weight_history.push((episodes.len() as u64, w_hat.clone()));
        let progress = Progress {
            episodes: episodes.len() as u64,
            steps,
            fraction: budget_fraction(setup.budget, episodes.len() as u64, steps),
            recent_return: recent_mean(&episodes, 100),
            weights: w_hat,
            policy_loss: stats.0,
            value_loss: stats.1,
            entropy: stats.2,
            steps_per_sec: steps as f64 / started.elapsed().as_secs_f64().max(1e-9),
        };
        if let Some(cb) = hooks.progress.as_mut() {
            cb(&progress);
        }
    }
    Ok(Outcome {
        trainable: cur_module,
        weights: w,
        log_std: log_std_at.map(|_| log_std),
        episodes,
        weight_history,
        steps,
        critic: cur_critic,
    })
}

/// Mean return of the last `k` episodes (0 when there are none).
pub fn recent_mean(episodes: &[Episode], k: usize) -> f32 {
    let tail = &episodes[episodes.len().saturating_sub(k)..];
    if tail.is_empty() { 0.0 } else { tail.iter().map(|e| e.ret).sum::<f32>() / tail.len() as f32 }
}

fn budget_reached(b: Budget, episodes: u64, steps: u64) -> bool {
    match b {
        Budget::Episodes(x) => episodes >= x,
        Budget::Steps(x) => steps >= x,
    }
}

fn budget_fraction(b: Budget, episodes: u64, steps: u64) -> f64 {
    let (done, total) = match b {
        Budget::Episodes(x) => (episodes, x),
        Budget::Steps(x) => (steps, x),
    };
    (done as f64 / total.max(1) as f64).min(1.0)
}

/// Generalised advantage estimation over a step-major buffer; `last_values` are V(s_T).
fn gae(buf: &Buffer, last_values: &[f32], n: usize, t_len: usize, gamma: f32, lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let mut adv = vec![0.0f32; n * t_len];
    for (e, &bootstrap) in last_values.iter().enumerate().take(n) {
        let mut last = 0.0f32;
        for t in (0..t_len).rev() {
            let row = t * n + e;
            let next_v = if t + 1 == t_len { bootstrap } else { buf.values[row + n] };
            let live = 1.0 - buf.dones[row];
            let delta = buf.rewards[row] + gamma * next_v * live - buf.values[row];
            last = delta + gamma * lambda * live * last;
            adv[row] = last;
        }
    }
    let ret = adv.iter().zip(&buf.values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

struct UpdateVars<'a> {
    theta: &'a Tensor,
    module: Option<&'a FlatMlp>,
    critic: &'a FlatMlp,
    w: Option<&'a Tensor>,
    fixed_w: &'a [f32],
    log_std: Option<(usize, usize)>,
}

#[derive(Clone, Copy)]
struct Dims {
    rows: usize,
    obs_size: usize,
    kf: usize,
    width: usize,
    continuous: bool,
}

/// Epochs of minibatch updates on one rollout; returns the last (policy, value, entropy) losses.
#[allow(clippy::too_many_arguments)]
fn update(
    cfg: &PpoConfig,
    buf: &Buffer,
    adv: &[f32],
    ret: &[f32],
    vars: UpdateVars<'_>,
    d: Dims,
    opt: &mut nn::Optimizer,
    rng: &mut Rng,
) -> Result<(f32, f32, f32)> {
    let (rows, kf, width) = (d.rows as i64, d.kf as i64, d.width as i64);
    let act_cols = if d.continuous { width } else { 1 };
    // One table of every per-sample number, so that a minibatch is one row gather and views:
    // [obs | frozen outputs | action | logp_old | value_old | advantage | return].
    let cols = d.obs_size as i64 + kf * width + act_cols + 4;
    let mut table = Vec::with_capacity(d.rows * cols as usize);
    for r in 0..d.rows {
        table.extend_from_slice(&buf.obs[r * d.obs_size..(r + 1) * d.obs_size]);
        let fw = d.kf * d.width;
        table.extend_from_slice(&buf.frozen[r * fw..(r + 1) * fw]);
        if d.continuous {
            table.extend_from_slice(&buf.actions_f[r * d.width..(r + 1) * d.width]);
        } else {
            table.push(buf.actions_i[r] as f32);
        }
        table.extend_from_slice(&[buf.logp[r], buf.values[r], adv[r], ret[r]]);
    }
    let table = Tensor::from_slice(&table).view([rows, cols]);
    let (c_obs, c_frozen, c_act) = (0, d.obs_size as i64, d.obs_size as i64 + kf * width);
    let c_tail = c_act + act_cols;
    // Without a learned w the normalised weights are constants.
    let fixed_w_hat = Tensor::from_slice(&normalise(vars.fixed_w));
    let ls_t = vars.log_std.map(|(o, l)| vars.theta.narrow(0, o as i64, l as i64));
    let mb = d.rows / cfg.minibatches;
    let mut idx: Vec<i64> = (0..rows).collect();
    let mut last = None;
    for _ in 0..cfg.epochs {
        idx.shuffle(rng);
        let shuffled = table.index_select(0, &Tensor::from_slice(&idx));
        for k in 0..cfg.minibatches {
            let m = shuffled.narrow(0, (k * mb) as i64, mb as i64);
            let o = m.narrow(1, c_obs, d.obs_size as i64);
            let w_hat = match vars.w {
                Some(w) => w / w.sum(Kind::Float).clamp_min(1e-8),
                None => fixed_w_hat.shallow_clone(),
            };
            let mut out: Option<Tensor> = None;
            if kf > 0 {
                let fm = m.narrow(1, c_frozen, kf * width).view([mb as i64, kf, width]);
                out = Some((fm * w_hat.narrow(0, 0, kf).view([1, kf, 1])).sum_dim_intlist(1, false, Kind::Float));
            }
            if let Some(module) = vars.module {
                let a = module.forward(vars.theta, &o);
                let a = if kf > 0 { a * w_hat.narrow(0, kf, 1) } else { a };
                out = Some(match out {
                    Some(x) => x + a,
                    None => a,
                });
            }
            let out = out.ok_or_else(|| Error::FailedPrecondition("nothing to combine".into()))?;
            let act = m.narrow(1, c_act, act_cols);
            let (logp, entropy) = match &ls_t {
                Some(ls) => {
                    let ls = ls.view([1, width]);
                    let lp = gaussian_log_prob(&out, &ls, &act);
                    let ent = ls.sum(Kind::Float) + 0.5 * (1.0 + (2.0 * std::f64::consts::PI).ln()) * width as f64;
                    (lp, ent)
                }
                None => {
                    let lsm = out.log_softmax(-1, Kind::Float);
                    let lp = lsm.gather(1, &act.to_kind(Kind::Int64), false).squeeze_dim(1);
                    let ent = -(lsm.exp() * &lsm).sum_dim_intlist(-1, false, Kind::Float).mean(Kind::Float);
                    (lp, ent)
                }
            };
            let tail = m.narrow(1, c_tail, 4);
            let (logp_old, v_old, mut a, r) =
                (tail.select(1, 0), tail.select(1, 1), tail.select(1, 2), tail.select(1, 3));
            if cfg.normalize_advantages && mb > 1 {
                a = (&a - a.mean(Kind::Float)) / (a.std(true) + 1e-8);
            }
            let ratio = (&logp - logp_old).exp();
            let pg1 = -&a * &ratio;
            let pg2 = -&a * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip);
            let pg_loss = pg1.maximum(&pg2).mean(Kind::Float);
            let v = vars.critic.forward(vars.theta, &o).squeeze_dim(1);
            let v_loss = if cfg.clip_value_loss {
                let v_clipped = &v_old + (&v - &v_old).clamp(-cfg.clip, cfg.clip);
                let l1 = (&v - &r).square();
                let l2 = (v_clipped - &r).square();
                l1.maximum(&l2).mean(Kind::Float) * 0.5
            } else {
                (&v - &r).square().mean(Kind::Float) * 0.5
            };
            let loss = &pg_loss - &entropy * cfg.entropy_coef + &v_loss * cfg.value_coef;
            opt.zero_grad();
            loss.backward();
            opt.clip_grad_norm(cfg.max_grad_norm);
            opt.step();
            last = Some((pg_loss, v_loss, entropy));
        }
    }
    match last {
        Some((p, v, e)) => Ok((f32::try_from(&p)?, f32::try_from(&v)?, f32::try_from(&e)?)),
        None => Ok((0.0, 0.0, 0.0)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::{cartpole_task, cleanrl_cartpole};

    #[test]
    fn ppo_learns_cartpole_within_a_small_budget() {
        let (_, o) =
            crate::algo::ppo_scratch(&cartpole_task(), Budget::Steps(80_000), 1, &cleanrl_cartpole(), Hooks::default())
                .unwrap();
        let last = recent_mean(&o.episodes, 50);
        assert!(last >= 195.0, "mean return of the last 50 episodes: {last}");
        // Returns climbed from the random policy's ~20.
        assert!(recent_mean(&o.episodes[..20], 20) < 60.0);
    }

    #[test]
    fn progress_is_reported_and_budget_is_exact() {
        let mut seen = Vec::new();
        let mut cb = |p: &Progress| seen.push(p.clone());
        let cfg = PpoConfig { num_envs: 2, num_steps: 64, hidden: vec![8], ..PpoConfig::default() };
        let hooks = Hooks { progress: Some(&mut cb), cancel: None };
        let (_, o) = crate::algo::ppo_scratch(&cartpole_task(), Budget::Episodes(30), 3, &cfg, hooks).unwrap();
        assert_eq!(o.episodes.len(), 30);
        assert!(!seen.is_empty());
        assert!(seen.windows(2).all(|w| w[0].episodes <= w[1].episodes && w[0].steps < w[1].steps));
        assert!(seen.iter().all(|p| p.weights == vec![1.0] && p.fraction <= 1.0));
    }

    #[test]
    fn bad_config_is_rejected_with_the_field() {
        let cfg = PpoConfig { minibatches: 0, ..PpoConfig::default() };
        assert!(matches!(cfg.validate(), Err(Error::InvalidParameter { ref name, .. }) if name == "minibatches"));
        let cfg = PpoConfig { gamma: 1.5, ..PpoConfig::default() };
        assert!(matches!(cfg.validate(), Err(Error::InvalidParameter { ref name, .. }) if name == "gamma"));
        let cfg: std::result::Result<PpoConfig, _> = serde_json::from_str(r#"{"learning_rat": 1}"#);
        assert!(cfg.is_err(), "unknown hyperparameter names are refused");
    }
}
