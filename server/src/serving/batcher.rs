//! Micro-batching of inference per model version, on dedicated threads (never on the async
//! workers).
//!
//! Requests queue their observation rows; a worker thread takes as many queued requests as fit
//! in `max_batch_rows`, runs every module once on the whole batch, and applies each request's
//! task weight vector to its own rows (so requests for different tasks share a batch).
//!
//! A request with more rows than `max_batch_rows` is queued in pieces of at most that many rows,
//! one after another: the next piece only once the previous one is answered ([`Batcher::submit`]
//! and [`Batcher::next_piece`]), so that one huge request cannot hold an inference thread while
//! small ones wait; they are served between its pieces. A seeded request's generator carries
//! over from piece to piece, so its actions are those of the request served whole.
//!
//! Batches form by themselves under load: whatever queued while a batch ran goes into the next.
//! A worker that finds the queue idle runs a request at once, with no added delay. Only when its
//! last batch held many requests (heavy concurrent load) does it linger, up to `max_queue_delay`
//! after the oldest request arrived, for as many requests as that batch had. Under light load an
//! idle worker spins briefly before it sleeps (see `BatchConfig::spin`).
use std::collections::VecDeque;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use prr_engine::env::Rng;
use prr_engine::space::{Action, ActionSpace};
use prr_engine::stack::{Distribution, Stack, combine, normalise};
use rand::SeedableRng;
use tokio::sync::oneshot;

use crate::config::check::{ConfigError, positive};
use crate::serving::error::{Error, Result};
use crate::telemetry::metrics::Metrics;

/// Default largest number of observation rows in one inference batch.
pub const DEFAULT_MAX_BATCH_ROWS: usize = 1024;
/// Default longest time, in microseconds, that a queued request waits for a batch to fill.
pub const DEFAULT_MAX_QUEUE_DELAY_US: u64 = 200;
/// Default number of observation rows an inference queue holds before refusing work.
pub const DEFAULT_QUEUE_CAPACITY_ROWS: usize = 65_536;
/// Default time, in microseconds, an idle inference thread spins before it sleeps.
pub const DEFAULT_INFERENCE_SPIN_US: u64 = 1000;
/// Default number of inference threads per model version.
pub const DEFAULT_INFERENCE_THREADS: usize = 1;
/// Most inference threads per model version.
const MAX_INFERENCE_THREADS: usize = 64;

/// How requests are batched for inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BatchConfig {
    /// Largest number of rows in a batch.
    pub max_batch_rows: usize,
    /// Longest wait for a batch to fill under load.
    pub max_queue_delay: Duration,
    /// Rows the queue holds before refusing work.
    pub queue_capacity_rows: usize,
    /// Inference threads per model version.
    pub inference_threads: usize,
    /// How long an idle inference thread spins before it sleeps.
    pub spin: Duration,
}

impl Default for BatchConfig {
    fn default() -> Self {
        BatchConfig {
            max_batch_rows: DEFAULT_MAX_BATCH_ROWS,
            max_queue_delay: Duration::from_micros(DEFAULT_MAX_QUEUE_DELAY_US),
            queue_capacity_rows: DEFAULT_QUEUE_CAPACITY_ROWS,
            inference_threads: DEFAULT_INFERENCE_THREADS,
            spin: Duration::from_micros(DEFAULT_INFERENCE_SPIN_US),
        }
    }
}

impl BatchConfig {
    /// The options as given (`None`: the default), checked: counts at least 1, at most 64
    /// inference threads.
    pub fn new(
        max_batch_rows: Option<usize>,
        max_queue_delay_us: Option<u64>,
        queue_capacity_rows: Option<usize>,
        inference_threads: Option<usize>,
        spin_us: Option<u64>,
    ) -> Result<Self, ConfigError> {
        let config = BatchConfig {
            max_batch_rows: positive("max_batch_rows", max_batch_rows, DEFAULT_MAX_BATCH_ROWS)?,
            max_queue_delay: Duration::from_micros(max_queue_delay_us.unwrap_or(DEFAULT_MAX_QUEUE_DELAY_US)),
            queue_capacity_rows: positive("queue_capacity_rows", queue_capacity_rows, DEFAULT_QUEUE_CAPACITY_ROWS)?,
            inference_threads: positive("inference_threads", inference_threads, DEFAULT_INFERENCE_THREADS)?,
            spin: Duration::from_micros(spin_us.unwrap_or(DEFAULT_INFERENCE_SPIN_US)),
        };
        if config.inference_threads > MAX_INFERENCE_THREADS {
            return Err(ConfigError(format!(
                "inference_threads is {}, at most {MAX_INFERENCE_THREADS}",
                config.inference_threads
            )));
        }
        Ok(config)
    }
}

/// One run of every module of a stack on a batch: per-module outputs `[batch][width]`, in module
/// order. Implemented by the ONNX Runtime session; tests may use a plain-Rust stand-in.
pub trait Inference {
    /// Runs `batch` observations (row-major).
    fn run(&mut self, obs: &[f32], batch: usize) -> prr_engine::Result<Vec<Vec<f32>>>;
}

impl Inference for prr_engine::runtime::StackSession {
    fn run(&mut self, obs: &[f32], batch: usize) -> prr_engine::Result<Vec<Vec<f32>>> {
        prr_engine::runtime::StackSession::run(self, obs, batch)
    }
}

/// How an action is chosen from its distribution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sampling {
    /// The most likely action.
    Greedy,
    /// A sample from a generator seeded with this value (rows drawn in order).
    Seeded(u64),
    /// A sample from the worker's entropy-seeded generator.
    Entropy,
}

/// A task's weights as serving applies them.
#[derive(Clone, Debug)]
pub struct TaskWeights {
    /// The task's name.
    pub name: String,
    /// The normalised weight vector `w_hat`, in module order.
    pub w_hat: Vec<f32>,
    /// Per-dimension log-std (continuous action spaces).
    pub log_std: Option<Vec<f32>>,
}

/// What turns module outputs into actions: the action space and every task's `w_hat`.
#[derive(Clone, Debug)]
pub struct Head {
    /// The action space.
    pub action_space: ActionSpace,
    /// Number of modules.
    pub modules: usize,
    /// Tasks in stack order.
    pub tasks: Vec<TaskWeights>,
}

impl Head {
    /// The head of a stack.
    pub fn new(stack: &Stack) -> Self {
        Head {
            action_space: stack.action_space,
            modules: stack.modules.len(),
            tasks: stack
                .tasks
                .iter()
                .map(|t| TaskWeights { name: t.name.clone(), w_hat: normalise(&t.weights), log_std: t.log_std.clone() })
                .collect(),
        }
    }

    /// Actions for `rows` rows starting at `first` of a batch's module outputs.
    fn act(&self, outputs: &[Vec<f32>], first: usize, request: &mut InferenceRequest, rng: &mut Rng) -> Rows {
        let width = self.action_space.output_size();
        let task = &self.tasks[request.task];
        let span = first * width..(first + request.rows) * width;
        let parts: Vec<&[f32]> = outputs.iter().map(|o| &o[span.clone()]).collect();
        let mut combined = vec![0.0; request.rows * width];
        combine(&task.w_hat, &parts, &mut combined);
        // A seeded request draws from its own generator: fresh from the seed, or where the
        // previous piece of the same request left it.
        let mut seeded = match request.sampling {
            Sampling::Seeded(seed) => Some(request.seeded.take().unwrap_or_else(|| Box::new(Rng::seed_from_u64(seed)))),
            Sampling::Greedy | Sampling::Entropy => None,
        };
        let rng = match seeded.as_deref_mut() {
            Some(own) => own,
            None => rng,
        };
        let no_std = Vec::new();
        let log_std = task.log_std.as_ref().unwrap_or(&no_std);
        let mut actions = Vec::with_capacity(request.rows);
        let mut log_probs = Vec::with_capacity(request.rows);
        for row in combined.chunks_exact(width) {
            let dist = match self.action_space {
                ActionSpace::Discrete { .. } => Distribution::Categorical { logits: row },
                ActionSpace::Continuous { .. } => Distribution::Gaussian { mean: row, log_std },
            };
            let action = match request.sampling {
                Sampling::Greedy => dist.mode(),
                Sampling::Seeded(_) | Sampling::Entropy => dist.sample(rng),
            };
            log_probs.push(dist.log_prob(&action));
            actions.push(action);
        }
        Rows { actions, log_probs, combined: request.include_distribution.then_some(combined), seeded }
    }
}

/// The answer to one request.
#[derive(Clone, Debug, PartialEq)]
pub struct Rows {
    /// One action per row.
    pub actions: Vec<Action>,
    /// log pi(action) per row.
    pub log_probs: Vec<f32>,
    /// The combined module outputs (logits or means), `[rows][width]`, when asked for.
    pub combined: Option<Vec<f32>>,
    /// A seeded request's generator after these rows: the next piece of the request goes on
    /// from it.
    pub seeded: Option<Box<Rng>>,
}

/// One request's rows, waiting for a batch.
pub struct InferenceRequest {
    /// `rows * observation_size` numbers, validated.
    pub obs: Vec<f32>,
    /// Number of rows.
    pub rows: usize,
    /// Index of the task in the head.
    pub task: usize,
    /// How actions are chosen.
    pub sampling: Sampling,
    /// Whether to return the combined outputs.
    pub include_distribution: bool,
    /// After this instant the answer is DEADLINE_EXCEEDED.
    pub deadline: Option<Instant>,
    /// The generator a seeded request's piece goes on from (`None`: fresh from the seed).
    seeded: Option<Box<Rng>>,
    enqueued: Instant,
    reply: oneshot::Sender<Result<Rows>>,
}

impl InferenceRequest {
    /// A request and the receiver of its answer.
    pub fn new(
        obs: Vec<f32>,
        rows: usize,
        task: usize,
        sampling: Sampling,
        include_distribution: bool,
        deadline: Option<Instant>,
    ) -> (InferenceRequest, oneshot::Receiver<Result<Rows>>) {
        let (reply, rx) = oneshot::channel();
        (
            InferenceRequest {
                obs,
                rows,
                task,
                sampling,
                include_distribution,
                deadline,
                seeded: None,
                enqueued: Instant::now(),
                reply,
            },
            rx,
        )
    }
}

struct State {
    requests: VecDeque<InferenceRequest>,
    rows: usize,
    closed: bool,
    /// Workers spinning for a first request (light load).
    spinning: usize,
    /// Workers asleep on the condition variable, waiting for a first request.
    idle: usize,
    /// Workers lingering for more requests, and the request count they wait for.
    lingering: usize,
    want: usize,
}

struct Shared {
    label: String,
    config: BatchConfig,
    state: Mutex<State>,
    /// `state.requests.len()`, readable without the lock by spinning workers.
    queued: AtomicUsize,
    wake: Condvar,
    metrics: Arc<Metrics>,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, State> {
        // A worker panic poisons nothing we cannot read: the queue stays consistent.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// The rest of a request larger than a batch, queued piece by piece (see [`Batcher::submit`]).
pub struct Pieces {
    /// Every row's observations.
    obs: Vec<f32>,
    /// Numbers per row.
    width: usize,
    /// Rows queued so far.
    done: usize,
    /// Rows in all.
    rows: usize,
    task: usize,
    sampling: Sampling,
    include_distribution: bool,
    deadline: Option<Instant>,
    /// The rows answered so far.
    answered: Rows,
}

impl Pieces {
    /// Every row's answer, once [`Batcher::next_piece`] returned `None`.
    pub fn rows(self) -> Rows {
        self.answered
    }
}

/// The queue and inference threads of one model version. Dropping it lets the threads finish
/// the queued work and exit.
pub struct Batcher {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for Batcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Batcher").field("label", &self.shared.label).field("threads", &self.threads.len()).finish()
    }
}

impl Batcher {
    /// Starts `config.inference_threads` workers, each building its own inference session with
    /// `make` on its own thread; blocks until all are ready (call it off the async workers).
    pub fn start<I, F>(label: String, head: Head, config: BatchConfig, metrics: Arc<Metrics>, make: F) -> Result<Self>
    where
        I: Inference + 'static,
        F: Fn() -> prr_engine::Result<I> + Send + Sync + 'static,
    {
        let shared = Arc::new(Shared {
            label: label.clone(),
            config,
            state: Mutex::new(State {
                requests: VecDeque::new(),
                rows: 0,
                closed: false,
                spinning: 0,
                idle: 0,
                lingering: 0,
                want: usize::MAX,
            }),
            queued: AtomicUsize::new(0),
            wake: Condvar::new(),
            metrics,
        });
        let (head, make) = (Arc::new(head), Arc::new(make));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let mut threads = Vec::new();
        for i in 0..config.inference_threads {
            let (mine, head, make, ready) = (shared.clone(), head.clone(), make.clone(), ready_tx.clone());
            let spawned = std::thread::Builder::new().name(format!("prrd-infer-{i}")).spawn(move || {
                let engine = match make() {
                    Ok(e) => {
                        let _ = ready.send(Ok(()));
                        e
                    }
                    Err(e) => {
                        let _ = ready.send(Err(e));
                        return;
                    }
                };
                drop(ready);
                // What built the session (a model's file bytes) is not needed any more.
                drop(make);
                worker(&mine, &head, engine);
            });
            match spawned {
                Ok(t) => threads.push(t),
                Err(e) => {
                    let batcher = Batcher { shared, threads };
                    drop(batcher);
                    return Err(Error::Internal(format!("cannot start an inference thread: {e}")));
                }
            }
        }
        drop(ready_tx);
        let batcher = Batcher { shared, threads };
        for _ in 0..batcher.threads.len() {
            match ready_rx.recv() {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return Err(Error::Engine(e)),
                Err(_) => return Err(Error::Internal(format!("{label}: an inference thread died at start"))),
            }
        }
        Ok(batcher)
    }

    /// Queues a request, or the first piece of one with more than `max_batch_rows` rows (then
    /// with the [`Pieces`] that [`Batcher::next_piece`] queues the rest from; the request's
    /// receiver gets the first piece's rows). RESOURCE_EXHAUSTED when the queue already holds its
    /// capacity of rows (a request always fits into an empty queue). Returns whether the request
    /// found the model lightly loaded (an empty queue and a spinning worker): it then runs at
    /// once, alone, and its answer comes within microseconds.
    pub fn submit(&self, mut request: InferenceRequest) -> Result<(bool, Option<Pieces>)> {
        let max = self.shared.config.max_batch_rows;
        if request.rows <= max {
            return Ok((self.queue(request)?, None));
        }
        let width = request.obs.len() / request.rows;
        let obs = std::mem::take(&mut request.obs);
        request.obs = obs[..max * width].to_vec();
        let pieces = Pieces {
            obs,
            width,
            done: max,
            rows: request.rows,
            task: request.task,
            sampling: request.sampling,
            include_distribution: request.include_distribution,
            deadline: request.deadline,
            answered: Rows { actions: Vec::new(), log_probs: Vec::new(), combined: None, seeded: None },
        };
        request.rows = max;
        Ok((self.queue(request)?, Some(pieces)))
    }

    /// Takes the answer to the last piece queued of `pieces`; queues the next piece (its
    /// receiver returned), or returns `None` when every row is answered ([`Pieces::rows`]).
    pub fn next_piece(&self, pieces: &mut Pieces, answer: Rows) -> Result<Option<oneshot::Receiver<Result<Rows>>>> {
        let got = &mut pieces.answered;
        got.actions.extend(answer.actions);
        got.log_probs.extend(answer.log_probs);
        if let Some(c) = answer.combined {
            got.combined.get_or_insert_with(Vec::new).extend(c);
        }
        got.seeded = answer.seeded;
        if pieces.done == pieces.rows {
            return Ok(None);
        }
        let rows = (pieces.rows - pieces.done).min(self.shared.config.max_batch_rows);
        let span = pieces.done * pieces.width..(pieces.done + rows) * pieces.width;
        let (mut request, rx) = InferenceRequest::new(
            pieces.obs[span].to_vec(),
            rows,
            pieces.task,
            pieces.sampling,
            pieces.include_distribution,
            pieces.deadline,
        );
        request.seeded = pieces.answered.seeded.take();
        pieces.done += rows;
        self.queue(request)?;
        Ok(Some(rx))
    }

    /// The largest number of rows in one batch.
    pub fn max_batch_rows(&self) -> usize {
        self.shared.config.max_batch_rows
    }

    fn queue(&self, request: InferenceRequest) -> Result<bool> {
        let s = &self.shared;
        let mut st = s.lock();
        if st.closed {
            return Err(Error::ShuttingDown);
        }
        if st.rows > 0 && st.rows + request.rows > s.config.queue_capacity_rows {
            return Err(Error::QueueFull { model: s.label.clone(), capacity: s.config.queue_capacity_rows });
        }
        st.rows += request.rows;
        st.requests.push_back(request);
        s.queued.store(st.requests.len(), Ordering::Release);
        let idle = st.spinning > 0 && st.requests.len() == 1;
        // Wake a worker only when it can act: one waiting for work, or one lingering whose
        // batch is now full enough. Spurious wake-ups cost a context switch each.
        if st.idle > 0 {
            s.wake.notify_one();
        } else if st.lingering > 0 && (st.requests.len() >= st.want || st.rows >= s.config.max_batch_rows) {
            s.wake.notify_all();
        }
        Ok(idle)
    }

    /// Rows waiting in the queue.
    pub fn queued_rows(&self) -> usize {
        self.shared.lock().rows
    }
}

impl Drop for Batcher {
    fn drop(&mut self) {
        self.shared.lock().closed = true;
        // Spinning workers look at `queued`; make them look at the lock.
        self.shared.queued.store(usize::MAX, Ordering::Release);
        self.shared.wake.notify_all();
        // The threads finish on their own; joining here could block an async worker.
    }
}

/// A worker spins for new work only after a batch of at most this many requests: light load,
/// where the CPU is there to spare and wake-ups dominate latency.
const SPIN_MAX_REQUESTS: usize = 2;
/// A worker lingers for its batch to fill only after a batch of at least this many requests:
/// below it, waiting costs more latency than the larger batch saves (measured on 2 cores).
const LINGER_MIN_REQUESTS: usize = 8;

fn worker<I: Inference>(shared: &Shared, head: &Head, mut engine: I) {
    let mut rng = Rng::from_os_rng();
    let mut batch: Vec<InferenceRequest> = Vec::new();
    let mut obs: Vec<f32> = Vec::new();
    let mut last_requests = 0usize;
    let max_rows = shared.config.max_batch_rows;
    let delay = shared.config.max_queue_delay;
    let spin = shared.config.spin;
    let mut last_end = Instant::now();
    loop {
        {
            let mut st = shared.lock();
            if st.requests.is_empty() {
                if !spin.is_zero() && last_requests <= SPIN_MAX_REQUESTS && !st.closed {
                    // Spin (yielding the core to anyone runnable) for a while before sleeping:
                    // waking a sleeping thread costs tens of microseconds on a VM, more than
                    // a small batch takes, so a lone client in a request loop never lets it
                    // sleep. Only under light load: under heavy load the spinning would take
                    // CPU from the threads that bring the requests.
                    st.spinning += 1;
                    drop(st);
                    let until = last_end + spin;
                    while shared.queued.load(Ordering::Acquire) == 0 && Instant::now() < until {
                        std::thread::yield_now();
                    }
                    st = shared.lock();
                    st.spinning -= 1;
                }
                while st.requests.is_empty() {
                    if st.closed {
                        return;
                    }
                    st.idle += 1;
                    st = shared.wake.wait(st).unwrap_or_else(|p| p.into_inner());
                    st.idle -= 1;
                }
            }
            if last_requests >= LINGER_MIN_REQUESTS && !delay.is_zero() {
                let until = st.requests.front().map_or_else(Instant::now, |j| j.enqueued) + delay;
                while st.requests.len() < last_requests && st.rows < max_rows && !st.closed {
                    let now = Instant::now();
                    if now >= until {
                        break;
                    }
                    st.lingering += 1;
                    st.want = st.want.min(last_requests);
                    st = shared.wake.wait_timeout(st, until - now).unwrap_or_else(|p| p.into_inner()).0;
                    st.lingering -= 1;
                    if st.lingering == 0 {
                        st.want = usize::MAX;
                    }
                }
            }
            let mut rows = 0;
            while let Some(front) = st.requests.front() {
                if !batch.is_empty() && rows + front.rows > max_rows {
                    break;
                }
                rows += front.rows;
                batch.extend(st.requests.pop_front());
            }
            st.rows -= rows;
            if !st.closed {
                shared.queued.store(st.requests.len(), Ordering::Release);
            }
        }
        last_requests = batch.len();
        run_batch(shared, head, &mut engine, &mut batch, &mut obs, &mut rng);
        last_end = Instant::now();
    }
}

fn run_batch<I: Inference>(
    shared: &Shared,
    head: &Head,
    engine: &mut I,
    batch: &mut Vec<InferenceRequest>,
    obs: &mut Vec<f32>,
    rng: &mut Rng,
) {
    let now = Instant::now();
    // Work nobody waits for any more is skipped: the caller went away or its deadline passed.
    for request in std::mem::take(batch) {
        if request.reply.is_closed() {
            continue;
        }
        if request.deadline.is_some_and(|d| d <= now) {
            let _ = request.reply.send(Err(Error::DeadlineExceeded("while queued for inference")));
            continue;
        }
        batch.push(request);
    }
    if batch.is_empty() {
        return;
    }
    obs.clear();
    let mut rows = 0;
    for request in batch.iter() {
        obs.extend_from_slice(&request.obs);
        rows += request.rows;
        shared.metrics.queue_wait.observe(now.duration_since(request.enqueued).as_secs_f64());
    }
    shared.metrics.batch_rows.observe(rows as f64);
    shared.metrics.batch_requests.observe(batch.len() as f64);
    shared.metrics.inference_batches.inc();
    let width = head.action_space.output_size();
    let outputs = engine.run(obs, rows).and_then(|outputs| {
        if outputs.len() != head.modules || outputs.iter().any(|o| o.len() != rows * width) {
            return Err(prr_engine::Error::Runtime(format!(
                "inference returned {} outputs of sizes {:?}, expected {} of {}",
                outputs.len(),
                outputs.iter().map(Vec::len).collect::<Vec<_>>(),
                head.modules,
                rows * width
            )));
        }
        Ok(outputs)
    });
    match outputs {
        Ok(outputs) => {
            let mut first = 0;
            for mut request in batch.drain(..) {
                let answer = head.act(&outputs, first, &mut request, rng);
                first += request.rows;
                let _ = request.reply.send(Ok(answer));
            }
        }
        Err(e) => {
            tracing::error!(model = %shared.label, rows, error = %e, "inference failed");
            for request in batch.drain(..) {
                let _ = request.reply.send(Err(Error::Internal(format!("{}: inference failed: {e}", shared.label))));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prr_engine::mlp::{Activation, Mlp};
    use prr_engine::stack::{Module, Task};

    /// The plain-Rust forward pass of the stack, standing in for ONNX Runtime.
    struct Plain(Arc<Stack>);

    impl Inference for Plain {
        fn run(&mut self, obs: &[f32], batch: usize) -> prr_engine::Result<Vec<Vec<f32>>> {
            Ok(self.0.module_outputs(obs, batch))
        }
    }

    fn stack() -> Stack {
        let mut rng = Rng::seed_from_u64(5);
        let mut s = Stack::new(3, ActionSpace::Discrete { n: 4 });
        s.tasks.push(Task { name: "a".into(), weights: vec![], log_std: None });
        s.tasks.push(Task { name: "b".into(), weights: vec![], log_std: None });
        for (i, id) in ["L0", "L1.1"].iter().enumerate() {
            s.push_module(Module {
                level: i as u32,
                id: id.to_string(),
                mask: vec!["a".into()],
                mlp: Mlp::orthogonal(&[3, 8, 4], 1.0, Activation::Tanh, &mut rng),
            });
        }
        s.tasks[0].weights = vec![1.0, 0.0];
        s.tasks[1].weights = vec![0.5, 1.0];
        s
    }

    fn batcher(config: BatchConfig) -> (Batcher, Arc<Stack>) {
        let s = Arc::new(stack());
        let s2 = s.clone();
        let b = Batcher::start("test".into(), Head::new(&s), config, Metrics::new(), move || Ok(Plain(s2.clone())))
            .unwrap();
        (b, s)
    }

    #[test]
    fn rows_of_different_tasks_in_one_batch_get_their_own_weights() {
        let config = BatchConfig { max_queue_delay: Duration::from_millis(50), ..BatchConfig::default() };
        let (b, s) = batcher(config);
        let obs = [0.1f32, -0.4, 0.9, 0.3, 0.2, -0.7];
        let mut rxs = Vec::new();
        for task in [0, 1, 0, 1] {
            let (request, rx) = InferenceRequest::new(obs.to_vec(), 2, task, Sampling::Greedy, true, None);
            b.submit(request).unwrap();
            rxs.push((task, rx));
        }
        for (task, rx) in rxs {
            let rows = rx.blocking_recv().unwrap().unwrap();
            let want = s.forward(&s.tasks[task].name, &obs, 2).unwrap();
            let got = rows.combined.unwrap();
            assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6), "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn same_seed_same_actions() {
        let (b, _) = batcher(BatchConfig::default());
        let obs: Vec<f32> = (0..60).map(|i| (i as f32 * 0.37).sin()).collect();
        let run = |seed| {
            let (request, rx) = InferenceRequest::new(obs.clone(), 20, 1, Sampling::Seeded(seed), false, None);
            b.submit(request).unwrap();
            rx.blocking_recv().unwrap().unwrap()
        };
        let (x, y, z) = (run(9), run(9), run(10));
        assert_eq!(x, y);
        assert_ne!(x.actions, z.actions);
    }

    /// Inference that signals when a batch starts and waits for permission to finish.
    struct Gate {
        entered: std::sync::mpsc::Sender<()>,
        release: Arc<Mutex<std::sync::mpsc::Receiver<()>>>,
    }

    impl Inference for Gate {
        fn run(&mut self, _obs: &[f32], batch: usize) -> prr_engine::Result<Vec<Vec<f32>>> {
            let _ = self.entered.send(());
            let _ = self.release.lock().unwrap().recv();
            Ok(vec![vec![0.0; batch * 4]; 2])
        }
    }

    #[test]
    fn a_full_queue_is_refused() {
        let (entered_tx, entered) = std::sync::mpsc::channel();
        let (release, release_rx) = std::sync::mpsc::channel();
        let release_rx = Arc::new(Mutex::new(release_rx));
        let config = BatchConfig { queue_capacity_rows: 4, ..BatchConfig::default() };
        let b = Batcher::start("test".into(), Head::new(&stack()), config, Metrics::new(), move || {
            Ok(Gate { entered: entered_tx.clone(), release: release_rx.clone() })
        })
        .unwrap();
        let request = || InferenceRequest::new(vec![0.0; 3], 1, 0, Sampling::Entropy, false, None);
        let (first, first_rx) = request();
        b.submit(first).unwrap();
        entered.recv().unwrap();
        let mut queued = Vec::new();
        for _ in 0..4 {
            let (j, rx) = request();
            b.submit(j).unwrap();
            queued.push(rx);
        }
        assert!(matches!(b.submit(request().0), Err(Error::QueueFull { capacity: 4, .. })));
        for _ in 0..2 {
            release.send(()).unwrap();
        }
        assert_eq!(first_rx.blocking_recv().unwrap().unwrap().actions.len(), 1);
        for rx in queued {
            assert_eq!(rx.blocking_recv().unwrap().unwrap().actions.len(), 1);
        }
    }

    /// Queues `request` and waits for all of its rows, piece after piece.
    fn answer_whole(b: &Batcher, request: InferenceRequest, rx: oneshot::Receiver<Result<Rows>>) -> Rows {
        let (_, mut pieces) = b.submit(request).unwrap();
        let mut rx = rx;
        loop {
            let answer = rx.blocking_recv().unwrap().unwrap();
            let Some(p) = pieces.as_mut() else { return answer };
            match b.next_piece(p, answer).unwrap() {
                Some(next) => rx = next,
                None => return pieces.take().unwrap().rows(),
            }
        }
    }

    #[test]
    fn a_split_request_answers_as_the_whole_request() {
        let (whole, _) = batcher(BatchConfig::default());
        let (split, _) = batcher(BatchConfig { max_batch_rows: 7, ..BatchConfig::default() });
        let rows = 45;
        let obs: Vec<f32> = (0..rows * 3).map(|i| (i as f32 * 0.61).cos()).collect();
        for sampling in [Sampling::Seeded(3), Sampling::Greedy, Sampling::Seeded(4)] {
            let ask = |b: &Batcher| {
                let (request, rx) = InferenceRequest::new(obs.clone(), rows, 1, sampling, true, None);
                answer_whole(b, request, rx)
            };
            let (a, b) = (ask(&whole), ask(&split));
            assert_eq!(a.actions.len(), rows);
            assert_eq!(a.combined.as_ref().map(Vec::len), Some(rows * 4));
            // Actions, log-probabilities, distributions, and the generator's state after them.
            assert_eq!(a, b, "{sampling:?}");
        }
        // Seeded rows asked for in pieces by the caller restart the generator each time: not
        // the same draws (this is what the split must not do).
        let (first, rx) = InferenceRequest::new(obs[..21].to_vec(), 7, 1, Sampling::Seeded(3), false, None);
        let first = answer_whole(&whole, first, rx);
        let (second, rx) = InferenceRequest::new(obs[21..42].to_vec(), 7, 1, Sampling::Seeded(3), false, None);
        let second = answer_whole(&whole, second, rx);
        let (all, rx) = InferenceRequest::new(obs.clone(), rows, 1, Sampling::Seeded(3), false, None);
        let all = answer_whole(&split, all, rx);
        assert_eq!(all.actions[..7], first.actions[..]);
        assert_eq!(first.log_probs.len() + second.log_probs.len(), 14);
    }

    /// Inference that records each batch's rows and waits for permission to finish.
    struct Recording {
        batches: Arc<Mutex<Vec<usize>>>,
        entered: std::sync::mpsc::Sender<()>,
        release: Arc<Mutex<std::sync::mpsc::Receiver<()>>>,
    }

    impl Inference for Recording {
        fn run(&mut self, _obs: &[f32], batch: usize) -> prr_engine::Result<Vec<Vec<f32>>> {
            self.batches.lock().unwrap().push(batch);
            let _ = self.entered.send(());
            let _ = self.release.lock().unwrap().recv();
            Ok(vec![vec![0.0; batch * 4]; 2])
        }
    }

    #[test]
    fn small_requests_are_served_between_the_pieces_of_a_big_one() {
        let (entered_tx, entered) = std::sync::mpsc::channel();
        let (release, release_rx) = std::sync::mpsc::channel();
        let (release_rx, batches) = (Arc::new(Mutex::new(release_rx)), Arc::new(Mutex::new(Vec::new())));
        let config = BatchConfig { max_batch_rows: 10, spin: Duration::ZERO, ..BatchConfig::default() };
        let recorded = batches.clone();
        let b = Arc::new(
            Batcher::start("test".into(), Head::new(&stack()), config, Metrics::new(), move || {
                Ok(Recording { batches: recorded.clone(), entered: entered_tx.clone(), release: release_rx.clone() })
            })
            .unwrap(),
        );
        // A request of 35 rows: pieces of 10, 10, 10 and 5.
        let big = {
            let b = b.clone();
            std::thread::spawn(move || {
                let (request, rx) = InferenceRequest::new(vec![0.5; 35 * 3], 35, 0, Sampling::Greedy, false, None);
                answer_whole(&b, request, rx)
            })
        };
        entered.recv().unwrap();
        // While its first piece runs, two small requests arrive.
        let mut small = Vec::new();
        for _ in 0..2 {
            let (request, rx) = InferenceRequest::new(vec![0.1; 3], 1, 1, Sampling::Greedy, false, None);
            b.submit(request).unwrap();
            small.push(rx);
        }
        release.send(()).unwrap();
        // The small ones come next, in one batch, before the big request's second piece.
        entered.recv().unwrap();
        release.send(()).unwrap();
        for rx in small {
            assert_eq!(rx.blocking_recv().unwrap().unwrap().actions.len(), 1);
        }
        for _ in 0..3 {
            entered.recv().unwrap();
            release.send(()).unwrap();
        }
        assert_eq!(big.join().unwrap().actions.len(), 35);
        assert_eq!(*batches.lock().unwrap(), vec![10, 2, 10, 10, 5]);
    }

    /// The plain forward pass, counting its runs.
    struct Counting(Plain, Arc<AtomicUsize>);

    impl Inference for Counting {
        fn run(&mut self, obs: &[f32], batch: usize) -> prr_engine::Result<Vec<Vec<f32>>> {
            self.1.fetch_add(1, Ordering::SeqCst);
            self.0.run(obs, batch)
        }
    }

    #[test]
    fn expired_deadline_is_answered_without_inference() {
        let s = Arc::new(stack());
        let runs = Arc::new(AtomicUsize::new(0));
        let metrics = Metrics::new();
        let (s2, runs2) = (s.clone(), runs.clone());
        let b = Batcher::start("test".into(), Head::new(&s), BatchConfig::default(), metrics.clone(), move || {
            Ok(Counting(Plain(s2.clone()), runs2.clone()))
        })
        .unwrap();
        let past = Instant::now() - Duration::from_millis(1);
        let (request, rx) = InferenceRequest::new(vec![0.0; 3], 1, 0, Sampling::Greedy, false, Some(past));
        b.submit(request).unwrap();
        assert!(matches!(rx.blocking_recv().unwrap(), Err(Error::DeadlineExceeded(_))));
        assert_eq!(runs.load(Ordering::SeqCst), 0, "no inference ran for the expired request");
        assert_eq!(metrics.inference_batches.get(), 0, "no inference batch was counted");
        // The counters do count: a live request runs once.
        let (request, rx) = InferenceRequest::new(vec![0.0; 3], 1, 0, Sampling::Greedy, false, None);
        b.submit(request).unwrap();
        assert_eq!(rx.blocking_recv().unwrap().unwrap().actions.len(), 1);
        assert_eq!((runs.load(Ordering::SeqCst), metrics.inference_batches.get()), (1, 1));
    }
}
