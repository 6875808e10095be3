//! `prrd serve`: binds the listeners, loads the registry, serves Policy, Models, health and
//! reflection (and the metrics endpoint), Training and Environments where the build has feature
//! `train` ([`training_services`]), rescans on SIGHUP and drains on shutdown.
//!
//! [`AppState`] holds every part of the running daemon; each service gets only the parts it
//! uses.
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use prr_proto::v1::environments_server::EnvironmentsServer;
use prr_proto::v1::models_server::ModelsServer;
use prr_proto::v1::policy_server::PolicyServer;
use prr_proto::v1::training_server::TrainingServer;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::api::auth::Auth;
#[cfg(feature = "train")]
use crate::api::environments::EnvironmentsApi;
use crate::api::layer::{Calls, RpcLayer};
use crate::api::models::ModelsApi;
use crate::api::policy::PolicyApi;
#[cfg(feature = "train")]
use crate::api::training::TrainingApi;
use crate::api::transport::{self, ActionStreams};
use crate::config::{ConfigError, ServeConfig};
use crate::datadir::DataDirLock;
#[cfg(feature = "train")]
use crate::jobs::Jobs;
#[cfg(feature = "train")]
use crate::remote::Hub;
use crate::serving::registry::Registry;
use crate::telemetry::metrics::{self, Metrics};

/// The parts of the running daemon.
pub struct AppState {
    /// The resolved configuration.
    pub config: ServeConfig,
    /// The served models.
    pub registry: Arc<Registry>,
    /// The metrics.
    pub metrics: Arc<Metrics>,
    /// Cancelled when shutdown starts: long-lived streams end on it.
    pub shutdown: CancellationToken,
    /// Application calls in flight, and the draining flag.
    pub calls: Arc<Calls>,
    /// The training jobs.
    #[cfg(feature = "train")]
    pub jobs: Arc<Jobs>,
    /// The tokens; the call layer checks them before any service sees a call.
    pub auth: Arc<Auth>,
    /// The data folder's lock, held for the daemon's life.
    pub data_lock: DataDirLock,
    /// The open `StreamActions` streams, per connection and in total.
    pub action_streams: Arc<ActionStreams>,
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// A configuration that cannot work (exit code 64).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Anything else.
    #[error(transparent)]
    Other(#[from] anyhow::Error),
}

/// Names of the services whose health is reported (besides the overall `""`).
#[cfg(feature = "train")]
const SERVICES: &[&str] = &["prr.v1.Policy", "prr.v1.Models", "prr.v1.Training", "prr.v1.Environments"];
/// Names of the services whose health is reported (besides the overall `""`).
#[cfg(not(feature = "train"))]
const SERVICES: &[&str] = &["prr.v1.Policy", "prr.v1.Models"];

/// A daemon with its listeners bound and its models loaded, ready to run.
pub struct Daemon {
    state: Arc<AppState>,
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    tls: Option<tonic::transport::ServerTlsConfig>,
}

impl Daemon {
    /// Checks the folders, loads ONNX Runtime and every valid model version, and binds the
    /// listeners.
    pub async fn bind(config: ServeConfig) -> Result<Daemon, StartError> {
        if !config.models.is_dir() {
            return Err(ConfigError(format!("the models root {} is not a folder", config.models.display())).into());
        }
        std::fs::create_dir_all(&config.data_dir)
            .map_err(|e| ConfigError(format!("cannot create the data folder {}: {e}", config.data_dir.display())))?;
        // First: a second daemon must not touch the tokens or the job store of the first.
        let data_lock = DataDirLock::acquire(&config.data_dir)?;
        let auth = Arc::new(Auth::load(&config.auth)?);
        let tls = config.tls.as_ref().map(|t| t.load()).transpose()?;
        prr_engine::runtime::init().map_err(|e| anyhow::anyhow!("{e}"))?;
        let metrics = Metrics::new();
        let registry =
            Arc::new(Registry::new(&config.models, config.batch, metrics.clone()).with_loading(config.loading));
        let statuses =
            registry.rescan(None).await.map_err(|e| anyhow::anyhow!("scanning {}: {e}", config.models.display()))?;
        let served = registry.snapshot().version_count();
        let failed: usize = statuses.iter().map(|s| s.failures.len()).sum();
        tracing::info!(root = %config.models.display(), served, failed, "models loaded");
        if served == 0 {
            tracing::warn!(root = %config.models.display(), "no model is served; add one and call ReloadModel or send SIGHUP");
        }
        let listener = TcpListener::bind(config.listen)
            .await
            .map_err(|e| ConfigError(format!("cannot listen on {}: {e}", config.listen)))?;
        let metrics_listener = match config.metrics_listen {
            Some(a) => Some(
                TcpListener::bind(a)
                    .await
                    .map_err(|e| ConfigError(format!("cannot listen on {a} for metrics: {e}")))?,
            ),
            None => None,
        };
        // Last: the pool's threads start here, and nothing after this may fail.
        #[cfg(feature = "train")]
        let jobs =
            Jobs::open(&config.data_dir, registry.clone(), metrics.clone(), config.jobs, Hub::new(config.remote))
                .map_err(|e| anyhow::anyhow!("the job store in {}: {e:#}", config.data_dir.display()))?;
        let action_streams = ActionStreams::new(&config.transport);
        let state = Arc::new(AppState {
            action_streams,
            config,
            registry,
            metrics,
            shutdown: CancellationToken::new(),
            calls: Arc::new(Calls::default()),
            auth,
            #[cfg(feature = "train")]
            jobs,
            data_lock,
        });
        Ok(Daemon { state, listener, metrics_listener, tls })
    }

    /// The gRPC address actually bound.
    pub fn local_addr(&self) -> SocketAddr {
        self.listener.local_addr().unwrap_or(self.state.config.listen)
    }

    /// The metrics address actually bound, if enabled.
    pub fn metrics_addr(&self) -> Option<SocketAddr> {
        self.metrics_listener.as_ref().and_then(|l| l.local_addr().ok())
    }

    /// The shared state (for embedding and tests).
    pub fn state(&self) -> Arc<AppState> {
        self.state.clone()
    }

    /// Serves until `shutdown` resolves, then drains: health goes NOT_SERVING, new application
    /// calls get UNAVAILABLE, streams end after their queued requests, and calls in flight get
    /// the grace period to finish.
    pub async fn run(self, shutdown: impl Future<Output = ()> + Send) -> anyhow::Result<()> {
        let Daemon { state, listener, metrics_listener, tls } = self;
        let config = &state.config;
        let (health, health_service) = tonic_health::server::health_reporter();
        set_health(&health, ServingStatus::Serving).await;
        let (reflection, reflection_alpha) = reflection()?;
        let (policy, models) = services(&state);
        let (training, environments) = training_services(&state);
        let calls = state.calls.clone();
        let stop = CancellationToken::new();
        let limits = &config.transport;
        let mut builder = tonic::transport::Server::builder()
            .max_concurrent_streams(limits.http2_max_concurrent_streams)
            .http2_keepalive_interval(limits.http2_keepalive_interval)
            .http2_keepalive_timeout(Some(limits.http2_keepalive_timeout));
        if let Some(tls) = tls {
            builder = builder.tls_config(tls)?;
        }
        let server = builder
            .layer(RpcLayer::new(state.metrics.clone(), calls.clone()).with_auth(state.auth.clone()))
            .add_service(health_service)
            .add_service(reflection)
            .add_service(reflection_alpha)
            .add_service(policy)
            .add_service(models)
            .add_service(training)
            .add_service(environments)
            .serve_with_incoming_shutdown(transport::incoming(listener, limits), stop.clone().cancelled_owned());
        let mut server = tokio::spawn(server);
        let metrics_task = metrics_listener.map(|l| {
            tracing::info!(endpoint = %metrics::describe(l.local_addr().ok()), "metrics");
            tokio::spawn(metrics::serve(l, state.metrics.clone(), stop.clone()))
        });
        let rescans = tokio::spawn(rescan_on_hangup(state.clone()));

        tokio::select! {
            _ = shutdown => {}
            ended = &mut server => {
                rescans.abort();
                return match ended {
                    Ok(Ok(())) => Ok(()),
                    Ok(Err(e)) => Err(anyhow::anyhow!("the gRPC server stopped: {e}")),
                    Err(e) => Err(anyhow::anyhow!("the gRPC server task failed: {e}")),
                };
            }
        }
        let grace = tokio::time::Instant::now() + config.grace_period;
        tracing::info!(in_flight = calls.in_flight(), grace_secs = config.grace_period.as_secs_f64(), "shutting down");
        set_health(&health, ServingStatus::NotServing).await;
        calls.start_draining();
        state.shutdown.cancel();
        rescans.abort();
        if tokio::time::timeout_at(grace, calls.idle()).await.is_err() {
            tracing::warn!(abandoned = calls.in_flight(), "grace period over; abandoning calls in flight");
        }
        // Running jobs checkpoint and stop; they resume at the next start.
        #[cfg(feature = "train")]
        {
            let jobs = state.jobs.clone();
            let left = grace.saturating_duration_since(tokio::time::Instant::now()).max(Duration::from_secs(2));
            let _ = tokio::task::spawn_blocking(move || jobs.shutdown(left)).await;
        }
        // Only health watches and reflection streams can remain: give them a moment, no more.
        stop.cancel();
        let last = grace.min(tokio::time::Instant::now() + Duration::from_secs(1));
        if tokio::time::timeout_at(last, &mut server).await.is_err() {
            server.abort();
        }
        if let Some(t) = metrics_task {
            let _ = tokio::time::timeout(Duration::from_secs(1), t).await;
        }
        tracing::info!("stopped");
        Ok(())
    }
}

type Reflection<T> = tonic_reflection::server::v1::ServerReflectionServer<T>;
type ReflectionAlpha<T> = tonic_reflection::server::v1alpha::ServerReflectionServer<T>;

/// Server reflection of `prr.v1` and health: v1, and v1alpha for older clients (grpcurl 1.8 asks
/// only v1alpha).
#[allow(clippy::type_complexity)]
fn reflection() -> anyhow::Result<(
    Reflection<impl tonic_reflection::server::v1::ServerReflection>,
    ReflectionAlpha<impl tonic_reflection::server::v1alpha::ServerReflection>,
)> {
    let builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(prr_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    Ok((builder().build_v1()?, builder().build_v1alpha()?))
}

/// The serving services, each with the parts of the state it uses and the message limit.
fn services(state: &AppState) -> (PolicyServer<PolicyApi>, ModelsServer<ModelsApi>) {
    let limit = state.config.max_message_bytes;
    let policy = PolicyApi {
        registry: state.registry.clone(),
        metrics: state.metrics.clone(),
        shutdown: state.shutdown.clone(),
        streams: state.action_streams.clone(),
    };
    let models = ModelsApi { registry: state.registry.clone() };
    (
        PolicyServer::new(policy).max_decoding_message_size(limit).max_encoding_message_size(limit),
        ModelsServer::new(models).max_decoding_message_size(limit).max_encoding_message_size(limit),
    )
}

/// Training and Environments over the job pool and the hub of remote environments.
#[cfg(feature = "train")]
fn training_services(state: &AppState) -> (TrainingServer<TrainingApi>, EnvironmentsServer<EnvironmentsApi>) {
    let limit = state.config.max_message_bytes;
    let training = TrainingApi { jobs: state.jobs.clone(), shutdown: state.shutdown.clone() };
    let environments = EnvironmentsApi { hub: state.jobs.hub().clone(), jobs: state.jobs.clone() };
    (
        TrainingServer::new(training).max_decoding_message_size(limit).max_encoding_message_size(limit),
        EnvironmentsServer::new(environments).max_decoding_message_size(limit).max_encoding_message_size(limit),
    )
}

/// Training and Environments in a build without `train`: stand-ins that answer every call with
/// UNIMPLEMENTED, naming the build that runs them.
#[cfg(not(feature = "train"))]
fn training_services(_: &AppState) -> (Absent<TrainingServer<()>>, Absent<EnvironmentsServer<()>>) {
    let why = |service: &str| {
        format!(
            "this prrd was built without the `train` feature: {service} is run by a prrd built with it (--role train or all)"
        )
    };
    (Absent::new(why("Training")), Absent::new(why("Environments")))
}

/// Stands in for the service `S`, under its name, where this prrd does not run it: every call
/// gets UNIMPLEMENTED with a message that says why, rather than the bare UNIMPLEMENTED of an
/// unknown service.
#[cfg(not(feature = "train"))]
pub struct Absent<S> {
    why: Arc<str>,
    service: std::marker::PhantomData<fn() -> S>,
}

#[cfg(not(feature = "train"))]
impl<S> Absent<S> {
    /// A stand-in whose calls fail with `why`.
    pub fn new(why: impl Into<Arc<str>>) -> Self {
        Absent { why: why.into(), service: std::marker::PhantomData }
    }
}

#[cfg(not(feature = "train"))]
impl<S> Clone for Absent<S> {
    fn clone(&self) -> Self {
        Absent::new(self.why.clone())
    }
}

#[cfg(not(feature = "train"))]
impl<S: tonic::server::NamedService> tonic::server::NamedService for Absent<S> {
    const NAME: &'static str = S::NAME;
}

#[cfg(not(feature = "train"))]
impl<S, B> tower::Service<http::Request<B>> for Absent<S> {
    type Response = http::Response<tonic::body::Body>;
    type Error = std::convert::Infallible;
    type Future = std::future::Ready<Result<Self::Response, Self::Error>>;

    fn poll_ready(&mut self, _: &mut std::task::Context<'_>) -> std::task::Poll<Result<(), Self::Error>> {
        std::task::Poll::Ready(Ok(()))
    }

    fn call(&mut self, _: http::Request<B>) -> Self::Future {
        std::future::ready(Ok(tonic::Status::unimplemented(self.why.as_ref()).into_http()))
    }
}

async fn set_health(health: &HealthReporter, status: ServingStatus) {
    health.set_service_status("", status).await;
    for s in SERVICES {
        health.set_service_status(s, status).await;
    }
}

/// Rescans the models root on every SIGHUP.
async fn rescan_on_hangup(state: Arc<AppState>) {
    let mut hangups = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!(error = %e, "cannot listen for SIGHUP; rescans only through ReloadModel");
            return;
        }
    };
    while hangups.recv().await.is_some() {
        tracing::info!("SIGHUP: rescanning the models root");
        match state.registry.rescan(None).await {
            Ok(statuses) => {
                for s in statuses.iter().filter(|s| !s.loaded.is_empty() || !s.failures.is_empty()) {
                    tracing::info!(model = %s.name, loaded = ?s.loaded, failed = s.failures.len(), latest = s.latest(), "rescanned");
                }
            }
            Err(e) => tracing::warn!(error = %e, "rescan failed"),
        }
    }
}

#[cfg(all(test, not(feature = "train")))]
mod tests {
    use prr_proto::v1 as pb;
    use prr_proto::v1::environments_client::EnvironmentsClient;
    use prr_proto::v1::training_client::TrainingClient;
    use tonic::Code;
    use tonic::metadata::MetadataValue;
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus as Health};

    use super::*;

    #[tokio::test]
    async fn a_serving_build_answers_training_and_environments_with_unimplemented() {
        let dir = std::env::temp_dir().join(format!("prrd-serving-build-{}", std::process::id()));
        let models = dir.join("models");
        std::fs::create_dir_all(&models).unwrap();
        let config = ServeConfig::for_tests(&models, &dir.join("data"));
        let token_file = config.auth.admin_token_file.clone();
        let daemon = Daemon::bind(config).await.unwrap();
        let addr = daemon.local_addr();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let run = tokio::spawn(daemon.run(async move {
            let _ = stopped.await;
        }));
        let channel =
            tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
        let bearer: MetadataValue<_> =
            format!("Bearer {}", std::fs::read_to_string(token_file).unwrap().trim()).parse().unwrap();
        let admin = move |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", bearer.clone());
            Ok(r)
        };
        let mut training = TrainingClient::with_interceptor(channel.clone(), admin.clone());
        let refused = training.list_jobs(pb::ListJobsRequest::default()).await.unwrap_err();
        let why = "this prrd was built without the `train` feature: Training is run by a prrd built with it (--role \
                   train or all)";
        assert_eq!((refused.code(), refused.message()), (Code::Unimplemented, why));
        let refused = training.submit_job(pb::SubmitJobRequest::default()).await.unwrap_err();
        assert_eq!(refused.code(), Code::Unimplemented);
        let mut environments = EnvironmentsClient::with_interceptor(channel.clone(), admin);
        let refused = environments.attach(tokio_stream::iter(Vec::<pb::GameMessage>::new())).await.unwrap_err();
        assert_eq!(refused.code(), Code::Unimplemented);
        assert!(refused.message().contains(": Environments is run by a prrd built with it"), "{}", refused.message());

        // Health names only what this build serves.
        let mut health = HealthClient::new(channel);
        let check = |service: &str| HealthCheckRequest { service: service.into() };
        let policy = health.check(check("prr.v1.Policy")).await.unwrap().into_inner();
        assert_eq!(policy.status, Health::Serving as i32);
        let training = health.check(check("prr.v1.Training")).await.unwrap_err();
        assert_eq!(training.code(), Code::NotFound);

        stop.send(()).unwrap();
        run.await.unwrap().unwrap();
        std::fs::remove_dir_all(dir).unwrap();
    }
}
