//! The worker pool: a fixed number of tasks, each claiming the oldest queued
//! job from the store and running it on a blocking thread (the pipeline is
//! CPU-bound and must never stall request handling), under a time limit and
//! cancellable through the job's [`CancelToken`].
//!
//! Progress reports update the job's live state (what `GET /v1/jobs/{id}`
//! shows while it runs), feed the stage-duration metrics, and go out on a
//! broadcast channel that the event streams listen to.

use super::config::ServiceConfig;
use super::executor::{InputError, JobExecutor};
use super::files::{write_atomically, DataDir};
use super::jobs::{
    label_limits, label_rois, mesh_summary, now_ms, read_mesh_surface, JobSpec, MeshSurface,
    ProgressView, StoredRoi,
};
use super::metrics::Metrics;
use super::store::{Finish, JobKind, JobRecord, JobStatus, JobStore, Lease};
use super::uploads::MemoryBudget;
use crate::io::VolumeFormat;
use crate::pipeline::{CancelToken, MeshRequest, PipelineError, Progress, RepairRequest, RoiSpec};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::sync::{broadcast, watch, Notify, OwnedSemaphorePermit, Semaphore};
use uuid::Uuid;

/// A job started this many times without finishing (the server died each
/// time) is failed instead of being run again.
pub const MAX_ATTEMPTS: u32 = 3;

/// Why a running job's token was cancelled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CancelReason {
    /// `DELETE /v1/jobs/{id}`.
    Client,
    /// Its time limit passed.
    Timeout,
    /// The server is stopping; the job goes back to the queue.
    Shutdown,
    /// A shared store says another replica holds the job now (this one's
    /// lease expired): the run stops and its outcome is discarded.
    LeaseLost,
}

/// The in-memory state of a running job.
#[derive(Debug)]
pub struct LiveJob {
    pub cancel: CancelToken,
    pub reason: Option<CancelReason>,
    pub stage: Option<String>,
    pub fraction: f64,
    stage_started: Instant,
    sent_fraction: f64,
    /// Its end is in the store: lease verdicts no longer concern it.
    recorded: bool,
}

impl LiveJob {
    fn new() -> LiveJob {
        LiveJob {
            cancel: CancelToken::new(),
            reason: None,
            stage: None,
            fraction: 0.0,
            stage_started: Instant::now(),
            sent_fraction: -1.0,
            recorded: false,
        }
    }
}

/// One running job as a lease renewal sees it.
type LiveEntry = (Uuid, Arc<Mutex<LiveJob>>);

/// What the event streams receive.
#[derive(Clone, Debug, PartialEq)]
pub struct JobEvent {
    pub id: Uuid,
    pub kind: EventKind,
}

#[derive(Clone, Debug, PartialEq)]
pub enum EventKind {
    Progress(ProgressView),
    Status {
        status: JobStatus,
        error: Option<(String, String)>,
    },
}

impl JobEvent {
    pub fn is_terminal(&self) -> bool {
        matches!(&self.kind, EventKind::Status { status, .. } if status.is_terminal())
    }
}

/// Everything the handlers and the workers share.
pub struct Shared {
    pub config: ServiceConfig,
    pub store: Arc<dyn JobStore>,
    pub executor: Arc<dyn JobExecutor>,
    pub data: DataDir,
    pub metrics: Metrics,
    pub tokens: super::auth::Tokens,
    /// Signs and checks job-page links.
    pub view_keys: super::view::ViewKeys,
    /// The mesh the last preview was cut from.
    pub previews: super::web::PreviewCache,
    pub events: broadcast::Sender<JobEvent>,
    live: Mutex<HashMap<Uuid, Arc<Mutex<LiveJob>>>>,
    queued: AtomicUsize,
    /// Held from a tenant's queue count to its job's insert, so that two
    /// submissions at once cannot both take the tenant's last slot.
    pub admission: tokio::sync::Mutex<()>,

    wake: Notify,
    stopping: AtomicBool,
    /// Set when a job could not write for want of space: no job starts
    /// before this instant, nor while the data directory is not ready.
    storage_pause: Mutex<Option<Instant>>,
    workers_alive: AtomicUsize,
    /// Bounds the blocking threads that check submissions (parsing can be heavy).
    pub check_permits: Semaphore,
    /// Upload bytes in memory at once (`--upload-memory`).
    pub upload_memory: MemoryBudget,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // The data behind these locks stays consistent across a panic (plain field updates).
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Shared {
    pub fn new(
        config: ServiceConfig,
        store: Arc<dyn JobStore>,
        executor: Arc<dyn JobExecutor>,
        data: DataDir,
        tokens: super::auth::Tokens,
        queued: usize,
    ) -> Shared {
        let permits = config.worker_count() * 2;
        let upload_memory = MemoryBudget::new(config.upload_memory);
        let view_keys =
            super::view::ViewKeys::new(config.view_secret.as_deref(), config.view_link_ttl);
        Shared {
            view_keys,
            previews: Default::default(),
            config,
            store,
            executor,
            data,
            metrics: Metrics::default(),
            tokens,
            events: broadcast::channel(1024).0,
            live: Mutex::new(HashMap::new()),
            queued: AtomicUsize::new(queued),
            wake: Notify::new(),
            stopping: AtomicBool::new(false),
            storage_pause: Mutex::new(None),
            workers_alive: AtomicUsize::new(0),
            check_permits: Semaphore::new(permits),
            upload_memory,
            admission: tokio::sync::Mutex::new(()),
        }
    }

    /// The most jobs one tenant may have queued, when several tenants share
    /// the queue (`None` with one tenant: the whole queue is its own).
    pub fn tenant_queue_limit(&self) -> Option<usize> {
        (self.tokens.tenant_count() >= 2).then(|| {
            let share = self.config.tenant_queue_share.clamp(0.0, 1.0);
            ((self.config.queue_capacity as f64 * share).ceil() as usize).max(1)
        })
    }

    pub fn queue_depth(&self) -> usize {
        self.queued.load(Ordering::SeqCst)
    }

    pub fn queue_full(&self) -> bool {
        self.queue_depth() >= self.config.queue_capacity
    }

    /// Takes a queue slot for a new job; false when the queue is full.
    pub fn try_reserve(&self) -> bool {
        self.queued
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |q| {
                (q < self.config.queue_capacity).then_some(q + 1)
            })
            .is_ok()
    }

    /// Gives a slot back (the job was claimed, cancelled, or never inserted).
    pub fn release_slot(&self) {
        let _ = self
            .queued
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |q| {
                Some(q.saturating_sub(1))
            });
    }

    /// Wakes one idle worker.
    pub fn wake_worker(&self) {
        self.wake.notify_one();
    }

    /// Holds every job back for `backoff`, then until the data directory
    /// has room again (`--min-free-space`, writable).
    pub fn pause_for_storage(&self, backoff: Duration) {
        let until = Instant::now() + backoff;
        let mut pause = lock(&self.storage_pause);
        *pause = Some(pause.map_or(until, |p| p.max(until)));
    }

    /// Whether jobs may start: false while a storage pause lasts. Clears the
    /// pause once its backoff is over and the data directory is ready.
    fn storage_allows_jobs(&self) -> bool {
        let Some(until) = *lock(&self.storage_pause) else {
            return true;
        };
        if Instant::now() < until {
            return false;
        }
        match super::files::storage_ready(self.data.root(), self.config.min_free_space as u64) {
            Ok(()) => {
                *lock(&self.storage_pause) = None;
                tracing::info!("the data directory has room again; jobs start again");
                true
            }
            Err(why) => {
                tracing::debug!("jobs wait for storage: {why}");
                false
            }
        }
    }

    pub fn stopping(&self) -> bool {
        self.stopping.load(Ordering::SeqCst)
    }

    pub fn workers_alive(&self) -> usize {
        self.workers_alive.load(Ordering::SeqCst)
    }

    pub fn running(&self) -> usize {
        lock(&self.live).len()
    }

    pub fn emit(&self, id: Uuid, kind: EventKind) {
        // No subscriber is not an error.
        let _ = self.events.send(JobEvent { id, kind });
    }

    /// The live progress of a running job.
    pub fn live_progress(&self, id: Uuid) -> Option<ProgressView> {
        let entry = lock(&self.live).get(&id).cloned()?;
        let job = lock(&entry);
        Some(ProgressView {
            stage: job.stage.clone(),
            fraction: job.fraction,
        })
    }

    /// Cancels a running job. The entry is created if the worker has claimed
    /// the job but not registered it yet, so the cancellation is not lost.
    pub fn request_cancel(&self, id: Uuid, reason: CancelReason) {
        let entry = lock(&self.live)
            .entry(id)
            .or_insert_with(|| Arc::new(Mutex::new(LiveJob::new())))
            .clone();
        let mut job = lock(&entry);
        job.reason.get_or_insert(reason);
        job.cancel.cancel();
    }

    /// Cancels the run `entry` of a lease renewal's snapshot, if it is still
    /// the job's live run and its end is not recorded yet: a verdict about a
    /// run that has just ended, or about an earlier run of a job claimed here
    /// again since, touches nothing. Returns whether it cancelled.
    fn cancel_run(&self, (id, entry): &LiveEntry, reason: CancelReason) -> bool {
        let current = lock(&self.live).get(id).cloned();
        if !current.is_some_and(|c| Arc::ptr_eq(&c, entry)) {
            return false;
        }
        let mut job = lock(entry);
        if job.recorded {
            return false;
        }
        job.reason.get_or_insert(reason);
        job.cancel.cancel();
        true
    }

    /// Whether this process runs the job (or has claimed it and is about to).
    pub fn is_live(&self, id: Uuid) -> bool {
        lock(&self.live).contains_key(&id)
    }

    /// The jobs this process runs, with their progress: what it renews its
    /// leases on in a shared store.
    fn live_snapshot(&self) -> Vec<LiveEntry> {
        lock(&self.live)
            .iter()
            .map(|(id, job)| (*id, job.clone()))
            .collect()
    }

    /// Drops a live entry left by [`Shared::request_cancel`] for a job that had already ended.
    pub fn forget_live(&self, id: Uuid) {
        lock(&self.live).remove(&id);
    }

    fn register_live(&self, id: Uuid) -> Arc<Mutex<LiveJob>> {
        lock(&self.live)
            .entry(id)
            .or_insert_with(|| Arc::new(Mutex::new(LiveJob::new())))
            .clone()
    }

    /// Stops claiming jobs and cancels the running ones (they return to the queue).
    pub fn begin_shutdown(&self) {
        self.stopping.store(true, Ordering::SeqCst);
        let ids: Vec<Uuid> = lock(&self.live).keys().copied().collect();
        for id in ids {
            self.request_cancel(id, CancelReason::Shutdown);
        }
        self.wake.notify_waiters();
    }
}

/// Nice value of the threads that run jobs: the CPU-heavy pipeline yields
/// to request handling, so status polls stay fast while meshes are built.
pub const JOB_NICENESS: i32 = 10;

/// Lowers the scheduling priority of the calling thread (Linux nice values
/// are per thread). Failure only costs latency, so it is ignored.
pub fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: plain system calls on the calling thread's id; no memory is passed.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        let _ = libc::setpriority(libc::PRIO_PROCESS, tid, JOB_NICENESS);
    }
}

/// Runs a job on a thread of its own at a lower priority (not on Tokio's
/// blocking pool, whose threads also serve the store reads of requests).
/// The result or the panic message arrives on the returned receiver.
fn spawn_job_thread<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> tokio::sync::oneshot::Receiver<Result<T, String>> {
    let (tx, rx) = tokio::sync::oneshot::channel();
    let spawned = std::thread::Builder::new()
        .name("roimesh-job".into())
        .spawn(move || {
            lower_thread_priority();
            let result =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(panic_message);
            let _ = tx.send(result);
        });
    if let Err(e) = spawned {
        tracing::error!("cannot start a job thread: {e}");
    }
    rx
}

/// Runs `f` on a blocking thread.
pub async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, String> {
    tokio::task::spawn_blocking(f).await.map_err(|e| {
        if e.is_panic() {
            panic_message(e.into_panic())
        } else {
            "a blocking task was cancelled".to_string()
        }
    })
}

pub fn panic_message(panic: Box<dyn std::any::Any + Send>) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "(no message)".to_string())
}

/// How long a run's end is offered to a shared database that does not answer.
const SHARED_FINISH_PATIENCE: Duration = Duration::from_secs(600);

/// How often an idle worker looks for jobs queued by other replicas.
const SHARED_IDLE_POLL: Duration = Duration::from_millis(250);

/// With a shared store, every [`super::config::ServiceConfig::lease_tick`]:
/// renews the leases of this replica's running jobs (storing their progress
/// for the other replicas), stops those whose cancellation another replica
/// recorded or whose lease was taken over, and recovers the jobs of
/// replicas whose leases expired.
pub async fn lease_loop(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let tick = shared.config.lease_tick();
    let mut ticks = tokio::time::interval(tick);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let lease = shared.config.lease;
    // Since when the database has answered every tick. Expired leases are
    // recovered only after it has for a whole lease: after an outage that
    // cut every replica off, the replicas that are alive renew first, and
    // only the jobs of those that are not are taken over.
    let mut answering_since: Option<Instant> = None;
    // When the last renewal that the database took was sent: its leases
    // last until then + `lease` on the database's clock, at the latest.
    let mut renewed_at = Instant::now();
    loop {
        tokio::select! {
            _ = ticks.tick() => {}
            // On a stop the leases are kept until every worker has let go
            // of its job (returned it to the queue or recorded its end).
            changed = stop.changed(), if !*stop.borrow() => {
                if changed.is_err() {
                    return;
                }
            }
        }
        if *stop.borrow() && shared.workers_alive() == 0 {
            return;
        }
        let entries = shared.live_snapshot();
        let running: Vec<(Uuid, Option<(String, f64)>)> = entries
            .iter()
            .map(|(id, job)| {
                let job = lock(job);
                (*id, job.stage.clone().map(|stage| (stage, job.fraction)))
            })
            .collect();
        let store = shared.store.clone();
        let may_reap = answering_since.is_some_and(|since| since.elapsed() >= lease);
        let sent = Instant::now();
        // A renewal that hangs must not outlast the leases it renews: past
        // what is left of them it counts as failed (and the runs stop).
        let left = lease.saturating_sub(renewed_at.elapsed() + tick);
        let renewal = blocking(move || {
            let leases = store.renew(&running);
            let reaped = match (may_reap, &leases) {
                (true, Ok(_)) => store.reap_expired(MAX_ATTEMPTS, now_ms()),
                _ => Ok(Default::default()),
            };
            (leases, reaped)
        });
        let renewed = match tokio::time::timeout(left.max(tick), renewal).await {
            Ok(Ok((leases, reaped))) => {
                if let Err(e) = &reaped {
                    tracing::warn!("cannot recover the jobs of expired leases: {e}");
                }
                Ok(leases.map(|leases| (leases, reaped.unwrap_or_default())))
            }
            Ok(Err(panic)) => Err(panic),
            Err(_) => Ok(Err(super::store::StoreError::Unavailable(
                "the lease renewal did not answer in time".into(),
            ))),
        };
        match renewed {
            Ok(Ok((leases, reaped))) => {
                renewed_at = sent;
                if answering_since.is_none() {
                    tracing::info!("the job database answers");
                    answering_since = Some(Instant::now());
                }
                for ((id, lease), entry) in leases.into_iter().zip(&entries) {
                    debug_assert_eq!(id, entry.0);
                    match lease {
                        Lease::Held {
                            cancel_requested: true,
                        } => {
                            shared.cancel_run(entry, CancelReason::Client);
                        }
                        Lease::Held { .. } => {}
                        // Also what a run gets whose end was recorded since
                        // the snapshot: `cancel_run` then does nothing.
                        Lease::Lost => {
                            if shared.cancel_run(entry, CancelReason::LeaseLost) {
                                tracing::warn!(job = %id, "lease lost: another replica runs the job now; this run stops and its outcome is discarded");
                            }
                        }
                    }
                }
                let recovered = reaped.requeued + reaped.abandoned + reaped.cancelled;
                if recovered > 0 {
                    tracing::warn!(
                        requeued = reaped.requeued,
                        abandoned = reaped.abandoned,
                        cancelled = reaped.cancelled,
                        "recovered the jobs of a replica whose leases expired"
                    );
                    for _ in 0..reaped.requeued {
                        shared.wake_worker();
                    }
                }
            }
            Ok(Err(e)) => {
                if answering_since.take().is_some() {
                    tracing::warn!("cannot renew the job leases: {e}");
                }
                // Cut off from the database for nearly a lease: the leases
                // may lapse and another replica run the jobs, so this one
                // stops them (at their next checkpoint) rather than race it.
                if renewed_at.elapsed() + tick >= lease {
                    for entry in &entries {
                        if shared.cancel_run(entry, CancelReason::LeaseLost) {
                            tracing::warn!(job = %entry.0, "the job database has not answered for a lease: this run stops; the job runs again once a replica can reach it");
                        }
                    }
                }
            }
            Err(panic) => tracing::error!("renewing the job leases panicked: {panic}"),
        }
    }
}

/// One worker: claim, run, repeat, until shutdown.
pub async fn worker_loop(shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    shared.workers_alive.fetch_add(1, Ordering::SeqCst);
    // Counted down however the task ends (a panic too), so that a stop
    // waiting for the workers to let go is not kept waiting.
    struct Alive<'a>(&'a AtomicUsize);
    impl Drop for Alive<'_> {
        fn drop(&mut self) {
            self.0.fetch_sub(1, Ordering::SeqCst);
        }
    }
    let _alive = Alive(&shared.workers_alive);
    loop {
        if shared.stopping() || *stop.borrow() {
            break;
        }
        let gate = shared.clone();
        if !blocking(move || gate.storage_allows_jobs())
            .await
            .unwrap_or(false)
        {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                _ = stop.changed() => {}
            }
            continue;
        }
        let store = shared.store.clone();
        match blocking(move || store.claim_next(now_ms())).await {
            Ok(Ok(Some(job))) if shared.store.is_shared() && shared.is_live(job.id) => {
                // An earlier run of this job is still here, past its lease
                // (a replica took the job over and it came back): two runs
                // must not share one entry. Back to the queue for another.
                tracing::warn!(job = %job.id, "claimed a job whose earlier run is still stopping here; returned to the queue");
                let (store, id) = (shared.store.clone(), job.id);
                let _ = blocking(move || store.requeue(id)).await;
                tokio::time::sleep(SHARED_IDLE_POLL).await;
            }
            Ok(Ok(Some(job))) => {
                shared.release_slot();
                run_job(&shared, job).await;
            }
            Ok(Ok(None)) => {
                // Submissions to this process wake a worker at once; the
                // timer finds the jobs other replicas queued (shared store)
                // and is a safety net otherwise.
                let idle = if shared.store.is_shared() {
                    SHARED_IDLE_POLL
                } else {
                    Duration::from_secs(1)
                };
                tokio::select! {
                    _ = shared.wake.notified() => {}
                    _ = tokio::time::sleep(idle) => {}
                    _ = stop.changed() => {}
                }
            }
            Ok(Err(e)) => {
                tracing::error!("cannot claim a job: {e}");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            Err(e) => {
                tracing::error!("claiming a job panicked: {e}");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

/// Why a run did not succeed.
#[derive(Debug)]
enum Failure {
    Cancelled,
    Failed {
        code: String,
        message: String,
    },
    /// The results could not be written for want of space: the job fails
    /// with `storage_full`, not as an opaque internal error.
    StorageFull(String),
}

/// A failure to write a result: a full disk is named as such.
fn write_failure(what: &str, e: std::io::Error) -> Failure {
    if super::files::is_storage_full(&e) {
        tracing::error!("{what}: {e}");
        Failure::StorageFull(format!("{what}: {e}"))
    } else {
        internal_failure(what, e)
    }
}

impl From<PipelineError> for Failure {
    fn from(e: PipelineError) -> Failure {
        match e {
            PipelineError::Cancelled => Failure::Cancelled,
            other => Failure::Failed {
                code: other.code().to_string(),
                message: other.to_string(),
            },
        }
    }
}

impl From<crate::pipeline::Cancelled> for Failure {
    fn from(_: crate::pipeline::Cancelled) -> Failure {
        Failure::Cancelled
    }
}

impl From<InputError> for Failure {
    fn from(e: InputError) -> Failure {
        Failure::Failed {
            code: e.code.to_string(),
            message: e.message,
        }
    }
}

fn internal_failure(what: &str, cause: impl std::fmt::Display) -> Failure {
    let error_id = Uuid::new_v4();
    tracing::error!(error_id = %error_id, "{what}: {cause}");
    Failure::Failed {
        code: "internal_error".to_string(),
        message: format!("an internal error occurred; it was logged with error id {error_id}"),
    }
}

async fn run_job(shared: &Arc<Shared>, job: JobRecord) {
    let id = job.id;
    let kind = job.kind;
    let live = shared.register_live(id);
    // A shared store's run that ends unrecorded (its lease lost) leaves no
    // files behind; the replica that took the job over writes its own.
    let run_results = result_dir(shared, &job);
    let attempt = job.attempts;
    let discard = |recorded: Recorded| {
        if recorded == Recorded::No && shared.store.is_shared() {
            let _ = std::fs::remove_dir_all(&run_results);
        }
    };
    if job.cancel_requested {
        // Put back in the queue by a stop just as a client cancelled it.
        shared.request_cancel(id, CancelReason::Client);
    } else if shared.stopping() {
        // Claimed while the shutdown began: straight back to the queue.
        shared.request_cancel(id, CancelReason::Shutdown);
    }
    let token = lock(&live).cancel.clone();
    shared.emit(
        id,
        EventKind::Status {
            status: JobStatus::Running,
            error: None,
        },
    );
    tracing::info!(job = %id, kind = kind.as_str(), attempt = job.attempts, "job started");
    let started = Instant::now();
    let progress = progress_for(shared.clone(), id, kind, live.clone(), token.clone());
    let attempts = job.attempts;
    let inputs = input_bytes(shared, &job);
    let inputs_held = shared.upload_memory.hold(inputs).await;
    let task_shared = shared.clone();
    let mut handle = spawn_job_thread(move || execute(&task_shared, &job, &progress, inputs_held));

    let joined = tokio::select! {
        joined = &mut handle => Some(joined.unwrap_or_else(|_| Err("the job thread ended without an answer".to_string()))),
        _ = tokio::time::sleep(shared.config.job_timeout) => None,
    };
    let finish = match joined {
        Some(_) if lock(&live).reason == Some(CancelReason::LeaseLost) => {
            tracing::warn!(job = %id, "the run ended after its lease was lost; its outcome is discarded");
            discard(Recorded::No);
            shared.forget_live(id);
            return;
        }
        Some(joined) => {
            let reason = lock(&live).reason;
            match joined {
                Ok(Ok(summary)) => Finish::Succeeded { summary },
                Ok(Err(Failure::Cancelled)) if reason == Some(CancelReason::Shutdown) => {
                    return requeue(shared, id).await;
                }
                Ok(Err(Failure::Cancelled)) => Finish::Cancelled,
                Ok(Err(Failure::Failed { code, message })) => Finish::Failed { code, message },
                Ok(Err(Failure::StorageFull(why))) => {
                    // Its partial results are never served: a re-run clears them.
                    let _ = std::fs::remove_dir_all(&run_results);
                    // A client's cancel or a shutdown, asked meanwhile, wins over a retry.
                    if reason == Some(CancelReason::Client) {
                        discard(
                            record_finish(
                                shared,
                                (id, attempt),
                                kind,
                                &Finish::Cancelled,
                                started,
                                &live,
                            )
                            .await,
                        );
                        shared.forget_live(id);
                        return;
                    }
                    if reason == Some(CancelReason::Shutdown) {
                        return requeue(shared, id).await;
                    }
                    if attempts < MAX_ATTEMPTS {
                        return retry_when_there_is_room(shared, id, attempts, &why).await;
                    }
                    Finish::Failed {
                        code: "storage_full".to_string(),
                        message: format!("the server's disk is full; the results could not be written in {attempts} attempts ({why}); submit the job again once there is room"),
                    }
                }
                Err(cause) => match internal_failure(&format!("job {id} panicked"), cause) {
                    Failure::Failed { code, message } => Finish::Failed { code, message },
                    _ => Finish::Cancelled,
                },
            }
        }
        None => {
            // Over time: fail the job now so the client hears at once, then
            // wait for the pipeline to reach a checkpoint and free the worker.
            shared.request_cancel(id, CancelReason::Timeout);
            let limit = shared.config.job_timeout;
            let finish = Finish::Failed {
                code: "timeout".to_string(),
                message: format!(
                    "the job ran longer than its time limit of {:.3} s (--job-timeout)",
                    limit.as_secs_f64()
                ),
            };
            let recorded =
                record_finish(shared, (id, attempt), kind, &finish, started, &live).await;
            let _ = handle.await;
            discard(recorded);
            shared.forget_live(id);
            return;
        }
    };
    discard(record_finish(shared, (id, attempt), kind, &finish, started, &live).await);
    shared.forget_live(id);
}

/// Puts a job stopped by a shutdown back in the queue for the next start.
async fn requeue(shared: &Arc<Shared>, id: Uuid) {
    let store = shared.store.clone();
    match blocking(move || store.requeue(id)).await {
        Ok(Ok(true)) => {
            shared.queued.fetch_add(1, Ordering::SeqCst);
            tracing::info!(job = %id, "job returned to the queue for the next start");
            shared.emit(
                id,
                EventKind::Status {
                    status: JobStatus::Queued,
                    error: None,
                },
            );
        }
        other => tracing::error!(job = %id, "cannot return the job to the queue: {other:?}"),
    }
    shared.forget_live(id);
}

/// A job that could not write its results for want of space goes back to
/// the queue (the attempt counted), and no job starts until the backoff
/// (2 s, 4 s, ... by attempt) is over and the data directory has room.
async fn retry_when_there_is_room(shared: &Arc<Shared>, id: Uuid, attempts: u32, why: &str) {
    let backoff = Duration::from_secs(1 << attempts.min(6));
    shared.pause_for_storage(backoff);
    let message = format!(
        "the server's disk is full; the results could not be written ({why}); the job runs again once there is room (attempt {attempts} of {MAX_ATTEMPTS})"
    );
    // The store's own write may fail on the same full disk: it is tried
    // again (no job starts meanwhile) for a minute; a stop, or a store that
    // still refuses, leaves the job running in the store, and the next
    // start puts it back in the queue.
    for attempt in 1.. {
        let store = shared.store.clone();
        let stored = message.clone();
        match blocking(move || store.retry_later(id, "storage_full", &stored)).await {
            Ok(Ok(changed)) => {
                if changed {
                    shared.queued.fetch_add(1, Ordering::SeqCst);
                    tracing::warn!(job = %id, attempts, "job waits for storage: {why}");
                    shared.emit(
                        id,
                        EventKind::Status {
                            status: JobStatus::Queued,
                            error: Some(("storage_full".to_string(), message)),
                        },
                    );
                }
                break;
            }
            other => {
                tracing::error!(job = %id, attempt, "cannot return the job to the queue: {other:?}");
                if shared.stopping() || attempt == 30 {
                    break;
                }
                tokio::time::sleep(Duration::from_secs(2)).await;
            }
        }
    }
    shared.forget_live(id);
}

/// Whether a run's end is in the store.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Recorded {
    Yes,
    /// No: another run holds the job (shared store); this run's files go.
    No,
    /// A call may have committed without its answer arriving: the files
    /// stay (the row may name them), nothing is announced.
    Unknown,
}

async fn record_finish(
    shared: &Arc<Shared>,
    (id, attempt): (Uuid, u32),
    kind: JobKind,
    finish: &Finish,
    started: Instant,
    live: &Arc<Mutex<LiveJob>>,
) -> Recorded {
    let status = match finish {
        Finish::Succeeded { .. } => JobStatus::Succeeded,
        Finish::Failed { .. } => JobStatus::Failed,
        Finish::Cancelled => JobStatus::Cancelled,
    };
    {
        let job = lock(live);
        if let Some(stage) = &job.stage {
            shared
                .metrics
                .observe_stage(kind.as_str(), stage, job.stage_started.elapsed());
        }
    }
    shared
        .metrics
        .observe_job(kind.as_str(), status.as_str(), started.elapsed());
    // A shared database that does not answer is asked again until it does
    // (ten minutes at most, a lease once stopping): the lease is renewed as
    // soon as it answers, before any replica may take the job over, so an
    // outage does not make the job run twice. (SQLite's errors are never
    // "unavailable": it is asked once.)
    let asked = Instant::now();
    let patience = |shared: &Shared| match shared.store.is_shared() && !shared.stopping() {
        true => SHARED_FINISH_PATIENCE,
        false => shared.config.lease,
    };
    let mut recorded = false;
    // An earlier call failed in a way that may have come after its commit.
    let mut uncertain = false;
    loop {
        let store = shared.store.clone();
        let stored = finish.clone();
        match blocking(move || store.finish_run(id, attempt, &stored, now_ms())).await {
            Ok(Ok(true)) => {
                recorded = true;
                lock(live).recorded = true;
                break;
            }
            Ok(Ok(false)) if shared.store.is_shared() && uncertain => {
                // Refused now: either the earlier call committed, or the job
                // was taken over. The row says which.
                let store = shared.store.clone();
                let row = blocking(move || store.get(id)).await;
                let mine = matches!(&row, Ok(Ok(Some(r))) if r.attempts == attempt
                    && r.finished_by.as_deref() == shared.store.replica()
                    && r.status.is_terminal());
                if !mine {
                    tracing::warn!(job = %id, "the job's lease was taken over before it finished here; this outcome is discarded");
                    return if matches!(row, Ok(Ok(_))) {
                        Recorded::No
                    } else {
                        Recorded::Unknown
                    };
                }
                recorded = true;
                lock(live).recorded = true;
                break;
            }
            Ok(Ok(false)) if shared.store.is_shared() => {
                // Not ours any more: the replica that took the job over
                // records its own outcome, and tells its own streams.
                tracing::warn!(job = %id, "the job's lease was taken over before it finished here; this outcome is discarded");
                return Recorded::No;
            }
            Ok(Ok(false)) => {
                tracing::warn!(job = %id, "the job was no longer running when it finished");
                break;
            }
            Ok(Err(e)) if e.is_unavailable() && asked.elapsed() < patience(shared) => {
                tracing::warn!(job = %id, "cannot record the end of the job yet: {e}");
                uncertain = true;
                tokio::time::sleep(Duration::from_millis(500)).await;
            }
            other => {
                tracing::error!(job = %id, "cannot record the end of the job: {other:?}");
                uncertain |= matches!(&other, Ok(Err(e)) if e.is_unavailable());
                break;
            }
        }
    }
    if !recorded && shared.store.is_shared() {
        // Still running in the store (or ended by a call whose answer was
        // lost): nothing is announced that the store may not hold; a run
        // that may be recorded keeps its files.
        return if uncertain {
            Recorded::Unknown
        } else {
            Recorded::No
        };
    }
    let error = match finish {
        Finish::Failed { code, message } => Some((code.clone(), message.clone())),
        Finish::Cancelled => Some(("cancelled".to_string(), "the job was cancelled".to_string())),
        Finish::Succeeded { .. } => None,
    };
    tracing::info!(job = %id, status = status.as_str(), seconds = started.elapsed().as_secs_f64(), "job ended");
    shared.emit(id, EventKind::Status { status, error });
    Recorded::Yes
}

/// The progress sink of one run: live state, stage timings, throttled events.
fn progress_for(
    shared: Arc<Shared>,
    id: Uuid,
    kind: JobKind,
    live: Arc<Mutex<LiveJob>>,
    token: CancelToken,
) -> Progress {
    Progress::new(
        move |stage: &str, fraction: f64| {
            // This runs on a low-priority job thread and the status polls
            // read the same entry: hold its lock for plain field updates only
            // (no allocation-heavy metrics, no channel send), so a poll never
            // waits long behind a preempted job thread.
            let (ended_stage, send) = {
                let mut job = lock(&live);
                let new_stage = job.stage.as_deref() != Some(stage);
                let mut ended_stage = None;
                if new_stage {
                    let now = Instant::now();
                    ended_stage = job
                        .stage
                        .replace(stage.to_string())
                        .map(|previous| (previous, now - job.stage_started));
                    job.stage_started = now;
                }
                job.fraction = fraction;
                // One event per stage change or per percent: enough for a
                // progress bar, without flooding the channel from an inner loop.
                let send = new_stage || (fraction - job.sent_fraction).abs() >= 0.01;
                if send {
                    job.sent_fraction = fraction;
                }
                (ended_stage, send)
            };
            if let Some((previous, elapsed)) = ended_stage {
                shared
                    .metrics
                    .observe_stage(kind.as_str(), &previous, elapsed);
            }
            if send {
                let view = ProgressView {
                    stage: Some(stage.to_string()),
                    fraction,
                };
                shared.emit(id, EventKind::Progress(view));
            }
        },
        token,
    )
}

/// Reads the inputs, runs the pipeline, writes the results; on a blocking thread.
/// The bytes of a job's input files: what reading them holds from the
/// upload budget (a file that cannot be read counts 0 and fails in `execute`).
fn input_bytes(shared: &Shared, job: &JobRecord) -> u64 {
    let Ok(spec) = serde_json::from_str::<JobSpec>(&job.spec) else {
        return 0;
    };
    let input = shared.data.input(job.id);
    let files: Vec<&str> = match &spec {
        JobSpec::Mesh(spec) => std::iter::once(spec.surface.file.as_str())
            .chain(spec.rois.iter().filter_map(|roi| match roi {
                StoredRoi::File(file) => Some(file.file.as_str()),
                StoredRoi::Shape { .. } | StoredRoi::Label { .. } => None,
            }))
            .collect(),
        JobSpec::Repair(spec) => vec![spec.mesh.file.as_str()],
    };
    files
        .iter()
        .filter_map(|file| std::fs::metadata(input.join(file)).ok())
        .map(|m| m.len())
        .sum()
}

/// Where this run writes its results: its own directory with a shared
/// store, else the job's `result/`.
fn result_dir(shared: &Shared, job: &JobRecord) -> std::path::PathBuf {
    match shared.store.replica() {
        Some(replica) => shared.data.run_result(job.id, job.attempts, replica),
        None => shared.data.result(job.id),
    }
}

/// Runs a job; `inputs_held` (its input files' size held from the upload
/// budget) is given back once they are parsed.
fn execute(
    shared: &Shared,
    job: &JobRecord,
    progress: &Progress,
    inputs_held: OwnedSemaphorePermit,
) -> Result<String, Failure> {
    let spec: JobSpec = serde_json::from_str(&job.spec)
        .map_err(|e| internal_failure(&format!("job {} has a malformed spec", job.id), e))?;
    let input = shared.data.input(job.id);
    let result = result_dir(shared, job);
    // A re-run starts clean: files of an interrupted attempt are never served.
    if let Err(e) = std::fs::remove_dir_all(&result) {
        if e.kind() != std::io::ErrorKind::NotFound {
            return Err(internal_failure("cannot clear a result directory", e));
        }
    }
    let read = |file: &str| {
        std::fs::read(input.join(file)).map_err(|e| {
            internal_failure(&format!("cannot read input {file} of job {}", job.id), e)
        })
    };
    let executor = &shared.executor;
    let started = Instant::now();
    let outcome = match spec {
        JobSpec::Mesh(spec) => {
            progress.report("reading", 0.0)?;
            let label_rois = label_rois(&spec.rois, |roi| match roi {
                StoredRoi::Label { labels } => Some(labels),
                _ => None,
            });
            let surface_bytes = read(&spec.surface.file)?;
            let MeshSurface {
                surface,
                label_rois: mut label_surfaces,
                label_image,
                warnings: label_warnings,
            } = read_mesh_surface(
                executor.as_ref(),
                &surface_bytes,
                &spec.surface.format,
                (&spec.labels, &spec.label_options),
                &label_rois,
                &label_limits(spec.node_budget, shared.config.job_memory_limit()),
            )?;
            drop(surface_bytes);
            let mut rois = Vec::with_capacity(spec.rois.len());
            for roi in &spec.rois {
                rois.push(match roi {
                    StoredRoi::Shape { shape } => shape.clone(),
                    StoredRoi::Label { .. } => {
                        RoiSpec::Surface(label_surfaces.next().ok_or_else(|| {
                            InputError::new("invalid_roi", "a stored label RoI has no surface")
                        })?)
                    }
                    StoredRoi::File(file) => RoiSpec::Surface(
                        executor
                            .read_surface(&read(&file.file)?, &file.format)?
                            .into_surface(),
                    ),
                });
            }
            drop(inputs_held);
            let mut options = spec.options;
            if label_image.is_some() && options.units.is_none() {
                // A label image's world is in millimetres (the readers convert to them).
                options.units = Some("mm".into());
            }
            let request = MeshRequest {
                surface,
                rois,
                node_budget: spec.node_budget,
                options,
            };
            let mut result = executor.mesh(&request, progress)?;
            if let (Some(image), Some(report)) = (label_image, result.report.as_object_mut()) {
                report.insert(
                    "label_image".into(),
                    serde_json::to_value(image).map_err(PipelineError::from)?,
                );
                if let Some(serde_json::Value::Array(warnings)) = report.get_mut("warnings") {
                    warnings.extend(label_warnings.into_iter().map(serde_json::Value::String));
                }
            }
            result
        }
        JobSpec::Repair(spec) => {
            progress.report("reading", 0.0)?;
            let format = VolumeFormat::from_extension(&spec.mesh.format).ok_or_else(|| {
                internal_failure(
                    "a stored repair job has an unknown format",
                    &spec.mesh.format,
                )
            })?;
            let mesh = executor.read_volume(&read(&spec.mesh.file)?, format)?;
            drop(inputs_held);
            executor.repair(
                &RepairRequest {
                    mesh,
                    options: spec.options,
                },
                progress,
            )?
        }
    };
    let run_seconds = started.elapsed().as_secs_f64();
    let mut outcome = outcome;
    outcome.annotations.job_id = Some(job.id.to_string());
    if let Some(report) = outcome.report.as_object_mut() {
        report.insert("provenance".into(), outcome.annotations.provenance_json());
    }
    let steps = VolumeFormat::ALL.len() + 1;
    let writer = crate::io::VolumeWriter::new(&outcome.mesh, &outcome.annotations);
    for (i, format) in VolumeFormat::ALL.into_iter().enumerate() {
        progress.report("writing", i as f64 / steps as f64)?;
        let path = result.join(format!("mesh.{}", format.extension()));
        write_atomically(&path, |out| executor.write_volume(&writer, format, out))
            .map_err(|e| write_failure(&format!("cannot write {}", path.display()), e))?;
    }
    progress.report("writing", (steps - 1) as f64 / steps as f64)?;
    write_atomically(&result.join("report.json"), |out| {
        serde_json::to_writer_pretty(&mut *out, &outcome.report).map_err(std::io::Error::other)
    })
    .map_err(|e| write_failure("cannot write report.json", e))?;
    progress.report("writing", 1.0)?;
    if let Some(failure) = outcome.failure {
        return Err(failure.into());
    }
    Ok(mesh_summary(&outcome.mesh, run_seconds).to_string())
}
