//! `prr.v1.Training`: thin handlers over the job pool (`jobs`).
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use prr_proto::v1 as pb;
use prr_proto::v1::training_server::Training;
use tokio_stream::Stream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status};

use crate::api::convert::training::{Page, job_id, page_token, state};
use crate::api::status::ApiError;
use crate::jobs::Jobs;
use crate::jobs::spec::Submission;
use crate::jobs::store::State;

/// How long `CancelJob` waits for a running job to stop, so that its answer usually says
/// CANCELLED (a running job stops at its next rollout, within a fraction of a second).
const CANCEL_WAIT: Duration = Duration::from_secs(5);

/// The Training service.
pub struct TrainingApi {
    /// The training jobs.
    pub jobs: Arc<Jobs>,
    /// Cancelled when shutdown starts: job watches end on it.
    pub shutdown: CancellationToken,
}

/// Runs `f` (which writes the job store) off the async threads.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> crate::jobs::Result<T> + Send + 'static) -> Result<T, Status> {
    let joined = tokio::task::spawn_blocking(f).await;
    Ok(joined.map_err(|e| ApiError::Internal(format!("a job store task failed: {e}")))??)
}

type JobStream = Pin<Box<dyn Stream<Item = Result<pb::Job, Status>> + Send>>;

#[tonic::async_trait]
impl Training for TrainingApi {
    async fn submit_job(
        &self,
        request: Request<pb::SubmitJobRequest>,
    ) -> Result<Response<pb::SubmitJobResponse>, Status> {
        let submission = Submission::try_from(request.into_inner())?;
        let spec = self.jobs.validate(&submission)?;
        let jobs = self.jobs.clone();
        let record = blocking(move || jobs.submit(spec)).await?;
        Ok(Response::new(pb::SubmitJobResponse { id: record.id.to_string(), job: Some((&record).into()) }))
    }

    async fn get_job(&self, request: Request<pb::GetJobRequest>) -> Result<Response<pb::Job>, Status> {
        let id = job_id("id", &request.into_inner().id)?;
        Ok(Response::new((&self.jobs.find(id)?).into()))
    }

    async fn list_jobs(&self, request: Request<pb::ListJobsRequest>) -> Result<Response<pb::ListJobsResponse>, Status> {
        let r = request.into_inner();
        let page = Page::try_from(&r)?;
        let states = r.states.into_iter().map(state).collect::<Result<Vec<_>, _>>()?;
        let (jobs, next) = self.jobs.list(&states, page.size, page.before);
        let next_page_token = next.map(page_token).unwrap_or_default();
        Ok(Response::new(pb::ListJobsResponse { jobs: jobs.iter().map(Into::into).collect(), next_page_token }))
    }

    async fn cancel_job(&self, request: Request<pb::CancelJobRequest>) -> Result<Response<pb::Job>, Status> {
        let id = job_id("id", &request.into_inner().id)?;
        let jobs = self.jobs.clone();
        let mut rx = jobs.watch(id)?;
        let record = blocking(move || jobs.cancel(id)).await?;
        if record.state != State::Running {
            return Ok(Response::new((&record).into()));
        }
        let wait = rx.wait_for(|r| r.state.is_final());
        let ended = tokio::time::timeout(CANCEL_WAIT, wait).await.ok().and_then(|r| r.ok().map(|g| g.clone()));
        let latest = match ended {
            Some(r) => r,
            None => rx.borrow().clone(),
        };
        Ok(Response::new((&latest).into()))
    }

    async fn resume_job(&self, request: Request<pb::ResumeJobRequest>) -> Result<Response<pb::Job>, Status> {
        let id = job_id("id", &request.into_inner().id)?;
        let jobs = self.jobs.clone();
        let record = blocking(move || jobs.resume(id)).await?;
        Ok(Response::new((&record).into()))
    }

    type WatchJobStream = JobStream;

    async fn watch_job(&self, request: Request<pb::WatchJobRequest>) -> Result<Response<Self::WatchJobStream>, Status> {
        let id = job_id("id", &request.into_inner().id)?;
        let mut rx = self.jobs.watch(id)?;
        let (tx, out) = tokio::sync::mpsc::channel(16);
        let shutdown = self.shutdown.clone();
        tokio::spawn(async move {
            loop {
                let record = rx.borrow_and_update().clone();
                // A held job waits for an operator: the watch ends there, as at an end.
                let settled = record.state.is_final() || record.state == State::Held;
                if tx.send(Ok((&record).into())).await.is_err() || settled {
                    return;
                }
                tokio::select! {
                    changed = rx.changed() => if changed.is_err() { return },
                    _ = shutdown.cancelled() => {
                        let hint = "; watch the job again after the restart";
                        let _ = tx.send(Err(ApiError::ShuttingDown { hint }.into())).await;
                        return;
                    }
                    _ = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(out))))
    }
}
