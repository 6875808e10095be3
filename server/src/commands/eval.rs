//! `prrd eval`: plays episodes with a served task's actions (GetAction through `prr_client`,
//! the client prrctl is built on) or in-process with the engine's forward pass, and prints the
//! mean return.
use std::path::PathBuf;

use anyhow::bail;
use clap::Args;

use prr_client::{BearerToken, Remote, status_error};
use prr_engine::rng::SubRun;
use prr_engine::space::Action;
use prr_engine::{artifact, evaluate, runner};
use prr_proto::v1 as pb;
use prr_proto::v1::policy_client::PolicyClient;

use super::env_spec;

/// Arguments of `prrd eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The daemon's address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub addr: String,
    /// The served model's name (with `--dir`: optional, and if given, the folder's model's).
    #[arg(long, required_unless_present = "dir")]
    pub model: Option<String>,
    /// The served model's version; 0 means latest.
    #[arg(long, default_value_t = 0)]
    pub version: u32,
    /// The task to act for.
    #[arg(long)]
    pub task: String,
    /// The environment.
    #[arg(long, default_value = "fetch-the-key")]
    pub env: String,
    /// Environment parameters, `name=value`; repeatable.
    #[arg(long = "param", value_name = "NAME=VALUE")]
    pub params: Vec<String>,
    /// Episodes to play.
    #[arg(long, default_value_t = 100)]
    pub episodes: u64,
    /// Seed of the environments' resets (and of sampled actions).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Samples actions instead of taking the most likely one.
    #[arg(long)]
    pub sample: bool,
    /// Evaluates this model folder (`<models>/<name>/<version>`) in-process with the engine's
    /// plain-Rust forward pass instead of asking a daemon.
    #[arg(long, value_name = "DIR")]
    pub dir: Option<PathBuf>,
    /// Bearer token, if the daemon's Policy service needs one.
    #[arg(long, env = "PRRD_EVAL_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
}

/// `prrd eval`.
pub fn run(a: EvalArgs) -> anyhow::Result<i32> {
    let spec = env_spec(&a.env, &a.params)?;
    anyhow::ensure!(a.episodes >= 1, "--episodes must be at least 1");
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let (returns, source) = match &a.dir {
        // In-process, with the engine's plain-Rust forward pass.
        Some(dir) => {
            let model = artifact::load(dir)?;
            if let Some(name) = a.model.as_ref().filter(|n| **n != model.name) {
                bail!("--model {name}: {} holds model `{}`", dir.display(), model.name);
            }
            let returns = evaluate::returns(&model.stack, &a.task, &spec, a.episodes, a.seed, !a.sample)?;
            (returns, format!("{} (in-process)", dir.display()))
        }
        // Served: one GetAction per step, through prrctl's client.
        None => {
            let Some(name) = &a.model else { bail!("--model is needed to ask a daemon (or give --dir)") };
            let token = a.token.as_deref().map_or_else(|| Ok(BearerToken::none()), BearerToken::new)?;
            let addr = if a.addr.contains("://") { a.addr.clone() } else { format!("http://{}", a.addr) };
            let remote = Remote::with(&addr, None, token)?;
            let mut policy = PolicyClient::new(runtime.block_on(remote.connect())?);
            let mut version = 0;
            let returns = evaluate::play(&spec, a.episodes, a.seed, |obs: &[f32], episode, step| {
                // A distinct seed per step: one seed for every step would draw the same number.
                let step_seed = SubRun::EvaluationStep { episode, step }.seed(a.seed);
                let request = pb::GetActionRequest {
                    model: name.clone(),
                    version: a.version,
                    task: a.task.clone(),
                    observation: obs.to_vec(),
                    greedy: !a.sample,
                    seed: a.sample.then_some(step_seed),
                    include_distribution: false,
                };
                let r = runtime
                    .block_on(policy.get_action(request))
                    .map_err(|s| status_error("GetAction", s))?
                    .into_inner();
                version = r.version;
                match r.action.and_then(|x| x.kind) {
                    Some(pb::action::Kind::Discrete(i)) => Ok(Action::Discrete(i as usize)),
                    Some(pb::action::Kind::Continuous(c)) => Ok(Action::Continuous(c.values)),
                    None => bail!("GetAction returned no action"),
                }
            })?;
            (returns, format!("{name} v{version} at {addr}"))
        }
    };
    let (mean, std) = runner::mean_std(&returns);
    let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "{source} task {} on {} {:?}: {} {} episodes, mean return {mean:.3} ± {std:.3} (min {min:.3})",
        a.task,
        spec.id,
        spec.params,
        a.episodes,
        if a.sample { "sampled" } else { "greedy" }
    );
    Ok(0)
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: EvalArgs,
    }

    fn parse(flags: &[&str]) -> Result<EvalArgs, clap::Error> {
        Cli::try_parse_from([&["prrd-eval"][..], flags].concat()).map(|c| c.args)
    }

    #[test]
    fn a_model_folder_needs_no_model_name_and_a_daemon_does() {
        let dir = shipped_models().join("fetch-the-key/2");
        let dir = dir.to_str().unwrap();
        let base = ["--task", "key1", "--param", "keys=1", "--param", "layout=grid", "--episodes", "2"];
        let a = parse(&[&base[..], &["--dir", dir]].concat()).unwrap();
        assert_eq!(a.model, None);
        assert_eq!(run(a).unwrap(), 0);
        let named = parse(&[&base[..], &["--dir", dir, "--model", "fetch-the-key"]].concat()).unwrap();
        assert_eq!(run(named).unwrap(), 0);
        let wrong = parse(&[&base[..], &["--dir", dir, "--model", "duel"]].concat()).unwrap();
        let err = run(wrong).unwrap_err().to_string();
        assert!(err.contains("--model duel") && err.contains("holds model `fetch-the-key`"), "{err}");
        let err = parse(&base).expect_err("no --model and no --dir").to_string();
        assert!(err.contains("--model"), "{err}");
    }

    /// The workspace's shipped `models/`.
    fn shipped_models() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models")
    }
}
