//! The Policy domain: an action query in engine terms, checked against the model version it
//! resolves to, queued for inference, and answered.
use std::sync::Arc;
use std::time::Instant;

use prr_engine::space::ActionSpace;

use crate::serving::batcher::{InferenceRequest, Pieces, Rows, Sampling};
use crate::serving::error::{Error, Result};
use crate::serving::registry::{Registry, ServedModel};

/// How many observations a query carries, and the request field that holds them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    /// Exactly one observation, in field `observation`.
    One,
    /// One or more, row-major, in field `observations`.
    Many,
}

impl Shape {
    /// The request field holding the observations.
    pub fn field(self) -> &'static str {
        match self {
            Shape::One => "observation",
            Shape::Many => "observations",
        }
    }
}

/// A request for actions, in engine terms.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionQuery {
    /// The model's name.
    pub model: String,
    /// Its version; 0 for latest.
    pub version: u32,
    /// The task.
    pub task: String,
    /// The observations, row-major, all finite.
    pub observations: Vec<f32>,
    /// One or many observations.
    pub shape: Shape,
    /// How actions are chosen.
    pub sampling: Sampling,
    /// Whether to return the distributions.
    pub include_distribution: bool,
}

/// Checks that every number is finite, naming the first that is not.
pub fn check_finite(field: &str, values: &[f32]) -> Result<()> {
    match values.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::invalid(
            format!("{field}[{i}]"),
            format!("is {}; every value must be a finite number", values[i]),
        )),
    }
}

/// Actions, with what the response reports beside them.
#[derive(Debug)]
pub struct Acted {
    /// The actions and their log-probabilities (and distributions when asked).
    pub rows: Rows,
    /// The version that served them.
    pub version: u32,
    /// The action space.
    pub action_space: ActionSpace,
    /// The task's normalised weights, in module order.
    pub weights: Vec<f32>,
    /// The task's log-std (continuous action spaces).
    pub log_std: Option<Vec<f32>>,
}

/// A query in the model's queue.
pub struct Pending {
    model: Arc<ServedModel>,
    task: usize,
    deadline: Option<Instant>,
    rx: tokio::sync::oneshot::Receiver<Result<Rows>>,
    /// Whether it is small and found the model lightly loaded: its answer comes in microseconds.
    quick: bool,
    /// The rest of a query larger than a batch: queued piece by piece as `rx` answers.
    pieces: Option<Pieces>,
    /// When it was queued.
    pub queued: Instant,
}

/// Rows of a request whose answer is awaited by polling when it found the model lightly loaded.
const QUICK_ROWS: usize = 16;
/// How long such a request is polled for before its task sleeps until woken.
const QUICK_POLL: std::time::Duration = std::time::Duration::from_micros(150);

/// Resolves the model version, checks the observations against it and queues the query.
pub fn submit(registry: &Registry, q: ActionQuery, deadline: Option<Instant>) -> Result<Pending> {
    let model = registry.resolve(&q.model, q.version)?;
    let task = model.task_index(&q.task)?;
    let size = model.model.stack.observation_size;
    let n = q.observations.len();
    let rows = match q.shape {
        Shape::One if n == size => 1,
        Shape::One => {
            return Err(Error::invalid("observation", format!("has {n} values, expected {size}")));
        }
        Shape::Many if n > 0 && n.is_multiple_of(size) => n / size,
        Shape::Many => {
            return Err(Error::invalid(
                "observations",
                format!("has {n} values, expected a positive multiple of the observation size {size}"),
            ));
        }
    };
    let (request, rx) = InferenceRequest::new(q.observations, rows, task, q.sampling, q.include_distribution, deadline);
    let (idle, pieces) = model.batcher.submit(request)?;
    Ok(Pending { model, task, deadline, rx, quick: idle && rows <= QUICK_ROWS, pieces, queued: Instant::now() })
}

impl Pending {
    /// Waits for the answer, up to the deadline; a query larger than a batch is queued piece by
    /// piece meanwhile, each after the previous one's answer.
    pub async fn wait(mut self) -> Result<Acted> {
        if self.quick {
            // A lone small request under light load is answered in microseconds. Polling for it
            // (yielding to every other task in between) keeps this async worker awake, which
            // saves the wake-up of a parked worker: a large share of a single client's latency.
            // Never under heavy load, where every yield would cost the worker an I/O poll.
            let until = Instant::now() + QUICK_POLL;
            while Instant::now() < until {
                match self.rx.try_recv() {
                    Ok(answer) => return self.acted(answer),
                    Err(tokio::sync::oneshot::error::TryRecvError::Empty) => tokio::task::yield_now().await,
                    Err(tokio::sync::oneshot::error::TryRecvError::Closed) => break,
                }
            }
        }
        loop {
            let answer = self.answer().await?;
            let Some(pieces) = self.pieces.as_mut() else { return self.acted(answer) };
            match self.model.batcher.next_piece(pieces, answer?)? {
                Some(rx) => self.rx = rx,
                None => {
                    let rows = self.pieces.take().map(Pieces::rows);
                    return self.acted(rows.ok_or_else(|| Error::Internal("pieces vanished".into())));
                }
            }
        }
    }

    /// The answer of the request (or piece) last queued, up to the deadline.
    async fn answer(&mut self) -> Result<Result<Rows>> {
        let answer = match self.deadline {
            Some(d) => tokio::time::timeout_at(d.into(), &mut self.rx)
                .await
                .map_err(|_| Error::DeadlineExceeded("waiting for inference"))?,
            None => (&mut self.rx).await,
        };
        answer.map_err(|_| Error::Internal("an inference thread dropped a request".into()))
    }

    fn acted(&self, answer: Result<Rows>) -> Result<Acted> {
        let rows = answer?;
        let task = &self.model.head.tasks[self.task];
        Ok(Acted {
            rows,
            version: self.model.version(),
            action_space: self.model.head.action_space,
            weights: task.w_hat.clone(),
            log_std: task.log_std.clone(),
        })
    }
}

/// Queues a query and waits for its actions.
pub async fn act(registry: &Registry, q: ActionQuery, deadline: Option<Instant>) -> Result<Acted> {
    submit(registry, q, deadline)?.wait().await
}
