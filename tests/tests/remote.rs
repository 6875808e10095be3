//! Remote environments end to end: games attach to a daemon's jobs through `prr_client::attach`
//! (the engine's CartPole and FetchTheKey as the games) and supply their experience; refusals,
//! games that die, stall or send malformed batches, a daemon restart, a job without games.
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use prr_client::attach::{Action, ActionSpace, AttachOptions, AttachReport, InstanceStep, VectorEnv, attach};
use prr_client::{AuthedChannel, BearerToken, Remote};
use prr_engine::env::EnvSpec;
use prr_proto::v1 as pb;
use prr_proto::v1::training_client::TrainingClient;
use prr_server::config::ServeConfig;
use prr_tests::{SHIPPED, TestDaemon, root_with_test_model};
use prrctl::game::BuiltinEnvs;
use tonic::Code;

pub(crate) fn remote_env(name: &str, spaces: bool) -> pb::Environment {
    let mut params: std::collections::HashMap<String, String> = [("name".to_string(), name.to_string())].into();
    if spaces {
        params.insert("observation_size".into(), "4".into());
        params.insert("actions".into(), "2".into());
    }
    pb::Environment { id: "remote".into(), params }
}

pub(crate) fn hp(fields: &[(&str, f64)]) -> prost_types::Struct {
    let v = |x: f64| prost_types::Value { kind: Some(prost_types::value::Kind::NumberValue(x)) };
    prost_types::Struct { fields: fields.iter().map(|(k, x)| (k.to_string(), v(*x))).collect() }
}

/// PPO from scratch on the remote CartPole `name`.
pub(crate) fn scratch(name: &str, episodes: u64, hyperparameters: &[(&str, f64)]) -> pb::SubmitJobRequest {
    pb::SubmitJobRequest {
        kind: pb::JobKind::PpoScratch as i32,
        environment: Some(remote_env(name, true)),
        task: "pole".into(),
        episodes,
        seed: 1,
        hyperparameters: Some(hp(hyperparameters)),
        ..Default::default()
    }
}

/// Small and quick: 64-step rollouts.
pub(crate) const QUICK: &[(&str, f64)] = &[("num_steps", 64.0), ("epochs", 2.0), ("minibatches", 2.0)];

pub(crate) fn tweak(step_timeout_ms: u64, wait_secs: f64) -> impl FnOnce(&mut ServeConfig) {
    move |c: &mut ServeConfig| {
        c.remote.step_timeout = Duration::from_millis(step_timeout_ms);
        c.remote.wait = Duration::from_secs_f64(wait_secs);
    }
}

pub(crate) fn game_remote(d: &TestDaemon, token: Option<&str>) -> Remote {
    let token = token.map_or_else(BearerToken::none, |t| BearerToken::new(t).unwrap());
    Remote::with(&d.addr.to_string(), None, token).unwrap()
}

pub(crate) fn options(job: &str) -> AttachOptions {
    AttachOptions { job_id: job.into(), client_name: "remote-test".into(), max_attempts: 3, ..AttachOptions::default() }
}

/// A game of `n` CartPoles attached to `job` in a task of its own.
pub(crate) fn cartpole_game(
    d: &TestDaemon,
    job: &str,
    n: usize,
    seed: u64,
) -> tokio::task::JoinHandle<anyhow::Result<AttachReport>> {
    let remote = game_remote(d, Some(&d.admin_token));
    let opts = options(job);
    tokio::spawn(async move {
        let mut envs = BuiltinEnvs::new(&EnvSpec::new("cartpole"), n, seed)?;
        attach(&remote, &mut envs, &opts).await
    })
}

pub(crate) async fn submit(d: &TestDaemon, r: pb::SubmitJobRequest) -> String {
    TrainingClient::new(d.admin_channel()).submit_job(r).await.expect("SubmitJob").into_inner().id
}

pub(crate) async fn job(d: &TestDaemon, id: &str) -> pb::Job {
    TrainingClient::new(d.admin_channel()).get_job(pb::GetJobRequest { id: id.into() }).await.unwrap().into_inner()
}

/// Waits (at most `secs`) until the job satisfies `done`.
pub(crate) async fn wait_until(d: &TestDaemon, id: &str, secs: u64, done: impl Fn(&pb::Job) -> bool) -> pb::Job {
    wait_for_job(&mut TrainingClient::new(d.admin_channel()), id, secs, done).await
}

/// [`wait_until`] through any daemon's Training service.
pub(crate) async fn wait_for_job(
    training: &mut TrainingClient<AuthedChannel>,
    id: &str,
    secs: u64,
    done: impl Fn(&pb::Job) -> bool,
) -> pb::Job {
    let until = Instant::now() + Duration::from_secs(secs);
    loop {
        let j = training.get_job(pb::GetJobRequest { id: id.into() }).await.expect("GetJob").into_inner();
        if done(&j) {
            return j;
        }
        assert!(Instant::now() < until, "job {id} never got there: {j:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

pub(crate) fn ended(j: &pb::Job) -> bool {
    j.state >= pb::JobState::Succeeded as i32
}

pub(crate) fn succeeded(j: &pb::Job) {
    assert_eq!(j.state, pb::JobState::Succeeded as i32, "{j:?}");
}

pub(crate) fn attached(j: &pb::Job) -> u32 {
    j.progress.as_ref().map_or(0, |p| p.attached_instances)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn ppo_from_scratch_learns_cartpole_from_a_remote_game() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), tweak(10_000, 30.0)).await;
    let id = submit(&d, scratch("cartpole", 1500, &[])).await;
    let waiting = wait_until(&d, &id, 30, |j| j.progress.as_ref().is_some_and(|p| p.waiting_for_environment)).await;
    assert_eq!(waiting.state, pb::JobState::Running as i32);
    let game = cartpole_game(&d, &id, 8, 3);
    let j = wait_until(&d, &id, 120, |j| attached(j) == 8 || ended(j)).await;
    assert!(!j.progress.unwrap().waiting_for_environment);
    let j = wait_until(&d, &id, 120, ended).await;
    succeeded(&j);
    let report = game.await.unwrap().unwrap();
    assert_eq!(report.reason, format!("job {id} succeeded"));
    assert!(report.batches > 1000, "{report:?}");
    // A random policy balances about 22 steps; PPO on the game's steps does far better.
    eprintln!("remote CartPole, 1500 episodes: final mean return {}", j.final_return);
    assert!(j.final_return > 150.0, "final mean return {}", j.final_return);
    let v = d.state.registry.resolve("pole-scratch", 0).expect("the version is served");
    assert_eq!(v.model.stack.observation_size, 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_transfer_on_a_remote_environment_takes_the_base_models_spaces_and_is_served() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), tweak(10_000, 30.0)).await;
    let r = pb::SubmitJobRequest {
        kind: pb::JobKind::TransferResidual as i32,
        base_model: SHIPPED.into(),
        environment: Some(remote_env("keys", false)),
        task: "key3".into(),
        episodes: 30,
        hyperparameters: Some(hp(QUICK)),
        ..Default::default()
    };
    let id = submit(&d, r).await;
    let remote = game_remote(&d, Some(&d.admin_token));
    // By the environment's name this time.
    let opts = AttachOptions { environment: "keys".into(), ..options("") };
    let mut envs = BuiltinEnvs::new(&EnvSpec::new("fetch-the-key").with("keys", 3), 4, 1).unwrap();
    let report = attach(&remote, &mut envs, &opts).await.unwrap();
    assert!(report.reason.contains("succeeded"), "{report:?}");
    let j = job(&d, &id).await;
    succeeded(&j);
    let mut policy = d.policy();
    let req = pb::GetActionRequest {
        model: SHIPPED.into(),
        task: "key3".into(),
        observation: vec![0.0; 27],
        ..Default::default()
    };
    let a = policy.get_action(req).await.expect("the new task is served at once").into_inner();
    assert_eq!(a.version, 2);
}

/// An attach request as a game would send it, for the refusals.
async fn try_attach(d: &TestDaemon, token: Option<&str>, request: pb::AttachRequest) -> tonic::Status {
    try_attach_to(&game_remote(d, token), request).await
}

/// The status that refuses `request` at `remote`'s daemon.
pub(crate) async fn try_attach_to(remote: &Remote, request: pb::AttachRequest) -> tonic::Status {
    let mut client = prr_proto::v1::environments_client::EnvironmentsClient::new(remote.connect().await.unwrap());
    let first = pb::GameMessage { kind: Some(pb::game_message::Kind::Attach(request)) };
    // The stream stays open, so that a refusal is the handshake's, not the end of the stream.
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(first).await.unwrap();
    let result = client.attach(tokio_stream::wrappers::ReceiverStream::new(rx)).await;
    drop(tx);
    result.expect_err("refused")
}

pub(crate) fn cartpole_request(job: &str) -> pb::AttachRequest {
    pb::AttachRequest {
        protocol_version: 1,
        job_id: job.into(),
        observation_size: 4,
        action_space: Some(pb::ActionSpace {
            kind: Some(pb::action_space::Kind::Discrete(pb::DiscreteSpace { n: 2 })),
        }),
        instances: 2,
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn games_that_do_not_fit_are_refused_with_the_reason() {
    let root = root_with_test_model();
    let env_token = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(env_token.path(), "game-secret\n").unwrap();
    let token_file = env_token.path().to_path_buf();
    let d = TestDaemon::start(root.path(), move |c: &mut ServeConfig| {
        c.auth.env_token_file = Some(token_file);
        c.remote.max_instances_per_connection = 16;
    })
    .await;
    let id = submit(&d, scratch("cartpole", 50, QUICK)).await;
    let admin = Some(d.admin_token.as_str());
    let s = try_attach(&d, None, cartpole_request(&id)).await;
    assert_eq!(s.code(), Code::Unauthenticated, "{s:?}");
    let s = try_attach(&d, Some("wrong"), cartpole_request(&id)).await;
    assert_eq!(s.code(), Code::Unauthenticated, "{s:?}");
    let s = try_attach(&d, admin, pb::AttachRequest { observation_size: 5, ..cartpole_request(&id) }).await;
    assert_eq!(s.code(), Code::FailedPrecondition, "{s:?}");
    assert!(s.message().contains("observation_size 5") && s.message().contains("observation_size 4"), "{s:?}");
    let s = try_attach(&d, admin, pb::AttachRequest { protocol_version: 2, ..cartpole_request(&id) }).await;
    assert_eq!(s.code(), Code::FailedPrecondition, "{s:?}");
    assert!(s.message().contains("speaks 1"), "{s:?}");
    let s = try_attach(&d, admin, cartpole_request("99")).await;
    assert_eq!(s.code(), Code::NotFound, "{s:?}");
    let s = try_attach(
        &d,
        admin,
        pb::AttachRequest { job_id: String::new(), environment: "nope".into(), ..cartpole_request("") },
    )
    .await;
    assert_eq!(s.code(), Code::NotFound, "{s:?}");
    let s = try_attach(&d, admin, pb::AttachRequest { instances: 17, ..cartpole_request(&id) }).await;
    assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
    // The environment token attaches; the job then trains and ends.
    let remote = game_remote(&d, Some("game-secret"));
    let mut envs = BuiltinEnvs::new(&EnvSpec::new("cartpole"), 4, 1).unwrap();
    let report = attach(&remote, &mut envs, &options(&id)).await.unwrap();
    assert_eq!(report.reason, format!("job {id} succeeded"));
    // A job that ended takes no games.
    let s = try_attach(&d, admin, cartpole_request(&id)).await;
    assert_eq!(s.code(), Code::FailedPrecondition, "{s:?}");
    assert!(s.message().contains("succeeded"), "{s:?}");
}

/// CartPoles that misbehave once `after` batches were answered: they stall, die, or answer
/// with a malformed batch.
pub(crate) struct Faulty {
    pub(crate) inner: BuiltinEnvs,
    pub(crate) after: usize,
    pub(crate) batches: Arc<AtomicUsize>,
    pub(crate) fault: Fault,
}

#[derive(Clone, Copy)]
pub(crate) enum Fault {
    /// Sleeps this long in a step.
    Stall(Duration),
    /// Sleeps this long in one step only (the `after`-th), then plays on.
    StallOnce(Duration),
    /// Answers with one instance step too few.
    WrongCount,
    /// Answers with a NaN in instance 1's observation.
    NotFinite,
    /// Panics (the game process dies mid-episode; its stream breaks).
    Die,
}

impl VectorEnv for Faulty {
    fn instances(&self) -> usize {
        self.inner.instances()
    }
    fn observation_size(&self) -> usize {
        self.inner.observation_size()
    }
    fn action_space(&self) -> ActionSpace {
        self.inner.action_space()
    }
    fn reset(&mut self) -> Vec<f32> {
        self.inner.reset()
    }
    fn step(&mut self, actions: &[Action]) -> Vec<InstanceStep> {
        let mut steps = self.inner.step(actions);
        let batch = self.batches.fetch_add(1, Ordering::SeqCst);
        if batch < self.after {
            return steps;
        }
        match self.fault {
            Fault::Stall(t) => std::thread::sleep(t),
            Fault::StallOnce(t) if batch == self.after => std::thread::sleep(t),
            Fault::StallOnce(_) => {}
            Fault::WrongCount => {
                steps.pop();
            }
            Fault::NotFinite => steps[1].observation[2] = f32::NAN,
            Fault::Die => panic!("the game dies"),
        }
        steps
    }
}

/// A faulty game (as [`Faulty`]) and a good one on the same job; the job must finish.
async fn one_game_misbehaves(fault: Fault, step_timeout_ms: u64) -> (anyhow::Result<AttachReport>, pb::Job) {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), tweak(step_timeout_ms, 30.0)).await;
    let id = submit(&d, scratch("cartpole", 150, QUICK)).await;
    let good = cartpole_game(&d, &id, 4, 1);
    wait_until(&d, &id, 30, |j| j.progress.as_ref().is_some_and(|p| p.steps > 0)).await;
    let remote = game_remote(&d, Some(&d.admin_token));
    let opts = AttachOptions { max_attempts: 1, ..options(&id) };
    let batches = Arc::new(AtomicUsize::new(0));
    let inner = BuiltinEnvs::new(&EnvSpec::new("cartpole"), 4, 2).unwrap();
    let mut faulty = Faulty { inner, after: 20, batches: batches.clone(), fault };
    let bad = tokio::spawn(async move { attach(&remote, &mut faulty, &opts).await });
    let bad = bad.await.unwrap_or_else(|e| Err(anyhow::anyhow!("the game task: {e}")));
    assert!(batches.load(Ordering::SeqCst) > 20, "the faulty game played before its fault");
    let j = wait_until(&d, &id, 120, ended).await;
    // An ended job has no games: its last report (4 or 8 instances) does not stay.
    assert_eq!(attached(&j), 0, "{j:?}");
    let report = good.await.unwrap().unwrap();
    assert_eq!(report.reason, format!("job {id} succeeded"));
    (bad, j)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_malformed_batch_is_refused_with_the_field_and_the_job_goes_on() {
    let (bad, j) = one_game_misbehaves(Fault::WrongCount, 10_000).await;
    succeeded(&j);
    let e = format!("{:#}", bad.unwrap_err());
    assert!(e.contains("InvalidArgument") && e.contains("`steps`") && e.contains("3 instance steps"), "{e}");
    let (bad, j) = one_game_misbehaves(Fault::NotFinite, 10_000).await;
    succeeded(&j);
    let e = format!("{:#}", bad.unwrap_err());
    assert!(e.contains("InvalidArgument") && e.contains("steps[1].observation[2]"), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_game_that_stops_answering_is_detached_and_the_job_goes_on() {
    let started = Instant::now();
    let (bad, j) = one_game_misbehaves(Fault::Stall(Duration::from_secs(3)), 500).await;
    succeeded(&j);
    let e = format!("{:#}", bad.unwrap_err());
    assert!(e.contains("DeadlineExceeded") && e.contains("500 ms"), "{e}");
    assert!(started.elapsed() < Duration::from_secs(100));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_game_killed_mid_episode_is_detached_and_the_job_goes_on() {
    let (bad, j) = one_game_misbehaves(Fault::Die, 10_000).await;
    succeeded(&j);
    assert!(bad.is_err(), "the game died");
    // Episodes are counted from the good game only: every one is whole (CartPole pays 1 a step,
    // and a whole episode lasts at least 8 steps).
    assert!(j.progress.unwrap().recent_return >= 8.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_without_games_fails_after_the_wait() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), tweak(10_000, 1.0)).await;
    let id = submit(&d, scratch("nobody", 10, QUICK)).await;
    let j = wait_until(&d, &id, 30, ended).await;
    assert_eq!(j.state, pb::JobState::Failed as i32, "{j:?}");
    assert!(j.error.contains("no game attached for task `pole` within 1 s"), "{}", j.error);
}

/// A game of 4 CartPoles that attaches to job `id` at `addr` again and again (the daemon comes
/// back on another port after a restart: the test points it there) until the daemon detaches
/// it, or `stop`; its report and the attempts it made.
pub(crate) fn reattaching_game(
    addr: Arc<std::sync::Mutex<String>>,
    token: String,
    id: String,
    stop: Arc<AtomicBool>,
) -> tokio::task::JoinHandle<anyhow::Result<(AttachReport, u32)>> {
    tokio::spawn(async move {
        let mut envs = BuiltinEnvs::new(&EnvSpec::new("cartpole"), 4, 1).unwrap();
        let mut attempts = 0;
        while !stop.load(Ordering::SeqCst) {
            let target = addr.lock().unwrap().clone();
            let remote = Remote::with(&target, None, BearerToken::new(&token).unwrap()).unwrap();
            attempts += 1;
            match attach(&remote, &mut envs, &AttachOptions { max_attempts: 1, ..options(&id) }).await {
                Ok(r) => return Ok((r, attempts)),
                Err(_) => tokio::time::sleep(Duration::from_millis(100)).await,
            }
        }
        anyhow::bail!("stopped")
    })
}

/// A policy that hardly learns keeps episodes short: 2000 of them take a few seconds.
pub(crate) const SLOW: &[(&str, f64)] =
    &[("num_steps", 64.0), ("epochs", 1.0), ("minibatches", 1.0), ("learning_rate", 1e-6)];

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn after_a_restart_the_games_attach_again_and_the_job_finishes() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let config = |data: &Path| {
        let data = data.to_path_buf();
        move |c: &mut ServeConfig| {
            c.auth.admin_token_file = data.join(prr_server::api::auth::ADMIN_TOKEN_FILE);
            c.data_dir = data;
            c.listen = "127.0.0.1:0".parse().unwrap();
        }
    };
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let id = submit(&d, scratch("cartpole", 2000, SLOW)).await;
    let addr = Arc::new(std::sync::Mutex::new(d.addr.to_string()));
    let stop = Arc::new(AtomicBool::new(false));
    let game = reattaching_game(addr.clone(), d.admin_token.clone(), id.clone(), stop.clone());
    wait_until(&d, &id, 60, |j| j.progress.as_ref().is_some_and(|p| p.episodes >= 40)).await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    assert_eq!(job(&d, &id).await.state, pb::JobState::Running as i32, "make the budget larger");
    d.stop().await.unwrap();
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    *addr.lock().unwrap() = d.addr.to_string();
    let j = wait_until(&d, &id, 120, ended).await;
    succeeded(&j);
    assert_eq!(j.resumes, 1, "{j:?}");
    game_came_back(game, &stop, &id).await;
}

/// A [`reattaching_game`] attached again after its daemon went away and saw job `id` succeed.
pub(crate) async fn game_came_back(
    game: tokio::task::JoinHandle<anyhow::Result<(AttachReport, u32)>>,
    stop: &AtomicBool,
    id: &str,
) {
    let ended = tokio::time::timeout(Duration::from_secs(30), game).await;
    stop.store(true, Ordering::SeqCst);
    let (report, attempts) = ended.expect("the game ends").unwrap().unwrap();
    assert_eq!(report.reason, format!("job {id} succeeded"));
    assert!(attempts >= 2, "the game attached again after its daemon went away: {attempts}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_acquisition_is_fed_by_one_game_per_task() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), tweak(10_000, 30.0)).await;
    let task =
        |name: &str| pb::TaskSpec { name: name.into(), environment: Some(remote_env(&format!("pole-{name}"), true)) };
    let mask = |level: u32, tasks: &[&str], episodes: u64| pb::MaskSpec {
        level,
        tasks: tasks.iter().map(|t| t.to_string()).collect(),
        episodes,
    };
    let r = pb::SubmitJobRequest {
        kind: pb::JobKind::Acquire as i32,
        model: "poles".into(),
        tasks: vec![task("a"), task("b")],
        masks: vec![mask(0, &["a", "b"], 40), mask(1, &["b"], 30)],
        hyperparameters: Some(hp(QUICK)),
        ..Default::default()
    };
    let id = submit(&d, r).await;
    let game = |name: &'static str, seed: u64| {
        let remote = game_remote(&d, Some(&d.admin_token));
        let opts = AttachOptions { environment: format!("pole-{name}"), ..options("") };
        tokio::spawn(async move {
            let mut envs = BuiltinEnvs::new(&EnvSpec::new("cartpole"), 4, seed)?;
            attach(&remote, &mut envs, &opts).await
        })
    };
    let b = game("b", 2);
    // The first mask needs both tasks: it waits for game a.
    let j = wait_until(&d, &id, 30, |j| attached(j) == 4).await;
    assert!(j.progress.as_ref().is_some_and(|p| p.waiting_for_environment && p.steps == 0), "{j:?}");
    let a = game("a", 1);
    let j = wait_until(&d, &id, 120, ended).await;
    succeeded(&j);
    let (a, b) = (a.await.unwrap().unwrap(), b.await.unwrap().unwrap());
    assert!(a.reason.contains("succeeded") && b.reason.contains("succeeded"), "{a:?} {b:?}");
    // Game b fed both masks, game a only the first.
    assert!(b.batches > a.batches && a.batches > 0, "{a:?} {b:?}");
    let served = d.state.registry.resolve("poles", 0).unwrap();
    let tasks: Vec<&str> = served.model.stack.tasks.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(tasks, ["a", "b"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_shutdown_stops_a_job_that_waits_for_games_and_it_waits_again_after_the_restart() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let config = |data: &Path| {
        let data = data.to_path_buf();
        move |c: &mut ServeConfig| {
            c.auth.admin_token_file = data.join(prr_server::api::auth::ADMIN_TOKEN_FILE);
            c.data_dir = data;
            c.remote.wait = Duration::from_secs(60);
        }
    };
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let id = submit(&d, scratch("later", 20, QUICK)).await;
    wait_until(&d, &id, 30, |j| j.progress.as_ref().is_some_and(|p| p.waiting_for_environment)).await;
    let stopping = Instant::now();
    d.stop().await.unwrap();
    // The job thread stopped waiting at once (not after the 10 s grace period nor the 60 s
    // wait), and the job is not failed.
    assert!(stopping.elapsed() < Duration::from_secs(5), "{:?}", stopping.elapsed());
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let j = wait_until(&d, &id, 30, |j| j.progress.as_ref().is_some_and(|p| p.waiting_for_environment)).await;
    assert_eq!(j.state, pb::JobState::Running as i32, "{j:?}");
    let report = cartpole_game(&d, &id, 4, 1).await.unwrap().unwrap();
    assert_eq!(report.reason, format!("job {id} succeeded"));
}

/// A cancel does not wait out `--remote-step-timeout-ms` for a game that is slow to answer: the
/// rollout waiting for the answer stops at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_cancel_does_not_wait_for_a_slow_game() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), tweak(10_000, 30.0)).await;
    let id = submit(&d, scratch("cartpole", 100_000, QUICK)).await;
    let remote = game_remote(&d, Some(&d.admin_token));
    let batches = Arc::new(AtomicUsize::new(0));
    let inner = BuiltinEnvs::new(&EnvSpec::new("cartpole"), 2, 1).unwrap();
    let mut slow = Faulty { inner, after: 5, batches: batches.clone(), fault: Fault::Stall(Duration::from_secs(8)) };
    let opts = AttachOptions { max_attempts: 1, ..options(&id) };
    let game = tokio::spawn(async move { attach(&remote, &mut slow, &opts).await });
    let until = Instant::now() + Duration::from_secs(30);
    while batches.load(Ordering::SeqCst) <= 5 {
        assert!(Instant::now() < until, "the game never stalled");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // The rollout now waits for the stalled game's answer.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let asked = Instant::now();
    let j = TrainingClient::new(d.admin_channel())
        .cancel_job(pb::CancelJobRequest { id: id.clone() })
        .await
        .expect("CancelJob")
        .into_inner();
    let took = asked.elapsed();
    assert_eq!(j.state, pb::JobState::Cancelled as i32, "after {took:?}: {j:?}");
    assert!(took < Duration::from_secs(2), "the cancel took {took:?}");
    game.abort();
}
