//! `prr.v1.Policy`: thin handlers over the action query (`serving::actions`).
use std::sync::Arc;
use std::time::Instant;

use prr_proto::v1::policy_server::Policy;
use prr_proto::v1::{GetActionRequest, GetActionResponse, GetActionsRequest, GetActionsResponse};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tokio_util::sync::CancellationToken;
use tonic::{Request, Response, Status, Streaming};

use crate::api::deadline;
use crate::api::transport::{ActionStreams, ConnInfo, StreamSlot};
use crate::serving::actions::{self, ActionQuery, Pending};
use crate::serving::error::Error as ServeError;
use crate::serving::registry::Registry;
use crate::telemetry::metrics::Metrics;

/// Requests of one stream that may be queued at once: a game loop that pipelines its requests
/// gets them batched together, in order.
const STREAM_WINDOW: usize = 32;

/// The Policy service.
#[derive(Clone)]
pub struct PolicyApi {
    /// The served models.
    pub registry: Arc<Registry>,
    /// Where stream messages are timed.
    pub metrics: Arc<Metrics>,
    /// Cancelled when shutdown starts: streams end on it.
    pub shutdown: CancellationToken,
    /// The open action streams and their caps.
    pub streams: Arc<ActionStreams>,
}

#[tonic::async_trait]
impl Policy for PolicyApi {
    async fn get_action(&self, request: Request<GetActionRequest>) -> Result<Response<GetActionResponse>, Status> {
        let deadline = deadline::of(request.metadata());
        let query = ActionQuery::try_from(request.into_inner())?;
        let acted = actions::act(&self.registry, query, deadline).await?;
        Ok(Response::new(acted.into()))
    }

    async fn get_actions(&self, request: Request<GetActionsRequest>) -> Result<Response<GetActionsResponse>, Status> {
        let deadline = deadline::of(request.metadata());
        let query = ActionQuery::try_from(request.into_inner())?;
        let acted = actions::act(&self.registry, query, deadline).await?;
        Ok(Response::new(acted.into()))
    }

    type StreamActionsStream = ReceiverStream<Result<GetActionResponse, Status>>;

    async fn stream_actions(
        &self,
        request: Request<Streaming<GetActionRequest>>,
    ) -> Result<Response<Self::StreamActionsStream>, Status> {
        // Its place among the open streams, held until both halves below have ended.
        let slot = Arc::new(self.streams.open_stream(ConnInfo::of(request.extensions()))?);
        let deadline = deadline::of(request.metadata());
        let inbound = request.into_inner();
        let (queued_tx, queued_rx) = mpsc::channel(STREAM_WINDOW);
        let (out_tx, out_rx) = mpsc::channel(STREAM_WINDOW);
        tokio::spawn(read_stream(self.clone(), inbound, queued_tx, deadline, slot.clone()));
        tokio::spawn(answer_stream(self.metrics.clone(), queued_rx, out_tx, slot));
        Ok(Response::new(ReceiverStream::new(out_rx)))
    }
}

/// A stream request, queued or refused.
enum Entry {
    Queued(Pending),
    Failed(ServeError),
}

/// Reads requests and queues them, up to [`STREAM_WINDOW`] ahead of the answers. Stops at the
/// end of the input, the first refused request, the stream's deadline or shutdown.
async fn read_stream(
    api: PolicyApi,
    mut inbound: Streaming<GetActionRequest>,
    queued: mpsc::Sender<Entry>,
    deadline: Option<Instant>,
    _slot: Arc<StreamSlot>,
) {
    let expired = async {
        match deadline {
            Some(d) => tokio::time::sleep_until(d.into()).await,
            None => std::future::pending().await,
        }
    };
    tokio::pin!(expired);
    loop {
        let message = tokio::select! {
            biased;
            _ = api.shutdown.cancelled() => {
                let _ = queued.send(Entry::Failed(ServeError::ShuttingDown)).await;
                return;
            }
            _ = &mut expired => {
                let _ = queued.send(Entry::Failed(ServeError::DeadlineExceeded("for the stream"))).await;
                return;
            }
            m = inbound.message() => m,
        };
        let request = match message {
            Ok(Some(r)) => r,
            // The client finished, or the stream broke (the client will see why).
            Ok(None) | Err(_) => return,
        };
        let entry = match ActionQuery::try_from(request).and_then(|q| actions::submit(&api.registry, q, deadline)) {
            Ok(p) => Entry::Queued(p),
            Err(e) => Entry::Failed(e),
        };
        let failed = matches!(entry, Entry::Failed(_));
        if queued.send(entry).await.is_err() || failed {
            return;
        }
    }
}

/// Answers queued requests in order; the first failure ends the stream with its status.
async fn answer_stream(
    metrics: Arc<Metrics>,
    mut queued: mpsc::Receiver<Entry>,
    out: mpsc::Sender<Result<GetActionResponse, Status>>,
    _slot: Arc<StreamSlot>,
) {
    while let Some(entry) = queued.recv().await {
        let answer = match entry {
            Entry::Queued(p) => {
                let started = p.queued;
                let answer = p.wait().await;
                if answer.is_ok() {
                    metrics.record_stream_message(started.elapsed());
                }
                answer
            }
            Entry::Failed(e) => Err(e),
        };
        match answer {
            Ok(acted) => {
                if out.send(Ok(acted.into())).await.is_err() {
                    return; // The client went away; dropping `queued` stops the reader.
                }
            }
            Err(e) => {
                let _ = out.send(Err(e.into())).await;
                return;
            }
        }
    }
}
