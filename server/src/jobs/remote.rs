//! Jobs on remote environments: what the hub must know of a job ([`JobSpec::remote_envs`]), the
//! batch a phase steps ([`RemoteEnvs`]), and the attached instances in the job's progress.
use std::sync::Arc;
use std::sync::atomic::Ordering;

use prr_engine::ppo::EnvBatch;

use super::progress::JobProgress;
use super::spec::JobSpec;
use super::{Jobs, lock};
use crate::remote::{self, JobEnvs, RemoteEnvs, RemoteTask};

impl JobSpec {
    /// The job's remote tasks and spaces, when its environments are remote.
    pub fn remote_envs(&self) -> Option<JobEnvs> {
        let all: Vec<_> = self.task.iter().chain(&self.tasks).collect();
        let tasks: Vec<RemoteTask> = all
            .iter()
            .filter(|t| t.env.is_remote())
            .map(|t| RemoteTask {
                task: t.name.clone(),
                environment: t.env.params.get("name").cloned().unwrap_or_default(),
            })
            .collect();
        let (observation_size, action_space) = all.first()?.env.spaces().ok()?;
        (!tasks.is_empty()).then_some(JobEnvs { tasks, observation_size, action_space })
    }
}

impl Jobs {
    /// Games may attach to job `id` (when its environment is remote).
    pub(super) fn register_remote(&self, id: u64, spec: &JobSpec) {
        if let Some(envs) = spec.remote_envs() {
            self.hub.register(id, envs);
        }
    }

    /// Why job `id` takes no games, if it exists (for the handshake).
    pub fn remote_refusal(&self, id: u64) -> Option<String> {
        let r = self.get(id)?;
        Some(if !r.state.takes_games() {
            format!("is {}: games attach to a queued or running job", r.state.as_str())
        } else {
            "trains on a built-in environment, not a remote one".to_string()
        })
    }

    /// The batch of games for job `id`'s phase over `tasks`, when the job's environment is remote.
    pub(super) fn remote_batch(&self, id: u64, spec: &JobSpec, tasks: Vec<String>) -> Option<Box<dyn EnvBatch>> {
        let envs = spec.remote_envs()?;
        let me = self.me.clone();
        let status = Box::new(move |attached, waiting| {
            if let Some(jobs) = me.upgrade() {
                jobs.set_remote_status(id, attached, waiting);
            }
        });
        let me = self.me.clone();
        let stop = lock(&self.inner).jobs.get(&id).map(|e| e.stop.clone()).unwrap_or_default();
        let stopping = Box::new(move || {
            stop.load(Ordering::SeqCst) || me.upgrade().is_none_or(|jobs| jobs.shutting_down.load(Ordering::SeqCst))
        });
        let spaces = (envs.observation_size, envs.action_space);
        Some(Box::new(RemoteEnvs::new(self.hub.clone(), (id, tasks), spaces, status, stopping)))
    }

    /// Records the instances attached to job `id` and whether it waits for games, and tells
    /// the watchers when that changed.
    fn set_remote_status(&self, id: u64, attached: u32, waiting: bool) {
        let mut inner = lock(&self.inner);
        let Some(entry) = inner.jobs.get_mut(&id) else { return };
        let p = entry.record.progress.get_or_insert_with(JobProgress::default);
        if (p.attached_instances, p.waiting_for_environment) != (attached, waiting) {
            (p.attached_instances, p.waiting_for_environment) = (attached, waiting);
            entry.watch.send_replace(entry.record.clone());
        }
    }

    /// Job `id` ended: its games are told why (`Err`: the daemon stops; they attach again later).
    /// Called with the jobs' lock held (a queued job's cancel): its record was cleared of games
    /// where it changed state ([`no_games`]).
    pub(super) fn close_remote(&self, id: u64, ending: remote::Result<String>) {
        self.hub.unregister(id, ending);
    }

    /// The hub of remote environments.
    pub fn hub(&self) -> &Arc<remote::Hub> {
        &self.hub
    }
}

/// A record with no games attached and none awaited (a job that ended, or one just loaded at a
/// start, before any game attached again).
pub(super) fn no_games(record: &mut super::store::JobRecord) {
    if let Some(p) = &mut record.progress {
        (p.attached_instances, p.waiting_for_environment) = (0, false);
    }
}
