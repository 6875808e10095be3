//! One game's stream after the handshake: its `Attached`, its `Reset`, then the [`Connection`]
//! a rollout steps, fed by the game's messages until either side ends.
use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};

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

/// A game attached to a job, as a rollout uses it: channels to and from its stream, its
/// current observations and the state of its episodes.
pub struct Connection {
    pub(super) ticket: Ticket,
    pub(super) task: String,
    to_game: Outbound,
    from_game: Receiver<Inbound>,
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
    inbox: SyncSender<Inbound>,
    ended: oneshot::Receiver<()>,
}

impl Connection {
    /// The connection of a game that passed the handshake (`ticket`) and sent its `Reset`
    /// (`obs`), sending to it on `to_game`; and what its stream's task keeps.
    pub(super) fn new(ticket: Ticket, obs: Vec<f32>, to_game: Outbound) -> (Connection, Feed) {
        let (inbox, from_game) = sync_channel(OUTBOUND_CAPACITY);
        let (alive, ended) = oneshot::channel();
        let task = ticket.task.clone();
        let episodes = vec![(0.0, 0, true); ticket.instances];
        let conn = Connection { ticket, task, to_game, from_game, obs, batch: 0, episodes, _alive: alive };
        (conn, Feed { inbox, ended })
    }

    /// The job.
    pub(super) fn job(&self) -> u64 {
        self.ticket.job
    }

    /// Instances of the game.
    pub(super) fn instances(&self) -> usize {
        self.ticket.instances
    }

    /// The connection's id and the game's name, for logs.
    pub(super) fn name(&self) -> String {
        format!("connection {} ({})", self.ticket.connection_id, self.ticket.client)
    }

    /// Sends a message; false when the game cannot take it (gone, or not reading).
    pub(super) fn send(&self, m: ToGame) -> bool {
        self.to_game.try_send(Ok(m)).is_ok()
    }

    /// The game's next message within `timeout`, `Gone` when the stream broke, `None` when the
    /// time ran out.
    pub(super) fn receive(&self, timeout: std::time::Duration) -> Option<Inbound> {
        match self.from_game.recv_timeout(timeout) {
            Ok(m) => Some(m),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => None,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => Some(Inbound::Gone("the stream ended".into())),
        }
    }

    /// A message that came while no rollout asked for one (the game left, or broke the protocol).
    pub(super) fn pending(&self) -> Option<Inbound> {
        self.from_game.try_recv().ok()
    }

    /// Ends the stream: `Ok` sends that message (then the stream ends with OK), `Err` that status.
    pub(super) fn end(self, ending: Result<ToGame>) {
        let _ = self.to_game.try_send(ending);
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
    let (instances, task) = (ticket.instances, ticket.task.clone());
    tracing::info!(job = ticket.job, connection = ticket.connection_id, client = %ticket.client, instances, %task, "game attached");
    let (conn, Feed { inbox, mut ended }) = Connection::new(ticket, reset.observations, out);
    hub.join(conn);
    loop {
        tokio::select! {
            item = incoming.next() => {
                if !forward(&inbox, item, &weak) {
                    return;
                }
            }
            _ = &mut ended => return,
        }
    }
}

/// Hands one of the game's messages to its connection; false once the stream is done.
fn forward(inbox: &SyncSender<Inbound>, item: Option<Inbound>, out: &mpsc::WeakSender<Result<ToGame>>) -> bool {
    let item = item.unwrap_or_else(|| Inbound::Gone("the game closed its stream".into()));
    let gone = matches!(item, Inbound::Gone(_));
    match inbox.try_send(item) {
        Ok(()) => !gone,
        Err(TrySendError::Full(_)) => {
            if let Some(out) = out.upgrade() {
                let e = Error::invalid("kind", "the game sent messages that no ActionBatch asked for");
                let _ = out.try_send(Err(e));
            }
            false
        }
        Err(TrySendError::Disconnected(_)) => false,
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
