//! `prrctl attach`: runs one of the engine's environments as a game attached to a job (the
//! test and benchmark driver of remote environments).
use std::io::Write;
use std::time::{Duration, Instant};

use prr_client::attach::{AttachOptions, InstanceStep, VectorEnv, attach};
use prr_engine::env::{EnvSpec, Environment, Rng};
use prr_engine::rng::Stream;
use prr_engine::space::{Action, ActionSpace};

use crate::{AttachArgs, Remote};

/// Instances of one of the engine's environments, with autoreset.
pub struct BuiltinEnvs {
    envs: Vec<(Box<dyn Environment>, Rng)>,
    observation_size: usize,
    action_space: ActionSpace,
    /// Time spent stepping the environments.
    pub stepping: Duration,
}

impl BuiltinEnvs {
    /// `n` instances of `spec`, instance `i` drawing from the seed's slot `i`.
    pub fn new(spec: &EnvSpec, n: usize, seed: u64) -> anyhow::Result<Self> {
        anyhow::ensure!(n > 0, "--envs must be at least 1");
        let envs = (0..n)
            .map(|i| Ok((spec.make()?, Stream::EnvSlot(i as u64).rng(seed))))
            .collect::<prr_engine::Result<Vec<_>>>()?;
        let (observation_size, action_space) = (envs[0].0.observation_size(), envs[0].0.action_space());
        Ok(BuiltinEnvs { envs, observation_size, action_space, stepping: Duration::ZERO })
    }
}

impl VectorEnv for BuiltinEnvs {
    fn instances(&self) -> usize {
        self.envs.len()
    }
    fn observation_size(&self) -> usize {
        self.observation_size
    }
    fn action_space(&self) -> ActionSpace {
        self.action_space
    }
    fn reset(&mut self) -> Vec<f32> {
        let size = self.observation_size;
        let mut obs = vec![0.0; self.envs.len() * size];
        for (i, (env, rng)) in self.envs.iter_mut().enumerate() {
            env.reset(rng, &mut obs[i * size..(i + 1) * size]);
        }
        obs
    }
    fn step(&mut self, actions: &[Action]) -> Vec<InstanceStep> {
        let started = Instant::now();
        let size = self.observation_size;
        let steps = self
            .envs
            .iter_mut()
            .zip(actions)
            .map(|((env, rng), action)| {
                let mut obs = vec![0.0; size];
                let s = env.step(action, rng, &mut obs);
                let mut out = InstanceStep {
                    reward: s.reward,
                    terminated: s.terminated,
                    truncated: s.truncated,
                    ..Default::default()
                };
                if s.terminated || s.truncated {
                    if s.truncated {
                        out.final_observation = obs.clone();
                    }
                    env.reset(rng, &mut obs);
                }
                out.observation = obs;
                out
            })
            .collect();
        self.stepping += started.elapsed();
        steps
    }
}

/// `prrctl attach`: runs the built-in environment until the daemon detaches it.
pub async fn run(remote: &Remote, json: bool, args: AttachArgs, out: &mut dyn Write) -> anyhow::Result<i32> {
    let spec = EnvSpec::new(&args.builtin).with_params("--param", &args.params)?;
    let mut envs = BuiltinEnvs::new(&spec, args.envs, args.seed)?;
    let opts = AttachOptions {
        job_id: args.job,
        environment: args.environment,
        task: args.task,
        client_name: format!("prrctl attach --builtin {}", args.builtin),
        max_attempts: args.max_attempts,
        ..AttachOptions::default()
    };
    let started = Instant::now();
    let report = attach(remote, &mut envs, &opts).await?;
    let (secs, stepping) = (started.elapsed().as_secs_f64(), envs.stepping.as_secs_f64());
    if json {
        let j = serde_json::json!({"reason": report.reason, "batches": report.batches, "attachments": report.attachments, "seconds": secs, "stepping_seconds": stepping});
        writeln!(out, "{j}")?;
    } else {
        writeln!(
            out,
            "detached: {} ({} batches of {} instances in {secs:.1} s, {stepping:.2} s of it stepping; {} attachments)",
            report.reason, report.batches, args.envs, report.attachments
        )?;
    }
    Ok(0)
}
