//! `prr.v1.Environments`: the thin handler of `Attach`. The handshake is checked here (so that a
//! refusal is the call's status); the stream after it runs in `remote::session`.
use std::pin::Pin;
use std::sync::Arc;

use prr_proto::v1 as pb;
use prr_proto::v1::environments_server::Environments;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::api::convert::environments::{attach_request, inbound, outbound};
use crate::api::status::ApiError;
use crate::jobs::Jobs;
use crate::remote::session::{self, OUTBOUND_CAPACITY};
use crate::remote::{Error, Hub};

/// The Environments service.
pub struct EnvironmentsApi {
    /// The remote environments.
    pub hub: Arc<Hub>,
    /// The jobs, to say why one takes no games.
    pub jobs: Arc<Jobs>,
}

type TrainerStream = Pin<Box<dyn Stream<Item = Result<pb::TrainerMessage, Status>> + Send>>;

#[tonic::async_trait]
impl Environments for EnvironmentsApi {
    type AttachStream = TrainerStream;

    async fn attach(&self, request: Request<Streaming<pb::GameMessage>>) -> Result<Response<TrainerStream>, Status> {
        let mut incoming = request.into_inner();
        let timeout = self.hub.config().step_timeout;
        let first = match tokio::time::timeout(timeout, incoming.message()).await {
            Err(_) => {
                let late = format!("no AttachRequest within {} ms", timeout.as_millis());
                return Err(ApiError::from(Error::DeadlineExceeded(late)).into());
            }
            Ok(m) => m?.ok_or_else(|| ApiError::invalid("attach", "the stream ended before its AttachRequest"))?,
        };
        let request = attach_request(first).map_err(ApiError::from)?;
        let jobs = self.jobs.clone();
        let (attached, ticket) = self.hub.attach(&request, &|id| jobs.remote_refusal(id)).map_err(ApiError::from)?;
        let (out, rx) = tokio::sync::mpsc::channel(OUTBOUND_CAPACITY);
        tokio::spawn(session::run(self.hub.clone(), attached, ticket, incoming.map(inbound), out));
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx).map(outbound))))
    }
}
