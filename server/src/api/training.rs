//! `prr.v1.Training`: thin handlers over [`crate::jobs`].
use std::pin::Pin;
use std::sync::Arc;

use prr_proto::v1 as pb;
use prr_proto::v1::training_server::Training;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use crate::daemon::AppState;
use crate::jobs::spec::{self, Limits};
use crate::jobs::store::{JobRecord, Progress, State};
use crate::jobs::{RegistryModels, parse_id};

/// The Training service.
pub struct TrainingApi {
    state: Arc<AppState>,
}

impl TrainingApi {
    /// The service over the daemon's state.
    pub fn new(state: Arc<AppState>) -> Self {
        TrainingApi { state }
    }
}

fn timestamp(ms: Option<i64>) -> Option<prost_types::Timestamp> {
    ms.map(|ms| prost_types::Timestamp {
        seconds: ms.div_euclid(1000),
        nanos: (ms.rem_euclid(1000) * 1_000_000) as i32,
    })
}

fn state_to_proto(s: State) -> pb::JobState {
    match s {
        State::Queued => pb::JobState::Queued,
        State::Running => pb::JobState::Running,
        State::Succeeded => pb::JobState::Succeeded,
        State::Failed => pb::JobState::Failed,
        State::Cancelled => pb::JobState::Cancelled,
    }
}

fn state_from_proto(s: i32) -> Result<State, Status> {
    Ok(match pb::JobState::try_from(s) {
        Ok(pb::JobState::Queued) => State::Queued,
        Ok(pb::JobState::Running) => State::Running,
        Ok(pb::JobState::Succeeded) => State::Succeeded,
        Ok(pb::JobState::Failed) => State::Failed,
        Ok(pb::JobState::Cancelled) => State::Cancelled,
        _ => return Err(Status::invalid_argument(format!("invalid `states`: {s} is not a job state"))),
    })
}

fn progress(p: &Progress) -> pb::JobProgress {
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
    }
}

/// A job record as a message.
pub fn job(r: &JobRecord) -> pb::Job {
    let done = r.state == State::Succeeded;
    pb::Job {
        id: r.id.to_string(),
        spec: Some(r.spec.to_proto()),
        state: state_to_proto(r.state) as i32,
        progress: r.progress.as_ref().map(progress),
        error: r.error.clone(),
        result_model: if done { r.result_model.clone() } else { String::new() },
        result_version: if done { r.result_version } else { 0 },
        created: timestamp(Some(r.created_ms)),
        started: timestamp(r.started_ms),
        finished: timestamp(r.finished_ms),
        resumes: r.resumes,
        final_return: r.final_return.unwrap_or(0.0),
    }
}

/// Runs `f` (which writes the job store) off the async threads.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T, Status> + Send + 'static) -> Result<T, Status> {
    tokio::task::spawn_blocking(f).await.map_err(|e| Status::internal(format!("a job store task failed: {e}")))?
}

type JobStream = Pin<Box<dyn Stream<Item = Result<pb::Job, Status>> + Send>>;

#[tonic::async_trait]
impl Training for TrainingApi {
    async fn submit_job(
        &self,
        request: Request<pb::SubmitJobRequest>,
    ) -> Result<Response<pb::SubmitJobResponse>, Status> {
        let r = request.into_inner();
        let jobs = self.state.jobs.clone();
        let limits = Limits { max_episodes: jobs.config().max_episodes };
        let spec = spec::validate(&r, &RegistryModels(&self.state.registry), limits)?;
        let record = blocking(move || jobs.submit(spec)).await?;
        Ok(Response::new(pb::SubmitJobResponse { id: record.id.to_string(), job: Some(job(&record)) }))
    }

    async fn get_job(&self, request: Request<pb::GetJobRequest>) -> Result<Response<pb::Job>, Status> {
        let id = parse_id("id", &request.into_inner().id)?;
        let record = self.state.jobs.get(id).ok_or_else(|| Status::not_found(format!("no job with id `{id}`")))?;
        Ok(Response::new(job(&record)))
    }

    async fn list_jobs(&self, request: Request<pb::ListJobsRequest>) -> Result<Response<pb::ListJobsResponse>, Status> {
        let states = request.into_inner().states.into_iter().map(state_from_proto).collect::<Result<Vec<_>, _>>()?;
        let jobs = self.state.jobs.list(&states).iter().map(job).collect();
        Ok(Response::new(pb::ListJobsResponse { jobs }))
    }

    async fn cancel_job(&self, request: Request<pb::CancelJobRequest>) -> Result<Response<pb::Job>, Status> {
        let id = parse_id("id", &request.into_inner().id)?;
        let jobs = self.state.jobs.clone();
        let mut rx = jobs.watch(id).ok_or_else(|| Status::not_found(format!("no job with id `{id}`")))?;
        let record = blocking(move || jobs.cancel(id)).await?;
        if record.state != State::Running {
            return Ok(Response::new(job(&record)));
        }
        // A running job stops at its next rollout, within a fraction of a second: wait for it,
        // a little, so that the answer usually says CANCELLED.
        let wait = rx.wait_for(|r| r.state.is_final());
        let ended = tokio::time::timeout(std::time::Duration::from_secs(5), wait)
            .await
            .ok()
            .and_then(|r| r.ok().map(|g| g.clone()));
        let latest = match ended {
            Some(r) => r,
            None => rx.borrow().clone(),
        };
        Ok(Response::new(job(&latest)))
    }

    type WatchJobStream = JobStream;

    async fn watch_job(&self, request: Request<pb::WatchJobRequest>) -> Result<Response<Self::WatchJobStream>, Status> {
        let id = parse_id("id", &request.into_inner().id)?;
        let mut rx = self.state.jobs.watch(id).ok_or_else(|| Status::not_found(format!("no job with id `{id}`")))?;
        let (tx, out) = tokio::sync::mpsc::channel(16);
        let shutdown = self.state.shutdown.clone();
        tokio::spawn(async move {
            loop {
                let record = rx.borrow_and_update().clone();
                if tx.send(Ok(job(&record))).await.is_err() || record.state.is_final() {
                    return;
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { return },
                    _ = shutdown.cancelled() => {
                        let _ = tx.send(Err(Status::unavailable("prrd is shutting down; watch the job again after the restart"))).await;
                        return;
                    }
                    _ = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(out))))
    }
}
