//! What a training job is asked to do: a [`Submission`] (the request, as the API converts it)
//! is validated into a [`JobSpec`] (stored with the job), with the field and the reason for
//! every bad one.
use std::collections::BTreeSet;

use prr_engine::algo::{self, MaskPhase, TransferKind};
use prr_engine::artifact;
use prr_engine::env::EnvSpec;
use prr_engine::env::remote::{self, RemoteSpec};
use prr_engine::ppo::{self, Budget, PpoConfig, TaskEnv};
use prr_engine::space::ActionSpace;
use prr_engine::stack::Stack;
use serde::{Deserialize, Serialize};

use super::error::{Error, Result};
use super::hyperparameters::{self, ppo_config};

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
    /// Whether the job writes the next version of its base model (the base stays as it was).
    pub fn extends_base(self) -> bool {
        matches!(self, Kind::Transfer(TransferKind::Residual | TransferKind::WeightsOnly))
    }
}

/// A task of an acquisition, as submitted.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TaskRequest {
    /// The task's name.
    pub name: String,
    /// Its environment (an unchecked id and parameters).
    pub environment: Option<EnvSpec>,
}

/// A job as submitted, not yet validated: the fields of `SubmitJobRequest` in domain types.
#[derive(Clone, Debug, PartialEq)]
pub struct Submission {
    /// What to do.
    pub kind: Kind,
    /// The model reused (transfer kinds).
    pub base_model: String,
    /// Its version; 0 for latest.
    pub base_version: u32,
    /// The new task's environment (transfer kinds).
    pub environment: Option<EnvSpec>,
    /// The new task's name (transfer kinds).
    pub task: String,
    /// The episode budget (transfer kinds).
    pub episodes: u64,
    /// The seed.
    pub seed: u64,
    /// PPO hyperparameter overrides.
    pub hyperparameters: serde_json::Map<String, serde_json::Value>,
    /// The model to write.
    pub model: String,
    /// The task set (ACQUIRE).
    pub tasks: Vec<TaskRequest>,
    /// The masks (ACQUIRE).
    pub masks: Vec<Mask>,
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
    /// The PPO hyperparameters resolved at submission (the defaults of the job's action space
    /// with the overrides, every field; [`hyperparameters::to_stored`]): the job runs and
    /// resumes with them whatever the defaults of a later prrd. Missing in jobs that a prrd
    /// before this field stored (see [`JobSpec::ppo_config_resuming`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ppo: Option<serde_json::Value>,
    /// The model written.
    pub model: String,
    /// The task set (ACQUIRE).
    pub tasks: Vec<TaskEnv>,
    /// The masks (ACQUIRE).
    pub masks: Vec<Mask>,
}

impl JobSpec {
    /// The PPO hyperparameters the job runs with: those stored at submission, or, for a job
    /// stored without them, today's defaults of its action space with its overrides.
    pub fn ppo_config(&self) -> Result<PpoConfig, String> {
        self.ppo_config_resuming(None)
    }

    /// [`ppo_config`](Self::ppo_config) for a run that resumes from `resume`: a job stored
    /// without its hyperparameters takes the defaults (today's or an earlier release's) its
    /// checkpoint was taken with, or is refused with the reason
    /// ([`hyperparameters::for_unstored`]).
    pub fn ppo_config_resuming(&self, resume: Option<&ppo::Checkpoint>) -> Result<PpoConfig, String> {
        match &self.ppo {
            Some(stored) => hyperparameters::from_stored(stored),
            None => hyperparameters::for_unstored(&self.hyperparameters, self.action_space(), resume),
        }
    }

    /// The action space of the job's (first) task, when it names one.
    fn action_space(&self) -> Option<ActionSpace> {
        let first = self.task.as_ref().or(self.tasks.first());
        first.and_then(|t| t.env.spaces().ok()).map(|(_, space)| space)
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

    /// The names of the tasks the job trains into its model.
    pub fn new_tasks(&self) -> impl Iterator<Item = &str> {
        self.task.iter().chain(&self.tasks).map(|t| t.name.as_str())
    }

    /// Episode budgets of the phases, in order.
    pub fn phase_budgets(&self) -> Vec<u64> {
        match self.kind {
            Kind::Acquire => self.masks.iter().map(|m| m.episodes).collect(),
            Kind::Transfer(_) => vec![self.episodes],
        }
    }
}

/// Limits that validation applies.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    /// Largest episode budget of a job (or of one mask).
    pub max_episodes: u64,
    /// Largest memory a job may need by the engine's estimate, in bytes.
    pub max_memory_bytes: u64,
    /// Most game instances attached to one job (a remote job's rollouts are this wide at most).
    pub max_remote_instances: usize,
}

/// What validation needs to know about served models: the stack of `name` at `version`
/// (0 = latest), with the version resolved, or [`Error::BaseModel`].
pub trait Models {
    /// The stack and its version.
    fn stack(&self, name: &str, version: u32) -> Result<(Stack, u32)>;
}

/// The known environments, for messages.
fn known_environments() -> String {
    use prr_engine::env::{cartpole, fetch_the_key, pendulum};
    format!("{}, {}, {}, {}", fetch_the_key::ID, cartpole::ID, pendulum::ID, remote::ID)
}

/// An engine parameter error as a field of `field`'s parameters.
fn env_param(field: &str, e: prr_engine::Error) -> Error {
    match e {
        prr_engine::Error::InvalidParameter { name, reason } => {
            Error::invalid(format!("{field}.params.{name}"), reason)
        }
        other => Error::invalid(field, other),
    }
}

fn env_spec(field: &str, e: Option<&EnvSpec>) -> Result<EnvSpec> {
    let spec = e.ok_or_else(|| Error::invalid(field, "is required"))?;
    if spec.id.is_empty() {
        return Err(Error::invalid(format!("{field}.id"), "is required"));
    }
    if spec.is_remote() {
        RemoteSpec::from_params(&spec.params).map_err(|e| env_param(field, e))?;
        return Ok(spec.clone());
    }
    match spec.make() {
        Ok(_) => Ok(spec.clone()),
        Err(prr_engine::Error::UnknownEnvironment(id)) => {
            Err(Error::NotFound(format!("`{field}.id`: unknown environment `{id}`; known: {}", known_environments())))
        }
        Err(prr_engine::Error::InvalidParameter { name, reason }) => {
            Err(Error::invalid(format!("{field}.params.{name}"), reason))
        }
        Err(other) => Err(Error::invalid(field, other)),
    }
}

/// A remote environment with its spaces written into its parameters: the base model's (a size
/// given must be the same), or, for a job that builds its network from nothing, those it names.
/// Other environments are returned as they are.
fn remote_spaces(field: &str, env: EnvSpec, base: Option<&Stack>) -> Result<EnvSpec> {
    if !env.is_remote() {
        return Ok(env);
    }
    let r = RemoteSpec::from_params(&env.params).map_err(|e| env_param(field, e))?;
    let (o, a) = match base.filter(|s| !s.modules.is_empty()) {
        Some(stack) => {
            let (o, a) = (stack.observation_size, stack.action_space);
            if r.observation_size.is_some_and(|x| x != o) || r.action_space.is_some_and(|x| x != a) {
                return Err(Error::FailedPrecondition(format!(
                    "`{field}`: remote environment `{}` names observation_size {} and {:?}; the base model has \
                     observation_size {o} and {a:?}",
                    r.name,
                    r.observation_size.map_or("(none)".to_string(), |x| x.to_string()),
                    r.action_space,
                )));
            }
            (o, a)
        }
        None => r.spaces().map_err(|e| env_param(field, e))?,
    };
    Ok(r.with_spaces(o, a))
}

fn budget(field: &str, episodes: u64, limits: Limits) -> Result<u64> {
    if episodes == 0 {
        return Err(Error::invalid(field, "must be at least 1"));
    }
    if episodes > limits.max_episodes {
        return Err(Error::invalid(
            field,
            format!("{episodes} is above the daemon's maximum of {}", limits.max_episodes),
        ));
    }
    Ok(episodes)
}

fn model_name(field: &str, name: &str) -> Result<String> {
    artifact::validate_name(name).map_err(|e| Error::invalid(field, e))?;
    Ok(name.to_string())
}

/// An engine precondition failure: spaces or tasks that do not fit.
fn precondition(e: prr_engine::Error) -> Error {
    match e {
        prr_engine::Error::InvalidParameter { name, reason } => Error::invalid(name, reason),
        prr_engine::Error::UnknownEnvironment(id) => Error::NotFound(format!("unknown environment `{id}`")),
        other => Error::FailedPrecondition(other.to_string()),
    }
}

/// Validates a submission into a spec.
pub fn validate(r: &Submission, models: &dyn Models, limits: Limits) -> Result<JobSpec> {
    ppo_config(&r.hyperparameters, None).map_err(|e| {
        let (field, reason) = e.split_once(": ").unwrap_or(("", &e));
        Error::invalid(format!("hyperparameters.{field}"), reason)
    })?;
    let mut spec = JobSpec {
        kind: r.kind,
        base_model: String::new(),
        base_version: 0,
        task: None,
        episodes: 0,
        seed: r.seed,
        hyperparameters: r.hyperparameters.clone(),
        ppo: None,
        model: String::new(),
        tasks: vec![],
        masks: vec![],
    };
    let modules = match r.kind {
        Kind::Acquire => {
            validate_acquisition(r, models, limits, &mut spec)?;
            spec.masks.len()
        }
        Kind::Transfer(t) => validate_transfer(r, t, models, limits, &mut spec)?,
    };
    fits_in_memory(&spec, modules, limits)?;
    let resolved = spec.ppo_config().map_err(|e| Error::invalid("hyperparameters", e))?;
    spec.ppo = Some(hyperparameters::to_stored(&resolved).map_err(|e| Error::invalid("hyperparameters", e))?);
    Ok(spec)
}

/// The engine's estimate of the job's memory ([`PpoConfig::memory_estimate_bytes`]) against
/// the daemon's `--max-job-memory-mb`: the job shares the machine with serving.
fn fits_in_memory(spec: &JobSpec, modules: usize, limits: Limits) -> Result<()> {
    let Some(first) = spec.task.as_ref().or(spec.tasks.first()) else { return Ok(()) };
    let (observation_size, action_space) = first.env.spaces().map_err(precondition)?;
    let mut cfg = spec.ppo_config().map_err(|e| Error::invalid("hyperparameters", e))?;
    if first.env.is_remote() {
        // As many instances as may attach step in one rollout.
        cfg.num_envs = limits.max_remote_instances;
    }
    let bytes = cfg.memory_estimate_bytes(observation_size, action_space.output_size(), modules);
    if bytes > limits.max_memory_bytes {
        return Err(Error::ResourceExhausted(format!(
            "the job needs about {} MiB by the engine's estimate (num_envs x num_steps rows, hidden sizes, \
             minibatches); the daemon's max_job_memory_mb is {} MiB",
            bytes.div_ceil(1 << 20),
            limits.max_memory_bytes >> 20
        )));
    }
    Ok(())
}

/// ACQUIRE: a model name, tasks and masks, no base.
fn validate_acquisition(r: &Submission, models: &dyn Models, limits: Limits, spec: &mut JobSpec) -> Result<()> {
    for (field, set) in [("base_model", !r.base_model.is_empty()), ("task", !r.task.is_empty())] {
        if set {
            return Err(Error::invalid(field, "is not used by ACQUIRE (give `tasks` and `masks`)"));
        }
    }
    if r.model.is_empty() {
        return Err(Error::invalid("model", "ACQUIRE needs the name of the model to write"));
    }
    spec.model = model_name("model", &r.model)?;
    spec.tasks = acquisition_tasks(&r.tasks)?;
    spec.masks = acquisition_masks(&r.masks, &spec.tasks, limits)?;
    same_spaces(&spec.tasks)?;
    replaces_nothing(models, spec)
}

/// A job that writes a whole new stack (ACQUIRE, FINETUNE_L0, PPO_SCRATCH) into a served model
/// name must have that model's spaces and tasks: its version would become latest and the
/// tasks it lacks would vanish from it.
fn replaces_nothing(models: &dyn Models, spec: &JobSpec) -> Result<()> {
    // Not served (or not loadable): nothing to lose.
    let Ok((latest, version)) = models.stack(&spec.model, 0) else { return Ok(()) };
    let Some(first) = spec.task.as_ref().or(spec.tasks.first()) else { return Ok(()) };
    let (observation_size, action_space) = first.env.spaces().map_err(precondition)?;
    let theirs: BTreeSet<&str> = latest.tasks.iter().map(|t| t.name.as_str()).collect();
    let ours: BTreeSet<&str> = spec.new_tasks().collect();
    let spaces = observation_size == latest.observation_size && action_space == latest.action_space;
    if spaces && theirs == ours {
        return Ok(());
    }
    let what = if spaces { "other tasks" } else { "other observation or action spaces" };
    Err(Error::FailedPrecondition(format!(
        "model `{}` is served (version {version}) with {what} (tasks: {}); this job would write its next \
         version without them: give another `model`",
        spec.model,
        theirs.into_iter().collect::<Vec<_>>().join(", ")
    )))
}

/// The task set of an acquisition: named once each, with valid environments.
fn acquisition_tasks(tasks: &[TaskRequest]) -> Result<Vec<TaskEnv>> {
    if tasks.is_empty() {
        return Err(Error::invalid("tasks", "ACQUIRE needs at least one task"));
    }
    let mut names = BTreeSet::new();
    let mut out = Vec::with_capacity(tasks.len());
    for (i, t) in tasks.iter().enumerate() {
        if t.name.is_empty() {
            return Err(Error::invalid(format!("tasks[{i}].name"), "is required"));
        }
        // Task names travel like model names (manifests, metrics, logs): the same rules.
        artifact::validate_name(&t.name)
            .map_err(|e| Error::invalid(format!("tasks[{i}].name"), e.replace("model name", "task name")))?;
        if !names.insert(t.name.clone()) {
            return Err(Error::invalid(format!("tasks[{i}].name"), format!("`{}` is given twice", t.name)));
        }
        let field = format!("tasks[{i}].environment");
        let env = remote_spaces(&field, env_spec(&field, t.environment.as_ref())?, None)?;
        out.push(TaskEnv { name: t.name.clone(), env });
    }
    // One batch steps a phase: games, or built-in environments, not both.
    if let Some(i) = out.iter().position(|t| t.env.is_remote() != out[0].env.is_remote()) {
        return Err(Error::invalid(
            format!("tasks[{i}].environment"),
            "an acquisition's tasks are all on remote environments or none is",
        ));
    }
    Ok(out)
}

/// The masks of an acquisition, coarse to fine: L0 first, then levels that never decrease, each
/// selecting known tasks within the episode limit.
fn acquisition_masks(masks: &[Mask], tasks: &[TaskEnv], limits: Limits) -> Result<Vec<Mask>> {
    if masks.is_empty() {
        return Err(Error::invalid("masks", "ACQUIRE needs at least one mask"));
    }
    let mut out = Vec::with_capacity(masks.len());
    for (i, m) in masks.iter().enumerate() {
        let field = format!("masks[{i}]");
        if i == 0 && m.level != 0 {
            return Err(Error::invalid(format!("{field}.level"), "the first mask trains L0: its level must be 0"));
        }
        if i > 0 && (m.level == 0 || m.level < masks[i - 1].level) {
            return Err(Error::invalid(
                format!("{field}.level"),
                "levels after the first mask are at least 1 and never decrease (coarse to fine)",
            ));
        }
        if m.tasks.is_empty() {
            return Err(Error::invalid(format!("{field}.tasks"), "the mask selects no task"));
        }
        if let Some(t) = m.tasks.iter().find(|t| !tasks.iter().any(|k| &k.name == *t)) {
            return Err(Error::invalid(format!("{field}.tasks"), format!("`{t}` is not in `tasks`")));
        }
        let episodes = budget(&format!("{field}.episodes"), m.episodes, limits)?;
        out.push(Mask { level: m.level, tasks: m.tasks.clone(), episodes });
    }
    Ok(out)
}

/// Every task must have the first one's spaces: one stack serves them all.
fn same_spaces(tasks: &[TaskEnv]) -> Result<()> {
    let (observation_size, action_space) = tasks[0].env.spaces().map_err(precondition)?;
    for t in &tasks[1..] {
        let (o, a) = t.env.spaces().map_err(precondition)?;
        if o != observation_size || a != action_space {
            return Err(Error::FailedPrecondition(format!(
                "task `{}` has other observation or action spaces than task `{}`",
                t.name, tasks[0].name
            )));
        }
    }
    Ok(())
}

/// The transfer kinds and baselines: a new task and its budget on a served base (optional for
/// PPO_SCRATCH) that it fits.
/// Returns the number of modules the job trains with (for its memory estimate).
fn validate_transfer(
    r: &Submission,
    t: TransferKind,
    models: &dyn Models,
    limits: Limits,
    spec: &mut JobSpec,
) -> Result<usize> {
    if !r.tasks.is_empty() || !r.masks.is_empty() {
        return Err(Error::invalid("tasks", "only ACQUIRE takes `tasks` and `masks`"));
    }
    if r.task.is_empty() {
        return Err(Error::invalid("task", "the new task's name is required"));
    }
    let env = env_spec("environment", r.environment.as_ref())?;
    let mut task = TaskEnv { name: r.task.clone(), env };
    spec.episodes = budget("episodes", r.episodes, limits)?;
    let mut modules = 1;
    if r.base_model.is_empty() {
        if t != TransferKind::Scratch {
            return Err(Error::invalid("base_model", "is required for this kind"));
        }
        task.env = remote_spaces("environment", task.env, None)?;
    } else {
        let (stack, version) = models.stack(&r.base_model, r.base_version)?;
        spec.base_model = r.base_model.clone();
        spec.base_version = version;
        task.env = remote_spaces("environment", task.env, Some(&stack))?;
        check_base_fits(&stack, t, &task, spec)?;
        modules = match t {
            TransferKind::Residual => stack.modules.len() + 1,
            TransferKind::WeightsOnly => stack.modules.len(),
            TransferKind::FinetuneL0 | TransferKind::Scratch => 1,
        };
    }
    spec.model = transfer_model_name(r, t, &task, spec)?;
    spec.task = Some(task);
    if !spec.kind.extends_base() {
        replaces_nothing(models, spec)?;
    }
    Ok(modules)
}

/// Whether the new task can use the base stack as the kind needs.
fn check_base_fits(stack: &Stack, t: TransferKind, task: &TaskEnv, spec: &JobSpec) -> Result<()> {
    match t {
        TransferKind::Scratch => Ok(()),
        TransferKind::FinetuneL0 if !stack.modules.iter().any(|m| m.level == 0) => {
            Err(Error::FailedPrecondition("the base model has no L0 module".into()))
        }
        _ => algo::check_new_task(stack, task).map_err(|e| match e {
            prr_engine::Error::FailedPrecondition(m) => Error::FailedPrecondition(format!(
                "base model `{}` version {}: {m}",
                spec.base_model, spec.base_version
            )),
            other => precondition(other),
        }),
    }
}

/// The model a transfer writes: the base's next version, the name given, or
/// `<base or task>-l0-only` / `-scratch` for the baselines.
fn transfer_model_name(r: &Submission, t: TransferKind, task: &TaskEnv, spec: &JobSpec) -> Result<String> {
    if spec.kind.extends_base() {
        if !r.model.is_empty() && r.model != r.base_model {
            return Err(Error::invalid(
                "model",
                "TRANSFER_RESIDUAL and TRANSFER_WEIGHTS write the base model's next version; leave it empty",
            ));
        }
        return Ok(spec.base_model.clone());
    }
    if !r.model.is_empty() {
        return model_name("model", &r.model);
    }
    let stem = if spec.base_model.is_empty() { task.name.as_str() } else { spec.base_model.as_str() };
    let suffix = if t == TransferKind::FinetuneL0 { "l0-only" } else { "scratch" };
    model_name("model", &format!("{stem}-{suffix}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_transfer_on_a_remote_environment_takes_the_base_models_spaces_and_their_defaults() {
        let mut base = Stack::new(3, ActionSpace::Continuous { dim: 2 });
        base.tasks.push(prr_engine::stack::Task { name: "a".into(), weights: vec![], log_std: None });
        let mut rng = <prr_engine::env::Rng as rand::SeedableRng>::seed_from_u64(1);
        base.push_module(prr_engine::stack::Module {
            level: 0,
            id: "L0".into(),
            mask: vec!["a".into()],
            mlp: prr_engine::mlp::Mlp::orthogonal(&[3, 4, 2], 1.0, prr_engine::mlp::Activation::Tanh, &mut rng),
        });
        // The game's environment names no spaces: the base model's are written in.
        let env = EnvSpec::new(remote::ID).with("name", "arena");
        let env = remote_spaces("environment", env, Some(&base)).unwrap();
        assert_eq!(env.spaces().unwrap(), (3, ActionSpace::Continuous { dim: 2 }));
        let spec = JobSpec {
            kind: Kind::Transfer(TransferKind::Residual),
            base_model: "m".into(),
            base_version: 1,
            task: Some(TaskEnv { name: "b".into(), env }),
            episodes: 10,
            seed: 1,
            hyperparameters: Default::default(),
            ppo: None,
            model: "m".into(),
            tasks: vec![],
            masks: vec![],
        };
        assert_eq!(spec.ppo_config().unwrap(), PpoConfig::continuous());
        // Spaces that differ from the base model's are refused, naming both.
        let wrong = EnvSpec::new(remote::ID).with("name", "arena").with("action_dim", 3);
        match remote_spaces("environment", wrong, Some(&base)) {
            Err(Error::FailedPrecondition(m)) => {
                assert!(m.contains("Continuous { dim: 3 }") && m.contains("dim: 2"), "{m}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn acquisition_task_names_follow_the_model_name_rules() {
        let env = EnvSpec { id: prr_engine::env::cartpole::ID.into(), params: Default::default() };
        let task = |name: &str| TaskRequest { name: name.into(), environment: Some(env.clone()) };
        assert!(acquisition_tasks(&[task("key1"), task("pole.2_b-c")]).is_ok());
        for bad in ["Key1", "../etc", "a b", "-x", &"k".repeat(65)] {
            match acquisition_tasks(&[task(bad)]) {
                Err(Error::InvalidArgument { field, reason }) => {
                    assert_eq!(field, "tasks[0].name");
                    assert!(reason.contains("task name"), "{bad}: {reason}");
                }
                other => panic!("{bad}: {other:?}"),
            }
        }
    }
}
