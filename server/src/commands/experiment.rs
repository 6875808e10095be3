//! `prrd experiment fetch-the-key`: the paper's section 4.1 protocol over seeds, its report,
//! and optionally seed 0's acquired stack saved as a model.
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use prr_engine::artifact::{self, Model, Provenance};
use prr_engine::baselines::Method;
use prr_engine::env::fetch_the_key::Layout;
use prr_engine::runner::{self, Protocol};

/// Arguments of `prrd experiment`.
#[derive(Debug, Args)]
pub struct ExperimentArgs {
    /// The experiment: `fetch-the-key`.
    pub name: String,
    /// Number of seeds (0..seeds).
    #[arg(long, default_value_t = 10)]
    pub seeds: u64,
    /// Multiplies every episode budget (1.0 = the paper's; 0.05 for a smoke run).
    #[arg(long, default_value_t = 1.0)]
    pub scale: f64,
    /// Output folder for CSVs, plots and the summary.
    #[arg(long, default_value = "runs/fetch-the-key")]
    pub out: PathBuf,
    /// Also save seed 0's acquired stack (tasks key1, key2) as a model under this models folder.
    #[arg(long)]
    pub save_model: Option<PathBuf>,
    /// Version number for `--save-model`.
    #[arg(long, default_value_t = 1)]
    pub model_version: u32,
    /// The FetchTheKey map of every task: `grid` (the paper's Figure 3) or `row` (all rooms in
    /// one row, the map of models/fetch-the-key/1).
    #[arg(long, default_value = "grid")]
    pub layout: String,
    /// Worker threads (default: the number of cores).
    #[arg(long)]
    pub workers: Option<usize>,
    /// The methods to run on key=3, comma-separated, in report order: prr, prr-weights-only,
    /// prr-l0-only, ppo-scratch, mlsh, maml, maesn, or `all`.
    #[arg(long, default_value = "all")]
    pub methods: String,
    /// PPO hyperparameter overrides as JSON, e.g. '{"weight_lr_scale": 10}' (names as in PpoConfig).
    #[arg(long, value_name = "JSON")]
    pub ppo: Option<String>,
}

/// `prrd experiment fetch-the-key`.
pub fn run(a: ExperimentArgs) -> anyhow::Result<i32> {
    if a.name != "fetch-the-key" {
        bail!("unknown experiment `{}`; known: fetch-the-key", a.name);
    }
    let mut p = Protocol::paper(a.seeds, a.scale)?;
    p.methods = Method::parse_list(&a.methods).context("--methods")?;
    if a.save_model.is_some() && !p.acquires() {
        bail!("--save-model: no method of --methods reuses the acquired stack, so none is acquired");
    }
    p.layout = Layout::parse(&a.layout).context("--layout")?;
    if let Some(w) = a.workers {
        p.workers = w.max(1);
    }
    if let Some(json) = &a.ppo {
        let mut v = serde_json::to_value(&p.ppo)?;
        let overrides: serde_json::Value = serde_json::from_str(json).context("--ppo: not JSON")?;
        let (Some(base), Some(over)) = (v.as_object_mut(), overrides.as_object()) else {
            bail!("--ppo: expected a JSON object");
        };
        for (k, x) in over {
            base.insert(k.clone(), x.clone());
        }
        p.ppo = serde_json::from_value(v).context("--ppo")?;
        p.ppo.validate()?;
    }
    let total = p.seeds * p.episodes_per_seed();
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} episodes, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    eprintln!(
        "FetchTheKey: {} seeds x {} episodes on {} workers -> {}",
        p.seeds,
        p.episodes_per_seed(),
        p.workers,
        a.out.display()
    );
    let t0 = Instant::now();
    let results = runner::run_all(&p, &|n| bar.inc(n))?;
    bar.finish();
    let wall = t0.elapsed().as_secs_f64();
    let files = runner::write_report(&p, &results, &a.out, wall)?;
    println!("{}", runner::summary_markdown(&p, &results, wall));
    for f in files {
        println!("wrote {}", f.display());
    }
    if let (Some(root), Some(first)) = (a.save_model, results.first()) {
        let model = Model {
            name: "fetch-the-key".into(),
            version: a.model_version,
            stack: first.stack.clone(),
            provenance: Provenance {
                environments: runner::acquisition_phases(&p)
                    .iter()
                    .flat_map(|ph| ph.tasks.iter().map(|t| (t.name.clone(), t.env.clone())))
                    .collect(),
                episodes: [("L0", p.l0_episodes), ("L1.1", p.l11_episodes), ("L1.2", p.l12_episodes)]
                    .into_iter()
                    .map(|(k, v)| (k.to_string(), v))
                    .collect(),
                seeds: vec![first.seed],
                hyperparameters: serde_json::to_value(&p.ppo)?,
                git_revision: artifact::git_revision(),
                created_unix: std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.as_secs()),
                notes: format!(
                    "prrd experiment fetch-the-key --seeds {} --scale {} --layout {}: acquisition of seed {} (Algorithm 2, masks m0=[1,1], m11=[1,0], m12=[0,1]); at the end {}",
                    a.seeds,
                    a.scale,
                    p.layout.name(),
                    first.seed,
                    first
                        .acquired
                        .iter()
                        .map(|(t, e)| format!("{t} greedy {:.2} sampled {:.2}", e.greedy, e.sampled))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            },
        };
        let dir = artifact::save(&model, &root)?;
        println!("saved model {}", dir.display());
    }
    Ok(0)
}
