//! Tokens: Models mutations need the admin token, Policy needs the policy token once one is
//! configured, the rest stays open; refusals are counted as UNAUTHENTICATED; the admin token file
//! is written once with mode 0600; prrctl sends the token it is given.
use std::os::unix::fs::PermissionsExt as _;
use std::time::{Duration, Instant};

use clap::Parser as _;
use prr_proto::v1 as pb;
use prr_proto::v1::models_client::ModelsClient;
use prr_proto::v1::policy_client::PolicyClient;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model};
use tonic::Code;

use crate::policy::request;

fn unauthenticated<T: std::fmt::Debug>(r: Result<T, tonic::Status>, words: &[&str]) {
    let s = r.expect_err("the call must be refused");
    assert_eq!(s.code(), Code::Unauthenticated, "{s:?}");
    for w in words {
        assert!(s.message().contains(w), "`{}` does not mention `{w}`", s.message());
    }
}

/// Waits until the metrics hold `line` (a call is recorded when its response body ends).
async fn wait_for_metric(d: &TestDaemon, line: &str) {
    let until = Instant::now() + Duration::from_secs(10);
    loop {
        let text = d.state.metrics.encode();
        if text.contains(line) {
            return;
        }
        assert!(Instant::now() < until, "`{line}` not in:\n{text}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn models_mutations_need_the_admin_token() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let file = d.admin_token_file.display().to_string();
    let load = || pb::LoadModelRequest { name: SHIPPED.into(), version: 0 };
    let unload = || pb::UnloadModelRequest { name: SHIPPED.into(), version: 0 };
    let reload = || pb::ReloadModelRequest { name: String::new() };

    let mut none = ModelsClient::new(d.channel_with(None));
    let missing = ["missing `authorization: Bearer <token>`", "admin token"];
    unauthenticated(none.load_model(load()).await, &missing);
    // The server's token path is not told to a caller without a token.
    let refused = none.load_model(load()).await.unwrap_err();
    assert!(!refused.message().contains(&file) && !refused.message().contains("admin.token"), "{refused:?}");
    unauthenticated(none.unload_model(unload()).await, &missing);
    unauthenticated(none.reload_model(reload()).await, &missing);
    let mut wrong = ModelsClient::new(d.channel_with(Some("not-the-token")));
    unauthenticated(wrong.load_model(load()).await, &["invalid token"]);
    unauthenticated(wrong.unload_model(unload()).await, &["invalid token"]);
    unauthenticated(wrong.reload_model(reload()).await, &["invalid token"]);
    // A prefix of the right token is still wrong.
    let mut prefix = ModelsClient::new(d.channel_with(Some(&d.admin_token[..63])));
    unauthenticated(prefix.reload_model(reload()).await, &["invalid token"]);
    // The refusals are served (nothing was unloaded) and counted (3 LoadModel: none twice, wrong).
    assert_eq!(d.state.registry.snapshot().version_count(), 1);
    wait_for_metric(&d, "prrd_requests_total{method=\"prr.v1.Models/LoadModel\",code=\"UNAUTHENTICATED\"} 3").await;
    wait_for_metric(&d, "prrd_requests_total{method=\"prr.v1.Models/ReloadModel\",code=\"UNAUTHENTICATED\"} 3").await;

    // Open calls need no token, and the wrong one does not hurt them.
    for m in [&mut none, &mut wrong] {
        let list = m.list_models(pb::ListModelsRequest {}).await.unwrap().into_inner();
        assert_eq!(list.models.len(), 1);
        m.get_model(pb::GetModelRequest { name: SHIPPED.into(), version: 0 }).await.unwrap();
    }
    let mut health = tonic_health::pb::health_client::HealthClient::new(d.channel_with(None));
    health.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.unwrap();
    // Policy is open without a policy token, with or without a token.
    let obs = observations(1, 1, OBS);
    PolicyClient::new(d.channel_with(None)).get_action(request("key1", &obs)).await.unwrap();
    PolicyClient::new(d.channel_with(Some("whatever"))).get_action(request("key1", &obs)).await.unwrap();

    let mut admin = d.models();
    let s = admin.unload_model(unload()).await.unwrap().into_inner();
    assert!(s.versions.is_empty(), "{s:?}");
    admin.load_model(load()).await.unwrap();
    admin.reload_model(reload()).await.unwrap();
    wait_for_metric(&d, "prrd_requests_total{method=\"prr.v1.Models/LoadModel\",code=\"OK\"} 1").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_policy_token_closes_policy_to_calls_without_it() {
    let root = root_with_test_model();
    let dir = tempfile::tempdir().unwrap();
    let policy_file = dir.path().join("policy.token");
    std::fs::write(&policy_file, "policy-secret\n").unwrap();
    std::fs::set_permissions(&policy_file, std::fs::Permissions::from_mode(0o600)).unwrap();
    let d = TestDaemon::start(root.path(), |c| c.auth.policy_token_file = Some(policy_file.clone())).await;
    let obs = observations(2, 1, OBS);
    let batch = || pb::GetActionsRequest {
        model: SHIPPED.into(),
        task: "key2".into(),
        observations: observations(3, 2, OBS),
        ..Default::default()
    };
    let mut none = PolicyClient::new(d.channel_with(None));
    unauthenticated(none.get_action(request("key1", &obs)).await, &["missing", "policy token"]);
    unauthenticated(none.get_actions(batch()).await, &["missing"]);
    let mut wrong = PolicyClient::new(d.channel_with(Some("policy-secreT")));
    unauthenticated(wrong.get_action(request("key1", &obs)).await, &["invalid token"]);
    let mut policy = PolicyClient::new(d.channel_with(Some("policy-secret")));
    assert_eq!(policy.get_action(request("key1", &obs)).await.unwrap().into_inner().version, 1);
    assert_eq!(policy.get_actions(batch()).await.unwrap().into_inner().actions.len(), 2);
    let mut admin = PolicyClient::new(d.admin_channel());
    admin.get_action(request("key1", &obs)).await.unwrap();
    wait_for_metric(&d, "prrd_requests_total{method=\"prr.v1.Policy/GetAction\",code=\"UNAUTHENTICATED\"} 2").await;
    // The policy token is not an admin token; ListModels stays open.
    let mut m = ModelsClient::new(d.channel_with(Some("policy-secret")));
    unauthenticated(m.reload_model(pb::ReloadModelRequest { name: String::new() }).await, &["invalid token"]);
    m.list_models(pb::ListModelsRequest {}).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_admin_token_file_is_written_once_with_mode_0600() {
    let root = root_with_test_model();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("admin.token");
    let d = TestDaemon::start(root.path(), |c| c.auth.admin_token_file = file.clone()).await;
    let meta = std::fs::metadata(&file).expect("the token file is written");
    assert_eq!(meta.permissions().mode() & 0o777, 0o600);
    let first = std::fs::read_to_string(&file).unwrap();
    assert_eq!(first.trim().len(), 64, "32 random bytes, hex: {first:?}");
    assert!(first.trim().bytes().all(|b| b.is_ascii_hexdigit()));
    assert_eq!(d.admin_token, first.trim());
    d.stop().await.unwrap();
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(leftovers.len(), 1, "no temporary file is left: {leftovers:?}");

    let d = TestDaemon::start(root.path(), |c| c.auth.admin_token_file = file.clone()).await;
    assert_eq!(std::fs::read_to_string(&file).unwrap(), first, "the second start reuses the token");
    d.models().reload_model(pb::ReloadModelRequest { name: String::new() }).await.unwrap();
    d.stop().await.unwrap();

    // A token written by hand, with white space around it, works as it is.
    std::fs::write(&file, "  hand-made-token \n").unwrap();
    std::fs::set_permissions(&file, std::fs::Permissions::from_mode(0o600)).unwrap();
    let d = TestDaemon::start(root.path(), |c| c.auth.admin_token_file = file.clone()).await;
    assert_eq!(d.admin_token, "hand-made-token");
    let mut m = ModelsClient::new(d.channel_with(Some("hand-made-token")));
    m.reload_model(pb::ReloadModelRequest { name: String::new() }).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_empty_or_missing_token_file_is_a_configuration_error() {
    let root = root_with_test_model();
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.token");
    std::fs::write(&empty, " \n").unwrap();
    let e = TestDaemon::config_error(root.path(), |c| c.auth.admin_token_file = empty.clone()).await;
    assert!(e.contains("empty") && e.contains("empty.token"), "{e}");
    let absent = dir.path().join("absent.token");
    let e = TestDaemon::config_error(root.path(), |c| c.auth.policy_token_file = Some(absent)).await;
    assert!(e.contains("absent.token"), "{e}");
    TestDaemon::config_error(root.path(), |c| c.auth.policy_token_file = Some(empty)).await;
}

async fn prrctl(d: &TestDaemon, args: &[&str]) -> anyhow::Result<(i32, String)> {
    let addr = d.addr.to_string();
    let mut argv = vec!["prrctl", "--addr", addr.as_str()];
    argv.extend_from_slice(args);
    let cli = prrctl::Cli::try_parse_from(argv).expect("valid prrctl arguments");
    let mut out = Vec::new();
    let code = prrctl::run(cli, &mut out).await?;
    Ok((code, String::from_utf8(out).expect("utf-8 output")))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prrctl_sends_the_token_it_is_given() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let file = d.admin_token_file.display().to_string();
    let (code, out) = prrctl(&d, &["--token-file", &file, "models", "reload"]).await.unwrap();
    assert_eq!(code, 0);
    assert!(out.contains(SHIPPED), "{out}");
    let (code, _) = prrctl(&d, &["--token", &d.admin_token, "models", "unload", SHIPPED]).await.unwrap();
    assert_eq!(code, 0);
    let (code, _) = prrctl(&d, &["--token-file", &file, "models", "load", SHIPPED]).await.unwrap();
    assert_eq!(code, 0);
    // Without a token (or with the default token file of whatever prrd runs on this machine).
    let e = prrctl(&d, &["models", "reload"]).await.unwrap_err().to_string();
    assert!(e.contains("ReloadModel") && e.contains("Unauthenticated") && e.contains("--token-file"), "{e}");
    let wrong = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(wrong.path(), "wrong\n").unwrap();
    let wrong = wrong.path().display().to_string();
    let e = prrctl(&d, &["--token-file", &wrong, "models", "reload"]).await.unwrap_err().to_string();
    assert!(e.contains("invalid token") && e.contains("--token"), "{e}");
    let e = prrctl(&d, &["--token-file", "/nonexistent/admin.token", "models", "reload"]).await.unwrap_err();
    assert!(format!("{e:#}").contains("/nonexistent/admin.token"), "{e:#}");
    // Open calls work with any token, or none.
    let (code, ls) = prrctl(&d, &["--token-file", &wrong, "models", "ls"]).await.unwrap();
    assert_eq!(code, 0);
    assert!(ls.contains(SHIPPED), "{ls}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_calls_need_the_admin_token() {
    use prr_proto::v1::training_client::TrainingClient;
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let mut none = TrainingClient::new(d.channel_with(None));
    unauthenticated(none.list_jobs(pb::ListJobsRequest::default()).await, &["missing", "admin token"]);
    unauthenticated(none.get_job(pb::GetJobRequest::default()).await, &["missing"]);
    unauthenticated(none.watch_job(pb::WatchJobRequest::default()).await, &["missing"]);
    let mut wrong = TrainingClient::new(d.channel_with(Some("nope")));
    unauthenticated(wrong.list_jobs(pb::ListJobsRequest::default()).await, &["invalid token"]);
    let mut admin = TrainingClient::new(d.admin_channel());
    admin.list_jobs(pb::ListJobsRequest::default()).await.unwrap();
    wait_for_metric(&d, "prrd_requests_total{method=\"prr.v1.Training/ListJobs\",code=\"UNAUTHENTICATED\"} 2").await;
}
