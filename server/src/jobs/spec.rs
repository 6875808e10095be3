//! What a training job is asked to do ([`JobSpec`], stored with the job) and the validation of a
//! `SubmitJobRequest` into one, with a precise status for every bad field.
use std::collections::{BTreeMap, BTreeSet};

use prr_engine::algo::{self, MaskPhase, TransferKind};
use prr_engine::artifact;
use prr_engine::env::EnvSpec;
use prr_engine::ppo::{Budget, PpoConfig, TaskEnv};
use prr_engine::stack::Stack;
use prr_proto::v1 as pb;
use serde::{Deserialize, Serialize};
use tonic::{Code, Status};

use crate::api::convert::{json_struct, struct_json};

/// The kinds of job, as the engine names them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// Algorithm 2: a new model from a task set and masks.
    Acquire,
    /// A new task on a served model, or a baseline on it.
    Transfer(TransferKind),
}

impl Kind {
    /// From the message's enum; UNSPECIFIED and unknown numbers are refused.
    pub fn from_proto(k: i32) -> Result<Kind, Status> {
        Ok(match pb::JobKind::try_from(k) {
            Ok(pb::JobKind::Acquire) => Kind::Acquire,
            Ok(pb::JobKind::TransferResidual) => Kind::Transfer(TransferKind::Residual),
            Ok(pb::JobKind::TransferWeights) => Kind::Transfer(TransferKind::WeightsOnly),
            Ok(pb::JobKind::FinetuneL0) => Kind::Transfer(TransferKind::FinetuneL0),
            Ok(pb::JobKind::PpoScratch) => Kind::Transfer(TransferKind::Scratch),
            Ok(pb::JobKind::Unspecified) | Err(_) => {
                return Err(invalid(
                    "kind",
                    "must be one of ACQUIRE, TRANSFER_RESIDUAL, TRANSFER_WEIGHTS, FINETUNE_L0, PPO_SCRATCH",
                ));
            }
        })
    }

    /// The message's enum.
    pub fn to_proto(self) -> pb::JobKind {
        match self {
            Kind::Acquire => pb::JobKind::Acquire,
            Kind::Transfer(TransferKind::Residual) => pb::JobKind::TransferResidual,
            Kind::Transfer(TransferKind::WeightsOnly) => pb::JobKind::TransferWeights,
            Kind::Transfer(TransferKind::FinetuneL0) => pb::JobKind::FinetuneL0,
            Kind::Transfer(TransferKind::Scratch) => pb::JobKind::PpoScratch,
        }
    }

    /// Whether the job writes the next version of its base model (the base stays as it was).
    pub fn extends_base(self) -> bool {
        matches!(self, Kind::Transfer(TransferKind::Residual | TransferKind::WeightsOnly))
    }
}

/// One mask of an acquisition: a module at `level` trained on the named tasks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Mask {
    /// The module's level.
    pub level: u32,
    /// The tasks it selects.
    pub tasks: Vec<String>,
    /// Its episode budget.
    pub episodes: u64,
}

/// A validated job, as stored: everything needed to run it again after a restart.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobSpec {
    /// What to do.
    pub kind: Kind,
    /// The model reused (empty for ACQUIRE and a base-less PPO_SCRATCH).
    pub base_model: String,
    /// Its version, resolved at submission (0 when there is no base).
    pub base_version: u32,
    /// The new task (transfer kinds).
    pub task: Option<TaskEnv>,
    /// The episode budget (transfer kinds).
    pub episodes: u64,
    /// The seed.
    pub seed: u64,
    /// The hyperparameter overrides as given (names checked).
    pub hyperparameters: serde_json::Map<String, serde_json::Value>,
    /// The model written.
    pub model: String,
    /// The task set (ACQUIRE).
    pub tasks: Vec<TaskEnv>,
    /// The masks (ACQUIRE).
    pub masks: Vec<Mask>,
}

impl JobSpec {
    /// The PPO hyperparameters: the defaults with the overrides applied.
    pub fn ppo_config(&self) -> Result<PpoConfig, String> {
        ppo_config(&self.hyperparameters)
    }

    /// The acquisition phases (Algorithm 2), one per mask.
    pub fn phases(&self) -> Vec<MaskPhase> {
        self.masks
            .iter()
            .map(|m| MaskPhase {
                level: m.level,
                tasks: m.tasks.iter().filter_map(|n| self.tasks.iter().find(|t| &t.name == n).cloned()).collect(),
                budget: Budget::Episodes(m.episodes),
            })
            .collect()
    }

    /// Episode budgets of the phases, in order.
    pub fn phase_budgets(&self) -> Vec<u64> {
        match self.kind {
            Kind::Acquire => self.masks.iter().map(|m| m.episodes).collect(),
            Kind::Transfer(_) => vec![self.episodes],
        }
    }

    /// The request this spec answers, for `Job.spec`.
    pub fn to_proto(&self) -> pb::SubmitJobRequest {
        let env = |e: &EnvSpec| pb::Environment { id: e.id.clone(), params: e.params.clone().into_iter().collect() };
        pb::SubmitJobRequest {
            kind: self.kind.to_proto() as i32,
            base_model: self.base_model.clone(),
            base_version: self.base_version,
            environment: self.task.as_ref().map(|t| env(&t.env)),
            task: self.task.as_ref().map(|t| t.name.clone()).unwrap_or_default(),
            episodes: self.episodes,
            seed: self.seed,
            hyperparameters: (!self.hyperparameters.is_empty()).then(|| json_struct(&self.hyperparameters)),
            model: self.model.clone(),
            tasks: self
                .tasks
                .iter()
                .map(|t| pb::TaskSpec { name: t.name.clone(), environment: Some(env(&t.env)) })
                .collect(),
            masks: self
                .masks
                .iter()
                .map(|m| pb::MaskSpec { level: m.level, tasks: m.tasks.clone(), episodes: m.episodes })
                .collect(),
        }
    }
}

/// The defaults of [`PpoConfig`] with `overrides` applied; names the bad field.
pub fn ppo_config(overrides: &serde_json::Map<String, serde_json::Value>) -> Result<PpoConfig, String> {
    let mut base = match serde_json::to_value(PpoConfig::default()) {
        Ok(serde_json::Value::Object(o)) => o,
        _ => return Err("the default hyperparameters do not serialise".into()),
    };
    for (k, v) in overrides {
        if !base.contains_key(k) {
            let known: Vec<&str> = base.keys().map(String::as_str).collect();
            return Err(format!("{k}: unknown hyperparameter; known: {}", known.join(", ")));
        }
        base.insert(k.clone(), v.clone());
    }
    let cfg: PpoConfig = serde_json::from_value(serde_json::Value::Object(base)).map_err(|e| e.to_string())?;
    cfg.validate().map_err(|e| match e {
        prr_engine::Error::InvalidParameter { name, reason } => format!("{name}: {reason}"),
        other => other.to_string(),
    })?;
    Ok(cfg)
}

/// Limits that validation applies.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Largest episode budget of a job (or of one mask).
    pub max_episodes: u64,
}

/// What validation needs to know about served models: the stack of `name` at `version`
/// (0 = latest), with the version resolved, or NOT_FOUND.
pub trait Models {
    /// The stack and its version.
    fn stack(&self, name: &str, version: u32) -> Result<(Stack, u32), Status>;
}

fn invalid(field: &str, reason: impl std::fmt::Display) -> Status {
    Status::invalid_argument(format!("invalid `{field}`: {reason}"))
}

fn env_spec(field: &str, e: Option<&pb::Environment>) -> Result<EnvSpec, Status> {
    let e = e.ok_or_else(|| invalid(field, "is required"))?;
    if e.id.is_empty() {
        return Err(invalid(&format!("{field}.id"), "is required"));
    }
    let spec = EnvSpec { id: e.id.clone(), params: e.params.clone().into_iter().collect::<BTreeMap<_, _>>() };
    match spec.make() {
        Ok(_) => Ok(spec),
        Err(prr_engine::Error::UnknownEnvironment(id)) => Err(Status::not_found(format!(
            "`{field}.id`: unknown environment `{id}`; known: {}, {}",
            prr_engine::env::fetch_the_key::ID,
            prr_engine::env::cartpole::ID
        ))),
        Err(prr_engine::Error::InvalidParameter { name, reason }) => {
            Err(invalid(&format!("{field}.params.{name}"), reason))
        }
        Err(other) => Err(invalid(field, other)),
    }
}

fn budget(field: &str, episodes: u64, limits: Limits) -> Result<u64, Status> {
    if episodes == 0 {
        return Err(invalid(field, "must be at least 1"));
    }
    if episodes > limits.max_episodes {
        return Err(invalid(field, format!("{episodes} is above the daemon's maximum of {}", limits.max_episodes)));
    }
    Ok(episodes)
}

fn model_name(field: &str, name: &str) -> Result<String, Status> {
    artifact::validate_name(name).map_err(|e| invalid(field, e))?;
    Ok(name.to_string())
}

/// An engine precondition failure as a status: spaces or tasks that do not fit.
fn precondition(e: prr_engine::Error) -> Status {
    match e {
        prr_engine::Error::InvalidParameter { name, reason } => invalid(&name, reason),
        prr_engine::Error::UnknownEnvironment(id) => Status::not_found(format!("unknown environment `{id}`")),
        other => Status::new(Code::FailedPrecondition, other.to_string()),
    }
}

/// Validates a request into a spec.
pub fn validate(r: &pb::SubmitJobRequest, models: &dyn Models, limits: Limits) -> Result<JobSpec, Status> {
    let kind = Kind::from_proto(r.kind)?;
    let hyperparameters = match &r.hyperparameters {
        Some(s) => struct_json(s).map_err(|e| invalid("hyperparameters", e))?,
        None => serde_json::Map::new(),
    };
    ppo_config(&hyperparameters).map_err(|e| {
        let (field, reason) = e.split_once(": ").unwrap_or(("", &e));
        invalid(&format!("hyperparameters.{field}"), reason)
    })?;
    let mut spec = JobSpec {
        kind,
        base_model: String::new(),
        base_version: 0,
        task: None,
        episodes: 0,
        seed: r.seed,
        hyperparameters,
        model: String::new(),
        tasks: vec![],
        masks: vec![],
    };
    match kind {
        Kind::Acquire => {
            for (field, set) in [("base_model", !r.base_model.is_empty()), ("task", !r.task.is_empty())] {
                if set {
                    return Err(invalid(field, "is not used by ACQUIRE (give `tasks` and `masks`)"));
                }
            }
            if r.model.is_empty() {
                return Err(invalid("model", "ACQUIRE needs the name of the model to write"));
            }
            spec.model = model_name("model", &r.model)?;
            if r.tasks.is_empty() {
                return Err(invalid("tasks", "ACQUIRE needs at least one task"));
            }
            let mut names = BTreeSet::new();
            for (i, t) in r.tasks.iter().enumerate() {
                if t.name.is_empty() {
                    return Err(invalid(&format!("tasks[{i}].name"), "is required"));
                }
                if !names.insert(t.name.clone()) {
                    return Err(invalid(&format!("tasks[{i}].name"), format!("`{}` is given twice", t.name)));
                }
                let env = env_spec(&format!("tasks[{i}].environment"), t.environment.as_ref())?;
                spec.tasks.push(TaskEnv { name: t.name.clone(), env });
            }
            if r.masks.is_empty() {
                return Err(invalid("masks", "ACQUIRE needs at least one mask"));
            }
            for (i, m) in r.masks.iter().enumerate() {
                let field = format!("masks[{i}]");
                if i == 0 && m.level != 0 {
                    return Err(invalid(&format!("{field}.level"), "the first mask trains L0: its level must be 0"));
                }
                if i > 0 && (m.level == 0 || m.level < r.masks[i - 1].level) {
                    return Err(invalid(
                        &format!("{field}.level"),
                        "levels after the first mask are at least 1 and never decrease (coarse to fine)",
                    ));
                }
                if m.tasks.is_empty() {
                    return Err(invalid(&format!("{field}.tasks"), "the mask selects no task"));
                }
                if let Some(t) = m.tasks.iter().find(|t| !names.contains(*t)) {
                    return Err(invalid(&format!("{field}.tasks"), format!("`{t}` is not in `tasks`")));
                }
                let episodes = budget(&format!("{field}.episodes"), m.episodes, limits)?;
                spec.masks.push(Mask { level: m.level, tasks: m.tasks.clone(), episodes });
            }
            // Every task must have the first one's spaces: one stack serves them all.
            let first = spec.tasks[0].env.make().map_err(precondition)?;
            let probe = Stack::new(first.observation_size(), first.action_space());
            for t in &spec.tasks[1..] {
                let e = t.env.make().map_err(precondition)?;
                if e.observation_size() != probe.observation_size || e.action_space() != probe.action_space {
                    return Err(Status::failed_precondition(format!(
                        "task `{}` has other observation or action spaces than task `{}`",
                        t.name, spec.tasks[0].name
                    )));
                }
            }
        }
        Kind::Transfer(t) => {
            if !r.tasks.is_empty() || !r.masks.is_empty() {
                return Err(invalid("tasks", "only ACQUIRE takes `tasks` and `masks`"));
            }
            if r.task.is_empty() {
                return Err(invalid("task", "the new task's name is required"));
            }
            let env = env_spec("environment", r.environment.as_ref())?;
            let task = TaskEnv { name: r.task.clone(), env };
            spec.episodes = budget("episodes", r.episodes, limits)?;
            let base = if r.base_model.is_empty() {
                if t != TransferKind::Scratch {
                    return Err(invalid("base_model", "is required for this kind"));
                }
                None
            } else {
                let (stack, version) = models.stack(&r.base_model, r.base_version)?;
                spec.base_model = r.base_model.clone();
                spec.base_version = version;
                Some(stack)
            };
            if let Some(stack) = &base {
                match t {
                    TransferKind::Scratch => {}
                    TransferKind::FinetuneL0 if !stack.modules.iter().any(|m| m.level == 0) => {
                        return Err(Status::failed_precondition("the base model has no L0 module"));
                    }
                    _ => algo::check_new_task(stack, &task).map_err(|e| match e {
                        prr_engine::Error::FailedPrecondition(m) => Status::failed_precondition(format!(
                            "base model `{}` version {}: {m}",
                            spec.base_model, spec.base_version
                        )),
                        other => precondition(other),
                    })?,
                }
            }
            spec.model = if kind.extends_base() {
                if !r.model.is_empty() && r.model != r.base_model {
                    return Err(invalid(
                        "model",
                        "TRANSFER_RESIDUAL and TRANSFER_WEIGHTS write the base model's next version; leave it empty",
                    ));
                }
                spec.base_model.clone()
            } else if !r.model.is_empty() {
                model_name("model", &r.model)?
            } else {
                let stem = if spec.base_model.is_empty() { task.name.as_str() } else { spec.base_model.as_str() };
                let suffix = if t == TransferKind::FinetuneL0 { "l0-only" } else { "scratch" };
                model_name("model", &format!("{stem}-{suffix}"))?
            };
            spec.task = Some(task);
        }
    }
    Ok(spec)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_are_checked_by_name_and_value() {
        let mut o = serde_json::Map::new();
        o.insert("num_envs".into(), serde_json::json!(4));
        assert_eq!(ppo_config(&o).unwrap().num_envs, 4);
        o.insert("learning_rat".into(), serde_json::json!(0.1));
        assert!(ppo_config(&o).unwrap_err().starts_with("learning_rat: unknown"));
        let mut o = serde_json::Map::new();
        o.insert("gamma".into(), serde_json::json!(2.0));
        assert!(ppo_config(&o).unwrap_err().starts_with("gamma:"));
    }
}
