//! After a restart: what a job found RUNNING becomes ([`recover`]), the note by which a job's
//! written version is recognised ([`job_note`]), and the removal of saves a crash cut short
//! ([`remove_stale_tmp`]).
use std::path::Path;

use prr_engine::algo::TransferKind;
use prr_engine::artifact;

use super::spec::{JobSpec, Kind};
use super::store::{JobRecord, State, Store, now_ms};

/// The note a job leaves in its model's provenance; recovery looks for it.
pub(super) fn job_note(id: u64, spec: &JobSpec) -> String {
    let what = match spec.kind {
        Kind::Acquire => "acquisition (Algorithm 2)".to_string(),
        Kind::Transfer(k) => {
            let method = match k {
                TransferKind::Residual => "residual transfer (Algorithm 3)",
                TransferKind::WeightsOnly => "weights-only transfer",
                TransferKind::FinetuneL0 => "L0-only baseline",
                TransferKind::Scratch => "PPO-from-scratch baseline",
            };
            let base = if spec.base_model.is_empty() {
                String::new()
            } else {
                format!(" from {} version {}", spec.base_model, spec.base_version)
            };
            format!("{method}{base}")
        }
    };
    format!("prrd job {id}: {what}")
}

/// Removes the `.tmp-<version>-<pid>-<nanos>` folders that a save interrupted by a crash left
/// under `<models>/<name>/`: those whose writing process is gone. Never a version folder.
pub(super) fn remove_stale_tmp(models_root: &Path) {
    // Every model folder, not only those with a version (`artifact::names`): the first save of
    // a new model (ACQUIRE) leaves its `.tmp-*` in a folder that has none (found by the kill -9
    // campaign, tests/tests/campaign.rs).
    let Ok(folders) = std::fs::read_dir(models_root) else { return };
    let names = folders.flatten().filter(|e| e.path().is_dir()).filter_map(|e| e.file_name().into_string().ok());
    for name in names.filter(|n| artifact::validate_name(n).is_ok()) {
        let Ok(entries) = std::fs::read_dir(models_root.join(&name)) else { continue };
        for entry in entries.flatten() {
            let file_name = entry.file_name().to_string_lossy().into_owned();
            let Some(rest) = file_name.strip_prefix(artifact::TMP_PREFIX) else { continue };
            let pid = rest.split('-').nth(1).and_then(|p| p.parse::<u32>().ok());
            let alive = pid.is_none_or(|p| Path::new(&format!("/proc/{p}")).exists());
            if !alive {
                match std::fs::remove_dir_all(entry.path()) {
                    Ok(()) => tracing::info!(path = %entry.path().display(), "removed an interrupted save"),
                    Err(e) => {
                        tracing::warn!(path = %entry.path().display(), error = %e, "cannot remove an interrupted save")
                    }
                }
            }
        }
    }
}

/// A job found RUNNING at start: the daemon stopped while it ran. If its model version was
/// already written, it is done; if the daemon stopped during `max_restarts` of its runs in a row
/// without a checkpoint between them, it is HELD (a poison job must not crash-loop the daemon,
/// and its checkpoint stays for [`Jobs::resume`](super::Jobs::resume)); otherwise it is queued
/// again to resume from its checkpoint (after a backoff when that run made no progress).
pub(super) fn recover(
    store: &mut Store,
    models_root: &Path,
    record: &mut JobRecord,
    max_restarts: u32,
) -> anyhow::Result<()> {
    // The games of the run before are gone with it.
    super::remote::no_games(record);
    if record.result_version > 0 {
        // The number stored is the one the job meant to write; a publish to a repository may
        // have taken a later one (another writer had it), which the mirror holds after its sync.
        let note = job_note(record.id, &record.spec);
        let written = artifact::versions(models_root, &record.result_model)
            .unwrap_or_default()
            .into_iter()
            .filter(|v| *v >= record.result_version)
            .find(|v| {
                let dir = artifact::version_dir(models_root, &record.result_model, *v);
                artifact::read_manifest(&dir).is_ok_and(|m| m.provenance.notes == note)
            });
        if let Some(version) = written {
            record.result_version = version;
            record.state = State::Succeeded;
            record.finished_ms = Some(now_ms());
            store.update(record, Some("succeeded (its model version was written before the restart)"))?;
            tracing::info!(job = record.id, model = %record.result_model, version = record.result_version, "job had finished before the restart");
            return Ok(());
        }
        record.result_model.clear();
        record.result_version = 0;
    }
    if record.restarts >= max_restarts {
        record.state = State::Held;
        record.held_reason = format!(
            "the daemon stopped during {} runs of this job in a row, with no checkpoint between them \
             (--job-max-restarts {max_restarts}); its checkpoint is kept: `prrctl jobs resume {}` runs it again",
            record.restarts, record.id
        );
        store.update(record, Some("held: the daemon stopped during too many runs in a row without progress"))?;
        tracing::warn!(
            job = record.id,
            restarts = record.restarts,
            "job held: too many runs in a row without progress"
        );
        return Ok(());
    }
    let checkpoint = store.checkpoint(record.id)?;
    record.state = State::Queued;
    record.resumes += u32::from(checkpoint.is_some());
    let event = match &checkpoint {
        Some(c) => format!("queued after a restart; resumes from its checkpoint in phase {}", c.phase),
        None => "queued after a restart; starts over (no checkpoint yet)".to_string(),
    };
    store.update(record, Some(&event))?;
    tracing::info!(job = record.id, "{event}");
    Ok(())
}
