//! prr.v1.Training end to end: jobs submitted, watched to completion and served; cancellation;
//! restart and resumption (exact: a resumed job writes the same model as an uninterrupted one);
//! `kill -9` during a job; every validation case.
use std::path::Path;
use std::time::{Duration, Instant};

use prr_client::AuthedChannel;
use prr_engine::artifact;
use prr_proto::job_state;
use prr_proto::v1 as pb;
use prr_proto::v1::training_client::TrainingClient;
use prr_server::config::ServeConfig;
use prr_server::jobs::store::State;
use prr_tests::{OBS, SHIPPED, TestDaemon, observations, root_with_test_model};
use tokio_stream::StreamExt as _;
use tonic::Code;

/// A small, fast PPO configuration.
fn tiny() -> prost_types::Struct {
    let v = |x: f64| prost_types::Value { kind: Some(prost_types::value::Kind::NumberValue(x)) };
    let list = prost_types::Value {
        kind: Some(prost_types::value::Kind::ListValue(prost_types::ListValue { values: vec![v(16.0)] })),
    };
    let fields = [("num_envs", v(4.0)), ("num_steps", v(32.0)), ("epochs", v(2.0)), ("minibatches", v(2.0))];
    let mut s = prost_types::Struct { fields: fields.into_iter().map(|(k, v)| (k.to_string(), v)).collect() };
    s.fields.insert("hidden".into(), list);
    s
}

fn key_env(keys: u32) -> pb::Environment {
    pb::Environment { id: "fetch-the-key".into(), params: [("keys".to_string(), keys.to_string())].into() }
}

/// A residual transfer of the test model to key=3.
pub(crate) fn transfer(episodes: u64, seed: u64) -> pb::SubmitJobRequest {
    pb::SubmitJobRequest {
        kind: pb::JobKind::TransferResidual as i32,
        base_model: SHIPPED.into(),
        base_version: 1,
        environment: Some(key_env(3)),
        task: "key3".into(),
        episodes,
        seed,
        hyperparameters: Some(tiny()),
        ..Default::default()
    }
}

/// [`transfer`] to another task name: jobs waiting at once train different tasks.
fn transfer_as(task: &str, episodes: u64, seed: u64) -> pb::SubmitJobRequest {
    pb::SubmitJobRequest { task: task.into(), ..transfer(episodes, seed) }
}

pub(crate) fn training(d: &TestDaemon) -> TrainingClient<AuthedChannel> {
    TrainingClient::new(d.admin_channel())
}

pub(crate) fn config(data: &Path) -> impl FnOnce(&mut ServeConfig) {
    let data = data.to_path_buf();
    move |c: &mut ServeConfig| {
        c.auth.admin_token_file = data.join(prr_server::api::auth::ADMIN_TOKEN_FILE);
        c.data_dir = data;
    }
}

pub(crate) async fn submit(d: &TestDaemon, r: pb::SubmitJobRequest) -> Result<String, tonic::Status> {
    Ok(training(d).submit_job(r).await?.into_inner().id)
}

/// Waits (at most a minute) until the job satisfies `done`.
pub(crate) async fn wait_until(d: &TestDaemon, id: &str, done: impl Fn(&pb::Job) -> bool) -> pb::Job {
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        let j = training(d).get_job(pb::GetJobRequest { id: id.into() }).await.expect("GetJob").into_inner();
        if done(&j) {
            return j;
        }
        assert!(Instant::now() < until, "job {id} never got there: {j:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

pub(crate) fn state(j: &pb::Job) -> pb::JobState {
    pb::JobState::try_from(j.state).unwrap_or(pb::JobState::Unspecified)
}

pub(crate) fn ended(j: &pb::Job) -> bool {
    matches!(state(j), pb::JobState::Succeeded | pb::JobState::Failed | pb::JobState::Cancelled)
}

async fn greedy_action(d: &TestDaemon, task: &str, version: u32) -> Result<pb::GetActionResponse, tonic::Status> {
    let obs = observations(3, 1, OBS);
    let r = pb::GetActionRequest {
        model: SHIPPED.into(),
        version,
        task: task.into(),
        observation: obs,
        greedy: true,
        ..Default::default()
    };
    Ok(d.policy().get_action(r).await?.into_inner())
}

fn module_bits(root: &Path, version: u32) -> Vec<Vec<u32>> {
    let m = artifact::load(&artifact::version_dir(root, SHIPPED, version)).expect("the version loads");
    m.stack
        .modules
        .iter()
        .map(|m| m.mlp.layers.iter().flat_map(|l| l.weight.iter().chain(&l.bias)).map(|x| x.to_bits()).collect())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_transfer_job_is_watched_to_completion_and_its_version_served() {
    let root = root_with_test_model();
    let before = std::fs::read(artifact::version_dir(root.path(), SHIPPED, 1).join("prr.json")).unwrap();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    // The new task is not served before the job.
    assert_eq!(greedy_action(&d, "key3", 0).await.unwrap_err().code(), Code::NotFound);
    let r = training(&d).submit_job(transfer(60, 1)).await.unwrap().into_inner();
    let job = r.job.unwrap();
    assert_eq!(state(&job), pb::JobState::Queued);
    assert_eq!(job.spec.as_ref().unwrap().base_version, 1);
    let mut stream = training(&d).watch_job(pb::WatchJobRequest { id: r.id.clone() }).await.unwrap().into_inner();
    let mut seen = Vec::new();
    while let Some(j) = stream.next().await {
        seen.push(j.unwrap());
    }
    let last = seen.last().unwrap().clone();
    assert_eq!(state(&last), pb::JobState::Succeeded, "{last:?}");
    assert!(seen.iter().any(|j| state(j) == pb::JobState::Running), "the watch saw it running");
    let episodes: Vec<u64> = seen.iter().filter_map(|j| j.progress.as_ref().map(|p| p.episodes)).collect();
    assert!(episodes.windows(2).all(|w| w[0] <= w[1]), "progress only moves forward: {episodes:?}");
    let p = last.progress.as_ref().unwrap();
    assert_eq!((p.episodes, p.total_episodes, p.phases), (60, 60, 1));
    assert_eq!(p.weights.len(), 4, "three base modules and the residual");
    assert!((p.weights.iter().sum::<f32>() - 1.0).abs() < 1e-4, "normalised: {:?}", p.weights);
    assert!(p.steps_per_second > 0.0 && p.steps > 0);
    assert_eq!((last.result_model.as_str(), last.result_version), (SHIPPED, 2));
    // The new version is served at once, with the new task; the base is unchanged.
    let a = greedy_action(&d, "key3", 0).await.unwrap();
    assert_eq!(a.version, 2);
    assert_eq!(greedy_action(&d, "key3", 1).await.unwrap_err().code(), Code::NotFound);
    assert_eq!(greedy_action(&d, "key1", 2).await.unwrap().version, 2);
    let after = std::fs::read(artifact::version_dir(root.path(), SHIPPED, 1).join("prr.json")).unwrap();
    assert_eq!(before, after, "the base version stays as it was");
    let v2 = artifact::load(&artifact::version_dir(root.path(), SHIPPED, 2)).unwrap();
    assert_eq!(v2.stack.modules.len(), 4);
    assert_eq!(v2.stack.modules[3].mask, ["key3"]);
    assert!(v2.provenance.notes.contains(&format!("prrd job {}", r.id)), "{}", v2.provenance.notes);
    assert_eq!(v2.provenance.episodes.get("key3"), Some(&60));
    // The job ends with the new task evaluated greedily and sampled, as the engine evaluates
    // the version it wrote.
    let spec = prr_engine::env::EnvSpec::new("fetch-the-key").with("keys", 3);
    let expected = prr_engine::evaluate::evaluate(&v2.stack, "key3", &spec, 1).unwrap();
    let e = last.evaluations.as_slice();
    assert_eq!(e.len(), 1, "{e:?}");
    assert_eq!((e[0].task.as_str(), e[0].episodes), ("key3", prr_engine::evaluate::EPISODES));
    assert_eq!((e[0].greedy_return, e[0].sampled_return), (expected.greedy, expected.sampled));
    let listed = training(&d).get_job(pb::GetJobRequest { id: r.id.clone() }).await.unwrap().into_inner();
    assert_eq!(listed.evaluations, last.evaluations, "stored with the job");
    // The module bits of the base modules did not move.
    assert_eq!(module_bits(root.path(), 1)[..], module_bits(root.path(), 2)[..3]);
    let list = training(&d)
        .list_jobs(pb::ListJobsRequest { states: vec![pb::JobState::Succeeded as i32], ..Default::default() })
        .await;
    assert_eq!(list.unwrap().into_inner().jobs.len(), 1);
    let list = training(&d)
        .list_jobs(pb::ListJobsRequest { states: vec![pb::JobState::Running as i32], ..Default::default() })
        .await;
    assert!(list.unwrap().into_inner().jobs.is_empty());
    let metrics = d.state.metrics.encode();
    for want in ["prrd_jobs{state=\"succeeded\"} 1", "prrd_jobs{state=\"running\"} 0", "prrd_job_checkpoints_total"] {
        assert!(metrics.contains(want), "`{want}` not in the metrics");
    }
    // The store has the history.
    let id: u64 = r.id.parse().unwrap();
    let events: Vec<String> =
        d.state.jobs.as_ref().expect("role all runs jobs").events(id).unwrap().into_iter().map(|e| e.1).collect();
    let name = job_state::name;
    assert_eq!(events.first().map(String::as_str), Some(name(pb::JobState::Queued)));
    assert!(events.iter().any(|s| s == name(pb::JobState::Running)), "{events:?}");
    assert_eq!(events.last().map(String::as_str), Some(name(pb::JobState::Succeeded)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queued_and_running_jobs_cancel() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let long = submit(&d, transfer(200_000, 1)).await.unwrap();
    let queued = submit(&d, transfer_as("key3b", 200_000, 2)).await.unwrap();
    wait_until(&d, &long, |j| j.progress.as_ref().is_some_and(|p| p.episodes > 0)).await;
    let j = training(&d).get_job(pb::GetJobRequest { id: queued.clone() }).await.unwrap().into_inner();
    assert_eq!(state(&j), pb::JobState::Queued, "one job at a time by default");
    let j = training(&d).cancel_job(pb::CancelJobRequest { id: queued.clone() }).await.unwrap().into_inner();
    assert_eq!(state(&j), pb::JobState::Cancelled);
    let j = training(&d).cancel_job(pb::CancelJobRequest { id: long.clone() }).await.unwrap().into_inner();
    let j = if ended(&j) { j } else { wait_until(&d, &long, ended).await };
    assert_eq!(state(&j), pb::JobState::Cancelled);
    assert_eq!(j.result_version, 0);
    // Cancelling again changes nothing; nothing was written.
    let again = training(&d).cancel_job(pb::CancelJobRequest { id: long }).await.unwrap().into_inner();
    assert_eq!(state(&again), pb::JobState::Cancelled);
    assert_eq!(artifact::versions(root.path(), SHIPPED).unwrap(), vec![1]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restart_resumes_the_job_from_its_checkpoint_exactly() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let id = submit(&d, transfer(400, 5)).await.unwrap();
    let n: u64 = id.parse().unwrap();
    // Past a few checkpoints (every 200 ms in tests), then a clean shutdown mid-job.
    wait_until(&d, &id, |j| j.progress.as_ref().is_some_and(|p| p.episodes >= 60)).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mid = d.state.jobs.as_ref().expect("role all runs jobs").get(n).unwrap();
    assert_eq!(mid.state, State::Running, "still running when the daemon stops: make the budget larger");
    d.stop().await.unwrap();
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let j = wait_until(&d, &id, ended).await;
    assert_eq!(state(&j), pb::JobState::Succeeded, "{j:?}");
    assert_eq!(j.resumes, 1);
    assert_eq!(j.result_version, 2);
    let events: Vec<String> =
        d.state.jobs.as_ref().expect("role all runs jobs").events(n).unwrap().into_iter().map(|e| e.2).collect();
    assert!(events.iter().any(|e| e.contains("interrupted by shutdown")), "{events:?}");
    assert!(events.iter().any(|e| e.contains("resumes from its checkpoint")), "{events:?}");
    // The same job without interruption trains the very same residual and weights. (Its base,
    // version 1, is behind latest, so its version 3 is version 2 with this residual added and
    // key3 replaced: version 2's residual then has weight 0.)
    let again = submit(&d, transfer(400, 5)).await.unwrap();
    let j = wait_until(&d, &again, ended).await;
    assert_eq!((state(&j), j.result_version), (pb::JobState::Succeeded, 3));
    let (v2, v3) = (module_bits(root.path(), 2), module_bits(root.path(), 3));
    assert_eq!((v2.len(), v3.len()), (4, 5));
    assert_eq!(v2[..], v3[..4]);
    assert_eq!(v2[3], v3[4], "resumption is exact");
    let w = |v: u32| {
        let m = artifact::load(&artifact::version_dir(root.path(), SHIPPED, v)).unwrap();
        m.stack.task("key3").unwrap().weights.clone()
    };
    let (w2, w3) = (w(2), w(3));
    assert_eq!(w3, [&w2[..3], &[0.0, w2[3]]].concat());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_that_wrote_its_version_before_a_crash_is_not_trained_again() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let id = submit(&d, transfer(20, 1)).await.unwrap();
    assert_eq!(wait_until(&d, &id, ended).await.result_version, 2);
    d.stop().await.unwrap();
    // As if the daemon died between writing the version and recording the end.
    let db = rusqlite::Connection::open(data.path().join(prr_server::jobs::STORE_FILE)).unwrap();
    db.execute("UPDATE jobs SET state = 'running', finished_ms = NULL WHERE id = ?1", [id.parse::<i64>().unwrap()])
        .unwrap();
    drop(db);
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let j = wait_until(&d, &id, ended).await;
    assert_eq!((state(&j), j.result_version, j.resumes), (pb::JobState::Succeeded, 2, 0));
    assert_eq!(artifact::versions(root.path(), SHIPPED).unwrap(), vec![1, 2], "no second version");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_the_daemon_died_during_too_often_is_held_until_resumed() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let poison = submit(&d, transfer(20, 1)).await.unwrap();
    let other = submit(&d, transfer_as("key3b", 20, 2)).await.unwrap();
    wait_until(&d, &other, ended).await;
    d.stop().await.unwrap();
    // As if the daemon had died during the last runs of both: the first as often as
    // --job-max-restarts allows (2), the second once.
    let db = rusqlite::Connection::open(data.path().join(prr_server::jobs::STORE_FILE)).unwrap();
    for (id, restarts) in [(&poison, 2), (&other, 1)] {
        db.execute(
            "UPDATE jobs SET state = 'running', finished_ms = NULL, result_version = 0, restarts = ?2 WHERE id = ?1",
            [id.parse::<i64>().unwrap(), restarts],
        )
        .unwrap();
    }
    drop(db);
    let started = Instant::now();
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let j = wait_until(&d, &poison, |_| true).await;
    assert_eq!(state(&j), pb::JobState::Held, "{j:?}");
    assert!(j.held_reason.contains("2 runs") && j.held_reason.contains("--job-max-restarts 2"), "{}", j.held_reason);
    assert!(j.error.is_empty() && j.finished.is_none(), "{j:?}");
    let held = pb::ListJobsRequest { states: vec![pb::JobState::Held as i32], ..Default::default() };
    let listed = training(&d).list_jobs(held).await.unwrap().into_inner().jobs;
    assert_eq!(listed.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(), [poison.as_str()]);
    let mut watch = training(&d).watch_job(pb::WatchJobRequest { id: poison.clone() }).await.unwrap().into_inner();
    let first = watch.next().await.unwrap().unwrap();
    assert_eq!(state(&first), pb::JobState::Held);
    assert!(watch.next().await.is_none(), "a watch ends at HELD, as at an end");
    // Below the limit a job runs again, after the backoff of one run without progress (1 s).
    let j = wait_until(&d, &other, ended).await;
    assert_eq!(state(&j), pb::JobState::Succeeded, "below the limit it runs again: {j:?}");
    assert!(started.elapsed() >= Duration::from_secs(1), "no backoff");
    let events = |id: &str| d.state.jobs.as_ref().expect("role all runs jobs").events(id.parse().unwrap()).unwrap();
    assert!(events(&other).iter().any(|e| e.2.contains("queued after a restart")), "{:?}", events(&other));
    // Not resumed by itself; ResumeJob refuses a job that is not held.
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(state(&wait_until(&d, &poison, |_| true).await), pb::JobState::Held);
    let err = training(&d).resume_job(pb::ResumeJobRequest { id: other.clone() }).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
    assert!(err.message().contains("is succeeded: only a held job can be resumed"), "{err:?}");
    let resumed = training(&d).resume_job(pb::ResumeJobRequest { id: poison.clone() }).await.unwrap().into_inner();
    assert_eq!((state(&resumed), resumed.held_reason.as_str()), (pb::JobState::Queued, ""));
    let j = wait_until(&d, &poison, ended).await;
    assert_eq!(state(&j), pb::JobState::Succeeded, "{j:?}");
    assert!(events(&poison).iter().any(|e| e.2.starts_with("resumed by an operator")), "{:?}", events(&poison));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_that_would_lose_a_task_are_refused_at_submission() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    // The same new task on one model, twice while the first waits or runs.
    let first = submit(&d, transfer(200_000, 1)).await.unwrap();
    let err = submit(&d, transfer(200_000, 2)).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
    assert!(err.message().contains(&format!("job {first}")) && err.message().contains("`key3`"), "{err:?}");
    // Another task on the same model is taken.
    let other = submit(&d, transfer_as("key3b", 200_000, 2)).await.unwrap();
    for id in [other, first] {
        training(&d).cancel_job(pb::CancelJobRequest { id: id.clone() }).await.unwrap();
        wait_until(&d, &id, ended).await;
    }
    // Once the first has ended, the task can be trained again.
    let again = submit(&d, transfer(200_000, 3)).await.unwrap();
    training(&d).cancel_job(pb::CancelJobRequest { id: again }).await.unwrap();
    // A whole new stack into the served model, whose tasks are key1 and key2.
    let scratch = pb::SubmitJobRequest {
        kind: pb::JobKind::PpoScratch as i32,
        base_model: String::new(),
        model: SHIPPED.into(),
        ..transfer(10, 1)
    };
    let err = submit(&d, scratch).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
    assert!(err.message().contains("other tasks") && err.message().contains("key1, key2"), "{err:?}");
    let mut acquire = acquisition("x", [16, 8, 8], 3);
    acquire.model = SHIPPED.into();
    acquire.tasks.retain(|t| t.name == "key1");
    acquire.masks.truncate(1);
    acquire.masks[0].tasks = vec!["key1".into()];
    let err = submit(&d, acquire).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err:?}");
    let l0 = pb::SubmitJobRequest { kind: pb::JobKind::FinetuneL0 as i32, model: SHIPPED.into(), ..transfer(10, 1) };
    assert_eq!(submit(&d, l0).await.unwrap_err().code(), Code::FailedPrecondition);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_transfers_on_one_base_both_reach_latest() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    // Both on version 1; one pool thread runs them one after the other.
    let a = submit(&d, transfer(20, 1)).await.unwrap();
    let b = submit(&d, transfer_as("key3b", 20, 2)).await.unwrap();
    assert_eq!(wait_until(&d, &a, ended).await.result_version, 2);
    let j = wait_until(&d, &b, ended).await;
    assert_eq!((state(&j), j.result_version), (pb::JobState::Succeeded, 3), "{j:?}");
    let load = |v: u32| artifact::load(&artifact::version_dir(root.path(), SHIPPED, v)).unwrap().stack;
    let (v2, v3) = (load(2), load(3));
    let tasks: Vec<&str> = v3.tasks.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(tasks, ["key1", "key2", "key3", "key3b"], "the later job's version keeps the earlier's task");
    let ids: Vec<&str> = v3.modules.iter().map(|m| m.id.as_str()).collect();
    assert_eq!(ids.len(), 5, "{ids:?}");
    assert_eq!(v3.modules[..4], v2.modules[..], "version 2's modules, untouched");
    // Every task of version 2 acts as it did: 0 for the module it did not know.
    for t in &v2.tasks {
        let mut w = t.weights.clone();
        w.push(0.0);
        assert_eq!(v3.task(&t.name).unwrap().weights, w, "{}", t.name);
    }
    // The new task knew version 1's modules and its own, not key3's.
    let w = &v3.task("key3b").unwrap().weights;
    assert_eq!(w[3], 0.0, "{w:?}");
    assert!(w[4] > 0.0, "{w:?}");
    assert_eq!(greedy_action(&d, "key3", 3).await.unwrap().version, 3);
    assert_eq!(greedy_action(&d, "key3b", 3).await.unwrap().version, 3);
    // key3 trained again on version 1, two versions behind latest: merged onto latest too, so
    // key3b (added since version 1) stays; key3 is the new training, on version 1's modules
    // and its own residual.
    let c = submit(&d, transfer(20, 3)).await.unwrap();
    let j = wait_until(&d, &c, ended).await;
    assert_eq!((state(&j), j.result_version), (pb::JobState::Succeeded, 4), "{j:?}");
    let v4 = load(4);
    let tasks: Vec<&str> = v4.tasks.iter().map(|t| t.name.as_str()).collect();
    assert_eq!(tasks, ["key1", "key2", "key3", "key3b"], "no task added since the base is lost");
    assert_eq!(v4.modules.len(), 6);
    assert_eq!(v4.modules[..5], v3.modules[..], "version 3's modules, untouched");
    let mut w = v3.task("key3b").unwrap().weights.clone();
    w.push(0.0);
    assert_eq!(v4.task("key3b").unwrap().weights, w);
    let w = &v4.task("key3").unwrap().weights;
    assert_eq!((w[3], w[4]), (0.0, 0.0), "the new key3 knows neither residual added since: {w:?}");
    assert!(w[5] > 0.0, "{w:?}");
    assert_eq!(greedy_action(&d, "key3b", 4).await.unwrap().version, 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_beyond_the_bounds_are_refused_at_submission() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |c| c.jobs.max_memory_mb = 64).await;
    let number = |x: f64| prost_types::Value { kind: Some(prost_types::value::Kind::NumberValue(x)) };
    let with = |name: &str, x: f64| {
        let mut hp = tiny();
        hp.fields.insert(name.into(), number(x));
        hp
    };
    // As `prrctl jobs submit scratch --env cartpole --task big --episodes 100 --model
    // bigtest --hp num_envs=100000000`.
    let big = pb::SubmitJobRequest {
        kind: pb::JobKind::PpoScratch as i32,
        environment: Some(pb::Environment { id: "cartpole".into(), params: Default::default() }),
        task: "big".into(),
        episodes: 100,
        model: "bigtest".into(),
        hyperparameters: Some(with("num_envs", 1e8)),
        ..Default::default()
    };
    let err = submit(&d, big.clone()).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(err.message().contains("num_envs") && err.message().contains("1024"), "{err:?}");
    let lr = pb::SubmitJobRequest { hyperparameters: Some(with("learning_rate", 1e30)), ..big.clone() };
    let err = submit(&d, lr).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(err.message().contains("learning_rate"), "{err:?}");
    // Within every bound, but more memory than this daemon's 64 MiB.
    let mut hp = with("num_envs", 256.0);
    hp.fields.insert("num_steps".into(), number(1024.0));
    let err = submit(&d, pb::SubmitJobRequest { hyperparameters: Some(hp), ..big.clone() }).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    assert!(err.message().contains("MiB") && err.message().contains("max_job_memory_mb is 64 MiB"), "{err:?}");
    // The small job fits.
    let id = submit(&d, pb::SubmitJobRequest { hyperparameters: Some(tiny()), ..big }).await.unwrap();
    training(&d).cancel_job(pb::CancelJobRequest { id }).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acquisition_and_baselines_write_their_models() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let acquire = acquisition("acquired", [16, 8, 8], 3);
    let id = submit(&d, acquire).await.unwrap();
    let j = wait_until(&d, &id, ended).await;
    assert_eq!(state(&j), pb::JobState::Succeeded, "{j:?}");
    assert_eq!((j.result_model.as_str(), j.result_version), ("acquired", 1));
    assert_eq!(j.progress.as_ref().unwrap().phases, 3);
    let evaluated: Vec<&str> = j.evaluations.iter().map(|e| e.task.as_str()).collect();
    assert_eq!(evaluated, ["key1", "key2"], "every task of an acquisition is evaluated");
    assert!(j.evaluations.iter().all(|e| (0.0..=10.0).contains(&e.greedy_return) && e.episodes == 100));
    let m = artifact::load(&artifact::version_dir(root.path(), "acquired", 1)).unwrap();
    let ids: Vec<&str> = m.stack.modules.iter().map(|m| m.id.as_str()).collect();
    assert_eq!(ids, ["L0", "L1.1", "L1.2"]);
    let scratch = pb::SubmitJobRequest { kind: pb::JobKind::PpoScratch as i32, ..transfer(10, 1) };
    let j = wait_until(&d, &submit(&d, scratch).await.unwrap(), ended).await;
    assert_eq!((j.result_model.as_str(), j.result_version), ("fetch-the-key-scratch", 1), "{j:?}");
    let l0 = pb::SubmitJobRequest { kind: pb::JobKind::FinetuneL0 as i32, ..transfer(10, 1) };
    let j = wait_until(&d, &submit(&d, l0).await.unwrap(), ended).await;
    assert_eq!((j.result_model.as_str(), j.result_version), ("fetch-the-key-l0-only", 1), "{j:?}");
    let weights = pb::SubmitJobRequest { kind: pb::JobKind::TransferWeights as i32, ..transfer(10, 1) };
    let j = wait_until(&d, &submit(&d, weights).await.unwrap(), ended).await;
    assert_eq!((j.result_model.as_str(), j.result_version), (SHIPPED, 2), "{j:?}");
    assert_eq!(artifact::load(&artifact::version_dir(root.path(), SHIPPED, 2)).unwrap().stack.modules.len(), 3);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_jobs_are_refused_with_the_field_and_reason() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |c| {
        c.jobs.max_episodes = 1000;
        c.jobs.max_queued = 1;
    })
    .await;
    let cases: Vec<(pb::SubmitJobRequest, Code, &str)> = vec![
        (pb::SubmitJobRequest { kind: 0, ..transfer(10, 1) }, Code::InvalidArgument, "kind"),
        (pb::SubmitJobRequest { base_model: "nope".into(), ..transfer(10, 1) }, Code::NotFound, "nope"),
        (pb::SubmitJobRequest { base_version: 9, ..transfer(10, 1) }, Code::NotFound, "version 9"),
        (
            pb::SubmitJobRequest {
                environment: Some(pb::Environment { id: "chess".into(), ..Default::default() }),
                ..transfer(10, 1)
            },
            Code::NotFound,
            "chess",
        ),
        (
            pb::SubmitJobRequest {
                environment: Some(pb::Environment {
                    id: "fetch-the-key".into(),
                    params: [("keys".into(), "many".into())].into(),
                }),
                ..transfer(10, 1)
            },
            Code::InvalidArgument,
            "environment.params.keys",
        ),
        (
            pb::SubmitJobRequest {
                environment: Some(pb::Environment {
                    id: "fetch-the-key".into(),
                    params: [("doors".into(), "1".into())].into(),
                }),
                ..transfer(10, 1)
            },
            Code::InvalidArgument,
            "doors",
        ),
        (transfer(0, 1), Code::InvalidArgument, "episodes"),
        (transfer(5000, 1), Code::InvalidArgument, "maximum of 1000"),
        (
            pb::SubmitJobRequest { task: "key2".into(), ..transfer(10, 1) },
            Code::FailedPrecondition,
            "already has a task",
        ),
        (pb::SubmitJobRequest { task: String::new(), ..transfer(10, 1) }, Code::InvalidArgument, "task"),
        (
            pb::SubmitJobRequest {
                environment: Some(pb::Environment { id: "cartpole".into(), ..Default::default() }),
                ..transfer(10, 1)
            },
            Code::FailedPrecondition,
            "observation size",
        ),
        (
            pb::SubmitJobRequest {
                hyperparameters: Some(prost_types::Struct {
                    fields: [(
                        "learning_rat".to_string(),
                        prost_types::Value { kind: Some(prost_types::value::Kind::NumberValue(0.1)) },
                    )]
                    .into(),
                }),
                ..transfer(10, 1)
            },
            Code::InvalidArgument,
            "hyperparameters.learning_rat",
        ),
        (pb::SubmitJobRequest { model: "other".into(), ..transfer(10, 1) }, Code::InvalidArgument, "model"),
        (
            pb::SubmitJobRequest {
                kind: pb::JobKind::Acquire as i32,
                base_model: String::new(),
                task: String::new(),
                model: "m".into(),
                ..transfer(10, 1)
            },
            Code::InvalidArgument,
            "tasks",
        ),
    ];
    for (req, code, needle) in cases {
        let err = submit(&d, req.clone()).await.expect_err(needle);
        assert_eq!(err.code(), code, "{needle}: {err:?}");
        assert!(err.message().contains(needle), "`{needle}` not in `{}`", err.message());
    }
    // Without the admin token, or with a wrong one: UNAUTHENTICATED.
    let mut open = TrainingClient::new(d.channel_with(None));
    assert_eq!(open.submit_job(transfer(10, 1)).await.unwrap_err().code(), Code::Unauthenticated);
    let mut wrong = TrainingClient::new(d.channel_with(Some("not-the-token")));
    assert_eq!(wrong.list_jobs(pb::ListJobsRequest::default()).await.unwrap_err().code(), Code::Unauthenticated);
    // Ids.
    let err = training(&d).get_job(pb::GetJobRequest { id: "abc".into() }).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    let err = training(&d).get_job(pb::GetJobRequest { id: "999".into() }).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let err = training(&d).watch_job(pb::WatchJobRequest { id: "999".into() }).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    // A full queue: one running, one queued, the next refused.
    let running = submit(&d, transfer(1000, 1)).await.unwrap();
    wait_until(&d, &running, |j| state(j) == pb::JobState::Running).await;
    let queued = submit(&d, transfer_as("key3b", 1000, 2)).await.unwrap();
    let err = submit(&d, transfer_as("key3c", 1000, 3)).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{err:?}");
    for id in [queued, running] {
        training(&d).cancel_job(pb::CancelJobRequest { id }).await.unwrap();
    }
}

/// A client of a `prrd` process with its admin token.
async fn process_training(addr: &str, data: &Path) -> TrainingClient<AuthedChannel> {
    let token =
        prr_client::BearerToken::from_file(&data.join(prr_server::api::auth::ADMIN_TOKEN_FILE)).expect("a token");
    let channel = prr_client::connect(addr).await.expect("prrd answers");
    TrainingClient::new(tonic::service::interceptor::InterceptedService::new(channel, token))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_during_a_job_leaves_models_and_store_consistent() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let env = [("PRRD_JOB_CHECKPOINT_SECS", "0.2")];
    let mut p = crate::process::Prrd::start_with(root.path(), data.path(), &env);
    let addr = p.wait_for("prrd serving", "listen");
    let mut t = process_training(&addr, data.path()).await;
    let id = t.submit_job(transfer(400, 7)).await.unwrap().into_inner().id;
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        let j = t.get_job(pb::GetJobRequest { id: id.clone() }).await.unwrap().into_inner();
        if j.progress.as_ref().is_some_and(|p| p.episodes >= 100) {
            break;
        }
        assert!(!ended(&j) && Instant::now() < until, "{j:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    p.signal("KILL");
    p.wait_exit(Duration::from_secs(10));
    // No new version, complete or not, and the job is in the store as it was: running.
    assert_eq!(artifact::versions(root.path(), SHIPPED).unwrap(), vec![1]);
    {
        let db = rusqlite::Connection::open(data.path().join(prr_server::jobs::STORE_FILE)).unwrap();
        let (state, checkpoints): (String, i64) = db
            .query_row(
                "SELECT state, (SELECT COUNT(*) FROM checkpoints WHERE job_id = jobs.id) FROM jobs WHERE id = ?1",
                [id.parse::<i64>().unwrap()],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .unwrap();
        assert_eq!((state.as_str(), checkpoints), (job_state::name(pb::JobState::Running), 1));
    }
    // A save interrupted by a crash (its writer is gone) is cleared away at the next start; one
    // whose writer lives is left alone.
    let stale = root.path().join(SHIPPED).join(format!("{}2-4194303-1", artifact::TMP_PREFIX));
    let live = root.path().join(SHIPPED).join(format!("{}7-{}-1", artifact::TMP_PREFIX, std::process::id()));
    for d in [&stale, &live] {
        std::fs::create_dir(d).unwrap();
        std::fs::write(d.join("prr.json"), "{").unwrap();
    }
    // Restarted, the job resumes from its checkpoint and finishes; its version loads.
    let mut p = crate::process::Prrd::start_with(root.path(), data.path(), &env);
    let addr = p.wait_for("prrd serving", "listen");
    let mut t = process_training(&addr, data.path()).await;
    let until = Instant::now() + Duration::from_secs(120);
    let j = loop {
        let j = t.get_job(pb::GetJobRequest { id: id.clone() }).await.unwrap().into_inner();
        if ended(&j) {
            break j;
        }
        assert!(Instant::now() < until, "{j:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!((state(&j), j.resumes, j.result_version), (pb::JobState::Succeeded, 1, 2), "{j:?}");
    assert_eq!(j.progress.unwrap().episodes, 400);
    assert_eq!(artifact::versions(root.path(), SHIPPED).unwrap(), vec![1, 2]);
    artifact::load(&artifact::version_dir(root.path(), SHIPPED, 2)).unwrap();
    assert!(!stale.exists() && live.exists());
    p.signal("TERM");
    assert_eq!(p.wait_exit(Duration::from_secs(30)), 0);
}

async fn prrctl(d: &TestDaemon, args: &[&str]) -> (i32, String) {
    let addr = d.addr.to_string();
    let mut argv = vec!["prrctl", "--addr", addr.as_str(), "--token", d.admin_token.as_str()];
    argv.extend_from_slice(args);
    let cli = <prrctl::Cli as clap::Parser>::try_parse_from(argv).expect("valid prrctl arguments");
    let mut out = Vec::new();
    let code = prrctl::run(cli, &mut out).await.expect("prrctl succeeds");
    (code, String::from_utf8(out).expect("utf-8 output"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn prrctl_jobs_submit_watch_ls_show_and_cancel() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let tiny = ["--hp", "num_envs=4", "--hp", "num_steps=32", "--hp", "hidden=[16]", "--hp", "epochs=2"];
    let mut args = vec!["jobs", "submit", "transfer", "--base", SHIPPED, "--env", "fetch-the-key", "--param"];
    args.extend(["keys=3", "--task", "key3", "--episodes", "30", "--seed", "4", "--watch"]);
    args.extend(tiny);
    let (code, out) = prrctl(&d, &args).await;
    assert_eq!(code, 0, "{out}");
    assert_eq!(out.lines().next(), Some("1"), "the id comes first: {out}");
    for want in ["job 1: running", "job 1: succeeded", "30/30 episodes", "wrote fetch-the-key version 2"] {
        assert!(out.contains(want), "`{want}` not in:\n{out}");
    }
    let (_, ls) = prrctl(&d, &["jobs", "ls"]).await;
    assert!(ls.starts_with("ID") && ls.contains("transfer") && ls.contains("fetch-the-key v2"), "{ls}");
    let (_, json) = prrctl(&d, &["--json", "jobs", "show", "1"]).await;
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!((v["state"].as_str(), v["result_version"].as_u64()), (Some("succeeded"), Some(2)));
    assert_eq!(v["progress"]["weights"].as_array().map(Vec::len), Some(4));
    // A long job, cancelled from prrctl; `watch` then exits 1.
    let mut args = vec!["jobs", "submit", "weights", "--base", SHIPPED, "--env", "fetch-the-key", "--param"];
    args.extend(["keys=4", "--task", "key4", "--episodes", "500000"]);
    let (code, id) = prrctl(&d, &args).await;
    assert_eq!(code, 0);
    let id = id.trim().to_string();
    wait_until(&d, &id, |j| state(j) == pb::JobState::Running).await;
    let (_, out) = prrctl(&d, &["jobs", "cancel", &id]).await;
    assert_eq!(out.trim(), format!("job {id}: cancelled"));
    let (code, out) = prrctl(&d, &["jobs", "watch", &id]).await;
    assert_eq!(code, 1, "{out}");
    let (_, ls) = prrctl(&d, &["jobs", "ls", "--state", "cancelled"]).await;
    assert_eq!(ls.lines().count(), 2, "{ls}");
    let argv = ["prrctl", "jobs", "ls", "--state", "sleeping"];
    let cli = <prrctl::Cli as clap::Parser>::try_parse_from(argv).unwrap();
    let err = prrctl::run(cli, &mut Vec::new()).await.unwrap_err();
    assert!(err.to_string().contains("sleeping"), "{err}");
}

/// The paper's masks (L0 on key1 and key2, L1.1 on key1, L1.2 on key2) with these budgets.
fn acquisition(model: &str, episodes: [u64; 3], seed: u64) -> pb::SubmitJobRequest {
    let task = |name: &str, keys| pb::TaskSpec { name: name.into(), environment: Some(key_env(keys)) };
    let mask = |level, tasks: &[&str], episodes| pb::MaskSpec {
        level,
        tasks: tasks.iter().map(|s| s.to_string()).collect(),
        episodes,
    };
    pb::SubmitJobRequest {
        kind: pb::JobKind::Acquire as i32,
        model: model.into(),
        tasks: vec![task("key1", 1), task("key2", 2)],
        masks: vec![
            mask(0, &["key1", "key2"], episodes[0]),
            mask(1, &["key1"], episodes[1]),
            mask(1, &["key2"], episodes[2]),
        ],
        seed,
        hyperparameters: Some(tiny()),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_acquisition_resumes_in_its_phase_after_a_restart() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let id = submit(&d, acquisition("resumed", [150; 3], 11)).await.unwrap();
    // Stop in the second phase (L1.1), after its first checkpoints.
    wait_until(&d, &id, |j| j.progress.as_ref().is_some_and(|p| p.phase == 1 && p.episodes >= 40)).await;
    tokio::time::sleep(Duration::from_millis(400)).await;
    assert_eq!(
        d.state.jobs.as_ref().expect("role all runs jobs").get(id.parse().unwrap()).unwrap().state,
        State::Running
    );
    d.stop().await.unwrap();
    let d = TestDaemon::start(root.path(), config(data.path())).await;
    let j = wait_until(&d, &id, ended).await;
    assert_eq!((state(&j), j.resumes), (pb::JobState::Succeeded, 1), "{j:?}");
    let again = submit(&d, acquisition("uninterrupted", [150; 3], 11)).await.unwrap();
    assert_eq!(state(&wait_until(&d, &again, ended).await), pb::JobState::Succeeded);
    let load = |name: &str| artifact::load(&artifact::version_dir(root.path(), name, 1)).unwrap().stack;
    assert_eq!(load("resumed"), load("uninterrupted"), "the resumed acquisition is the uninterrupted one");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn list_jobs_pages_and_prrctl_follows_the_pages() {
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |c| c.jobs.max_queued = 200).await;
    // 101 jobs (one more than a default page), cancelled at once: PPO from scratch on
    // CartPole, each its own task.
    let mut ids = Vec::new();
    for i in 0..101 {
        let r = pb::SubmitJobRequest {
            kind: pb::JobKind::PpoScratch as i32,
            base_model: String::new(),
            base_version: 0,
            environment: Some(pb::Environment { id: "cartpole".into(), params: Default::default() }),
            task: format!("t{i}"),
            ..transfer(100_000, 1)
        };
        let id = submit(&d, r).await.unwrap();
        training(&d).cancel_job(pb::CancelJobRequest { id: id.clone() }).await.unwrap();
        ids.push(id.parse::<u64>().unwrap());
    }
    // A job the pool had started ends when its thread sees the cancel: wait for every one.
    for id in &ids {
        wait_until(&d, &id.to_string(), ended).await;
    }
    let list = |size: u32, token: &str, states: Vec<i32>| {
        let r = pb::ListJobsRequest { states, page_size: size, page_token: token.into() };
        let mut t = training(&d);
        async move { t.list_jobs(r).await.map(|r| r.into_inner()) }
    };
    // Pages of 40, newest first, without gaps or overlaps; the last has no next token.
    let (mut seen, mut token, mut pages) = (Vec::new(), String::new(), 0);
    loop {
        let page = list(40, &token, vec![]).await.unwrap();
        assert!(page.jobs.len() <= 40);
        seen.extend(page.jobs.iter().map(|j| j.id.parse::<u64>().unwrap()));
        pages += 1;
        if page.next_page_token.is_empty() {
            break;
        }
        token = page.next_page_token;
    }
    ids.reverse();
    assert_eq!((seen, pages), (ids.clone(), 3));
    // The default page is 100 jobs; a state filter pages the same way.
    let first = list(0, "", vec![]).await.unwrap();
    assert_eq!((first.jobs.len(), first.jobs[0].id.clone()), (100, ids[0].to_string()));
    let rest = list(0, &first.next_page_token, vec![pb::JobState::Cancelled as i32]).await.unwrap();
    assert_eq!(rest.jobs.iter().map(|j| j.id.parse::<u64>().unwrap()).collect::<Vec<_>>(), [ids[100]]);
    assert!(rest.next_page_token.is_empty());
    // Pages too large and tokens that ListJobs did not give are refused, naming the field.
    let err = list(1001, "", vec![]).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("page_size") && err.message().contains("1000"), "{err:?}");
    for bad in ["garbage", "jobs-before-0", "jobs-before--3"] {
        let err = list(10, bad, vec![]).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{bad}");
        assert!(err.message().contains("page_token"), "{err:?}");
    }
    // `prrctl jobs ls` shows every job, over two pages.
    let (code, ls) = prrctl(&d, &["jobs", "ls"]).await;
    assert_eq!((code, ls.lines().count()), (0, 1 + 101), "{ls}");
    let (_, json) = prrctl(&d, &["--json", "jobs", "ls", "--state", "cancelled"]).await;
    assert_eq!(serde_json::from_str::<serde_json::Value>(&json).unwrap().as_array().map(Vec::len), Some(101));
}

/// PPO hyperparameters with a long update: 8 environments of 512 steps, then 64 epochs (the most) of 8
/// minibatches through 256-256 networks (8-17 s here), after a rollout of a fraction of that.
fn long_update() -> prost_types::Struct {
    let v = |x: f64| prost_types::Value { kind: Some(prost_types::value::Kind::NumberValue(x)) };
    let list = prost_types::Value {
        kind: Some(prost_types::value::Kind::ListValue(prost_types::ListValue { values: vec![v(256.0), v(256.0)] })),
    };
    let fields = [("num_envs", v(8.0)), ("num_steps", v(512.0)), ("epochs", v(64.0)), ("minibatches", v(8.0))];
    let mut s = prost_types::Struct { fields: fields.into_iter().map(|(k, v)| (k.to_string(), v)).collect() };
    s.fields.insert("hidden".into(), list);
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_during_a_long_update_checkpoints_within_the_grace_period_and_the_job_resumes() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    // No periodic checkpoint: the only one is the shutdown's.
    let env = [("PRRD_GRACE_PERIOD_SECS", "2"), ("PRRD_JOB_CHECKPOINT_SECS", "3600")];
    let mut p = crate::process::Prrd::start_with(root.path(), data.path(), &env);
    let addr = p.wait_for("prrd serving", "listen");
    let mut t = process_training(&addr, data.path()).await;
    let r = pb::SubmitJobRequest { hyperparameters: Some(long_update()), ..transfer(100_000, 5) };
    let id = t.submit_job(r).await.unwrap().into_inner().id;
    // After the first update's report, the second rollout (a fraction of a second) and then
    // the second update run: SIGTERM lands in that update.
    let until = Instant::now() + Duration::from_secs(120);
    let first_update = loop {
        let j = t.get_job(pb::GetJobRequest { id: id.clone() }).await.unwrap().into_inner();
        if let Some(progress) = j.progress.as_ref().filter(|p| p.steps > 0) {
            break Instant::now() - Duration::from_secs_f64(progress.steps as f64 / progress.steps_per_second);
        }
        assert!(!ended(&j) && Instant::now() < until, "{j:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let update = first_update.elapsed();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let signalled = Instant::now();
    p.signal("TERM");
    assert_eq!(p.wait_exit(Duration::from_secs(10)), 0);
    let took = signalled.elapsed();
    assert!(took < Duration::from_secs(3), "exited {took:?} after SIGTERM (grace 2 s, an update {update:?})");
    p.wait_for("job interrupted by shutdown", "job");
    assert!(!p.log_contains("did not stop in time"));
    // RUNNING in the store, with a clean shutdown's restart count and the checkpoint of the
    // last update boundary (after one update, 8 x 512 steps, or more).
    let steps = {
        let db = rusqlite::Connection::open(data.path().join(prr_server::jobs::STORE_FILE)).unwrap();
        let (state, restarts, ppo): (String, u32, Vec<u8>) = db
            .query_row(
                "SELECT state, restarts, ppo FROM jobs JOIN checkpoints ON job_id = id WHERE id = ?1",
                [id.parse::<i64>().unwrap()],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)),
            )
            .expect("the job and its checkpoint");
        assert_eq!((state.as_str(), restarts), (job_state::name(pb::JobState::Running), 0));
        prr_engine::ppo::Checkpoint::from_bytes(&ppo).expect("a valid checkpoint").steps()
    };
    assert!(steps >= 4096 && steps % 4096 == 0, "{steps} steps");
    // The next start resumes it from there; a cancel then stops it within a second, mid-update.
    let mut p = crate::process::Prrd::start_with(root.path(), data.path(), &env);
    let addr = p.wait_for("prrd serving", "listen");
    assert_eq!(p.wait_for("resuming from the checkpoint", "steps"), steps.to_string());
    let mut t = process_training(&addr, data.path()).await;
    let j = t.get_job(pb::GetJobRequest { id: id.clone() }).await.unwrap().into_inner();
    assert_eq!((state(&j), j.resumes), (pb::JobState::Running, 1), "{j:?}");
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let cancelled = Instant::now();
    let j = t.cancel_job(pb::CancelJobRequest { id: id.clone() }).await.unwrap().into_inner();
    assert_eq!(state(&j), pb::JobState::Cancelled, "{j:?}");
    assert!(cancelled.elapsed() < Duration::from_secs(1), "cancelled after {:?}", cancelled.elapsed());
    p.signal("TERM");
    assert_eq!(p.wait_exit(Duration::from_secs(10)), 0);
}
