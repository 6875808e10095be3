//! The meta-learning baselines the paper compares PRR with in figure 4: MLSH ([`mlsh`], Frans
//! et al. 2018), MAML ([`maml`], Finn et al. 2017) and MAESN ([`maesn`], Gupta et al. 2018).
//! Each meta-trains on the training tasks (key=1 and key=2) for its own budget, then learns the
//! new task (key=3), and returns every episode of that phase (the learning curve the
//! experiment's table and plot use) and the greedy and sampled evaluation of its final policy,
//! as the PRR methods have. [`Method`] names every method of the experiment.
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::algo::TransferKind;
use crate::env::{EnvSpec, Rng};
use crate::error::{Error, Result};
use crate::evaluate::{self, Evaluation};
use crate::ppo::{Episode, TaskEnv};
use crate::rng::Stream;
use crate::space::{Action, ActionSpace};
use crate::stack::Distribution;

pub mod maesn;
pub mod maml;
pub mod mlsh;
pub mod net;
pub mod stacked;

use net::TaskRunner;

/// A method of the FetchTheKey experiment: a way of reusing the acquired stack, or a baseline.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// A transfer of the acquired stack (PRR, weights-only, L0-only) or PPO from scratch.
    Transfer(TransferKind),
    /// MLSH: a master policy over four sub-policies.
    Mlsh,
    /// MAML with a policy-gradient inner step.
    Maml,
    /// MAESN: MAML over a per-task latent fed to a shared policy.
    Maesn,
}

impl Method {
    /// Every method, in the order the experiment reports them (which also gives each its seed).
    pub const ALL: [Method; 7] = [
        Method::Transfer(TransferKind::Residual),
        Method::Transfer(TransferKind::WeightsOnly),
        Method::Transfer(TransferKind::FinetuneL0),
        Method::Transfer(TransferKind::Scratch),
        Method::Mlsh,
        Method::Maml,
        Method::Maesn,
    ];

    /// The method's name in reports and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Method::Transfer(k) => k.method_name(),
            Method::Mlsh => "mlsh",
            Method::Maml => "maml",
            Method::Maesn => "maesn",
        }
    }

    /// Its index in [`ALL`](Self::ALL).
    pub fn index(self) -> usize {
        Method::ALL.iter().position(|m| *m == self).unwrap_or(0)
    }

    /// Parses a comma-separated list of names (`all` for every method, `none` for no method:
    /// an experiment's acquisition alone), refusing an unknown name, a repeated one or an empty
    /// list with [`Error::InvalidParameter`] (`methods`).
    pub fn parse_list(s: &str) -> Result<Vec<Method>> {
        match s.trim() {
            "all" => return Ok(Method::ALL.to_vec()),
            "none" => return Ok(Vec::new()),
            _ => {}
        }
        let mut out: Vec<Method> = Vec::new();
        for name in s.split(',').map(str::trim) {
            let m: Method = name.parse()?;
            if out.contains(&m) {
                return Err(Error::param("methods", format!("`{name}` is given twice")));
            }
            out.push(m);
        }
        Ok(out)
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        Method::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let known: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
            Error::param("methods", format!("unknown method `{s}`; known: {}", known.join(", ")))
        })
    }
}

/// The hyperparameters of the three baselines.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct BaselineConfig {
    /// MLSH's.
    pub mlsh: mlsh::MlshConfig,
    /// MAML's.
    pub maml: maml::MamlConfig,
    /// MAESN's.
    pub maesn: maesn::MaesnConfig,
}

/// The budgets of a baseline's run: meta-training episodes, episodes on the new task, and
/// evaluation episodes (greedy and sampled each) of the final policy.
#[derive(Clone, Copy, Debug)]
pub struct Budgets {
    /// Meta-training episodes on the training tasks.
    pub meta: u64,
    /// Episodes on the new task (the learning curve).
    pub test: u64,
    /// Greedy and sampled evaluation episodes each at the end.
    pub eval: u64,
}

/// Runs baseline `method` (MLSH, MAML or MAESN): meta-training on `train` for `budgets.meta`
/// episodes, then `budgets.test` on `test`; returns those episodes, the evaluation of the
/// final policy on `test` ([`evaluate_policy`]) and the environment steps of both phases (the
/// evaluation's not counted, as for the PRR methods). `tick` hears of every episode played. A
/// transfer method is refused (the experiment runs those through [`TransferKind::run`]).
pub fn run(
    method: Method,
    train: &[TaskEnv],
    test: &TaskEnv,
    budgets: Budgets,
    seed: u64,
    cfg: &BaselineConfig,
    tick: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<Episode>, Evaluation, u64)> {
    let Budgets { meta: meta_episodes, test: episodes, eval } = budgets;
    if train.is_empty() {
        return Err(Error::param("tasks", "a baseline needs at least one training task"));
    }
    if episodes == 0 {
        return Err(Error::param("budget", "must be at least 1 episode on the new task"));
    }
    match method {
        Method::Mlsh => mlsh::run(train, test, (meta_episodes, episodes, eval), seed, &cfg.mlsh, tick),
        Method::Maml => maml::run(train, test, (meta_episodes, episodes, eval), seed, &cfg.maml, tick),
        Method::Maesn => maesn::run(train, test, (meta_episodes, episodes, eval), seed, &cfg.maesn, tick),
        Method::Transfer(k) => {
            Err(Error::FailedPrecondition(format!("{} is not a meta-learning baseline", k.method_name())))
        }
    }
}

/// Greedy and sampled evaluation of a baseline's final policy on `spec`, as the PRR methods'
/// ([`evaluate::evaluate_policy`]): `act(observation, episode, step, greedy, rng)` gives the
/// action's index.
pub fn evaluate_policy(
    spec: &EnvSpec,
    seed: u64,
    episodes: u64,
    mut act: impl FnMut(&[f32], u64, u64, bool, &mut Rng) -> usize,
) -> Result<Evaluation> {
    evaluate::evaluate_policy(spec, seed, episodes, |obs: &[f32], e, t, greedy, rng: &mut Rng| {
        Ok(Action::Discrete(act(obs, e, t, greedy, rng)))
    })
}

/// The most likely index of `logits` when `greedy`, else one sampled from them.
pub fn pick(logits: &[f32], greedy: bool, rng: &mut Rng) -> usize {
    let d = Distribution::Categorical { logits };
    match if greedy { d.mode() } else { d.sample(rng) } {
        Action::Discrete(i) => i,
        Action::Continuous(_) => 0,
    }
}

/// The observation size and action space the runners share (refused when they differ).
fn spaces(runners: &[TaskRunner]) -> Result<(usize, ActionSpace)> {
    let first = runners.first().ok_or_else(|| Error::param("tasks", "no task"))?;
    for r in runners {
        if (r.obs_size, r.space) != (first.obs_size, first.space) {
            return Err(Error::FailedPrecondition(format!(
                "task {} has {} observation numbers and actions {:?}; task {} has {} and {:?}",
                r.task.name, r.obs_size, r.space, first.task.name, first.obs_size, first.space
            )));
        }
    }
    Ok((first.obs_size, first.space))
}

/// The runner of the new task (environment slot `slot`), checked against the training tasks'
/// observation size and action space.
fn test_runner(test: &TaskEnv, slot: usize, seed: u64, (obs_size, space): (usize, ActionSpace)) -> Result<TaskRunner> {
    let r = TaskRunner::any_space(test, Stream::EnvSlot(slot as u64).rng(seed))?;
    if r.obs_size != obs_size {
        return Err(Error::FailedPrecondition(format!(
            "the new task {} has {} observation numbers; the training tasks {obs_size}",
            test.name, r.obs_size
        )));
    }
    if r.space != space {
        return Err(Error::FailedPrecondition(format!(
            "the new task {} has actions {:?}; the training tasks {space:?}",
            test.name, r.space
        )));
    }
    Ok(r)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::env::EnvSpec;

    /// FetchTheKey with `k` keys.
    pub(crate) fn key(k: usize) -> TaskEnv {
        TaskEnv { name: format!("key{k}"), env: EnvSpec::new("fetch-the-key").with("keys", k) }
    }

    /// `trajs` with rewards that vary from step to step: the few episodes of a test with an
    /// untrained policy rarely reach a key, and all-zero returns have no policy gradient.
    pub(crate) fn rewarded(mut trajs: Vec<net::Trajectory>) -> Vec<net::Trajectory> {
        for t in &mut trajs {
            t.rewards.iter_mut().enumerate().for_each(|(i, r)| *r = (i % 7) as f32 * 0.1);
        }
        trajs
    }

    /// Small networks for fast tests.
    pub(crate) fn tiny_hidden() -> Vec<usize> {
        vec![16]
    }

    #[test]
    fn method_names_parse_back_and_bad_lists_are_refused() {
        for m in Method::ALL {
            assert_eq!(m.name().parse::<Method>().unwrap(), m);
            assert_eq!(Method::ALL[m.index()], m);
        }
        assert_eq!(Method::parse_list("mlsh, maml,maesn").unwrap(), [Method::Mlsh, Method::Maml, Method::Maesn]);
        assert_eq!(Method::parse_list("all").unwrap(), Method::ALL);
        assert_eq!(Method::parse_list("none").unwrap(), []);
        for (bad, why) in [("mlsh,nope", "unknown method `nope`"), ("maml,maml", "twice"), ("", "unknown method ``")] {
            let err = Method::parse_list(bad).unwrap_err();
            assert!(
                matches!(&err, Error::InvalidParameter { name, reason } if name == "methods" && reason.contains(why)),
                "{err}"
            );
        }
    }

    #[test]
    fn baselines_refuse_what_they_cannot_run() {
        let cfg = BaselineConfig::default();
        let tick = |_: u64| {};
        let err = run(
            Method::Transfer(TransferKind::Residual),
            &[key(1)],
            &key(3),
            Budgets { meta: 1, test: 1, eval: 1 },
            0,
            &cfg,
            &tick,
        )
        .unwrap_err();
        assert!(matches!(err, Error::FailedPrecondition(_)), "{err}");
        let err = run(Method::Maml, &[], &key(3), Budgets { meta: 1, test: 1, eval: 1 }, 0, &cfg, &tick).unwrap_err();
        assert!(matches!(err, Error::InvalidParameter { ref name, .. } if name == "tasks"), "{err}");
        let err =
            run(Method::Mlsh, &[key(1)], &key(3), Budgets { meta: 1, test: 0, eval: 1 }, 0, &cfg, &tick).unwrap_err();
        assert!(matches!(err, Error::InvalidParameter { ref name, .. } if name == "budget"), "{err}");
        let cart = TaskEnv { name: "cart".into(), env: EnvSpec::new("cartpole") };
        for m in [Method::Mlsh, Method::Maml, Method::Maesn] {
            let err = run(m, &[key(1)], &cart, Budgets { meta: 1, test: 1, eval: 1 }, 0, &cfg, &tick).unwrap_err();
            assert!(matches!(err, Error::FailedPrecondition(ref r) if r.contains("observation")), "{m}: {err}");
        }
    }
}
