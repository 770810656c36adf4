//! Retention: finished jobs and their files are removed once they are older
//! than `--retention` (default 7 days). The inputs and results are patient
//! anatomy; keeping them forever is neither needed nor safe.

use super::worker::{blocking, Shared};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// Jobs removed per sweep at most (one sweep must not hold the writer long).
const BATCH: usize = 500;

/// How often the sweep runs: a tenth of the retention, between 1 s and a minute.
pub fn sweep_interval(retention: Duration) -> Duration {
    (retention / 10).clamp(Duration::from_secs(1), Duration::from_secs(60))
}

/// With a shared store, what replicas leave behind while they run: uploads
/// cut short and job directories without a row (an admission whose answer
/// was lost keeps its inputs), removed once an hour old.
pub fn sweep_leftovers(shared: &Shared) {
    let grace = Some(super::SHARED_FILES_GRACE);
    if let Err(e) = shared.data.clear_incoming(grace) {
        tracing::warn!("retention: cannot clear the uploads cut short: {e}");
    }
    match super::remove_orphans(&shared.data, shared.store.as_ref(), grace) {
        Ok(0) => {}
        Ok(n) => tracing::info!(
            removed = n,
            "retention: job directories without a job removed"
        ),
        Err(e) => tracing::warn!("retention: cannot remove job directories without a job: {e}"),
    }
}

/// How often [`sweep_leftovers`] runs (it lists every job directory).
const LEFTOVERS_INTERVAL: Duration = Duration::from_secs(600);

/// Removes every finished job that ended more than `retention` ago, row
/// first (so it is never served again), then its files. Returns how many.
pub fn sweep(shared: &Shared, retention: Duration) -> usize {
    let now = super::jobs::now_ms();
    let cutoff = now - retention.as_millis().min(i64::MAX as u128) as i64;
    if let Err(e) = shared
        .store
        .expire_idempotency(now - super::store::IDEMPOTENCY_WINDOW_MS)
    {
        tracing::warn!("retention: cannot forget expired idempotency keys: {e}");
    }
    let mut removed = 0;
    loop {
        let ids = match shared.store.finished_before(cutoff, BATCH) {
            Ok(ids) => ids,
            Err(e) => {
                tracing::warn!("retention: cannot list expired jobs: {e}");
                return removed;
            }
        };
        let batch = ids.len();
        for id in ids {
            match shared.store.delete_finished(id) {
                Ok(true) => {
                    if let Err(e) = shared.data.remove_job(id) {
                        // The start-up removes directories without a job row.
                        tracing::warn!(job = %id, "retention: cannot remove the files: {e}");
                    }
                    removed += 1;
                }
                Ok(false) => {}
                Err(e) => {
                    tracing::warn!(job = %id, "retention: cannot delete the job: {e}");
                    return removed;
                }
            }
        }
        if batch < BATCH {
            return removed;
        }
    }
}

/// Runs [`sweep`] every [`sweep_interval`] until `stop` turns true.
pub async fn retention_loop(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let retention = shared.config.retention;
    let mut ticks = tokio::time::interval(sweep_interval(retention));
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut leftovers_swept = std::time::Instant::now();
    loop {
        tokio::select! {
            _ = ticks.tick() => {}
            _ = stop.changed() => return,
        }
        if *stop.borrow() {
            return;
        }
        let leftovers = shared.store.is_shared() && leftovers_swept.elapsed() >= LEFTOVERS_INTERVAL;
        if leftovers {
            leftovers_swept = std::time::Instant::now();
        }
        let task = shared.clone();
        match blocking(move || {
            if leftovers {
                sweep_leftovers(&task);
            }
            sweep(&task, retention)
        })
        .await
        {
            Ok(0) => {}
            Ok(n) => tracing::info!(removed = n, "retention: expired jobs removed"),
            Err(e) => tracing::error!("retention sweep panicked: {e}"),
        }
    }
}
