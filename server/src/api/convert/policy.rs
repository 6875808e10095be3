//! `prr.v1.Policy` messages: requests into an [`ActionQuery`], its answer into responses.
use prr_engine::space::{Action, ActionSpace};
use prr_proto::v1 as pb;

use super::required;
use crate::serving::actions::{Acted, ActionQuery, Shape, check_finite};
use crate::serving::batcher::Sampling;
use crate::serving::error::{Error, Result};

fn sampling(greedy: bool, seed: Option<u64>) -> Sampling {
    match (greedy, seed) {
        (true, _) => Sampling::Greedy,
        (false, Some(s)) => Sampling::Seeded(s),
        (false, None) => Sampling::Entropy,
    }
}
/// A query of `shape` from the fields both requests have (observations in `r.observations`).
fn query(shape: Shape, r: pb::GetActionsRequest) -> Result<ActionQuery> {
    check_finite(shape.field(), &r.observations)?;
    Ok(ActionQuery {
        model: required("model", r.model)?,
        version: r.version,
        task: required("task", r.task)?,
        observations: r.observations,
        shape,
        sampling: sampling(r.greedy, r.seed),
        include_distribution: r.include_distribution,
    })
}

impl TryFrom<pb::GetActionRequest> for ActionQuery {
    type Error = Error;
    fn try_from(r: pb::GetActionRequest) -> Result<Self> {
        let pb::GetActionRequest { model, version, task, observation, greedy, seed, include_distribution } = r;
        let r = pb::GetActionsRequest {
            model,
            version,
            task,
            observations: observation,
            greedy,
            seed,
            include_distribution,
        };
        query(Shape::One, r)
    }
}

impl TryFrom<pb::GetActionsRequest> for ActionQuery {
    type Error = Error;
    fn try_from(r: pb::GetActionsRequest) -> Result<Self> {
        query(Shape::Many, r)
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
