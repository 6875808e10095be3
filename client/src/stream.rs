//! A `StreamActions` session that survives its replica: when the stream breaks with a status
//! another replica may not give ([`crate::retry::retryable`]), it is opened again through the
//! (balanced) channel and the requests that got no answer are sent again, in order. prrd answers
//! a stream's requests in order, so the session knows which requests those are; the requests are
//! actions for observations, so asking one twice is harmless.
use std::collections::VecDeque;
use std::sync::Arc;

use prr_proto::v1 as pb;
use prr_proto::v1::policy_client::PolicyClient;
use tokio::sync::mpsc;
use tokio_stream::wrappers::UnboundedReceiverStream;
use tonic::Status;

use crate::AuthedChannel;
use crate::retry::{Counters, RetryPolicy, retryable};

/// One `StreamActions` session: [`send`](Self::send) requests, read their answers in order with
/// [`message`](Self::message), or both at once with [`act`](Self::act).
pub struct ActionStream {
    client: PolicyClient<AuthedChannel>,
    retry: RetryPolicy,
    counters: Arc<Counters>,
    open: Option<Open>,
    /// Requests sent and not answered yet, oldest first.
    unanswered: VecDeque<pb::GetActionRequest>,
}

struct Open {
    requests: mpsc::UnboundedSender<pb::GetActionRequest>,
    responses: tonic::Streaming<pb::GetActionResponse>,
}

impl ActionStream {
    pub(crate) fn new(client: PolicyClient<AuthedChannel>, retry: RetryPolicy, counters: Arc<Counters>) -> Self {
        ActionStream { client, retry, counters, open: None, unanswered: VecDeque::new() }
    }

    /// Sends a request; its answer comes from [`message`](Self::message), after the answers of
    /// the requests sent before it.
    pub fn send(&mut self, request: pb::GetActionRequest) {
        if let Some(open) = &self.open
            && open.requests.send(request.clone()).is_err()
        {
            // The stream is gone; the next `message` opens another and sends this again.
            self.open = None;
        }
        self.unanswered.push_back(request);
    }

    /// The answer to the oldest unanswered request; `None` when every request has its answer.
    /// The session re-opens (up to the retry policy's attempts in a row) when it breaks.
    pub async fn message(&mut self) -> Result<Option<pb::GetActionResponse>, Status> {
        if self.unanswered.is_empty() {
            return Ok(None);
        }
        let mut failures = 0;
        loop {
            let failed = match self.next().await {
                Ok(r) => {
                    self.unanswered.pop_front();
                    return Ok(Some(r));
                }
                Err(s) => s,
            };
            self.open = None;
            failures += 1;
            if failures >= self.retry.attempts || !retryable(&failed) {
                return Err(failed);
            }
            self.counters.count_reopen();
            tokio::time::sleep(self.retry.pause(failures)).await;
        }
    }

    /// Sends `request` and returns its answer (after those of requests sent before it).
    pub async fn act(&mut self, request: pb::GetActionRequest) -> Result<pb::GetActionResponse, Status> {
        self.send(request);
        let mut last = None;
        // The requests sent before this one are answered first.
        while !self.unanswered.is_empty() {
            last = self.message().await?;
        }
        last.ok_or_else(|| Status::internal("StreamActions gave no answer"))
    }

    /// Requests sent and not answered yet.
    pub fn unanswered(&self) -> usize {
        self.unanswered.len()
    }

    /// The next answer on the open stream, opening one (and sending every unanswered request on
    /// it) if none is.
    async fn next(&mut self) -> Result<pb::GetActionResponse, Status> {
        if self.open.is_none() {
            let (requests, rx) = mpsc::unbounded_channel();
            for r in &self.unanswered {
                let _ = requests.send(r.clone());
            }
            let mut client = self.client.clone();
            let opened =
                tokio::time::timeout(self.retry.deadline, client.stream_actions(UnboundedReceiverStream::new(rx)))
                    .await
                    .map_err(|_| {
                        Status::deadline_exceeded(format!(
                            "StreamActions did not open within {:?}",
                            self.retry.deadline
                        ))
                    })??;
            self.open = Some(Open { requests, responses: opened.into_inner() });
        }
        let open = self.open.as_mut().expect("opened above");
        match open.responses.message().await? {
            Some(r) => Ok(r),
            // prrd ends a stream early only with a status; an end without one is a broken stream.
            None => Err(Status::unavailable("StreamActions ended with requests unanswered")),
        }
    }
}
