//! One trainer and three serving replicas, separate `prrd` processes on a bucket of moto's S3
//! server ([`prr_tests::cluster`]): a version a job writes reaches all three; a trainer killed
//! between two objects of an upload leaves a version no replica serves, and the next one arrives;
//! a module file whose bytes do not match the manifest is refused while the old version serves;
//! the S3 server frozen for a while stops no replica, the metric says so, and a version written
//! after it comes back arrives.
use std::time::{Duration, Instant};

use object_store::ObjectStoreExt as _;
use prr_proto::v1 as pb;
use prr_tests::SHIPPED;
use prr_tests::cluster::{Cluster, Node, Options, PREFIX, Proxy, REPOSITORY_UP, small_transfer, watch_job};
use tonic::Code;

/// Long enough to catch a hang, and nothing about speed.
const HANG: Duration = Duration::from_secs(90);

fn state(j: &pb::Job) -> pb::JobState {
    pb::JobState::try_from(j.state).unwrap_or(pb::JobState::Unspecified)
}

/// Every replica serves `version` as the latest and has not loaded `never`.
async fn assert_serving(cluster: &Cluster, version: u32, never: u32) {
    for (i, r) in cluster.replicas.iter().enumerate() {
        assert_eq!(r.served_version().await.expect("GetAction answers"), version, "replica {i}");
        let on = r.get_action_on(never).await.expect_err("the version is served");
        assert_eq!(on.code(), Code::NotFound, "replica {i}: {on:?}");
        assert!(!r.loaded_versions().await.contains(&never), "replica {i} loaded version {never}");
    }
}

/// Waits until the metric `name` of `node` is `value`.
fn wait_metric(node: &Node, name: &str, value: f64, limit: Duration) {
    let until = Instant::now() + limit;
    while node.metric(name) != Some(value) {
        let metrics = node.get("/metrics").map(|(_, body)| body).unwrap_or_default();
        assert!(Instant::now() < until, "{name} of {} is not {value} after {limit:?}:\n{metrics}", node.addr);
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_version_a_job_writes_is_served_by_all_three_replicas() {
    let mut cluster = Cluster::start(Options::default()).await;
    cluster.wait_served(1, Instant::now(), HANG).await;
    let (job, ended) = cluster.run_job(small_transfer("key3", 1)).await;
    assert_eq!((state(&job), job.result_version), (pb::JobState::Succeeded, 2), "{job:?}");
    let took = cluster.wait_served(2, ended, HANG).await;
    let max = took.iter().max().expect("three replicas");
    eprintln!(
        "version 2: SUCCEEDED to served by every replica in {:.0} ms (each: {:?} ms; poll interval {} ms)",
        max.as_secs_f64() * 1e3,
        took.iter().map(|t| t.as_millis()).collect::<Vec<_>>(),
        cluster.options.poll.as_millis()
    );
    for (i, r) in cluster.replicas.iter().enumerate() {
        // The new task is served on the new version, on every replica.
        let mut policy = r.policy().await;
        let request = pb::GetActionRequest {
            model: SHIPPED.into(),
            task: "key3".into(),
            observation: prr_tests::observations(5, 1, prr_tests::OBS),
            ..Default::default()
        };
        let answer = policy.get_action(request).await.unwrap_or_else(|s| panic!("replica {i}: {s:?}"));
        assert_eq!(answer.into_inner().version, 2, "replica {i}");
        assert_eq!(r.loaded_versions().await, vec![1, 2], "replica {i}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_trainer_killed_mid_upload_leaves_a_version_no_replica_serves_and_the_next_one_arrives() {
    let mut cluster = Cluster::start(Options { trainer: false, ..Options::default() }).await;
    // The trainer reaches the bucket through a proxy that lets the claim and the first module
    // file of version 2 through, then holds the next object's upload.
    let proxy = Proxy::start(cluster.moto.port, &format!("PUT /models/{PREFIX}/{SHIPPED}/2/"), 2);
    let mut training = cluster.restart_trainer(Some(&proxy.endpoint)).training().await;
    let id = training.submit_job(small_transfer("key3", 1)).await.expect("SubmitJob").into_inner().id;
    proxy.wait_holding(HANG);

    let listing = cluster.repository().list().await.expect("the bucket lists");
    let refused = listing.refused.iter().find(|r| r.version == 2).expect("version 2 is refused");
    assert!(refused.reason.contains("no manifest"), "{refused:?}");
    assert!(listing.served.iter().all(|v| v.version == 1), "{:?}", listing.served);
    // Over several polls of every replica, version 2 is never served.
    for _ in 0..4 {
        assert_serving(&cluster, 1, 2).await;
        tokio::time::sleep(cluster.options.poll).await;
    }

    cluster.trainer().prrd.kill_9();
    cluster.trainer().prrd.wait_exit(Duration::from_secs(10));
    let mut training = cluster.restart_trainer(None).training().await;
    let (job, ended) = watch_job(&mut training, &id).await;
    // Version 2 stays claimed: the resumed job publishes the next number.
    assert_eq!((state(&job), job.result_version), (pb::JobState::Succeeded, 3), "{job:?}");
    let took = cluster.wait_served(3, ended, HANG).await;
    eprintln!("version 3 after the restart: served by every replica in {:?}", took.iter().max());
    assert_serving(&cluster, 3, 2).await;
    let listing = cluster.repository().list().await.expect("the bucket lists");
    assert_eq!(listing.served.iter().map(|v| v.version).collect::<Vec<_>>(), vec![1, 3], "{listing:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_module_file_that_does_not_match_its_sha256_is_refused_and_the_old_version_serves() {
    let mut cluster = Cluster::start(Options { trainer: false, ..Options::default() }).await;
    // Version 2 written by hand, the module files first and the manifest last, as a writer does,
    // but one module file is other bytes than those the manifest's sha256 names.
    let src = tempfile::tempdir().unwrap();
    let dir = prr_tests::save_test_model(src.path(), SHIPPED, 2, 2).expect("the test model saves");
    let manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("prr.json")).unwrap()).unwrap();
    let files: Vec<String> =
        manifest["modules"].as_array().unwrap().iter().map(|m| m["file"].as_str().unwrap().to_string()).collect();
    let store = cluster.repository().object_store().clone();
    let key = |file: &str| object_store::path::Path::from(format!("{SHIPPED}/2/{file}"));
    for (i, file) in files.iter().enumerate() {
        let mut bytes = std::fs::read(dir.join(file)).unwrap();
        if i == 1 {
            let last = bytes.len() - 1;
            bytes[last] ^= 0xff;
        }
        store.put(&key(file), bytes.into()).await.unwrap();
    }
    store.put(&key("prr.json"), std::fs::read(dir.join("prr.json")).unwrap().into()).await.unwrap();

    // Every replica refuses it and says which object and why.
    let until = Instant::now() + HANG;
    for (i, r) in cluster.replicas.iter_mut().enumerate() {
        while !r.prrd.log_contains("sha256 mismatch") {
            assert!(Instant::now() < until, "replica {i} did not report the mismatch:\n{}", r.prrd.log().join("\n"));
        }
        let line = r.prrd.log().iter().find(|l| l.contains("sha256 mismatch")).cloned().unwrap_or_default();
        assert!(line.contains(&files[1]), "replica {i}: {line}");
    }
    for (i, r) in cluster.replicas.iter().enumerate() {
        let refused = r.metric("prrd_repository_versions_refused_total");
        assert!(refused.is_some_and(|n| n >= 1.0), "replica {i}: {refused:?}");
    }
    for _ in 0..3 {
        assert_serving(&cluster, 1, 2).await;
        tokio::time::sleep(cluster.options.poll).await;
    }
    // The refusal blocks nothing: the next version is served.
    let published = Instant::now();
    assert_eq!(cluster.publish_test_model(3).await, 3);
    cluster.wait_served(3, published, HANG).await;
    assert_serving(&cluster, 3, 2).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicas_serve_on_while_the_store_is_down_and_catch_up_after() {
    let cluster = Cluster::start(Options { trainer: false, ..Options::default() }).await;
    for r in &cluster.replicas {
        wait_metric(r, REPOSITORY_UP, 1.0, HANG);
    }
    cluster.moto.pause();
    let paused = Instant::now();
    let mut calls = 0;
    let mut down = vec![false; cluster.replicas.len()];
    // Until every replica reports the store down, and at least four poll intervals.
    while down.iter().any(|d| !d) || paused.elapsed() < 4 * cluster.options.poll {
        for (i, r) in cluster.replicas.iter().enumerate() {
            let version = r.served_version().await.unwrap_or_else(|s| panic!("replica {i} with the store down: {s:?}"));
            assert_eq!(version, 1);
            calls += 1;
            down[i] = down[i] || r.metric(REPOSITORY_UP) == Some(0.0);
        }
        assert!(paused.elapsed() < HANG, "the store is down and {REPOSITORY_UP} shows it on {down:?} only");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    eprintln!("store down for {:?}: {calls} GetAction calls answered", paused.elapsed());
    cluster.moto.resume();
    let published = Instant::now();
    assert_eq!(cluster.publish_test_model(4).await, 2);
    cluster.wait_served(2, published, HANG).await;
    for r in &cluster.replicas {
        wait_metric(r, REPOSITORY_UP, 1.0, HANG);
    }
}
