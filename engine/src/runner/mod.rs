//! The paper's transfer experiments over many seeds: FetchTheKey (section 4.1: acquisition on
//! key=1 and key=2, then key=3) and SwimmerGather (section 4.2: acquisition on 22/0 and 20/3
//! green/red balls, then 18/5). Both follow one protocol: L0 on tasks 1 and 2 (mask `[1, 1]`),
//! L1.1 on task 1, L1.2 on task 2, then task 3 with each method.
use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};

use crate::algo::{self, AcquireObserver, AcquireStart, MaskPhase, PhaseTraining, TransferKind};
use crate::baselines::{self, BaselineConfig, Method};
use crate::env::fetch_the_key::{self, Layout};
use crate::env::{EnvSpec, swimmer_gather};
use crate::error::{Error, Result};
use crate::evaluate::{self, Evaluation};
use crate::ppo::{Budget, Episode, Hooks, Outcome, PpoConfig, Progress, TaskEnv};
use crate::rng::SubRun;
use crate::stack::{Stack, normalise};

mod report;

pub use report::{AcquiredSummary, MethodSummary, acquired_summary, summarise, summary_markdown, write_report};

/// Which of the paper's experiments a protocol runs: its three tasks and its report.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Experiment {
    /// Section 4.1: FetchTheKey with 1, 2, then 3 keys, on [`Protocol::layout`].
    #[default]
    FetchTheKey,
    /// Section 4.2: SwimmerGather with 22/0, 20/3, then 18/5 green/red balls.
    SwimmerGather,
}

/// SwimmerGather's three tasks, (green, red): the paper's section 4.2.
pub const GATHER_TASKS: [(usize, usize); 3] = [(22, 0), (20, 3), (18, 5)];

/// Steps between two picks of MLSH's master on SwimmerGather: 50 steps, 2.5 s of swimming. A
/// skill of a swimmer is a way of swimming (ahead, turning one way or the other), which takes
/// strokes to show: the engine's travelling-wave test swims at 0.25 Hz, so 2.5 s is a stroke
/// and a half, where FetchTheKey's 10 steps (half a second here) would be a fraction of one.
pub const SWIMMER_MACRO_DURATION: usize = 50;

/// SwimmerGather's `torque_scale` in the experiment: an action of 1 is the motors' full 50,
/// rllab's `normalize` convention. Measured (README, "The action scale"): a travelling wave at
/// torque 1 swims 0.26 in 25 s, at 50 it swims 2.75; PPO with a swimming reward
/// (`inner_reward=1`) on 18/5, 2 seeds x 2000 episodes of 500 steps, went from 1.9 to 5.0 with
/// actions as torques and from 35 to 83 in units of 50: a unit-std policy can learn full-torque
/// strokes only when they are a unit away.
pub const SWIMMER_TORQUE_SCALE: f64 = 50.0;

impl Experiment {
    /// Every experiment, in `prrd experiment`'s order.
    pub const ALL: [Experiment; 2] = [Experiment::FetchTheKey, Experiment::SwimmerGather];

    /// Its name on the command line and in model folders.
    pub fn name(self) -> &'static str {
        match self {
            Experiment::FetchTheKey => "fetch-the-key",
            Experiment::SwimmerGather => "swimmer-gather",
        }
    }

    /// The experiment named `name`; the error lists the known ones.
    pub fn parse(name: &str) -> Result<Self> {
        Self::ALL.into_iter().find(|e| e.name() == name).ok_or_else(|| {
            let known: Vec<&str> = Self::ALL.iter().map(|e| e.name()).collect();
            Error::param("experiment", format!("unknown experiment `{name}`; known: {}", known.join(", ")))
        })
    }

    /// The return whose first reach by the 100-episode moving mean the report counts: 9 of
    /// FetchTheKey's 10; 4 on SwimmerGather, PPO's return after 25,000 episodes in the paper.
    pub fn threshold(self) -> f64 {
        match self {
            Experiment::FetchTheKey => 9.0,
            Experiment::SwimmerGather => 4.0,
        }
    }
}

/// The experiment's protocol: episode budgets from the paper, times `scale`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Protocol {
    /// The experiment (its tasks); FetchTheKey when absent.
    #[serde(default)]
    pub experiment: Experiment,
    /// Number of seeds (0, 1, ..., seeds-1).
    pub seeds: u64,
    /// Multiplies every episode budget (1.0 = the paper's).
    pub scale: f64,
    /// L0 on tasks 1 and 2 (paper: 3000 on FetchTheKey, 20,000 on SwimmerGather).
    pub l0_episodes: u64,
    /// L1.1 on task 1 (paper: 1500; 2000).
    pub l11_episodes: u64,
    /// L1.2 on task 2 (paper: 4000; 2000).
    pub l12_episodes: u64,
    /// Each method on task 3 (paper: 7000; SwimmerGather's curves run to 25,000).
    pub transfer_episodes: u64,
    /// Meta-training of each baseline (MLSH, MAML, MAESN) on tasks 1 and 2 (paper: 8500).
    #[serde(default = "paper_meta_episodes")]
    pub meta_episodes: u64,
    /// The methods to run on task 3, in report order (default: every one; none: the acquisition
    /// alone).
    #[serde(default = "all_methods")]
    pub methods: Vec<Method>,
    /// The baselines' hyperparameters.
    #[serde(default)]
    pub baselines: BaselineConfig,
    /// PPO hyperparameters, the same for every method.
    pub ppo: PpoConfig,
    /// The FetchTheKey map of every task (the paper's: [`Layout::Grid`]); unused by SwimmerGather.
    pub layout: Layout,
    /// Environment parameters given to every task on top of its own (e.g. SwimmerGather's
    /// `max_steps`, `torque_scale`).
    #[serde(default)]
    pub env_params: BTreeMap<String, String>,
    /// Environment parameters of tasks 1 and 2 only, on top of `env_params`: the acquisition's
    /// tasks and the baselines' meta-training, never task 3 (e.g. SwimmerGather's `inner_reward`,
    /// a swimming reward for the old tasks while the new one keeps the balls' alone). Empty in
    /// the paper's protocols.
    #[serde(default)]
    pub acquisition_params: BTreeMap<String, String>,
    /// Greedy and sampled evaluation episodes of each task at the end (each).
    #[serde(default = "eval_episodes")]
    pub eval_episodes: u64,
    /// Worker threads (seeds run in parallel).
    pub workers: usize,
}

impl Protocol {
    /// The paper's FetchTheKey protocol with `seeds` seeds and budgets times `scale`.
    pub fn paper(seeds: u64, scale: f64) -> Result<Self> {
        if seeds == 0 {
            return Err(Error::param("seeds", "must be at least 1"));
        }
        if !(scale.is_finite() && scale > 0.0) {
            return Err(Error::param("scale", "must be a positive number"));
        }
        let s = |e: f64| ((e * scale).round() as u64).max(1);
        Ok(Protocol {
            experiment: Experiment::FetchTheKey,
            seeds,
            scale,
            l0_episodes: s(3000.0),
            l11_episodes: s(1500.0),
            l12_episodes: s(4000.0),
            transfer_episodes: s(7000.0),
            meta_episodes: s(8500.0),
            methods: all_methods(),
            baselines: BaselineConfig::default(),
            ppo: PpoConfig::default(),
            layout: Layout::Grid,
            env_params: BTreeMap::new(),
            acquisition_params: BTreeMap::new(),
            eval_episodes: evaluate::EPISODES,
            workers: std::thread::available_parallelism().map_or(1, |n| n.get()),
        })
    }

    /// The paper's SwimmerGather protocol (L0 20,000 episodes, L1.1 and L1.2 2000 each, 25,000
    /// on 18/5) times `scale`, with the PRR and PPO methods and MLSH (the paper's section 4.2
    /// compares those; MAML and MAESN have discrete actions only), `PpoConfig::continuous()`,
    /// actions in units of 50 torque ([`SWIMMER_TORQUE_SCALE`]), 10 evaluation episodes (each up
    /// to 5000 steps) and MLSH's master picking every [`SWIMMER_MACRO_DURATION`] steps (its
    /// observations as they are: normalising them lowered MLSH's returns, see the README).
    pub fn swimmer_gather(seeds: u64, scale: f64) -> Result<Self> {
        let s = |e: f64| ((e * scale).round() as u64).max(1);
        let base = Protocol::paper(seeds, scale)?;
        Ok(Protocol {
            experiment: Experiment::SwimmerGather,
            l0_episodes: s(20_000.0),
            l11_episodes: s(2000.0),
            l12_episodes: s(2000.0),
            transfer_episodes: s(25_000.0),
            // MLSH has "the same number of learning episodes as PRR".
            meta_episodes: s(24_000.0),
            methods: TransferKind::ALL.iter().map(|k| Method::Transfer(*k)).chain([Method::Mlsh]).collect(),
            ppo: PpoConfig::continuous(),
            env_params: BTreeMap::from([("torque_scale".to_string(), SWIMMER_TORQUE_SCALE.to_string())]),
            eval_episodes: 10,
            baselines: BaselineConfig {
                mlsh: baselines::mlsh::MlshConfig { macro_duration: SWIMMER_MACRO_DURATION, ..Default::default() },
                ..BaselineConfig::default()
            },
            ..base
        })
    }

    /// The protocol of `experiment`.
    pub fn for_experiment(experiment: Experiment, seeds: u64, scale: f64) -> Result<Self> {
        match experiment {
            Experiment::FetchTheKey => Self::paper(seeds, scale),
            Experiment::SwimmerGather => Self::swimmer_gather(seeds, scale),
        }
    }

    /// Checks what a run would only find out later: the tasks' parameters and that every
    /// method can act in the tasks' action space.
    pub fn check(&self) -> Result<()> {
        for i in 1..=3 {
            self.task(i).env.make()?;
        }
        let continuous = self.experiment == Experiment::SwimmerGather;
        if let Some(m) = self.methods.iter().find(|m| continuous && matches!(m, Method::Maml | Method::Maesn)) {
            return Err(Error::param(
                "methods",
                format!(
                    "{m}: MAML and MAESN have discrete actions only; {} has continuous ones",
                    self.experiment.name()
                ),
            ));
        }
        Ok(())
    }

    /// Episodes of one seed over all phases and methods.
    pub fn episodes_per_seed(&self) -> u64 {
        let acquisition = if self.acquires() { self.l0_episodes + self.l11_episodes + self.l12_episodes } else { 0 };
        let meta = self.methods.iter().filter(|m| !matches!(m, Method::Transfer(_))).count() as u64;
        acquisition + self.methods.len() as u64 * self.transfer_episodes + meta * self.meta_episodes
    }

    /// Whether the acquisition runs: a method reuses the acquired stack, or there is no method
    /// (a run of the acquisition alone); else it is skipped.
    pub fn acquires(&self) -> bool {
        self.methods.is_empty()
            || self.methods.iter().any(|m| matches!(m, Method::Transfer(k) if *k != TransferKind::Scratch))
    }

    /// Task `i` (1, 2: acquisition; 3: transfer) with [`env_params`](Self::env_params), and for
    /// 1 and 2 [`acquisition_params`](Self::acquisition_params) over them: `key{i}` on
    /// FetchTheKey, `g{green}-r{red}` on SwimmerGather.
    pub fn task(&self, i: usize) -> TaskEnv {
        let mut t = match self.experiment {
            Experiment::FetchTheKey => key_task(i, self.layout),
            Experiment::SwimmerGather => {
                let (green, red) = GATHER_TASKS[i.clamp(1, 3) - 1];
                let env = EnvSpec::new(swimmer_gather::ID).with("green", green).with("red", red);
                TaskEnv { name: format!("g{green}-r{red}"), env }
            }
        };
        for (k, v) in self.env_params.iter().chain(self.acquisition_params.iter().filter(|_| i < 3)) {
            t.env = t.env.with(k, v);
        }
        t
    }
}

fn paper_meta_episodes() -> u64 {
    8500
}

fn eval_episodes() -> u64 {
    evaluate::EPISODES
}

fn all_methods() -> Vec<Method> {
    Method::ALL.to_vec()
}

/// A FetchTheKey task with `keys` keys on the map `layout`: named `key{keys}`.
pub fn key_task(keys: usize, layout: Layout) -> TaskEnv {
    let env = EnvSpec::new(fetch_the_key::ID).with("keys", keys).with("layout", layout.name());
    TaskEnv { name: format!("key{keys}"), env }
}

/// The acquisition phases of the paper (Algorithm 2 with masks `m0 = [1, 1]`, `m11 = [1, 0]`, `m12 = [0, 1]`).
pub fn acquisition_phases(p: &Protocol) -> Vec<MaskPhase> {
    vec![
        MaskPhase { level: 0, tasks: vec![p.task(1), p.task(2)], budget: Budget::Episodes(p.l0_episodes) },
        MaskPhase { level: 1, tasks: vec![p.task(1)], budget: Budget::Episodes(p.l11_episodes) },
        MaskPhase { level: 1, tasks: vec![p.task(2)], budget: Budget::Episodes(p.l12_episodes) },
    ]
}

/// (episodes finished, normalised weight vector) after each update.
pub type WeightHistory = Vec<(u64, Vec<f32>)>;

/// Everything one seed produced.
#[derive(Clone, Debug)]
pub struct SeedResult {
    /// The seed.
    pub seed: u64,
    /// The acquired stack (tasks 1 and 2).
    pub stack: Stack,
    /// The stack PRR (the residual transfer) ended with: tasks 1, 2 and 3; `None` if not run.
    pub residual: Option<Stack>,
    /// (phase name, episodes, weight history) of the acquisition phases.
    pub acquisition: Vec<(String, Vec<Episode>, WeightHistory)>,
    /// (method, episodes on task 3, weight history: empty for the baselines) per method.
    pub transfer: Vec<(Method, Vec<Episode>, WeightHistory)>,
    /// Greedy and sampled evaluation of the acquired stack's tasks (1 and 2) at the end.
    pub acquired: Vec<(String, Evaluation)>,
    /// Per method: greedy and sampled evaluation of task 3 at the end of its training, and the
    /// task's final normalised weight vector `w_hat` (empty for the baselines, which have none).
    pub at_end: Vec<(Method, Evaluation, Vec<f32>)>,
    /// Environment steps over all phases.
    pub steps: u64,
    /// Wall seconds of this seed's parts on its worker: `acquisition` (with the acquired
    /// stack's evaluation; absent when skipped), then each method (with its evaluation).
    pub seconds: Vec<(String, f64)>,
}

/// Runs one seed of the protocol; `tick` is called with the number of episodes just finished.
pub fn run_seed(p: &Protocol, seed: u64, tick: &(dyn Fn(u64) + Sync)) -> Result<SeedResult> {
    let mut ticker = EpisodeTicker { tick, done: 0, episodes: Vec::new(), weights: Vec::new(), runs: Vec::new() };
    let mut clock = std::time::Instant::now();
    let mut seconds = Vec::new();
    let mut lap = |name: &str| {
        seconds.push((name.to_string(), clock.elapsed().as_secs_f64()));
        clock = std::time::Instant::now();
    };
    let (stack, outcomes) = if p.acquires() {
        algo::acquire(&acquisition_phases(p), seed, &p.ppo, AcquireStart::default(), &mut ticker)?
    } else {
        (Stack::empty(), Vec::new())
    };
    let mut steps: u64 = outcomes.iter().map(|o| o.steps).sum();
    let names = ["L0", "L1.1", "L1.2"];
    let acquisition = names.iter().zip(ticker.runs.drain(..)).map(|(n, (e, w))| (n.to_string(), e, w)).collect();
    let acquired = if p.acquires() { acquisition_phases(p)[0].tasks.clone() } else { Vec::new() }
        .iter()
        .map(|t| Ok((t.name.clone(), evaluate::evaluate_episodes(&stack, &t.name, &t.env, seed, p.eval_episodes)?)))
        .collect::<Result<Vec<_>>>()?;
    if p.acquires() {
        lap("acquisition");
    }
    let task = p.task(3);
    let budget = Budget::Episodes(p.transfer_episodes);
    let (mut transfer, mut at_end, mut residual) = (Vec::new(), Vec::new(), None);
    for &method in &p.methods {
        let s = SubRun::Transfer(method.index() as u64).seed(seed);
        let Method::Transfer(kind) = method else {
            let train = [p.task(1), p.task(2)];
            let budgets =
                baselines::Budgets { meta: p.meta_episodes, test: p.transfer_episodes, eval: p.eval_episodes };
            let (eps, evaluation, played) = baselines::run(method, &train, &task, budgets, s, &p.baselines, tick)?;
            steps += played;
            transfer.push((method, eps, WeightHistory::new()));
            at_end.push((method, evaluation, Vec::new()));
            lap(method.name());
            continue;
        };
        let (new, o) = ticker.train(|hooks| kind.run(&stack, &task, budget, s, &p.ppo, hooks))?;
        ticker.finish(&o);
        steps += o.steps;
        let (episodes, weights) = ticker.runs.pop().unwrap_or_default();
        transfer.push((method, episodes, weights));
        let w_hat = normalise(&new.task(&task.name)?.weights);
        at_end.push((method, evaluate::evaluate_episodes(&new, &task.name, &task.env, seed, p.eval_episodes)?, w_hat));
        if kind == TransferKind::Residual {
            residual = Some(new);
        }
        lap(method.name());
    }
    Ok(SeedResult { seed, stack, residual, acquisition, transfer, acquired, at_end, steps, seconds })
}

/// Tells `tick` how many episodes finished, after every update and at the end of each run, and
/// keeps every episode and weight vector of each run (the outcomes keep them downsampled).
struct EpisodeTicker<'a> {
    tick: &'a (dyn Fn(u64) + Sync),
    /// Episodes of the current run already told.
    done: u64,
    /// The current run's episodes.
    episodes: Vec<Episode>,
    /// The current run's weight vectors after each update.
    weights: WeightHistory,
    /// The episodes and weight vectors of each finished run, in order.
    runs: Vec<(Vec<Episode>, WeightHistory)>,
}

impl EpisodeTicker<'_> {
    /// Runs one training with hooks that tick and keep the episodes and weights.
    fn train<T>(&mut self, f: impl FnOnce(Hooks<'_>) -> Result<T>) -> Result<T> {
        self.done = 0;
        let (tick, done, weights, episodes) = (self.tick, &mut self.done, &mut self.weights, &mut self.episodes);
        let mut counter = |pr: &Progress| {
            tick(pr.episodes.saturating_sub(*done));
            *done = pr.episodes;
            weights.push((pr.episodes, pr.weights.clone()));
        };
        let mut keep = |finished: &[Episode]| episodes.extend_from_slice(finished);
        f(Hooks { progress: Some(&mut counter), episodes: Some(&mut keep), ..Hooks::default() })
    }

    /// The episodes of the run's last rollout, which no update (and no progress report) follows;
    /// the run's episodes and weights go to `runs`.
    fn finish(&mut self, o: &Outcome) {
        let total = o.episodes.count();
        (self.tick)(total.saturating_sub(self.done));
        self.done = total;
        self.runs.push((std::mem::take(&mut self.episodes), std::mem::take(&mut self.weights)));
    }
}

impl AcquireObserver for EpisodeTicker<'_> {
    type Error = Error;

    fn run_phase(&mut self, _phase: usize, _stack: &Stack, train: PhaseTraining<'_>) -> Result<(Stack, Outcome)> {
        self.train(train)
    }

    fn phase_done(&mut self, _phase: usize, _stack: &Stack, outcome: &Outcome) -> Result<()> {
        self.finish(outcome);
        Ok(())
    }
}

/// Runs every seed, `p.workers` at a time; `tick` gets finished-episode counts from all threads.
/// The protocol is [checked](Protocol::check) first.
pub fn run_all(p: &Protocol, tick: &(dyn Fn(u64) + Sync)) -> Result<Vec<SeedResult>> {
    p.check()?;
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Result<SeedResult>>> = Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..p.workers.clamp(1, p.seeds as usize) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed) as u64;
                    if i >= p.seeds {
                        break;
                    }
                    let r = run_seed(p, i, tick);
                    let failed = r.is_err();
                    results.lock().unwrap_or_else(|e| e.into_inner()).push(r);
                    if failed {
                        next.store(usize::MAX / 2, Ordering::Relaxed);
                    }
                }
            });
        }
    });
    let mut out = results.into_inner().unwrap_or_else(|e| e.into_inner()).into_iter().collect::<Result<Vec<_>>>()?;
    out.sort_by_key(|r| r.seed);
    Ok(out)
}

/// Mean and sample standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = xs.iter().sum::<f64>() / xs.len() as f64;
    let v = if xs.len() > 1 { xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (xs.len() - 1) as f64 } else { 0.0 };
    (m, v.sqrt())
}

/// Moving mean over a trailing window (shorter at the start).
pub fn moving_mean(xs: &[f32], window: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(xs.len());
    let mut sum = 0.0f64;
    for (i, x) in xs.iter().enumerate() {
        sum += *x as f64;
        if i >= window {
            sum -= xs[i - window] as f64;
        }
        out.push(sum / (i + 1).min(window) as f64);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU64;

    fn tiny(workers: usize) -> Protocol {
        let mut p = Protocol::paper(2, 0.002).unwrap();
        p.ppo = PpoConfig {
            num_envs: 2,
            num_steps: 32,
            epochs: 1,
            minibatches: 2,
            hidden: vec![8],
            ..PpoConfig::default()
        };
        p.baselines.mlsh.hidden = vec![8];
        p.baselines.maml.hidden = vec![8];
        p.baselines.maesn.hidden = vec![8];
        p.workers = workers;
        p
    }

    #[test]
    fn paper_budgets_scale() {
        let p = Protocol::paper(10, 1.0).unwrap();
        assert_eq!((p.l0_episodes, p.l11_episodes, p.l12_episodes, p.transfer_episodes), (3000, 1500, 4000, 7000));
        assert_eq!(p.meta_episodes, 8500);
        assert_eq!(p.episodes_per_seed(), 3000 + 1500 + 4000 + 7 * 7000 + 3 * 8500);
        let baselines_only = Protocol { methods: vec![Method::Mlsh, Method::Maesn], ..p.clone() };
        assert!(!baselines_only.acquires());
        assert_eq!(baselines_only.episodes_per_seed(), 2 * 7000 + 2 * 8500);
        assert!(
            Protocol::paper(0, 1.0).is_err()
                && Protocol::paper(1, 0.0).is_err()
                && Protocol::paper(1, f64::NAN).is_err()
        );
    }

    #[test]
    fn same_seeds_same_results_whatever_the_workers() {
        let ticks = AtomicU64::new(0);
        let tick = |n: u64| {
            ticks.fetch_add(n, Ordering::Relaxed);
        };
        let a = run_all(&tiny(2), &tick).unwrap();
        assert_eq!(ticks.load(Ordering::Relaxed), 2 * tiny(1).episodes_per_seed(), "progress counts every episode");
        let b = run_all(&tiny(1), &|_| {}).unwrap();
        assert_eq!(a.len(), 2);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.seed, y.seed);
            assert_eq!(x.stack, y.stack);
            assert_eq!(
                x.transfer.iter().map(|t| &t.1).collect::<Vec<_>>(),
                y.transfer.iter().map(|t| &t.1).collect::<Vec<_>>()
            );
        }
        assert_ne!(a[0].stack, a[1].stack, "different seeds differ");
        assert_eq!(a[0].acquired.iter().map(|t| t.0.as_str()).collect::<Vec<_>>(), ["key1", "key2"]);
        // Every method is evaluated at the end, the baselines too; only the PRR methods have a w_hat.
        assert_eq!(a[0].at_end.iter().map(|t| t.0).collect::<Vec<_>>(), Method::ALL);
        assert_eq!(a[0].at_end, b[0].at_end, "the evaluations depend on the workers");
        for (kind, e, w_hat) in &a[0].at_end {
            assert!((0.0..=10.0).contains(&e.greedy) && (0.0..=10.0).contains(&e.sampled), "{kind:?}: {e:?}");
            if matches!(kind, Method::Transfer(_)) {
                assert!((w_hat.iter().sum::<f32>() - 1.0).abs() < 1e-4, "{kind:?}: {w_hat:?}");
            }
        }
        assert_eq!(
            a[0].at_end.iter().map(|t| t.2.len()).collect::<Vec<_>>(),
            [4, 3, 1, 1, 0, 0, 0],
            "modules per method (L0-only and PPO train one module)"
        );
        let dir = tempfile::tempdir().unwrap();
        let files = write_report(&tiny(1), &a, dir.path(), 1.0).unwrap();
        assert_eq!(files.len(), 5);
        let csv = std::fs::read_to_string(dir.path().join("returns.csv")).unwrap();
        assert!(csv.starts_with("method,seed,phase,episode,return\n"));
        let per_method = csv.lines().filter(|l| l.starts_with("prr,1,key3,")).count() as u64;
        assert_eq!(per_method, tiny(1).transfer_episodes);
        let md = std::fs::read_to_string(dir.path().join("summary.md")).unwrap();
        for m in Method::ALL {
            assert!(md.contains(&format!("| {} |", m.name())), "{md}");
            let rows = csv.lines().filter(|l| l.starts_with(&format!("{m},0,key3,"))).count() as u64;
            assert_eq!(rows, tiny(1).transfer_episodes, "{m}");
        }
        assert!(md.contains("greedy at the end") && md.contains("| key2 |") && md.contains("layout=grid"), "{md}");
        // Where the time went: the acquisition, then each method, in order.
        let parts: Vec<&str> = a[0].seconds.iter().map(|t| t.0.as_str()).collect();
        let want: Vec<&str> = std::iter::once("acquisition").chain(Method::ALL.iter().map(|m| m.name())).collect();
        assert_eq!(parts, want);
        assert!(a[0].seconds.iter().all(|t| t.1 > 0.0), "{:?}", a[0].seconds);
        assert!(md.contains("| acquisition | ") && md.contains("| maesn | "), "{md}");
    }

    #[test]
    fn no_method_runs_the_acquisition_alone_and_reports_its_stack_by_seed() {
        let p = Protocol { methods: Vec::new(), ..tiny(1) };
        assert!(p.acquires());
        assert_eq!(p.episodes_per_seed(), p.l0_episodes + p.l11_episodes + p.l12_episodes);
        let r = run_all(&p, &|_| {}).unwrap();
        assert_eq!(r[0].acquisition.len(), 3, "L0, L1.1 and L1.2 trained");
        assert!(r[0].transfer.is_empty() && r[0].at_end.is_empty() && r[0].residual.is_none());
        let dir = tempfile::tempdir().unwrap();
        let files = write_report(&p, &r, dir.path(), 1.0).unwrap();
        let names: Vec<_> = files.iter().map(|f| f.file_name().unwrap().to_string_lossy().into_owned()).collect();
        assert_eq!(names, ["returns.csv", "weights.csv", "summary.md", "weights.png"], "no key3 curve");
        let md = std::fs::read_to_string(dir.path().join("summary.md")).unwrap();
        assert!(md.contains("| seed | key1 | key2 |") && md.contains("the acquisition alone"), "{md}");
        assert!(!md.contains("| method |") && !md.contains("key=3"), "no method table: {md}");
        for seed in r {
            let (g, s) = (seed.acquired[0].1.greedy, seed.acquired[0].1.sampled);
            assert!(md.contains(&format!("| {} | {g:.2} / {s:.2} |", seed.seed)), "{md}");
        }
    }

    /// SwimmerGather at a tiny scale: 16-step episodes, 2 evaluation episodes.
    fn tiny_swimmer(workers: usize) -> Protocol {
        let mut p = Protocol::swimmer_gather(2, 0.001).unwrap();
        p.ppo = PpoConfig { num_envs: 2, num_steps: 16, epochs: 1, minibatches: 2, hidden: vec![8], ..p.ppo };
        p.env_params.insert("max_steps".into(), "16".into());
        p.eval_episodes = 2;
        p.baselines.mlsh = baselines::mlsh::MlshConfig {
            hidden: vec![8],
            macro_duration: 5,
            warmup: 1,
            joint: 1,
            mini_episode: 2,
            epochs: 1,
            ..p.baselines.mlsh
        };
        p.workers = workers;
        p
    }

    #[test]
    fn swimmer_gather_protocol_is_the_papers() {
        let p = Protocol::swimmer_gather(3, 1.0).unwrap();
        assert_eq!((p.l0_episodes, p.l11_episodes, p.l12_episodes, p.transfer_episodes), (20_000, 2000, 2000, 25_000));
        // The acquisition, four PRR/PPO methods, MLSH meta-trained on as many episodes as PRR's
        // acquisition had ("MLSH has the same number of learning episodes as PRR").
        assert_eq!(p.methods.last(), Some(&Method::Mlsh));
        assert_eq!(p.meta_episodes, 24_000);
        assert_eq!(p.episodes_per_seed(), 24_000 + 5 * 25_000 + 24_000);
        assert_eq!(p.baselines.mlsh.macro_duration, SWIMMER_MACRO_DURATION);
        assert!(!p.baselines.mlsh.normalize_observations, "measured: it lowered MLSH here");
        assert_eq!(p.ppo, PpoConfig::continuous());
        let names: Vec<String> = (1..=3).map(|i| p.task(i).name).collect();
        assert_eq!(names, ["g22-r0", "g20-r3", "g18-r5"]);
        let t3 = p.task(3).env;
        assert_eq!((t3.params["green"].as_str(), t3.params["red"].as_str()), ("18", "5"));
        assert_eq!(t3.params["torque_scale"], "50", "actions in units of 50 torque, rllab's");
        p.check().unwrap();
        for m in [Method::Maml, Method::Maesn] {
            let with = Protocol { methods: vec![Method::Transfer(TransferKind::Residual), m], ..p.clone() };
            let err = with.check().unwrap_err();
            assert!(
                matches!(&err, Error::InvalidParameter { name, reason } if name == "methods" && reason.contains(m.name())),
                "{err}"
            );
        }
        // Acquisition parameters reach tasks 1 and 2 only, over the common ones.
        let mut shaped = p.clone();
        shaped.env_params.insert("max_steps".into(), "500".into());
        shaped.env_params.insert("inner_reward".into(), "0.5".into());
        shaped.acquisition_params.insert("inner_reward".into(), "1".into());
        let got: Vec<(String, String)> = (1..=3)
            .map(|i| shaped.task(i).env.params)
            .map(|q| (q["inner_reward"].clone(), q["max_steps"].clone()))
            .collect();
        let want = [("1", "500"), ("1", "500"), ("0.5", "500")].map(|(a, b)| (a.to_string(), b.to_string()));
        assert_eq!(got, want);
        shaped.acquisition_params.insert("inner_reward".into(), "-1".into());
        assert!(
            matches!(shaped.check(), Err(Error::InvalidParameter { ref name, .. }) if name == "inner_reward"),
            "a bad acquisition parameter is refused before the run"
        );
        let mut bad = p.clone();
        bad.env_params.insert("max_steps".into(), "0".into());
        assert!(matches!(run_all(&bad, &|_| {}), Err(Error::InvalidParameter { ref name, .. }) if name == "max_steps"));
        assert_eq!(Experiment::parse("swimmer-gather").unwrap(), Experiment::SwimmerGather);
        assert!(Experiment::parse("swimmer").is_err());
    }

    #[test]
    fn swimmer_gather_runs_deterministically_and_reports_every_method() {
        let a = run_all(&tiny_swimmer(2), &|_| {}).unwrap();
        let b = run_all(&tiny_swimmer(1), &|_| {}).unwrap();
        assert_eq!(a[0].transfer.last().map(|t| t.0), Some(Method::Mlsh), "MLSH runs on SwimmerGather");
        for (x, y) in a.iter().zip(&b) {
            assert_eq!((x.seed, &x.stack, &x.residual), (y.seed, &y.stack, &y.residual));
            assert_eq!(x.at_end, y.at_end);
            assert_eq!(
                x.transfer.iter().map(|t| &t.1).collect::<Vec<_>>(),
                y.transfer.iter().map(|t| &t.1).collect::<Vec<_>>()
            );
        }
        assert_ne!(a[0].stack, a[1].stack, "different seeds differ");
        let residual = a[0].residual.as_ref().unwrap();
        let tasks: Vec<&str> = residual.tasks.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(tasks, ["g22-r0", "g20-r3", "g18-r5"], "PRR's stack serves all three tasks");
        assert_eq!(residual.modules.len(), 4);
        for (kind, e, _) in &a[0].at_end {
            assert!((-5.0..=18.0).contains(&e.greedy) && e.episodes == 2, "{kind:?}: {e:?}");
        }
        let dir = tempfile::tempdir().unwrap();
        let p = tiny_swimmer(1);
        let files = write_report(&p, &a, dir.path(), 1.0).unwrap();
        let names: Vec<String> = files.iter().map(|f| f.file_name().unwrap().to_string_lossy().into_owned()).collect();
        assert_eq!(names, ["returns.csv", "weights.csv", "summary.md", "g18-r5.png", "weights.png"]);
        for f in &files[3..] {
            assert!(std::fs::read(f).unwrap().starts_with(b"\x89PNG"), "{f:?}");
        }
        let csv = std::fs::read_to_string(dir.path().join("returns.csv")).unwrap();
        for line in csv.lines().skip(1) {
            let cols: Vec<&str> = line.split(',').collect();
            let ret: f32 = cols[4].parse().unwrap();
            assert!(cols.len() == 5 && ret.fract() == 0.0 && (-5.0..=22.0).contains(&ret), "{line}");
        }
        let md = std::fs::read_to_string(dir.path().join("summary.md")).unwrap();
        assert!(md.starts_with("SwimmerGather g18-r5 (max_steps=16 torque_scale=50), 2 seeds"), "{md}");
        for m in &p.methods {
            assert!(md.contains(&format!("| {} |", m.name())), "{md}");
            let rows = csv.lines().filter(|l| l.starts_with(&format!("{m},1,g18-r5,"))).count() as u64;
            assert_eq!(rows, p.transfer_episodes, "{m}");
        }
        assert!(md.contains("| g22-r0 |") && md.contains("| g20-r3 |") && md.contains("moving mean 4 |"), "{md}");
    }

    #[test]
    fn summary_figures_match_a_hand_computation() {
        let eps = |rets: &[f32]| rets.iter().map(|r| Episode { task: 0, ret: *r, length: 1 }).collect::<Vec<_>>();
        // 600 episodes: 0 for the first 100, then 9.5: the 100-episode mean reaches 9 at episode 195.
        let rets: Vec<f32> = (0..600).map(|i| if i < 100 { 0.0 } else { 9.5 }).collect();
        let r = SeedResult {
            seed: 0,
            stack: Stack::new(1, crate::space::ActionSpace::Discrete { n: 2 }),
            residual: None,
            acquisition: vec![],
            transfer: vec![(Method::Transfer(TransferKind::Residual), eps(&rets), vec![])],
            acquired: vec![("key1".into(), Evaluation { greedy: 9.0, sampled: 7.0, episodes: 100 })],
            at_end: vec![(
                Method::Transfer(TransferKind::Residual),
                Evaluation { greedy: 8.5, sampled: 9.5, episodes: 100 },
                vec![0.5, 0.5],
            )],
            steps: 600,
            seconds: vec![("prr".into(), 2.0)],
        };
        let s = &summarise(std::slice::from_ref(&r), 9.0)[0];
        assert!((s.first500.0 - (400.0 * 9.5 / 500.0)).abs() < 1e-9);
        assert!((s.last500.0 - 9.5).abs() < 1e-9);
        assert_eq!(s.reached_threshold, 1);
        // mean over (i-99..=i) >= 9 <=> (i - 99) * 0 + ... : count of 9.5s k with 9.5 k / 100 >= 9 -> k >= 95 -> i = 194 (1-based 195).
        assert_eq!(s.episodes_to_threshold.0, 195.0);
        assert_eq!(summarise(std::slice::from_ref(&r), 9.6)[0].reached_threshold, 0, "9.5 never reaches 9.6");
        assert_eq!((s.greedy_at_end.0, s.sampled_at_end.0, s.w_hat_at_end.clone()), (8.5, 9.5, vec![0.5, 0.5]));
        let r = SeedResult { seed: 1, ..r };
        assert_eq!(acquired_summary(&[r.clone(), r])[0], ("key1".into(), (9.0, 0.0), (7.0, 0.0)));
    }
}
