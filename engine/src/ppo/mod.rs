//! PPO (Schulman et al. 2017) for a PRR stack: clipped surrogate, GAE, value loss, entropy
//! bonus, advantage normalisation, Adam with gradient-norm clipping, minibatches and epochs, and
//! N environments stepped in lock-step with one batched forward pass.
//!
//! What is trained: at most one module (always the last in module order), the weight vector `w`
//! (optionally), a per-task log-std for continuous actions, and a separate critic. Every other
//! module is frozen: it lives only as a plain [`Mlp`], never enters the `tch` variable store, and
//! its outputs are computed once per sample during the rollout and cached in the buffer.
//!
//! One run is a [`Trainer`]; its main loop ([`Trainer::run`]) reads like CleanRL's `ppo.py`:
//! collect a rollout ([`rollout`], through the [`EnvBatch`] interface), compute advantages
//! (`gae`), update (`update`, with `adam`), project the weights, report progress, checkpoint
//! ([`checkpoint`]). A run can hand out a [`Checkpoint`] after any update (see
//! [`Hooks`]); a run resumed from it gives bit for bit the [`Outcome`] of the uninterrupted run,
//! so training survives restarts.
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::env::EnvSpec;
use crate::error::{Error, Result};
use crate::mlp::{Mlp, Scratch};
use crate::rng::{Rng, Stream};
use crate::space::ActionSpace;
use crate::stack::{normalise, project};
use crate::torch::{FlatBuilder, FlatMlp, to_vec};

pub(crate) mod adam;
pub mod checkpoint;
mod checks;
mod config;
mod gae;
pub mod normalisers;
mod packed;
pub mod record;
pub mod rollout;
mod update;

#[cfg(test)]
mod batch_tests;
#[cfg(test)]
mod continuous_tests;
#[cfg(test)]
mod stop_tests;
#[cfg(test)]
mod tests;

use adam::Adam;
use checkpoint::Fingerprint;
pub use checkpoint::{CHECKPOINT_FORMAT, Checkpoint, EnvState, SlotState};
use checks::{check_setup, check_spaces};
pub use config::{
    Budget, CLEANRL_LEARNING_RATE, DEFAULT_EPOCHS, DEFAULT_LEARNING_RATE, DEFAULT_WEIGHT_LR_SCALE, MAX_EPOCHS,
    MAX_HIDDEN_LAYERS, MAX_HIDDEN_SIZE, MAX_MINIBATCHES, MAX_NUM_ENVS, MAX_NUM_STEPS, MAX_ROLLOUT_ROWS, MAX_RUN_BYTES,
    PpoConfig,
};
use normalisers::{Normalisers, ObsNorm, RunningMeanStd};
pub use record::{Curve, CurvePoint, EpisodeRecord, MAX_CURVE_POINTS, RECENT_EPISODES};
use rollout::{Buffer, Work};
pub use rollout::{EnvBatch, LocalEnvs, StepBatch};
use update::Losses;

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
    /// The finished episodes (exactly the budget for episode budgets): how many, the last 100
    /// and the learning curve. [`Hooks::episodes`] hands out every one of them.
    pub episodes: EpisodeRecord,
    /// The normalised weight vector after every update (x: episodes finished), downsampled;
    /// its [`samples`](Curve::samples) are the updates. [`Hooks::progress`] has every one.
    pub weight_curve: Curve,
    /// Environment steps taken.
    pub steps: u64,
    /// The trained critic.
    pub critic: Mlp,
}

/// What [`Hooks::episodes`] calls with a rollout's finished episodes.
pub type EpisodesHook<'a> = dyn FnMut(&[Episode]) + 'a;

/// Callbacks into a running training, and where it starts from.
#[derive(Default)]
pub struct Hooks<'a> {
    /// Called after every update.
    pub progress: Option<&'a mut dyn FnMut(&Progress)>,
    /// Called after every rollout with the episodes it finished within the budget, in order:
    /// for a caller that wants every episode (the outcome and the checkpoints keep only the
    /// last 100 and a downsampled curve). A resumed run hands out the episodes after its
    /// checkpoint.
    pub episodes: Option<&'a mut EpisodesHook<'a>>,
    /// Checked before every rollout step, epoch and minibatch: set it to stop with
    /// [`Error::Cancelled`] within one environment step or one minibatch.
    pub cancel: Option<&'a AtomicBool>,
    /// Called after an update once `checkpoint_every` has passed since the run started or since
    /// the last call, or when `checkpoint_now` is set (never after the last update: the run is
    /// then finished), and once more when `interrupt` stops the run. Without `interrupt`, the
    /// [`Checkpoint`] is only built for a call.
    pub checkpoint: Option<&'a mut dyn FnMut(&Checkpoint)>,
    /// How often `checkpoint` is called (`Duration::ZERO` = after every update).
    pub checkpoint_every: Duration,
    /// Set it to stop as `cancel` does (within one environment step or one minibatch, with
    /// [`Error::Cancelled`]), but with `checkpoint` called first with the state of the last
    /// update boundary (the start of the rollout or update in progress), which a resumed run
    /// continues from exactly: for a shutdown that cannot wait for a long update. While it is
    /// given, the run keeps that state (theta, `w` and the Adam moments copied, and the bounded
    /// rest of a [`Checkpoint`]) at every boundary where it took no checkpoint.
    pub interrupt: Option<&'a AtomicBool>,
    /// Set it to have `checkpoint` called after the next update, however long ago the last call
    /// was (e.g. to checkpoint and stop at a shutdown). The run only reads it: while it stays
    /// set, `checkpoint` is called after every update.
    pub checkpoint_now: Option<&'a AtomicBool>,
    /// Continue from this checkpoint instead of starting fresh (it must come from a run with the
    /// same [`Setup`]; another is refused with [`Error::InvalidInput`]).
    pub resume: Option<Checkpoint>,
    /// Step these environments instead of [`LocalEnvs`] of the setup's tasks (remote games:
    /// their episode's task is an index into [`Setup::tasks`]). Taken by [`train`].
    pub envs: Option<Box<dyn EnvBatch>>,
}

/// What follows an iteration of [`Trainer::run`].
enum Next {
    /// Another rollout, from the checkpoint taken after the update if one was.
    Rollout(Option<Box<Checkpoint>>),
    /// Nothing: the budget is used up.
    Done,
}

/// The trainable numbers as `tch` variables, and where each part sits in the flat vector.
struct Params {
    /// Every trainable number but `w` in one flat variable: critic, module, log-std.
    theta: Tensor,
    /// A plain copy of `theta` as of the last update.
    theta_host: Vec<f32>,
    critic: FlatMlp,
    module: Option<FlatMlp>,
    /// (offset, length) of the log-std (continuous action spaces).
    log_std_at: Option<(usize, usize)>,
    /// The weight vector as a variable, when it is learned.
    w_var: Option<Tensor>,
    /// The (projected, not normalised) weight vector.
    w: Vec<f32>,
}

/// Plain-Rust copies of the trained parameters, which rollouts use; refreshed after every update.
struct Policy {
    module: Option<Mlp>,
    critic: Mlp,
    log_std: Vec<f32>,
}

/// One PPO run: its parameters, optimiser, environments, generators and what it has collected.
/// Build it with [`new`](Self::new) or [`restore`](Self::restore), run it with
/// [`run`](Self::run); [`checkpoint`](Self::checkpoint) is what `restore` takes back.
pub struct Trainer {
    setup: Setup,
    /// What a checkpoint must agree on to be resumed by this run.
    fingerprint: Fingerprint,
    space: ActionSpace,
    params: Params,
    policy: Policy,
    /// How the trained module and the critic see observations, and reward scaling.
    norm: Normalisers,
    opt: Adam,
    envs: Box<dyn EnvBatch>,
    /// The generator of actions and minibatch shuffles.
    policy_rng: Rng,
    buf: Buffer,
    work: Work,
    episodes: EpisodeRecord,
    /// The episodes of the current rollout, for [`Hooks::episodes`].
    finished: Vec<Episode>,
    weight_curve: Curve,
    steps: u64,
    /// Training time of the parts before the last resume.
    elapsed_before: Duration,
    started: Instant,
}

impl Trainer {
    /// A fresh run of `setup` on local environments ([`LocalEnvs`]).
    pub fn new(setup: Setup) -> Result<Self> {
        check_setup(&setup)?;
        let envs = LocalEnvs::new(&setup.tasks, setup.config.num_envs, setup.seed)?;
        Self::with_envs(setup, Box::new(envs))
    }

    /// The run of `setup` continued from `checkpoint`, which must come from a run of the same
    /// setup (another is refused with [`Error::InvalidInput`]).
    pub fn restore(setup: Setup, checkpoint: Checkpoint) -> Result<Self> {
        Self::new(setup)?.resumed(checkpoint)
    }

    /// A fresh run of `setup` stepping `envs`, which must have `setup.config.num_envs`
    /// environments.
    pub fn with_envs(setup: Setup, envs: Box<dyn EnvBatch>) -> Result<Self> {
        check_setup(&setup)?;
        check_spaces(&setup, envs.as_ref())?;
        tch::set_num_threads(1);
        let cfg = &setup.config;
        let (obs_size, space) = (envs.observation_size(), envs.action_space());
        let width = space.output_size();
        let mut critic_rng = Stream::CriticInit.rng(setup.seed);
        let critic_init =
            Mlp::orthogonal(&[&[obs_size][..], &cfg.hidden, &[1]].concat(), 1.0, cfg.activation, &mut critic_rng);
        let mut flat = FlatBuilder::default();
        let critic = flat.push_mlp(&critic_init);
        let module = setup.trainable.as_ref().map(|m| flat.push_mlp(m));
        let log_std_init = setup.log_std.clone().unwrap_or_else(|| vec![cfg.init_log_std; width]);
        let log_std_at = matches!(space, ActionSpace::Continuous { .. }).then(|| flat.push_vec(&log_std_init));
        // A single module needs no weight vector: w_hat = [1] whatever w is.
        let learn_w = setup.train_weights && setup.frozen.len() + usize::from(module.is_some()) > 1;
        // A batch of changing size checkpoints no environment state (see `EnvBatch::fixed_size`).
        let slots = if envs.fixed_size() { cfg.num_envs } else { 0 };
        let fingerprint = Fingerprint::of(&setup, slots, flat.values.len(), learn_w, obs_size, width);
        let theta = Tensor::from_slice(&flat.values).set_requires_grad(true);
        let w_var = learn_w.then(|| Tensor::from_slice(&setup.weights).set_requires_grad(true));
        let mut opt_vars = vec![(&theta, 1.0)];
        opt_vars.extend(w_var.as_ref().map(|wv| (wv, cfg.weight_lr_scale)));
        let opt = Adam::new(&opt_vars);
        let log_std = log_std_at.map(|_| log_std_init).unwrap_or_default();
        let norm = Normalisers::new(obs_norm(&setup, space, obs_size), cfg.scales_rewards(space));
        // The rollout normalises the trained module's input itself (see `normalise`).
        let rollout_module = setup.trainable.clone().map(|m| Mlp { input_norm: None, ..m });
        let policy = Policy { module: rollout_module, critic: critic_init, log_std };
        let w = setup.weights.clone();
        let params = Params { theta, theta_host: flat.values, critic, module, log_std_at, w_var, w };
        let rows = envs.num_envs() * cfg.num_steps;
        let buf = Buffer::new(rows, obs_size, setup.frozen.len(), width, log_std_at.is_some());
        let policy_rng = Stream::Policy.rng(setup.seed);
        let weight_curve = Curve::new(setup.weights.len());
        Ok(Trainer {
            setup,
            fingerprint,
            space,
            params,
            policy,
            norm,
            opt,
            envs,
            policy_rng,
            buf,
            work: Work::default(),
            episodes: EpisodeRecord::default(),
            finished: Vec::new(),
            weight_curve,
            steps: 0,
            elapsed_before: Duration::ZERO,
            started: Instant::now(),
        })
    }

    /// This run continued from `ck` instead of from its start.
    pub fn resumed(mut self, ck: Checkpoint) -> Result<Self> {
        ck.check_fits(&self.fingerprint)?;
        self.envs.restore(&ck.slots, &ck.obs)?;
        let p = &mut self.params;
        tch::no_grad(|| {
            p.theta.shallow_clone().copy_(&Tensor::from_slice(&ck.theta));
            if let Some(wv) = &p.w_var {
                wv.shallow_clone().copy_(&Tensor::from_slice(&ck.weights));
            }
        });
        (p.theta_host, p.w) = (ck.theta, ck.weights);
        self.opt.restore(&ck.adam);
        self.norm.restore(&ck.norms, self.envs.observation_size()).map_err(checkpoint::bad_checkpoint)?;
        self.refresh_policy();
        self.policy_rng = ck.policy_rng;
        (self.episodes, self.weight_curve) = (ck.episodes, ck.weight_curve);
        (self.steps, self.elapsed_before) = (ck.steps, ck.elapsed);
        Ok(self)
    }

    /// Everything needed to continue exactly from here (see [`restore`](Self::restore)).
    pub fn checkpoint(&self) -> Checkpoint {
        Checkpoint {
            format: CHECKPOINT_FORMAT,
            fingerprint: self.fingerprint.clone(),
            theta: self.params.theta_host.clone(),
            weights: self.params.w.clone(),
            adam: self.opt.state(),
            policy_rng: self.policy_rng.clone(),
            slots: self.envs.snapshot(),
            obs: if self.envs.fixed_size() { self.envs.observations().to_vec() } else { Vec::new() },
            episodes: self.episodes.clone(),
            weight_curve: self.weight_curve.clone(),
            steps: self.steps,
            elapsed: self.elapsed_before + self.started.elapsed(),
            norms: self.norm.clone(),
        }
    }

    /// Trains until the budget is used up (or `hooks.cancel` is set). A trainer resumes through
    /// [`restore`](Self::restore): hooks with `resume` set are refused.
    pub fn run(mut self, mut hooks: Hooks<'_>) -> Result<Outcome> {
        if hooks.resume.is_some() {
            return Err(Error::param("resume", "a Trainer resumes through Trainer::restore"));
        }
        if hooks.envs.is_some() {
            return Err(Error::param("envs", "a Trainer's environments are given to Trainer::with_envs"));
        }
        self.started = Instant::now();
        let mut last_checkpoint = self.started;
        let (cancel, interrupt) = (hooks.cancel, hooks.interrupt);
        let is_set = |f: Option<&AtomicBool>| f.is_some_and(|c| c.load(Ordering::Relaxed));
        let cancelled = || is_set(cancel) || is_set(interrupt);
        // With an interrupt hook: the state at the last update boundary, which it hands out.
        let mut boundary = None;
        loop {
            if interrupt.is_some() && boundary.is_none() {
                boundary = Some(self.checkpoint());
            }
            match self.iteration(&mut hooks, &cancelled, &mut last_checkpoint) {
                Ok(Next::Rollout(taken)) => boundary = taken.map(|ck| *ck),
                Ok(Next::Done) => return Ok(self.outcome()),
                Err(Error::Cancelled) if is_set(interrupt) && !is_set(cancel) => {
                    if let (Some(cb), Some(b)) = (hooks.checkpoint.as_mut(), &boundary) {
                        cb(b);
                    }
                    return Err(Error::Cancelled);
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// One rollout and the update on it, with the hooks' reports and, when due, a checkpoint
    /// (which the answer carries).
    fn iteration(
        &mut self,
        hooks: &mut Hooks<'_>,
        cancelled: &dyn Fn() -> bool,
        last_checkpoint: &mut Instant,
    ) -> Result<Next> {
        stop_if(cancelled)?;
        let lr = self.learning_rate();
        let entropy_coef = self.entropy_coef();
        let w_hat = normalise(&self.params.w);
        let rollout = self.collect_rollout(&w_hat, cancelled)?;
        if let Some(cb) = hooks.episodes.as_mut() {
            cb(&self.finished);
        }
        self.finished.clear();
        if rollout.filled < self.setup.config.num_steps {
            // The budget ran out mid-rollout: the partial rollout is not used for an update.
            return Ok(Next::Done);
        }
        let (adv, ret) = self.advantages();
        let losses = self.update(&adv, &ret, (lr, entropy_coef), cancelled)?;
        self.check_finite(losses)?;
        self.project_weights(&w_hat);
        self.pull_parameters();
        let progress = self.progress(losses);
        if let Some(cb) = hooks.progress.as_mut() {
            cb(&progress);
        }
        if rollout.budget_reached {
            return Ok(Next::Done);
        }
        // The next rollout is the resume point; a finished run has none.
        let due = last_checkpoint.elapsed() >= hooks.checkpoint_every
            || hooks.checkpoint_now.is_some_and(|f| f.load(Ordering::Relaxed));
        match hooks.checkpoint.as_mut() {
            Some(cb) if due => {
                let ck = self.checkpoint();
                cb(&ck);
                *last_checkpoint = Instant::now();
                Ok(Next::Rollout(Some(Box::new(ck))))
            }
            _ => Ok(Next::Rollout(None)),
        }
    }

    /// Refuses to go on once the last update's losses or the parameters it left (`theta`: the
    /// critic, the module and the log-std; and `w`) are not all finite: a run that diverged
    /// would otherwise train on, and checkpoint, garbage. Non-finite gradients show here too:
    /// Adam's step carries them into the parameters.
    fn check_finite(&self, losses: Losses) -> Result<()> {
        let losses_finite = [losses.policy, losses.value, losses.entropy].iter().all(|x| x.is_finite());
        let all_finite = |t: &Tensor| t.isfinite().all().int64_value(&[]) != 0;
        let params_finite = all_finite(&self.params.theta) && self.params.w_var.as_ref().is_none_or(all_finite);
        if losses_finite && params_finite {
            Ok(())
        } else {
            // Counted from 1 over the whole run: the weight curve has one sample per update
            // before this one, resumed runs included (it is in the checkpoint).
            Err(Error::diverged(self.weight_curve.samples() + 1))
        }
    }

    /// Width of a module's output.
    fn width(&self) -> usize {
        self.space.output_size()
    }

    /// The learning rate of the next update, annealed over the budget when asked.
    fn learning_rate(&self) -> f64 {
        let cfg = &self.setup.config;
        let fraction = self.setup.budget.fraction(self.episodes.count(), self.steps);
        if cfg.anneal_lr { cfg.learning_rate * (1.0 - fraction).max(0.0) } else { cfg.learning_rate }
    }

    /// The entropy coefficient of the next update, annealed over the budget (see
    /// [`PpoConfig::entropy_coef_at`]).
    fn entropy_coef(&self) -> f64 {
        self.setup.config.entropy_coef_at(self.setup.budget.fraction(self.episodes.count(), self.steps))
    }

    /// Advantages and returns of the rollout in the buffer.
    fn advantages(&mut self) -> (Vec<f32>, Vec<f32>) {
        let (n, cfg) = (self.envs.num_envs(), &self.setup.config);
        let mut last_values = Vec::new();
        let mut obs = self.envs.observations().to_vec();
        self.norm.normalise(&mut obs);
        self.policy.critic.forward(&obs, n, &mut last_values, &mut Scratch::default());
        gae::gae(&self.buf, &last_values, n, cfg.num_steps, cfg.gamma as f32, cfg.gae_lambda as f32)
    }

    /// Projects the learned weight vector back into the feasible set (see [`project`]); the
    /// vector before the update, `w_hat_before`, replaces one that collapsed to zero.
    fn project_weights(&mut self, w_hat_before: &[f32]) {
        let Some(wv) = &self.params.w_var else { return };
        let mut w = to_vec(wv);
        let trained = self.params.module.is_some().then_some(self.setup.frozen.len());
        project(&mut w, trained, self.setup.config.min_trained_weight, w_hat_before);
        tch::no_grad(|| wv.shallow_clone().copy_(&Tensor::from_slice(&w)));
        self.params.w = w;
    }

    /// Copies the updated variables into the plain-Rust policy.
    fn pull_parameters(&mut self) {
        let n = self.params.theta_host.len();
        self.params.theta.copy_data(&mut self.params.theta_host, n);
        self.refresh_policy();
    }

    /// The plain-Rust policy from `theta_host`.
    fn refresh_policy(&mut self) {
        let (p, policy) = (&self.params, &mut self.policy);
        if let (Some(m), Some(cur)) = (&p.module, policy.module.as_mut()) {
            m.copy_into(&p.theta_host, cur);
        }
        p.critic.copy_into(&p.theta_host, &mut policy.critic);
        if let Some((o, l)) = p.log_std_at {
            policy.log_std.copy_from_slice(&p.theta_host[o..o + l]);
        }
    }

    /// Records the weights after an update and reports on it.
    fn progress(&mut self, losses: Losses) -> Progress {
        let w_hat = normalise(&self.params.w);
        let episodes = self.episodes.count();
        self.weight_curve.push(episodes, &w_hat);
        let elapsed = (self.elapsed_before + self.started.elapsed()).as_secs_f64();
        Progress {
            episodes,
            steps: self.steps,
            fraction: self.setup.budget.fraction(episodes, self.steps),
            recent_return: self.episodes.recent_return(),
            weights: w_hat,
            policy_loss: losses.policy,
            value_loss: losses.value,
            entropy: losses.entropy,
            steps_per_sec: self.steps as f64 / elapsed.max(1e-9),
        }
    }

    fn outcome(self) -> Outcome {
        let input_norm = self.norm.input_norm();
        Outcome {
            trainable: self.policy.module.map(|m| Mlp { input_norm, ..m }),
            weights: self.params.w,
            log_std: self.params.log_std_at.map(|_| self.policy.log_std),
            episodes: self.episodes,
            weight_curve: self.weight_curve,
            steps: self.steps,
            critic: self.policy.critic,
        }
    }
}

/// [`Error::Cancelled`] once `cancelled` says so; polled inside every loop of a run.
fn stop_if(cancelled: &dyn Fn() -> bool) -> Result<()> {
    if cancelled() { Err(Error::Cancelled) } else { Ok(()) }
}

/// Runs PPO as `setup` says, from `hooks.resume` if it is given.
pub fn train(setup: Setup, mut hooks: Hooks<'_>) -> Result<Outcome> {
    // Building the environments is work too: a run cancelled before it starts does none.
    stop_if(&|| hooks.cancel.is_some_and(|c| c.load(Ordering::Relaxed)))?;
    let trainer = match hooks.envs.take() {
        Some(envs) => Trainer::with_envs(setup, envs)?,
        None => Trainer::new(setup)?,
    };
    let trainer = match hooks.resume.take() {
        Some(ck) => trainer.resumed(ck)?,
        None => trainer,
    };
    trainer.run(hooks)
}

/// Mean return of the last `k` episodes (0 when there are none).
pub fn recent_mean(episodes: &[Episode], k: usize) -> f32 {
    let tail = &episodes[episodes.len().saturating_sub(k)..];
    if tail.is_empty() { 0.0 } else { tail.iter().map(|e| e.ret).sum::<f32>() / tail.len() as f32 }
}

/// How a run normalises observations: a trained module's own normalisation stays as it is;
/// otherwise running statistics when [`PpoConfig::normalize_observations`] says so.
fn obs_norm(setup: &Setup, space: ActionSpace, observation_size: usize) -> ObsNorm {
    match setup.trainable.as_ref().and_then(|m| m.input_norm.clone()) {
        Some(fixed) => ObsNorm::Fixed(fixed),
        None if setup.config.normalizes_observations(space) => ObsNorm::Running(RunningMeanStd::new(observation_size)),
        None => ObsNorm::Off,
    }
}
