//! The FetchTheKey experiment of the paper's section 4.1: acquisition on key=1 and key=2
//! (L0 on both, L1.1 on key=1, L1.2 on key=2), then key=3 with each method, over many seeds.
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};

use crate::algo::{self, AcquireObserver, AcquireStart, MaskPhase, PhaseTraining, TransferKind};
use crate::baselines::{self, BaselineConfig, Method};
use crate::env::EnvSpec;
use crate::env::fetch_the_key::{self, Layout};
use crate::error::{Error, Result};
use crate::evaluate::{self, Evaluation};
use crate::files::write_atomic;
use crate::plot::{Chart, Series, write_png};
use crate::ppo::{Budget, Episode, Hooks, Outcome, PpoConfig, Progress, TaskEnv};
use crate::rng::SubRun;
use crate::stack::{Stack, normalise};

/// The experiment's protocol: episode budgets from the paper, times `scale`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Protocol {
    /// Number of seeds (0, 1, ..., seeds-1).
    pub seeds: u64,
    /// Multiplies every episode budget (1.0 = the paper's).
    pub scale: f64,
    /// L0 on key=1 and key=2 (paper: 3000).
    pub l0_episodes: u64,
    /// L1.1 on key=1 (paper: 1500).
    pub l11_episodes: u64,
    /// L1.2 on key=2 (paper: 4000).
    pub l12_episodes: u64,
    /// Each method on key=3 (paper: 7000).
    pub transfer_episodes: u64,
    /// Meta-training of each baseline (MLSH, MAML, MAESN) on key=1 and key=2 (paper: 8500).
    #[serde(default = "paper_meta_episodes")]
    pub meta_episodes: u64,
    /// The methods to run on key=3, in report order (default: every one).
    #[serde(default = "all_methods")]
    pub methods: Vec<Method>,
    /// The baselines' hyperparameters.
    #[serde(default)]
    pub baselines: BaselineConfig,
    /// PPO hyperparameters, the same for every method.
    pub ppo: PpoConfig,
    /// The FetchTheKey map of every task (the paper's: [`Layout::Grid`]).
    pub layout: Layout,
    /// Worker threads (seeds run in parallel).
    pub workers: usize,
}

impl Protocol {
    /// The paper's protocol with `seeds` seeds and budgets times `scale`.
    pub fn paper(seeds: u64, scale: f64) -> Result<Self> {
        if seeds == 0 {
            return Err(Error::param("seeds", "must be at least 1"));
        }
        if !(scale.is_finite() && scale > 0.0) {
            return Err(Error::param("scale", "must be a positive number"));
        }
        let s = |e: f64| ((e * scale).round() as u64).max(1);
        Ok(Protocol {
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
            workers: std::thread::available_parallelism().map_or(1, |n| n.get()),
        })
    }

    /// Episodes of one seed over all phases and methods.
    pub fn episodes_per_seed(&self) -> u64 {
        let acquisition = if self.acquires() { self.l0_episodes + self.l11_episodes + self.l12_episodes } else { 0 };
        let meta = self.methods.iter().filter(|m| !matches!(m, Method::Transfer(_))).count() as u64;
        acquisition + self.methods.len() as u64 * self.transfer_episodes + meta * self.meta_episodes
    }

    /// Whether a method reuses the acquired stack (else the acquisition is skipped).
    pub fn acquires(&self) -> bool {
        self.methods.iter().any(|m| matches!(m, Method::Transfer(k) if *k != TransferKind::Scratch))
    }
}

fn paper_meta_episodes() -> u64 {
    8500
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
        MaskPhase {
            level: 0,
            tasks: vec![key_task(1, p.layout), key_task(2, p.layout)],
            budget: Budget::Episodes(p.l0_episodes),
        },
        MaskPhase { level: 1, tasks: vec![key_task(1, p.layout)], budget: Budget::Episodes(p.l11_episodes) },
        MaskPhase { level: 1, tasks: vec![key_task(2, p.layout)], budget: Budget::Episodes(p.l12_episodes) },
    ]
}

/// (episodes finished, normalised weight vector) after each update.
pub type WeightHistory = Vec<(u64, Vec<f32>)>;

/// Everything one seed produced.
#[derive(Clone, Debug)]
pub struct SeedResult {
    /// The seed.
    pub seed: u64,
    /// The acquired stack (tasks key1 and key2).
    pub stack: Stack,
    /// (phase name, episodes, weight history) of the acquisition phases.
    pub acquisition: Vec<(String, Vec<Episode>, WeightHistory)>,
    /// (method, episodes on key=3, weight history: empty for the baselines) per method.
    pub transfer: Vec<(Method, Vec<Episode>, WeightHistory)>,
    /// Greedy and sampled evaluation of the acquired stack's tasks (key1, key2) at the end.
    pub acquired: Vec<(String, Evaluation)>,
    /// Per PRR or PPO method (not the baselines): greedy and sampled evaluation of key3 at the
    /// end of its training, and the task's final normalised weight vector `w_hat`.
    pub at_end: Vec<(Method, Evaluation, Vec<f32>)>,
    /// Environment steps over all phases.
    pub steps: u64,
}

/// Runs one seed of the protocol; `tick` is called with the number of episodes just finished.
pub fn run_seed(p: &Protocol, seed: u64, tick: &(dyn Fn(u64) + Sync)) -> Result<SeedResult> {
    let mut ticker = EpisodeTicker { tick, done: 0, episodes: Vec::new(), weights: Vec::new(), runs: Vec::new() };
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
        .map(|t| Ok((t.name.clone(), evaluate::evaluate(&stack, &t.name, &t.env, seed)?)))
        .collect::<Result<Vec<_>>>()?;
    let task = key_task(3, p.layout);
    let budget = Budget::Episodes(p.transfer_episodes);
    let (mut transfer, mut at_end) = (Vec::new(), Vec::new());
    for &method in &p.methods {
        let s = SubRun::Transfer(method.index() as u64).seed(seed);
        let Method::Transfer(kind) = method else {
            let train = [key_task(1, p.layout), key_task(2, p.layout)];
            let eps =
                baselines::run(method, &train, &task, p.meta_episodes, p.transfer_episodes, s, &p.baselines, tick)?;
            steps += eps.iter().map(|e| u64::from(e.length)).sum::<u64>();
            transfer.push((method, eps, WeightHistory::new()));
            continue;
        };
        let (new, o) = ticker.train(|hooks| kind.run(&stack, &task, budget, s, &p.ppo, hooks))?;
        ticker.finish(&o);
        steps += o.steps;
        let (episodes, weights) = ticker.runs.pop().unwrap_or_default();
        transfer.push((method, episodes, weights));
        let w_hat = normalise(&new.task(&task.name)?.weights);
        at_end.push((method, evaluate::evaluate(&new, &task.name, &task.env, seed)?, w_hat));
    }
    Ok(SeedResult { seed, stack, acquisition, transfer, acquired, at_end, steps })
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
pub fn run_all(p: &Protocol, tick: &(dyn Fn(u64) + Sync)) -> Result<Vec<SeedResult>> {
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

/// The figures of one method on key=3, over seeds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodSummary {
    /// Method name.
    pub method: String,
    /// Mean return over the first 500 episodes: (mean, std) over seeds.
    pub first500: (f64, f64),
    /// Mean return over the last 500 episodes: (mean, std) over seeds.
    pub last500: (f64, f64),
    /// Episodes until the 100-episode moving mean first reaches 9, over the seeds that reached it.
    pub episodes_to_9: (f64, f64),
    /// How many seeds reached 9.
    pub reached_9: usize,
    /// Greedy evaluation return at the end ([`evaluate::EPISODES`] episodes): (mean, std) over seeds.
    pub greedy_at_end: (f64, f64),
    /// Sampled evaluation return at the end: (mean, std) over seeds.
    pub sampled_at_end: (f64, f64),
    /// The final normalised weight vector of key3, mean over seeds.
    pub w_hat_at_end: Vec<f64>,
    /// Number of seeds.
    pub seeds: usize,
}

/// Per-method summary of the key=3 phase.
pub fn summarise(results: &[SeedResult]) -> Vec<MethodSummary> {
    methods_of(results)
        .iter()
        .map(|kind| {
            let runs: Vec<&Vec<Episode>> =
                results.iter().filter_map(|r| r.transfer.iter().find(|t| t.0 == *kind).map(|t| &t.1)).collect();
            let window_mean = |eps: &[Episode]| eps.iter().map(|e| e.ret as f64).sum::<f64>() / eps.len().max(1) as f64;
            let first: Vec<f64> = runs.iter().map(|e| window_mean(&e[..e.len().min(500)])).collect();
            let last: Vec<f64> = runs.iter().map(|e| window_mean(&e[e.len().saturating_sub(500)..])).collect();
            let reach: Vec<f64> = runs
                .iter()
                .filter_map(|e| {
                    let rets: Vec<f32> = e.iter().map(|x| x.ret).collect();
                    // A full window of 100 is required before the moving mean counts.
                    moving_mean(&rets, 100)
                        .iter()
                        .enumerate()
                        .skip(99)
                        .find(|(_, m)| **m >= 9.0)
                        .map(|(i, _)| (i + 1) as f64)
                })
                .collect();
            let ends: Vec<(&Evaluation, &Vec<f32>)> =
                results.iter().filter_map(|r| r.at_end.iter().find(|t| t.0 == *kind).map(|t| (&t.1, &t.2))).collect();
            let greedy: Vec<f64> = ends.iter().map(|e| e.0.greedy).collect();
            let sampled: Vec<f64> = ends.iter().map(|e| e.0.sampled).collect();
            MethodSummary {
                greedy_at_end: mean_std(&greedy),
                sampled_at_end: mean_std(&sampled),
                w_hat_at_end: mean_vector(ends.iter().map(|e| e.1.as_slice())),
                method: kind.name().to_string(),
                first500: mean_std(&first),
                last500: mean_std(&last),
                episodes_to_9: mean_std(&reach),
                reached_9: reach.len(),
                seeds: runs.len(),
            }
        })
        .collect()
}

/// The element-wise mean of equally long vectors (empty if there are none or they differ).
fn mean_vector<'a>(vs: impl Iterator<Item = &'a [f32]>) -> Vec<f64> {
    let vs: Vec<&[f32]> = vs.collect();
    let Some(n) = vs.first().map(|v| v.len()) else { return Vec::new() };
    if vs.iter().any(|v| v.len() != n) {
        return Vec::new();
    }
    (0..n).map(|i| vs.iter().map(|v| f64::from(v[i])).sum::<f64>() / vs.len() as f64).collect()
}

/// (task, greedy, sampled) of one acquired task, each (mean, std) over seeds.
pub type AcquiredSummary = (String, (f64, f64), (f64, f64));

/// Greedy and sampled evaluation of the acquired stack's tasks: (task, greedy, sampled), each
/// (mean, std) over seeds.
pub fn acquired_summary(results: &[SeedResult]) -> Vec<AcquiredSummary> {
    let tasks: Vec<String> =
        results.first().map(|r| r.acquired.iter().map(|a| a.0.clone()).collect()).unwrap_or_default();
    tasks
        .into_iter()
        .map(|t| {
            let evals: Vec<&Evaluation> =
                results.iter().filter_map(|r| r.acquired.iter().find(|a| a.0 == t).map(|a| &a.1)).collect();
            let greedy: Vec<f64> = evals.iter().map(|e| e.greedy).collect();
            let sampled: Vec<f64> = evals.iter().map(|e| e.sampled).collect();
            (t, mean_std(&greedy), mean_std(&sampled))
        })
        .collect()
}

/// The summary as a Markdown table.
pub fn summary_markdown(p: &Protocol, results: &[SeedResult], wall_secs: f64) -> String {
    let mut s = String::new();
    let steps: u64 = results.iter().map(|r| r.steps).sum();
    let _ = writeln!(
        s,
        "FetchTheKey key=3 (layout={}), {} seeds, budgets x{} (L0 {}, L1.1 {}, L1.2 {}, key=3 {} episodes); {} environment steps in {:.0} s.\n",
        p.layout.name(),
        p.seeds,
        p.scale,
        p.l0_episodes,
        p.l11_episodes,
        p.l12_episodes,
        p.transfer_episodes,
        steps,
        wall_secs
    );
    let _ = writeln!(
        s,
        "| method | first 500 episodes | last 500 episodes | episodes to moving mean 9 | seeds reaching 9 | greedy at the end | sampled at the end | w_hat at the end |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    for m in summarise(results) {
        let reach = if m.reached_9 == 0 {
            "never".to_string()
        } else {
            format!("{:.0} ± {:.0}", m.episodes_to_9.0, m.episodes_to_9.1)
        };
        let w: Vec<String> = m.w_hat_at_end.iter().map(|x| format!("{x:.2}")).collect();
        // The baselines have no stack to evaluate at the end: their columns say so.
        let at_end = |v: (f64, f64)| if v.0.is_finite() { format!("{:.2} ± {:.2}", v.0, v.1) } else { "–".into() };
        let _ = writeln!(
            s,
            "| {} | {:.2} ± {:.2} | {:.2} ± {:.2} | {} | {}/{} | {} | {} | [{}] |",
            m.method,
            m.first500.0,
            m.first500.1,
            m.last500.0,
            m.last500.1,
            reach,
            m.reached_9,
            m.seeds,
            at_end(m.greedy_at_end),
            at_end(m.sampled_at_end),
            w.join(", ")
        );
    }
    let _ = writeln!(s, "\nThe acquired stack at the end of acquisition:\n");
    let _ = writeln!(s, "| task | greedy | sampled |\n|---|---|---|");
    for (t, g, sm) in acquired_summary(results) {
        let _ = writeln!(s, "| {t} | {:.2} ± {:.2} | {:.2} ± {:.2} |", g.0, g.1, sm.0, sm.1);
    }
    let _ = writeln!(
        s,
        "\nMean ± standard deviation over seeds; returns are scaled so that the best episode returns 10. \
         Greedy and sampled: {} evaluation episodes each per seed after training; w_hat: the task's \
         normalised weight vector, mean over seeds.",
        evaluate::EPISODES
    );
    s
}

/// Writes `returns.csv`, `weights.csv`, `summary.md`, `key3.png` and `weights.png` into `out`.
pub fn write_report(p: &Protocol, results: &[SeedResult], out: &Path, wall_secs: f64) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut returns = String::from("method,seed,phase,episode,return\n");
    let mut weights = String::from("method,seed,phase,episode,weights\n");
    for r in results {
        for (phase, eps, wh) in &r.acquisition {
            push_rows(&mut returns, &mut weights, "acquire", r.seed, phase, eps, wh);
        }
        for (kind, eps, wh) in &r.transfer {
            push_rows(&mut returns, &mut weights, kind.name(), r.seed, "key3", eps, wh);
        }
    }
    let paths = [out.join("returns.csv"), out.join("weights.csv"), out.join("summary.md")];
    write_atomic(&paths[0], returns.as_bytes())?;
    write_atomic(&paths[1], weights.as_bytes())?;
    write_atomic(&paths[2], summary_markdown(p, results, wall_secs).as_bytes())?;
    let curve = out.join("key3.png");
    write_png(&curve_chart(results), &curve, 900, 540)?;
    let mut files = vec![paths[0].clone(), paths[1].clone(), paths[2].clone(), curve];
    // Only the PRR methods have weight vectors: a run of baselines alone has no weights figure.
    let wchart = weights_chart(results);
    if !wchart.series.is_empty() {
        let wplot = out.join("weights.png");
        write_png(&wchart, &wplot, 900, 540)?;
        files.push(wplot);
    }
    Ok(files)
}

fn push_rows(
    returns: &mut String,
    weights: &mut String,
    method: &str,
    seed: u64,
    phase: &str,
    eps: &[Episode],
    wh: &WeightHistory,
) {
    for (i, e) in eps.iter().enumerate() {
        let _ = writeln!(returns, "{method},{seed},{phase},{},{}", i + 1, e.ret);
    }
    for (ep, w) in wh {
        let ws: Vec<String> = w.iter().map(|x| format!("{x:.5}")).collect();
        let _ = writeln!(weights, "{method},{seed},{phase},{ep},{}", ws.join(" "));
    }
}

/// The methods the results have, in their order (the seeds all ran the same ones).
fn methods_of(results: &[SeedResult]) -> Vec<Method> {
    results.first().map(|r| r.transfer.iter().map(|t| t.0).collect()).unwrap_or_default()
}

/// Key=3 learning curves: 100-episode moving mean per seed, then mean and spread over seeds.
fn curve_chart(results: &[SeedResult]) -> Chart {
    let series = methods_of(results)
        .iter()
        .map(|kind| {
            let curves: Vec<Vec<f64>> = results
                .iter()
                .filter_map(|r| r.transfer.iter().find(|t| t.0 == *kind))
                .map(|t| moving_mean(&t.1.iter().map(|e| e.ret).collect::<Vec<_>>(), 100))
                .collect();
            let len = curves.iter().map(Vec::len).min().unwrap_or(0);
            let stride = (len / 300).max(1);
            let (mut x, mut mean, mut spread) = (Vec::new(), Vec::new(), Vec::new());
            for i in (0..len).step_by(stride) {
                let col: Vec<f64> = curves.iter().map(|c| c[i]).collect();
                let (m, s) = mean_std(&col);
                x.push((i + 1) as f64);
                mean.push(m);
                spread.push(s);
            }
            Series { name: kind.name().to_string(), x, mean, spread: Some(spread) }
        })
        .collect();
    Chart {
        title: "FetchTheKey key=3 (mean ± std over seeds)".into(),
        x_label: "episode on key=3".into(),
        y_label: "100-episode moving mean return".into(),
        series,
        y_range: Some((0.0, 10.5)),
    }
}

/// The paper's figure 6: normalised weights over L1.1, L1.2 and weights-only key=3 training,
/// mean over seeds, on one episode axis.
fn weights_chart(results: &[SeedResult]) -> Chart {
    let module_names = ["w0 (L0)", "w1.1 (L1.1)", "w1.2 (L1.2)"];
    let mut series: Vec<Series> =
        module_names.iter().map(|n| Series { name: n.to_string(), x: vec![], mean: vec![], spread: None }).collect();
    let mut offset = 0.0;
    let segments: Vec<Vec<&WeightHistory>> = vec![
        results.iter().filter_map(|r| r.acquisition.get(1).map(|a| &a.2)).collect(),
        results.iter().filter_map(|r| r.acquisition.get(2).map(|a| &a.2)).collect(),
        results
            .iter()
            .filter_map(|r| {
                r.transfer.iter().find(|t| t.0 == Method::Transfer(TransferKind::WeightsOnly)).map(|t| &t.2)
            })
            .collect(),
    ];
    for seg in segments {
        let len = seg.iter().map(|h| h.len()).min().unwrap_or(0);
        let mut last_ep = 0.0;
        for i in 0..len {
            let ep = seg.iter().map(|h| h[i].0 as f64).sum::<f64>() / seg.len() as f64;
            for (k, s) in series.iter_mut().enumerate() {
                let vals: Vec<f64> = seg.iter().filter_map(|h| h[i].1.get(k).map(|x| *x as f64)).collect();
                if vals.len() == seg.len() {
                    s.x.push(offset + ep);
                    s.mean.push(mean_std(&vals).0);
                }
            }
            last_ep = ep;
        }
        offset += last_ep;
    }
    series.retain(|s| !s.x.is_empty());
    Chart {
        title: "Weights: L1.1, L1.2, then weights-only key=3".into(),
        x_label: "episode (phases in sequence)".into(),
        y_label: "normalised weight".into(),
        series,
        y_range: Some((0.0, 1.0)),
    }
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
        assert_eq!(a[0].at_end.len(), TransferKind::ALL.len());
        for (kind, e, w_hat) in &a[0].at_end {
            assert!((0.0..=10.0).contains(&e.greedy) && (0.0..=10.0).contains(&e.sampled), "{kind:?}: {e:?}");
            assert!((w_hat.iter().sum::<f32>() - 1.0).abs() < 1e-4, "{kind:?}: {w_hat:?}");
        }
        assert_eq!(
            a[0].at_end.iter().map(|t| t.2.len()).collect::<Vec<_>>(),
            [4, 3, 1, 1],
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
    }

    #[test]
    fn summary_figures_match_a_hand_computation() {
        let eps = |rets: &[f32]| rets.iter().map(|r| Episode { task: 0, ret: *r, length: 1 }).collect::<Vec<_>>();
        // 600 episodes: 0 for the first 100, then 9.5: the 100-episode mean reaches 9 at episode 195.
        let rets: Vec<f32> = (0..600).map(|i| if i < 100 { 0.0 } else { 9.5 }).collect();
        let r = SeedResult {
            seed: 0,
            stack: Stack::new(1, crate::space::ActionSpace::Discrete { n: 2 }),
            acquisition: vec![],
            transfer: vec![(Method::Transfer(TransferKind::Residual), eps(&rets), vec![])],
            acquired: vec![("key1".into(), Evaluation { greedy: 9.0, sampled: 7.0, episodes: 100 })],
            at_end: vec![(
                Method::Transfer(TransferKind::Residual),
                Evaluation { greedy: 8.5, sampled: 9.5, episodes: 100 },
                vec![0.5, 0.5],
            )],
            steps: 600,
        };
        let s = &summarise(std::slice::from_ref(&r))[0];
        assert!((s.first500.0 - (400.0 * 9.5 / 500.0)).abs() < 1e-9);
        assert!((s.last500.0 - 9.5).abs() < 1e-9);
        assert_eq!(s.reached_9, 1);
        // mean over (i-99..=i) >= 9 <=> (i - 99) * 0 + ... : count of 9.5s k with 9.5 k / 100 >= 9 -> k >= 95 -> i = 194 (1-based 195).
        assert_eq!(s.episodes_to_9.0, 195.0);
        assert_eq!((s.greedy_at_end.0, s.sampled_at_end.0, s.w_hat_at_end.clone()), (8.5, 9.5, vec![0.5, 0.5]));
        let r = SeedResult { seed: 1, ..r };
        assert_eq!(acquired_summary(&[r.clone(), r])[0], ("key1".into(), (9.0, 0.0), (7.0, 0.0)));
    }
}
