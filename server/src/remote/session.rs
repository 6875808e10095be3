//! One game's stream after the handshake: its `Attached`, its `Reset`, then the [`Connection`]
//! a rollout steps, fed by the game's messages until either side ends.
//!
//! What a game can make the daemon hold is bounded: its [`Inbox`] keeps at most one message,
//! the answer a rollout asked for (a message nothing asked for ends the stream with
//! INVALID_ARGUMENT at once, and an idle game has none waiting); the daemon's own messages wait
//! in at most [`OUTBOUND_CAPACITY`] slots. So a connection holds at most one decoded message of
//! at most `--max-message-bytes` (16 MiB by default) and the one tonic is decoding, whatever the
//! game sends. When the game leaves (its stream ends or breaks), its stream's task closes the
//! inbox (dropping what waits there) and takes the connection out of the hub when it is idle
//! ([`Hub::leave`]): its instances (the [`Ticket`]), its messages and its sender are freed at
//! once, whatever state its job is in; a rollout that holds it sees it gone at once.
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::mpsc::error::TrySendError;
use tokio::sync::{mpsc, oneshot};
use tokio_stream::{Stream, StreamExt};

use super::hub::{Hub, Ticket};
use super::{Attached, Error, FromGame, Result, ToGame, check};

/// What the daemon sends a game: a message, or the status that ends the stream.
pub type Outbound = mpsc::Sender<Result<ToGame>>;

/// Room for the daemon's messages to one game: lock-step needs one.
pub const OUTBOUND_CAPACITY: usize = 4;

/// What the API reads from a game's stream.
#[derive(Debug)]
pub enum Inbound {
    /// A message.
    Message(FromGame),
    /// The stream broke (the reason, for logs).
    Gone(String),
}

/// The game's messages on their way to the rollout that asked for them: at most one waits.
#[derive(Default)]
pub(super) struct Inbox {
    state: Mutex<InboxState>,
    changed: Condvar,
}

#[derive(Default)]
struct InboxState {
    /// Answers asked for (ActionBatches sent) that have not come.
    asked: u32,
    /// The answer that came and no rollout has read yet.
    waiting: Option<FromGame>,
    /// Why the game is gone, once it is (the inbox is then empty for good).
    gone: Option<String>,
}

impl Inbox {
    fn lock(&self) -> MutexGuard<'_, InboxState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A rollout will wait for one more answer (called before its ActionBatch is sent).
    fn ask(&self) {
        self.lock().asked += 1;
    }

    /// A message from the game; false when nothing asked for it (the caller ends the stream).
    fn put(&self, m: FromGame) -> bool {
        let mut s = self.lock();
        if s.gone.is_some() || s.asked == 0 || s.waiting.is_some() {
            return false;
        }
        s.asked -= 1;
        s.waiting = Some(m);
        drop(s);
        self.changed.notify_all();
        true
    }

    /// The game is gone: what waits is dropped, and a rollout waiting is woken.
    fn close(&self, why: String) {
        let mut s = self.lock();
        s.waiting = None;
        s.gone.get_or_insert(why);
        drop(s);
        self.changed.notify_all();
    }

    /// Why the game is gone, if it is.
    fn gone(&self) -> Option<String> {
        self.lock().gone.clone()
    }

    /// The next message before `deadline`, `Gone` once the game is, `None` when the time ran
    /// out or `stop` said so (it is asked every [`STOP_POLL`]).
    fn take(&self, deadline: Instant, stop: &dyn Fn() -> bool) -> Option<Inbound> {
        let mut s = self.lock();
        loop {
            if let Some(m) = s.waiting.take() {
                return Some(Inbound::Message(m));
            }
            if let Some(why) = &s.gone {
                return Some(Inbound::Gone(why.clone()));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() || stop() {
                return None;
            }
            s = self.changed.wait_timeout(s, left.min(STOP_POLL)).unwrap_or_else(|e| e.into_inner()).0;
        }
    }
}

/// How often a rollout waiting for a game's answer asks whether the job stops.
pub(super) const STOP_POLL: Duration = Duration::from_millis(50);

/// A game attached to a job, as a rollout uses it: channels to and from its stream, its
/// current observations and the state of its episodes.
pub struct Connection {
    pub(super) ticket: Ticket,
    pub(super) task: String,
    to_game: Outbound,
    inbox: Arc<Inbox>,
    /// Where the last status is delivered from when the outbound queue is full.
    runtime: tokio::runtime::Handle,
    /// `instances * observation_size` numbers.
    pub(super) obs: Vec<f32>,
    /// The last batch sent.
    pub(super) batch: u64,
    /// Per instance: the return and length of its episode so far, and whether the episode began
    /// while a rollout of this phase watched it (only those count as returns).
    pub(super) episodes: Vec<(f32, u32, bool)>,
    /// Dropped with the connection: the stream's reader stops.
    _alive: oneshot::Sender<()>,
}

/// What the stream's task keeps of a [`Connection`]: where it puts the game's messages, and
/// what tells it the connection was dropped.
pub(super) struct Feed {
    inbox: Arc<Inbox>,
    ended: oneshot::Receiver<()>,
}

/// Why a message to a game was not sent.
pub(super) enum Unsent {
    /// The game is gone.
    Gone,
    /// The game does not read its stream: the outbound queue is full.
    NotReading,
}

impl Connection {
    /// The connection of a game that passed the handshake (`ticket`) and sent its `Reset`
    /// (`obs`), sending to it on `to_game`; and what its stream's task keeps. Inside a tokio
    /// runtime.
    pub(super) fn new(ticket: Ticket, obs: Vec<f32>, to_game: Outbound) -> (Connection, Feed) {
        let inbox = Arc::new(Inbox::default());
        let (alive, ended) = oneshot::channel();
        let task = ticket.task.clone();
        let episodes = vec![(0.0, 0, true); ticket.instances];
        let runtime = tokio::runtime::Handle::current();
        let conn =
            Connection { ticket, task, to_game, inbox: inbox.clone(), runtime, obs, batch: 0, episodes, _alive: alive };
        (conn, Feed { inbox, ended })
    }

    /// The job.
    pub(super) fn job(&self) -> u64 {
        self.ticket.job
    }

    /// This attachment's id.
    pub(super) fn id(&self) -> u64 {
        self.ticket.connection_id
    }

    /// Instances of the game.
    pub(super) fn instances(&self) -> usize {
        self.ticket.instances
    }

    /// The connection's id and the game's name, for logs.
    pub(super) fn name(&self) -> String {
        format!("connection {} ({})", self.ticket.connection_id, self.ticket.client)
    }

    /// Sends an ActionBatch, whose answer the inbox then takes.
    pub(super) fn send(&self, m: ToGame) -> Result<(), Unsent> {
        self.inbox.ask();
        self.to_game.try_send(Ok(m)).map_err(|e| match e {
            TrySendError::Full(_) => Unsent::NotReading,
            TrySendError::Closed(_) => Unsent::Gone,
        })
    }

    /// The game's next message before `deadline`, `Gone` when it left, `None` when the time ran
    /// out or `stop` said so.
    pub(super) fn receive(&self, deadline: Instant, stop: &dyn Fn() -> bool) -> Option<Inbound> {
        self.inbox.take(deadline, stop)
    }

    /// Why the game left while no rollout held it, if it did.
    pub(super) fn gone(&self) -> Option<String> {
        self.inbox.gone()
    }

    /// Ends the stream: `Ok` sends that message (then the stream ends with OK), `Err` that status.
    /// Everything but the sender is freed now; the ending waits for room in the outbound queue
    /// at most `--remote-step-timeout-ms`, so that a game behind in its reading still gets it.
    pub(super) fn end(self, ending: Result<ToGame>) {
        let wait = self.ticket.hub.config().step_timeout;
        let Connection { to_game, runtime, .. } = self;
        if let Err(TrySendError::Full(ending)) = to_game.try_send(ending) {
            runtime.spawn(async move {
                let _ = tokio::time::timeout(wait, to_game.send(ending)).await;
            });
        }
    }
}

/// Runs a game's stream after `hub` accepted it: sends `attached`, waits for the `Reset`, hands
/// the [`Connection`] to the hub and forwards the game's messages to it until either side ends.
pub async fn run(
    hub: Arc<Hub>,
    attached: Attached,
    ticket: Ticket,
    mut incoming: impl Stream<Item = Inbound> + Unpin,
    out: Outbound,
) {
    let timeout = hub.config().step_timeout;
    if out.send(Ok(ToGame::Attached(attached))).await.is_err() {
        return;
    }
    let reset = match tokio::time::timeout(timeout, incoming.next()).await {
        Err(_) => {
            let late = format!("no Reset within {} ms of Attached", timeout.as_millis());
            let _ = out.send(Err(Error::DeadlineExceeded(late))).await;
            return;
        }
        Ok(None | Some(Inbound::Gone(_))) => return,
        Ok(Some(Inbound::Message(FromGame::Reset(r)))) => r,
        Ok(Some(Inbound::Message(FromGame::Unexpected(e)))) => {
            let _ = out.send(Err(e)).await;
            return;
        }
        Ok(Some(Inbound::Message(FromGame::Step(_)))) => {
            let _ = out.send(Err(Error::invalid("step", "the message after Attached must be a Reset"))).await;
            return;
        }
    };
    if let Err(e) = check::reset(&reset, ticket.instances, ticket.observation_size) {
        let _ = out.send(Err(e)).await;
        return;
    }
    // Only the connection holds the sender: once it is dropped, the stream ends.
    let weak = out.downgrade();
    let (job, id, instances, task) = (ticket.job, ticket.connection_id, ticket.instances, ticket.task.clone());
    tracing::info!(job, connection = id, client = %ticket.client, instances, %task, "game attached");
    let (conn, Feed { inbox, mut ended }) = Connection::new(ticket, reset.observations, out);
    hub.join(conn);
    let why = loop {
        tokio::select! {
            item = incoming.next() => match item {
                Some(Inbound::Message(m)) => {
                    if !inbox.put(m) {
                        break Err(Error::invalid("kind", "the game sent a message that no ActionBatch asked for"));
                    }
                }
                Some(Inbound::Gone(why)) => break Ok(why),
                None => break Ok("the game closed its stream".to_string()),
            },
            _ = &mut ended => return,
        }
    };
    // The game is gone, or broke the protocol: everything it holds is freed now.
    let status = weak.upgrade();
    let reason = why.as_ref().map_or_else(ToString::to_string, Clone::clone);
    tracing::info!(job, connection = id, %reason, "game left");
    inbox.close(reason);
    hub.leave(job, id);
    if let (Err(e), Some(out)) = (why, status) {
        let _ = tokio::time::timeout(timeout, out.send(Err(e))).await;
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use prr_engine::space::ActionSpace;

    use super::*;
    use crate::remote::{AttachRequest, JobEnvs, RemoteConfig, RemoteTask, Target};

    /// A hub with job 1 (one remote task, spaces 1 and 2 actions), and the ticket of a game of
    /// one instance attached to it.
    fn attached_game() -> (Arc<Hub>, Ticket) {
        let hub = Hub::new(RemoteConfig::default());
        let action_space = ActionSpace::Discrete { n: 2 };
        let tasks = vec![RemoteTask { task: "t".into(), environment: "e".into() }];
        hub.register(1, JobEnvs { tasks, observation_size: 1, action_space });
        let req = AttachRequest {
            protocol_version: 1,
            target: Target::Job(1),
            task: String::new(),
            observation_size: 1,
            action_space,
            instances: 1,
            client: "test".into(),
        };
        let (_, ticket) = hub.attach(&req, &|_| None).expect("attached");
        (hub, ticket)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_final_status_reaches_a_game_whose_queue_is_full() {
        let (_hub, ticket) = attached_game();
        let (out, mut rx) = mpsc::channel(OUTBOUND_CAPACITY);
        for _ in 0..OUTBOUND_CAPACITY {
            out.try_send(Ok(ToGame::Detached("queued before".into()))).unwrap();
        }
        let (conn, _feed) = Connection::new(ticket, vec![0.0], out);
        conn.end(Err(Error::DeadlineExceeded("too slow".into())));
        for _ in 0..OUTBOUND_CAPACITY {
            assert!(matches!(rx.recv().await, Some(Ok(ToGame::Detached(_)))));
        }
        let last = tokio::time::timeout(Duration::from_secs(5), rx.recv()).await.expect("the stream goes on");
        assert_eq!(last, Some(Err(Error::DeadlineExceeded("too slow".into()))), "not a plain end of stream");
    }
}
