//! The daemon's jobs run the engine's algorithms and nothing else: an ACQUIRE job writes, bit for
//! bit, the model `prrd experiment` acquires with the same phases, hyperparameters and seed, and a
//! TRANSFER_RESIDUAL job the stack of `TransferKind::Residual.run` with the same seed.
use std::path::Path;
use std::time::{Duration, Instant};

use prr_engine::algo::TransferKind;
use prr_engine::artifact::{self, Model};
use prr_engine::ppo::{Budget, Hooks};
use prr_engine::runner;
use prr_engine::stack::Stack;
use prr_proto::v1 as pb;
use prr_proto::v1::training_client::TrainingClient;
use prr_server::commands::experiment::{self, ExperimentArgs};
use prr_tests::{SHIPPED, TestDaemon, root_with_test_model};

/// The small PPO configuration of the jobs tests, as JSON (for `prrd experiment --ppo`).
fn tiny() -> serde_json::Map<String, serde_json::Value> {
    let v = serde_json::json!({ "num_envs": 4, "num_steps": 32, "epochs": 2, "minibatches": 2, "hidden": [16] });
    v.as_object().cloned().expect("an object")
}

/// `prrd experiment`'s budget scale, and the acquisition budgets it gives (3000, 1500, 4000 times
/// the scale).
const SCALE: f64 = 0.01;
const BUDGETS: [u64; 3] = [30, 15, 40];

/// Every parameter of every module, and every task's weight vector, as bits; with the module ids,
/// masks and task names.
type Bits = (Vec<(String, Vec<String>, Vec<u32>)>, Vec<(String, Vec<u32>)>);

fn bits(stack: &Stack) -> Bits {
    let modules = stack
        .modules
        .iter()
        .map(|m| {
            let params = m.mlp.layers.iter().flat_map(|l| l.weight.iter().chain(&l.bias)).map(|x| x.to_bits());
            (m.id.clone(), m.mask.clone(), params.collect())
        })
        .collect();
    let tasks = stack.tasks.iter().map(|t| (t.name.clone(), t.weights.iter().map(|w| w.to_bits()).collect())).collect();
    (modules, tasks)
}

fn load(root: &Path, name: &str, version: u32) -> Stack {
    artifact::load(&artifact::version_dir(root, name, version)).expect("the version loads").stack
}

/// Submits `r` and waits (at most two minutes) until the job succeeds; returns its model.
async fn run_job(d: &TestDaemon, r: pb::SubmitJobRequest) -> (String, u32) {
    let mut t = TrainingClient::new(d.admin_channel());
    let id = t.submit_job(r).await.expect("SubmitJob").into_inner().id;
    let until = Instant::now() + Duration::from_secs(120);
    loop {
        let j = t.get_job(pb::GetJobRequest { id: id.clone() }).await.expect("GetJob").into_inner();
        match pb::JobState::try_from(j.state) {
            Ok(pb::JobState::Succeeded) => return (j.result_model, j.result_version),
            Ok(pb::JobState::Failed | pb::JobState::Cancelled) => panic!("job {id} did not succeed: {j:?}"),
            _ => assert!(Instant::now() < until, "job {id} never ended: {j:?}"),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_acquire_job_and_prrd_experiment_with_the_same_seed_write_the_same_model() {
    // `prrd experiment fetch-the-key --seeds 2 --scale 0.01 --ppo TINY --methods none
    // --save-model DIR --save-seed 1`: the acquisition alone, seed 1's stack saved.
    let experiment_root = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    let args = ExperimentArgs {
        name: "fetch-the-key".into(),
        seeds: 2,
        scale: SCALE,
        out: Some(out.path().to_path_buf()),
        save_model: Some(experiment_root.path().to_path_buf()),
        save_seed: 1,
        model_version: 1,
        workers: Some(1),
        ppo: Some(serde_json::Value::Object(tiny()).to_string()),
        mlsh: None,
        layout: "grid".into(),
        params: vec![],
        acquisition_params: vec![],
        eval_episodes: None,
        methods: "none".into(),
    };
    let code = tokio::task::spawn_blocking(move || experiment::run(args)).await.unwrap().expect("the experiment runs");
    assert_eq!(code, 0);
    let p = runner::Protocol::paper(1, SCALE).unwrap();
    assert_eq!([p.l0_episodes, p.l11_episodes, p.l12_episodes], BUDGETS, "the budgets the job is given");
    let from_experiment = load(experiment_root.path(), SHIPPED, 1);
    // Its provenance gives the command that saved it, with the flags that chose what was saved.
    let manifest = artifact::read_manifest(&artifact::version_dir(experiment_root.path(), SHIPPED, 1)).unwrap();
    let notes = manifest.provenance.notes;
    let command = format!(
        "prrd experiment fetch-the-key --seeds 2 --scale {SCALE} --layout grid --methods none --ppo '{}' --save-seed 1: seed 1,",
        serde_json::Value::Object(tiny())
    );
    assert!(notes.starts_with(&command), "{notes}");

    // The same acquisition as a job: tasks key1 and key2, masks L0 [key1, key2], L1.1 [key1],
    // L1.2 [key2], seed 1.
    let root = root_with_test_model();
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let task = |keys: u32| pb::TaskSpec {
        name: format!("key{keys}"),
        environment: Some(pb::Environment {
            id: "fetch-the-key".into(),
            params: [("keys".to_string(), keys.to_string()), ("layout".to_string(), "grid".to_string())].into(),
        }),
    };
    let mask = |level, tasks: &[&str], episodes| pb::MaskSpec {
        level,
        tasks: tasks.iter().map(|s| s.to_string()).collect(),
        episodes,
    };
    let request = pb::SubmitJobRequest {
        kind: pb::JobKind::Acquire as i32,
        model: "acquired".into(),
        tasks: vec![task(1), task(2)],
        masks: vec![
            mask(0, &["key1", "key2"], BUDGETS[0]),
            mask(1, &["key1"], BUDGETS[1]),
            mask(1, &["key2"], BUDGETS[2]),
        ],
        seed: 1,
        hyperparameters: Some(prr_proto::json::to_struct(&tiny())),
        ..Default::default()
    };
    let (name, version) = run_job(&d, request).await;
    let from_job = load(root.path(), &name, version);
    assert_eq!(from_job.modules.len(), 3);
    assert_eq!(bits(&from_job), bits(&from_experiment), "the job's modules and weight vectors are the experiment's");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_residual_transfer_job_writes_the_engines_transfer() {
    const EPISODES: u64 = 40;
    const SEED: u64 = 9;
    let root = root_with_test_model();
    let base = load(root.path(), SHIPPED, 1);
    let d = TestDaemon::start(root.path(), |_| {}).await;
    let request = pb::SubmitJobRequest {
        kind: pb::JobKind::TransferResidual as i32,
        base_model: SHIPPED.into(),
        base_version: 1,
        environment: Some(pb::Environment {
            id: "fetch-the-key".into(),
            params: [("keys".to_string(), "3".to_string())].into(),
        }),
        task: "key3".into(),
        episodes: EPISODES,
        seed: SEED,
        hyperparameters: Some(prr_proto::json::to_struct(&tiny())),
        ..Default::default()
    };
    let (name, version) = run_job(&d, request).await;
    assert_eq!((name.as_str(), version), (SHIPPED, 2));
    let from_job = load(root.path(), SHIPPED, 2);

    // The engine alone, saved and loaded the same way.
    let cfg = prr_server::jobs::hyperparameters::ppo_config(&tiny(), None).unwrap();
    let (stack, _) = tokio::task::spawn_blocking(move || {
        let task = runner::key_task(3, prr_engine::env::fetch_the_key::Layout::Row);
        TransferKind::Residual.run(&base, &task, Budget::Episodes(EPISODES), SEED, &cfg, Hooks::default())
    })
    .await
    .unwrap()
    .expect("the engine's transfer runs");
    let engine_root = tempfile::tempdir().unwrap();
    let model = Model { name: SHIPPED.into(), version: 2, stack, provenance: Default::default() };
    artifact::save(&model, engine_root.path()).unwrap();
    let from_engine = load(engine_root.path(), SHIPPED, 2);
    assert_eq!(from_job.modules.len(), 4, "three base modules and the residual");
    assert_eq!(bits(&from_job), bits(&from_engine), "the job's stack is the engine's transfer");
}
