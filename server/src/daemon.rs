//! `prrd serve`: binds the listeners, loads the registry, serves the services of its role
//! (Policy and Models; Training and Environments), health and reflection (and the metrics
//! endpoint with `/readyz` and `/livez`), polls the models root, rescans on SIGHUP and drains on
//! shutdown. Training and Environments exist only where the build has feature `train`.
//!
//! [`AppState`] holds every part of the running daemon; each service gets only the parts it
//! uses.
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

#[cfg(feature = "train")]
use prr_proto::v1::environments_server::EnvironmentsServer;
use prr_proto::v1::models_server::ModelsServer;
use prr_proto::v1::policy_server::PolicyServer;
#[cfg(feature = "train")]
use prr_proto::v1::training_server::TrainingServer;
use tokio::net::TcpListener;
use tokio::sync::watch;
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
use crate::config::{ConfigError, Role, ServeConfig};
use crate::datadir::DataDirLock;
#[cfg(feature = "train")]
use crate::jobs::Jobs;
#[cfg(feature = "train")]
use crate::remote::Hub;
use crate::serving::registry::Registry;
use crate::serving::repository::{self, Mirror};
use crate::telemetry::metrics::{self, Metrics};
use crate::telemetry::readiness::Readiness;

/// The parts of the running daemon.
pub struct AppState {
    /// The resolved configuration.
    pub config: ServeConfig,
    /// The served models.
    pub registry: Arc<Registry>,
    /// The local mirror of an object-store repository (`None`: the models root is a folder).
    pub mirror: Option<Arc<Mirror>>,
    /// The metrics.
    pub metrics: Arc<Metrics>,
    /// Whether the daemon is ready for traffic (health, `/readyz`).
    pub readiness: Arc<Readiness>,
    /// Cancelled when shutdown starts: long-lived streams end on it.
    pub shutdown: CancellationToken,
    /// Application calls in flight, and the draining flag.
    pub calls: Arc<Calls>,
    /// The training jobs (`None` in role `serve`).
    #[cfg(feature = "train")]
    pub jobs: Option<Arc<Jobs>>,
    /// The tokens; the call layer checks them before any service sees a call.
    pub auth: Arc<Auth>,
    /// The data folder's lock, held for the daemon's life (`None` in role `serve`, which has no
    /// data folder).
    pub data_lock: Option<DataDirLock>,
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
const SERVICES: [&str; 4] = [POLICY, "prr.v1.Models", "prr.v1.Training", "prr.v1.Environments"];
/// The service whose health follows the readiness.
const POLICY: &str = "prr.v1.Policy";
/// The readiness reason during the shutdown.
const SHUTTING_DOWN: &str = "shutting down";

/// A daemon with its listeners bound and its models loaded, ready to run.
pub struct Daemon {
    state: Arc<AppState>,
    listener: TcpListener,
    metrics_listener: Option<TcpListener>,
    tls: Option<tonic::transport::ServerTlsConfig>,
}

impl Daemon {
    /// Checks the folders, loads ONNX Runtime and every valid model version (an object-store
    /// repository: a trainer mirrors it first, a serving replica in the background once it
    /// runs), opens the job store if the role runs jobs, and binds the listeners.
    pub async fn bind(config: ServeConfig) -> Result<Daemon, StartError> {
        let role = config.role;
        let repository = match &config.repository.url {
            Some(url) => Some(repository::open(url, &config.repository.store_options, config.loading.max_file_bytes)?),
            None => None,
        };
        if let Some(scratch) = &config.scratch {
            std::fs::create_dir_all(scratch)
                .map_err(|e| ConfigError(format!("cannot create the folder {}: {e}", scratch.display())))?;
        }
        if repository.is_some() {
            std::fs::create_dir_all(&config.models)
                .map_err(|e| ConfigError(format!("cannot create the models cache {}: {e}", config.models.display())))?;
        } else if !config.models.is_dir() {
            return Err(ConfigError(format!("the models root {} is not a folder", config.models.display())).into());
        }
        // First: a second daemon must not touch the tokens or the job store of the first.
        let data_lock = match role.trains() {
            true => {
                std::fs::create_dir_all(&config.data_dir).map_err(|e| {
                    ConfigError(format!("cannot create the data folder {}: {e}", config.data_dir.display()))
                })?;
                Some(DataDirLock::acquire(&config.data_dir)?)
            }
            false => None,
        };
        let auth = Arc::new(Auth::load(&config.auth)?);
        let tls = config.tls.as_ref().map(|t| t.load()).transpose()?;
        prr_engine::runtime::init().map_err(|e| anyhow::anyhow!("{e}"))?;
        let metrics = Metrics::new();
        let registry =
            Arc::new(Registry::new(&config.models, config.batch, metrics.clone()).with_loading(config.loading));
        let mirror = repository.map(|r| Mirror::new(r, registry.clone(), metrics.clone()));
        let readiness = Arc::new(Readiness::new("the models are not loaded yet"));
        if let (Some(mirror), true) = (&mirror, role.trains()) {
            // A trainer builds on the versions of the repository and recognises its own among
            // them after a restart (jobs::recovery): it needs the repository before its jobs.
            mirror.sync().await.map_err(|e| anyhow::anyhow!("the trainer cannot read its model repository: {e}"))?;
        }
        let statuses =
            registry.rescan(None).await.map_err(|e| anyhow::anyhow!("scanning {}: {e}", config.models.display()))?;
        let served = registry.snapshot().version_count();
        let failed: usize = statuses.iter().map(|s| s.failures.len()).sum();
        tracing::info!(root = %config.models.display(), served, failed, "models loaded");
        if mirror.is_none() || role.trains() {
            metrics.repository_up.set(1);
            readiness.set_ready();
            if served == 0 {
                tracing::warn!(root = %config.models.display(), "no model is served; add one and call ReloadModel or send SIGHUP");
            }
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
        let jobs = match role.trains() {
            true => {
                let hub = Hub::new(config.remote);
                let publish = mirror.as_ref().map(|m| m.repository().clone());
                Some(
                    Jobs::open(&config.data_dir, registry.clone(), metrics.clone(), config.jobs, hub, publish)
                        .map_err(|e| anyhow::anyhow!("the job store in {}: {e:#}", config.data_dir.display()))?,
                )
            }
            false => None,
        };
        let action_streams = ActionStreams::new(&config.transport);
        let state = Arc::new(AppState {
            action_streams,
            config,
            registry,
            mirror,
            metrics,
            readiness,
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
        let health_task = tokio::spawn(report_health(health.clone(), config.role, state.readiness.subscribe()));
        let (reflection, reflection_alpha) = reflection()?;
        let services = services(&state);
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
        let layer =
            RpcLayer::new(state.metrics.clone(), calls.clone()).with_auth(state.auth.clone()).with_role(config.role);
        let server = builder
            .layer(layer)
            .add_service(health_service)
            .add_service(reflection)
            .add_service(reflection_alpha)
            .add_optional_service(services.policy)
            .add_optional_service(services.models);
        #[cfg(feature = "train")]
        let server = server.add_optional_service(services.training).add_optional_service(services.environments);
        let server =
            server.serve_with_incoming_shutdown(transport::incoming(listener, limits), stop.clone().cancelled_owned());
        let mut server = tokio::spawn(server);
        let metrics_task = metrics_listener.map(|l| {
            tracing::info!(endpoint = %metrics::describe(l.local_addr().ok()), "metrics");
            tokio::spawn(metrics::serve(l, state.metrics.clone(), state.readiness.clone(), stop.clone()))
        });
        let rescans = tokio::spawn(rescan_on_hangup(state.clone()));
        let polls = poll_repository(&state);

        tokio::select! {
            _ = shutdown => {}
            ended = &mut server => {
                rescans.abort();
                for p in &polls {
                    p.abort();
                }
                return match ended {
                    Ok(Ok(())) => Ok(()),
                    Ok(Err(e)) => Err(anyhow::anyhow!("the gRPC server stopped: {e}")),
                    Err(e) => Err(anyhow::anyhow!("the gRPC server task failed: {e}")),
                };
            }
        }
        let grace = tokio::time::Instant::now() + config.grace_period;
        tracing::info!(in_flight = calls.in_flight(), grace_secs = config.grace_period.as_secs_f64(), "shutting down");
        state.readiness.set_not_ready(SHUTTING_DOWN);
        // The health task sets every service NOT_SERVING on the change and ends.
        let _ = health_task.await;
        calls.start_draining();
        state.shutdown.cancel();
        rescans.abort();
        if let Some(m) = &state.mirror {
            m.stop();
        }
        for p in &polls {
            p.abort();
        }
        if tokio::time::timeout_at(grace, calls.idle()).await.is_err() {
            tracing::warn!(abandoned = calls.in_flight(), "grace period over; abandoning calls in flight");
        }
        // Running jobs checkpoint and stop; they resume at the next start.
        #[cfg(feature = "train")]
        if let Some(jobs) = state.jobs.clone() {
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
        if let Some(scratch) = &config.scratch
            && let Err(e) = std::fs::remove_dir_all(scratch)
        {
            tracing::warn!(folder = %scratch.display(), error = %e, "cannot remove the temporary folder");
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

/// The application services the role runs, each with the parts of the state it uses and the
/// message limit. The call layer answers the others with UNIMPLEMENTED naming the role.
struct Services {
    policy: Option<PolicyServer<PolicyApi>>,
    models: Option<ModelsServer<ModelsApi>>,
    #[cfg(feature = "train")]
    training: Option<TrainingServer<TrainingApi>>,
    #[cfg(feature = "train")]
    environments: Option<EnvironmentsServer<EnvironmentsApi>>,
}

/// The one place that decides which services run: [`Role`] and the parts the daemon has.
fn services(state: &AppState) -> Services {
    let limit = state.config.max_message_bytes;
    let serves = state.config.role.serves();
    let policy = serves.then(|| PolicyApi {
        registry: state.registry.clone(),
        metrics: state.metrics.clone(),
        shutdown: state.shutdown.clone(),
        streams: state.action_streams.clone(),
    });
    let models = serves.then(|| ModelsApi { registry: state.registry.clone(), mirror: state.mirror.clone() });
    #[cfg(feature = "train")]
    let jobs = state.jobs.as_ref().filter(|_| state.config.role.trains());
    #[cfg(feature = "train")]
    let training = jobs.map(|jobs| TrainingApi { jobs: jobs.clone(), shutdown: state.shutdown.clone() });
    #[cfg(feature = "train")]
    let environments = jobs.map(|jobs| EnvironmentsApi { hub: jobs.hub().clone(), jobs: jobs.clone() });
    Services {
        policy: policy.map(|s| PolicyServer::new(s).max_decoding_message_size(limit).max_encoding_message_size(limit)),
        models: models.map(|s| ModelsServer::new(s).max_decoding_message_size(limit).max_encoding_message_size(limit)),
        #[cfg(feature = "train")]
        training: training
            .map(|s| TrainingServer::new(s).max_decoding_message_size(limit).max_encoding_message_size(limit)),
        #[cfg(feature = "train")]
        environments: environments
            .map(|s| EnvironmentsServer::new(s).max_decoding_message_size(limit).max_encoding_message_size(limit)),
    }
}

/// Reports the health of the services `role` runs: `""` and `prr.v1.Policy` follow the
/// readiness (NOT_SERVING until the models are loaded), the others serve from the start; every
/// one goes NOT_SERVING at the shutdown, when this returns.
async fn report_health(health: HealthReporter, role: Role, mut readiness: watch::Receiver<Option<String>>) {
    let services: Vec<&str> = SERVICES.into_iter().filter(|s| role.refusal(s).is_none()).collect();
    for s in services.iter().filter(|s| **s != POLICY) {
        health.set_service_status(s, ServingStatus::Serving).await;
    }
    loop {
        let reason = readiness.borrow_and_update().clone();
        if reason.as_deref() == Some(SHUTTING_DOWN) {
            health.set_service_status("", ServingStatus::NotServing).await;
            for s in &services {
                health.set_service_status(s, ServingStatus::NotServing).await;
            }
            return;
        }
        let status = if reason.is_none() { ServingStatus::Serving } else { ServingStatus::NotServing };
        health.set_service_status("", status).await;
        if services.contains(&POLICY) {
            health.set_service_status(POLICY, status).await;
        }
        if readiness.changed().await.is_err() {
            return;
        }
    }
}

/// Starts polling the models root: the mirror's poll loop (and the trainer's sweep), or the
/// rescans of a folder.
fn poll_repository(state: &Arc<AppState>) -> Vec<tokio::task::JoinHandle<()>> {
    let config = &state.config.repository;
    match &state.mirror {
        Some(mirror) => {
            let readiness = state.readiness.clone();
            let mut tasks = vec![tokio::spawn(mirror.clone().run(config.poll, move || readiness.set_ready()))];
            if let (true, Some(after)) = (state.config.role.trains(), config.sweep_after) {
                tasks.push(tokio::spawn(mirror.clone().sweep_every(after)));
            }
            tasks
        }
        None => {
            vec![tokio::spawn(repository::rescan_every(state.registry.clone(), state.metrics.clone(), config.poll))]
        }
    }
}

/// Rescans the models root on every SIGHUP (an object-store repository: polls it first).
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
        if let Some(mirror) = &state.mirror
            && let Err(e) = mirror.sync().await
        {
            tracing::warn!(error = %e, "cannot poll the model repository");
        }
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
