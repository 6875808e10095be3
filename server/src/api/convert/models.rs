//! `prr.v1.Models` messages: the registry's snapshot, a served version's manifest and the
//! status of a registry change.
use std::collections::HashMap;

use prr_engine::artifact::Provenance;
use prr_engine::space::ActionSpace;
use prr_proto::v1 as pb;

use crate::serving::registry::{Failure, ModelStatus, ServedModel, Snapshot};

pub fn action_space(s: ActionSpace) -> pb::ActionSpace {
    let kind = match s {
        ActionSpace::Discrete { n } => pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: n as u32 }),
        ActionSpace::Continuous { dim } => pb::action_space::Kind::Continuous(pb::ContinuousSpace { dim: dim as u32 }),
    };
    pb::ActionSpace { kind: Some(kind) }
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
            // Relative to the models root: the server's own folders are not the caller's business.
            path: format!("{}/{}", served.name(), served.version()),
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
        hyperparameters: Some(prr_proto::json::to_value(&p.hyperparameters)),
        git_revision: p.git_revision.clone(),
        created_unix: p.created_unix,
        notes: p.notes.clone(),
    }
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
