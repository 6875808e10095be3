//! The paper's algorithms on top of [`ppo::train`]:
//! Algorithm 1 ([`train_module`]), Algorithm 2 ([`acquire`]), Algorithm 3 ([`transfer_residual`]),
//! the weights-only reuse ([`transfer_weights`]) and the two baselines of section 4.1
//! ([`finetune_l0`], "L0-only", and [`ppo_scratch`]).
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::mlp::Mlp;
use crate::ppo::{self, Budget, Checkpoint, Hooks, Outcome, PpoConfig, Setup, TaskEnv};
use crate::rng::{Stream, SubRun};
use crate::stack::{Module, Stack, Task};

/// How a new task reuses a stack, or which baseline runs instead.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransferKind {
    /// Algorithm 3: append a residual module with mask `[0, ..., 0, 1]` and learn it with `w`.
    #[doc(alias = "residual")]
    Residual,
    /// Learn only the weight vector, every module frozen.
    WeightsOnly,
    /// Baseline: continue training `L0` alone on the new task.
    FinetuneL0,
    /// Baseline: PPO from scratch, one module, no stack.
    Scratch,
}

impl TransferKind {
    /// Every kind, in the order the experiment reports them.
    pub const ALL: [TransferKind; 4] =
        [TransferKind::Residual, TransferKind::WeightsOnly, TransferKind::FinetuneL0, TransferKind::Scratch];

    /// The method's name in reports.
    pub fn method_name(self) -> &'static str {
        match self {
            TransferKind::Residual => "prr",
            TransferKind::WeightsOnly => "prr-weights-only",
            TransferKind::FinetuneL0 => "prr-l0-only",
            TransferKind::Scratch => "ppo-scratch",
        }
    }

    /// Runs this method (or baseline) for the new `task` on `stack`: the one dispatch from a
    /// kind to [`transfer_residual`], [`transfer_weights`], [`finetune_l0`] or [`ppo_scratch`].
    pub fn run(
        self,
        stack: &Stack,
        task: &TaskEnv,
        budget: Budget,
        seed: u64,
        cfg: &PpoConfig,
        hooks: Hooks<'_>,
    ) -> Result<(Stack, Outcome)> {
        match self {
            TransferKind::Residual => transfer_residual(stack, task, budget, seed, cfg, hooks),
            TransferKind::WeightsOnly => transfer_weights(stack, task, budget, seed, cfg, hooks),
            TransferKind::FinetuneL0 => finetune_l0(stack, task, budget, seed, cfg, hooks),
            TransferKind::Scratch => ppo_scratch(task, budget, seed, cfg, hooks),
        }
    }
}

/// One phase of Algorithm 2: a new module at `level` trained on the tasks of its mask.
#[doc(alias = "mask")]
#[doc(alias = "level")]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MaskPhase {
    /// The module's level (0 for `L0`).
    pub level: u32,
    /// The mask: the tasks (and their environments) the module is trained on.
    #[doc(alias = "mask")]
    pub tasks: Vec<TaskEnv>,
    /// Training budget of this module.
    pub budget: Budget,
}

/// The weight vector a new module starts from: the latest task's (the stack's most recent
/// training), one entry per module.
pub fn latest_weights(stack: &Stack) -> Vec<f32> {
    stack.tasks.last().map(|t| t.weights.clone()).unwrap_or_else(|| vec![1.0; stack.modules.len()])
}

fn check_spaces(stack: &Stack, tasks: &[TaskEnv]) -> Result<()> {
    if tasks.is_empty() {
        return Err(Error::param("tasks", "the mask selects no task"));
    }
    for t in tasks {
        let (observation_size, action_space) = t.env.spaces()?;
        if !stack.modules.is_empty()
            && (observation_size != stack.observation_size || action_space != stack.action_space)
        {
            return Err(Error::FailedPrecondition(format!(
                "task {}: environment {} has observation size {} and action space {:?}; the stack has {} and {:?}",
                t.name, t.env.id, observation_size, action_space, stack.observation_size, stack.action_space
            )));
        }
    }
    Ok(())
}

/// A transfer needs modules to reuse and a task name the stack does not have yet.
pub fn check_new_task(stack: &Stack, task: &TaskEnv) -> Result<()> {
    if stack.modules.is_empty() {
        return Err(Error::FailedPrecondition("the model has no module to reuse".into()));
    }
    if stack.tasks.iter().any(|t| t.name == task.name) {
        return Err(Error::FailedPrecondition(format!("the model already has a task named `{}`", task.name)));
    }
    if task.name.is_empty() {
        return Err(Error::param("task", "must not be empty"));
    }
    check_spaces(stack, std::slice::from_ref(task))
}

fn new_module_mlp(obs: usize, out: usize, cfg: &PpoConfig, seed: u64) -> Mlp {
    let mut rng = Stream::ModuleInit.rng(seed);
    // Small output gain (CleanRL's 0.01): a new residual starts near zero.
    Mlp::orthogonal(&[&[obs][..], &cfg.hidden, &[out]].concat(), 0.01, cfg.activation, &mut rng)
}

/// Algorithm 1: trains a new module at `level` with mask `tasks`, every existing module frozen,
/// learning the module and `w` (the new module's weight starts at 0; the first module's at 1).
/// Every task of the mask gets the learned weight vector.
#[doc(alias = "Algorithm 1")]
pub fn train_module(
    stack: &Stack,
    level: u32,
    tasks: &[TaskEnv],
    budget: Budget,
    seed: u64,
    cfg: &PpoConfig,
    hooks: Hooks<'_>,
) -> Result<(Stack, Outcome)> {
    let (mut stack, setup) = module_setup(stack, tasks, budget, seed, cfg)?;
    let outcome = ppo::train(setup, hooks)?;
    let id = stack.next_module_id(level);
    let mlp = outcome.trainable.clone().ok_or_else(|| Error::FailedPrecondition("no module was trained".into()))?;
    stack.push_module(Module { level, id, mask: tasks.iter().map(|t| t.name.clone()).collect(), mlp });
    for t in tasks {
        stack.set_task(learned_task(&t.name, &outcome));
    }
    Ok((stack, outcome))
}

/// The PPO run of Algorithm 1: existing modules frozen, a fresh module trainable, the latest
/// weight vector extended with 0 for the new module (1 when it is the first). Also returns the
/// stack the module will join (empty stacks take the environment's spaces).
pub fn module_setup(
    stack: &Stack,
    tasks: &[TaskEnv],
    budget: Budget,
    seed: u64,
    cfg: &PpoConfig,
) -> Result<(Stack, Setup)> {
    check_spaces(stack, tasks)?;
    let (observation_size, action_space) = tasks[0].env.spaces()?;
    let stack = if stack.modules.is_empty() { Stack::new(observation_size, action_space) } else { stack.clone() };
    let mut weights = latest_weights(&stack);
    weights.push(if stack.modules.is_empty() { 1.0 } else { 0.0 });
    let setup = Setup {
        trainable: Some(new_module_mlp(stack.observation_size, stack.action_space.output_size(), cfg, seed)),
        weights,
        ..weights_setup(&stack, tasks, budget, seed, cfg)
    };
    Ok((stack, setup))
}

/// The PPO run that learns only the weight vector over `stack`'s modules (all frozen) on
/// `tasks`, from the latest task's weights and log-std; the other algorithms start from it and
/// change what is trained.
fn weights_setup(stack: &Stack, tasks: &[TaskEnv], budget: Budget, seed: u64, cfg: &PpoConfig) -> Setup {
    Setup {
        frozen: stack.modules.iter().map(|m| m.mlp.clone()).collect(),
        trainable: None,
        weights: latest_weights(stack),
        train_weights: true,
        log_std: stack.tasks.last().and_then(|t| t.log_std.clone()),
        tasks: tasks.to_vec(),
        budget,
        seed,
        config: cfg.clone(),
    }
}

/// Task `name` as a run left it: its learned weight vector and log-std.
fn learned_task(name: &str, outcome: &Outcome) -> Task {
    Task { name: name.to_string(), weights: outcome.weights.clone(), log_std: outcome.log_std.clone() }
}

/// Where [`acquire`] starts: at phase `phase` (0 for a new acquisition) with the stack the
/// phases before it acquired and, when that phase was interrupted, its PPO checkpoint.
#[derive(Clone, Debug)]
pub struct AcquireStart {
    /// The first phase to train.
    pub phase: usize,
    /// The stack acquired by phases `0..phase` ([`Stack::empty`] at phase 0).
    pub stack: Stack,
    /// Resume phase `phase` from this checkpoint (unless its hooks bring one of their own).
    pub checkpoint: Option<Checkpoint>,
}

impl Default for AcquireStart {
    /// A new acquisition: phase 0, an empty stack, no checkpoint.
    fn default() -> Self {
        AcquireStart { phase: 0, stack: Stack::empty(), checkpoint: None }
    }
}

/// The training of one phase, handed to [`AcquireObserver::run_phase`]: call it once, with the
/// phase's hooks; it returns the stack with the phase's module and the PPO outcome.
pub type PhaseTraining<'a> = &'a mut dyn FnMut(Hooks<'_>) -> Result<(Stack, Outcome)>;

/// What [`acquire`] asks of its caller phase by phase: the hooks of each phase's PPO run, and
/// what to do once a phase is done (store a checkpoint, count episodes, ...). Errors of either
/// stop the acquisition and are returned by [`acquire`]. `()` observes nothing.
pub trait AcquireObserver {
    /// The caller's error type; the engine's errors convert into it.
    type Error: From<Error>;

    /// Runs phase `phase`, which starts from `stack` (the modules acquired so far): builds the
    /// phase's [`Hooks`], which may borrow the caller's state, and calls `train` with them.
    /// The default trains without hooks.
    fn run_phase(
        &mut self,
        phase: usize,
        stack: &Stack,
        train: PhaseTraining<'_>,
    ) -> std::result::Result<(Stack, Outcome), Self::Error> {
        let _ = (phase, stack);
        Ok(train(Hooks::default())?)
    }

    /// Called once phase `phase` is done, with the stack it acquired and its outcome.
    fn phase_done(&mut self, phase: usize, stack: &Stack, outcome: &Outcome) -> std::result::Result<(), Self::Error> {
        let _ = (phase, stack, outcome);
        Ok(())
    }
}

impl AcquireObserver for () {
    type Error = Error;
}

/// Algorithm 2: experience acquisition, one module per mask, coarse to fine, each phase an
/// Algorithm 1 run ([`train_module`]) seeded with [`SubRun::AcquisitionPhase`]. Starts where
/// `start` says; `observer` gives each phase its hooks and hears when it is done. Returns the
/// acquired stack and the outcomes of the phases it ran, in order.
#[doc(alias = "Algorithm 2")]
#[doc(alias = "experience acquisition")]
pub fn acquire<O: AcquireObserver>(
    phases: &[MaskPhase],
    seed: u64,
    cfg: &PpoConfig,
    start: AcquireStart,
    observer: &mut O,
) -> std::result::Result<(Stack, Vec<Outcome>), O::Error> {
    if phases.is_empty() {
        return Err(Error::param("masks", "at least one mask is needed").into());
    }
    if phases.iter().any(|p| p.tasks.is_empty()) {
        return Err(Error::param("masks", "a mask selects no task").into());
    }
    if start.phase > phases.len() {
        let reason = format!("phase {} of an acquisition with {} phases", start.phase, phases.len());
        return Err(Error::param("phase", reason).into());
    }
    let AcquireStart { phase: first, mut stack, checkpoint: mut resume } = start;
    let mut outcomes = Vec::with_capacity(phases.len() - first);
    for (i, p) in phases.iter().enumerate().skip(first) {
        let phase_seed = SubRun::AcquisitionPhase(i as u64).seed(seed);
        let (s, o) = {
            let before = &stack;
            let mut train = |mut hooks: Hooks<'_>| {
                if hooks.resume.is_none() {
                    hooks.resume = resume.take();
                }
                train_module(before, p.level, &p.tasks, p.budget, phase_seed, cfg, hooks)
            };
            observer.run_phase(i, before, &mut train)?
        };
        observer.phase_done(i, &s, &o)?;
        stack = s;
        outcomes.push(o);
    }
    Ok((stack, outcomes))
}

/// Algorithm 3: a new task reuses the stack through a new residual module (mask `[0, ..., 1]`)
/// at the finest level, learned with `w`; all existing modules stay frozen.
#[doc(alias = "Algorithm 3")]
#[doc(alias = "residual")]
pub fn transfer_residual(
    stack: &Stack,
    task: &TaskEnv,
    budget: Budget,
    seed: u64,
    cfg: &PpoConfig,
    hooks: Hooks<'_>,
) -> Result<(Stack, Outcome)> {
    check_new_task(stack, task)?;
    let level = stack.modules.iter().map(|m| m.level).max().unwrap_or(0).max(1);
    train_module(stack, level, std::slice::from_ref(task), budget, seed, cfg, hooks)
}

/// Weights-only reuse: every module frozen, only the new task's weight vector is learned.
pub fn transfer_weights(
    stack: &Stack,
    task: &TaskEnv,
    budget: Budget,
    seed: u64,
    cfg: &PpoConfig,
    hooks: Hooks<'_>,
) -> Result<(Stack, Outcome)> {
    check_new_task(stack, task)?;
    let outcome = ppo::train(weights_setup(stack, std::slice::from_ref(task), budget, seed, cfg), hooks)?;
    let mut stack = stack.clone();
    stack.set_task(learned_task(&task.name, &outcome));
    Ok((stack, outcome))
}

/// Baseline "L0-only": `L0` alone, trained further on the new task. Returns a one-module stack.
pub fn finetune_l0(
    stack: &Stack,
    task: &TaskEnv,
    budget: Budget,
    seed: u64,
    cfg: &PpoConfig,
    hooks: Hooks<'_>,
) -> Result<(Stack, Outcome)> {
    let l0 = stack
        .modules
        .iter()
        .find(|m| m.level == 0)
        .ok_or_else(|| Error::FailedPrecondition("the model has no L0 module".into()))?;
    check_new_task(stack, task)?;
    let setup = Setup {
        frozen: vec![],
        trainable: Some(l0.mlp.clone()),
        weights: vec![1.0],
        train_weights: false,
        ..weights_setup(stack, std::slice::from_ref(task), budget, seed, cfg)
    };
    let outcome = ppo::train(setup, hooks)?;
    let mut out = Stack::new(stack.observation_size, stack.action_space);
    let mlp = outcome.trainable.clone().ok_or_else(|| Error::FailedPrecondition("no module was trained".into()))?;
    // Only the new task is served: the fine-tuned L0 no longer is the old tasks' policy.
    out.push_module(Module { level: 0, id: "L0".into(), mask: vec![task.name.clone()], mlp });
    out.set_task(Task { name: task.name.clone(), weights: vec![1.0], log_std: outcome.log_std.clone() });
    Ok((out, outcome))
}

/// Baseline: PPO from scratch on the new task, one module, no stack.
pub fn ppo_scratch(
    task: &TaskEnv,
    budget: Budget,
    seed: u64,
    cfg: &PpoConfig,
    hooks: Hooks<'_>,
) -> Result<(Stack, Outcome)> {
    train_module(&Stack::empty(), 0, std::slice::from_ref(task), budget, seed, cfg, hooks)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::EnvSpec;

    fn key(k: usize) -> TaskEnv {
        TaskEnv { name: format!("key{k}"), env: EnvSpec::new("fetch-the-key").with("keys", k) }
    }

    fn tiny() -> PpoConfig {
        PpoConfig { num_envs: 4, num_steps: 32, epochs: 2, minibatches: 2, hidden: vec![16], ..PpoConfig::default() }
    }

    /// The paper's masks in small: L0 on key1 and key2, L1.1 on key1, L1.2 on key2.
    fn small_phases() -> Vec<MaskPhase> {
        vec![
            MaskPhase { level: 0, tasks: vec![key(1), key(2)], budget: Budget::Episodes(8) },
            MaskPhase { level: 1, tasks: vec![key(1)], budget: Budget::Episodes(4) },
            MaskPhase { level: 1, tasks: vec![key(2)], budget: Budget::Episodes(4) },
        ]
    }

    fn small_stack(seed: u64) -> Stack {
        acquire(&small_phases(), seed, &tiny(), AcquireStart::default(), &mut ()).unwrap().0
    }

    fn bits(m: &Mlp) -> Vec<u32> {
        m.layers.iter().flat_map(|l| l.weight.iter().chain(&l.bias)).map(|x| x.to_bits()).collect()
    }

    #[test]
    fn acquisition_builds_levels_masks_and_weights() {
        let s = small_stack(1);
        let ids: Vec<&str> = s.modules.iter().map(|m| m.id.as_str()).collect();
        assert_eq!(ids, ["L0", "L1.1", "L1.2"]);
        assert_eq!(s.modules[0].mask, ["key1", "key2"]);
        assert_eq!(s.modules[1].mask, ["key1"]);
        assert_eq!(s.modules[2].mask, ["key2"]);
        // key1's weights come from L1.1's training: L1.2 (added later) has weight 0 for it.
        assert_eq!(s.task("key1").unwrap().weights.len(), 3);
        assert_eq!(s.task("key1").unwrap().weights[2], 0.0);
        assert!(s.task("key2").unwrap().weights.iter().all(|w| (0.0..=1.0).contains(w)));
        s.validate().unwrap();
    }

    #[test]
    fn frozen_modules_stay_bitwise_identical() {
        let base = small_stack(2);
        let before: Vec<Vec<u32>> = base.modules.iter().map(|m| bits(&m.mlp)).collect();
        let (res, _) = transfer_residual(&base, &key(3), Budget::Episodes(6), 9, &tiny(), Hooks::default()).unwrap();
        assert_eq!(res.modules.len(), 4);
        assert_eq!(res.modules[3].id, "L1.3");
        assert_eq!(res.modules[3].mask, ["key3"]);
        for (k, b) in before.iter().enumerate() {
            assert_eq!(&bits(&res.modules[k].mlp), b, "module {k} changed");
        }
        // The old tasks keep their weight vectors (plus a 0 for the new module).
        for t in &base.tasks {
            let after = res.task(&t.name).unwrap();
            assert_eq!(&after.weights[..3], &t.weights[..]);
            assert_eq!(after.weights[3], 0.0);
        }
        // The new module's weight started at 0 and was kept at the floor or above.
        let (_, setup) = module_setup(&base, &[key(3)], Budget::Episodes(6), 9, &tiny()).unwrap();
        assert_eq!(setup.weights.len(), 4);
        assert_eq!(setup.weights[3], 0.0);
        assert_eq!(&setup.weights[..3], &base.tasks.last().unwrap().weights[..]);
        assert!(res.task("key3").unwrap().weights[3] >= tiny().min_trained_weight);
        // The new module did train.
        assert_ne!(bits(&res.modules[3].mlp), bits(&new_module_mlp(27, 4, &tiny(), 9)));
        let (wo, _) = transfer_weights(&base, &key(3), Budget::Episodes(6), 9, &tiny(), Hooks::default()).unwrap();
        assert_eq!(wo.modules.len(), 3);
        for (k, b) in before.iter().enumerate() {
            assert_eq!(&bits(&wo.modules[k].mlp), b, "module {k} changed by weights-only training");
        }
        assert_eq!(wo.task("key3").unwrap().weights.len(), 3);
    }

    #[test]
    fn same_seed_same_result() {
        let a = small_stack(7);
        let b = small_stack(7);
        assert_eq!(a, b);
        let c = small_stack(8);
        assert_ne!(a, c);
    }

    #[test]
    fn transfers_check_the_new_task() {
        let base = small_stack(3);
        let err = transfer_residual(&base, &key(2), Budget::Episodes(2), 1, &tiny(), Hooks::default()).unwrap_err();
        assert!(matches!(err, Error::FailedPrecondition(ref m) if m.contains("already has a task")), "{err}");
        let cart = TaskEnv { name: "cart".into(), env: EnvSpec::new("cartpole") };
        let err = transfer_weights(&base, &cart, Budget::Episodes(2), 1, &tiny(), Hooks::default()).unwrap_err();
        assert!(matches!(err, Error::FailedPrecondition(ref m) if m.contains("observation size")), "{err}");
        let err = transfer_residual(&base, &key(3), Budget::Episodes(0), 1, &tiny(), Hooks::default()).unwrap_err();
        assert!(matches!(err, Error::InvalidParameter { ref name, .. } if name == "budget"), "{err}");
        let bad = TaskEnv { name: "x".into(), env: EnvSpec::new("nope") };
        assert!(matches!(
            ppo_scratch(&bad, Budget::Episodes(1), 1, &tiny(), Hooks::default()),
            Err(Error::UnknownEnvironment(_))
        ));
    }

    #[test]
    fn cancel_stops_training() {
        let flag = std::sync::atomic::AtomicBool::new(true);
        let hooks = Hooks { cancel: Some(&flag), ..Hooks::default() };
        let err = ppo_scratch(&key(1), Budget::Episodes(100), 1, &tiny(), hooks).unwrap_err();
        assert!(matches!(err, Error::Cancelled));
    }

    /// Cancels through one flag that every phase's hooks share, set once phase `stop_after`
    /// is done; counts the progress reports of each phase.
    struct CancelAfter<'a> {
        flag: &'a std::sync::atomic::AtomicBool,
        stop_after: usize,
        reports: Vec<usize>,
    }

    impl AcquireObserver for CancelAfter<'_> {
        type Error = Error;

        fn run_phase(&mut self, phase: usize, _: &Stack, train: PhaseTraining<'_>) -> Result<(Stack, Outcome)> {
            self.reports.push(0);
            let count = &mut self.reports[phase];
            let mut progress = |_: &ppo::Progress| *count += 1;
            train(Hooks { cancel: Some(self.flag), progress: Some(&mut progress), ..Hooks::default() })
        }

        fn phase_done(&mut self, phase: usize, _: &Stack, _: &Outcome) -> Result<()> {
            self.flag.store(phase == self.stop_after, std::sync::atomic::Ordering::Relaxed);
            Ok(())
        }
    }

    #[test]
    fn cancel_between_phases_stops_before_the_next_one_trains() {
        let phases = &small_phases()[..2];
        let flag = std::sync::atomic::AtomicBool::new(false);
        let mut observer = CancelAfter { flag: &flag, stop_after: 0, reports: Vec::new() };
        let err = acquire(phases, 7, &tiny(), AcquireStart::default(), &mut observer).unwrap_err();
        assert!(matches!(err, Error::Cancelled), "{err}");
        assert_eq!(observer.reports.len(), 2, "phase 1 was entered");
        assert!(observer.reports[0] > 0 && observer.reports[1] == 0, "{:?}", observer.reports);
    }

    /// The caller's own error, as a server's job runner has one.
    #[derive(Debug)]
    enum JobError {
        Engine(Error),
        Refused(usize),
    }

    impl From<Error> for JobError {
        fn from(e: Error) -> Self {
            JobError::Engine(e)
        }
    }

    /// An observer in the manner of a job runner: it borrows the caller's log, keeps a PPO
    /// checkpoint of the running phase and the stack after each finished one, and can be told to
    /// stop in a phase or to refuse a finished one.
    struct Job<'a> {
        log: &'a mut Vec<String>,
        stop_in: Option<usize>,
        refuse: Option<usize>,
        checkpoint: Option<Vec<u8>>,
        acquired: Option<(usize, Stack)>,
    }

    impl AcquireObserver for Job<'_> {
        type Error = JobError;

        fn run_phase(
            &mut self,
            phase: usize,
            stack: &Stack,
            train: PhaseTraining<'_>,
        ) -> std::result::Result<(Stack, Outcome), JobError> {
            self.log.push(format!("phase {phase} from {} modules", stack.modules.len()));
            let stop = std::sync::atomic::AtomicBool::new(false);
            let (stop_here, saved) = (self.stop_in == Some(phase), &mut self.checkpoint);
            let mut on_checkpoint = |c: &Checkpoint| {
                *saved = Some(c.to_bytes());
                stop.store(stop_here, std::sync::atomic::Ordering::Relaxed);
            };
            let hooks = Hooks { cancel: Some(&stop), checkpoint: Some(&mut on_checkpoint), ..Hooks::default() };
            Ok(train(hooks)?)
        }

        fn phase_done(&mut self, phase: usize, stack: &Stack, o: &Outcome) -> std::result::Result<(), JobError> {
            self.log.push(format!(
                "phase {phase} done: {} modules, {} episodes",
                stack.modules.len(),
                o.episodes.count()
            ));
            if self.refuse == Some(phase) {
                return Err(JobError::Refused(phase));
            }
            self.acquired = Some((phase + 1, stack.clone()));
            Ok(())
        }
    }

    #[test]
    fn acquisition_resumes_in_its_phase_and_stops_on_the_callers_error() {
        let phases = small_phases();
        let (whole, outcomes) = acquire(&phases, 7, &tiny(), AcquireStart::default(), &mut ()).unwrap();
        assert_eq!(outcomes.len(), 3);
        assert_eq!(whole, small_stack(7));
        // Stopped in phase 1 after its first update ...
        let mut log = Vec::new();
        let mut job = Job { log: &mut log, stop_in: Some(1), refuse: None, checkpoint: None, acquired: None };
        let err = acquire(&phases, 7, &tiny(), AcquireStart::default(), &mut job).unwrap_err();
        assert!(matches!(err, JobError::Engine(Error::Cancelled)), "{err:?}");
        let (phase, stack) = job.acquired.take().unwrap();
        let checkpoint = Checkpoint::from_bytes(&job.checkpoint.take().unwrap()).unwrap();
        assert_eq!((phase, stack.modules.len()), (1, 1));
        // ... and resumed there: the same stack as the uninterrupted acquisition, bit for bit.
        let start = AcquireStart { phase, stack, checkpoint: Some(checkpoint) };
        let mut job = Job { log: &mut log, stop_in: None, refuse: None, checkpoint: None, acquired: None };
        let (resumed, outcomes) = acquire(&phases, 7, &tiny(), start, &mut job).unwrap();
        assert_eq!(resumed, whole);
        assert_eq!(outcomes.len(), 2);
        assert_eq!(log[0], "phase 0 from 0 modules");
        assert!(log[1].starts_with("phase 0 done: 1 modules, 8 episodes"), "{log:?}");
        assert_eq!(log[2], "phase 1 from 1 modules");
        assert_eq!(log[3], "phase 1 from 1 modules", "{log:?}");
        assert_eq!(log.len(), 7, "{log:?}");
        // The caller's error after a phase stops the acquisition there.
        let mut log = Vec::new();
        let mut job = Job { log: &mut log, stop_in: None, refuse: Some(0), checkpoint: None, acquired: None };
        let err = acquire(&phases, 7, &tiny(), AcquireStart::default(), &mut job).unwrap_err();
        assert!(matches!(err, JobError::Refused(0)), "{err:?}");
        assert_eq!(log.len(), 2, "phase 1 never started: {log:?}");
        // Starting past the last phase returns the stack as it is; beyond that is refused.
        let done = AcquireStart { phase: 3, stack: whole.clone(), checkpoint: None };
        let (same, none) = acquire(&phases, 7, &tiny(), done, &mut ()).unwrap();
        assert!(same == whole && none.is_empty());
        let beyond = AcquireStart { phase: 4, stack: whole, checkpoint: None };
        let err = acquire(&phases, 7, &tiny(), beyond, &mut ()).unwrap_err();
        assert!(matches!(err, Error::InvalidParameter { ref name, .. } if name == "phase"), "{err}");
        assert!(acquire(&[], 7, &tiny(), AcquireStart::default(), &mut ()).is_err());
    }
}
