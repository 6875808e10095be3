//! The policy calls (`prr.v1.Policy`): an action of a served task for an observation.
use prr_proto::v1 as pb;
use prr_proto::v1::policy_client::PolicyClient;
use prr_types::space::Action;

use crate::{AuthedChannel, Remote, status_error};

/// The served policy a call asks: a model, its version (0: the latest) and a task.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Target {
    /// The model's name.
    pub model: String,
    /// The version; 0 means latest.
    pub version: u32,
    /// The task.
    pub task: String,
}

/// What `GetAction` answered.
#[derive(Clone, Debug, PartialEq)]
pub struct Answer {
    /// The action.
    pub action: Action,
    /// Its log-probability under the task's distribution.
    pub log_prob: f32,
    /// The model version that chose it.
    pub version: u32,
}

/// A client of `prr.v1.Policy` that sends the token.
#[derive(Clone, Debug)]
pub struct Policy {
    client: PolicyClient<AuthedChannel>,
}

impl Policy {
    /// Connects to `remote`.
    pub async fn connect(remote: &Remote) -> anyhow::Result<Policy> {
        Ok(Policy::new(remote.connect().await?))
    }

    /// A client over `channel`.
    pub fn new(channel: AuthedChannel) -> Policy {
        Policy { client: PolicyClient::new(channel).max_decoding_message_size(64 << 20) }
    }

    /// The generated client, for the calls this type does not wrap (GetActions, StreamActions).
    pub fn client(&mut self) -> &mut PolicyClient<AuthedChannel> {
        &mut self.client
    }

    /// `GetAction`: the most likely action (`greedy`) or a sample (seeded by `seed`, if given).
    pub async fn act(
        &mut self,
        target: &Target,
        observation: Vec<f32>,
        greedy: bool,
        seed: Option<u64>,
    ) -> anyhow::Result<Answer> {
        let request = pb::GetActionRequest {
            model: target.model.clone(),
            version: target.version,
            task: target.task.clone(),
            observation,
            greedy,
            seed,
            include_distribution: false,
        };
        let r = self.client.get_action(request).await.map_err(|s| status_error("GetAction", s))?.into_inner();
        let action =
            r.action.as_ref().and_then(action).ok_or_else(|| anyhow::anyhow!("GetAction returned no action"))?;
        Ok(Answer { action, log_prob: r.log_prob, version: r.version })
    }
}

/// A `prr.v1.Action` as an [`Action`]; `None` when it holds neither kind.
pub fn action(a: &pb::Action) -> Option<Action> {
    match &a.kind {
        Some(pb::action::Kind::Discrete(i)) => Some(Action::Discrete(*i as usize)),
        Some(pb::action::Kind::Continuous(c)) => Some(Action::Continuous(c.values.clone())),
        None => None,
    }
}
