//! Every error case: bad observations, unknown names, a full queue, a passed deadline, oversize
//! messages; none of them hurts the daemon.
use std::time::Duration;

use prr_proto::v1 as pb;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model};
use tokio_stream::StreamExt;
use tonic::Code;

use crate::policy::request;

fn batch(task: &str, obs: Vec<f32>) -> pb::GetActionsRequest {
    pb::GetActionsRequest { model: SHIPPED.into(), task: task.into(), observations: obs, ..Default::default() }
}

fn assert_status(r: Result<impl std::fmt::Debug, tonic::Status>, code: Code, words: &[&str]) {
    let s = r.expect_err("the call must fail");
    assert_eq!(s.code(), code, "{s:?}");
    for w in words {
        assert!(s.message().contains(w), "`{}` does not mention `{w}`", s.message());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_observations_are_invalid_arguments_naming_the_field() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let mut p = d.policy();
    let ok = observations(1, 1, OBS);
    assert_status(p.get_action(request("key1", &ok[..26])).await, Code::InvalidArgument, &["observation", "26", "27"]);
    assert_status(p.get_action(request("key1", &[])).await, Code::InvalidArgument, &["observation", "27"]);
    let mut nan = ok.clone();
    nan[3] = f32::NAN;
    assert_status(p.get_action(request("key1", &nan)).await, Code::InvalidArgument, &["observation[3]", "NaN"]);
    let mut inf = observations(2, 3, OBS);
    inf[40] = f32::NEG_INFINITY;
    assert_status(p.get_actions(batch("key1", inf)).await, Code::InvalidArgument, &["observations[40]", "inf"]);
    assert_status(
        p.get_actions(batch("key1", observations(3, 2, OBS)[..50].to_vec())).await,
        Code::InvalidArgument,
        &["observations", "50", "multiple", "27"],
    );
    assert_status(p.get_actions(batch("key1", vec![])).await, Code::InvalidArgument, &["observations"]);
    let mut no_model = request("key1", &ok);
    no_model.model.clear();
    assert_status(p.get_action(no_model).await, Code::InvalidArgument, &["model"]);
    // A bad request inside a stream ends the stream with its status, after the good ones.
    let reqs = vec![request("key1", &ok), request("key1", &ok[..5]), request("key1", &ok)];
    let mut s = p.stream_actions(tokio_stream::iter(reqs)).await.unwrap().into_inner();
    assert!(s.next().await.unwrap().is_ok());
    assert_status(s.next().await.unwrap(), Code::InvalidArgument, &["observation", "5", "27"]);
    assert!(s.next().await.is_none());
    // The daemon still serves.
    assert!(p.get_action(request("key1", &ok)).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unknown_model_version_or_task_is_not_found() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let mut p = d.policy();
    let ok = observations(1, 1, OBS);
    let mut r = request("key1", &ok);
    r.model = "no-such-model".into();
    assert_status(p.get_action(r).await, Code::NotFound, &["no-such-model"]);
    let mut r = request("key1", &ok);
    r.version = 7;
    assert_status(p.get_action(r).await, Code::NotFound, &["version 7", "1"]);
    assert_status(p.get_action(request("key9", &ok)).await, Code::NotFound, &["key9", "key1", "key2"]);
    let mut m = d.models();
    let get = pb::GetModelRequest { name: "absent".into(), version: 0 };
    assert_status(m.get_model(get).await, Code::NotFound, &["absent"]);
    let load = pb::LoadModelRequest { name: "absent".into(), version: 0 };
    assert_status(m.load_model(load).await, Code::NotFound, &["absent"]);
    let load = pb::LoadModelRequest { name: "../etc".into(), version: 0 };
    assert_status(m.load_model(load).await, Code::InvalidArgument, &["name"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_is_resource_exhausted() {
    let root = root_with_test_model();
    let rows = 2000;
    let d = TestDaemon::start(root.path(), |c| {
        c.batch.queue_capacity_rows = rows;
        c.batch.max_batch_rows = rows;
    })
    .await;
    let obs = observations(4, rows, OBS);
    let calls: Vec<_> = (0..24)
        .map(|_| {
            let (mut p, obs) = (d.policy(), obs.clone());
            tokio::spawn(async move { p.get_actions(batch("key1", obs)).await })
        })
        .collect();
    let (mut ok, mut exhausted) = (0, 0);
    for c in calls {
        match c.await.unwrap() {
            Ok(r) => {
                assert_eq!(r.into_inner().actions.len(), rows);
                ok += 1;
            }
            Err(s) => {
                assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                assert!(s.message().contains("queue"), "{}", s.message());
                exhausted += 1;
            }
        }
    }
    assert!(ok >= 1 && exhausted >= 1, "{ok} answered, {exhausted} refused");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_deadline_that_passes_in_the_queue_is_deadline_exceeded() {
    let root = root_with_test_model();
    // The queue holds the big batch and the short call even while the big one still waits in it
    // (else the short call could find the queue full: RESOURCE_EXHAUSTED).
    // The big call runs as one batch: split into batches (the default), the short call would be
    // served between two of them, in time.
    let d = TestDaemon::start(root.path(), |c| {
        c.max_message_bytes = 64 << 20;
        c.batch.queue_capacity_rows = 1 << 20;
        c.batch.max_batch_rows = 1 << 20;
    })
    .await;
    // Occupy the inference thread with a large batch, then queue a call with a short deadline.
    let big = observations(5, 500_000, OBS);
    let mut p = d.policy().max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20);
    let busy = tokio::spawn(async move { p.get_actions(batch("key1", big)).await });
    // The big job is queued or running; a batch never holds it and another job.
    d.wait_for_request_on(SHIPPED, 1).await;
    let mut p = d.policy();
    // tonic's client gives up by itself at the deadline (with CANCELLED); the daemon answers
    // shortly before it, so this is the daemon's answer.
    let mut short = tonic::Request::new(request("key1", &observations(6, 1, OBS)));
    short.set_timeout(Duration::from_millis(200));
    assert_status(p.get_action(short).await, Code::DeadlineExceeded, &["deadline"]);
    assert_eq!(busy.await.unwrap().unwrap().into_inner().actions.len(), 500_000);
    let mut roomy = tonic::Request::new(request("key1", &observations(6, 1, OBS)));
    roomy.set_timeout(Duration::from_secs(10));
    assert!(p.get_action(roomy).await.is_ok());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversize_messages_are_refused_by_the_limit() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |c| c.max_message_bytes = 64 << 10).await;
    let mut p = d.policy();
    // 1000 rows of 27 floats is about 108 KB, over the 64 KiB limit.
    let r = p.get_actions(batch("key1", observations(7, 1000, OBS))).await;
    assert_status(r, Code::ResourceExhausted, &["too large"]);
    // Under the limit is fine.
    assert_eq!(p.get_actions(batch("key1", observations(7, 100, OBS))).await.unwrap().into_inner().actions.len(), 100);
}
