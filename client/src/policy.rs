//! The policy calls (`prr.v1.Policy`): an action of a served task for an observation. The action
//! calls are retried on another replica ([`crate::retry`]); a `StreamActions` session is an
//! [`ActionStream`], which re-opens on another replica.
use std::sync::Arc;

use prr_proto::v1 as pb;
use prr_proto::v1::policy_client::PolicyClient;
use prr_types::space::Action;

use crate::retry::{Counters, RetryPolicy};
use crate::stream::ActionStream;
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

/// A client of `prr.v1.Policy` that sends the token and retries action calls; its clones share
/// the retry counters.
#[derive(Clone, Debug)]
pub struct Policy {
    client: PolicyClient<AuthedChannel>,
    retry: RetryPolicy,
    counters: Arc<Counters>,
}

impl Policy {
    /// Connects to `remote`.
    pub async fn connect(remote: &Remote) -> anyhow::Result<Policy> {
        Ok(Policy::new(remote.connect().await?))
    }

    /// A client over `channel`.
    pub fn new(channel: AuthedChannel) -> Policy {
        Policy {
            client: PolicyClient::new(channel).max_decoding_message_size(64 << 20),
            retry: RetryPolicy::default(),
            counters: Arc::default(),
        }
    }

    /// The same client with another retry policy.
    pub fn with_retry(mut self, retry: RetryPolicy) -> Policy {
        self.retry = retry;
        self
    }

    /// The same client counting into `counters` (e.g. one set shared by several channels).
    pub fn with_counters(mut self, counters: Arc<Counters>) -> Policy {
        self.counters = counters;
        self
    }

    /// What the retries did so far.
    pub fn counters(&self) -> &Arc<Counters> {
        &self.counters
    }

    /// The generated client, without retries.
    pub fn client(&mut self) -> &mut PolicyClient<AuthedChannel> {
        &mut self.client
    }

    /// `GetAction`, retried on another replica when one is unavailable.
    pub async fn get_action(&self, request: pb::GetActionRequest) -> Result<pb::GetActionResponse, tonic::Status> {
        self.retry
            .run(&self.counters, |left| {
                let mut client = self.client.clone();
                let mut request = tonic::Request::new(request.clone());
                request.set_timeout(left);
                async move { client.get_action(request).await.map(tonic::Response::into_inner) }
            })
            .await
    }

    /// `GetActions`, retried on another replica when one is unavailable.
    pub async fn get_actions(&self, request: pb::GetActionsRequest) -> Result<pb::GetActionsResponse, tonic::Status> {
        self.retry
            .run(&self.counters, |left| {
                let mut client = self.client.clone();
                let mut request = tonic::Request::new(request.clone());
                request.set_timeout(left);
                async move { client.get_actions(request).await.map(tonic::Response::into_inner) }
            })
            .await
    }

    /// A `StreamActions` session, opened by its first request.
    pub fn stream(&self) -> ActionStream {
        ActionStream::new(self.client.clone(), self.retry, self.counters.clone())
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
        let r = self.get_action(request).await.map_err(|s| status_error("GetAction", s))?;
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
