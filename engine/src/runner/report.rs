//! The experiment's report: per-method figures over seeds, the Markdown table, the CSVs and
//! the PNG curves.
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{Experiment, Protocol, SeedResult, WeightHistory, mean_std, moving_mean};
use crate::algo::TransferKind;
use crate::baselines::Method;
use crate::error::{Error, Result};
use crate::evaluate::Evaluation;
use crate::files::write_atomic;
use crate::plot::{Chart, Series, write_png};
use crate::ppo::Episode;

/// The figures of one method on task 3, over seeds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MethodSummary {
    /// Method name.
    pub method: String,
    /// Mean return over the first 500 episodes: (mean, std) over seeds.
    pub first500: (f64, f64),
    /// Mean return over the last 500 episodes: (mean, std) over seeds.
    pub last500: (f64, f64),
    /// Episodes until the 100-episode moving mean first reaches the experiment's
    /// [threshold](Experiment::threshold), over the seeds that reached it.
    pub episodes_to_threshold: (f64, f64),
    /// How many seeds reached the threshold.
    pub reached_threshold: usize,
    /// Greedy evaluation return at the end ([`Protocol::eval_episodes`]): (mean, std) over seeds.
    pub greedy_at_end: (f64, f64),
    /// Sampled evaluation return at the end: (mean, std) over seeds.
    pub sampled_at_end: (f64, f64),
    /// The final normalised weight vector of task 3, mean over seeds.
    pub w_hat_at_end: Vec<f64>,
    /// Number of seeds.
    pub seeds: usize,
}

/// Per-method summary of the task-3 phase; `threshold` as [`Experiment::threshold`].
pub fn summarise(results: &[SeedResult], threshold: f64) -> Vec<MethodSummary> {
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
                        .find(|(_, m)| **m >= threshold)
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
                episodes_to_threshold: mean_std(&reach),
                reached_threshold: reach.len(),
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

/// The first line of the report: the experiment, its budgets and its cost.
fn heading(p: &Protocol, results: &[SeedResult], wall_secs: f64) -> String {
    let steps: u64 = results.iter().map(|r| r.steps).sum();
    let pairs = |m: &BTreeMap<String, String>| m.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>().join(" ");
    let task = p.task(3).name;
    let what = match p.experiment {
        Experiment::FetchTheKey if p.methods.is_empty() => {
            format!("FetchTheKey key=1 and key=2 (layout={})", p.layout.name())
        }
        Experiment::FetchTheKey => format!("FetchTheKey key=3 (layout={})", p.layout.name()),
        Experiment::SwimmerGather => {
            let old = &p.acquisition_params;
            let old = if old.is_empty() { String::new() } else { format!("; tasks 1 and 2 also {}", pairs(old)) };
            format!("SwimmerGather {task} ({}{old})", pairs(&p.env_params))
        }
    };
    let transfer = if p.methods.is_empty() {
        " episodes; the acquisition alone".to_string()
    } else {
        let task = if p.experiment == Experiment::FetchTheKey { "key=3".to_string() } else { task };
        format!(", {task} {} episodes", p.transfer_episodes)
    };
    format!(
        "{what}, {} seeds, budgets x{} (L0 {}, L1.1 {}, L1.2 {}{transfer}); {steps} environment steps in {wall_secs:.0} s.\n",
        p.seeds, p.scale, p.l0_episodes, p.l11_episodes, p.l12_episodes,
    )
}

/// The summary as a Markdown table.
pub fn summary_markdown(p: &Protocol, results: &[SeedResult], wall_secs: f64) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{}", heading(p, results, wall_secs));
    let t = p.experiment.threshold();
    let methods = summarise(results, t);
    if methods.is_empty() {
        return acquired_markdown(p, results, s);
    }
    let _ = writeln!(
        s,
        "| method | first 500 episodes | last 500 episodes | episodes to moving mean {t} | seeds reaching {t} | greedy at the end | sampled at the end | w_hat at the end |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
    for m in methods {
        let reach = if m.reached_threshold == 0 {
            "never".to_string()
        } else {
            format!("{:.0} ± {:.0}", m.episodes_to_threshold.0, m.episodes_to_threshold.1)
        };
        // The baselines have no weight vector (and, run before their evaluation existed, no
        // evaluation either): their columns say so.
        let w: Vec<String> = m.w_hat_at_end.iter().map(|x| format!("{x:.2}")).collect();
        let w = if w.is_empty() { "–".to_string() } else { format!("[{}]", w.join(", ")) };
        let at_end = |v: (f64, f64)| if v.0.is_finite() { format!("{:.2} ± {:.2}", v.0, v.1) } else { "–".into() };
        let _ = writeln!(
            s,
            "| {} | {:.2} ± {:.2} | {:.2} ± {:.2} | {} | {}/{} | {} | {} | {} |",
            m.method,
            m.first500.0,
            m.first500.1,
            m.last500.0,
            m.last500.1,
            reach,
            m.reached_threshold,
            m.seeds,
            at_end(m.greedy_at_end),
            at_end(m.sampled_at_end),
            w
        );
    }
    acquired_markdown(p, results, s)
}

/// The acquired stack's tables and the closing notes, after the methods' table in `s`.
fn acquired_markdown(p: &Protocol, results: &[SeedResult], mut s: String) -> String {
    let _ = writeln!(s, "\nThe acquired stack at the end of acquisition:\n");
    let _ = writeln!(s, "| task | greedy | sampled |\n|---|---|---|");
    for (t, g, sm) in acquired_summary(results) {
        let _ = writeln!(s, "| {t} | {:.2} ± {:.2} | {:.2} ± {:.2} |", g.0, g.1, sm.0, sm.1);
    }
    acquired_per_seed(&mut s, results);
    seconds_markdown(&mut s, results);
    let returns = match p.experiment {
        Experiment::FetchTheKey => "returns are scaled so that the best episode returns 10",
        Experiment::SwimmerGather => "returns are +1 per green ball and -1 per red one caught",
    };
    let _ = writeln!(
        s,
        "\nMean ± standard deviation over seeds; {returns}. \
         Greedy and sampled: {} evaluation episodes each per seed after training; w_hat: the task's \
         normalised weight vector, mean over seeds.",
        p.eval_episodes
    );
    s
}

/// The acquired stack's evaluation seed by seed (greedy / sampled per task), when there is one.
fn acquired_per_seed(s: &mut String, results: &[SeedResult]) {
    let Some(first) = results.first().filter(|r| !r.acquired.is_empty()) else { return };
    let tasks: Vec<&str> = first.acquired.iter().map(|a| a.0.as_str()).collect();
    let _ = writeln!(s, "\nBy seed, greedy / sampled:\n\n| seed | {} |", tasks.join(" | "));
    let _ = writeln!(s, "|---|{}", "---|".repeat(tasks.len()));
    for r in results {
        let cells: Vec<String> =
            r.acquired.iter().map(|(_, e)| format!("{:.2} / {:.2}", e.greedy, e.sampled)).collect();
        let _ = writeln!(s, "| {} | {} |", r.seed, cells.join(" | "));
    }
}

/// Where the time went: each part's wall seconds per seed on its worker, mean ± std over seeds
/// and the total over seeds.
fn seconds_markdown(s: &mut String, results: &[SeedResult]) {
    let Some(first) = results.first().filter(|r| !r.seconds.is_empty()) else { return };
    let _ = writeln!(s, "\nWall seconds per seed (on its worker; the seeds share the cores):\n");
    let _ = writeln!(s, "| part | per seed | over all seeds |\n|---|---|---|");
    for (i, (name, _)) in first.seconds.iter().enumerate() {
        let xs: Vec<f64> = results.iter().filter_map(|r| r.seconds.get(i).map(|t| t.1)).collect();
        let (m, sd) = mean_std(&xs);
        let _ = writeln!(s, "| {name} | {m:.0} ± {sd:.0} | {:.0} |", xs.iter().sum::<f64>());
    }
}

/// Writes `returns.csv`, `weights.csv`, `summary.md`, the task-3 curves (`key3.png` on
/// FetchTheKey, `g18-r5.png` on SwimmerGather; none without a method) and `weights.png` into
/// `out`.
pub fn write_report(p: &Protocol, results: &[SeedResult], out: &Path, wall_secs: f64) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let task = p.task(3).name;
    let mut returns = String::from("method,seed,phase,episode,return\n");
    let mut weights = String::from("method,seed,phase,episode,weights\n");
    for r in results {
        for (phase, eps, wh) in &r.acquisition {
            push_rows(&mut returns, &mut weights, "acquire", r.seed, phase, eps, wh);
        }
        for (kind, eps, wh) in &r.transfer {
            push_rows(&mut returns, &mut weights, kind.name(), r.seed, &task, eps, wh);
        }
    }
    let paths = [out.join("returns.csv"), out.join("weights.csv"), out.join("summary.md")];
    write_atomic(&paths[0], returns.as_bytes())?;
    write_atomic(&paths[1], weights.as_bytes())?;
    write_atomic(&paths[2], summary_markdown(p, results, wall_secs).as_bytes())?;
    let mut files = paths.to_vec();
    // A run of the acquisition alone (`--methods none`) has no task-3 curve.
    if !methods_of(results).is_empty() {
        let curve = out.join(format!("{task}.png"));
        write_png(&curve_chart(p, results), &curve, 900, 540)?;
        files.push(curve);
    }
    // Only the PRR methods have weight vectors: a run of baselines alone has no weights figure.
    let wchart = weights_chart(&task, results);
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

/// Task-3 learning curves: 100-episode moving mean per seed, then mean and spread over seeds.
fn curve_chart(p: &Protocol, results: &[SeedResult]) -> Chart {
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
    let (title, x_label, y_range) = match p.experiment {
        Experiment::FetchTheKey => ("FetchTheKey key=3".to_string(), "episode on key=3".to_string(), Some((0.0, 10.5))),
        // Returns run from -5 to 18 (the balls); the plot's own range shows the small ones.
        Experiment::SwimmerGather => {
            let task = p.task(3).name;
            (format!("SwimmerGather {task}"), format!("episode on {task}"), None)
        }
    };
    Chart {
        title: format!("{title} (mean ± std over seeds)"),
        x_label,
        y_label: "100-episode moving mean return".into(),
        series,
        y_range,
    }
}

/// The paper's figure 6 (and 8): normalised weights over L1.1, L1.2 and weights-only training on
/// task 3 (`task`), mean over seeds, on one episode axis.
fn weights_chart(task: &str, results: &[SeedResult]) -> Chart {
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
        title: format!("Weights: L1.1, L1.2, then weights-only {task}"),
        x_label: "episode (phases in sequence)".into(),
        y_label: "normalised weight".into(),
        series,
        y_range: Some((0.0, 1.0)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_heading_names_the_parameters_of_every_task_and_of_the_old_ones() {
        let mut p = Protocol::swimmer_gather(3, 0.05).unwrap();
        p.env_params.insert("max_steps".into(), "500".into());
        let plain = heading(&p, &[], 10.0);
        assert!(
            plain.starts_with("SwimmerGather g18-r5 (max_steps=500 torque_scale=50), 3 seeds, budgets x0.05"),
            "{plain}"
        );
        p.acquisition_params.insert("inner_reward".into(), "1".into());
        let shaped = heading(&p, &[], 10.0);
        assert!(
            shaped.starts_with(
                "SwimmerGather g18-r5 (max_steps=500 torque_scale=50; tasks 1 and 2 also inner_reward=1), 3 seeds"
            ),
            "{shaped}"
        );
    }
}
