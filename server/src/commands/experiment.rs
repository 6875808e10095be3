//! `prrd experiment fetch-the-key` and `prrd experiment swimmer-gather`: the paper's section 4.1
//! and 4.2 protocols over seeds, their reports, and optionally one seed's stack saved as a model.
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use prr_engine::algo::TransferKind;
use prr_engine::artifact::{self, Model, Provenance};
use prr_engine::baselines::Method;
use prr_engine::env::fetch_the_key::Layout;
use prr_engine::runner::{self, Experiment, Protocol, SeedResult};

/// Arguments of `prrd experiment`.
#[derive(Debug, Args)]
pub struct ExperimentArgs {
    /// The experiment: `fetch-the-key` (section 4.1) or `swimmer-gather` (section 4.2).
    pub name: String,
    /// Number of seeds (0..seeds).
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Multiplies every episode budget (1.0 = the paper's; 0.05 for a smoke run).
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Output folder for CSVs, plots and the summary (default: runs/<experiment>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also save one seed's stack (`--save-seed`) as a model under this models folder: on
    /// FetchTheKey the acquired stack (tasks key1, key2); on SwimmerGather PRR's stack after the
    /// residual transfer (tasks g22-r0, g20-r3, g18-r5).
    #[arg(long)]
    pub save_model: Option<PathBuf>,
    /// The seed whose stack `--save-model` saves, one of 0..seeds.
    #[arg(long, default_value_t = 0)]
    pub save_seed: u64,
    /// Version number for `--save-model`.
    #[arg(long, default_value_t = 1)]
    pub model_version: u32,
    /// The FetchTheKey map of every task: `grid` (the paper's Figure 3) or `row` (all rooms in
    /// one row, the map of models/fetch-the-key/1).
    #[arg(long, default_value = "grid")]
    pub layout: String,
    /// An environment parameter of every task, NAME=VALUE, repeatable: e.g. `max_steps=1000` for
    /// shorter SwimmerGather episodes, `torque_scale=50` for actions in units of 50 torque.
    #[arg(long = "param", value_name = "NAME=VALUE")]
    pub params: Vec<String>,
    /// An environment parameter of tasks 1 and 2 only (the acquisition's and the baselines'
    /// meta-training; task 3 keeps `--param`'s), NAME=VALUE, repeatable: e.g. `inner_reward=1`
    /// to reward SwimmerGather's old tasks for swimming too. Not in the paper's protocols.
    #[arg(long = "acquisition-param", value_name = "NAME=VALUE")]
    pub acquisition_params: Vec<String>,
    /// Greedy and sampled evaluation episodes of each task at the end (default: 100 on
    /// FetchTheKey, 10 on SwimmerGather).
    #[arg(long)]
    pub eval_episodes: Option<u64>,
    /// Worker threads (default: the number of cores).
    #[arg(long)]
    pub workers: Option<usize>,
    /// The methods to run on task 3, comma-separated, in report order: prr, prr-weights-only,
    /// prr-l0-only, ppo-scratch, mlsh, maml, maesn, `all` (SwimmerGather: MAML and MAESN have
    /// discrete actions only, so `all` is its four PRR and PPO methods and MLSH), or `none` (the
    /// acquisition alone, with its stack's evaluation).
    #[arg(long, default_value = "all")]
    pub methods: String,
    /// PPO hyperparameter overrides as JSON, e.g. '{"weight_lr_scale": 10}' (names as in PpoConfig).
    #[arg(long, value_name = "JSON")]
    pub ppo: Option<String>,
    /// MLSH hyperparameter overrides as JSON, e.g. '{"normalize_observations": true}' (names as
    /// in MlshConfig).
    #[arg(long, value_name = "JSON")]
    pub mlsh: Option<String>,
}

/// `prrd experiment NAME`.
pub fn run(a: ExperimentArgs) -> anyhow::Result<i32> {
    let p = protocol(&a)?;
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from("runs").join(p.experiment.name()));
    let total = p.seeds * p.episodes_per_seed();
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} episodes, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    eprintln!(
        "{}: {} seeds x {} episodes on {} workers -> {}",
        p.experiment.name(),
        p.seeds,
        p.episodes_per_seed(),
        p.workers,
        out.display()
    );
    let t0 = Instant::now();
    // The bar draws only on a terminal; elsewhere (a log file, `nohup`) a line every 5%.
    let plain = !std::io::IsTerminal::is_terminal(&std::io::stderr());
    let printed = AtomicU64::new(0);
    let tick = |n: u64| {
        bar.inc(n);
        if plain {
            // The bar keeps the count whether it draws or not.
            let d = bar.position();
            let step = d.min(total) * 20 / total.max(1);
            if step > printed.fetch_max(step, Ordering::Relaxed) {
                eprintln!("{d}/{total} episodes ({}%) in {:.0} s", step * 5, t0.elapsed().as_secs_f64());
            }
        }
    };
    let results = runner::run_all(&p, &tick)?;
    bar.finish();
    let wall = t0.elapsed().as_secs_f64();
    let files = runner::write_report(&p, &results, &out, wall)?;
    println!("{}", runner::summary_markdown(&p, &results, wall));
    for f in files {
        println!("wrote {}", f.display());
    }
    if let (Some(root), Some(saved)) = (&a.save_model, results.iter().find(|r| r.seed == a.save_seed)) {
        let dir = artifact::save(&model(&a, &p, saved)?, root)?;
        println!("saved model {}", dir.display());
    }
    Ok(0)
}

/// The protocol the arguments ask for, checked.
fn protocol(a: &ExperimentArgs) -> anyhow::Result<Protocol> {
    let experiment = Experiment::parse(&a.name)?;
    let mut p = Protocol::for_experiment(experiment, a.seeds, a.scale)?;
    if a.methods != "all" || experiment == Experiment::FetchTheKey {
        p.methods = Method::parse_list(&a.methods).context("--methods")?;
    }
    if a.save_seed >= p.seeds {
        bail!("--save-seed {}: not one of the seeds 0..{} that run", a.save_seed, p.seeds);
    }
    if a.save_model.is_some() && !p.acquires() {
        bail!("--save-model: no method of --methods reuses the acquired stack, so none is acquired");
    }
    if a.save_model.is_some()
        && experiment == Experiment::SwimmerGather
        && !p.methods.contains(&Method::Transfer(TransferKind::Residual))
    {
        bail!("--save-model: the SwimmerGather model is PRR's stack after the residual transfer; add prr to --methods");
    }
    p.layout = Layout::parse(&a.layout).context("--layout")?;
    for (flag, list, into) in [
        ("--param", &a.params, &mut p.env_params),
        ("--acquisition-param", &a.acquisition_params, &mut p.acquisition_params),
    ] {
        into.extend(prr_types::params::name_values(flag, list)?);
    }
    if let Some(n) = a.eval_episodes {
        p.eval_episodes = n;
    }
    if let Some(w) = a.workers {
        p.workers = w.max(1);
    }
    if let Some(json) = &a.ppo {
        p.ppo = overridden(&p.ppo, json, "--ppo")?;
        p.ppo.validate()?;
    }
    if let Some(json) = &a.mlsh {
        p.baselines.mlsh = overridden(&p.baselines.mlsh, json, "--mlsh")?;
    }
    p.check()?;
    Ok(p)
}

/// `base` with the fields of the JSON object `json` replaced; a field that is neither in `base`'s
/// JSON nor in the result's (a name serde would ignore) is refused, naming `flag` and the field.
fn overridden<T: serde::Serialize + serde::de::DeserializeOwned>(
    base: &T,
    json: &str,
    flag: &str,
) -> anyhow::Result<T> {
    let before = serde_json::to_value(base)?;
    let mut v = before.clone();
    let overrides: serde_json::Value = serde_json::from_str(json).with_context(|| format!("{flag}: not JSON"))?;
    let (Some(fields), Some(over)) = (v.as_object_mut(), overrides.as_object()) else {
        bail!("{flag}: expected a JSON object");
    };
    for (k, x) in over {
        fields.insert(k.clone(), x.clone());
    }
    let merged: T = serde_json::from_value(v).with_context(|| flag.to_string())?;
    let after = serde_json::to_value(&merged)?;
    let known = |k: &str| before.get(k).is_some() || after.get(k).is_some();
    if let Some((k, _)) = over.iter().find(|(k, x)| !x.is_null() && !known(k)) {
        bail!("{flag}: unknown field `{k}`");
    }
    Ok(merged)
}

/// Seed 0's model: the acquired stack (FetchTheKey) or PRR's after the residual (SwimmerGather).
fn model(a: &ExperimentArgs, p: &Protocol, first: &SeedResult) -> anyhow::Result<Model> {
    let (stack, mut tasks, mut episodes) = (
        first.stack.clone(),
        vec![p.task(1), p.task(2)],
        vec![("L0", p.l0_episodes), ("L1.1", p.l11_episodes), ("L1.2", p.l12_episodes)],
    );
    let mut evaluations: Vec<(String, f64, f64)> =
        first.acquired.iter().map(|(t, e)| (t.clone(), e.greedy, e.sampled)).collect();
    let stack = match (p.experiment, &first.residual) {
        (Experiment::FetchTheKey, _) => stack,
        (Experiment::SwimmerGather, Some(residual)) => {
            let t3 = p.task(3);
            let prr = Method::Transfer(TransferKind::Residual);
            if let Some((_, e, _)) = first.at_end.iter().find(|t| t.0 == prr) {
                evaluations.push((t3.name.clone(), e.greedy, e.sampled));
            }
            tasks.push(t3);
            episodes.push(("L1.3", p.transfer_episodes));
            residual.clone()
        }
        (Experiment::SwimmerGather, None) => bail!("--save-model: seed {} has no PRR stack", first.seed),
    };
    let params: Vec<String> = (a.params.iter().map(|kv| format!(" --param {kv}")))
        .chain(a.acquisition_params.iter().map(|kv| format!(" --acquisition-param {kv}")))
        .collect();
    // The flags that change what is saved, so that the command reproduces the model.
    let mut flags = if p.experiment == Experiment::FetchTheKey {
        format!(" --layout {}", p.layout.name())
    } else {
        params.concat()
    };
    if a.methods.trim() != "all" {
        flags += &format!(" --methods {}", a.methods.trim());
    }
    if let Some(json) = &a.ppo {
        flags += &format!(" --ppo '{json}'");
    }
    if let Some(json) = &a.mlsh {
        flags += &format!(" --mlsh '{json}'");
    }
    flags += &format!(" --save-seed {}", first.seed);
    let notes = format!(
        "prrd experiment {} --seeds {} --scale {}{flags}: seed {}, acquisition by Algorithm 2 (masks m0=[1,1], m11=[1,0], m12=[0,1]){}; at the end {}",
        p.experiment.name(),
        a.seeds,
        a.scale,
        first.seed,
        if tasks.len() == 3 { ", then the residual L1.3 (mask [0,0,1]) on the third task" } else { "" },
        evaluations.iter().map(|(t, g, s)| format!("{t} greedy {g:.2} sampled {s:.2}")).collect::<Vec<_>>().join(", ")
    );
    tasks.truncate(stack.tasks.len());
    Ok(Model {
        name: p.experiment.name().into(),
        version: a.model_version,
        stack,
        provenance: Provenance {
            environments: tasks.into_iter().map(|t| (t.name, t.env)).collect(),
            episodes: episodes.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
            seeds: vec![first.seed],
            hyperparameters: serde_json::to_value(&p.ppo)?,
            git_revision: artifact::git_revision(),
            created_unix: std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()),
            notes,
        },
    })
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: ExperimentArgs,
    }

    fn parse(flags: &[&str]) -> ExperimentArgs {
        Cli::try_parse_from([&["prrd-experiment", "swimmer-gather"][..], flags].concat()).unwrap().args
    }

    #[test]
    fn acquisition_params_reach_tasks_1_and_2_only_and_bad_ones_are_named() {
        let a = parse(&["--param", "max_steps=500", "--acquisition-param", "inner_reward=1"]);
        let p = protocol(&a).unwrap();
        let inner: Vec<Option<String>> = (1..=3).map(|i| p.task(i).env.params.get("inner_reward").cloned()).collect();
        assert_eq!(inner, [Some("1".to_string()), Some("1".to_string()), None]);
        assert!((1..=3).all(|i| p.task(i).env.params["max_steps"] == "500"));
        assert!((1..=3).all(|i| p.task(i).env.params["torque_scale"] == "50"), "the experiment's default");
        let err = protocol(&parse(&["--acquisition-param", "inner_reward"])).unwrap_err().to_string();
        assert!(err.contains("--acquisition-param `inner_reward`: expected NAME=VALUE"), "{err}");
        let err = format!("{:#}", protocol(&parse(&["--acquisition-param", "inner_reward=-2"])).unwrap_err());
        assert!(err.contains("inner_reward"), "{err}");
    }

    #[test]
    fn mlsh_and_ppo_overrides_change_their_fields_and_refuse_unknown_ones() {
        let p = protocol(&parse(&[])).unwrap();
        assert!(!p.baselines.mlsh.normalize_observations);
        let p = protocol(&parse(&["--mlsh", r#"{"normalize_observations": true, "subs": 6}"#])).unwrap();
        assert!(p.baselines.mlsh.normalize_observations);
        assert_eq!(p.baselines.mlsh.subs, 6);
        let p = protocol(&parse(&["--ppo", r#"{"scale_rewards": false}"#])).unwrap();
        assert_eq!(p.ppo.scale_rewards, Some(false), "an optional field unset in the defaults");
        for (flag, json, want) in [
            ("--mlsh", r#"{"normalise_observations": true}"#, "--mlsh: unknown field `normalise_observations`"),
            ("--ppo", r#"{"epoch": 3}"#, "unknown field `epoch`"),
            ("--mlsh", "[1]", "--mlsh: expected a JSON object"),
            ("--mlsh", "{", "--mlsh: not JSON"),
        ] {
            let err = format!("{:#}", protocol(&parse(&[flag, json])).unwrap_err());
            assert!(err.contains(want), "{flag} {json}: {err}");
        }
    }
}
