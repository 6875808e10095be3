//! [`RemoteEnvs`]: the engine's `EnvBatch` over the games attached to a job. Each rollout takes
//! the games that joined since the last one (waiting for one game per task of the phase, at most
//! `--remote-wait-secs`); each step sends every game its slice of the actions and waits for its
//! answer (at most `--remote-step-timeout-ms`; a cancel or a shutdown stops the wait within
//! 50 ms). A rollout whose every game left stops, and the engine begins it again, waiting for
//! games. Reward scaling's state follows each game's instances to their new places
//! ([`EnvBatch::moved`]). A game that is too slow, malformed or gone is
//! detached: from then on its rows are invalid for the rest of the rollout, its last valid step
//! bootstraps as truncated, and its unfinished episodes never count.
use std::sync::Arc;
use std::time::Instant;

use prr_engine::ppo::{EnvBatch, Episode, SlotState, StepBatch};
use prr_engine::space::{Action, ActionSpace};

use super::hub::Hub;
use super::session::{Connection, Inbound, OUTBOUND_CAPACITY, Unsent};
use super::{Error, FromGame, StepReply, ToGame, check};

/// How often a rollout that waits for games looks at its cancel flag.
const WAIT_POLL: std::time::Duration = std::time::Duration::from_millis(100);

/// Tells the job how many instances are attached and whether it waits for games.
pub type StatusReport = Box<dyn Fn(u32, bool) + Send>;

/// A game in this batch: where its instances sit, and which task its episodes are.
struct Held {
    /// `None` once detached (until the rollout ends).
    conn: Option<Connection>,
    instances: usize,
    task: usize,
    /// Where its instances sit, once laid out.
    offset: Option<usize>,
}

/// The games attached to one job's phase, stepped as one batch.
pub struct RemoteEnvs {
    hub: Arc<Hub>,
    job: u64,
    /// The phase's tasks, in the setup's order: an episode's task is its game's index here.
    tasks: Vec<String>,
    observation_size: usize,
    action_space: ActionSpace,
    held: Vec<Held>,
    obs: Vec<f32>,
    out: StepBatch,
    /// For each instance of the rollout begun last, where it was in the one before.
    moved: Vec<Option<usize>>,
    updates: u64,
    status: StatusReport,
    /// Whether the job is cancelled or the daemon shuts down: a rollout waiting for games, or
    /// for a game's answer, stops then (after a shutdown the job resumes from its last
    /// checkpoint at the next start).
    stopping: Box<dyn Fn() -> bool + Send>,
}

impl RemoteEnvs {
    /// The batch of job `job`'s phase over `tasks`; `status` hears of the games attached,
    /// `stopping` says when to stop waiting for games or for their answers (a cancel, a
    /// shutdown).
    pub fn new(
        hub: Arc<Hub>,
        (job, tasks): (u64, Vec<String>),
        (observation_size, action_space): (usize, ActionSpace),
        status: StatusReport,
        stopping: Box<dyn Fn() -> bool + Send>,
    ) -> Self {
        let out = StepBatch::new(0, observation_size);
        let (held, obs, moved, updates) = (Vec::new(), Vec::new(), Vec::new(), 0);
        RemoteEnvs { hub, job, tasks, observation_size, action_space, held, obs, out, moved, updates, status, stopping }
    }

    fn report(&self, waiting: bool) {
        (self.status)(self.hub.attached_instances(self.job), waiting);
    }

    /// Takes a game that joined, unless it left (or broke the protocol) while it waited.
    fn adopt(&mut self, conn: Connection) {
        match conn.gone() {
            Some(why) => tracing::info!(job = self.job, game = %conn.name(), %why, "game left"),
            None => {
                let task = self.tasks.iter().position(|t| *t == conn.task).unwrap_or(0);
                self.held.push(Held { instances: conn.instances(), conn: Some(conn), task, offset: None });
            }
        }
    }

    fn take_joined(&mut self) {
        for conn in self.hub.take(self.job, &self.tasks) {
            self.adopt(conn);
        }
    }

    /// The first task of the phase that no game feeds.
    fn missing_task(&self) -> Option<&str> {
        self.tasks.iter().enumerate().find(|(i, _)| !self.held.iter().any(|h| h.task == *i)).map(|(_, t)| t.as_str())
    }

    /// Places every game's instances one after the other, noting where they were before.
    fn lay_out(&mut self) {
        let size = self.observation_size;
        self.obs.clear();
        self.moved.clear();
        let mut offset = 0;
        for h in &mut self.held {
            let before = h.offset.replace(offset);
            self.moved.extend((0..h.instances).map(|i| before.map(|b| b + i)));
            offset += h.instances;
            if let Some(c) = &h.conn {
                self.obs.extend_from_slice(&c.obs);
            }
        }
        self.out = StepBatch::new(offset, size);
    }

    /// Where game `k`'s instances sit (laid out at the rollout's start).
    fn offset(&self, k: usize) -> usize {
        self.held[k].offset.unwrap_or(0)
    }

    /// Detaches game `k`, ending its stream with `why` (`None`: it is gone already).
    fn detach(&mut self, k: usize, why: Option<Error>) {
        let Some(conn) = self.held[k].conn.take() else { return };
        match why {
            Some(e) => {
                tracing::warn!(job = self.job, game = %conn.name(), error = %e, "game detached");
                conn.end(Err(e));
            }
            None => tracing::info!(job = self.job, game = %conn.name(), "game left"),
        }
        self.report(false);
    }

    /// Sends game `k` its actions.
    fn send_actions(&mut self, k: usize, actions: &[Action]) {
        let (offset, n, updates) = (self.offset(k), self.held[k].instances, self.updates);
        let Some(conn) = self.held[k].conn.as_mut() else { return };
        conn.batch += 1;
        let m = ToGame::Actions {
            batch: conn.batch,
            actions: actions[offset..offset + n].to_vec(),
            policy_version: updates,
        };
        match conn.send(m) {
            Ok(()) => {}
            Err(Unsent::Gone) => self.detach(k, None),
            Err(Unsent::NotReading) => self.detach(
                k,
                Some(Error::DeadlineExceeded(format!(
                    "the game does not read its stream: {OUTBOUND_CAPACITY} messages wait for it"
                ))),
            ),
        }
    }

    /// Waits for game `k`'s answer until `deadline` and applies it, or detaches the game;
    /// false when the job stops meanwhile (a cancel, a shutdown).
    fn receive(&mut self, k: usize, deadline: Instant) -> bool {
        let Some(conn) = self.held[k].conn.as_ref() else { return true };
        let timeout = self.hub.config().step_timeout;
        let why = match conn.receive(deadline, &*self.stopping) {
            None if (self.stopping)() => return false,
            None => Some(Error::DeadlineExceeded(format!(
                "no StepBatch for batch {} within {} ms (--remote-step-timeout-ms)",
                conn.batch,
                timeout.as_millis()
            ))),
            Some(Inbound::Gone(_)) => None,
            Some(Inbound::Message(FromGame::Step(reply))) => {
                match check::step_reply(&reply, conn.batch, conn.instances(), self.observation_size) {
                    Ok(()) => {
                        self.apply(k, reply);
                        return true;
                    }
                    Err(e) => Some(e),
                }
            }
            Some(Inbound::Message(FromGame::Reset(_))) => {
                Some(Error::invalid("reset", "a Reset may only follow Attached; expected a StepBatch"))
            }
            Some(Inbound::Message(FromGame::Unexpected(e))) => Some(e),
        };
        self.detach(k, why);
        true
    }

    /// Game `k`'s (checked) answer into the batch's step and observations.
    fn apply(&mut self, k: usize, reply: StepReply) {
        let size = self.observation_size;
        let offset = self.offset(k);
        let Held { conn, task, .. } = &mut self.held[k];
        let Some(conn) = conn.as_mut() else { return };
        for (i, s) in reply.steps.into_iter().enumerate() {
            let e = offset + i;
            self.out.rewards[e] = s.reward;
            self.out.terminated[e] = s.terminated;
            self.out.truncated[e] = s.truncated;
            if s.truncated && !s.terminated {
                self.out.final_observations[e * size..(e + 1) * size].copy_from_slice(&s.final_observation);
            }
            self.obs[e * size..(e + 1) * size].copy_from_slice(&s.observation);
            conn.obs[i * size..(i + 1) * size].copy_from_slice(&s.observation);
            let ep = &mut conn.episodes[i];
            (ep.0, ep.1) = (ep.0 + s.reward, ep.1 + 1);
            if s.terminated || s.truncated {
                if ep.2 {
                    self.out.finished.push(Episode { task: *task, ret: ep.0, length: ep.1 });
                }
                *ep = (0.0, 0, true);
            }
        }
    }
}

impl EnvBatch for RemoteEnvs {
    fn num_envs(&self) -> usize {
        self.out.valid.len()
    }

    fn observation_size(&self) -> usize {
        self.observation_size
    }

    fn action_space(&self) -> ActionSpace {
        self.action_space
    }

    fn observations(&self) -> &[f32] {
        &self.obs
    }

    fn begin_rollout(&mut self, updates: u64, cancelled: &dyn Fn() -> bool) -> prr_engine::Result<()> {
        self.updates = updates;
        self.held.retain(|h| h.conn.is_some());
        self.take_joined();
        let started = Instant::now();
        while let Some(missing) = self.missing_task().map(str::to_string) {
            self.report(true);
            if cancelled() || (self.stopping)() {
                return Err(prr_engine::Error::Cancelled);
            }
            let wait = self.hub.config().wait;
            if started.elapsed() >= wait {
                return Err(prr_engine::Error::FailedPrecondition(format!(
                    "no game attached for task `{missing}` within {} s (--remote-wait-secs)",
                    wait.as_secs_f64()
                )));
            }
            self.hub.wait_for_games(WAIT_POLL);
            self.take_joined();
        }
        self.lay_out();
        self.report(false);
        Ok(())
    }

    fn fixed_size(&self) -> bool {
        false
    }

    fn moved(&self) -> Option<Vec<Option<usize>>> {
        Some(self.moved.clone())
    }

    fn step(&mut self, actions: &[Action]) -> prr_engine::Result<&StepBatch> {
        self.out.finished.clear();
        self.out.valid.iter_mut().for_each(|v| *v = true);
        self.out.terminated.iter_mut().for_each(|v| *v = false);
        self.out.truncated.iter_mut().for_each(|v| *v = false);
        for k in 0..self.held.len() {
            self.send_actions(k, actions);
        }
        let deadline = Instant::now() + self.hub.config().step_timeout;
        for k in 0..self.held.len() {
            if !self.receive(k, deadline) {
                return Err(prr_engine::Error::Cancelled);
            }
        }
        for k in (0..self.held.len()).filter(|k| self.held[*k].conn.is_none()) {
            let (offset, n) = (self.offset(k), self.held[k].instances);
            self.out.valid[offset..offset + n].iter_mut().for_each(|v| *v = false);
            self.out.rewards[offset..offset + n].iter_mut().for_each(|r| *r = 0.0);
        }
        Ok(&self.out)
    }

    fn snapshot(&self) -> Vec<SlotState> {
        // Games keep their own state: a resumed run starts from what they send next.
        Vec::new()
    }

    fn restore(&mut self, slots: &[SlotState], _observations: &[f32]) -> prr_engine::Result<()> {
        if !slots.is_empty() {
            return Err(prr_engine::Error::InvalidInput {
                field: "checkpoint".into(),
                reason: format!("{} environment slots for remote games, which checkpoint none", slots.len()),
            });
        }
        Ok(())
    }
}

impl Drop for RemoteEnvs {
    /// The games go back to the hub for the job's next phase; the episodes they are in began
    /// in this one, and will not count there.
    fn drop(&mut self) {
        let conns: Vec<Connection> = self
            .held
            .drain(..)
            .filter_map(|h| h.conn)
            .map(|mut c| {
                c.episodes.iter_mut().for_each(|e| e.2 = false);
                c
            })
            .collect();
        self.hub.give_back(conns);
    }
}
