//! Client-side balancing and failover over serving replicas: three `prrd serve` processes on one
//! models folder, prr-client balancing over all three, and kill -9 of one of them under load.
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use prr_client::{Policy, Remote};
use prr_tests::{OBS, observations, root_with_test_model};

use crate::policy::request;
use crate::process::{Prrd, http_get};

/// A running replica: the process, its gRPC address and its metrics endpoint.
struct Replica {
    prrd: Prrd,
    addr: SocketAddr,
    metrics: String,
    _data: tempfile::TempDir,
}

/// `n` replicas serving `models`, each with its own data folder.
fn replicas(models: &std::path::Path, n: usize) -> Vec<Replica> {
    (0..n)
        .map(|_| {
            let data = tempfile::tempdir().unwrap();
            let mut prrd = Prrd::start(models, &data.path().join("state"));
            let metrics = prrd.wait_for("metrics", "endpoint");
            let addr = prrd.wait_for("prrd serving", "listen").parse().expect("an address");
            let metrics = metrics.trim_start_matches("http://").trim_end_matches("/metrics").to_string();
            Replica { prrd, addr, metrics, _data: data }
        })
        .collect()
}

fn address_list(replicas: &[Replica]) -> String {
    replicas.iter().map(|r| format!("http://{}", r.addr)).collect::<Vec<_>>().join(",")
}

/// The value of the counter line starting with `prefix` in the replica's metrics (0 if none).
async fn metric(replica: &Replica, prefix: &str) -> u64 {
    let endpoint = replica.metrics.clone();
    let text = tokio::task::spawn_blocking(move || http_get(&endpoint, "/metrics")).await.unwrap();
    text.lines()
        .find(|l| l.starts_with(prefix))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(0, |v| v as u64)
}

const UNARY_OK: &str = "prrd_requests_total{method=\"prr.v1.Policy/GetAction\",code=\"OK\"}";
const STREAM_MESSAGES: &str = "prrd_request_duration_seconds_count{method=\"prr.v1.Policy/StreamActions\"}";

/// The latency at quantile `q` of `v` (sorted), in microseconds.
fn quantile(v: &[u64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1] as f64 / 1000.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unary_load_over_three_replicas_survives_kill_9_of_one_with_no_failed_call() {
    let root = root_with_test_model();
    let mut set = replicas(root.path(), 3);
    let remote = Remote::new(&address_list(&set)).unwrap();
    assert!(remote.is_several());
    let policy = Policy::new(remote.connect().await.expect("the balanced channel connects"));
    let obs = observations(3, 1, OBS);
    // Calls before the kill, and in all: about 2500 calls from 4 concurrent callers.
    let (before_kill, total) = (1000u64, 2500u64);
    let done = Arc::new(AtomicU64::new(0));
    let killed_at = Arc::new(std::sync::Mutex::new(None::<Instant>));
    let stop = Arc::new(AtomicBool::new(false));
    let workers: Vec<_> = (0..4)
        .map(|_| {
            let (policy, obs, done, killed_at, stop) =
                (policy.clone(), obs.clone(), done.clone(), killed_at.clone(), stop.clone());
            tokio::spawn(async move {
                // (latency ns, whether the call started within a second of the kill, error)
                let mut calls: Vec<(u64, bool, Option<String>)> = Vec::new();
                while !stop.load(Ordering::Relaxed) {
                    let started = Instant::now();
                    let near_kill = killed_at
                        .lock()
                        .unwrap()
                        .is_some_and(|k| started.saturating_duration_since(k) < Duration::from_secs(1));
                    let r = policy.get_action(request("key1", &obs)).await;
                    calls.push((started.elapsed().as_nanos() as u64, near_kill, r.err().map(|s| format!("{s:?}"))));
                    done.fetch_add(1, Ordering::Relaxed);
                }
                calls
            })
        })
        .collect();
    while done.load(Ordering::Relaxed) < before_kill {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // The load is spread: every replica has answered calls before the kill.
    let mut served_before = Vec::new();
    for r in &set {
        served_before.push(metric(r, UNARY_OK).await);
    }
    assert!(served_before.iter().all(|&n| n > 0), "GetAction calls per replica before the kill: {served_before:?}");
    set[0].prrd.kill_9();
    *killed_at.lock().unwrap() = Some(Instant::now());
    let at_kill = done.load(Ordering::Relaxed);
    while done.load(Ordering::Relaxed) < total.max(at_kill + 1000) {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    stop.store(true, Ordering::Relaxed);
    let mut calls = Vec::new();
    for w in workers {
        calls.extend(w.await.unwrap());
    }
    assert!(!set[0].prrd.is_alive(), "the replica was killed");
    let failed: Vec<&String> = calls.iter().filter_map(|(_, _, e)| e.as_ref()).collect();
    assert!(failed.is_empty(), "{} of {} calls failed, e.g. {:?}", failed.len(), calls.len(), failed.first());
    let retries = policy.counters().retries();
    assert!(retries > 0, "no call was retried on another replica across the kill");
    for (r, before) in set.iter().zip(&served_before).skip(1) {
        let after = metric(r, UNARY_OK).await;
        assert!(after > *before, "a surviving replica took no calls after the kill: {before} -> {after}");
    }
    let mut all: Vec<u64> = calls.iter().map(|c| c.0).collect();
    let mut near: Vec<u64> = calls.iter().filter(|c| c.1).map(|c| c.0).collect();
    all.sort_unstable();
    near.sort_unstable();
    println!(
        "failover: {} GetAction calls over 3 replicas (4 callers), kill -9 of one after {at_kill}: 0 failed, {retries} \
         retried on another replica; p50 {:.0} us, p99 {:.0} us overall; {} calls in the second after the kill: p99 {:.0} \
         us, max {:.0} us; per replica before the kill {served_before:?}",
        calls.len(),
        quantile(&all, 0.5),
        quantile(&all, 0.99),
        near.len(),
        quantile(&near, 0.99),
        quantile(&near, 1.0),
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stream_actions_session_keeps_answering_across_kill_9_of_its_replica() {
    let root = root_with_test_model();
    let mut set = replicas(root.path(), 3);
    let policy = Policy::new(Remote::new(&address_list(&set)).unwrap().connect().await.unwrap());
    let mut stream = policy.stream();
    let obs = observations(4, 1, OBS);
    for _ in 0..20 {
        stream.act(request("key1", &obs)).await.expect("an answer");
    }
    // The replica the session is on is the one whose StreamActions messages counted them.
    let until = Instant::now() + Duration::from_secs(20);
    let on = loop {
        let mut counts = Vec::new();
        for r in &set {
            counts.push(metric(r, STREAM_MESSAGES).await);
        }
        if let Some(i) = counts.iter().position(|&n| n >= 20) {
            assert_eq!(counts.iter().filter(|&&n| n > 0).count(), 1, "one session on one replica: {counts:?}");
            break i;
        }
        assert!(Instant::now() < until, "no replica counted the session's messages: {counts:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    set[on].prrd.kill_9();
    // Requests in flight when it dies, and after: every one is answered.
    for _ in 0..3 {
        stream.send(request("key1", &obs));
    }
    for _ in 0..3 {
        assert!(stream.message().await.expect("answered across the kill").is_some());
    }
    for _ in 0..200 {
        stream.act(request("key1", &obs)).await.expect("answered after the kill");
    }
    assert_eq!(stream.unanswered(), 0);
    assert!(policy.counters().reopens() >= 1, "the session did not re-open");
    // The replicas count a message as they answer it, so the counts may trail the answers briefly.
    let until = Instant::now() + Duration::from_secs(10);
    loop {
        let mut moved = Vec::new();
        for r in set.iter().enumerate().filter(|(i, _)| *i != on).map(|(_, r)| r) {
            moved.push(metric(r, STREAM_MESSAGES).await);
        }
        if moved.iter().sum::<u64>() >= 203 {
            println!("StreamActions messages on the surviving replicas after the kill of replica {on}: {moved:?}");
            break;
        }
        assert!(Instant::now() < until, "the surviving replicas answered {moved:?} of the session's 203 messages");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn a_list_with_no_replica_up_fails_naming_each_and_admin_commands_refuse_a_list() {
    // Ports nothing listens on.
    let remote = Remote::new("127.0.0.1:9,127.0.0.1:1").unwrap();
    let err = format!("{:#}", remote.connect().await.expect_err("nothing is up"));
    assert!(err.contains("http://127.0.0.1:9") && err.contains("http://127.0.0.1:1"), "{err}");
    let cli = <prrctl::Cli as clap::Parser>::try_parse_from([
        "prrctl",
        "--addr",
        "127.0.0.1:9,127.0.0.1:1",
        "models",
        "reload",
    ])
    .unwrap();
    let err = prrctl::run(cli, &mut Vec::new()).await.expect_err("refused").to_string();
    assert!(err.contains("models reload") && err.contains("several replicas"), "{err}");
}
