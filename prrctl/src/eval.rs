//! `prrctl eval`: plays episodes of one of the engine's environments with a served task's actions
//! (one GetAction per step) and prints the mean return. The environment defaults to the one the
//! model's provenance records for the task; `--env` and `--param` override it. (`prrd eval
//! --dir` does the same in-process on a model folder.) Needs the feature `builtin-envs`.
use std::io::Write;

use clap::Args;

use prr_types::eval::Episodes;

use crate::Remote;
use crate::act::PolicyTarget;

/// Options of `prrctl eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The policy to ask.
    #[command(flatten)]
    pub target: PolicyTarget,
    /// The environment and the episodes.
    #[command(flatten)]
    pub play: Episodes,
}

/// Runs `eval`.
#[cfg(feature = "builtin-envs")]
pub async fn run(remote: &Remote, a: EvalArgs, out: &mut dyn Write) -> anyhow::Result<i32> {
    use prr_client::Policy;
    use prr_client::policy::Target;
    use prr_engine::env::EnvSpec;
    use prr_engine::rng::SubRun;
    use prr_engine::{evaluate, runner};
    use prr_proto::v1 as pb;
    use prr_proto::v1::models_client::ModelsClient;

    use crate::status_error;

    let p = a.play;
    anyhow::ensure!(p.episodes >= 1, "--episodes must be at least 1");
    let channel = remote.connect().await?;
    let t = a.target;
    let manifest = ModelsClient::new(channel.clone())
        .get_model(pb::GetModelRequest { name: t.model.clone(), version: t.version })
        .await
        .map_err(|s| status_error("GetModel", s))?
        .into_inner();
    let recorded = manifest
        .provenance
        .as_ref()
        .and_then(|p| p.environments.get(&t.task))
        .map(|e| EnvSpec { id: e.id.clone(), params: e.params.iter().map(|(k, v)| (k.clone(), v.clone())).collect() });
    let spec = evaluate::environment(recorded.as_ref(), p.env.as_deref(), &p.params)?;
    let target = Target { model: t.model.clone(), version: t.version, task: t.task.clone() };
    let (policy, greedy, seed, episodes) = (Policy::new(channel), !p.sample, p.seed, p.episodes);
    let play_spec = spec.clone();
    // The engine's episode loop is synchronous: it runs on a blocking thread that waits for each
    // GetAction on this runtime.
    let runtime = tokio::runtime::Handle::current();
    let (returns, version) = tokio::task::spawn_blocking(move || {
        let (mut policy, mut version) = (policy, 0);
        let returns = evaluate::play(&play_spec, episodes, seed, |obs: &[f32], episode, step| {
            // A distinct seed per step: one seed for every step would draw the same number.
            let step_seed = SubRun::EvaluationStep { episode, step }.seed(seed);
            let answer = runtime.block_on(policy.act(&target, obs.to_vec(), greedy, (!greedy).then_some(step_seed)))?;
            version = answer.version;
            anyhow::Ok(answer.action)
        })?;
        anyhow::Ok((returns, version))
    })
    .await??;
    let (mean, std) = runner::mean_std(&returns);
    let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
    writeln!(
        out,
        "{} v{version} at {} task {} on {} {:?}: {} {} episodes, mean return {mean:.3} ± {std:.3} (min {min:.3})",
        t.model,
        remote.addr,
        t.task,
        spec.id,
        spec.params,
        p.episodes,
        if p.sample { "sampled" } else { "greedy" }
    )?;
    Ok(0)
}

/// Runs `eval`: refused, this prrctl has no environments of its own.
#[cfg(not(feature = "builtin-envs"))]
pub async fn run(_: &Remote, _: EvalArgs, _: &mut dyn Write) -> anyhow::Result<i32> {
    Err(crate::needs_builtin_envs("eval"))
}
