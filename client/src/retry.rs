//! Retries of the idempotent action calls (GetAction, GetActions, a StreamActions session's
//! unanswered requests): an action for an observation can be asked again, of another replica.
//! Bounded in attempts and by the call's deadline, and counted.
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tonic::{Code, Status};

/// How a failed action call is tried again.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RetryPolicy {
    /// Attempts in all, the first included (1: no retry).
    pub attempts: u32,
    /// The pause before the first retry; it doubles before each next one.
    pub backoff: Duration,
    /// The whole call's deadline, retries included; also sent to prrd as `grpc-timeout`.
    pub deadline: Duration,
}

impl Default for RetryPolicy {
    /// 3 attempts, 25 ms then 50 ms apart, within 30 s.
    fn default() -> Self {
        RetryPolicy { attempts: 3, backoff: Duration::from_millis(25), deadline: Duration::from_secs(30) }
    }
}

/// What the retries did, shared by the clones of a [`crate::Policy`] and its streams.
#[derive(Debug, Default)]
pub struct Counters {
    retries: AtomicU64,
    reopens: AtomicU64,
}

impl Counters {
    /// Action calls sent again after a failure.
    pub fn retries(&self) -> u64 {
        self.retries.load(Ordering::Relaxed)
    }

    /// StreamActions sessions opened again after they broke.
    pub fn reopens(&self) -> u64 {
        self.reopens.load(Ordering::Relaxed)
    }

    pub(crate) fn count_reopen(&self) {
        self.reopens.fetch_add(1, Ordering::Relaxed);
    }
}

/// Whether a call that failed with `s` may succeed on another replica: UNAVAILABLE (a replica
/// that is draining, or that a connection could not reach), or a status tonic made here because
/// the connection broke under the call (it carries the transport error as its source; a status
/// prrd sent has none).
pub fn retryable(s: &Status) -> bool {
    match s.code() {
        Code::Unavailable => true,
        Code::Unknown | Code::Internal | Code::Cancelled => std::error::Error::source(s).is_some(),
        _ => false,
    }
}

impl RetryPolicy {
    /// The pause before retry `n` (1 for the first).
    pub(crate) fn pause(&self, n: u32) -> Duration {
        self.backoff.saturating_mul(1 << (n - 1).min(16))
    }

    /// Runs `call` (given the time left) until it succeeds, fails for good, runs out of attempts
    /// or passes the deadline.
    pub(crate) async fn run<T, F, Fut>(&self, counters: &Counters, mut call: F) -> Result<T, Status>
    where
        F: FnMut(Duration) -> Fut,
        Fut: Future<Output = Result<T, Status>>,
    {
        let until = Instant::now() + self.deadline;
        let mut attempt = 1;
        loop {
            let left = until.saturating_duration_since(Instant::now());
            let result = match tokio::time::timeout(left, call(left)).await {
                Ok(r) => r,
                Err(_) => Err(Status::deadline_exceeded(format!(
                    "no answer within the deadline of {:?} ({attempt} attempt(s))",
                    self.deadline
                ))),
            };
            match result {
                Err(s) if attempt < self.attempts && retryable(&s) => {
                    let pause = self.pause(attempt);
                    if Instant::now() + pause >= until {
                        return Err(s);
                    }
                    counters.retries.fetch_add(1, Ordering::Relaxed);
                    tokio::time::sleep(pause).await;
                    attempt += 1;
                }
                r => return r,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn retries_what_another_replica_may_answer_and_no_more_than_allowed() {
        let policy = RetryPolicy { attempts: 3, backoff: Duration::from_millis(1), deadline: Duration::from_secs(5) };
        let counters = Counters::default();
        let mut calls = 0;
        let r = policy
            .run(&counters, |_| {
                calls += 1;
                let fail = calls < 3;
                async move { if fail { Err(Status::unavailable("down")) } else { Ok(calls) } }
            })
            .await;
        assert_eq!((r.unwrap(), counters.retries()), (3, 2));
        let r: Result<(), _> = policy.run(&counters, |_| async { Err(Status::unavailable("down")) }).await;
        assert_eq!((r.unwrap_err().code(), counters.retries()), (Code::Unavailable, 4));
        let r: Result<(), _> = policy.run(&counters, |_| async { Err(Status::invalid_argument("bad")) }).await;
        assert_eq!((r.unwrap_err().code(), counters.retries()), (Code::InvalidArgument, 4));
        // A status prrd sent (no source) is not retried; a broken connection's is.
        assert!(!retryable(&Status::unknown("from the server")));
        let io = std::io::Error::new(std::io::ErrorKind::ConnectionReset, "reset");
        assert!(retryable(&Status::from_error(Box::new(io))));
        let slow = RetryPolicy { deadline: Duration::from_millis(20), ..policy };
        let r: Result<(), _> = slow.run(&counters, |_| std::future::pending()).await;
        assert_eq!(r.unwrap_err().code(), Code::DeadlineExceeded);
    }
}
