//! Tests of how a run stops early: cancelled inside a rollout or an update, or diverged.
use std::cell::Cell;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use super::tests::{HOUR, outcome_bits, residual_setup, tiny};
use super::*;
use crate::space::Action;

/// Local environments that count their batch steps, set `stop` once `stop_after` of them are
/// done, and from batch step `spoil_from` on (counted from 1) replace every reward by `reward`.
struct Probe {
    inner: LocalEnvs,
    out: StepBatch,
    steps: Arc<AtomicUsize>,
    stop: Arc<AtomicBool>,
    stop_after: usize,
    spoil_from: usize,
    reward: f32,
}

impl Probe {
    fn new(setup: &Setup, stop_after: usize, spoil_from: usize, reward: f32) -> Self {
        let inner = LocalEnvs::new(&setup.tasks, setup.config.num_envs, setup.seed).unwrap();
        let (steps, stop) = (Arc::default(), Arc::default());
        Probe { inner, out: StepBatch::default(), steps, stop, stop_after, spoil_from, reward }
    }

    /// Never stops, never spoils.
    fn counting(setup: &Setup) -> Self {
        Self::new(setup, usize::MAX, usize::MAX, 0.0)
    }
}

impl EnvBatch for Probe {
    fn num_envs(&self) -> usize {
        self.inner.num_envs()
    }
    fn observation_size(&self) -> usize {
        self.inner.observation_size()
    }
    fn action_space(&self) -> ActionSpace {
        self.inner.action_space()
    }
    fn observations(&self) -> &[f32] {
        self.inner.observations()
    }
    fn step(&mut self, actions: &[Action]) -> crate::error::Result<&StepBatch> {
        self.out = self.inner.step(actions)?.clone();
        let done = self.steps.fetch_add(1, Ordering::Relaxed) + 1;
        if done >= self.spoil_from {
            self.out.rewards.iter_mut().for_each(|r| *r = self.reward);
        }
        if done >= self.stop_after {
            self.stop.store(true, Ordering::Relaxed);
        }
        Ok(&self.out)
    }
    fn snapshot(&self) -> Vec<SlotState> {
        self.inner.snapshot()
    }
    fn restore(&mut self, slots: &[SlotState], observations: &[f32]) -> Result<()> {
        self.inner.restore(slots, observations)
    }
}

/// Runs `setup` on `probe` with its stop flag as the cancel hook; returns the result, the batch
/// steps taken and the number of progress reports.
fn run_probe(setup: &Setup, probe: Probe, resume: Option<Checkpoint>) -> (Result<Outcome>, usize, usize) {
    let (steps, stop) = (probe.steps.clone(), probe.stop.clone());
    let mut reports = 0;
    let mut progress = |_: &Progress| reports += 1;
    let hooks = Hooks { cancel: Some(&stop), progress: Some(&mut progress), ..Hooks::default() };
    let mut trainer = Trainer::with_envs(setup.clone(), Box::new(probe)).unwrap();
    if let Some(ck) = resume {
        trainer = trainer.resumed(ck).unwrap();
    }
    let result = trainer.run(hooks);
    (result, steps.load(Ordering::Relaxed), reports)
}

#[test]
fn cancel_inside_a_rollout_stops_at_the_next_step() {
    let setup = residual_setup(&tiny(), Budget::Episodes(60));
    let (result, steps, reports) = run_probe(&setup, Probe::new(&setup, 5, usize::MAX, 0.0), None);
    assert!(matches!(result, Err(Error::Cancelled)), "{:?}", result.err());
    assert_eq!(steps, 5, "the rollout of {} steps went on", setup.config.num_steps);
    assert_eq!(reports, 0);
}

#[test]
fn cancel_after_a_rollout_stops_before_its_update() {
    let setup = residual_setup(&tiny(), Budget::Episodes(60));
    let t = setup.config.num_steps;
    let (result, steps, reports) = run_probe(&setup, Probe::new(&setup, t, usize::MAX, 0.0), None);
    assert!(matches!(result, Err(Error::Cancelled)), "{:?}", result.err());
    assert_eq!((steps, reports), (t, 0), "the update ran and reported");
}

#[test]
fn cancel_inside_an_update_stops_before_the_next_minibatch() {
    // tiny(): 2 epochs of 2 minibatches. The update polls before each epoch and each minibatch:
    // epoch, minibatch, minibatch, epoch, minibatch, minibatch.
    let setup = residual_setup(&tiny(), Budget::Episodes(60));
    let cfg = setup.config.clone();
    assert_eq!((cfg.epochs, cfg.minibatches), (2, 2));
    for (stop_at_poll, adam_steps) in [(1, 0), (3, 1), (4, 2), (6, 3), (usize::MAX, 4)] {
        let mut t = Trainer::with_envs(setup.clone(), Box::new(Probe::counting(&setup))).unwrap();
        let w_hat = normalise(&t.params.w);
        t.collect_rollout(&w_hat, &|| false).unwrap();
        let (adv, ret) = t.advantages();
        let before = crate::torch::to_vec(&t.params.theta);
        let polls = Cell::new(0usize);
        let cancelled = || {
            polls.set(polls.get() + 1);
            polls.get() >= stop_at_poll
        };
        let result = t.update(&adv, &ret, (cfg.learning_rate, cfg.entropy_coef), &cancelled);
        assert_eq!(t.opt.state().step, adam_steps, "stopped at poll {stop_at_poll}");
        let after = crate::torch::to_vec(&t.params.theta);
        if stop_at_poll == usize::MAX {
            assert!(result.is_ok());
            assert_eq!(polls.get(), cfg.epochs * (1 + cfg.minibatches));
        } else {
            assert!(matches!(result, Err(Error::Cancelled)), "poll {stop_at_poll}");
            assert_eq!(polls.get(), stop_at_poll, "polled on after the cancel");
        }
        assert_eq!(before == after, adam_steps == 0, "parameters move iff an Adam step was taken");
    }
}

#[test]
fn an_interrupt_hands_out_the_last_boundary_which_resumes_exactly() {
    let setup = residual_setup(&tiny(), Budget::Episodes(60));
    let t = setup.config.num_steps;
    let whole = outcome_bits(&train(setup.clone(), Hooks::default()).unwrap());
    let mut all = Vec::new();
    let mut cb = |c: &Checkpoint| all.push(c.clone());
    train(setup.clone(), Hooks { checkpoint: Some(&mut cb), ..Hooks::default() }).unwrap();
    // Inside the third rollout, and at its end (the flag is then first seen by the update's
    // first poll); without and with checkpoints after every update.
    for (stop_after, every) in [(2 * t + 5, HOUR), (3 * t, HOUR), (2 * t + 5, Duration::ZERO)] {
        let probe = Probe::new(&setup, stop_after, usize::MAX, 0.0);
        let (steps, flag) = (probe.steps.clone(), probe.stop.clone());
        let mut taken = Vec::new();
        let mut cb = |c: &Checkpoint| taken.push(c.clone());
        let hooks =
            Hooks { interrupt: Some(&flag), checkpoint: Some(&mut cb), checkpoint_every: every, ..Hooks::default() };
        let result = Trainer::with_envs(setup.clone(), Box::new(probe)).unwrap().run(hooks);
        assert!(matches!(result, Err(Error::Cancelled)), "{:?}", result.err());
        assert_eq!(steps.load(Ordering::Relaxed), stop_after);
        let last = taken.pop().expect("a checkpoint at the interrupt");
        assert_eq!(taken.len(), if every == HOUR { 0 } else { 2 }, "{stop_after} {every:?}");
        assert!(last.same_state(&all[1]), "the state after update 2, where the third rollout starts");
        let resumed = train(setup.clone(), Hooks { resume: Some(last), ..Hooks::default() }).unwrap();
        assert_eq!(outcome_bits(&resumed), whole, "resumed from the interrupt: the uninterrupted run");
    }
    // A cancel (with or without the interrupt) hands out nothing.
    let probe = Probe::new(&setup, 2 * t + 5, usize::MAX, 0.0);
    let flag = probe.stop.clone();
    let mut calls = 0;
    let mut cb = |_: &Checkpoint| calls += 1;
    let hooks = Hooks {
        cancel: Some(&flag),
        interrupt: Some(&flag),
        checkpoint: Some(&mut cb),
        checkpoint_every: HOUR,
        ..Hooks::default()
    };
    let result = Trainer::with_envs(setup.clone(), Box::new(probe)).unwrap().run(hooks);
    assert!(matches!(result, Err(Error::Cancelled)));
    assert_eq!(calls, 0);
}

#[test]
fn a_cancelled_run_does_not_build_its_environments() {
    let flag = AtomicBool::new(true);
    // A task whose environment cannot be made: `train` stops before it would find out.
    let mut setup = residual_setup(&tiny(), Budget::Episodes(60));
    setup.tasks[0].env = crate::env::EnvSpec::new("nope");
    let err = train(setup, Hooks { cancel: Some(&flag), ..Hooks::default() }).unwrap_err();
    assert!(matches!(err, Error::Cancelled), "{err}");
}

/// The message of a run of `setup` on `probe`, which must fail.
fn failure(setup: &Setup, probe: Probe, resume: Option<Checkpoint>) -> (String, usize) {
    let (result, _, reports) = run_probe(setup, probe, resume);
    match result {
        Err(e @ Error::FailedPrecondition(_)) => (e.to_string(), reports),
        Err(e) => panic!("not a divergence: {e}"),
        Ok(_) => panic!("a spoiled run finished"),
    }
}

#[test]
fn non_finite_rewards_make_the_run_diverge() {
    let setup = residual_setup(&tiny(), Budget::Episodes(60));
    for reward in [f32::NAN, f32::INFINITY, 1e30] {
        let (msg, reports) = failure(&setup, Probe::new(&setup, usize::MAX, 1, reward), None);
        assert_eq!(msg, "diverged at update 1", "reward {reward}");
        assert_eq!(reports, 0, "a diverged update is not reported");
    }
    // Spoiled from the second rollout on: the first update is fine and reported.
    let t = setup.config.num_steps;
    let (msg, reports) = failure(&setup, Probe::new(&setup, usize::MAX, t + 1, f32::NAN), None);
    assert_eq!((msg.as_str(), reports), ("diverged at update 2", 1));
    // The same run undisturbed does not diverge.
    let (result, _, _) = run_probe(&setup, Probe::counting(&setup), None);
    assert_eq!(result.unwrap().episodes.count(), 60);
}

#[test]
fn a_resumed_run_counts_updates_from_the_runs_start() {
    let setup = residual_setup(&tiny(), Budget::Episodes(60));
    // A checkpoint after update 2, then spoiled from the resumed part's second rollout on.
    let mut taken = Vec::new();
    let flag = AtomicBool::new(false);
    let mut cb = |c: &Checkpoint| {
        taken.push(c.clone());
        flag.store(taken.len() == 2, Ordering::Relaxed);
    };
    let hooks = Hooks { cancel: Some(&flag), checkpoint: Some(&mut cb), ..Hooks::default() };
    assert!(matches!(train(setup.clone(), hooks), Err(Error::Cancelled)));
    let ck = taken.pop().unwrap();
    let t = setup.config.num_steps;
    let (msg, reports) = failure(&setup, Probe::new(&setup, usize::MAX, t + 1, f32::NAN), Some(ck));
    assert_eq!((msg.as_str(), reports), ("diverged at update 4", 1));
}

#[test]
fn non_finite_progress_values_do_not_panic() {
    let episodes = [Episode { task: 0, ret: f32::NAN, length: 1 }, Episode { task: 0, ret: 1.0, length: 2 }];
    assert!(recent_mean(&episodes, 100).is_nan());
    let p = Progress { recent_return: f32::NAN, policy_loss: f32::INFINITY, ..Progress::default() };
    let json = serde_json::to_string(&p).unwrap();
    assert!(json.contains("\"recent_return\":null"), "{json}");
}

#[test]
fn a_run_needing_too_much_memory_is_refused_before_it_allocates() {
    let huge = PpoConfig {
        num_envs: 1024,
        num_steps: 256,
        minibatches: 1,
        hidden: vec![MAX_HIDDEN_SIZE; MAX_HIDDEN_LAYERS],
        ..PpoConfig::default()
    };
    let setup = Setup { config: huge, ..residual_setup(&tiny(), Budget::Episodes(60)) };
    match Trainer::new(setup) {
        Err(Error::InvalidParameter { name, reason }) => {
            assert_eq!(name, "config");
            assert!(reason.contains("at most 8192 MiB"), "{reason}");
        }
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("accepted"),
    }
}
