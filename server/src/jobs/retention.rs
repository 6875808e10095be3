//! Growth of the job store: finished jobs are deleted with their history once
//! `--job-retention` has passed since they ended, at the start and every
//! `retention_check_every` (hourly), by a thread of the pool.
use std::sync::Arc;
use std::sync::atomic::Ordering;

use super::store::now_ms;
use super::{Jobs, lock};

impl Jobs {
    /// Deletes the finished jobs (SUCCEEDED, FAILED, CANCELLED) that ended more than the
    /// retention ago, from the store (with their state changes, progress history and
    /// checkpoints) and from memory; returns their ids. Nothing without a retention.
    pub fn delete_expired(&self) -> anyhow::Result<Vec<u64>> {
        let Some(keep) = self.config.retention else { return Ok(Vec::new()) };
        let before = now_ms().saturating_sub(i64::try_from(keep.as_millis()).unwrap_or(i64::MAX));
        let mut inner = lock(&self.inner);
        let ids = lock(&self.store).delete_finished_before(before)?;
        for id in &ids {
            inner.jobs.remove(id);
        }
        if !ids.is_empty() {
            self.count_states(&inner);
            tracing::info!(
                jobs = ids.len(),
                first = ids[0],
                last = ids[ids.len() - 1],
                "deleted finished jobs past their retention"
            );
        }
        Ok(ids)
    }

    /// The retention thread: [`delete_expired`](Self::delete_expired) now and then every
    /// `retention_check_every`, until the shutdown.
    pub(super) fn retention_loop(self: Arc<Self>) {
        loop {
            if let Err(e) = self.delete_expired() {
                tracing::warn!(error = %format!("{e:#}"), "cannot delete the finished jobs past their retention");
            }
            let inner = lock(&self.inner);
            let every = self.config.retention_check_every;
            let stopping = |_: &mut _| !self.shutting_down.load(Ordering::SeqCst);
            let (_inner, _) =
                self.retention_wake.wait_timeout_while(inner, every, stopping).unwrap_or_else(|e| e.into_inner());
            if self.shutting_down.load(Ordering::SeqCst) {
                return;
            }
        }
    }
}
