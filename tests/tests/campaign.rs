//! The `kill -9` campaign: a real `prrd serve` runs TRANSFER_RESIDUAL and ACQUIRE jobs and is
//! killed at random moments (while a job trains, while a model version is being saved, right
//! after a submission), then restarted, again and again. After every kill and every start: no
//! half-written version (every version folder loads), no leftover save of a dead writer after
//! start, no lost job record, every FAILED job says why, every HELD job says why, every
//! SUCCEEDED job's version is on disk and served, and no version is written that no job claims
//! or that a job wrote twice. At the end held jobs are resumed, as an operator would, and every
//! job has ended. The suite runs 5 kills; `scripts/kill-campaign.sh` runs 20 (the ignored test)
//! and prints the figures. Then the crash loops: ten kills during one transfer hold it or let it
//! succeed, never fail it; a job that checkpoints between kills is never held.
use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use prr_client::AuthedChannel;
use prr_engine::artifact;
use prr_proto::v1 as pb;
use prr_proto::v1::training_client::TrainingClient;
use prr_tests::{SHIPPED, root_with_test_model};
use rand::{Rng as _, SeedableRng as _};
use rand_chacha::ChaCha8Rng;

use crate::process::Prrd;

/// The models the campaign starts with: the test model, version 1.
const INITIAL_VERSIONS: usize = 1;

/// What the campaign counted.
#[derive(Debug, Default)]
struct Figures {
    kills: usize,
    /// Kills with a save of the killed daemon in progress (its `.tmp-*` folder left behind).
    kills_mid_save: usize,
    /// Starts at which a job resumed from its checkpoint.
    resumes: u32,
    /// Jobs RUNNING at a kill that were found SUCCEEDED at the next start (saved just before).
    finished_across_a_kill: usize,
    /// Failed jobs and why.
    failed: BTreeMap<String, String>,
    /// Jobs found HELD at the end (then resumed), and why.
    held: BTreeMap<String, String>,
    succeeded: usize,
    versions_written: usize,
    /// Everything that must not happen (each once); must stay empty.
    losses: BTreeSet<String>,
}

/// A small PPO: 4 environments, 32 steps, one 16-wide layer.
fn tiny() -> prost_types::Struct {
    let n = |x: f64| prost_types::Value { kind: Some(prost_types::value::Kind::NumberValue(x)) };
    let hidden = prost_types::ListValue { values: vec![n(16.0)] };
    let fields = [
        ("num_envs", n(4.0)),
        ("num_steps", n(32.0)),
        ("epochs", n(2.0)),
        ("minibatches", n(2.0)),
        ("hidden", prost_types::Value { kind: Some(prost_types::value::Kind::ListValue(hidden)) }),
    ];
    prost_types::Struct { fields: fields.into_iter().map(|(k, v)| (k.to_string(), v)).collect() }
}

fn key_env(keys: u32) -> Option<pb::Environment> {
    Some(pb::Environment { id: "fetch-the-key".into(), params: [("keys".to_string(), keys.to_string())].into() })
}

/// Job `n` of the campaign: residual transfers to new tasks on the test model, and every third
/// an acquisition of a new model.
fn job(n: usize, rng: &mut ChaCha8Rng) -> pb::SubmitJobRequest {
    if n % 3 == 2 {
        let task = |name: &str, keys| pb::TaskSpec { name: name.into(), environment: key_env(keys) };
        let mask = |level, tasks: &[&str], episodes| pb::MaskSpec {
            level,
            tasks: tasks.iter().map(|s| s.to_string()).collect(),
            episodes,
        };
        return pb::SubmitJobRequest {
            kind: pb::JobKind::Acquire as i32,
            model: format!("acquired-{n}"),
            tasks: vec![task("key1", 1), task("key2", 2)],
            masks: vec![mask(0, &["key1", "key2"], 60), mask(1, &["key1"], 40), mask(1, &["key2"], 40)],
            seed: rng.random_range(0..1000),
            hyperparameters: Some(tiny()),
            ..Default::default()
        };
    }
    pb::SubmitJobRequest {
        kind: pb::JobKind::TransferResidual as i32,
        base_model: SHIPPED.into(),
        environment: key_env(rng.random_range(2..=3)),
        task: format!("task{n}"),
        episodes: rng.random_range(150..=300),
        seed: rng.random_range(0..1000),
        hyperparameters: Some(tiny()),
        ..Default::default()
    }
}

fn state(j: &pb::Job) -> pb::JobState {
    pb::JobState::try_from(j.state).unwrap_or(pb::JobState::Unspecified)
}

fn ended(j: &pb::Job) -> bool {
    matches!(state(j), pb::JobState::Succeeded | pb::JobState::Failed | pb::JobState::Cancelled)
}

/// Every `.tmp-*` folder under the models root, with the pid in its name.
fn tmp_folders(root: &Path) -> Vec<(PathBuf, Option<u32>)> {
    let mut out = Vec::new();
    for model in std::fs::read_dir(root).into_iter().flatten().flatten() {
        for e in std::fs::read_dir(model.path()).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(rest) = name.strip_prefix(artifact::TMP_PREFIX) {
                out.push((e.path(), rest.split('-').nth(1).and_then(|p| p.parse().ok())));
            }
        }
    }
    out
}

/// Every version folder under the models root: (model, version).
fn version_folders(root: &Path) -> Vec<(String, u32)> {
    let mut out = Vec::new();
    for model in std::fs::read_dir(root).into_iter().flatten().flatten() {
        let name = model.file_name().to_string_lossy().into_owned();
        for v in artifact::versions(root, &name).unwrap_or_default() {
            out.push((name.clone(), v));
        }
    }
    out.sort();
    out
}

/// The running daemon of one round and its clients.
struct Round {
    prrd: Prrd,
    training: TrainingClient<AuthedChannel>,
    models: pb::models_client::ModelsClient<AuthedChannel>,
}

/// The campaign's state across rounds.
struct Campaign {
    root: tempfile::TempDir,
    data: tempfile::TempDir,
    rng: ChaCha8Rng,
    submitted: Vec<String>,
    /// Job states seen last before the kill, by id.
    before_kill: BTreeMap<String, pb::JobState>,
    figures: Figures,
}

impl Campaign {
    fn new(seed: u64) -> Campaign {
        Campaign {
            root: root_with_test_model(),
            data: tempfile::tempdir().expect("a temporary folder"),
            rng: ChaCha8Rng::seed_from_u64(seed),
            submitted: Vec::new(),
            before_kill: BTreeMap::new(),
            figures: Figures::default(),
        }
    }

    fn loss(&mut self, what: String) {
        eprintln!("LOSS: {what}");
        self.figures.losses.insert(what);
    }

    async fn start(&mut self) -> Round {
        // Frequent checkpoints, so that kills land between them; restarts allowed in a row
        // before a job counts as poison: enough to see resumes, few enough to see it work.
        let env = [("PRRD_JOB_CHECKPOINT_SECS", "0.2"), ("PRRD_JOB_MAX_RESTARTS", "4")];
        let mut prrd = Prrd::start_with(self.root.path(), self.data.path(), &env);
        let addr = prrd.wait_for("prrd serving", "listen");
        let file = self.data.path().join(prr_server::api::auth::ADMIN_TOKEN_FILE);
        let token = prr_client::BearerToken::from_file(&file).expect("the admin token");
        let channel = prr_client::connect(&addr).await.expect("prrd answers");
        let authed = tonic::service::interceptor::InterceptedService::new(channel, token);
        Round {
            prrd,
            training: TrainingClient::new(authed.clone()),
            models: pb::models_client::ModelsClient::new(authed),
        }
    }

    async fn jobs(r: &mut Round) -> Vec<pb::Job> {
        r.training.list_jobs(pb::ListJobsRequest::default()).await.expect("ListJobs answers").into_inner().jobs
    }

    /// Every version folder loads; after a start, no save of a dead writer is left.
    fn check_folders(&mut self, live_pid: Option<u32>) {
        for (name, v) in version_folders(self.root.path()) {
            if let Err(e) = artifact::load(&artifact::version_dir(self.root.path(), &name, v)) {
                self.loss(format!("{name} version {v} does not load: {e}"));
            }
        }
        if let Some(pid) = live_pid {
            for (path, owner) in tmp_folders(self.root.path()) {
                if owner != Some(pid) {
                    self.loss(format!("{} was left after the start", path.display()));
                }
            }
        }
    }

    /// After a start: the checks of the module docs, and the figures.
    async fn check_after_start(&mut self, r: &mut Round) {
        self.check_folders(Some(r.prrd.pid()));
        let jobs = Campaign::jobs(r).await;
        for id in self.submitted.clone() {
            let Some(j) = jobs.iter().find(|j| j.id == id) else {
                self.loss(format!("job {id} is not listed"));
                continue;
            };
            let before = self.before_kill.get(&id).copied();
            if before == Some(pb::JobState::Running) && state(j) == pb::JobState::Succeeded {
                self.figures.finished_across_a_kill += 1;
            }
            // A job that was running resumes (queued or running again), had finished, or failed.
            let after = state(j);
            if before == Some(pb::JobState::Running) && after == pb::JobState::Cancelled {
                self.loss(format!("job {id} was running at the kill and is now {after:?}"));
            }
            if state(j) == pb::JobState::Failed && j.error.is_empty() {
                self.loss(format!("job {id} FAILED without a reason"));
            }
            if state(j) == pb::JobState::Held && j.held_reason.is_empty() {
                self.loss(format!("job {id} HELD without a reason"));
            }
            if state(j) == pb::JobState::Succeeded {
                self.check_served(r, j).await;
            }
        }
    }

    /// A SUCCEEDED job's version loads and is served with its task.
    async fn check_served(&mut self, r: &mut Round, j: &pb::Job) {
        let ask = pb::GetModelRequest { name: j.result_model.clone(), version: j.result_version };
        match r.models.get_model(ask).await {
            Ok(m) => {
                let m = m.into_inner();
                let spec = j.spec.clone().unwrap_or_default();
                let tasks: Vec<String> = if spec.task.is_empty() {
                    spec.tasks.iter().map(|t| t.name.clone()).collect()
                } else {
                    vec![spec.task.clone()]
                };
                for t in tasks {
                    if !m.tasks.iter().any(|mt| mt.name == t) {
                        self.loss(format!("job {}: task {t} is not in the served version {}", j.id, j.result_version));
                    }
                }
            }
            Err(s) => self
                .loss(format!("job {}'s version {} {} is not served: {s:?}", j.id, j.result_model, j.result_version)),
        }
    }

    /// Submits a job when fewer than three are open (and `budget` jobs are not reached).
    async fn maybe_submit(&mut self, r: &mut Round, budget: usize) -> bool {
        let open = Campaign::jobs(r).await.iter().filter(|j| !ended(j)).count();
        if open >= 3 || self.submitted.len() >= budget {
            return false;
        }
        let n = self.submitted.len();
        let req = job(n, &mut self.rng);
        let id = r.training.submit_job(req).await.expect("the job is accepted").into_inner().id;
        self.submitted.push(id);
        true
    }

    /// Waits for the moment to kill, by one of three plans; returns when to kill.
    async fn wait_for_moment(&mut self, r: &mut Round, just_submitted: bool) {
        let plan = self.rng.random_range(0..10);
        if plan < 2 && just_submitted {
            // Right after a submission: its store writes are under way.
            tokio::time::sleep(Duration::from_millis(self.rng.random_range(0..30))).await;
        } else if plan < 6 {
            // While a model version is being saved, if one is within 6 s: poll every 100 µs.
            let (root, pid) = (self.root.path().to_path_buf(), r.prrd.pid());
            tokio::task::block_in_place(|| {
                let until = Instant::now() + Duration::from_secs(6);
                while Instant::now() < until && !tmp_folders(&root).iter().any(|(_, p)| *p == Some(pid)) {
                    std::thread::sleep(Duration::from_micros(100));
                }
            });
        } else {
            // Anywhere in a job's run.
            tokio::time::sleep(Duration::from_millis(self.rng.random_range(100..2500))).await;
        }
    }

    /// One round: start, check, maybe submit, wait for a moment, `kill -9`, check the folders.
    async fn round(&mut self, budget: usize) {
        let mut r = self.start().await;
        self.check_after_start(&mut r).await;
        let submitted = self.maybe_submit(&mut r, budget).await;
        self.before_kill = Campaign::jobs(&mut r).await.iter().map(|j| (j.id.clone(), state(j))).collect();
        self.wait_for_moment(&mut r, submitted).await;
        let pid = r.prrd.pid();
        r.prrd.kill_9();
        r.prrd.wait_exit(Duration::from_secs(10));
        self.figures.kills += 1;
        if tmp_folders(self.root.path()).iter().any(|(_, p)| *p == Some(pid)) {
            self.figures.kills_mid_save += 1;
        }
        self.check_folders(None);
    }

    /// The last start: no more kills; every job ends, and the final figures.
    async fn finish(&mut self) {
        let mut r = self.start().await;
        self.check_after_start(&mut r).await;
        self.before_kill.clear();
        let until = Instant::now() + Duration::from_secs(300);
        let jobs = loop {
            let jobs = Campaign::jobs(&mut r).await;
            for j in jobs.iter().filter(|j| state(j) == pb::JobState::Held) {
                self.figures.held.insert(j.id.clone(), j.held_reason.clone());
                r.training.resume_job(pb::ResumeJobRequest { id: j.id.clone() }).await.expect("ResumeJob");
            }
            if jobs.iter().all(ended) || Instant::now() > until {
                break jobs;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        self.check_after_start(&mut r).await;
        for j in &jobs {
            self.figures.resumes += j.resumes;
            match state(j) {
                pb::JobState::Succeeded => self.figures.succeeded += 1,
                pb::JobState::Failed => drop(self.figures.failed.insert(j.id.clone(), j.error.clone())),
                s if !ended(j) => self.loss(format!("job {} never ended: {s:?}", j.id)),
                _ => {}
            }
        }
        self.check_claims(&jobs);
        r.prrd.signal("TERM");
        assert_eq!(r.prrd.wait_exit(Duration::from_secs(30)), 0, "prrd exits 0 on SIGTERM");
    }

    /// Every version beyond the initial ones was written by exactly one SUCCEEDED job, which
    /// names it; no job wrote two.
    fn check_claims(&mut self, jobs: &[pb::Job]) {
        let folders = version_folders(self.root.path());
        self.figures.versions_written = folders.len() - INITIAL_VERSIONS;
        let mut claimed = HashSet::new();
        for j in jobs.iter().filter(|j| state(j) == pb::JobState::Succeeded) {
            if !claimed.insert((j.result_model.clone(), j.result_version)) {
                self.loss(format!("two jobs claim {} version {}", j.result_model, j.result_version));
            }
        }
        for (name, v) in folders {
            let notes = artifact::read_manifest(&artifact::version_dir(self.root.path(), &name, v))
                .map(|m| m.provenance.notes)
                .unwrap_or_default();
            let by_job = notes.starts_with("prrd job ");
            if by_job && !claimed.contains(&(name.clone(), v)) {
                self.loss(format!("{name} version {v} ({notes}) is claimed by no SUCCEEDED job"));
            }
        }
    }
}

/// Runs a campaign of `kills` kills and prints its figures; asserts that nothing was lost.
async fn campaign(kills: usize, seed: u64) {
    let started = Instant::now();
    let mut c = Campaign::new(seed);
    // About one new job every other round, at least three.
    let budget = (kills / 2).max(3);
    for _ in 0..kills {
        c.round(budget).await;
    }
    c.finish().await;
    let f = &c.figures;
    println!(
        "kill -9 campaign (seed {seed}, {:.0?}): {} kills ({} mid-save), {} jobs: {} succeeded, {} failed, \
         {} held and resumed; {} resumes from a checkpoint, {} jobs found finished after a kill, \
         {} versions written, {} losses",
        started.elapsed(),
        f.kills,
        f.kills_mid_save,
        c.submitted.len(),
        f.succeeded,
        f.failed.len(),
        f.held.len(),
        f.resumes,
        f.finished_across_a_kill,
        f.versions_written,
        f.losses.len()
    );
    for (id, why) in &f.failed {
        println!("  job {id} failed: {why}");
    }
    for (id, why) in &f.held {
        println!("  job {id} was held: {why}");
    }
    assert!(f.losses.is_empty(), "losses:\n{}", f.losses.iter().cloned().collect::<Vec<_>>().join("\n"));
    assert_eq!(f.succeeded + f.failed.len(), c.submitted.len(), "every job succeeded or failed (none was cancelled)");
    assert!(f.succeeded > 0 && f.versions_written > 0, "the campaign wrote no model: it tested nothing");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_at_random_moments_loses_nothing() {
    campaign(5, 1).await;
}

/// `scripts/kill-campaign.sh`: 20 kills (`PRR_KILLS`, `PRR_KILL_SEED` change it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a 20-kill campaign of a few minutes: scripts/kill-campaign.sh"]
async fn kill_9_campaign_of_20_kills() {
    let number = |name: &str, default: u64| std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default);
    campaign(number("PRR_KILLS", 20) as usize, number("PRR_KILL_SEED", 20)).await;
}

/// The bug the campaign found: a new model's first save (ACQUIRE), cut short by a kill, left
/// its `.tmp-*` folder for good, since only folders holding a version were cleaned at start.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_interrupted_first_save_of_a_new_model_is_removed_at_start() {
    let root = root_with_test_model();
    let data = tempfile::tempdir().unwrap();
    let dead = root.path().join("acquired").join(format!("{}1-4194303-1", artifact::TMP_PREFIX));
    std::fs::create_dir_all(&dead).unwrap();
    std::fs::write(dead.join("prr.json"), "{").unwrap();
    let mut prrd = Prrd::start(root.path(), data.path());
    prrd.wait_for("prrd serving", "listen");
    assert!(!dead.exists(), "{} is still there", dead.display());
}

/// A daemon of the crash-loop tests, and its Training client.
struct Daemon {
    prrd: Prrd,
    training: TrainingClient<AuthedChannel>,
    addr: String,
}

impl Daemon {
    async fn start(root: &Path, data: &Path, env: &[(&str, &str)]) -> Daemon {
        let mut prrd = Prrd::start_with(root, data, env);
        let addr = prrd.wait_for("prrd serving", "listen");
        let file = data.join(prr_server::api::auth::ADMIN_TOKEN_FILE);
        let token = prr_client::BearerToken::from_file(&file).expect("the admin token");
        let channel = prr_client::connect(&addr).await.expect("prrd answers");
        let training = TrainingClient::new(tonic::service::interceptor::InterceptedService::new(channel, token));
        Daemon { prrd, training, addr }
    }

    async fn job(&mut self, id: &str) -> pb::Job {
        self.training.get_job(pb::GetJobRequest { id: id.into() }).await.expect("GetJob").into_inner()
    }

    /// Waits (at most `secs`) until job `id` satisfies `done`.
    async fn wait(&mut self, id: &str, secs: u64, done: impl Fn(&pb::Job) -> bool) -> pb::Job {
        let until = Instant::now() + Duration::from_secs(secs);
        loop {
            let j = self.job(id).await;
            if done(&j) {
                return j;
            }
            assert!(Instant::now() < until, "job {id} never got there: {j:?}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    fn kill_9(mut self) {
        self.prrd.kill_9();
        self.prrd.wait_exit(Duration::from_secs(10));
    }
}

/// What the job store says of job `id`: its state, its runs in a row without progress, and
/// when its checkpoint was taken (ms since the epoch), if it has one. Read beside the daemon.
fn stored(data: &Path, id: &str) -> (String, u32, Option<i64>) {
    let db = rusqlite::Connection::open(data.join(prr_server::jobs::STORE_FILE)).expect("the job store opens");
    db.busy_timeout(Duration::from_secs(5)).unwrap();
    let id: i64 = id.parse().unwrap();
    let (state, restarts) = db
        .query_row("SELECT state, restarts FROM jobs WHERE id = ?1", [id], |r| Ok((r.get(0)?, r.get(1)?)))
        .expect("the job is stored");
    let at = db.query_row("SELECT at_ms FROM checkpoints WHERE job_id = ?1", [id], |r| r.get(0)).ok();
    (state, restarts, at)
}

fn now_ms() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as i64
}

/// A residual transfer of the test model to a new task, of `episodes` episodes.
fn transfer(episodes: u64, seed: u64) -> pb::SubmitJobRequest {
    pb::SubmitJobRequest {
        kind: pb::JobKind::TransferResidual as i32,
        base_model: SHIPPED.into(),
        environment: key_env(3),
        task: "key3".into(),
        episodes,
        seed,
        hyperparameters: Some(tiny()),
        ..Default::default()
    }
}

/// `prrctl --addr ADDR --token-file FILE ARGS...`, in process; its exit code and output.
async fn prrctl(addr: &str, data: &Path, args: &[&str]) -> (i32, String) {
    use clap::Parser as _;
    let token_file = data.join(prr_server::api::auth::ADMIN_TOKEN_FILE).display().to_string();
    let mut argv = vec!["prrctl", "--addr", addr, "--token-file", token_file.as_str()];
    argv.extend_from_slice(args);
    let cli = prrctl::Cli::try_parse_from(argv).expect("valid prrctl arguments");
    let mut out = Vec::new();
    let code = prrctl::run(cli, &mut out).await.expect("prrctl succeeds");
    (code, String::from_utf8(out).expect("utf-8 output"))
}

/// Ten `kill -9`s of a real daemon at random moments 0.5-6 s apart while a transfer trains
/// (checkpoints every 3 s, the default `--job-max-restarts` and backoff): the job is never
/// FAILED; it ends HELD with its checkpoint, or SUCCEEDED; once resumed by `prrctl jobs resume`
/// a held job succeeds, and exactly one new version is written.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ten_kills_during_a_transfer_hold_it_or_let_it_succeed_and_never_fail_it() {
    let seed = std::env::var("PRR_KILL_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(10);
    println!("crash-loop campaign: seed {seed} (PRR_KILL_SEED)");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (root, data) = (root_with_test_model(), tempfile::tempdir().unwrap());
    let env = [("PRRD_JOB_CHECKPOINT_SECS", "3")];
    let mut d = Daemon::start(root.path(), data.path(), &env).await;
    let id = d.training.submit_job(transfer(TEN_KILLS_EPISODES, seed)).await.expect("SubmitJob").into_inner().id;
    // Kills during the transfer: once it trains and has its first checkpoint.
    let until = Instant::now() + Duration::from_secs(60);
    while stored(data.path(), &id).2.is_none() {
        assert!(Instant::now() < until, "no checkpoint in a minute");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut seen = Vec::new();
    for _ in 0..10 {
        let pause = Duration::from_millis(rng.random_range(500..=6000));
        tokio::time::sleep(pause).await;
        d.kill_9();
        let (state, restarts, checkpoint) = stored(data.path(), &id);
        seen.push(format!("{:.1}s: {state} ({restarts} without progress)", pause.as_secs_f64()));
        assert_ne!(state, "failed", "after the kills {seen:?}");
        assert!(state == "succeeded" || checkpoint.is_some(), "the checkpoint is gone: {seen:?}");
        d = Daemon::start(root.path(), data.path(), &env).await;
    }
    let settled = |j: &pb::Job| matches!(state(j), pb::JobState::Held | pb::JobState::Succeeded) || ended(j);
    let j = d.wait(&id, 90, settled).await;
    println!("after 10 kills: {:?} {}; kills {seen:?}", state(&j), j.held_reason);
    assert_ne!(state(&j), pb::JobState::Failed, "{j:?}");
    if state(&j) == pb::JobState::Held {
        assert!(j.held_reason.contains("--job-max-restarts 2"), "{}", j.held_reason);
        assert!(stored(data.path(), &id).2.is_some(), "a held job keeps its checkpoint");
        let (code, out) = prrctl(&d.addr, data.path(), &["jobs", "resume", &id]).await;
        assert_eq!((code, out.trim()), (0, format!("job {id}: queued").as_str()));
    }
    let j = d.wait(&id, 90, ended).await;
    assert_eq!(state(&j), pb::JobState::Succeeded, "{j:?}");
    assert_eq!((j.result_model.as_str(), j.result_version), (SHIPPED, 2), "{j:?}");
    assert_eq!(artifact::versions(root.path(), SHIPPED).unwrap(), vec![1, 2], "exactly one new version");
}

/// The transfer's budget: longer than ten kills' worth of training.
const TEN_KILLS_EPISODES: u64 = 3000;

/// `--job-max-restarts 1`, the strictest: a job that checkpointed between every two kills is
/// never held (the checkpoint is progress), and one killed before its first checkpoint is.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_that_checkpoints_between_kills_is_never_held() {
    let (root, data) = (root_with_test_model(), tempfile::tempdir().unwrap());
    let env = [("PRRD_JOB_CHECKPOINT_SECS", "0.2"), ("PRRD_JOB_MAX_RESTARTS", "1")];
    let mut d = Daemon::start(root.path(), data.path(), &env).await;
    let id = d.training.submit_job(transfer(100_000, 1)).await.expect("SubmitJob").into_inner().id;
    for kill in 0..4 {
        let started = now_ms();
        let until = Instant::now() + Duration::from_secs(60);
        // A checkpoint of this run (after its start), so its count of runs without progress is 0.
        while !matches!(stored(data.path(), &id), (_, 0, Some(at)) if at > started) {
            assert!(Instant::now() < until, "kill {kill}: no checkpoint in a minute");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        d.kill_9();
        d = Daemon::start(root.path(), data.path(), &env).await;
        let j = d.job(&id).await;
        assert!(matches!(state(&j), pb::JobState::Queued | pb::JobState::Running), "kill {kill}: {j:?}");
    }
    // Killed again as soon as it runs, before this run's first checkpoint: held.
    let until = Instant::now() + Duration::from_secs(30);
    while !matches!(stored(data.path(), &id), (s, 1, _) if s == "running") {
        assert!(Instant::now() < until, "the job never ran again");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    d.kill_9();
    let mut d = Daemon::start(root.path(), data.path(), &env).await;
    let j = d.job(&id).await;
    assert_eq!(state(&j), pb::JobState::Held, "{j:?}");
    assert!(j.held_reason.contains("--job-max-restarts 1") && j.held_reason.contains("resume"), "{}", j.held_reason);
    let cancelled = d.training.cancel_job(pb::CancelJobRequest { id: id.clone() }).await.unwrap().into_inner();
    assert_eq!(state(&cancelled), pb::JobState::Cancelled);
    assert!(stored(data.path(), &id).2.is_some(), "a cancelled job keeps its checkpoint");
}
