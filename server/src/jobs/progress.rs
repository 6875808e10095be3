//! Job progress: [`JobProgress`], built from the engine's PPO reports, and the
//! [`PhaseReporter`] that turns one phase's PPO hooks into progress reports (for watchers and
//! the store's history), checkpoints and the pause that lets serving go first.
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use prr_engine::ppo::{self, EnvBatch, Hooks};
use prr_engine::stack::Stack;
use serde::{Deserialize, Serialize};

use super::store::Checkpoint;
use super::{Jobs, Stop, lock};

/// Progress reports closer together than this reach watchers as one.
const WATCH_INTERVAL: Duration = Duration::from_millis(100);
/// Progress history rows closer together than this are not stored (at first: the interval
/// doubles whenever the store thins a long job's history).
const HISTORY_INTERVAL: Duration = Duration::from_secs(1);

/// A progress report of a job: the engine's [`ppo::Progress`] of the phase running, with the
/// phase and the ETA of the whole job. Its own fields, not the engine's type: the job store reads
/// it back (and the engine's report is not `Deserialize`). Its floats go through
/// `finite`: a diverged run reports NaN.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct JobProgress {
    /// The phase running (the mask of an acquisition), 0-based.
    pub phase: u32,
    /// Phases of the job.
    pub phases: u32,
    /// Episodes finished in this phase.
    pub episodes: u64,
    /// This phase's budget.
    pub total_episodes: u64,
    /// Environment steps in this phase.
    pub steps: u64,
    /// Mean return of the last 100 episodes.
    #[serde(with = "super::finite::f32")]
    pub recent_return: f32,
    /// The normalised weight vector.
    #[serde(with = "super::finite::vec_f32")]
    pub weights: Vec<f32>,
    /// Surrogate loss of the last minibatch.
    #[serde(with = "super::finite::f32")]
    pub policy_loss: f32,
    /// Value loss of the last minibatch.
    #[serde(with = "super::finite::f32")]
    pub value_loss: f32,
    /// Entropy of the last minibatch.
    #[serde(with = "super::finite::f32")]
    pub entropy: f32,
    /// Environment steps per second.
    #[serde(with = "super::finite::f64")]
    pub steps_per_second: f64,
    /// Estimated seconds to the end of the job.
    #[serde(with = "super::finite::f64")]
    pub eta_seconds: f64,
    /// Remote environments: the game instances attached now.
    #[serde(default)]
    pub attached_instances: u32,
    /// Remote environments: the job waits for games to attach.
    #[serde(default)]
    pub waiting_for_environment: bool,
}

impl JobProgress {
    /// A PPO report of phase `phase`, whose job has phases of `budgets` episodes.
    pub fn of_phase(p: &ppo::Progress, phase: usize, budgets: &[u64]) -> JobProgress {
        let later: u64 = budgets.iter().skip(phase + 1).sum();
        let total = budgets.get(phase).copied().unwrap_or(0);
        let steps_per_episode = if p.episodes > 0 { p.steps as f64 / p.episodes as f64 } else { 0.0 };
        let remaining = total.saturating_sub(p.episodes) + later;
        let eta_seconds = if p.steps_per_sec > 0.0 && p.episodes > 0 {
            remaining as f64 * steps_per_episode / p.steps_per_sec
        } else {
            0.0
        };
        JobProgress {
            phase: phase as u32,
            phases: budgets.len() as u32,
            episodes: p.episodes,
            total_episodes: total,
            steps: p.steps,
            recent_return: p.recent_return,
            weights: p.weights.clone(),
            policy_loss: p.policy_loss,
            value_loss: p.value_loss,
            entropy: p.entropy,
            steps_per_second: p.steps_per_sec,
            eta_seconds,
            attached_instances: 0,
            waiting_for_environment: false,
        }
    }

    /// The last report of a phase, from its outcome: PPO reports after each update, and the last
    /// episodes of the budget finish in a rollout that no update follows.
    pub fn finish_phase(&mut self, o: &ppo::Outcome) {
        self.episodes = o.episodes.count();
        self.steps = o.steps;
        self.recent_return = o.episodes.recent_return();
        self.weights = prr_engine::stack::normalise(&o.weights);
        self.eta_seconds = 0.0;
    }
}

/// A job being trained, as its phases report.
pub(super) struct RunningJob<'a> {
    /// The pool.
    pub(super) jobs: &'a Jobs,
    /// The job.
    pub(super) id: u64,
    /// Episode budgets of every phase of the job.
    pub(super) budgets: Vec<u64>,
    /// Stops the training (cancel or shutdown).
    pub(super) stop: &'a AtomicBool,
}

impl RunningJob<'_> {
    /// The reporter of phase `phase`, which extends `stack` (acquisitions).
    pub(super) fn phase<'a>(&'a self, phase: usize, stack: Option<&'a Stack>) -> PhaseReporter<'a> {
        PhaseReporter { job: self, phase, stack }
    }
}

/// The hooks of one phase of a running job.
pub(super) struct PhaseReporter<'a> {
    job: &'a RunningJob<'a>,
    /// The phase, 0-based.
    phase: usize,
    /// The stack of the phases before (acquisitions), stored with each checkpoint.
    stack: Option<&'a Stack>,
}

impl PhaseReporter<'_> {
    /// Runs the phase's training `f` with progress, checkpoint and cancel hooks, continuing from
    /// `resume` (a stored `ppo::Checkpoint`) when given, stepping `envs` (remote games) instead
    /// of the tasks' built-in environments when given.
    pub(super) fn run<T>(
        &self,
        resume: Option<Vec<u8>>,
        envs: Option<Box<dyn EnvBatch>>,
        f: impl FnOnce(Hooks<'_>) -> prr_engine::Result<T>,
    ) -> Result<T, Stop> {
        let resume = resume.map(|b| ppo::Checkpoint::from_bytes(&b)).transpose()?;
        if let Some(c) = &resume {
            let (id, phase) = (self.job.id, self.phase);
            tracing::info!(job = id, phase, episodes = c.episodes(), steps = c.steps(), "resuming from the checkpoint");
        }
        let mut reports = Reports::new(self);
        let mut on_progress = |p: &ppo::Progress| reports.report(p);
        let mut on_checkpoint = |c: &ppo::Checkpoint| self.save_checkpoint(c);
        let hooks = Hooks {
            progress: Some(&mut on_progress),
            episodes: None,
            cancel: Some(self.job.stop),
            checkpoint: Some(&mut on_checkpoint),
            checkpoint_every: self.job.jobs.config.checkpoint_every,
            // A shutdown stops the run within a step or a minibatch, with the checkpoint of
            // the last update boundary: a long update does not hold it past the grace period.
            interrupt: Some(&self.job.jobs.shutting_down),
            checkpoint_now: None,
            resume,
            envs,
        };
        Ok(f(hooks)?)
    }
}

/// Progress reports of a phase: to the watchers, to the store's history, and the pause after an
/// update during which serving was busy.
struct Reports<'a> {
    reporter: &'a PhaseReporter<'a>,
    last_watch: Instant,
    last_history: Instant,
    /// The least time between two rows of the progress history.
    history_interval: Duration,
    last_update: Instant,
    last_batches: u64,
}

impl<'a> Reports<'a> {
    fn new(reporter: &'a PhaseReporter<'a>) -> Self {
        let now = Instant::now();
        let last_batches = reporter.job.jobs.metrics.inference_batches.get();
        let last_watch = now - WATCH_INTERVAL;
        let history_interval = HISTORY_INTERVAL;
        Reports { reporter, last_watch, last_history: now, history_interval, last_update: now, last_batches }
    }

    fn report(&mut self, p: &ppo::Progress) {
        let (jobs, id) = (self.reporter.job.jobs, self.reporter.job.id);
        self.yield_to_serving();
        let progress = JobProgress::of_phase(p, self.reporter.phase, &self.reporter.job.budgets);
        if self.last_history.elapsed() >= self.history_interval {
            self.last_history = Instant::now();
            match lock(&jobs.store).add_progress(id, &progress) {
                // The history was thinned to every other report: report half as often.
                Ok(true) => self.history_interval *= 2,
                Ok(false) => {}
                Err(e) => tracing::warn!(job = id, error = %e, "cannot store the job's progress"),
            }
        }
        let mut inner = lock(&jobs.inner);
        if let Some(entry) = inner.jobs.get_mut(&id) {
            // The games attached are the remote batch's to report.
            let mut progress = progress;
            if let Some(old) = &entry.record.progress {
                (progress.attached_instances, progress.waiting_for_environment) =
                    (old.attached_instances, old.waiting_for_environment);
            }
            entry.record.progress = Some(progress);
            if self.last_watch.elapsed() >= WATCH_INTERVAL || p.fraction >= 1.0 {
                self.last_watch = Instant::now();
                entry.watch.send_replace(entry.record.clone());
            }
        }
    }

    /// Serving first: after an update during which inference ran, pause so long that the job
    /// trained at most `duty_while_serving` of the time.
    fn yield_to_serving(&mut self) {
        let jobs = self.reporter.job.jobs;
        let batches = jobs.metrics.inference_batches.get();
        let duty = jobs.config.duty_while_serving;
        if batches != self.last_batches && duty < 1.0 {
            let worked = self.last_update.elapsed();
            std::thread::sleep(worked.mul_f64((1.0 - duty) / duty).min(Duration::from_secs(1)));
        }
        (self.last_update, self.last_batches) = (Instant::now(), jobs.metrics.inference_batches.get());
    }
}

impl PhaseReporter<'_> {
    /// Stores a checkpoint of the phase. The engine takes one every `checkpoint_every`, and one
    /// of the last update boundary when the daemon shuts down (the hooks' `interrupt` is the
    /// pool's `shutting_down`), after which it stops; the phase resumes from it at the next start.
    fn save_checkpoint(&self, c: &ppo::Checkpoint) {
        let job = self.job;
        let checkpoint = Checkpoint { phase: self.phase as u32, stack: self.stack.cloned(), ppo: Some(c.to_bytes()) };
        match job.jobs.save_checkpoint(job.id, &checkpoint) {
            Ok(()) => {
                job.jobs.metrics.job_checkpoints.inc();
                tracing::debug!(job = job.id, phase = self.phase, episodes = c.episodes(), "checkpoint");
            }
            Err(e) => tracing::warn!(job = job.id, error = %e, "cannot store the job's checkpoint"),
        }
    }
}
