//! One trainer and serving replicas as separate `prrd` processes on a bucket of moto's S3 server:
//! the trainer (`--role train`) writes versions to `s3://models/prod`, every replica (`--role
//! serve`) polls it. Each process has its own ports, data folder and models cache; dropping the
//! [`Cluster`] kills them and the server. Clusters run one at a time (a lock), as four processes
//! already fill two cores.
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use prr_client::{AuthedChannel, BearerToken};
use prr_proto::v1 as pb;
use prr_proto::v1::models_client::ModelsClient;
use prr_proto::v1::policy_client::PolicyClient;
use prr_proto::v1::training_client::TrainingClient;
use prr_repository::Repository;
use tonic::transport::Channel;

use crate::moto::{BUCKET, Moto};
use crate::process::{Prrd, http_get};
use crate::{OBS, SHIPPED, observations, save_test_model};

/// The prefix of the repository in the bucket: `s3://models/prod`.
pub const PREFIX: &str = "prod";

/// The metric of a replica's repository: 1 while its last poll reached the store, 0 after a poll
/// failed.
pub const REPOSITORY_UP: &str = "prrd_repository_up";

/// One cluster at a time in a process.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// What to start.
#[derive(Clone, Debug)]
pub struct Options {
    /// Serving replicas.
    pub replicas: usize,
    /// Whether to start the trainer.
    pub trainer: bool,
    /// `--repository-poll-secs` of every process.
    pub poll: Duration,
}

impl Default for Options {
    fn default() -> Self {
        Options { replicas: 3, trainer: true, poll: Duration::from_millis(500) }
    }
}

/// One `prrd` of the cluster.
pub struct Node {
    /// The process.
    pub prrd: Prrd,
    /// Its gRPC address, `127.0.0.1:port`.
    pub addr: String,
    /// Its metrics and health address, `127.0.0.1:port`.
    pub http: String,
    /// Its data folder (the admin token, and the job store of a trainer).
    pub data: PathBuf,
}

impl Node {
    /// Starts `prrd serve --role <role>` on the repository through `endpoint`, its folders under
    /// `dir`, and waits until `/readyz` answers 200.
    pub fn start(role: &str, dir: &Path, endpoint: &str, poll: Duration, env: &[(&str, &str)]) -> Node {
        let (data, cache) = (dir.join("data"), dir.join("cache"));
        let location = format!("s3://{BUCKET}/{PREFIX}");
        let poll = format!("{}ms", poll.as_millis());
        let args = [
            "serve",
            "--role",
            role,
            "--listen",
            "127.0.0.1:0",
            "--metrics-listen",
            "127.0.0.1:0",
            "--models",
            &location,
            "--models-cache",
            cache.to_str().expect("a UTF-8 path"),
            "--data-dir",
            data.to_str().expect("a UTF-8 path"),
            "--repository-poll-secs",
            &poll,
        ];
        let mut all_env = s3_env(endpoint);
        all_env.extend_from_slice(env);
        let mut prrd = Prrd::spawn(&args, &all_env);
        let addr = prrd.wait_for("prrd serving", "listen");
        let metrics = prrd.wait_for("metrics", "endpoint");
        let http = metrics.trim_start_matches("http://").split('/').next().unwrap_or_default().to_string();
        let node = Node { prrd, addr, http, data };
        node.wait_ready(Duration::from_secs(120));
        node
    }

    /// The status line and body of `GET path` on the HTTP port.
    pub fn get(&self, path: &str) -> std::io::Result<(String, String)> {
        let response = http_get(&self.http, path)?;
        let (head, body) = response.split_once("\r\n\r\n").unwrap_or((&response, ""));
        Ok((head.lines().next().unwrap_or_default().to_string(), body.to_string()))
    }

    /// Whether `/readyz` answers 200.
    pub fn is_ready(&self) -> bool {
        self.get("/readyz").is_ok_and(|(status, _)| status.split_whitespace().nth(1) == Some("200"))
    }

    /// Waits until `/readyz` answers 200.
    pub fn wait_ready(&self, limit: Duration) {
        let until = Instant::now() + limit;
        while !self.is_ready() {
            assert!(Instant::now() < until, "{} is not ready after {limit:?}: {:?}", self.addr, self.get("/readyz"));
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The sum of the samples of the metric family `name` (every label set), if it is exported.
    pub fn metric(&self, name: &str) -> Option<f64> {
        let (_, text) = self.get("/metrics").ok()?;
        let samples: Vec<f64> = text
            .lines()
            .filter(|l| l.strip_prefix(name).is_some_and(|rest| rest.starts_with([' ', '{'])))
            .filter_map(|l| l.rsplit(' ').next()?.parse().ok())
            .collect();
        (!samples.is_empty()).then(|| samples.iter().sum())
    }

    /// A channel to it, without a token.
    pub async fn channel(&self) -> Channel {
        prr_client::connect(&self.addr).await.expect("prrd answers")
    }

    /// A channel to it that sends its admin token.
    pub async fn admin_channel(&self) -> AuthedChannel {
        let file = self.data.join(prr_server::api::auth::ADMIN_TOKEN_FILE);
        let token = BearerToken::from_file(&file).expect("the admin token");
        tonic::service::interceptor::InterceptedService::new(self.channel().await, token)
    }

    /// A Training client with the admin token.
    pub async fn training(&self) -> TrainingClient<AuthedChannel> {
        TrainingClient::new(self.admin_channel().await)
    }

    /// A Models client with the admin token.
    pub async fn models(&self) -> ModelsClient<AuthedChannel> {
        ModelsClient::new(self.admin_channel().await)
    }

    /// A Policy client, without a token.
    pub async fn policy(&self) -> PolicyClient<Channel> {
        PolicyClient::new(self.channel().await)
    }

    /// The version of the shipped model's name that `GetAction` with version 0 answers with.
    pub async fn served_version(&self) -> Result<u32, tonic::Status> {
        served_version(&mut self.policy().await).await
    }

    /// `GetAction` on exactly `version` of the shipped model's name.
    pub async fn get_action_on(&self, version: u32) -> Result<pb::GetActionResponse, tonic::Status> {
        let request = pb::GetActionRequest {
            model: SHIPPED.into(),
            version,
            task: "key1".into(),
            observation: observations(2, 1, OBS),
            ..Default::default()
        };
        Ok(self.policy().await.get_action(request).await?.into_inner())
    }

    /// The versions of the shipped model's name it has loaded (ListModels).
    pub async fn loaded_versions(&self) -> Vec<u32> {
        let mut models = ModelsClient::new(self.channel().await);
        let list = models.list_models(pb::ListModelsRequest {}).await.expect("ListModels answers");
        list.into_inner().models.into_iter().find(|m| m.name == SHIPPED).map(|m| m.versions).unwrap_or_default()
    }
}

/// The version of the shipped model's name that `GetAction` with version 0 answers with.
pub async fn served_version(policy: &mut PolicyClient<Channel>) -> Result<u32, tonic::Status> {
    let request = pb::GetActionRequest {
        model: SHIPPED.into(),
        task: "key1".into(),
        observation: observations(1, 1, OBS),
        ..Default::default()
    };
    Ok(policy.get_action(request).await?.into_inner().version)
}

/// The environment that points object_store at `endpoint` with moto's dummy credentials, and a
/// request timeout of 5 s rather than 60 s, so that a frozen server is seen within seconds.
fn s3_env(endpoint: &str) -> Vec<(&str, &str)> {
    vec![
        ("AWS_ENDPOINT_URL", endpoint),
        ("AWS_TIMEOUT", "5s"),
        ("AWS_ALLOW_HTTP", "true"),
        ("AWS_REGION", "us-east-1"),
        ("AWS_ACCESS_KEY_ID", "test"),
        ("AWS_SECRET_ACCESS_KEY", "test"),
    ]
}

/// moto, the trainer and the replicas.
pub struct Cluster {
    /// The S3 server.
    pub moto: Moto,
    /// The trainer, if started.
    pub trainer: Option<Node>,
    /// The serving replicas.
    pub replicas: Vec<Node>,
    /// What was started.
    pub options: Options,
    dir: tempfile::TempDir,
    _one: tokio::sync::MutexGuard<'static, ()>,
}

impl Cluster {
    /// Starts moto, publishes the test model as `fetch-the-key` version 1, then the trainer and
    /// the replicas, and waits until each is ready.
    pub async fn start(options: Options) -> Cluster {
        let one = ONE_AT_A_TIME.lock().await;
        let moto = Moto::start();
        let dir = tempfile::tempdir().expect("a temporary folder");
        let mut cluster = Cluster { moto, trainer: None, replicas: Vec::new(), options, dir, _one: one };
        assert_eq!(cluster.publish_test_model(1).await, 1);
        if cluster.options.trainer {
            cluster.restart_trainer(None);
        }
        for i in 0..cluster.options.replicas {
            let node = cluster.start_node("serve", &format!("replica-{i}"), &cluster.moto.endpoint(), &[]);
            cluster.replicas.push(node);
        }
        cluster
    }

    /// A client of the repository, as a test sees it.
    pub fn repository(&self) -> Repository {
        self.moto.repository(PREFIX)
    }

    /// Publishes a test model (its weights from `seed`) as the next version of `fetch-the-key`.
    pub async fn publish_test_model(&self, seed: u64) -> u32 {
        let src = tempfile::tempdir().expect("a temporary folder");
        let dir = save_test_model(src.path(), SHIPPED, 1, seed).expect("the test model saves");
        self.repository().publish(SHIPPED, &dir).await.expect("the version publishes")
    }

    /// Starts a node named `name` (its folders keep the name across restarts).
    fn start_node(&self, role: &str, name: &str, endpoint: &str, env: &[(&str, &str)]) -> Node {
        Node::start(role, &self.dir.path().join(name), endpoint, self.options.poll, env)
    }

    /// (Re)starts the trainer, through `endpoint` if given (a [`Proxy`]) rather than moto's.
    pub fn restart_trainer(&mut self, endpoint: Option<&str>) -> &Node {
        self.trainer = None;
        let endpoint = endpoint.map_or_else(|| self.moto.endpoint(), str::to_string);
        // Checkpoints often, so that a job killed mid-upload resumes close to its end.
        let node = self.start_node("train", "trainer", &endpoint, &[("PRRD_JOB_CHECKPOINT_SECS", "0.2")]);
        self.trainer.insert(node)
    }

    /// The trainer.
    pub fn trainer(&mut self) -> &mut Node {
        self.trainer.as_mut().expect("the cluster has a trainer")
    }

    /// Waits until every replica answers `GetAction` with version 0 by `version` or a later one;
    /// returns how long each took from `since`. Panics after `limit` (a hang, not a speed check).
    pub async fn wait_served(&self, version: u32, since: Instant, limit: Duration) -> Vec<Duration> {
        let mut clients = Vec::new();
        for replica in &self.replicas {
            clients.push(replica.policy().await);
        }
        let mut took: Vec<Option<Duration>> = vec![None; clients.len()];
        while took.iter().any(Option::is_none) {
            for (client, took) in clients.iter_mut().zip(&mut took) {
                if took.is_none() && served_version(client).await.is_ok_and(|v| v >= version) {
                    *took = Some(since.elapsed());
                }
            }
            if since.elapsed() > limit {
                let mut seen = Vec::new();
                for client in &mut clients {
                    seen.push(served_version(client).await.map_err(|s| s.message().to_string()));
                }
                panic!("version {version} is not served by every replica after {limit:?}: {seen:?}");
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        took.into_iter().flatten().collect()
    }

    /// Submits `job` to the trainer and follows it with WatchJob until it ends; returns the job
    /// and when its end was seen.
    pub async fn run_job(&mut self, job: pb::SubmitJobRequest) -> (pb::Job, Instant) {
        let mut training = self.trainer().training().await;
        let id = training.submit_job(job).await.expect("SubmitJob").into_inner().id;
        watch_job(&mut training, &id).await
    }
}

/// Follows job `id` with WatchJob until it ends (at most 5 minutes); returns it and when its end
/// was seen.
pub async fn watch_job(training: &mut TrainingClient<AuthedChannel>, id: &str) -> (pb::Job, Instant) {
    use tokio_stream::StreamExt as _;
    let watch = training.watch_job(pb::WatchJobRequest { id: id.into() });
    let mut stream = tokio::time::timeout(Duration::from_secs(30), watch)
        .await
        .expect("WatchJob answers")
        .expect("WatchJob")
        .into_inner();
    let until = tokio::time::Instant::now() + Duration::from_secs(300);
    loop {
        let next = tokio::time::timeout_at(until, stream.next()).await.expect("the job ends within 5 minutes");
        let job = next.expect("WatchJob ends with the job's end").expect("WatchJob streams");
        let state = pb::JobState::try_from(job.state).unwrap_or(pb::JobState::Unspecified);
        if matches!(state, pb::JobState::Succeeded | pb::JobState::Failed | pb::JobState::Cancelled) {
            return (job, Instant::now());
        }
    }
}

/// A weights-only transfer of the latest `fetch-the-key` to a new task `task` (key=3): a few
/// seconds of training.
pub fn small_transfer(task: &str, seed: u64) -> pb::SubmitJobRequest {
    let n = |x: f64| prost_types::Value { kind: Some(prost_types::value::Kind::NumberValue(x)) };
    let fields = [("num_envs", n(4.0)), ("num_steps", n(32.0)), ("epochs", n(2.0)), ("minibatches", n(2.0))];
    pb::SubmitJobRequest {
        kind: pb::JobKind::TransferWeights as i32,
        base_model: SHIPPED.into(),
        environment: Some(pb::Environment {
            id: "fetch-the-key".into(),
            params: [("keys".to_string(), "3".to_string())].into(),
        }),
        task: task.into(),
        episodes: 10,
        seed,
        hyperparameters: Some(prost_types::Struct {
            fields: fields.into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
        }),
        ..Default::default()
    }
}

/// A TCP proxy to moto that passes everything until it has passed `after` requests whose bytes
/// contain `pattern` (a key prefix, e.g. `PUT /models/prod/fetch-the-key/2/`), then holds the next
/// one and everything after it: a writer stopped between two objects of an upload, as long as the
/// test wants.
pub struct Proxy {
    /// `http://127.0.0.1:<port>`.
    pub endpoint: String,
    held: Arc<AtomicBool>,
}

impl Proxy {
    /// Listens on a free loopback port and forwards to `127.0.0.1:<upstream>`.
    pub fn start(upstream: u16, pattern: &str, after: usize) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").expect("a free port");
        let endpoint = format!("http://{}", listener.local_addr().expect("an address"));
        let held = Arc::new(AtomicBool::new(false));
        let seen = Arc::new(AtomicUsize::new(0));
        let pattern = pattern.as_bytes().to_vec();
        let h = held.clone();
        std::thread::spawn(move || {
            for client in listener.incoming().map_while(Result::ok) {
                let Ok(server) = TcpStream::connect(("127.0.0.1", upstream)) else { continue };
                let (h, seen, pattern) = (h.clone(), seen.clone(), pattern.clone());
                let (client_r, server_w) =
                    (client.try_clone().expect("a socket"), server.try_clone().expect("a socket"));
                std::thread::spawn(move || forward_until(client_r, server_w, &pattern, after, &seen, &h));
                std::thread::spawn(move || {
                    let (mut server, mut client) = (server, client);
                    let _ = std::io::copy(&mut server, &mut client);
                    let _ = client.shutdown(std::net::Shutdown::Both);
                });
            }
        });
        Proxy { endpoint, held }
    }

    /// Whether it holds a request.
    pub fn is_holding(&self) -> bool {
        self.held.load(Ordering::SeqCst)
    }

    /// Waits until it holds a request.
    pub fn wait_holding(&self, limit: Duration) {
        let until = Instant::now() + limit;
        while !self.is_holding() {
            assert!(Instant::now() < until, "no request reached the proxy's hold within {limit:?}");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// Copies `from` to `to` up to the `after + 1`-th occurrence of `pattern` among all connections;
/// from there on reads and drops what comes until the client goes away.
fn forward_until(
    mut from: TcpStream,
    mut to: TcpStream,
    pattern: &[u8],
    after: usize,
    seen: &AtomicUsize,
    held: &AtomicBool,
) {
    use std::io::{Read as _, Write as _};
    let mut buf = vec![0u8; 64 * 1024];
    // The previous chunk's end, so that an occurrence split between two reads is seen.
    let mut tail: Vec<u8> = Vec::new();
    loop {
        let n = match from.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        if held.load(Ordering::SeqCst) {
            continue;
        }
        let chunk = &buf[..n];
        let mut window = std::mem::take(&mut tail);
        let offset = window.len();
        window.extend_from_slice(chunk);
        let mut cut = None;
        let mut at = 0;
        while let Some(p) = find(&window[at..], pattern) {
            let start = at + p;
            if seen.fetch_add(1, Ordering::SeqCst) == after {
                cut = Some(start.saturating_sub(offset));
                break;
            }
            at = start + 1;
        }
        let keep = pattern.len().saturating_sub(1).min(window.len());
        tail = window[window.len() - keep..].to_vec();
        let send = cut.unwrap_or(chunk.len());
        if to.write_all(&chunk[..send]).is_err() {
            break;
        }
        if cut.is_some() {
            held.store(true, Ordering::SeqCst);
        }
    }
    let _ = to.shutdown(std::net::Shutdown::Write);
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}
