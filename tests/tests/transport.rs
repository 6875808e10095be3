//! Transport limits: the StreamActions caps per connection and in total, the HTTP/2 settings and
//! keepalive pings the daemon sends, the idle timeout, and GetActions split into batches.
use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::Arc;
use std::time::{Duration, Instant};

use prr_client::{BearerToken, Remote};
use prr_proto::v1 as pb;
use prr_proto::v1::policy_client::PolicyClient;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model};
use tokio::sync::mpsc;
use tokio_stream::StreamExt;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use tonic::transport::Channel;

use crate::policy::request;

/// An open StreamActions stream that answered its first request.
struct OpenStream {
    requests: mpsc::Sender<pb::GetActionRequest>,
    responses: tonic::Streaming<pb::GetActionResponse>,
}

/// Opens a stream on `channel` and has it answer one request; the status if it is refused.
async fn open_stream(channel: &Channel) -> Result<OpenStream, tonic::Status> {
    let (requests, rx) = mpsc::channel(4);
    let obs = observations(1, 1, OBS);
    requests.send(request("key1", &obs)).await.unwrap();
    let mut responses = PolicyClient::new(channel.clone()).stream_actions(ReceiverStream::new(rx)).await?.into_inner();
    match responses.next().await {
        Some(Ok(_)) => Ok(OpenStream { requests, responses }),
        Some(Err(s)) => Err(s),
        None => Err(tonic::Status::unknown("the stream ended without an answer")),
    }
}

async fn connect(d: &TestDaemon) -> Channel {
    let remote = Remote::with(&d.addr.to_string(), None, BearerToken::none()).unwrap();
    remote.channel().await.unwrap()
}

/// Waits until the daemon counts `n` open action streams.
async fn open_streams_become(d: &TestDaemon, n: usize) {
    let until = Instant::now() + Duration::from_secs(10);
    while d.state.action_streams.open() != n {
        assert!(Instant::now() < until, "{} open streams, expected {n}", d.state.action_streams.open());
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_actions_are_capped_per_connection_and_in_total() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |c| {
        c.transport.max_action_streams_per_connection = 3;
        c.transport.max_action_streams = 5;
    })
    .await;
    let a = connect(&d).await;
    let mut on_a = Vec::new();
    for _ in 0..3 {
        on_a.push(open_stream(&a).await.expect("a stream within the cap"));
    }
    let refused = open_stream(&a).await.err().expect("the 4th stream on one connection is refused");
    assert_eq!(refused.code(), Code::ResourceExhausted, "{refused:?}");
    assert!(refused.message().contains("--max-action-streams-per-connection"), "{}", refused.message());
    assert!(refused.message().contains('3'), "{}", refused.message());
    // Unary calls on the same connection still work.
    let obs = observations(2, 1, OBS);
    PolicyClient::new(a.clone()).get_action(request("key1", &obs)).await.unwrap();
    // Closing a stream frees its place.
    drop(on_a.pop());
    open_streams_become(&d, 2).await;
    on_a.push(open_stream(&a).await.expect("the freed place"));
    // A stream that the client finishes (half-closes) frees its place once it is answered.
    let finished = on_a.pop().unwrap();
    let OpenStream { requests, mut responses } = finished;
    drop(requests);
    assert!(responses.next().await.is_none(), "the stream ends with OK");
    open_streams_become(&d, 2).await;
    on_a.push(open_stream(&a).await.unwrap());

    // Another connection: two more reach the total of 5, the next is refused on the total.
    let b = connect(&d).await;
    let mut on_b = vec![open_stream(&b).await.unwrap(), open_stream(&b).await.unwrap()];
    let refused = open_stream(&b).await.err().expect("the 6th stream in total is refused");
    assert_eq!(refused.code(), Code::ResourceExhausted);
    assert!(refused.message().contains("--max-action-streams)"), "{}", refused.message());
    // The open streams keep answering.
    for s in on_a.iter_mut().chain(on_b.iter_mut()) {
        s.requests.send(request("key2", &obs)).await.unwrap();
        s.responses.next().await.unwrap().unwrap();
    }
    drop(on_b.pop());
    open_streams_become(&d, 4).await;
    on_b.push(open_stream(&b).await.unwrap());
}

/// Reads one HTTP/2 frame: (type, flags, payload); `None` at the end of the connection.
fn read_frame(s: &mut TcpStream) -> Option<(u8, u8, Vec<u8>)> {
    let mut header = [0u8; 9];
    s.read_exact(&mut header).ok()?;
    let len = u32::from_be_bytes([0, header[0], header[1], header[2]]) as usize;
    let mut payload = vec![0u8; len];
    s.read_exact(&mut payload).ok()?;
    Some((header[3], header[4], payload))
}

const SETTINGS: u8 = 0x4;
const PING: u8 = 0x6;
const ACK: u8 = 0x1;
const MAX_CONCURRENT_STREAMS: u16 = 0x3;

/// A raw HTTP/2 connection: the client preface and an empty SETTINGS frame sent.
fn raw_http2(d: &TestDaemon) -> TcpStream {
    let mut s = TcpStream::connect(d.addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n").unwrap();
    s.write_all(&[0, 0, 0, SETTINGS, 0, 0, 0, 0, 0]).unwrap();
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http2_settings_limit_streams_and_unanswered_keepalive_pings_close_the_connection() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |c| {
        c.transport.http2_max_concurrent_streams = 7;
        c.transport.max_action_streams_per_connection = 7;
        c.transport.http2_keepalive_interval = Some(Duration::from_millis(200));
        c.transport.http2_keepalive_timeout = Duration::from_millis(300);
        c.transport.idle_timeout = None;
    })
    .await;
    let addr = d.addr;
    let outcome = tokio::task::spawn_blocking(move || {
        let mut s = raw_http2(&d);
        let started = Instant::now();
        let (mut max_streams, mut ping_after, mut closed_after) = (None, None, None);
        while let Some((kind, flags, payload)) = read_frame(&mut s) {
            match kind {
                SETTINGS if flags & ACK == 0 => {
                    for setting in payload.chunks_exact(6) {
                        if u16::from_be_bytes([setting[0], setting[1]]) == MAX_CONCURRENT_STREAMS {
                            max_streams = Some(u32::from_be_bytes([setting[2], setting[3], setting[4], setting[5]]));
                        }
                    }
                    s.write_all(&[0, 0, 0, SETTINGS, ACK, 0, 0, 0, 0]).unwrap();
                }
                // Never answered.
                PING if flags & ACK == 0 => ping_after = ping_after.or(Some(started.elapsed())),
                _ => {}
            }
            if started.elapsed() > Duration::from_secs(9) {
                break;
            }
        }
        if started.elapsed() < Duration::from_secs(9) {
            closed_after = Some(started.elapsed());
        }
        drop(d);
        (max_streams, ping_after, closed_after)
    })
    .await
    .unwrap();
    let (max_streams, ping_after, closed_after) = outcome;
    assert_eq!(max_streams, Some(7), "SETTINGS_MAX_CONCURRENT_STREAMS of {addr}");
    let ping_after = ping_after.expect("a keepalive ping");
    assert!(ping_after < Duration::from_secs(3), "the first ping came after {ping_after:?}");
    let closed_after = closed_after.expect("the connection is closed when the ping goes unanswered");
    assert!(closed_after >= ping_after, "{closed_after:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_are_closed_but_open_streams_keep_theirs() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |c| {
        c.transport.idle_timeout = Some(Duration::from_millis(300));
        c.transport.http2_keepalive_interval = None;
    })
    .await;
    // A connection that never sends a request, and one that did the handshake only.
    let addr = d.addr;
    let silent = tokio::task::spawn_blocking(move || {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        let started = Instant::now();
        let mut buf = [0u8; 256];
        while matches!(s.read(&mut buf), Ok(n) if n > 0) {}
        started.elapsed()
    });
    let handshake = {
        let mut s = raw_http2(&d);
        tokio::task::spawn_blocking(move || {
            let started = Instant::now();
            while read_frame(&mut s).is_some() {}
            started.elapsed()
        })
    };
    for (what, t) in [("silent", silent.await.unwrap()), ("handshake only", handshake.await.unwrap())] {
        assert!(t >= Duration::from_millis(250), "{what}: closed after {t:?}, before the idle timeout");
        assert!(t < Duration::from_secs(5), "{what}: closed after {t:?}");
    }
    // A stream that stays quiet for longer than the idle timeout keeps its connection.
    let channel = connect(&d).await;
    let mut stream = open_stream(&channel).await.unwrap();
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let obs = observations(3, 1, OBS);
    stream.requests.send(request("key2", &obs)).await.unwrap();
    stream.responses.next().await.expect("the stream is still open").expect("an answer");
    drop(stream);
    // After the idle timeout the channel reconnects by itself.
    tokio::time::sleep(Duration::from_millis(800)).await;
    PolicyClient::new(channel).get_action(request("key1", &obs)).await.unwrap();
}

fn get_actions(rows: usize, seed: Option<u64>, obs: &[f32]) -> pb::GetActionsRequest {
    pb::GetActionsRequest {
        model: SHIPPED.into(),
        task: "key2".into(),
        observations: obs[..rows * OBS].to_vec(),
        greedy: seed.is_none(),
        seed,
        include_distribution: true,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn get_actions_split_into_batches_answers_as_whole() {
    let root = root_with_test_model();
    let whole = TestDaemon::start(root.path(), |_| {}).await;
    let split = TestDaemon::start(root.path(), |c| c.batch.max_batch_rows = 7).await;
    let rows = 150;
    let obs = observations(11, rows, OBS);
    for seed in [Some(42), None, Some(7)] {
        let a = whole.policy().get_actions(get_actions(rows, seed, &obs)).await.unwrap().into_inner();
        let b = split.policy().get_actions(get_actions(rows, seed, &obs)).await.unwrap().into_inner();
        assert_eq!(a.actions.len(), rows);
        assert_eq!(a, b, "seed {seed:?}: the split answer differs");
    }
    // 150 rows in batches of at most 7: 22 inference batches.
    assert_eq!(split.state.metrics.inference_batches.get(), 3 * 22);
}

/// Unary GetAction latencies (sorted) while `big` GetActions calls of `rows` rows run one after
/// another on another connection, for `duration`.
async fn unary_latencies_under_big_calls(d: &TestDaemon, rows: usize, duration: Duration) -> (Vec<Duration>, usize) {
    let obs = observations(21, rows, OBS);
    let big_channel = connect(d).await;
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let big = tokio::spawn({
        let stop = stop.clone();
        async move {
            let mut policy =
                PolicyClient::new(big_channel).max_decoding_message_size(64 << 20).max_encoding_message_size(64 << 20);
            let mut calls = 0;
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                let r = policy.get_actions(get_actions(rows, Some(calls as u64), &obs)).await.unwrap();
                assert_eq!(r.into_inner().actions.len(), rows);
                calls += 1;
            }
            calls
        }
    });
    // Let the first big call reach the daemon.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut policy = d.policy();
    let one = observations(22, 1, OBS);
    let mut latencies = Vec::new();
    let until = Instant::now() + duration;
    while Instant::now() < until {
        let started = Instant::now();
        policy.get_action(request("key1", &one)).await.unwrap();
        latencies.push(started.elapsed());
        // A game's pace rather than a tight loop: the big calls get their share of the cores.
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let big_calls = big.await.unwrap();
    latencies.sort();
    (latencies, big_calls)
}

fn quantile(sorted: &[Duration], q: f64) -> Duration {
    sorted[((sorted.len() as f64 * q) as usize).min(sorted.len() - 1)]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unary_p99_stays_low_while_big_get_actions_run() {
    let root = root_with_test_model();
    let rows = 100_000;
    let mut figures = Vec::new();
    for (what, max_batch_rows) in
        [("whole (old)", 1 << 20), ("split", prr_server::serving::batcher::DEFAULT_MAX_BATCH_ROWS)]
    {
        let d = TestDaemon::start(root.path(), |c| {
            c.batch.max_batch_rows = max_batch_rows;
            // The whole big request fits into the queue, as a small one beside it.
            c.batch.queue_capacity_rows = 4 * rows;
            c.max_message_bytes = 64 << 20;
        })
        .await;
        let (latencies, big_calls) = unary_latencies_under_big_calls(&d, rows, Duration::from_secs(4)).await;
        let (p50, p99, max) = (quantile(&latencies, 0.5), quantile(&latencies, 0.99), *latencies.last().unwrap());
        eprintln!(
            "{what}: {} unary calls, p50 {p50:?}, p99 {p99:?}, max {max:?}; {big_calls} GetActions of {rows} rows",
            latencies.len()
        );
        figures.push((p99, big_calls));
    }
    let ((whole, _), (split, big_calls)) = (figures[0], figures[1]);
    assert!(big_calls > 0);
    assert!(split * 2 < whole, "unary p99 {split:?} with the split, {whole:?} without");
}
