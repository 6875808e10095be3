//! `prr.v1.Training` messages: a `SubmitJobRequest` into a [`Submission`], job records,
//! progress and states into messages, ids and state filters from requests.
use std::collections::BTreeMap;

use prr_engine::algo::TransferKind;
use prr_engine::env::EnvSpec;
use prr_proto::v1 as pb;

use crate::api::status::ApiError;
use crate::jobs::progress::JobProgress;
use crate::jobs::spec::{JobSpec, Kind, Mask, Submission, TaskRequest};
use crate::jobs::store::{JobRecord, State};

/// Every job kind with its message enum.
const KINDS: [(pb::JobKind, Kind); 5] = [
    (pb::JobKind::Acquire, Kind::Acquire),
    (pb::JobKind::TransferResidual, Kind::Transfer(TransferKind::Residual)),
    (pb::JobKind::TransferWeights, Kind::Transfer(TransferKind::WeightsOnly)),
    (pb::JobKind::FinetuneL0, Kind::Transfer(TransferKind::FinetuneL0)),
    (pb::JobKind::PpoScratch, Kind::Transfer(TransferKind::Scratch)),
];

/// The kind of a request; UNSPECIFIED and unknown numbers are refused.
fn kind(k: i32) -> Result<Kind, ApiError> {
    let known = pb::JobKind::try_from(k).ok().and_then(|k| KINDS.iter().find(|(p, _)| *p == k));
    known.map(|(_, kind)| *kind).ok_or_else(|| {
        ApiError::invalid(
            "kind",
            "must be one of ACQUIRE, TRANSFER_RESIDUAL, TRANSFER_WEIGHTS, FINETUNE_L0, PPO_SCRATCH",
        )
    })
}

impl From<Kind> for pb::JobKind {
    fn from(k: Kind) -> Self {
        KINDS.iter().find(|(_, kind)| *kind == k).map_or(pb::JobKind::Unspecified, |(p, _)| *p)
    }
}

fn environment(e: pb::Environment) -> EnvSpec {
    EnvSpec { id: e.id, params: e.params.into_iter().collect::<BTreeMap<_, _>>() }
}

fn environment_message(e: &EnvSpec) -> pb::Environment {
    pb::Environment { id: e.id.clone(), params: e.params.clone().into_iter().collect() }
}

impl TryFrom<pb::SubmitJobRequest> for Submission {
    type Error = ApiError;
    fn try_from(r: pb::SubmitJobRequest) -> Result<Self, ApiError> {
        let kind = kind(r.kind)?;
        let hyperparameters = match &r.hyperparameters {
            Some(s) => prr_proto::json::from_struct(s).map_err(|e| ApiError::invalid("hyperparameters", e))?,
            None => serde_json::Map::new(),
        };
        Ok(Submission {
            kind,
            base_model: r.base_model,
            base_version: r.base_version,
            environment: r.environment.map(environment),
            task: r.task,
            episodes: r.episodes,
            seed: r.seed,
            hyperparameters,
            model: r.model,
            tasks: r
                .tasks
                .into_iter()
                .map(|t| TaskRequest { name: t.name, environment: t.environment.map(environment) })
                .collect(),
            masks: r.masks.into_iter().map(|m| Mask { level: m.level, tasks: m.tasks, episodes: m.episodes }).collect(),
        })
    }
}

/// The request a spec answers, for `Job.spec`.
impl From<&JobSpec> for pb::SubmitJobRequest {
    fn from(s: &JobSpec) -> Self {
        pb::SubmitJobRequest {
            kind: pb::JobKind::from(s.kind) as i32,
            base_model: s.base_model.clone(),
            base_version: s.base_version,
            environment: s.task.as_ref().map(|t| environment_message(&t.env)),
            task: s.task.as_ref().map(|t| t.name.clone()).unwrap_or_default(),
            episodes: s.episodes,
            seed: s.seed,
            hyperparameters: (!s.hyperparameters.is_empty()).then(|| prr_proto::json::to_struct(&s.hyperparameters)),
            model: s.model.clone(),
            tasks: s
                .tasks
                .iter()
                .map(|t| pb::TaskSpec { name: t.name.clone(), environment: Some(environment_message(&t.env)) })
                .collect(),
            masks: s
                .masks
                .iter()
                .map(|m| pb::MaskSpec { level: m.level, tasks: m.tasks.clone(), episodes: m.episodes })
                .collect(),
        }
    }
}

impl From<State> for pb::JobState {
    fn from(s: State) -> Self {
        match s {
            State::Queued => pb::JobState::Queued,
            State::Running => pb::JobState::Running,
            State::Succeeded => pb::JobState::Succeeded,
            State::Failed => pb::JobState::Failed,
            State::Cancelled => pb::JobState::Cancelled,
            State::Held => pb::JobState::Held,
        }
    }
}

/// A state filter of `ListJobs`.
pub fn state(s: i32) -> Result<State, ApiError> {
    let state = pb::JobState::try_from(s).ok();
    State::ALL
        .into_iter()
        .find(|x| Some(pb::JobState::from(*x)) == state)
        .ok_or_else(|| ApiError::invalid("states", format!("{s} is not a job state")))
}

/// A job id from a request field: a decimal number.
pub fn job_id(field: &str, id: &str) -> Result<u64, ApiError> {
    id.trim().parse::<u64>().map_err(|_| ApiError::invalid(field, format!("`{id}` is not a job id")))
}

impl From<&JobProgress> for pb::JobProgress {
    fn from(p: &JobProgress) -> Self {
        pb::JobProgress {
            phase: p.phase,
            phases: p.phases,
            episodes: p.episodes,
            total_episodes: p.total_episodes,
            steps: p.steps,
            recent_return: p.recent_return,
            weights: p.weights.clone(),
            policy_loss: p.policy_loss,
            value_loss: p.value_loss,
            entropy: p.entropy,
            steps_per_second: p.steps_per_second,
            eta_seconds: p.eta_seconds,
            attached_instances: p.attached_instances,
            waiting_for_environment: p.waiting_for_environment,
        }
    }
}

/// Jobs in a `ListJobs` answer when `page_size` is 0.
pub const DEFAULT_PAGE_SIZE: usize = 100;
/// Most jobs in a `ListJobs` answer.
pub const MAX_PAGE_SIZE: usize = 1000;
/// What every page token starts with (the rest is the last id of the page before).
const PAGE_TOKEN_PREFIX: &str = "jobs-before-";

/// One page of `ListJobs`: how many jobs, and below which id (none for the first page).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Page {
    /// Jobs in the page.
    pub size: usize,
    /// Only jobs with an id below this one.
    pub before: Option<u64>,
}

impl TryFrom<&pb::ListJobsRequest> for Page {
    type Error = ApiError;
    fn try_from(r: &pb::ListJobsRequest) -> Result<Self, ApiError> {
        let size = match r.page_size as usize {
            0 => DEFAULT_PAGE_SIZE,
            n if n > MAX_PAGE_SIZE => {
                return Err(ApiError::invalid("page_size", format!("is {n}; at most {MAX_PAGE_SIZE}")));
            }
            n => n,
        };
        if r.page_token.is_empty() {
            return Ok(Page { size, before: None });
        }
        let id = r.page_token.strip_prefix(PAGE_TOKEN_PREFIX).and_then(|id| id.parse::<u64>().ok());
        match id.filter(|id| *id > 0 && r.page_token == page_token(*id)) {
            Some(id) => Ok(Page { size, before: Some(id) }),
            None => Err(ApiError::invalid("page_token", "is not a next_page_token that ListJobs gave")),
        }
    }
}

/// The token of the page after one whose last job has id `last`.
pub fn page_token(last: u64) -> String {
    format!("{PAGE_TOKEN_PREFIX}{last}")
}

fn timestamp(ms: i64) -> prost_types::Timestamp {
    prost_types::Timestamp { seconds: ms.div_euclid(1000), nanos: (ms.rem_euclid(1000) * 1_000_000) as i32 }
}

impl From<&JobRecord> for pb::Job {
    fn from(r: &JobRecord) -> Self {
        let done = r.state == State::Succeeded;
        pb::Job {
            id: r.id.to_string(),
            spec: Some((&r.spec).into()),
            state: pb::JobState::from(r.state) as i32,
            progress: r.progress.as_ref().map(Into::into),
            error: r.error.clone(),
            result_model: if done { r.result_model.clone() } else { String::new() },
            result_version: if done { r.result_version } else { 0 },
            created: Some(timestamp(r.created_ms)),
            started: r.started_ms.map(timestamp),
            finished: r.finished_ms.map(timestamp),
            resumes: r.resumes,
            final_return: r.final_return.unwrap_or(0.0),
            evaluations: if done {
                r.evaluations
                    .iter()
                    .map(|e| pb::TaskEvaluation {
                        task: e.task.clone(),
                        greedy_return: e.greedy,
                        sampled_return: e.sampled,
                        episodes: e.episodes,
                    })
                    .collect()
            } else {
                Vec::new()
            },
            held_reason: r.held_reason.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_and_kinds_map_both_ways_and_share_the_name_table() {
        for s in State::ALL {
            let p = pb::JobState::from(s);
            assert_eq!(state(p as i32).unwrap(), s);
            assert_eq!(prr_proto::job_state::name(p), s.as_str());
        }
        assert!(state(0).is_err() && state(42).is_err());
        for (p, k) in KINDS {
            assert_eq!((kind(p as i32).unwrap(), pb::JobKind::from(k)), (k, p));
        }
        assert!(kind(0).is_err());
    }

    #[test]
    fn page_sizes_and_tokens_are_checked() {
        let page = |size: u32, token: &str| {
            Page::try_from(&pb::ListJobsRequest { page_size: size, page_token: token.into(), ..Default::default() })
        };
        assert_eq!(page(0, "").unwrap(), Page { size: DEFAULT_PAGE_SIZE, before: None });
        assert_eq!(page(1000, &page_token(17)).unwrap(), Page { size: 1000, before: Some(17) });
        let too_big = format!("{:?}", page(1001, "").unwrap_err());
        assert!(too_big.contains("page_size") && too_big.contains("at most 1000"), "{too_big}");
        for bad in ["17", "jobs-before-", "jobs-before-0", "jobs-before-x", "jobs-before-+17", "jobs-before-017"] {
            let err = format!("{:?}", page(1, bad).unwrap_err());
            assert!(err.contains("page_token"), "{bad}: {err}");
        }
    }
}
