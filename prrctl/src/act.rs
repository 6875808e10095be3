//! `prrctl act`.
use std::io::Write;
use std::path::PathBuf;

use clap::Args;
use prr_proto::v1 as pb;

use crate::{Remote, json, parse_numbers, read_observations, status_error};

/// The served policy a call asks: `--model`, `--version`, `--task` (also `prrd eval`'s).
#[derive(Debug, Clone, Args)]
pub struct PolicyTarget {
    /// The model's name.
    #[arg(long)]
    pub model: String,
    /// The model version; 0 means latest.
    #[arg(long, default_value_t = 0)]
    pub version: u32,
    /// The task to act for.
    #[arg(long)]
    pub task: String,
}

/// Options of `prrctl act`.
#[derive(Debug, Args)]
pub struct ActArgs {
    /// The policy to ask.
    #[command(flatten)]
    pub target: PolicyTarget,
    /// The observation: numbers separated by commas (e.g. `0.1,0.2,...`).
    #[arg(long, allow_hyphen_values = true, conflicts_with = "obs_file", required_unless_present = "obs_file")]
    pub obs: Option<String>,
    /// A file (or `-` for stdin) with one observation per line; several lines make one
    /// GetActions call.
    #[arg(long)]
    pub obs_file: Option<PathBuf>,
    /// The most likely action instead of a sample.
    #[arg(long)]
    pub greedy: bool,
    /// Seeds the sampler (same seed, same action).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Also prints the distribution (logits, or mean and log-std).
    #[arg(long)]
    pub distribution: bool,
}

/// Runs `act`.
pub async fn run(remote: &Remote, as_json: bool, a: ActArgs, out: &mut dyn Write) -> anyhow::Result<i32> {
    let rows = match (&a.obs, &a.obs_file) {
        (Some(s), _) => vec![parse_numbers(s)?],
        (None, Some(f)) => read_observations(f)?,
        (None, None) => anyhow::bail!("give --obs or --obs-file"),
    };
    let client = prr_client::Policy::new(remote.connect().await?);
    if rows.len() == 1 {
        let request = pb::GetActionRequest {
            model: a.target.model,
            version: a.target.version,
            task: a.target.task,
            observation: rows.into_iter().next().unwrap_or_default(),
            greedy: a.greedy,
            seed: a.seed,
            include_distribution: a.distribution,
        };
        let r = client.get_action(request).await.map_err(|s| status_error("GetAction", s))?;
        if as_json {
            let mut v = serde_json::json!({
                "action": json::action(&r.action), "log_prob": r.log_prob, "version": r.version, "weights": r.weights,
            });
            if let Some(d) = &r.distribution {
                v["distribution"] = json::distribution(d)?;
            }
            writeln!(out, "{v}")?;
        } else {
            writeln!(
                out,
                "action {}  log_prob {:.6}  version {}  weights {:?}",
                json::action_text(&r.action),
                r.log_prob,
                r.version,
                r.weights
            )?;
            if let Some(d) = &r.distribution {
                writeln!(out, "distribution {}", json::distribution(d)?)?;
            }
        }
        return Ok(0);
    }
    let request = pb::GetActionsRequest {
        model: a.target.model,
        version: a.target.version,
        task: a.target.task,
        observations: rows.concat(),
        greedy: a.greedy,
        seed: a.seed,
        include_distribution: a.distribution,
    };
    let r = client.get_actions(request).await.map_err(|s| status_error("GetActions", s))?;
    if as_json {
        let v = serde_json::json!({
            "actions": r.actions.iter().map(|x| json::action(&Some(x.clone()))).collect::<Vec<_>>(),
            "log_probs": r.log_probs, "version": r.version, "weights": r.weights,
            "distributions": r.distributions.iter().map(json::distribution).collect::<anyhow::Result<Vec<_>>>()?,
        });
        writeln!(out, "{v}")?;
    } else {
        writeln!(out, "version {}  weights {:?}", r.version, r.weights)?;
        for (i, (x, lp)) in r.actions.iter().zip(&r.log_probs).enumerate() {
            writeln!(out, "{i:>5}  action {}  log_prob {lp:.6}", json::action_text(&Some(x.clone())))?;
        }
    }
    Ok(0)
}
