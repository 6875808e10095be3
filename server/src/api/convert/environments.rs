//! `prr.v1.Environments` messages to and from the domain messages of `remote`.
use prr_engine::space::ActionSpace;
use prr_proto::v1 as pb;
use tonic::Status;

use super::policy::action;
use crate::api::status::ApiError;
use crate::remote::session::Inbound;
use crate::remote::{
    self, AttachRequest, Attached, Error, FromGame, InstanceStep, PROTOCOL_VERSIONS, Reset, StepReply, Target, ToGame,
};

/// The action space of an `AttachRequest`.
fn action_space(a: Option<pb::ActionSpace>) -> remote::Result<ActionSpace> {
    match a.and_then(|a| a.kind) {
        Some(pb::action_space::Kind::Discrete(d)) => Ok(ActionSpace::Discrete { n: d.n as usize }),
        Some(pb::action_space::Kind::Continuous(c)) => Ok(ActionSpace::Continuous { dim: c.dim as usize }),
        None => Err(Error::invalid("attach.action_space", "is required")),
    }
}

/// The game's first message, which must be an `AttachRequest`.
pub fn attach_request(m: pb::GameMessage) -> remote::Result<AttachRequest> {
    let Some(pb::game_message::Kind::Attach(r)) = m.kind else {
        return Err(Error::invalid("attach", "the first message of the stream must be an AttachRequest"));
    };
    if !PROTOCOL_VERSIONS.contains(&r.protocol_version) {
        // Checked first (by the hub), before fields that another version may lay out otherwise.
        return Ok(AttachRequest {
            protocol_version: r.protocol_version,
            target: Target::Environment(String::new()),
            task: String::new(),
            observation_size: 0,
            action_space: ActionSpace::Discrete { n: 0 },
            instances: 0,
            client: String::new(),
        });
    }
    let target = match (r.job_id.is_empty(), r.environment.is_empty()) {
        (false, true) => Target::Job(
            r.job_id.parse().map_err(|_| Error::invalid("attach.job_id", format!("`{}` is not a job id", r.job_id)))?,
        ),
        (true, false) => Target::Environment(r.environment),
        (false, false) => return Err(Error::invalid("attach.environment", "give `job_id` or `environment`, not both")),
        (true, true) => {
            return Err(Error::invalid("attach.job_id", "give the job's id or its remote environment's name"));
        }
    };
    let client =
        if r.client_version.is_empty() { r.client_name } else { format!("{} {}", r.client_name, r.client_version) };
    Ok(AttachRequest {
        protocol_version: r.protocol_version,
        target,
        task: r.task,
        observation_size: r.observation_size as usize,
        action_space: action_space(r.action_space)?,
        instances: r.instances,
        client,
    })
}

/// One of the game's later messages (or its stream's error) as the session reads it.
pub fn inbound(m: Result<pb::GameMessage, Status>) -> Inbound {
    let m = match m {
        Ok(m) => m,
        Err(s) => return Inbound::Gone(format!("the stream broke: {}", s.message())),
    };
    Inbound::Message(match m.kind {
        Some(pb::game_message::Kind::Reset(r)) => FromGame::Reset(Reset { observations: r.observations }),
        Some(pb::game_message::Kind::Step(s)) => FromGame::Step(step_reply(s)),
        Some(pb::game_message::Kind::Attach(_)) => {
            FromGame::Unexpected(Error::invalid("attach", "an AttachRequest may only open the stream"))
        }
        None => FromGame::Unexpected(Error::invalid("kind", "is required")),
    })
}

fn step_reply(s: pb::StepBatch) -> StepReply {
    let steps = s
        .steps
        .into_iter()
        .map(|i| InstanceStep {
            observation: i.observation,
            reward: i.reward,
            terminated: i.terminated,
            truncated: i.truncated,
            final_observation: i.final_observation,
        })
        .collect();
    StepReply { batch: s.batch, steps }
}

fn attached(a: Attached) -> pb::Attached {
    pb::Attached {
        protocol_version: PROTOCOL_VERSIONS[PROTOCOL_VERSIONS.len() - 1],
        job_id: a.job_id.to_string(),
        task: a.task,
        connection_id: a.connection_id.to_string(),
        instances: a.instances,
        step_timeout_ms: a.step_timeout.as_millis().min(u32::MAX as u128) as u32,
        max_message_bytes: a.max_message_bytes.min(u32::MAX as usize) as u32,
    }
}

/// What the daemon sends a game, or the status that ends its stream.
pub fn outbound(m: remote::Result<ToGame>) -> Result<pb::TrainerMessage, Status> {
    let kind = match m.map_err(ApiError::from)? {
        ToGame::Attached(a) => pb::trainer_message::Kind::Attached(attached(a)),
        ToGame::Actions { batch, actions, policy_version } => pb::trainer_message::Kind::Actions(pb::ActionBatch {
            batch,
            actions: actions.iter().map(action).collect::<Vec<_>>(),
            policy_version,
        }),
        ToGame::Detached(reason) => pb::trainer_message::Kind::Detached(pb::Detached { reason }),
    };
    Ok(pb::TrainerMessage { kind: Some(kind) })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(job_id: &str, environment: &str, version: u32) -> pb::GameMessage {
        let space = pb::ActionSpace { kind: Some(pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: 2 })) };
        let r = pb::AttachRequest {
            protocol_version: version,
            job_id: job_id.into(),
            environment: environment.into(),
            observation_size: 4,
            action_space: Some(space),
            instances: 8,
            client_name: "cartpole".into(),
            ..Default::default()
        };
        pb::GameMessage { kind: Some(pb::game_message::Kind::Attach(r)) }
    }

    #[test]
    fn attach_requests_are_read_and_checked() {
        let r = attach_request(request("7", "", 1)).unwrap();
        assert_eq!((r.target, r.observation_size, r.instances), (Target::Job(7), 4, 8));
        assert_eq!(attach_request(request("", "duel", 1)).unwrap().target, Target::Environment("duel".into()));
        let field = |m| match attach_request(m) {
            Err(Error::InvalidArgument { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(request("x", "", 1)), "attach.job_id");
        assert_eq!(field(request("", "", 1)), "attach.job_id");
        assert_eq!(field(request("7", "duel", 1)), "attach.environment");
        assert_eq!(field(pb::GameMessage { kind: None }), "attach");
        // Another version passes through to the hub, which names the versions it speaks.
        assert_eq!(attach_request(request("", "", 9)).unwrap().protocol_version, 9);
    }
}
