//! What a job thread does with a job: trains it with the engine's algorithms (from its
//! checkpoint, if it has one) and writes and serves its model version.
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use prr_engine::algo::{self, AcquireObserver, AcquireStart, PhaseTraining};
use prr_engine::artifact::{self, Model, Provenance};
use prr_engine::evaluate;
use prr_engine::ppo::{self, Budget, PpoConfig, TaskEnv};
use prr_engine::stack::Stack;

use crate::serving::repository::find_published;

use super::progress::{JobProgress, RunningJob};
use super::recovery::job_note;
use super::spec::{JobSpec, Kind};
use super::store::{Checkpoint, TaskEvaluation, now_ms};
use super::{Jobs, Stop, lock};

/// Publishes of a version tried before its job fails (1, 2, 4, 8 s apart).
const PUBLISH_ATTEMPTS: u32 = 5;

/// What a job's training returns: the stack to write and the final mean return.
type Trained = (Stack, f32);

/// What a finished job reports.
pub(super) struct Finished {
    /// The model version it wrote.
    pub(super) version: u32,
    /// Mean return of the last 100 episodes of its last phase.
    pub(super) final_return: f32,
    /// Greedy and sampled evaluation of its tasks ([`evaluate_tasks`]).
    pub(super) evaluations: Vec<TaskEvaluation>,
}

impl Jobs {
    /// Trains the job (from its checkpoint if it has one), evaluates its tasks and writes its
    /// model version.
    pub(super) fn train(&self, id: u64, spec: &JobSpec, stop: &AtomicBool) -> Result<Finished, Stop> {
        let checkpoint = lock(&self.store).checkpoint(id)?;
        let cfg = match &spec.ppo {
            Some(_) => spec.ppo_config(),
            // Stored without its hyperparameters: its checkpoint says which defaults it had.
            None => {
                let resume = checkpoint.as_ref().and_then(|c| c.ppo.as_deref());
                spec.ppo_config_resuming(resume.map(ppo::Checkpoint::from_bytes).transpose()?.as_ref())
            }
        }
        .map_err(Stop::Failed)?;
        let job = RunningJob { jobs: self, id, budgets: spec.phase_budgets(), stop };
        let (stack, final_return) = match spec.kind {
            Kind::Acquire => self.acquire(&job, spec, &cfg, checkpoint)?,
            Kind::Transfer(kind) => {
                let base = self.base_stack(spec)?;
                let task = spec.task.as_ref().ok_or_else(|| Stop::Failed("the job has no task".into()))?;
                let resume = checkpoint.and_then(|c| c.ppo);
                let budget = Budget::Episodes(spec.episodes);
                let envs = self.remote_batch(id, spec, vec![task.name.clone()]);
                let (s, o) = job
                    .phase(0, None)
                    .run(resume, envs, |hooks| kind.run(&base, task, budget, spec.seed, &cfg, hooks))?;
                self.phase_done(id, &o);
                (s, o.episodes.recent_return())
            }
        };
        // A cancellation that came with the last update wins; a shutdown does not stop a job
        // whose training is done.
        if lock(&self.inner).jobs.get(&id).is_some_and(|e| e.cancel_requested) {
            return Err(Stop::Cancelled);
        }
        let evaluations = evaluate_tasks(id, spec, &stack);
        let version = self.write_model(id, spec, stack, &cfg)?;
        Ok(Finished { version, final_return, evaluations })
    }

    /// Algorithm 2 (the engine's [`algo::acquire`]) from the checkpoint's phase; a checkpoint is
    /// stored at every phase boundary.
    fn acquire(
        &self,
        job: &RunningJob<'_>,
        spec: &JobSpec,
        cfg: &PpoConfig,
        checkpoint: Option<Checkpoint>,
    ) -> Result<Trained, Stop> {
        let (start, resume) = match checkpoint {
            Some(c) => (
                AcquireStart { phase: c.phase as usize, stack: c.stack.unwrap_or_else(Stack::empty), checkpoint: None },
                c.ppo,
            ),
            None => (AcquireStart::default(), None),
        };
        let mut observer = JobAcquisition { job, spec, resume, final_return: 0.0 };
        let (stack, _) = algo::acquire(&spec.phases(), spec.seed, cfg, start, &mut observer)?;
        Ok((stack, observer.final_return))
    }

    /// The stack a transfer starts from: its base model's, or an empty one.
    fn base_stack(&self, spec: &JobSpec) -> Result<Stack, Stop> {
        if spec.base_model.is_empty() {
            return Ok(Stack::empty());
        }
        let dir = artifact::version_dir(&self.models_root, &spec.base_model, spec.base_version);
        Ok(artifact::load(&dir)?.stack)
    }

    /// The last progress report of a phase (see [`JobProgress::finish_phase`]).
    fn phase_done(&self, id: u64, o: &ppo::Outcome) {
        let mut inner = lock(&self.inner);
        if let Some(entry) = inner.jobs.get_mut(&id) {
            entry.record.progress.get_or_insert_with(JobProgress::default).finish_phase(o);
            entry.watch.send_replace(entry.record.clone());
        }
    }

    /// Writes the job's model as the next free version of its model name, atomically, and serves
    /// it. The version is stored with the job first (see the module documentation).
    fn write_model(&self, id: u64, spec: &JobSpec, stack: Stack, cfg: &PpoConfig) -> Result<u32, Stop> {
        let _writing = lock(&self.writing);
        let name = spec.model.clone();
        let latest = artifact::versions(&self.models_root, &name)?.last().copied().unwrap_or(0);
        let version = latest + 1;
        // Other jobs wrote versions since this one's base (concurrent transfers, or a job that
        // named an older base): build on latest instead, or the tasks they added would vanish
        // from latest. Latest may have the job's task already (the same task trained again on
        // an older base): the job's training of it then replaces latest's weight vector for it.
        let newer = match spec.kind.extends_base() && latest > spec.base_version {
            true => Some(artifact::load(&artifact::version_dir(&self.models_root, &name, latest))?.stack),
            false => None,
        };
        let (stack, extended) = match newer {
            Some(newer) => {
                let merged = merge_onto(&newer, &self.base_stack(spec)?, &stack).map_err(|e| {
                    Stop::Failed(format!("cannot merge the job's task into {name} version {latest}: {e}"))
                })?;
                tracing::info!(job = id, model = %name, base = spec.base_version, onto = latest, "merged onto a newer version");
                (merged, latest)
            }
            _ => (stack, spec.base_version),
        };
        self.change(id, Some(&format!("writing {name} version {version}")), |r| {
            r.result_model = name.clone();
            r.result_version = version;
        })?;
        let provenance = self.provenance(id, spec, cfg, extended)?;
        let model = Model { name: name.clone(), version, stack, provenance };
        let version = match &self.repository {
            None => {
                artifact::save(&model, &self.models_root)?;
                version
            }
            Some(repository) => {
                let published = self.publish(repository, &model)?;
                if published != version {
                    self.change(id, Some(&format!("published as {name} version {published}")), |r| {
                        r.result_version = published;
                    })?;
                }
                published
            }
        };
        let status = self.runtime.block_on(self.registry.load(&name, version));
        match status {
            Ok(s) if s.versions.contains(&version) => Ok(version),
            Ok(s) => Err(Stop::Failed(format!(
                "{name} version {version} was written but not served: {}",
                s.failures.iter().map(|f| f.reason.as_str()).collect::<Vec<_>>().join("; ")
            ))),
            Err(e) => Err(Stop::Failed(format!("{name} version {version} was written but not served: {e}"))),
        }
    }

    /// Publishes `model` to `repository`, which picks its number (another writer may have taken
    /// `model.version`), and fetches it into the mirror: saved into the staging folder first, as
    /// the repository publishes a version folder. A publish that fails for the store is tried
    /// again, after a look for the version by its note: the answer lost may have been the one to
    /// the commit, and a job never publishes two versions.
    fn publish(&self, repository: &prr_repository::Repository, model: &Model) -> Result<u32, Stop> {
        let name = &model.name;
        let staged = artifact::version_dir(&self.staging, name, model.version);
        // Left by a crash during an earlier run.
        if staged.exists() {
            std::fs::remove_dir_all(&staged).map_err(|e| Stop::Failed(format!("{}: {e}", staged.display())))?;
        }
        let dir = artifact::save(model, &self.staging)?;
        let note = &model.provenance.notes;
        let mut attempt = 0;
        let published = loop {
            let e = match self.runtime.block_on(repository.publish(name, &dir)) {
                Ok(n) => break n,
                Err(e) => e,
            };
            let lookup = self.runtime.block_on(find_published(repository, name, model.version, note));
            if let Some(n) = lookup {
                break n;
            }
            attempt += 1;
            if !matches!(e, prr_repository::Error::Store { .. }) || attempt >= PUBLISH_ATTEMPTS {
                return Err(Stop::Failed(format!("cannot publish {name} to {}: {e}", repository.location())));
            }
            tracing::warn!(model = %name, attempt, error = %e, "cannot publish; trying again");
            std::thread::sleep(Duration::from_secs(1 << attempt));
        };
        tracing::info!(model = %name, version = published, repository = repository.location(), "published");
        let dest = artifact::version_dir(&self.models_root, name, published);
        match self.runtime.block_on(repository.fetch(name, published, &dest)) {
            // The mirror's poll may have fetched it first.
            Ok(_) | Err(prr_repository::Error::DestinationExists { .. }) => {}
            Err(e) => {
                return Err(Stop::Failed(format!(
                    "{name} version {published} was published but cannot be fetched: {e}"
                )));
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
        Ok(published)
    }

    /// The provenance of the job's version: that of version `extended` of the base model (the
    /// base, or the newer version merged onto) with the job's own added.
    fn provenance(&self, id: u64, spec: &JobSpec, cfg: &PpoConfig, extended: u32) -> anyhow::Result<Provenance> {
        let mut p = Provenance::default();
        if spec.kind.extends_base() {
            let dir = artifact::version_dir(&self.models_root, &spec.base_model, extended);
            p = artifact::read_manifest(&dir).map_err(|e| anyhow::anyhow!("{e}"))?.provenance;
        }
        match spec.kind {
            Kind::Acquire => {
                for t in &spec.tasks {
                    p.environments.insert(t.name.clone(), t.env.clone());
                }
                for (i, m) in spec.masks.iter().enumerate() {
                    p.episodes.insert(format!("mask{i}:L{}:{}", m.level, m.tasks.join("+")), m.episodes);
                }
            }
            Kind::Transfer(_) => {
                if let Some(t) = &spec.task {
                    p.environments.insert(t.name.clone(), t.env.clone());
                    p.episodes.insert(t.name.clone(), spec.episodes);
                }
            }
        }
        p.seeds.push(spec.seed);
        p.hyperparameters = serde_json::to_value(cfg)?;
        p.git_revision = artifact::git_revision();
        p.created_unix = (now_ms() / 1000) as u64;
        p.notes = job_note(id, spec);
        Ok(p)
    }
}

/// `trained` (= `base` + new modules + the new task) rebuilt on `latest` (= `base` + what other
/// jobs added): `latest` with the new modules (renamed to the next free ids of their levels) and
/// the new task. Exact, by PRR's additive structure: a module enters a task's policy only
/// through that task's weight, so the new task gets 0 for the modules it did not know, and every
/// other task 0 for the new modules (what [`Stack::push_module`] gives them). A new task that
/// `latest` has already is replaced by the trained one; every other task of `latest` stays.
fn merge_onto(latest: &Stack, base: &Stack, trained: &Stack) -> Result<Stack, String> {
    let mut merged = latest.clone();
    // Where each of `trained`'s modules sits in `merged`.
    let mut at = Vec::with_capacity(trained.modules.len());
    for (i, m) in trained.modules.iter().enumerate() {
        if i < base.modules.len() {
            at.push(latest.module_index(&m.id).ok_or_else(|| format!("module {} of the base is not in it", m.id))?);
        } else {
            let mut m = m.clone();
            m.id = merged.next_module_id(m.level);
            merged.push_module(m);
            at.push(merged.modules.len() - 1);
        }
    }
    for task in trained.tasks.iter().filter(|t| base.task(&t.name).is_err()) {
        let mut weights = vec![0.0; merged.modules.len()];
        for (w, &k) in task.weights.iter().zip(&at) {
            weights[k] = *w;
        }
        merged.set_task(prr_engine::stack::Task { weights, ..task.clone() });
    }
    merged.validate()?;
    Ok(merged)
}

/// Greedy and sampled evaluation ([`evaluate::evaluate`], seeded with the job's seed) of each
/// task the job trained: the transfer's task, or every task of an acquisition. A task on a
/// remote environment (stepped by games, not by the daemon) is not evaluated.
fn evaluate_tasks(id: u64, spec: &JobSpec, stack: &Stack) -> Vec<TaskEvaluation> {
    let tasks: Vec<&TaskEnv> = spec.task.iter().chain(&spec.tasks).collect();
    tasks
        .into_iter()
        .filter(|t| t.env.id != prr_engine::env::remote::ID)
        .filter_map(|t| match evaluate::evaluate(stack, &t.name, &t.env, spec.seed) {
            Ok(e) => Some(TaskEvaluation {
                task: t.name.clone(),
                greedy: e.greedy,
                sampled: e.sampled,
                episodes: e.episodes,
            }),
            Err(e) => {
                tracing::warn!(job = id, task = %t.name, error = %e, "cannot evaluate the task");
                None
            }
        })
        .collect()
}

/// An acquisition job as Algorithm 2 sees it: each phase runs with the job's reporter, and each
/// finished phase is reported and checkpointed.
struct JobAcquisition<'a> {
    job: &'a RunningJob<'a>,
    spec: &'a JobSpec,
    /// The stored PPO checkpoint of the phase the acquisition resumes in, if it had started.
    resume: Option<Vec<u8>>,
    /// Mean return of the last 100 episodes of the last phase.
    final_return: f32,
}

impl AcquireObserver for JobAcquisition<'_> {
    type Error = Stop;

    fn run_phase(
        &mut self,
        phase: usize,
        stack: &Stack,
        train: PhaseTraining<'_>,
    ) -> Result<(Stack, ppo::Outcome), Stop> {
        // Only the first phase run is the checkpoint's.
        let resume = self.resume.take();
        let tasks = self.spec.masks.get(phase).map(|m| m.tasks.clone()).unwrap_or_default();
        let envs = self.job.jobs.remote_batch(self.job.id, self.spec, tasks);
        self.job.phase(phase, Some(stack)).run(resume, envs, train)
    }

    fn phase_done(&mut self, phase: usize, stack: &Stack, outcome: &ppo::Outcome) -> Result<(), Stop> {
        let (jobs, id) = (self.job.jobs, self.job.id);
        jobs.phase_done(id, outcome);
        self.final_return = outcome.episodes.recent_return();
        let boundary = Checkpoint { phase: phase as u32 + 1, stack: Some(stack.clone()), ppo: None };
        jobs.save_checkpoint(id, &boundary)?;
        Ok(())
    }
}
