//! A tower layer around every gRPC call: counts calls by method and status code (also those
//! tonic answers itself, like oversize messages), times unary calls, tracks the calls in flight
//! for draining, refuses new application calls while the daemon shuts down, and refuses calls
//! without the token they need (`api::auth`) with UNAUTHENTICATED, and calls to a service the
//! daemon's role does not run with UNIMPLEMENTED naming the role. It also counts each call on
//! its connection (`api::transport`), which is not idle while a call lasts. Refusals are answered
//! through `api::status`, like every other error.
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::Instant;

use http_body::{Body, Frame, SizeHint};
use tonic::Status;
use tonic::codegen::Bytes;

use crate::api::auth::Auth;
use crate::api::status::ApiError;
use crate::api::transport::{CallGuard, ConnInfo};
use crate::config::Role;
use crate::telemetry::metrics::{Metrics, STREAM_ACTIONS};

/// The job-watching stream.
const WATCH_JOB: &str = "prr.v1.Training/WatchJob";
/// A game's stream: it lasts as long as its job runs, and ends when the job stops (a shutdown
/// stops it after the drain), so draining does not wait for it.
const ATTACH: &str = "prr.v1.Environments/Attach";
/// How long a refused Attach waits for the game's first message before answering.
const REFUSAL_READ_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// Every method the daemon serves, as metric labels.
const METHODS: &[&str] = &[
    "prr.v1.Policy/GetAction",
    "prr.v1.Policy/GetActions",
    STREAM_ACTIONS,
    "prr.v1.Models/ListModels",
    "prr.v1.Models/GetModel",
    "prr.v1.Models/LoadModel",
    "prr.v1.Models/UnloadModel",
    "prr.v1.Models/ReloadModel",
    "prr.v1.Training/SubmitJob",
    "prr.v1.Training/GetJob",
    "prr.v1.Training/ListJobs",
    "prr.v1.Training/CancelJob",
    "prr.v1.Training/ResumeJob",
    WATCH_JOB,
    ATTACH,
    "grpc.health.v1.Health/Check",
    "grpc.health.v1.Health/Watch",
    "grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
    "grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
];

/// Streaming methods: their calls last as long as the stream, so the layer does not time them.
const STREAMING: &[&str] = &[
    STREAM_ACTIONS,
    WATCH_JOB,
    ATTACH,
    "grpc.health.v1.Health/Watch",
    "grpc.reflection.v1.ServerReflection/ServerReflectionInfo",
    "grpc.reflection.v1alpha.ServerReflection/ServerReflectionInfo",
];

/// The gRPC status code names, by number.
const CODE_NAMES: [&str; 17] = [
    "OK",
    "CANCELLED",
    "UNKNOWN",
    "INVALID_ARGUMENT",
    "DEADLINE_EXCEEDED",
    "NOT_FOUND",
    "ALREADY_EXISTS",
    "PERMISSION_DENIED",
    "RESOURCE_EXHAUSTED",
    "FAILED_PRECONDITION",
    "ABORTED",
    "OUT_OF_RANGE",
    "UNIMPLEMENTED",
    "INTERNAL",
    "UNAVAILABLE",
    "DATA_LOSS",
    "UNAUTHENTICATED",
];

/// tonic refuses a message over the configured size limit with OUT_OF_RANGE; gRPC's own
/// implementations, and the daemon's documentation, say RESOURCE_EXHAUSTED. The daemon itself
/// never answers OUT_OF_RANGE, so the rewrite touches nothing else.
fn oversize_to_resource_exhausted(headers: &mut http::HeaderMap) {
    let out_of_range = headers.get("grpc-status").is_some_and(|v| v.as_bytes() == b"11");
    let oversize = headers
        .get("grpc-message")
        .is_some_and(|m| m.to_str().is_ok_and(|m| m.contains("too%20large") || m.contains("too large")));
    if out_of_range && oversize {
        headers.insert("grpc-status", http::HeaderValue::from_static("8"));
    }
}

/// Longest `grpc-message` the layer lets out, percent-encoded. The daemon's own statuses are
/// short already (`api::status`), but tonic's and reflection's repeat what the caller sent (a
/// 5,000-character symbol); a header past the client's limit (16 KiB in hyper) would reach the
/// caller as an HTTP/2 protocol error instead of its status.
pub const MAX_GRPC_MESSAGE: usize = 4096;

/// Cuts a `grpc-message` over [`MAX_GRPC_MESSAGE`] bytes (outside any escape and character)
/// and marks the cut with an ellipsis.
fn cap_grpc_message(headers: &mut http::HeaderMap) {
    let Some(value) = headers.get("grpc-message") else { return };
    let b = value.as_bytes();
    if b.len() <= MAX_GRPC_MESSAGE {
        return;
    }
    let mut cut = b[..percent_encoded_prefix(b, MAX_GRPC_MESSAGE)].to_vec();
    cut.extend_from_slice(b"%E2%80%A6");
    if let Ok(v) = http::HeaderValue::from_bytes(&cut) {
        headers.insert("grpc-message", v);
    }
}

/// The length of the longest prefix of the percent-encoded `b`, at most `limit` bytes long,
/// that ends neither inside an escape nor inside an encoded UTF-8 character.
fn percent_encoded_prefix(b: &[u8], limit: usize) -> usize {
    let mut i = 0;
    let mut boundary = 0;
    while i < b.len() {
        let escaped = (b[i] == b'%')
            .then(|| b.get(i + 1..i + 3))
            .flatten()
            .and_then(|h| std::str::from_utf8(h).ok())
            .and_then(|h| u8::from_str_radix(h, 16).ok());
        let (step, byte) = escaped.map_or((1, b[i]), |x| (3, x));
        // A character starts at every byte that is not a continuation byte (0b10xx_xxxx).
        if byte & 0xC0 != 0x80 {
            boundary = i;
        }
        if i + step > limit {
            return boundary;
        }
        i += step;
    }
    i
}

fn code_name(headers: &http::HeaderMap) -> Option<&'static str> {
    let n: usize = headers.get("grpc-status")?.to_str().ok()?.parse().ok()?;
    Some(CODE_NAMES.get(n).copied().unwrap_or("UNKNOWN"))
}

/// State shared by the layer and the daemon: in-flight calls and the draining flag.
#[derive(Default)]
pub struct Calls {
    draining: AtomicBool,
    in_flight: AtomicUsize,
    idle: tokio::sync::Notify,
}

impl Calls {
    /// Refuses new application calls from now on (health and reflection still answer).
    pub fn start_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
    }

    /// Application calls in flight (streams count until they end).
    pub fn in_flight(&self) -> usize {
        self.in_flight.load(Ordering::SeqCst)
    }

    /// Returns once no application call is in flight.
    pub async fn idle(&self) {
        loop {
            let notified = self.idle.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            if self.in_flight() == 0 {
                return;
            }
            notified.await;
        }
    }
}

/// Decrements the in-flight count when the call ends.
struct InFlight(Arc<Calls>);

impl Drop for InFlight {
    fn drop(&mut self) {
        if self.0.in_flight.fetch_sub(1, Ordering::SeqCst) == 1 {
            self.0.idle.notify_waiters();
        }
    }
}

/// Records a call when its response ends (or is dropped: CANCELLED unless a status was seen).
struct Recorder {
    metrics: Arc<Metrics>,
    method: &'static str,
    started: Option<Instant>,
    code: Option<&'static str>,
    _in_flight: Option<InFlight>,
    /// The call on its connection, which is not idle while it lasts.
    _on_connection: Option<CallGuard>,
}

impl Drop for Recorder {
    fn drop(&mut self) {
        let code = self.code.unwrap_or("CANCELLED");
        self.metrics.record_call(self.method, code, self.started.map(|s| s.elapsed()));
    }
}

/// The layer; see the module docs.
#[derive(Clone)]
pub struct RpcLayer {
    metrics: Arc<Metrics>,
    calls: Arc<Calls>,
    auth: Option<Arc<Auth>>,
    role: Role,
}

impl RpcLayer {
    /// A layer recording into `metrics` and tracking `calls`; every call is open.
    pub fn new(metrics: Arc<Metrics>, calls: Arc<Calls>) -> Self {
        RpcLayer { metrics, calls, auth: None, role: Role::All }
    }

    /// Answers calls to the services `role` does not run with UNIMPLEMENTED, naming the role.
    pub fn with_role(self, role: Role) -> Self {
        RpcLayer { role, ..self }
    }

    /// Checks every call's token with `auth`.
    pub fn with_auth(self, auth: Arc<Auth>) -> Self {
        RpcLayer { auth: Some(auth), ..self }
    }
}

impl<S> tower::Layer<S> for RpcLayer {
    type Service = Rpc<S>;
    fn layer(&self, inner: S) -> Rpc<S> {
        Rpc {
            inner,
            metrics: self.metrics.clone(),
            calls: self.calls.clone(),
            auth: self.auth.clone(),
            role: self.role,
        }
    }
}

/// The service the layer wraps around the router.
#[derive(Clone)]
pub struct Rpc<S> {
    inner: S,
    metrics: Arc<Metrics>,
    calls: Arc<Calls>,
    auth: Option<Arc<Auth>>,
    role: Role,
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send>>;

impl<S, B> tower::Service<http::Request<B>> for Rpc<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<tonic::body::Body>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    B: Body + Send + Unpin + 'static,
{
    type Response = http::Response<ObservedBody>;
    type Error = S::Error;
    type Future = BoxFuture<Result<Self::Response, S::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let path = req.uri().path().trim_start_matches('/');
        let method = METHODS.iter().copied().find(|m| *m == path).unwrap_or("unknown");
        let application = path.starts_with("prr.");
        let timed = !STREAMING.contains(&method);
        let mut recorder = Recorder {
            metrics: self.metrics.clone(),
            method,
            started: timed.then(Instant::now),
            code: None,
            _in_flight: None,
            _on_connection: ConnInfo::of(req.extensions()).map(|c| c.call()),
        };
        let service = path.split('/').next().unwrap_or_default();
        let refusal = self.role.refusal(service).map(Status::unimplemented);
        let refusal = refusal.or_else(|| match &self.auth {
            Some(auth) => auth.check_http(path, req.headers()).err().map(|e| Status::from(ApiError::from(e))),
            None => None,
        });
        let refusal = refusal.or_else(|| {
            (application && self.calls.draining.load(Ordering::SeqCst))
                .then(|| Status::from(ApiError::ShuttingDown { hint: "" }))
        });
        if let Some(status) = refusal {
            recorder.code = CODE_NAMES.get(status.code() as usize).copied();
            let response = status.into_http::<tonic::body::Body>();
            let (parts, body) = response.into_parts();
            let body = ObservedBody { inner: body, recorder: Some(recorder) };
            let answer = http::Response::from_parts(parts, body);
            if method != ATTACH {
                return Box::pin(std::future::ready(Ok(answer)));
            }
            // A game sends its AttachRequest right after the headers. Refused before that
            // message arrives, grpc's Python asyncio client can lose the status to a failed
            // write and report INTERNAL ("Internal error from Core"): so wait for the first
            // message (at most REFUSAL_READ_WAIT) and then refuse.
            let mut incoming = req.into_body();
            return Box::pin(async move {
                let first = std::future::poll_fn(|cx| Pin::new(&mut incoming).poll_frame(cx));
                let _ = tokio::time::timeout(REFUSAL_READ_WAIT, first).await;
                Ok(answer)
            });
        }
        if application && method != ATTACH {
            self.calls.in_flight.fetch_add(1, Ordering::SeqCst);
            recorder._in_flight = Some(InFlight(self.calls.clone()));
        }
        // The clone that was made ready handles this call (tower's convention).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        Box::pin(async move {
            let mut response = inner.call(req).await?;
            // A trailers-only answer (every error) carries its status in the headers.
            oversize_to_resource_exhausted(response.headers_mut());
            cap_grpc_message(response.headers_mut());
            recorder.code = code_name(response.headers());
            let (parts, body) = response.into_parts();
            Ok(http::Response::from_parts(parts, ObservedBody { inner: body, recorder: Some(recorder) }))
        })
    }
}

/// A response body that records the call's status from its trailers when it ends.
pub struct ObservedBody {
    inner: tonic::body::Body,
    recorder: Option<Recorder>,
}

impl Body for ObservedBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let this = self.get_mut();
        let mut polled = Pin::new(&mut this.inner).poll_frame(cx);
        if let Poll::Ready(frame) = &mut polled {
            match frame {
                Some(Ok(f)) => {
                    if let Some(trailers) = f.trailers_mut() {
                        oversize_to_resource_exhausted(trailers);
                        cap_grpc_message(trailers);
                        if let Some(r) = this.recorder.as_mut() {
                            r.code = code_name(trailers).or(r.code);
                        }
                        this.recorder = None;
                    }
                }
                Some(Err(_)) => {
                    if let Some(r) = this.recorder.as_mut() {
                        r.code = Some("INTERNAL");
                    }
                    this.recorder = None;
                }
                None => this.recorder = None,
            }
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn capped(message: &str) -> String {
        let mut h = http::HeaderMap::new();
        h.insert("grpc-message", http::HeaderValue::from_str(message).unwrap());
        cap_grpc_message(&mut h);
        h["grpc-message"].to_str().unwrap().to_string()
    }

    #[test]
    fn long_grpc_messages_are_cut_outside_escapes_and_characters() {
        let short = "symbol%20%27x%27%20not%20found";
        assert_eq!(capped(short), short);
        // 'é' is %C3%A9: six bytes, two decoded; a cut never splits an escape or a character.
        let long = format!("symbol%20%27{}%27", "%C3%A9".repeat(5000));
        let cut = capped(&long);
        assert!(cut.len() <= MAX_GRPC_MESSAGE + 9, "{}", cut.len());
        let body = cut.strip_suffix("%E2%80%A6").expect("an ellipsis");
        assert!(body.starts_with("symbol%20%27") && body.ends_with("%C3%A9"), "{}", &body[body.len() - 20..]);
        assert_eq!((body.len() - "symbol%20%27".len()) % 6, 0);
        let ascii = "a".repeat(10_000);
        assert_eq!(capped(&ascii), format!("{}%E2%80%A6", "a".repeat(MAX_GRPC_MESSAGE)));
    }
}
