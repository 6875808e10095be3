//! Conversions between `prr.v1` messages and domain types: `TryFrom` for requests (checking what
//! needs no model), `From` for answers.
use std::collections::HashMap;

use prr_engine::artifact::Provenance;
use prr_engine::space::{Action, ActionSpace};
use prr_proto::v1 as pb;

use crate::actions::{Acted, ActionQuery, Shape, check_finite};
use crate::batcher::Sampling;
use crate::error::{Result, ServeError};
use crate::registry::{Failure, ModelStatus, ServedModel, Snapshot};

fn sampling(greedy: bool, seed: Option<u64>) -> Sampling {
    match (greedy, seed) {
        (true, _) => Sampling::Greedy,
        (false, Some(s)) => Sampling::Seeded(s),
        (false, None) => Sampling::Entropy,
    }
}

fn required(field: &str, value: String) -> Result<String> {
    if value.is_empty() { Err(ServeError::invalid(field, "is required")) } else { Ok(value) }
}

impl TryFrom<pb::GetActionRequest> for ActionQuery {
    type Error = ServeError;
    fn try_from(r: pb::GetActionRequest) -> Result<Self> {
        check_finite("observation", &r.observation)?;
        Ok(ActionQuery {
            model: required("model", r.model)?,
            version: r.version,
            task: required("task", r.task)?,
            observations: r.observation,
            shape: Shape::One,
            sampling: sampling(r.greedy, r.seed),
            include_distribution: r.include_distribution,
        })
    }
}

impl TryFrom<pb::GetActionsRequest> for ActionQuery {
    type Error = ServeError;
    fn try_from(r: pb::GetActionsRequest) -> Result<Self> {
        check_finite("observations", &r.observations)?;
        Ok(ActionQuery {
            model: required("model", r.model)?,
            version: r.version,
            task: required("task", r.task)?,
            observations: r.observations,
            shape: Shape::Many,
            sampling: sampling(r.greedy, r.seed),
            include_distribution: r.include_distribution,
        })
    }
}

// Engine and proto types are both foreign here, so these conversions are functions.

/// An engine action as a message.
pub fn action(a: &Action) -> pb::Action {
    let kind = match a {
        // Discrete spaces are far smaller than 2^32 actions.
        Action::Discrete(i) => pb::action::Kind::Discrete(*i as u32),
        Action::Continuous(v) => pb::action::Kind::Continuous(pb::ContinuousAction { values: v.clone() }),
    };
    pb::Action { kind: Some(kind) }
}

/// An action space as a message.
pub fn action_space(s: ActionSpace) -> pb::ActionSpace {
    let kind = match s {
        ActionSpace::Discrete { n } => pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: n as u32 }),
        ActionSpace::Continuous { dim } => pb::action_space::Kind::Continuous(pb::ContinuousSpace { dim: dim as u32 }),
    };
    pb::ActionSpace { kind: Some(kind) }
}

impl Acted {
    /// The distribution of each row, when they were asked for.
    fn distributions(&self) -> Vec<pb::Distribution> {
        let Some(combined) = &self.rows.combined else { return Vec::new() };
        let width = self.action_space.output_size().max(1);
        combined
            .chunks_exact(width)
            .map(|row| {
                let kind = match self.action_space {
                    ActionSpace::Discrete { .. } => {
                        pb::distribution::Kind::Categorical(pb::Categorical { logits: row.to_vec() })
                    }
                    ActionSpace::Continuous { .. } => pb::distribution::Kind::Gaussian(pb::Gaussian {
                        mean: row.to_vec(),
                        log_std: self.log_std.clone().unwrap_or_default(),
                    }),
                };
                pb::Distribution { kind: Some(kind) }
            })
            .collect()
    }
}

impl From<Acted> for pb::GetActionResponse {
    fn from(a: Acted) -> Self {
        let distribution = a.distributions().into_iter().next();
        pb::GetActionResponse {
            action: a.rows.actions.first().map(action),
            log_prob: a.rows.log_probs.first().copied().unwrap_or(f32::NEG_INFINITY),
            version: a.version,
            weights: a.weights,
            distribution,
        }
    }
}

impl From<Acted> for pb::GetActionsResponse {
    fn from(a: Acted) -> Self {
        let distributions = a.distributions();
        pb::GetActionsResponse {
            actions: a.rows.actions.iter().map(action).collect(),
            log_probs: a.rows.log_probs,
            version: a.version,
            weights: a.weights,
            distributions,
        }
    }
}

impl From<&Snapshot> for pb::ListModelsResponse {
    fn from(s: &Snapshot) -> Self {
        let models = s
            .models
            .iter()
            .filter_map(|(name, versions)| {
                let latest = versions.values().next_back()?;
                let stack = &latest.model.stack;
                Some(pb::ModelSummary {
                    name: name.clone(),
                    latest_version: latest.version(),
                    versions: versions.keys().copied().collect(),
                    tasks: stack.tasks.iter().map(|t| t.name.clone()).collect(),
                    observation_size: stack.observation_size as u32,
                    action_space: Some(action_space(stack.action_space)),
                    module_count: stack.modules.len() as u32,
                })
            })
            .collect();
        pb::ListModelsResponse { models }
    }
}

/// A served version and whether it is its model's latest.
pub struct Manifest<'a> {
    /// The version.
    pub model: &'a ServedModel,
    /// Whether it is the latest.
    pub latest: bool,
}

impl From<Manifest<'_>> for pb::GetModelResponse {
    fn from(m: Manifest<'_>) -> Self {
        let served = m.model;
        let stack = &served.model.stack;
        let mut levels: Vec<pb::Level> = Vec::new();
        for (index, module) in stack.modules.iter().enumerate() {
            let pb_module = pb::Module {
                id: module.id.clone(),
                level: module.level,
                mask: module.mask.clone(),
                hidden_sizes: module.mlp.hidden_sizes().into_iter().map(|h| h as u32).collect(),
                activation: format!("{:?}", module.mlp.activation).to_lowercase(),
                parameter_count: module.mlp.parameter_count() as u64,
                index: index as u32,
            };
            match levels.iter_mut().find(|l| l.level == module.level) {
                Some(l) => l.modules.push(pb_module),
                None => levels.push(pb::Level { level: module.level, modules: vec![pb_module] }),
            }
        }
        levels.sort_by_key(|l| l.level);
        pb::GetModelResponse {
            name: served.name().to_string(),
            version: served.version(),
            latest: m.latest,
            observation_size: stack.observation_size as u32,
            action_space: Some(action_space(stack.action_space)),
            levels,
            tasks: stack
                .tasks
                .iter()
                .zip(&served.head.tasks)
                .map(|(t, w)| pb::Task {
                    name: t.name.clone(),
                    weights: t.weights.clone(),
                    normalised_weights: w.w_hat.clone(),
                    log_std: t.log_std.clone().unwrap_or_default(),
                })
                .collect(),
            provenance: Some(provenance(&served.model.provenance)),
            path: served.dir.display().to_string(),
            module_order: stack.modules.iter().map(|m| m.id.clone()).collect(),
        }
    }
}

/// A model's provenance as a message.
pub fn provenance(p: &Provenance) -> pb::Provenance {
    pb::Provenance {
        environments: p
            .environments
            .iter()
            .map(|(task, env)| {
                let params: HashMap<String, String> = env.params.clone().into_iter().collect();
                (task.clone(), pb::Environment { id: env.id.clone(), params })
            })
            .collect(),
        episodes: p.episodes.clone().into_iter().collect(),
        seeds: p.seeds.clone(),
        hyperparameters: Some(json_value(&p.hyperparameters)),
        git_revision: p.git_revision.clone(),
        created_unix: p.created_unix,
        notes: p.notes.clone(),
    }
}

/// A JSON value as a `google.protobuf.Value`.
pub fn json_value(v: &serde_json::Value) -> prost_types::Value {
    use prost_types::value::Kind;
    let kind = match v {
        serde_json::Value::Null => Kind::NullValue(0),
        serde_json::Value::Bool(b) => Kind::BoolValue(*b),
        serde_json::Value::Number(n) => Kind::NumberValue(n.as_f64().unwrap_or(f64::NAN)),
        serde_json::Value::String(s) => Kind::StringValue(s.clone()),
        serde_json::Value::Array(a) => {
            Kind::ListValue(prost_types::ListValue { values: a.iter().map(json_value).collect() })
        }
        serde_json::Value::Object(o) => Kind::StructValue(json_struct(o)),
    };
    prost_types::Value { kind: Some(kind) }
}

/// A JSON object as a `google.protobuf.Struct`; the inverse of [`struct_json`].
pub fn json_struct(o: &serde_json::Map<String, serde_json::Value>) -> prost_types::Struct {
    prost_types::Struct { fields: o.iter().map(|(k, v)| (k.clone(), json_value(v))).collect() }
}

/// A `google.protobuf.Value` as JSON. Whole numbers become JSON integers, so that they fill
/// integer fields (`google.protobuf.Struct` has only doubles); a non-finite number is refused.
pub fn value_json(v: &prost_types::Value) -> Result<serde_json::Value, String> {
    use prost_types::value::Kind;
    Ok(match &v.kind {
        None | Some(Kind::NullValue(_)) => serde_json::Value::Null,
        Some(Kind::BoolValue(b)) => serde_json::Value::Bool(*b),
        Some(Kind::NumberValue(x)) if !x.is_finite() => return Err(format!("{x} is not a finite number")),
        Some(Kind::NumberValue(x)) if x.fract() == 0.0 && x.abs() < 9.0e15 => {
            serde_json::Value::Number(serde_json::Number::from(*x as i64))
        }
        Some(Kind::NumberValue(x)) => {
            serde_json::Number::from_f64(*x).map_or(serde_json::Value::Null, serde_json::Value::Number)
        }
        Some(Kind::StringValue(s)) => serde_json::Value::String(s.clone()),
        Some(Kind::ListValue(l)) => {
            serde_json::Value::Array(l.values.iter().map(value_json).collect::<Result<_, _>>()?)
        }
        Some(Kind::StructValue(s)) => serde_json::Value::Object(struct_json(s)?),
    })
}

/// A `google.protobuf.Struct` as a JSON object; see [`value_json`].
pub fn struct_json(s: &prost_types::Struct) -> Result<serde_json::Map<String, serde_json::Value>, String> {
    let mut out = serde_json::Map::new();
    for (k, v) in &s.fields {
        out.insert(k.clone(), value_json(v).map_err(|e| format!("{k}: {e}"))?);
    }
    Ok(out)
}

impl From<Failure> for pb::LoadFailure {
    fn from(f: Failure) -> Self {
        pb::LoadFailure { version: f.version, reason: f.reason }
    }
}

impl From<ModelStatus> for pb::ModelStatus {
    fn from(s: ModelStatus) -> Self {
        pb::ModelStatus {
            latest_version: s.latest(),
            name: s.name,
            versions: s.versions,
            loaded: s.loaded,
            failures: s.failures.into_iter().map(Into::into).collect(),
        }
    }
}
