//! Integration test helpers: models of the shipped model's shape, and a daemon on an ephemeral
//! port with real clients ([`TestDaemon`], the one Rust fixture that starts a daemon in-process).
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use prr_client::remote::TlsOptions;
use prr_client::{AuthedChannel, BearerToken, Remote};
use prr_engine::artifact::{self, Model, Provenance};
use prr_engine::env::Rng;
use prr_engine::mlp::{Activation, Mlp};
use prr_engine::space::ActionSpace;
use prr_engine::stack::{Module, Stack, Task};
use prr_proto::v1::models_client::ModelsClient;
use prr_proto::v1::policy_client::PolicyClient;
use prr_server::config::ServeConfig;
use prr_server::daemon::{AppState, Daemon, StartError};
use rand::{Rng as _, SeedableRng};
use tokio::sync::oneshot;
use tonic::transport::Channel;
use tonic_health::pb::health_client::HealthClient;

pub mod cluster;
pub mod fuzz;
/// moto's S3 server, the fixture prr-repository's own tests use.
#[path = "../../repository/tests/support/moto.rs"]
pub mod moto;
pub mod process;

/// The shipped model's name.
pub const SHIPPED: &str = "fetch-the-key";
/// Observation length of the shipped model.
pub const OBS: usize = 27;

/// A random model of the shipped model's shape: 27 observations, Discrete{4}, modules L0
/// (mask key1, key2), L1.1 (key1) and L1.2 (key2), tasks key1 and key2.
pub fn test_model(name: &str, version: u32, seed: u64) -> Model {
    let mut rng = Rng::seed_from_u64(seed);
    let mut stack = Stack::new(OBS, ActionSpace::Discrete { n: 4 });
    for t in ["key1", "key2"] {
        stack.tasks.push(Task { name: t.into(), weights: vec![], log_std: None });
    }
    let modules: [(u32, &str, &[&str]); 3] =
        [(0, "L0", &["key1", "key2"]), (1, "L1.1", &["key1"]), (1, "L1.2", &["key2"])];
    for (level, id, mask) in modules {
        // Output gain 1 (not the usual 0.01) so that the distributions are far from uniform.
        let mlp = Mlp::orthogonal(&[OBS, 64, 64, 4], 1.0, Activation::Tanh, &mut rng);
        stack.push_module(Module { level, id: id.into(), mask: mask.iter().map(|s| s.to_string()).collect(), mlp });
    }
    stack.tasks[0].weights = vec![0.6, 0.9, 0.0];
    stack.tasks[1].weights = vec![0.5, 0.0, 0.8];
    let provenance = Provenance { seeds: vec![seed], notes: "random test model".into(), ..Provenance::default() };
    Model { name: name.into(), version, stack, provenance }
}

/// Saves [`test_model`] under `root`.
pub fn save_test_model(root: &Path, name: &str, version: u32, seed: u64) -> prr_engine::Result<PathBuf> {
    artifact::save(&test_model(name, version, seed), root)
}

/// The workspace folder.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf)
}

/// The shipped models root (`<workspace>/models`) if it holds `fetch-the-key` with a version.
pub fn shipped_models_root() -> Option<PathBuf> {
    let root = workspace().join("models");
    (!artifact::versions(&root, SHIPPED).ok()?.is_empty()).then_some(root)
}

/// `n` observations of length `width`, uniform in [-2, 2], row-major.
pub fn observations(seed: u64, n: usize, width: usize) -> Vec<f32> {
    let mut rng = Rng::seed_from_u64(seed);
    (0..n * width).map(|_| rng.random_range(-2.0f32..2.0)).collect()
}

/// A daemon serving in this process on an ephemeral port.
pub struct TestDaemon {
    /// The gRPC address.
    pub addr: SocketAddr,
    /// The metrics address, if enabled.
    pub metrics_addr: Option<SocketAddr>,
    /// A channel to it, without a token (over TLS, trusting its certificate, if it serves TLS).
    pub channel: Channel,
    /// The admin token, read from the token file the daemon wrote at start.
    pub admin_token: String,
    /// Where the daemon keeps its admin token.
    pub admin_token_file: PathBuf,
    /// Its shared state.
    pub state: Arc<AppState>,
    stop: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
    _data: tempfile::TempDir,
}

impl TestDaemon {
    /// Starts a daemon over `models` with the test defaults, changed by `tweak`.
    pub async fn start(models: &Path, tweak: impl FnOnce(&mut ServeConfig)) -> TestDaemon {
        match TestDaemon::try_start(models, tweak).await {
            Ok(d) => d,
            Err(e) => panic!("the daemon does not start: {e}"),
        }
    }

    /// [`TestDaemon::start`], or why the daemon refused to start (a test of a bad configuration).
    pub async fn try_start(models: &Path, tweak: impl FnOnce(&mut ServeConfig)) -> Result<TestDaemon, StartError> {
        let data = tempfile::tempdir().expect("a temporary folder");
        let mut config = ServeConfig::for_tests(models, data.path());
        tweak(&mut config);
        let admin_token_file = config.auth.admin_token_file.clone();
        let cert = config.tls.as_ref().map(|t| t.cert.clone());
        let daemon = Daemon::bind(config).await?;
        // Read after the daemon accepted it: a test of a bad certificate expects the daemon's error.
        let tls = cert.map(|cert| TlsOptions {
            ca_pem: Some(std::fs::read(cert).expect("the TLS certificate reads")),
            domain: Some("localhost".into()),
        });
        let (addr, metrics_addr, state) = (daemon.local_addr(), daemon.metrics_addr(), daemon.state());
        let admin_token = std::fs::read_to_string(&admin_token_file).expect("the admin token file").trim().to_string();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(daemon.run(async move {
            let _ = stopped.await;
        }));
        let remote = Remote::with(&addr.to_string(), tls, BearerToken::none()).expect("a valid address");
        let channel = remote.channel().await.expect("a client connects");
        Ok(TestDaemon {
            addr,
            metrics_addr,
            channel,
            admin_token,
            admin_token_file,
            state,
            stop: Some(stop),
            task: Some(task),
            _data: data,
        })
    }

    /// The configuration error a daemon with `tweak` refuses to start with (panics if it starts,
    /// or fails otherwise).
    pub async fn config_error(models: &Path, tweak: impl FnOnce(&mut ServeConfig)) -> String {
        match TestDaemon::try_start(models, tweak).await {
            Err(StartError::Config(e)) => e.0,
            Err(e) => panic!("not a configuration error: {e}"),
            Ok(_) => panic!("the daemon starts"),
        }
    }

    /// [`TestDaemon::channel`] sending `token` with every call (no token for `None`).
    pub fn channel_with(&self, token: Option<&str>) -> AuthedChannel {
        let token = token.map_or_else(BearerToken::none, |t| BearerToken::new(t).expect("a valid token"));
        tonic::service::interceptor::InterceptedService::new(self.channel.clone(), token)
    }

    /// [`TestDaemon::channel`] sending the admin token with every call.
    pub fn admin_channel(&self) -> AuthedChannel {
        self.channel_with(Some(&self.admin_token))
    }

    /// A Policy client.
    pub fn policy(&self) -> PolicyClient<Channel> {
        PolicyClient::new(self.channel.clone())
    }

    /// A Models client that sends the admin token.
    pub fn models(&self) -> ModelsClient<AuthedChannel> {
        ModelsClient::new(self.admin_channel())
    }

    /// A health client.
    pub fn health(&self) -> HealthClient<Channel> {
        HealthClient::new(self.channel.clone())
    }

    /// Waits until a request holds model version `version` of `name` (it resolved it and is
    /// queued or running), as seen from the version's reference count.
    pub async fn wait_for_request_on(&self, name: &str, version: u32) {
        loop {
            if let Ok(m) = self.state.registry.resolve(name, version) {
                // The registry's snapshot, `m` here, and the request.
                if Arc::strong_count(&m) >= 3 {
                    return;
                }
            }
            tokio::time::sleep(std::time::Duration::from_micros(200)).await;
        }
    }

    /// Starts the shutdown (as SIGTERM does) without waiting for it.
    pub fn begin_shutdown(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
    }

    /// Shuts down and waits for the daemon to stop; returns what `run` returned.
    pub async fn stop(mut self) -> anyhow::Result<()> {
        self.begin_shutdown();
        match self.task.take() {
            Some(t) => t.await?,
            None => Ok(()),
        }
    }
}

impl Drop for TestDaemon {
    fn drop(&mut self) {
        self.begin_shutdown();
    }
}

/// A models root in a temporary folder holding `fetch-the-key` version 1.
pub fn root_with_test_model() -> tempfile::TempDir {
    let root = tempfile::tempdir().expect("a temporary folder");
    save_test_model(root.path(), SHIPPED, 1, 1).expect("the test model saves");
    root
}
