//! The pool with a job that panics (injected here: [`maybe_panic`] runs only in unit tests).
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use prr_engine::algo::TransferKind;
use prr_engine::env::EnvSpec;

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
    let jobs = Jobs::open(&data, registry, metrics, JobsConfig::default()).unwrap();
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
