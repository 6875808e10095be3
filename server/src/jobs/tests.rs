//! The pool with a job that panics (injected here: [`maybe_panic`] runs only in unit tests).
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use prr_engine::algo::TransferKind;
use prr_engine::env::EnvSpec;

use super::config::JobsOptions;
use super::progress::JobProgress;
use super::spec::Kind;
use super::*;
use crate::serving::batcher::BatchConfig;

/// The id of the job whose run panics; 0 for none.
static PANICKING_JOB: AtomicU64 = AtomicU64::new(0);

/// Panics when `id` is the job chosen by the test, as a libtorch error raised by tch would.
pub(super) fn maybe_panic(id: u64) {
    if PANICKING_JOB.load(Ordering::SeqCst) == id {
        panic!("injected: libtorch said no");
    }
}

fn scratch(task: &str) -> Submission {
    let tiny = serde_json::json!({"num_envs": 2, "num_steps": 16, "epochs": 1, "minibatches": 1, "hidden": [8]});
    Submission {
        kind: Kind::Transfer(TransferKind::Scratch),
        base_model: String::new(),
        base_version: 0,
        environment: Some(EnvSpec { id: prr_engine::env::cartpole::ID.into(), params: Default::default() }),
        task: task.into(),
        episodes: 3,
        seed: 1,
        hyperparameters: tiny.as_object().cloned().unwrap_or_default(),
        model: String::new(),
        tasks: vec![],
        masks: vec![],
    }
}

fn wait_final(jobs: &Jobs, id: u64) -> JobRecord {
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        let r = jobs.get(id).expect("the job");
        if r.state.is_final() {
            return r;
        }
        assert!(Instant::now() < until, "job {id} never ended: {r:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panicking_job_fails_with_the_message_and_the_next_job_still_runs() {
    prr_engine::runtime::init().unwrap();
    let dir = std::env::temp_dir().join(format!("prrd-pool-panic-{}", std::process::id()));
    let (models, data) = (dir.join("models"), dir.join("data"));
    std::fs::create_dir_all(&models).unwrap();
    std::fs::create_dir_all(&data).unwrap();
    let metrics = Metrics::new();
    let registry = Arc::new(Registry::new(&models, BatchConfig::default(), metrics.clone()));
    let jobs =
        Jobs::open(&data, registry, metrics, JobsConfig::default(), crate::remote::Hub::new(Default::default()), None)
            .unwrap();
    // Chosen before the submission: job ids start at 1 in a new store.
    PANICKING_JOB.store(1, Ordering::SeqCst);
    let first = jobs.submit(jobs.validate(&scratch("first")).unwrap()).unwrap();
    let second = jobs.submit(jobs.validate(&scratch("second")).unwrap()).unwrap();
    assert_eq!(first.id, 1);
    let failed = tokio::task::block_in_place(|| wait_final(&jobs, first.id));
    assert_eq!(failed.state, State::Failed);
    assert!(failed.error.contains("panicked") && failed.error.contains("libtorch said no"), "{}", failed.error);
    let next = tokio::task::block_in_place(|| wait_final(&jobs, second.id));
    assert_eq!(next.state, State::Succeeded, "{}", next.error);
    tokio::task::block_in_place(|| jobs.shutdown(Duration::from_secs(10)));
    std::fs::remove_dir_all(dir).unwrap();
}

/// No served model: enough for base-less jobs.
struct NoModels;

impl spec::Models for NoModels {
    fn stack(&self, name: &str, _: u32) -> Result<(Stack, u32)> {
        Err(Error::NotFound(name.to_string()))
    }
}

#[test]
fn non_finite_progress_round_trips_and_old_null_rows_and_columns_still_open() {
    let dir = std::env::temp_dir().join(format!("prrd-store-nan-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(STORE_FILE);
    let spec = spec::validate(
        &scratch("t"),
        &NoModels,
        Limits { max_episodes: 10, max_memory_bytes: 1 << 30, max_remote_instances: 1024 },
    )
    .unwrap();
    let progress = JobProgress {
        recent_return: f32::NAN,
        weights: vec![1.0, f32::INFINITY, f32::NEG_INFINITY],
        policy_loss: f32::NAN,
        value_loss: f32::INFINITY,
        steps_per_second: f64::NAN,
        eta_seconds: f64::INFINITY,
        ..Default::default()
    };
    {
        let mut store = Store::open(&path).unwrap();
        let id = store.insert(&spec, now_ms()).unwrap();
        store.add_progress(id, &progress).unwrap();
        // A store that an older prrd wrote: NaN as `null`, and no `restarts` column.
        let id = store.insert(&spec, now_ms()).unwrap();
        let old = r#"{"phase":0,"phases":1,"episodes":1,"total_episodes":3,"steps":9,"recent_return":null,
            "weights":[null,1.0],"policy_loss":null,"value_loss":0.5,"entropy":null,"steps_per_second":null,
            "eta_seconds":1.0}"#;
        drop(store);
        let db = rusqlite::Connection::open(&path).unwrap();
        db.execute("UPDATE jobs SET progress = ?2 WHERE id = ?1", rusqlite::params![id as i64, old]).unwrap();
        db.execute_batch("ALTER TABLE jobs DROP COLUMN restarts").unwrap();
    }
    let store = Store::open(&path).expect("the store reopens");
    let jobs = store.jobs().unwrap();
    let back = jobs[0].progress.clone().unwrap();
    assert!(back.recent_return.is_nan() && back.policy_loss.is_nan() && back.steps_per_second.is_nan());
    assert_eq!((back.value_loss, back.eta_seconds), (f32::INFINITY, f64::INFINITY));
    assert_eq!(&back.weights[..1], &[1.0]);
    assert_eq!(&back.weights[1..], &[f32::INFINITY, f32::NEG_INFINITY]);
    let old = jobs[1].progress.clone().unwrap();
    assert!(old.recent_return.is_nan() && old.weights[0].is_nan() && old.entropy.is_nan());
    assert_eq!((old.value_loss, old.weights[1], jobs[1].restarts), (0.5, 1.0, 0));
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_duty_whose_pause_overflows_is_refused() {
    for duty in [1e-300, 1e-4, 0.0, -1.0, 1.5, f64::NAN] {
        let err = JobsConfig::new(JobsOptions { duty: Some(duty), ..Default::default() }).unwrap_err();
        assert!(err.0.contains("job_duty_while_serving"), "{duty}: {}", err.0);
    }
    assert_eq!(
        JobsConfig::new(JobsOptions { duty: Some(0.001), ..Default::default() }).unwrap().duty_while_serving,
        0.001
    );
    assert!(
        JobsConfig::new(JobsOptions { max_restarts: Some(0), ..Default::default() })
            .unwrap_err()
            .0
            .contains("job_max_restarts")
    );
}

#[test]
fn the_progress_history_of_a_long_job_stays_bounded_and_keeps_the_latest() {
    let dir = scratch_dir("history");
    let mut store = Store::open(&dir.join(STORE_FILE)).unwrap();
    let spec = spec::validate(
        &scratch("t"),
        &NoModels,
        Limits { max_episodes: 10, max_memory_bytes: 1 << 30, max_remote_instances: 1024 },
    )
    .unwrap();
    let (long, short) = (store.insert(&spec, now_ms()).unwrap(), store.insert(&spec, now_ms()).unwrap());
    let mut thinned = 0;
    for i in 0..2500u64 {
        thinned += u32::from(store.add_progress(long, &JobProgress { episodes: i, ..Default::default() }).unwrap());
        assert!(store.progress_count(long).unwrap() <= store::MAX_PROGRESS_ROWS, "after report {i}");
    }
    store.add_progress(short, &JobProgress::default()).unwrap();
    // Thinned at the 1001st and the 1501st... report: never more than the bound, never empty.
    assert!(thinned >= 2, "{thinned}");
    assert!(store.progress_count(long).unwrap() > store::MAX_PROGRESS_ROWS / 2);
    assert_eq!(store.progress_count(short).unwrap(), 1, "another job's history is left alone");
    let latest = store.jobs().unwrap()[0].progress.clone().unwrap();
    assert_eq!(latest.episodes, 2499);
    let db = rusqlite::Connection::open(dir.join(STORE_FILE)).unwrap();
    let (first, last): (String, String) = db
        .query_row(
            "SELECT (SELECT progress FROM job_progress WHERE job_id = ?1 ORDER BY rowid LIMIT 1),
                    (SELECT progress FROM job_progress WHERE job_id = ?1 ORDER BY rowid DESC LIMIT 1)",
            [long as i64],
            |r| Ok((r.get(0)?, r.get(1)?)),
        )
        .unwrap();
    assert!(first.contains("\"episodes\":0,") && last.contains("\"episodes\":2499,"), "{first} {last}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn finished_jobs_are_deleted_with_their_history_after_the_retention() {
    prr_engine::runtime::init().unwrap();
    let dir = scratch_dir("retention");
    let (models, data) = (dir.join("models"), dir.join("data"));
    std::fs::create_dir_all(&models).unwrap();
    std::fs::create_dir_all(&data).unwrap();
    let open = |retention| {
        let metrics = Metrics::new();
        let registry = Arc::new(Registry::new(&models, BatchConfig::default(), metrics.clone()));
        let every = Duration::from_millis(50);
        let config = JobsConfig { retention, retention_check_every: every, ..JobsConfig::default() };
        Jobs::open(&data, registry, metrics, config, crate::remote::Hub::new(Default::default()), None).unwrap()
    };
    // Kept for ever (0): a finished job stays, also across a restart.
    let jobs = open(None);
    let kept = jobs.submit(jobs.validate(&scratch("kept")).unwrap()).unwrap();
    // (Job 1 may fail: the panic test, running in parallel, makes job 1 of its store panic.)
    tokio::task::block_in_place(|| wait_final(&jobs, kept.id));
    tokio::task::block_in_place(|| jobs.shutdown(Duration::from_secs(10)));
    // Reopened with a retention of 2 s: the old job is deleted once 2 s have passed since it
    // ended; a new one is kept until then.
    let jobs = open(Some(Duration::from_secs(2)));
    let fresh = jobs.submit(jobs.validate(&scratch("fresh")).unwrap()).unwrap();
    tokio::task::block_in_place(|| wait_final(&jobs, fresh.id));
    assert!(jobs.get(fresh.id).is_some(), "deleted before its retention");
    let until = Instant::now() + Duration::from_secs(30);
    while jobs.get(kept.id).is_some() || jobs.get(fresh.id).is_some() {
        assert!(Instant::now() < until, "never deleted");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(matches!(jobs.find(kept.id), Err(Error::NoSuchJob(_))));
    assert!(jobs.events(fresh.id).unwrap().is_empty() && jobs.progress_count(fresh.id).unwrap() == 0);
    let db = rusqlite::Connection::open(data.join(STORE_FILE)).unwrap();
    let rows: i64 = db
        .query_row(
            "SELECT (SELECT COUNT(*) FROM jobs) + (SELECT COUNT(*) FROM job_events)
                  + (SELECT COUNT(*) FROM job_progress) + (SELECT COUNT(*) FROM checkpoints)",
            [],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(rows, 0, "every row of the two jobs is gone");
    let started = Instant::now();
    tokio::task::block_in_place(|| jobs.shutdown(Duration::from_secs(10)));
    assert!(started.elapsed() < Duration::from_secs(2), "the retention thread stops at the shutdown");
    std::fs::remove_dir_all(dir).unwrap();
}

/// A new empty folder for one test.
fn scratch_dir(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("prrd-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A CartPole job with `overrides` on the tiny ones, interrupted by a shutdown after its first
/// checkpoint (so it stays RUNNING with one); its stored spec is then changed by `edit`, as an
/// older or another prrd would have stored it. Returns the folder and the job's id.
fn interrupted_job(name: &str, overrides: serde_json::Value, edit: impl Fn(&mut serde_json::Value)) -> (PathBuf, u64) {
    let dir = scratch_dir(name);
    let (models, data) = (dir.join("models"), dir.join("data"));
    std::fs::create_dir_all(&models).unwrap();
    std::fs::create_dir_all(&data).unwrap();
    let metrics = Metrics::new();
    let registry = Arc::new(Registry::new(&models, BatchConfig::default(), metrics.clone()));
    let config = JobsConfig { checkpoint_every: Duration::from_millis(20), ..JobsConfig::default() };
    let jobs = Jobs::open(&data, registry, metrics, config, crate::remote::Hub::new(Default::default()), None).unwrap();
    // Job 1 may be made to panic by the test that runs in parallel: ours is job 2.
    let first = jobs.submit(jobs.validate(&scratch(&format!("{name}-first"))).unwrap()).unwrap();
    wait_final(&jobs, first.id);
    let mut s = Submission { episodes: 1500, ..scratch(name) };
    s.hyperparameters.extend(overrides.as_object().cloned().unwrap_or_default());
    let id = jobs.submit(jobs.validate(&s).unwrap()).unwrap().id;
    let until = Instant::now() + Duration::from_secs(60);
    while lock(&jobs.store).checkpoint(id).unwrap().is_none_or(|c| c.ppo.is_none()) {
        assert!(Instant::now() < until, "no checkpoint");
        std::thread::sleep(Duration::from_millis(10));
    }
    jobs.shutdown(Duration::from_secs(10));
    drop(jobs);
    let db = rusqlite::Connection::open(data.join(STORE_FILE)).unwrap();
    let (spec, state): (String, String) = db
        .query_row("SELECT spec, state FROM jobs WHERE id = ?1", [id as i64], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap();
    assert_eq!(state, "running", "interrupted with its checkpoint");
    let mut spec: serde_json::Value = serde_json::from_str(&spec).unwrap();
    edit(&mut spec);
    db.execute("UPDATE jobs SET spec = ?2 WHERE id = ?1", rusqlite::params![id as i64, spec.to_string()]).unwrap();
    (dir, id)
}

/// Reopens the jobs of `dir` (the interrupted job resumes) and returns the job once it ended,
/// with the learning rate its model's provenance records.
fn reopened(dir: &Path, id: u64) -> (JobRecord, Option<f64>) {
    let (models, data) = (dir.join("models"), dir.join("data"));
    let metrics = Metrics::new();
    let registry = Arc::new(Registry::new(&models, BatchConfig::default(), metrics.clone()));
    let jobs =
        Jobs::open(&data, registry, metrics, JobsConfig::default(), crate::remote::Hub::new(Default::default()), None)
            .unwrap();
    let record = wait_final(&jobs, id);
    jobs.shutdown(Duration::from_secs(10));
    let lr = (record.state == State::Succeeded).then(|| {
        let dir = prr_engine::artifact::version_dir(&models, &record.result_model, record.result_version);
        let manifest = prr_engine::artifact::read_manifest(&dir).unwrap();
        manifest.provenance.hyperparameters["learning_rate"].as_f64().unwrap()
    });
    (record, lr)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_resumes_with_the_hyperparameters_it_was_stored_with_whatever_todays_defaults() {
    prr_engine::runtime::init().unwrap();
    tokio::task::block_in_place(resumes_with_the_stored_hyperparameters);
}

fn resumes_with_the_stored_hyperparameters() {
    let default_lr = prr_engine::ppo::DEFAULT_LEARNING_RATE;
    let earlier = serde_json::json!({"learning_rate": prr_engine::ppo::CLEANRL_LEARNING_RATE, "weight_lr_scale": 1.0});
    let drop_overrides = |spec: &mut serde_json::Value, stored: bool| {
        for k in ["learning_rate", "weight_lr_scale"] {
            spec["hyperparameters"].as_object_mut().unwrap().remove(k);
        }
        if !stored {
            spec.as_object_mut().unwrap().remove("ppo");
        }
    };
    // Stored with a learning rate that today's defaults do not have (the override gone from
    // the spec, as if the defaults had changed under it): resumes with the stored one.
    let (dir, id) =
        interrupted_job("resume-stored", serde_json::json!({"learning_rate": 7e-4}), |s| drop_overrides(s, true));
    let (job, lr) = reopened(&dir, id);
    assert_eq!((job.state, job.resumes, lr), (State::Succeeded, 1, Some(7e-4)), "{}", job.error);
    std::fs::remove_dir_all(dir).unwrap();
    // Stored by an older prrd (no `ppo`) under the previous release's defaults: found by the
    // checkpoint's digest, resumed with them.
    let (dir, id) = interrupted_job("resume-earlier", earlier, |s| drop_overrides(s, false));
    let (job, lr) = reopened(&dir, id);
    assert_eq!((job.state, job.resumes, lr), (State::Succeeded, 1, Some(2.5e-4)), "{}", job.error);
    assert_ne!(lr, Some(default_lr));
    std::fs::remove_dir_all(dir).unwrap();
    // Stored without them, under hyperparameters that no defaults explain: refused, saying why.
    let (dir, id) =
        interrupted_job("resume-unknown", serde_json::json!({"learning_rate": 7e-4}), |s| drop_overrides(s, false));
    let (job, _) = reopened(&dir, id);
    assert_eq!(job.state, State::Failed);
    assert!(job.error.contains("without its resolved hyperparameters (`ppo`)"), "{}", job.error);
    std::fs::remove_dir_all(dir).unwrap();
    // A corrupt stored form: refused, naming the field and what is wrong.
    let (dir, id) = interrupted_job("resume-corrupt", serde_json::json!({}), |s| {
        s["ppo"].as_object_mut().unwrap().remove("gamma");
    });
    let (job, _) = reopened(&dir, id);
    assert_eq!(job.state, State::Failed);
    assert!(job.error.contains("(`ppo`) lack the field `gamma`"), "{}", job.error);
    std::fs::remove_dir_all(dir).unwrap();
}
