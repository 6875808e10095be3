//! The hub: the jobs that wait for games and the games attached to them that no rollout holds
//! right now. A job with a remote environment is registered from its submission (or the daemon's
//! start) to its end; a game attaches to a registered job ([`Hub::attach`]), joins it once its
//! `Reset` came ([`Hub::join`]), and is taken by the job's next rollout ([`Hub::take`]).
use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::Duration;

use prr_engine::space::ActionSpace;

use super::session::Connection;
use super::{AttachRequest, Attached, Error, PROTOCOL_VERSIONS, RemoteConfig, Result, Target, ToGame};

/// A task of a job fed by a remote environment.
#[derive(Clone, Debug, PartialEq)]
pub struct RemoteTask {
    /// The task's name.
    pub task: String,
    /// The remote environment's name (`remote:NAME`).
    pub environment: String,
}

/// What games of a job must match.
#[derive(Clone, Debug, PartialEq)]
pub struct JobEnvs {
    /// The job's remote tasks.
    pub tasks: Vec<RemoteTask>,
    /// Its observation size.
    pub observation_size: usize,
    /// Its action space.
    pub action_space: ActionSpace,
}

struct Registered {
    envs: JobEnvs,
    /// Instances of every game attached (idle or in a rollout).
    reserved: u32,
    /// Games attached that no rollout holds.
    idle: Vec<Connection>,
}

#[derive(Default)]
struct Inner {
    jobs: BTreeMap<u64, Registered>,
    next_connection: u64,
}

/// The remote environments of the daemon's jobs.
pub struct Hub {
    config: RemoteConfig,
    inner: Mutex<Inner>,
    joined: Condvar,
}

/// A game that passed the handshake, before its `Reset`: it holds its instances against the
/// job's limit until it is dropped.
pub struct Ticket {
    pub(super) hub: Arc<Hub>,
    pub(super) job: u64,
    pub(super) task: String,
    pub(super) connection_id: u64,
    pub(super) instances: usize,
    pub(super) observation_size: usize,
    pub(super) client: String,
}

impl Drop for Ticket {
    fn drop(&mut self) {
        if let Some(r) = self.hub.lock().jobs.get_mut(&self.job) {
            r.reserved = r.reserved.saturating_sub(self.instances as u32);
        }
    }
}

fn space_name(a: ActionSpace) -> String {
    match a {
        ActionSpace::Discrete { n } => format!("{n} discrete actions"),
        ActionSpace::Continuous { dim } => format!("continuous actions of dimension {dim}"),
    }
}

impl Hub {
    /// A hub with these limits.
    pub fn new(config: RemoteConfig) -> Arc<Hub> {
        Arc::new(Hub { config, inner: Mutex::default(), joined: Condvar::new() })
    }

    /// The limits.
    pub fn config(&self) -> &RemoteConfig {
        &self.config
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Games may attach to job `job` from now on (again: its games stay).
    pub fn register(&self, job: u64, envs: JobEnvs) {
        let mut inner = self.lock();
        match inner.jobs.get_mut(&job) {
            Some(r) => r.envs = envs,
            None => {
                inner.jobs.insert(job, Registered { envs, reserved: 0, idle: Vec::new() });
            }
        }
    }

    /// Job `job` ended: its games get `ending` (`Ok(reason)`: `Detached` and OK; `Err`: that
    /// status), and no game attaches to it any more.
    pub fn unregister(&self, job: u64, ending: Result<String>) {
        let Some(r) = self.lock().jobs.remove(&job) else { return };
        let n = r.idle.len();
        for c in r.idle {
            c.end(ending.clone().map(ToGame::Detached));
        }
        tracing::info!(job, games = n, "remote environment closed");
    }

    /// The handshake: checks `req` against the registered jobs, in the order the protocol
    /// documents (protocol version, job, task, spaces, instances), and reserves its instances.
    /// `refusal(id)` says why an unregistered job takes no games (`None`: there is no such job).
    pub fn attach(
        self: &Arc<Self>,
        req: &AttachRequest,
        refusal: &dyn Fn(u64) -> Option<String>,
    ) -> Result<(Attached, Ticket)> {
        if !PROTOCOL_VERSIONS.contains(&req.protocol_version) {
            let spoken: Vec<String> = PROTOCOL_VERSIONS.iter().map(u32::to_string).collect();
            return Err(Error::FailedPrecondition(format!(
                "protocol_version {} is not supported; this daemon speaks {}",
                req.protocol_version,
                spoken.join(", ")
            )));
        }
        // Outside the hub's lock: `refusal` looks at the jobs, which call the hub under theirs.
        if let Target::Job(id) = &req.target
            && !self.lock().jobs.contains_key(id)
        {
            return Err(match refusal(*id) {
                Some(why) => Error::FailedPrecondition(format!("job {id} {why}")),
                None => Error::NotFound(format!("no job with id `{id}`")),
            });
        }
        let mut inner = self.lock();
        let (job, env_name) = match &req.target {
            Target::Job(id) => (*id, None),
            Target::Environment(name) => {
                let found = inner.jobs.iter().find(|(_, r)| r.envs.tasks.iter().any(|t| &t.environment == name));
                let id = found.map(|(id, _)| *id).ok_or_else(|| {
                    Error::NotFound(format!("no queued or running job waits for remote environment `{name}`"))
                })?;
                (id, Some(name.as_str()))
            }
        };
        let r = inner.jobs.get_mut(&job).ok_or_else(|| Error::NotFound(format!("no job with id `{job}`")))?;
        let task = pick_task(job, &r.envs, env_name, &req.task)?;
        check_spaces(job, &r.envs, req)?;
        let limits = &self.config;
        if req.instances == 0 {
            return Err(Error::invalid("instances", "must be at least 1"));
        }
        if req.instances > limits.max_instances_per_connection {
            return Err(Error::ResourceExhausted(format!(
                "{} instances on one stream; the daemon's limit is {} (--max-remote-instances-per-connection)",
                req.instances, limits.max_instances_per_connection
            )));
        }
        if r.reserved + req.instances > limits.max_instances_per_job {
            return Err(Error::ResourceExhausted(format!(
                "job {job} has {} instances attached; {} more would pass the daemon's limit of {} per job \
                 (--max-remote-instances-per-job)",
                r.reserved, req.instances, limits.max_instances_per_job
            )));
        }
        r.reserved += req.instances;
        let observation_size = r.envs.observation_size;
        inner.next_connection += 1;
        let connection_id = inner.next_connection;
        drop(inner);
        let attached = Attached {
            job_id: job,
            task: task.clone(),
            connection_id,
            instances: req.instances,
            step_timeout: limits.step_timeout,
            max_message_bytes: limits.max_message_bytes,
        };
        let ticket = Ticket {
            hub: self.clone(),
            job,
            task,
            connection_id,
            instances: req.instances as usize,
            observation_size,
            client: req.client.clone(),
        };
        Ok((attached, ticket))
    }

    /// A game whose `Reset` came: it waits for the job's next rollout.
    pub(super) fn join(&self, conn: Connection) {
        let mut inner = self.lock();
        match inner.jobs.get_mut(&conn.job()) {
            Some(r) => {
                r.idle.push(conn);
                drop(inner);
                self.joined.notify_all();
            }
            None => {
                drop(inner);
                conn.end(Ok(ToGame::Detached("the job ended".into())));
            }
        }
    }

    /// A game of `job` left (its stream ended): if it is idle, it is dropped now, with its
    /// reservation, its messages and its sender (a rollout that holds it drops it at once too:
    /// its inbox is closed).
    pub(super) fn leave(&self, job: u64, connection_id: u64) {
        let left = {
            let mut inner = self.lock();
            let Some(r) = inner.jobs.get_mut(&job) else { return };
            let at = r.idle.iter().position(|c| c.id() == connection_id);
            at.map(|i| r.idle.swap_remove(i))
        };
        // Out of the lock: its ticket takes it to give the instances back.
        drop(left);
    }

    /// The idle games of `job` that feed one of `tasks`.
    pub(super) fn take(&self, job: u64, tasks: &[String]) -> Vec<Connection> {
        let mut inner = self.lock();
        let Some(r) = inner.jobs.get_mut(&job) else { return Vec::new() };
        let (taken, kept) = std::mem::take(&mut r.idle).into_iter().partition(|c| tasks.contains(&c.task));
        r.idle = kept;
        taken
    }

    /// Games a rollout held, idle again.
    pub(super) fn give_back(&self, conns: Vec<Connection>) {
        for c in conns {
            self.join(c);
        }
    }

    /// Waits at most `timeout` for a game to join any job.
    pub(super) fn wait_for_games(&self, timeout: Duration) {
        let inner = self.lock();
        let _ = self.joined.wait_timeout(inner, timeout);
    }

    /// Instances attached to `job` (idle or in a rollout).
    pub fn attached_instances(&self, job: u64) -> u32 {
        self.lock().jobs.get(&job).map_or(0, |r| r.reserved)
    }
}

/// The task a game feeds: the one it names (among those of `env_name`, when it attached by
/// environment), or the only one there is.
fn pick_task(job: u64, envs: &JobEnvs, env_name: Option<&str>, asked: &str) -> Result<String> {
    let candidates: Vec<&RemoteTask> =
        envs.tasks.iter().filter(|t| env_name.is_none_or(|n| t.environment == n)).collect();
    let names = || candidates.iter().map(|t| t.task.as_str()).collect::<Vec<_>>().join(", ");
    if asked.is_empty() {
        return match candidates.as_slice() {
            [only] => Ok(only.task.clone()),
            _ => Err(Error::invalid("task", format!("job {job} has several remote tasks ({}): name one", names()))),
        };
    }
    match candidates.iter().find(|t| t.task == asked) {
        Some(t) => Ok(t.task.clone()),
        None => Err(Error::FailedPrecondition(format!(
            "job {job} has no remote task `{asked}` here; its remote tasks: {}",
            names()
        ))),
    }
}

fn check_spaces(job: u64, envs: &JobEnvs, req: &AttachRequest) -> Result<()> {
    if req.observation_size == envs.observation_size && req.action_space == envs.action_space {
        return Ok(());
    }
    Err(Error::FailedPrecondition(format!(
        "the game's spaces (observation_size {}, {}) differ from job {job}'s (observation_size {}, {})",
        req.observation_size,
        space_name(req.action_space),
        envs.observation_size,
        space_name(envs.action_space)
    )))
}
