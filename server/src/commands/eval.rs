//! `prrd eval --dir`: plays episodes of a model folder's task in-process, with the engine's
//! plain-Rust forward pass, and prints the mean return. Against a running daemon (GetAction per
//! step) the command is `prrctl eval`.
use std::path::PathBuf;

use anyhow::bail;
use clap::Args;

use prr_engine::{artifact, evaluate, runner};
use prr_types::eval::Episodes;

/// Arguments of `prrd eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The model folder to evaluate (`<models>/<name>/<version>`).
    #[arg(long, value_name = "DIR")]
    pub dir: PathBuf,
    /// The model's name: optional, and if given, the folder's model's.
    #[arg(long)]
    pub model: Option<String>,
    /// The task to act for.
    #[arg(long)]
    pub task: String,
    /// The environment and the episodes.
    #[command(flatten)]
    pub play: Episodes,
}

/// `prrd eval`.
pub fn run(a: EvalArgs) -> anyhow::Result<i32> {
    let p = &a.play;
    anyhow::ensure!(p.episodes >= 1, "--episodes must be at least 1");
    let model = artifact::load(&a.dir)?;
    if let Some(name) = a.model.as_ref().filter(|n| **n != model.name) {
        bail!("--model {name}: {} holds model `{}`", a.dir.display(), model.name);
    }
    let spec = evaluate::environment(model.provenance.environments.get(&a.task), p.env.as_deref(), &p.params)?;
    let returns = evaluate::returns(&model.stack, &a.task, &spec, p.episodes, p.seed, !p.sample)?;
    let (mean, std) = runner::mean_std(&returns);
    let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "{} (in-process) task {} on {} {:?}: {} {} episodes, mean return {mean:.3} ± {std:.3} (min {min:.3})",
        a.dir.display(),
        a.task,
        spec.id,
        spec.params,
        p.episodes,
        if p.sample { "sampled" } else { "greedy" }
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
    fn a_model_folder_needs_no_model_name_and_a_given_one_must_match() {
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
        let err = parse(&base).expect_err("no --dir").to_string();
        assert!(err.contains("--dir"), "{err}");
    }

    #[test]
    fn the_environment_defaults_to_the_provenance_and_flags_override_it() {
        // SwimmerGather's g22-r0: the environment and parameters its provenance records.
        let model = artifact::load(&shipped_models().join("swimmer-gather/3")).unwrap();
        let recorded = model.provenance.environments.get("g22-r0");
        let spec = evaluate::environment(recorded, None, &[]).unwrap();
        assert_eq!((spec.id.as_str(), spec.params["green"].as_str()), ("swimmer-gather", "22"));
        // --param overrides one parameter, keeps the others.
        let spec = evaluate::environment(recorded, None, &["max_steps=20".into()]).unwrap();
        assert_eq!((spec.params["max_steps"].as_str(), spec.params["red"].as_str()), ("20", "0"));
        // --env of another environment takes none of the recorded parameters.
        let spec = evaluate::environment(recorded, Some("cartpole"), &[]).unwrap();
        assert!(spec.id == "cartpole" && spec.params.is_empty(), "{spec:?}");
        // Nothing recorded and no --env: the error names the flag.
        let err = evaluate::environment(None, None, &[]).unwrap_err().to_string();
        assert!(err.contains("--env"), "{err}");
        let err = evaluate::environment(recorded, None, &["max_steps".into()]).unwrap_err().to_string();
        assert!(err.contains("--param max_steps") && err.contains("NAME=VALUE"), "{err}");
        // The whole command on the shipped folder, a short episode.
        let dir = shipped_models().join("swimmer-gather/3");
        let flags = ["--dir", dir.to_str().unwrap(), "--task", "g22-r0", "--episodes", "1", "--param", "max_steps=5"];
        assert_eq!(run(parse(&flags).unwrap()).unwrap(), 0);
        // A recorded parameter given again (what failed when FetchTheKey was the default).
        let flags = [&flags[..], &["--param", "green=22"]].concat();
        assert_eq!(run(parse(&flags).unwrap()).unwrap(), 0);
    }

    /// The workspace's shipped `models/`.
    fn shipped_models() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../models")
    }
}
