//! Prometheus metrics of the daemon and the tiny HTTP endpoint that serves them at `/metrics`.
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use super::readiness::Readiness;

/// Labels of a finished RPC.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    /// The gRPC method, e.g. `prr.v1.Policy/GetAction`.
    pub method: &'static str,
    /// The gRPC status code name, e.g. `OK`, `INVALID_ARGUMENT`.
    pub code: &'static str,
}

/// Labels by method only.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct MethodLabels {
    /// The gRPC method.
    pub method: &'static str,
}

/// Labels of the jobs gauge.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct JobStateLabels {
    /// `queued`, `running`, `succeeded`, `failed` or `cancelled`.
    pub state: &'static str,
}

/// The method label of `StreamActions`.
pub const STREAM_ACTIONS: &str = "prr.v1.Policy/StreamActions";

type HistogramFamily<L> = Family<L, Histogram, fn() -> Histogram>;

/// Every metric the daemon exports.
pub struct Metrics {
    registry: Registry,
    /// Finished RPCs by method and status code.
    pub requests: Family<RequestLabels, Counter>,
    /// Latency of unary RPCs, and of each message of `StreamActions`, in seconds.
    pub latency: HistogramFamily<MethodLabels>,
    /// Observation rows per inference batch.
    pub batch_rows: Histogram,
    /// Requests per inference batch.
    pub batch_requests: Histogram,
    /// Time from enqueueing to the start of the batch, in seconds.
    pub queue_wait: Histogram,
    /// Model versions being served.
    pub models_loaded: Gauge,
    /// Training jobs in the store, by state.
    pub jobs: Family<JobStateLabels, Gauge>,
    /// Checkpoints written by training jobs.
    pub job_checkpoints: Counter,
    /// Inference batches run (jobs read it to see whether serving is busy).
    pub inference_batches: Counter,
    /// 1 when the last poll of the models root (folder or object store) succeeded, else 0.
    pub repository_up: Gauge,
    /// Polls of the models root that failed (the store did not answer, the folder is unreadable).
    pub repository_poll_errors: Counter,
    /// Unix time in seconds of the last successful poll.
    pub repository_last_success: Gauge,
    /// Versions of the repository refused (a bad manifest, a file that does not match it) or that
    /// failed to load after their fetch.
    pub repository_versions_refused: Counter,
    /// Versions fetched from an object-store repository into the local mirror.
    pub repository_versions_fetched: Counter,
}

fn latency_histogram() -> Histogram {
    // 10 us .. ~5 s.
    Histogram::new(exponential_buckets(1e-5, 2.0, 20))
}

impl Metrics {
    /// Creates and registers every metric (prefix `prrd`).
    pub fn new() -> Arc<Self> {
        let mut registry = Registry::with_prefix("prrd");
        let requests = Family::<RequestLabels, Counter>::default();
        let latency: HistogramFamily<MethodLabels> = Family::new_with_constructor(latency_histogram);
        let batch_rows = Histogram::new(exponential_buckets(1.0, 2.0, 14));
        let batch_requests = Histogram::new(exponential_buckets(1.0, 2.0, 12));
        let queue_wait = latency_histogram();
        let models_loaded = Gauge::default();
        registry.register("requests", "Finished gRPC calls by method and status code", requests.clone());
        registry.register(
            "request_duration_seconds",
            "Latency of unary calls and of each StreamActions message",
            latency.clone(),
        );
        registry.register("batch_rows", "Observation rows per inference batch", batch_rows.clone());
        registry.register("batch_requests", "Requests per inference batch", batch_requests.clone());
        registry.register("queue_wait_seconds", "Time a request waited for its inference batch", queue_wait.clone());
        registry.register("models_loaded", "Model versions being served", models_loaded.clone());
        let jobs = Family::<JobStateLabels, Gauge>::default();
        let job_checkpoints = Counter::default();
        registry.register("jobs", "Training jobs in the job store, by state", jobs.clone());
        registry.register("job_checkpoints", "Checkpoints written by training jobs", job_checkpoints.clone());
        let inference_batches = Counter::default();
        registry.register("inference_batches", "Inference batches run", inference_batches.clone());
        let (repository_up, repository_last_success) = (Gauge::default(), Gauge::default());
        let (repository_poll_errors, repository_versions_refused, repository_versions_fetched) =
            (Counter::default(), Counter::default(), Counter::default());
        registry.register(
            "repository_up",
            "1 when the last poll of the models root or repository succeeded, else 0",
            repository_up.clone(),
        );
        registry.register(
            "repository_poll_errors",
            "Polls of the models root or repository that failed",
            repository_poll_errors.clone(),
        );
        registry.register(
            "repository_last_success_timestamp_seconds",
            "Unix time of the last successful poll of the models root or repository",
            repository_last_success.clone(),
        );
        registry.register(
            "repository_versions_refused",
            "Versions refused (bad manifest, file not matching it) or that failed to load after their fetch",
            repository_versions_refused.clone(),
        );
        registry.register(
            "repository_versions_fetched",
            "Versions fetched from an object-store repository into the local mirror",
            repository_versions_fetched.clone(),
        );
        Arc::new(Metrics {
            repository_up,
            repository_poll_errors,
            repository_last_success,
            repository_versions_refused,
            repository_versions_fetched,
            registry,
            requests,
            latency,
            batch_rows,
            batch_requests,
            queue_wait,
            models_loaded,
            jobs,
            job_checkpoints,
            inference_batches,
        })
    }

    /// Counts a finished call and, when given, its latency.
    pub fn record_call(&self, method: &'static str, code: &'static str, latency: Option<Duration>) {
        self.requests.get_or_create(&RequestLabels { method, code }).inc();
        if let Some(l) = latency {
            self.latency.get_or_create(&MethodLabels { method }).observe(l.as_secs_f64());
        }
    }

    /// Records the latency of one answered `StreamActions` message.
    pub fn record_stream_message(&self, latency: Duration) {
        self.latency.get_or_create(&MethodLabels { method: STREAM_ACTIONS }).observe(latency.as_secs_f64());
    }

    /// The Prometheus text exposition of every metric.
    pub fn encode(&self) -> String {
        let mut out = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::prometheus_text::encode(&mut out, &self.registry);
        out
    }
}

/// Serves `GET /metrics`, `/readyz` (200 when ready, else 503 with the reason) and `/livez`
/// (200 while the process serves) on `listener` until `stop` is cancelled.
pub async fn serve(
    listener: TcpListener,
    metrics: Arc<Metrics>,
    readiness: Arc<Readiness>,
    stop: CancellationToken,
) -> std::io::Result<()> {
    use axum::routing::get;
    let plain = [(http::header::CONTENT_TYPE, "text/plain; charset=utf-8")];
    let app = axum::Router::new()
        .route("/livez", get(move || async move { (plain, "alive\n") }))
        .route(
            "/readyz",
            get(move || {
                let reason = readiness.reason();
                async move {
                    match reason {
                        None => (http::StatusCode::OK, plain, "ready\n".to_string()),
                        Some(r) => (http::StatusCode::SERVICE_UNAVAILABLE, plain, format!("not ready: {r}\n")),
                    }
                }
            }),
        )
        .route(
            "/metrics",
            get(move || {
                let metrics = metrics.clone();
                async move {
                    (
                        [(http::header::CONTENT_TYPE, prometheus_client::encoding::prometheus_text::CONTENT_TYPE)],
                        metrics.encode(),
                    )
                }
            }),
        );
    axum::serve(listener, app).with_graceful_shutdown(stop.cancelled_owned()).await
}

/// The address the metrics endpoint is bound to, for logs.
pub fn describe(addr: Option<SocketAddr>) -> String {
    addr.map_or_else(|| "off".to_string(), |a| format!("http://{a}/metrics"))
}
