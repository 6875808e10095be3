//! Remote environments that lose their game or their daemon: a game detached for being slow
//! reconnects by itself and finishes the job (no restart); a daemon killed with SIGKILL while a
//! remote job trains resumes it from its last checkpoint once the game attaches again; and the
//! Attach stream over TLS, with and without a token.
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use prr_client::attach::{AttachOptions, attach};
use prr_client::remote::TlsOptions;
use prr_client::{BearerToken, Remote};
use prr_engine::env::EnvSpec;
use prr_proto::v1 as pb;
use prr_proto::v1::training_client::TrainingClient;
use prr_tests::{TestDaemon, root_with_test_model};
use prrctl::game::BuiltinEnvs;
use tonic::Code;

use crate::process::Prrd;
use crate::remote::{
    Fault, Faulty, QUICK, SLOW, attached, cartpole_request, ended, game_came_back, game_remote, options,
    reattaching_game, scratch, submit, succeeded, try_attach_to, tweak, wait_for_job, wait_until,
};

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_game_detached_for_being_slow_reconnects_and_finishes_the_job() {
    let root = root_with_test_model();
    // 500 ms per batch; the game stalls 2 s once: detached with DEADLINE_EXCEEDED, which
    // `attach` retries on the same daemon.
    let d = TestDaemon::start(root.path(), tweak(500, 30.0)).await;
    let id = submit(&d, scratch("cartpole", 150, QUICK)).await;
    let remote = game_remote(&d, Some(&d.admin_token));
    let opts = AttachOptions { backoff: Duration::from_millis(100), ..options(&id) };
    let batches = Arc::new(AtomicUsize::new(0));
    let inner = BuiltinEnvs::new(&EnvSpec::new("cartpole"), 4, 1).unwrap();
    let mut game =
        Faulty { inner, after: 30, batches: batches.clone(), fault: Fault::StallOnce(Duration::from_secs(2)) };
    let game = tokio::spawn(async move { attach(&remote, &mut game, &opts).await });
    wait_until(&d, &id, 60, |j| attached(j) == 4).await;
    // While the game is away the job has no instances and waits for one.
    let away = wait_until(&d, &id, 60, |j| {
        ended(j) || (attached(j) == 0 && j.progress.as_ref().is_some_and(|p| p.waiting_for_environment))
    })
    .await;
    assert!(!ended(&away), "the job ended before the game came back: {away:?}");
    let report = tokio::time::timeout(Duration::from_secs(120), game).await.unwrap().unwrap().unwrap();
    assert_eq!(report.reason, format!("job {id} succeeded"));
    assert_eq!(report.attachments, 2, "{report:?}");
    assert!(batches.load(Ordering::SeqCst) > 30);
    let j = wait_until(&d, &id, 30, ended).await;
    succeeded(&j);
    assert_eq!(attached(&j), 0, "{j:?}");
}

/// A real `prrd serve` on `root` and `data` with `env`: the process, its address and its admin
/// token.
fn start_prrd(root: &std::path::Path, data: &std::path::Path, env: &[(&str, &str)]) -> (Prrd, String, String) {
    let mut prrd = Prrd::start_with(root, data, env);
    let addr = prrd.wait_for("prrd serving", "listen");
    let token_file = data.join(prr_server::api::auth::ADMIN_TOKEN_FILE);
    let token = std::fs::read_to_string(&token_file).unwrap().trim().to_string();
    (prrd, addr, token)
}

async fn training(addr: &str, token: &str) -> TrainingClient<prr_client::AuthedChannel> {
    let remote = Remote::with(addr, None, BearerToken::new(token).unwrap()).unwrap();
    TrainingClient::new(remote.connect().await.expect("prrd answers"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn after_a_sigkill_the_game_attaches_again_and_the_job_resumes_from_its_checkpoint() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    // Checkpoints every 0.2 s: a SIGKILL leaves the last of them (there is none on the way out).
    let env = [("PRRD_JOB_CHECKPOINT_SECS", "0.2")];
    let (mut prrd, addr, token) = start_prrd(root.path(), data.path(), &env);
    let mut jobs = training(&addr, &token).await;
    let id = jobs.submit_job(scratch("cartpole", 10_000, SLOW)).await.expect("SubmitJob").into_inner().id;
    let shared = Arc::new(Mutex::new(addr));
    let stop = Arc::new(AtomicBool::new(false));
    let game = reattaching_game(shared.clone(), token.clone(), id.clone(), stop.clone());
    wait_for_job(&mut jobs, &id, 60, |j| j.progress.as_ref().is_some_and(|p| p.episodes >= 40)).await;
    tokio::time::sleep(Duration::from_millis(600)).await;
    let before = wait_for_job(&mut jobs, &id, 5, |_| true).await;
    assert_eq!(before.state, pb::JobState::Running as i32, "make the budget larger: {before:?}");
    prrd.kill_9();
    assert_ne!(prrd.wait_exit(Duration::from_secs(10)), 0, "killed, not exited");
    let mut prrd = Prrd::start_with(root.path(), data.path(), &env);
    let addr = prrd.wait_for("prrd serving", "listen");
    *shared.lock().unwrap() = addr.clone();
    let mut jobs = training(&addr, &token).await;
    let j = wait_for_job(&mut jobs, &id, 120, ended).await;
    succeeded(&j);
    assert_eq!(j.resumes, 1, "{j:?}");
    assert!(prrd.log_contains("resumes from its checkpoint"), "{:?}", prrd.log());
    game_came_back(game, &stop, &id).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn attach_works_over_tls_and_is_refused_without_a_token() {
    let root = root_with_test_model();
    let dir = tempfile::tempdir().unwrap();
    let files = crate::tls::self_signed(dir.path());
    let d = TestDaemon::start(root.path(), |c| c.tls = Some(files.clone())).await;
    let id = submit(&d, scratch("cartpole", 40, QUICK)).await;
    let tls = || Some(TlsOptions { ca_pem: Some(std::fs::read(&files.cert).unwrap()), domain: None });
    let url = format!("https://localhost:{}", d.addr.port());
    // Without a token: UNAUTHENTICATED, over the same TLS.
    let anonymous = Remote::with(&url, tls(), BearerToken::none()).unwrap();
    let refused = try_attach_to(&anonymous, cartpole_request(&id)).await;
    assert_eq!(refused.code(), Code::Unauthenticated, "{refused:?}");
    // Nor does a plain-text game reach it.
    let plain = game_remote(&d, Some(&d.admin_token));
    let mut envs = BuiltinEnvs::new(&EnvSpec::new("cartpole"), 4, 1).unwrap();
    let once = AttachOptions { max_attempts: 1, ..options(&id) };
    assert!(attach(&plain, &mut envs, &once).await.is_err(), "a plain-text game attached over TLS");
    // With the admin token the game feeds the job to its end.
    let remote = Remote::with(&url, tls(), BearerToken::new(&d.admin_token).unwrap()).unwrap();
    let report = attach(&remote, &mut envs, &options(&id)).await.unwrap();
    assert_eq!(report.reason, format!("job {id} succeeded"));
    succeeded(&wait_until(&d, &id, 30, ended).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_game_that_half_closes_its_stream_leaves_and_the_stream_ends_with_ok() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), tweak(10_000, 30.0)).await;
    let id = submit(&d, scratch("cartpole", 1000, QUICK)).await;
    let remote = game_remote(&d, Some(&d.admin_token));
    let mut client = pb::environments_client::EnvironmentsClient::new(remote.connect().await.unwrap());
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let message = |kind| pb::GameMessage { kind: Some(kind) };
    tx.send(message(pb::game_message::Kind::Attach(cartpole_request(&id)))).await.unwrap();
    let mut incoming = client.attach(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let first = incoming.message().await.unwrap().and_then(|m| m.kind);
    assert!(matches!(first, Some(pb::trainer_message::Kind::Attached(_))), "{first:?}");
    let reset = pb::Reset { observations: vec![0.01; 2 * 4], episode_ids: vec![] };
    tx.send(message(pb::game_message::Kind::Reset(reset))).await.unwrap();
    let batch = incoming.message().await.unwrap().and_then(|m| m.kind);
    assert!(matches!(batch, Some(pb::trainer_message::Kind::Actions(_))), "{batch:?}");
    wait_until(&d, &id, 30, |j| attached(j) == 2).await;
    // Half-close instead of answering: the daemon lets the game go, OK and no Detached.
    drop(tx);
    let end = tokio::time::timeout(Duration::from_secs(20), incoming.message()).await.expect("the stream ends");
    assert!(matches!(end, Ok(None)), "{end:?}");
    let j = wait_until(&d, &id, 30, |j| attached(j) == 0).await;
    assert_eq!(j.state, pb::JobState::Running as i32, "the job waits for another game: {j:?}");
}

/// A game on a raw Attach stream: what it sends, and the daemon's answers.
struct RawGame {
    tx: tokio::sync::mpsc::Sender<pb::GameMessage>,
    incoming: tonic::Streaming<pb::TrainerMessage>,
}

impl RawGame {
    /// Attaches `instances` CartPole instances to `job`, and sends their `Reset`.
    async fn attach(addr: &str, token: &str, job: &str, instances: u32) -> Result<RawGame, tonic::Status> {
        let remote = Remote::with(addr, None, BearerToken::new(token).unwrap()).unwrap();
        let mut client = pb::environments_client::EnvironmentsClient::new(remote.connect().await.unwrap());
        let (tx, rx) = tokio::sync::mpsc::channel(8);
        let request = pb::AttachRequest { instances, ..cartpole_request(job) };
        tx.send(pb::GameMessage { kind: Some(pb::game_message::Kind::Attach(request)) }).await.unwrap();
        let mut incoming = client.attach(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
        let first = incoming.message().await?.and_then(|m| m.kind);
        assert!(matches!(first, Some(pb::trainer_message::Kind::Attached(_))), "{first:?}");
        let reset = pb::Reset { observations: vec![0.01; instances as usize * 4], episode_ids: vec![] };
        let _ = tx.send(pb::GameMessage { kind: Some(pb::game_message::Kind::Reset(reset)) }).await;
        Ok(RawGame { tx, incoming })
    }

    /// Sends `n` StepBatches that no ActionBatch asked for, of about `mib` MiB each.
    async fn flood(&self, n: usize, mib: usize) {
        for batch in 1..=n {
            let step = pb::InstanceStep { observation: vec![0.5; mib << 18], ..Default::default() };
            let m = pb::StepBatch { batch: batch as u64, steps: vec![step] };
            // The daemon may end the stream at the first: the game is then gone.
            if self.tx.send(pb::GameMessage { kind: Some(pb::game_message::Kind::Step(m)) }).await.is_err() {
                return;
            }
        }
    }
}

/// Attaches a game of `instances` to `job` within `within` (the daemon hears of games that
/// left as their streams end), or the last refusal.
async fn attach_within(
    addr: &str,
    token: &str,
    job: &str,
    instances: u32,
    within: Duration,
) -> Result<RawGame, tonic::Status> {
    let until = std::time::Instant::now() + within;
    loop {
        match RawGame::attach(addr, token, job, instances).await {
            Err(s) if s.code() == Code::ResourceExhausted && std::time::Instant::now() < until => {
                tokio::time::sleep(Duration::from_millis(20)).await
            }
            other => return other,
        }
    }
}

/// Most the daemon's resident memory may stay above its start once 30 games that flooded it
/// with 4 unasked ~4 MiB StepBatches each (480 MiB) have left: what the allocator keeps of the
/// messages decoded meanwhile (measured: 106 MB above the start, of the 480 MiB the games sent).
const FLOOD_RSS_BOUND_MB: f64 = 160.0;

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn games_that_attach_to_a_queued_job_and_leave_free_what_they_took_at_once() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let env = [("PRRD_MAX_REMOTE_INSTANCES_PER_JOB", "16"), ("PRRD_REMOTE_WAIT_SECS", "600")];
    let (prrd, addr, token) = start_prrd(root.path(), data.path(), &env);
    let mut jobs = training(&addr, &token).await;
    // The pool's only slot: a job that waits for games that never come; the next one queues.
    let first = jobs.submit_job(scratch("nobody", 10, QUICK)).await.expect("SubmitJob").into_inner().id;
    wait_for_job(&mut jobs, &first, 30, |j| j.state == pb::JobState::Running as i32).await;
    let other = pb::SubmitJobRequest { task: "other".into(), ..scratch("cartpole", 10, QUICK) };
    let queued = jobs.submit_job(other).await.expect("SubmitJob").into_inner().id;
    let j = wait_for_job(&mut jobs, &queued, 5, |_| true).await;
    assert_eq!(j.state, pb::JobState::Queued as i32, "{j:?}");
    // Two games of 8 take the job's 16 instances, and leave: a game of 16 attaches at once.
    for _ in 0..2 {
        drop(RawGame::attach(&addr, &token, &queued, 8).await.expect("attached"));
    }
    let whole = attach_within(&addr, &token, &queued, 16, Duration::from_secs(1)).await;
    drop(whole.expect("the instances of the games that left are free"));
    tokio::time::sleep(Duration::from_millis(500)).await;
    let start = prrd.rss_mb();
    // 30 games of one instance: a Reset, 4 StepBatches of ~4 MiB that nothing asked for, gone.
    let games: Vec<_> = (0..30)
        .map(|_| {
            let (addr, token, queued) = (addr.clone(), token.clone(), queued.clone());
            tokio::spawn(async move {
                let mut game =
                    attach_within(&addr, &token, &queued, 1, Duration::from_secs(10)).await.expect("attached");
                game.flood(4, 4).await;
                // The daemon refuses what nothing asked for, naming it, or the game leaves.
                let answer = tokio::time::timeout(Duration::from_millis(300), game.incoming.message()).await;
                if let Ok(Err(s)) = &answer {
                    assert_eq!(s.code(), Code::InvalidArgument, "{s:?}");
                }
            })
        })
        .collect();
    for g in games {
        g.await.unwrap();
    }
    let mut peak = prrd.rss_mb();
    let until = std::time::Instant::now() + Duration::from_secs(5);
    let mut now = peak;
    while std::time::Instant::now() < until && now > start + FLOOD_RSS_BOUND_MB {
        tokio::time::sleep(Duration::from_millis(100)).await;
        now = prrd.rss_mb();
        peak = peak.max(now);
    }
    println!("flood of 30 games: RSS {start:.0} MB at the start, {peak:.0} MB after, {now:.0} MB settled");
    assert!(now <= start + FLOOD_RSS_BOUND_MB, "RSS {start:.0} MB -> {now:.0} MB, bound {FLOOD_RSS_BOUND_MB} MB");
    let whole = attach_within(&addr, &token, &queued, 16, Duration::from_secs(1)).await;
    drop(whole.expect("every instance is free again"));
    let j = wait_for_job(&mut jobs, &queued, 5, |_| true).await;
    assert_eq!(j.state, pb::JobState::Queued as i32, "{j:?}");
}
