//! The job store: one SQLite database (`jobs.sqlite3` in the daemon's data folder) with the jobs,
//! their state changes, their progress history and the latest checkpoint of each job that has not
//! succeeded.
//!
//! Every write is one transaction in WAL mode with `synchronous = FULL`, so a `kill -9` (or a
//! power cut) at any moment leaves the last committed state: no job record is lost or torn.
use std::path::Path;

use anyhow::Context as _;
use prr_engine::stack::Stack;
use prr_proto::job_state;
use rusqlite::{Connection, OptionalExtension, params};
use serde::{Deserialize, Serialize};

use super::progress::JobProgress;
use super::spec::JobSpec;

/// Where a job is; declared in the order of `prr.v1.JobState` (whose name table this uses).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum State {
    /// Waiting for a slot of the pool.
    Queued,
    /// Training.
    Running,
    /// Finished, with a model version written.
    Succeeded,
    /// Stopped by an error.
    Failed,
    /// Cancelled.
    Cancelled,
    /// Not run again until an operator resumes it: the daemon stopped during too many of its
    /// runs in a row without a checkpoint between them (`held_reason` says so).
    Held,
}

impl State {
    /// Every state, in order.
    pub const ALL: [State; 6] =
        [State::Queued, State::Running, State::Succeeded, State::Failed, State::Cancelled, State::Held];

    /// The state's name: stored in the database, the label of the jobs metric.
    pub fn as_str(self) -> &'static str {
        job_state::NAMES[self as usize].1
    }

    fn parse(s: &str) -> anyhow::Result<State> {
        match job_state::NAMES.iter().position(|(_, name)| *name == s) {
            Some(i) => Ok(State::ALL[i]),
            None => anyhow::bail!("unknown job state `{s}` in the job store"),
        }
    }

    /// Whether games may attach to the job (it is queued or running).
    pub fn takes_games(self) -> bool {
        matches!(self, State::Queued | State::Running)
    }

    /// Whether the job has ended (and will not change again).
    pub fn is_final(self) -> bool {
        matches!(self, State::Succeeded | State::Failed | State::Cancelled)
    }
}

/// One job as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct JobRecord {
    /// Its id.
    pub id: u64,
    /// What it does.
    pub spec: JobSpec,
    /// Where it is.
    pub state: State,
    /// Its latest progress.
    pub progress: Option<JobProgress>,
    /// Why it failed.
    pub error: String,
    /// The model it writes (set just before the version is written).
    pub result_model: String,
    /// The version it writes (set just before it is written; 0 before).
    pub result_version: u32,
    /// Submission time, ms since the Unix epoch.
    pub created_ms: i64,
    /// Last start, ms since the Unix epoch.
    pub started_ms: Option<i64>,
    /// End, ms since the Unix epoch.
    pub finished_ms: Option<i64>,
    /// Resumptions from a checkpoint after a restart.
    pub resumes: u32,
    /// Runs started in a row without progress: each run start counts one, and a checkpoint
    /// (progress), a clean end or a resume by an operator resets it. Recovery holds a job whose
    /// count reaches `--job-max-restarts`, and delays the resume of any other by its count.
    pub restarts: u32,
    /// Why the job is HELD (empty in every other state).
    pub held_reason: String,
    /// Mean return of the last 100 episodes at the end.
    pub final_return: Option<f32>,
    /// Greedy and sampled evaluation of each task the job trained, at its end.
    pub evaluations: Vec<TaskEvaluation>,
}

/// The evaluation of one trained task at the end of a job ([`prr_engine::evaluate`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TaskEvaluation {
    /// The task.
    pub task: String,
    /// Mean return with the most likely action.
    pub greedy: f64,
    /// Mean return with sampled actions.
    pub sampled: f64,
    /// Episodes each.
    pub episodes: u64,
}

/// A job's checkpoint: the phase it is in, the stack built by the phases before it, and the PPO
/// state of the phase (none at a phase boundary).
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// The phase to continue.
    pub phase: u32,
    /// The stack of the finished phases (acquisitions only).
    pub stack: Option<Stack>,
    /// `ppo::Checkpoint::to_bytes` of the phase, if it had started.
    pub ppo: Option<Vec<u8>>,
}

/// Most progress reports the history holds per job, whatever the job's length.
pub const MAX_PROGRESS_ROWS: u64 = 1000;

/// The job store.
pub struct Store {
    db: Connection,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    kind TEXT NOT NULL,
    spec TEXT NOT NULL,
    state TEXT NOT NULL,
    progress TEXT,
    error TEXT NOT NULL DEFAULT '',
    result_model TEXT NOT NULL DEFAULT '',
    result_version INTEGER NOT NULL DEFAULT 0,
    created_ms INTEGER NOT NULL,
    started_ms INTEGER,
    finished_ms INTEGER,
    resumes INTEGER NOT NULL DEFAULT 0,
    final_return REAL,
    restarts INTEGER NOT NULL DEFAULT 0,
    evaluations TEXT NOT NULL DEFAULT '[]',
    held_reason TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS job_events (
    job_id INTEGER NOT NULL REFERENCES jobs(id),
    at_ms INTEGER NOT NULL,
    state TEXT NOT NULL,
    message TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS job_events_by_job ON job_events(job_id);
CREATE TABLE IF NOT EXISTS job_progress (
    job_id INTEGER NOT NULL REFERENCES jobs(id),
    at_ms INTEGER NOT NULL,
    progress TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS job_progress_by_job ON job_progress(job_id);
CREATE TABLE IF NOT EXISTS checkpoints (
    job_id INTEGER PRIMARY KEY REFERENCES jobs(id),
    at_ms INTEGER NOT NULL,
    phase INTEGER NOT NULL,
    stack TEXT,
    ppo BLOB
);
";

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as i64)
}

/// Columns added after the first release, for stores that an older prrd created.
const ADDED_COLUMNS: [(&str, &str); 3] = [
    ("restarts", "INTEGER NOT NULL DEFAULT 0"),
    ("evaluations", "TEXT NOT NULL DEFAULT '[]'"),
    ("held_reason", "TEXT NOT NULL DEFAULT ''"),
];

fn add_missing_columns(db: &Connection) -> anyhow::Result<()> {
    let mut q = db.prepare("SELECT name FROM pragma_table_info('jobs')")?;
    let have: Vec<String> = q.query_map([], |r| r.get(0))?.collect::<Result<_, _>>()?;
    for (name, decl) in ADDED_COLUMNS {
        if !have.iter().any(|h| h == name) {
            db.execute_batch(&format!("ALTER TABLE jobs ADD COLUMN {name} {decl}"))?;
        }
    }
    Ok(())
}

impl Store {
    /// Opens (creating if needed) the store at `path`.
    pub fn open(path: &Path) -> anyhow::Result<Store> {
        let db = Connection::open(path).with_context(|| format!("opening the job store {}", path.display()))?;
        db.pragma_update(None, "journal_mode", "WAL")?;
        db.pragma_update(None, "synchronous", "FULL")?;
        db.pragma_update(None, "foreign_keys", "ON")?;
        db.busy_timeout(std::time::Duration::from_secs(5))?;
        db.execute_batch(SCHEMA).with_context(|| format!("creating the tables of {}", path.display()))?;
        add_missing_columns(&db).with_context(|| format!("upgrading the tables of {}", path.display()))?;
        Ok(Store { db })
    }

    /// Adds a queued job; returns its id.
    pub fn insert(&mut self, spec: &JobSpec, created_ms: i64) -> anyhow::Result<u64> {
        let tx = self.db.transaction()?;
        tx.execute(
            "INSERT INTO jobs (kind, spec, state, created_ms) VALUES (?1, ?2, ?3, ?4)",
            params![
                serde_json::to_string(&spec.kind)?,
                serde_json::to_string(spec)?,
                State::Queued.as_str(),
                created_ms
            ],
        )?;
        let id = tx.last_insert_rowid();
        tx.execute(
            "INSERT INTO job_events (job_id, at_ms, state, message) VALUES (?1, ?2, ?3, 'submitted')",
            params![id, created_ms, State::Queued.as_str()],
        )?;
        tx.commit()?;
        Ok(id as u64)
    }

    /// Writes the job's mutable fields, and a state-change event if `event` is given, in one
    /// transaction. SUCCEEDED also drops the job's checkpoint; every other state keeps it (a
    /// FAILED or CANCELLED job's goes with the job, at its retention).
    pub fn update(&mut self, job: &JobRecord, event: Option<&str>) -> anyhow::Result<()> {
        let tx = self.db.transaction()?;
        let progress = job.progress.as_ref().map(serde_json::to_string).transpose()?;
        let evaluations = serde_json::to_string(&job.evaluations)?;
        let changed = tx.execute(
            "UPDATE jobs SET state = ?2, progress = ?3, error = ?4, result_model = ?5, result_version = ?6,
             started_ms = ?7, finished_ms = ?8, resumes = ?9, final_return = ?10, restarts = ?11,
             evaluations = ?12, held_reason = ?13 WHERE id = ?1",
            params![
                job.id as i64,
                job.state.as_str(),
                progress,
                job.error,
                job.result_model,
                job.result_version,
                job.started_ms,
                job.finished_ms,
                job.resumes,
                job.final_return,
                job.restarts,
                evaluations,
                job.held_reason
            ],
        )?;
        anyhow::ensure!(changed == 1, "job {} is not in the job store", job.id);
        if let Some(message) = event {
            tx.execute(
                "INSERT INTO job_events (job_id, at_ms, state, message) VALUES (?1, ?2, ?3, ?4)",
                params![job.id as i64, now_ms(), job.state.as_str(), message],
            )?;
        }
        if job.state == State::Succeeded {
            tx.execute("DELETE FROM checkpoints WHERE job_id = ?1", params![job.id as i64])?;
        }
        tx.commit()?;
        Ok(())
    }

    /// Appends a progress report to the job's history and makes it the latest. The history
    /// holds at most [`MAX_PROGRESS_ROWS`] reports per job: one more thins it to every other
    /// report (the latest kept), and the answer is then `true` (the caller should report half
    /// as often from then on, so that the history stays evenly spaced).
    pub fn add_progress(&mut self, id: u64, p: &JobProgress) -> anyhow::Result<bool> {
        let json = serde_json::to_string(p)?;
        let tx = self.db.transaction()?;
        tx.execute(
            "INSERT INTO job_progress (job_id, at_ms, progress) VALUES (?1, ?2, ?3)",
            params![id as i64, now_ms(), json],
        )?;
        tx.execute("UPDATE jobs SET progress = ?2 WHERE id = ?1", params![id as i64, json])?;
        let rows: i64 =
            tx.query_row("SELECT COUNT(*) FROM job_progress WHERE job_id = ?1", params![id as i64], |r| r.get(0))?;
        let thinned = rows as u64 > MAX_PROGRESS_ROWS;
        if thinned {
            tx.execute(
                "DELETE FROM job_progress WHERE rowid IN (SELECT rowid FROM (SELECT rowid, \
                 ROW_NUMBER() OVER (ORDER BY rowid) AS n FROM job_progress WHERE job_id = ?1) \
                 WHERE n % 2 = 0 AND n < ?2)",
                params![id as i64, rows],
            )?;
        }
        tx.commit()?;
        Ok(thinned)
    }

    /// Deletes finished jobs (SUCCEEDED, FAILED, CANCELLED) that ended before `before_ms` (ms
    /// since the epoch; a job without an end time counts from its submission), with their
    /// state changes, progress history and checkpoints; returns their ids.
    pub fn delete_finished_before(&mut self, before_ms: i64) -> anyhow::Result<Vec<u64>> {
        let tx = self.db.transaction()?;
        let ids: Vec<i64> = {
            let mut q = tx.prepare(
                "SELECT id FROM jobs WHERE state IN (?1, ?2, ?3) AND COALESCE(finished_ms, created_ms) < ?4 ORDER BY id",
            )?;
            let finals = [State::Succeeded, State::Failed, State::Cancelled].map(State::as_str);
            let rows = q.query_map(params![finals[0], finals[1], finals[2], before_ms], |r| r.get(0))?;
            rows.collect::<Result<_, _>>()?
        };
        for id in &ids {
            for table in ["job_events", "job_progress", "checkpoints"] {
                tx.execute(&format!("DELETE FROM {table} WHERE job_id = ?1"), params![id])?;
            }
            tx.execute("DELETE FROM jobs WHERE id = ?1", params![id])?;
        }
        tx.commit()?;
        Ok(ids.into_iter().map(|id| id as u64).collect())
    }

    /// Replaces the job's checkpoint and, in the same transaction, resets its `restarts`: a
    /// checkpoint is progress (a run checkpoints after an update, never at its start).
    pub fn save_checkpoint(&mut self, id: u64, c: &Checkpoint) -> anyhow::Result<()> {
        let stack = c.stack.as_ref().map(serde_json::to_string).transpose()?;
        let tx = self.db.transaction()?;
        tx.execute(
            "INSERT INTO checkpoints (job_id, at_ms, phase, stack, ppo) VALUES (?1, ?2, ?3, ?4, ?5)
             ON CONFLICT(job_id) DO UPDATE SET at_ms = ?2, phase = ?3, stack = ?4, ppo = ?5",
            params![id as i64, now_ms(), c.phase, stack, c.ppo],
        )?;
        tx.execute("UPDATE jobs SET restarts = 0 WHERE id = ?1", params![id as i64])?;
        tx.commit()?;
        Ok(())
    }

    /// The job's checkpoint, if it has one.
    pub fn checkpoint(&self, id: u64) -> anyhow::Result<Option<Checkpoint>> {
        let row = self
            .db
            .query_row("SELECT phase, stack, ppo FROM checkpoints WHERE job_id = ?1", params![id as i64], |r| {
                Ok((r.get::<_, u32>(0)?, r.get::<_, Option<String>>(1)?, r.get::<_, Option<Vec<u8>>>(2)?))
            })
            .optional()?;
        row.map(|(phase, stack, ppo)| {
            let stack = stack.map(|s| serde_json::from_str(&s)).transpose().context("a checkpoint's stack")?;
            Ok(Checkpoint { phase, stack, ppo })
        })
        .transpose()
    }

    /// Every job, by id.
    pub fn jobs(&self) -> anyhow::Result<Vec<JobRecord>> {
        let mut q = self.db.prepare(
            "SELECT id, spec, state, progress, error, result_model, result_version, created_ms, started_ms,
             finished_ms, resumes, final_return, restarts, evaluations, held_reason FROM jobs ORDER BY id",
        )?;
        let rows = q.query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, String>(1)?,
                r.get::<_, String>(2)?,
                r.get::<_, Option<String>>(3)?,
                r.get::<_, String>(4)?,
                r.get::<_, String>(5)?,
                r.get::<_, u32>(6)?,
                r.get::<_, i64>(7)?,
                r.get::<_, Option<i64>>(8)?,
                r.get::<_, Option<i64>>(9)?,
                r.get::<_, u32>(10)?,
                r.get::<_, Option<f64>>(11)?,
                r.get::<_, u32>(12)?,
                r.get::<_, String>(13)?,
                r.get::<_, String>(14)?,
            ))
        })?;
        let mut out = Vec::new();
        for row in rows {
            let (
                id,
                spec,
                state,
                progress,
                error,
                result_model,
                result_version,
                created_ms,
                started_ms,
                finished_ms,
                resumes,
                fr,
                restarts,
                evaluations,
                held_reason,
            ) = row?;
            out.push(JobRecord {
                id: id as u64,
                spec: serde_json::from_str(&spec).with_context(|| format!("job {id}'s spec"))?,
                state: State::parse(&state)?,
                progress: progress
                    .map(|p| serde_json::from_str(&p))
                    .transpose()
                    .with_context(|| format!("job {id}'s progress"))?,
                error,
                result_model,
                result_version,
                created_ms,
                started_ms,
                finished_ms,
                resumes,
                final_return: fr.map(|x| x as f32),
                restarts,
                evaluations: serde_json::from_str(&evaluations).with_context(|| format!("job {id}'s evaluations"))?,
                held_reason,
            });
        }
        Ok(out)
    }

    /// The job's state changes: (ms since the epoch, state, message), oldest first.
    pub fn events(&self, id: u64) -> anyhow::Result<Vec<(i64, String, String)>> {
        let mut q = self.db.prepare("SELECT at_ms, state, message FROM job_events WHERE job_id = ?1 ORDER BY rowid")?;
        let rows = q.query_map(params![id as i64], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }

    /// How many progress reports the job's history holds.
    pub fn progress_count(&self, id: u64) -> anyhow::Result<u64> {
        Ok(self.db.query_row("SELECT COUNT(*) FROM job_progress WHERE job_id = ?1", params![id as i64], |r| {
            r.get::<_, i64>(0)
        })? as u64)
    }
}
