//! prrd on a model repository: `--role`, a serving replica that polls a folder or an S3 bucket
//! (moto), a corrupted version refused while the old one serves, an outage of the store,
//! readiness before and after the first load, and a trainer that publishes its job's version and
//! finds it again after a restart.
use std::path::Path;
use std::time::{Duration, Instant};

use prr_engine::artifact;
use prr_proto::v1 as pb;
use prr_proto::v1::environments_client::EnvironmentsClient;
use prr_proto::v1::training_client::TrainingClient;
use prr_repository::Repository;
use prr_server::config::{Role, ServeConfig};
use prr_tests::moto::Moto;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model, save_test_model};
use tonic::Code;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;

use crate::jobs::{config, ended, state, submit, transfer, wait_until};
use crate::process::http_get;

/// How long a test waits for what a poll brings before it fails: many poll intervals.
const PATIENCE: Duration = Duration::from_secs(60);

/// Waits until `done` holds, or fails naming `what`.
async fn eventually(what: &str, mut done: impl FnMut() -> bool) {
    let until = Instant::now() + PATIENCE;
    while !done() {
        assert!(Instant::now() < until, "{what}: not within {PATIENCE:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A daemon of `role` on the bucket prefix `prefix` of `moto`, mirrored into `cache`, polling
/// every 100 ms, with its metrics endpoint.
fn on_s3(moto: &Moto, prefix: &str, role: Role, cache: &Path) -> impl FnOnce(&mut ServeConfig) {
    let (url, options, cache) = (format!("s3://models/{prefix}"), moto.store_options(), cache.to_path_buf());
    move |c: &mut ServeConfig| {
        c.role = role;
        c.models = cache;
        c.repository.url = Some(url);
        c.repository.store_options = options;
        c.repository.poll = Duration::from_millis(100);
        c.metrics_listen = Some("127.0.0.1:0".parse().unwrap());
    }
}

/// Publishes test model version `seed` of the shipped model's name to `repo`; returns its number.
async fn publish(repo: &Repository, seed: u64) -> u32 {
    let dir = tempfile::tempdir().unwrap();
    let saved = save_test_model(dir.path(), SHIPPED, 1, seed).unwrap();
    repo.publish(SHIPPED, &saved).await.unwrap()
}

fn latest(d: &TestDaemon) -> Option<u32> {
    d.state.registry.resolve(SHIPPED, 0).ok().map(|m| m.model.version)
}

/// The value of metric `name` (a line `name value`), 0 when absent.
fn metric(d: &TestDaemon, name: &str) -> f64 {
    let text = d.state.metrics.encode();
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.strip_prefix(' ')))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(0.0)
}

async fn act(d: &TestDaemon) -> Result<u32, tonic::Status> {
    let r = pb::GetActionRequest {
        model: SHIPPED.into(),
        task: "key1".into(),
        observation: observations(1, 1, OBS),
        ..Default::default()
    };
    Ok(d.policy().get_action(r).await?.into_inner().version)
}

async fn health(d: &TestDaemon, service: &str) -> ServingStatus {
    let r = d.health().check(HealthCheckRequest { service: service.into() }).await;
    r.map_or(ServingStatus::Unknown, |r| r.into_inner().status())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_role_answers_the_services_it_does_not_run_with_unimplemented_naming_it() {
    let root = root_with_test_model();
    let serve = TestDaemon::start(root.path(), |c| c.role = Role::Serve).await;
    assert!(serve.state.jobs.is_none() && serve.state.data_lock.is_none(), "no job store, no data folder lock");
    let jobs = TrainingClient::new(serve.admin_channel()).list_jobs(pb::ListJobsRequest::default()).await;
    let e = jobs.unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented);
    assert!(e.message().contains("--role serve") && e.message().contains("Training"), "{}", e.message());
    let attach = EnvironmentsClient::new(serve.admin_channel())
        .attach(tokio_stream::iter(vec![pb::GameMessage::default()]))
        .await;
    let e = attach.unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented);
    assert!(e.message().contains("--role serve") && e.message().contains("Environments"), "{}", e.message());
    assert_eq!(act(&serve).await.unwrap(), 1);
    assert_eq!(health(&serve, "prr.v1.Policy").await, ServingStatus::Serving);

    let train = TestDaemon::start(root.path(), |c| c.role = Role::Train).await;
    let e = act(&train).await.unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented);
    assert!(e.message().contains("--role train") && e.message().contains("Policy"), "{}", e.message());
    let e = train.models().list_models(pb::ListModelsRequest::default()).await.unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented);
    assert!(e.message().contains("--role train") && e.message().contains("Models"), "{}", e.message());
    assert!(TrainingClient::new(train.admin_channel()).list_jobs(pb::ListJobsRequest::default()).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_serving_replica_polls_its_models_folder() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |c| {
        c.role = Role::Serve;
        c.repository.poll = Duration::from_millis(100);
    })
    .await;
    assert_eq!(latest(&d), Some(1));
    // Another process (a trainer on a shared volume) writes version 2; no SIGHUP, no Reload.
    save_test_model(root.path(), SHIPPED, 2, 2).unwrap();
    eventually("version 2 served", || latest(&d) == Some(2)).await;
    assert_eq!(act(&d).await.unwrap(), 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_serving_replica_follows_an_s3_repository_through_corruption_and_an_outage() {
    let mut moto = Moto::start();
    let repo = moto.repository("prod");
    assert_eq!(publish(&repo, 1).await, 1);
    let cache = tempfile::tempdir().unwrap();
    let d = TestDaemon::start(Path::new("unused"), on_s3(&moto, "prod", Role::Serve, cache.path())).await;
    eventually("version 1 served", || latest(&d) == Some(1)).await;
    assert_eq!(act(&d).await.unwrap(), 1);
    assert!(artifact::version_dir(cache.path(), SHIPPED, 1).join("prr.json").is_file(), "served from the mirror");
    assert_eq!(metric(&d, "prrd_repository_up"), 1.0);

    // Version 2's module file does not match its manifest: refused, counted, version 1 serves.
    let v1 = repo.manifest(SHIPPED, 1).await.unwrap().unwrap();
    let mut manifest: serde_json::Value = serde_json::from_slice(&v1).unwrap();
    manifest["version"] = 2.into();
    let store = repo.object_store();
    let put = |key: String, bytes: Vec<u8>| {
        use object_store::ObjectStoreExt as _;
        let store = store.clone();
        async move { store.put(&object_store::path::Path::from(key), bytes.into()).await.unwrap() }
    };
    for m in manifest["modules"].as_array().unwrap() {
        put(format!("{SHIPPED}/2/{}", m["file"].as_str().unwrap()), b"not the module".to_vec()).await;
    }
    put(format!("{SHIPPED}/2/prr.json"), serde_json::to_vec(&manifest).unwrap()).await;
    eventually("version 2 refused", || metric(&d, "prrd_repository_versions_refused_total") >= 1.0).await;
    assert_eq!(latest(&d), Some(1));
    assert!(!artifact::version_dir(cache.path(), SHIPPED, 2).exists(), "nothing of version 2 in the mirror");
    assert_eq!(act(&d).await.unwrap(), 1);

    // The store goes away: serving goes on, the metrics say so.
    moto.stop();
    eventually("the outage seen", || metric(&d, "prrd_repository_up") == 0.0).await;
    assert!(metric(&d, "prrd_repository_poll_errors_total") >= 1.0);
    assert_eq!(act(&d).await.unwrap(), 1);
    assert_eq!(health(&d, "").await, ServingStatus::Serving, "an outage does not make a replica unready");
    // It comes back (moto keeps nothing: the bucket is empty again); a version published after
    // the restart arrives.
    moto.restart();
    let repo = moto.repository("prod");
    assert_eq!(publish(&repo, 1).await, 1);
    assert_eq!(publish(&repo, 3).await, 2);
    eventually("version 2 served after the outage", || latest(&d) == Some(2)).await;
    assert_eq!(metric(&d, "prrd_repository_up"), 1.0);
    assert_eq!(act(&d).await.unwrap(), 2);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replica_is_ready_once_its_repository_is_loaded() {
    let mut moto = Moto::start();
    moto.stop();
    let cache = tempfile::tempdir().unwrap();
    let d = TestDaemon::start(Path::new("unused"), on_s3(&moto, "prod", Role::Serve, cache.path())).await;
    let addr = d.metrics_addr.unwrap().to_string();
    let readyz = http_get(&addr, "/readyz");
    assert!(readyz.starts_with("HTTP/1.0 503") && readyz.contains("not ready: the models"), "{readyz}");
    assert!(http_get(&addr, "/livez").starts_with("HTTP/1.0 200"));
    assert_eq!(health(&d, "").await, ServingStatus::NotServing);
    assert_eq!(health(&d, "prr.v1.Policy").await, ServingStatus::NotServing);
    assert_eq!(health(&d, "prr.v1.Models").await, ServingStatus::Serving);
    // The store answers, empty (moto keeps nothing): an empty repository that answers is loaded.
    moto.restart();
    eventually("ready", || http_get(&addr, "/readyz").starts_with("HTTP/1.0 200")).await;
    assert_eq!(health(&d, "").await, ServingStatus::Serving);
    assert_eq!(health(&d, "prr.v1.Policy").await, ServingStatus::Serving);
    assert_eq!(publish(&moto.repository("prod"), 1).await, 1);
    eventually("version 1 served", || latest(&d) == Some(1)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trainer_publishes_its_version_and_finds_it_after_a_restart() {
    let moto = Moto::start();
    let repo = moto.repository("prod");
    assert_eq!(publish(&repo, 1).await, 1);
    let (data, cache) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let on = |cache: &Path| {
        let (s3, data) = (on_s3(&moto, "prod", Role::All, cache), config(data.path()));
        move |c: &mut ServeConfig| {
            data(c);
            s3(c);
        }
    };
    let d = TestDaemon::start(Path::new("unused"), on(cache.path())).await;
    let id = submit(&d, transfer(20, 1)).await.unwrap();
    let j = wait_until(&d, &id, ended).await;
    assert_eq!((state(&j), j.result_version), (pb::JobState::Succeeded, 2), "{j:?}");
    let listed: Vec<u32> = repo.list().await.unwrap().served.iter().map(|v| v.version).collect();
    assert_eq!(listed, vec![1, 2]);
    let note =
        |bytes: &[u8]| serde_json::from_slice::<serde_json::Value>(bytes).unwrap()["provenance"]["notes"].clone();
    let published = repo.manifest(SHIPPED, 2).await.unwrap().unwrap();
    assert!(note(&published[..]).as_str().unwrap().starts_with(&format!("prrd job {id}:")), "{}", note(&published[..]));
    assert_eq!(latest(&d), Some(2), "the trainer serves what it published");
    d.stop().await.unwrap();

    // As if the trainer died between the publish and recording the end, with its mirror lost:
    // the restart finds the version in the repository and publishes no second one.
    let db = rusqlite::Connection::open(data.path().join(prr_server::jobs::STORE_FILE)).unwrap();
    db.execute("UPDATE jobs SET state = 'running', finished_ms = NULL WHERE id = ?1", [id.parse::<i64>().unwrap()])
        .unwrap();
    drop(db);
    let cache = tempfile::tempdir().unwrap();
    let d = TestDaemon::start(Path::new("unused"), on(cache.path())).await;
    let j = wait_until(&d, &id, ended).await;
    assert_eq!((state(&j), j.result_version, j.resumes), (pb::JobState::Succeeded, 2, 0));
    let listed: Vec<u32> = repo.list().await.unwrap().served.iter().map(|v| v.version).collect();
    assert_eq!(listed, vec![1, 2], "no second version");
}
