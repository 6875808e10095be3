//! Shutdown: health goes NOT_SERVING, new calls are refused, calls in flight finish, streams end
//! with UNAVAILABLE, and `run` returns within the grace period.
use std::time::{Duration, Instant};

use prr_proto::v1 as pb;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model};
use tokio_stream::StreamExt;
use tonic::Code;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;

use crate::policy::request;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_calls_in_flight_and_refuses_new_ones() {
    let root = root_with_test_model();
    let mut d = TestDaemon::start(root.path(), |c| {
        c.max_message_bytes = 64 << 20;
        c.grace_period = Duration::from_secs(20);
    })
    .await;
    let mut health = d.health();
    for service in ["", "prr.v1.Policy", "prr.v1.Models"] {
        let r = health.check(HealthCheckRequest { service: service.into() }).await.unwrap().into_inner();
        assert_eq!(r.status(), ServingStatus::Serving, "{service}");
    }
    // An open stream, and a large call in flight.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut p = d.policy();
    let obs = observations(1, 1, OBS);
    let mut stream = p.stream_actions(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    tx.send(request("key1", &obs)).await.unwrap();
    assert!(stream.next().await.unwrap().is_ok());
    let big = pb::GetActionsRequest {
        model: SHIPPED.into(),
        task: "key2".into(),
        observations: observations(2, 200_000, OBS),
        ..Default::default()
    };
    let mut bp = d.policy().max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20);
    let in_flight = tokio::spawn(async move { bp.get_actions(big).await });
    d.wait_for_request_on(SHIPPED, 1).await;

    let started = Instant::now();
    d.begin_shutdown();
    loop {
        let r = health.check(HealthCheckRequest { service: "prr.v1.Policy".into() }).await.unwrap().into_inner();
        if r.status() == ServingStatus::NotServing {
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(5), "health never went NOT_SERVING");
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    let refused = p.get_action(request("key1", &obs)).await.unwrap_err();
    assert_eq!(refused.code(), Code::Unavailable, "{refused:?}");
    let ended = stream.next().await.unwrap().unwrap_err();
    assert_eq!(ended.code(), Code::Unavailable, "{ended:?}");
    let r = in_flight.await.unwrap().expect("the call in flight finishes").into_inner();
    assert_eq!(r.actions.len(), 200_000);
    d.stop().await.expect("a clean stop");
    assert!(started.elapsed() < Duration::from_secs(20));
}
