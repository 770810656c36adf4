//! The job store: job metadata and state transitions, behind [`JobStore`] so
//! that a shared PostgreSQL queue for several machines is a new implementation,
//! not a rewrite. [`SqliteStore`] is the embedded default.
//!
//! Every state change is one conditional `UPDATE` (`... WHERE status = 'queued'`),
//! so two parties racing for a job (a worker claiming it, a client cancelling
//! it) cannot both win; with PostgreSQL the claim becomes
//! `SELECT ... FOR UPDATE SKIP LOCKED` ([`super::pg_store::PgStore`], shared
//! by several replicas, each holding its running jobs under a lease). The
//! methods block: async callers go through `tokio::task::spawn_blocking`.

use rusqlite::{params, Connection, OpenFlags, OptionalExtension, Row};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use uuid::Uuid;

/// The life of a job: queued → running → succeeded | failed | cancelled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobStatus {
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    pub const fn as_str(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }

    pub fn parse(text: &str) -> Option<JobStatus> {
        JobStatus::ALL.into_iter().find(|s| s.as_str() == text)
    }

    pub const fn is_terminal(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

/// What a job does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JobKind {
    Mesh,
    Repair,
}

impl JobKind {
    pub const fn as_str(self) -> &'static str {
        match self {
            JobKind::Mesh => "mesh",
            JobKind::Repair => "repair",
        }
    }

    pub fn parse(text: &str) -> Option<JobKind> {
        [JobKind::Mesh, JobKind::Repair]
            .into_iter()
            .find(|k| k.as_str() == text)
    }
}

/// A job as stored. Times are milliseconds since the Unix epoch.
#[derive(Clone, Debug, PartialEq)]
pub struct JobRecord {
    /// Insertion order; the list cursor.
    pub seq: i64,
    pub id: Uuid,
    pub tenant: String,
    pub kind: JobKind,
    pub status: JobStatus,
    /// The job's inputs and parameters (JSON of `jobs::JobSpec`).
    pub spec: String,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    /// How many times a worker has started the job (restarts re-run it).
    pub attempts: u32,
    pub error_code: Option<String>,
    pub error_message: Option<String>,
    /// JSON summary of a succeeded job.
    pub summary: Option<String>,
    /// A client asked to cancel the job while it ran. Persisted so that a
    /// restart cancels the job instead of running it again.
    pub cancel_requested: bool,
    /// The stage and fraction the replica running the job last stored
    /// (shared stores only: a single process answers from its memory).
    pub progress: Option<(String, f64)>,
    /// The replica whose run recorded the job's end (shared stores only):
    /// its results are in that run's own directory
    /// ([`super::files::DataDir::result_of`]).
    pub finished_by: Option<String>,
}

/// A job to insert: queued, never started.
#[derive(Clone, Debug)]
pub struct NewJob {
    pub id: Uuid,
    pub tenant: String,
    pub kind: JobKind,
    pub spec: String,
    pub created_at: i64,
}

/// A submission's `Idempotency-Key` and the fingerprint of what it asked for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Idempotency {
    pub key: String,
    pub fingerprint: String,
}

/// How long an idempotency key names its job (24 hours).
pub const IDEMPOTENCY_WINDOW_MS: i64 = 24 * 3600 * 1000;

/// What [`JobStore::insert_once`] did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Inserted {
    /// The job was inserted (with its key).
    New,
    /// The key already names a job of the tenant within the window:
    /// nothing was inserted. `same_request` says whether the fingerprints match.
    Existing { id: Uuid, same_request: bool },
}

/// How a run ended.
#[derive(Clone, Debug)]
pub enum Finish {
    Succeeded { summary: String },
    Failed { code: String, message: String },
    Cancelled,
}

impl Finish {
    /// The row's `(status, error_code, error_message, summary)`.
    pub fn columns(&self) -> (&str, Option<&str>, Option<&str>, Option<&str>) {
        match self {
            Finish::Succeeded { summary } => ("succeeded", None, None, Some(summary.as_str())),
            Finish::Failed { code, message } => {
                ("failed", Some(code.as_str()), Some(message.as_str()), None)
            }
            Finish::Cancelled => (
                "cancelled",
                Some("cancelled"),
                Some("the job was cancelled"),
                None,
            ),
        }
    }
}

impl From<&JobRecord> for NewJob {
    fn from(record: &JobRecord) -> NewJob {
        NewJob {
            id: record.id,
            tenant: record.tenant.clone(),
            kind: record.kind,
            spec: record.spec.clone(),
            created_at: record.created_at,
        }
    }
}

/// One page of a tenant's jobs, newest first.
#[derive(Clone, Debug)]
pub struct ListQuery {
    pub tenant: String,
    pub status: Option<JobStatus>,
    /// Only jobs older than this `seq` (the previous page's cursor).
    pub before_seq: Option<i64>,
    pub limit: usize,
}

/// What start-up recovery did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Recovery {
    /// Interrupted runs put back in the queue.
    pub requeued: usize,
    /// Interrupted runs given up after too many attempts.
    pub abandoned: usize,
    /// Interrupted runs whose cancellation had been requested.
    pub cancelled: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("job database: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("job database: {0}")]
    Postgres(#[from] postgres::Error),
    /// No connection could be had (the database is down or unreachable).
    #[error("job database unreachable: {0}")]
    Unavailable(String),
    /// Another running process holds this replica's name.
    #[error(
        "the replica name `{0}` is in use by another running process (--replica-id must be unique)"
    )]
    NameInUse(String),
    #[error("job database holds a malformed row: {0}")]
    Corrupt(String),
}

impl StoreError {
    /// The database could not be reached (as opposed to refusing a
    /// statement): the request may succeed when retried later.
    pub fn is_unavailable(&self) -> bool {
        match self {
            StoreError::Unavailable(_) => true,
            // A closed connection, an I/O error without a database error
            // code (refused, reset, timed out), a connection exception
            // (SQLSTATE class 08) or a server shutting down or starting up
            // (57P01-57P03, as during a restart).
            StoreError::Postgres(e) => match e.code() {
                Some(code) => {
                    let code = code.code();
                    code.starts_with("08") || matches!(code, "57P01" | "57P02" | "57P03")
                }
                // Without a code: unreachable only if the connection failed
                // (not a conversion or row-count error, which a retry
                // would meet again).
                None => {
                    use std::error::Error;
                    let message = e.to_string();
                    e.is_closed()
                        || e.source().is_some_and(|s| s.is::<std::io::Error>())
                        || [
                            "error connecting",
                            "error communicating",
                            "timeout waiting",
                            "connection closed",
                        ]
                        .iter()
                        .any(|m| message.starts_with(m))
                }
            },
            _ => false,
        }
    }
}

/// What a replica holds one of its running jobs under.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lease {
    /// Still this replica's; `cancel_requested` as stored.
    Held { cancel_requested: bool },
    /// Taken over (expired and reclaimed) or ended elsewhere: the run must
    /// stop and its result be discarded.
    Lost,
}

/// The queue limits a submission is admitted under.
#[derive(Clone, Copy, Debug)]
pub struct QueueLimits {
    /// Queued jobs of all tenants at most.
    pub capacity: usize,
    /// Queued jobs of one tenant at most (`None`: no per-tenant limit).
    pub tenant: Option<usize>,
}

/// What [`JobStore::admit`] did.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Admitted {
    Inserted(Inserted),
    /// The whole queue is full: nothing was inserted.
    QueueFull {
        queued: usize,
    },
    /// The tenant's share is full: nothing was inserted.
    TenantFull {
        queued: usize,
    },
}

/// Every status with its count, from `(status, count)` rows (statuses
/// without a row count 0).
pub fn status_counts(
    rows: impl IntoIterator<Item = (String, i64)>,
) -> Result<Vec<(JobStatus, u64)>, StoreError> {
    let mut counts: Vec<(JobStatus, u64)> = JobStatus::ALL.iter().map(|&s| (s, 0)).collect();
    for (status, n) in rows {
        let status = JobStatus::parse(&status)
            .ok_or_else(|| StoreError::Corrupt(format!("job status `{status}`")))?;
        if let Some(slot) = counts.iter_mut().find(|(s, _)| *s == status) {
            slot.1 = u64::try_from(n).unwrap_or(0);
        }
    }
    Ok(counts)
}

/// Job metadata storage. Implementations must make each method atomic.
pub trait JobStore: Send + Sync + 'static {
    fn insert(&self, job: &NewJob) -> Result<(), StoreError>;
    /// Inserts the job under the tenant's idempotency key, in one
    /// transaction, unless the key already names a job of the tenant that
    /// exists and was keyed after `since` (ms).
    fn insert_once(
        &self,
        job: &NewJob,
        key: &Idempotency,
        since: i64,
    ) -> Result<Inserted, StoreError>;
    /// The job the tenant's key names (and its fingerprint), if it was keyed
    /// after `since` and still exists.
    fn find_idempotent(
        &self,
        tenant: &str,
        key: &str,
        since: i64,
    ) -> Result<Option<(Uuid, String)>, StoreError>;
    /// The tenant's queued jobs.
    fn queued_count(&self, tenant: &str) -> Result<usize, StoreError>;
    /// Forgets the keys given before `before` (ms); returns how many.
    fn expire_idempotency(&self, before: i64) -> Result<usize, StoreError>;
    fn get(&self, id: Uuid) -> Result<Option<JobRecord>, StoreError>;
    fn list(&self, query: &ListQuery) -> Result<Vec<JobRecord>, StoreError>;
    /// Moves the oldest queued job to running and returns it.
    fn claim_next(&self, now: i64) -> Result<Option<JobRecord>, StoreError>;
    /// Ends a running job; false when it was no longer running.
    fn finish(&self, id: Uuid, finish: &Finish, now: i64) -> Result<bool, StoreError>;
    /// [`JobStore::finish`] by the run that was the job's `attempt`-th
    /// start: a shared store refuses it when another run holds the job now
    /// (even one on the same replica); a store one process owns needs no more.
    fn finish_run(
        &self,
        id: Uuid,
        _attempt: u32,
        finish: &Finish,
        now: i64,
    ) -> Result<bool, StoreError> {
        self.finish(id, finish, now)
    }
    /// Cancels a queued job; false when it was no longer queued.
    fn cancel_queued(&self, id: Uuid, now: i64) -> Result<bool, StoreError>;
    /// Records that a client asked to cancel a running job; false when it was not running.
    fn request_cancel(&self, id: Uuid) -> Result<bool, StoreError>;
    /// Puts a running job back in the queue (graceful shutdown); false when it was not running.
    fn requeue(&self, id: Uuid) -> Result<bool, StoreError>;
    /// Puts a running job back in the queue after a transient failure (a
    /// full disk), its attempt counted and the reason kept in its error
    /// until it is claimed again; false when it was not running.
    fn retry_later(&self, id: Uuid, code: &str, message: &str) -> Result<bool, StoreError>;
    /// After a crash: jobs whose cancellation was requested are cancelled;
    /// other running jobs go back to the queue, or fail once they have been
    /// started `max_attempts` times (a job that kills the server must not
    /// kill it forever).
    fn recover(&self, max_attempts: u32, now: i64) -> Result<Recovery, StoreError>;
    /// Deletes a finished job; false when it is missing or not finished.
    fn delete_finished(&self, id: Uuid) -> Result<bool, StoreError>;
    /// Up to `limit` jobs that ended before `cutoff` (ms), oldest first: what
    /// the retention removes.
    fn finished_before(&self, cutoff: i64, limit: usize) -> Result<Vec<Uuid>, StoreError>;
    /// The number of jobs in each state.
    fn counts(&self) -> Result<Vec<(JobStatus, u64)>, StoreError>;
    /// Every job id (to find job directories without a job).
    fn all_ids(&self) -> Result<Vec<Uuid>, StoreError>;
    /// Checks that the store answers.
    fn ping(&self) -> Result<(), StoreError>;
    /// The job as [`JobStore::get`] would return it, if the store can answer
    /// at once from memory, without I/O; `None` means "ask `get`". Async
    /// callers use it to skip the blocking thread on the hot path.
    fn peek(&self, _id: Uuid) -> Option<JobRecord> {
        None
    }
    /// Whether other processes share the store (replicas of the service).
    /// Then the queue limits are the store's to enforce ([`JobStore::admit`]),
    /// running jobs are held under leases ([`JobStore::renew`],
    /// [`JobStore::reap_expired`]) and state changes made elsewhere are
    /// found by reading the store.
    fn is_shared(&self) -> bool {
        false
    }
    /// This process's name in a shared store's leases.
    fn replica(&self) -> Option<&str> {
        None
    }
    /// Inserts the job (under its idempotency key, if any) only if the
    /// queue limits allow it, in one transaction that no other admission
    /// interleaves with. Shared stores implement it; the default, for a
    /// store one process owns, relies on that process admitting one job at
    /// a time and is not atomic across processes.
    fn admit(
        &self,
        job: &NewJob,
        key: Option<&Idempotency>,
        since: i64,
        limits: &QueueLimits,
    ) -> Result<Admitted, StoreError> {
        let queued = self
            .counts()?
            .into_iter()
            .find(|(s, _)| *s == JobStatus::Queued)
            .map_or(0, |(_, n)| n as usize);
        if queued >= limits.capacity {
            return Ok(Admitted::QueueFull { queued });
        }
        if let Some(limit) = limits.tenant {
            let queued = self.queued_count(&job.tenant)?;
            if queued >= limit {
                return Ok(Admitted::TenantFull { queued });
            }
        }
        Ok(Admitted::Inserted(match key {
            Some(key) => self.insert_once(job, key, since)?,
            None => self.insert(job).map(|()| Inserted::New)?,
        }))
    }
    /// Extends this process's leases on its running jobs and stores their
    /// progress; says for each job whether it is still held. A store one
    /// process owns has no leases: every job is held.
    fn renew(
        &self,
        running: &[(Uuid, Option<(String, f64)>)],
    ) -> Result<Vec<(Uuid, Lease)>, StoreError> {
        Ok(running
            .iter()
            .map(|(id, _)| {
                (
                    *id,
                    Lease::Held {
                        cancel_requested: false,
                    },
                )
            })
            .collect())
    }
    /// Running jobs whose lease expired (their replica died or lost the
    /// database) are recovered as [`JobStore::recover`] does at a start.
    /// Nothing to do for a store one process owns.
    fn reap_expired(&self, _max_attempts: u32, _now: i64) -> Result<Recovery, StoreError> {
        Ok(Recovery::default())
    }
}

/// SQLite in WAL mode: one writer connection and a few readers, so status
/// polls never wait behind a write.
pub struct SqliteStore {
    writer: Mutex<Connection>,
    readers: Vec<Mutex<Connection>>,
    next_reader: AtomicUsize,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    tenant TEXT NOT NULL,
    kind TEXT NOT NULL,
    status TEXT NOT NULL,
    spec TEXT NOT NULL,
    created_at INTEGER NOT NULL,
    started_at INTEGER,
    finished_at INTEGER,
    attempts INTEGER NOT NULL DEFAULT 0,
    error_code TEXT,
    error_message TEXT,
    summary TEXT,
    cancel_requested INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS jobs_by_tenant ON jobs (tenant, seq);
CREATE INDEX IF NOT EXISTS jobs_by_status ON jobs (status, seq);
CREATE INDEX IF NOT EXISTS jobs_by_tenant_status ON jobs (tenant, status);
CREATE INDEX IF NOT EXISTS jobs_by_tenant_start ON jobs (tenant, started_at);
CREATE TABLE IF NOT EXISTS idempotency (
    tenant TEXT NOT NULL,
    key TEXT NOT NULL,
    fingerprint TEXT NOT NULL,
    job_id TEXT NOT NULL,
    created_at INTEGER NOT NULL,
    PRIMARY KEY (tenant, key)
);
";

const COLUMNS: &str = "seq, id, tenant, kind, status, spec, created_at, started_at, finished_at, \
                       attempts, error_code, error_message, summary, cancel_requested";

/// Brings a database created by an earlier version up to [`SCHEMA`].
fn migrate(conn: &Connection) -> Result<(), StoreError> {
    let mut stmt = conn.prepare("SELECT name FROM pragma_table_info('jobs')")?;
    let columns = stmt
        .query_map([], |row| row.get::<_, String>(0))?
        .collect::<Result<Vec<_>, _>>()?;
    if !columns.iter().any(|c| c == "cancel_requested") {
        conn.execute_batch(
            "ALTER TABLE jobs ADD COLUMN cancel_requested INTEGER NOT NULL DEFAULT 0",
        )?;
    }
    Ok(())
}

impl SqliteStore {
    /// Opens (creating if needed) the database file.
    pub fn open(path: &Path, readers: usize) -> Result<SqliteStore, StoreError> {
        let writer = Connection::open(path)?;
        // WAL lets readers run beside the writer; synchronous=FULL makes a
        // committed insert survive a power cut, which is what the 202 promises.
        writer.pragma_update(None, "journal_mode", "WAL")?;
        writer.pragma_update(None, "synchronous", "FULL")?;
        // A short WAL (checkpointed every 128 pages, cut back to 1 MiB after):
        // on a nearly full disk the log is what must still find room.
        writer.pragma_update(None, "wal_autocheckpoint", 128)?;
        writer.pragma_update(None, "journal_size_limit", 1 << 20)?;
        writer.busy_timeout(std::time::Duration::from_secs(5))?;
        writer.execute_batch(SCHEMA)?;
        migrate(&writer)?;
        let readers = (0..readers.max(1))
            .map(|_| {
                let conn = Connection::open_with_flags(
                    path,
                    OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
                )?;
                conn.busy_timeout(std::time::Duration::from_secs(5))?;
                Ok(Mutex::new(conn))
            })
            .collect::<Result<Vec<_>, StoreError>>()?;
        Ok(SqliteStore {
            writer: Mutex::new(writer),
            readers,
            next_reader: AtomicUsize::new(0),
        })
    }

    fn write<T>(
        &self,
        f: impl FnOnce(&mut Connection) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        // A poisoned lock means a panic mid-call; SQLite rolled the statement
        // back, so the connection is still consistent.
        let mut conn = self.writer.lock().unwrap_or_else(|e| e.into_inner());
        f(&mut conn)
    }

    fn read<T>(
        &self,
        f: impl FnOnce(&Connection) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        // Prefer an idle reader; otherwise wait on the next one in turn.
        for conn in &self.readers {
            if let Ok(conn) = conn.try_lock() {
                return f(&conn);
            }
        }
        let i = self.next_reader.fetch_add(1, Ordering::Relaxed) % self.readers.len();
        let conn = self.readers[i].lock().unwrap_or_else(|e| e.into_inner());
        f(&conn)
    }
}

fn record_from_row(row: &Row<'_>) -> rusqlite::Result<Result<JobRecord, StoreError>> {
    let id: String = row.get(1)?;
    let kind: String = row.get(3)?;
    let status: String = row.get(4)?;
    let attempts: i64 = row.get(9)?;
    let parsed = (|| {
        Ok(JobRecord {
            seq: row.get(0)?,
            id: Uuid::parse_str(&id).map_err(|_| StoreError::Corrupt(format!("job id `{id}`")))?,
            tenant: row.get(2)?,
            kind: JobKind::parse(&kind)
                .ok_or_else(|| StoreError::Corrupt(format!("job kind `{kind}`")))?,
            status: JobStatus::parse(&status)
                .ok_or_else(|| StoreError::Corrupt(format!("job status `{status}`")))?,
            spec: row.get(5)?,
            created_at: row.get(6)?,
            started_at: row.get(7)?,
            finished_at: row.get(8)?,
            attempts: u32::try_from(attempts).unwrap_or(u32::MAX),
            error_code: row.get(10)?,
            error_message: row.get(11)?,
            summary: row.get(12)?,
            cancel_requested: row.get(13)?,
            progress: None,
            finished_by: None,
        })
    })();
    Ok(parsed)
}

fn query_records(
    conn: &Connection,
    sql: &str,
    params: impl rusqlite::Params,
) -> Result<Vec<JobRecord>, StoreError> {
    let mut stmt = conn.prepare_cached(sql)?;
    let rows = stmt.query_map(params, record_from_row)?;
    let mut out = Vec::new();
    for row in rows {
        out.push(row??);
    }
    Ok(out)
}

/// The job a key names, if keyed after `since` and the job still exists.
fn keyed_job(
    conn: &Connection,
    tenant: &str,
    key: &str,
    since: i64,
) -> Result<Option<(Uuid, String)>, StoreError> {
    let found = conn
        .query_row(
            "SELECT i.job_id, i.fingerprint FROM idempotency i JOIN jobs j ON j.id = i.job_id \
             WHERE i.tenant = ?1 AND i.key = ?2 AND i.created_at >= ?3",
            params![tenant, key, since],
            |row| Ok((row.get::<_, String>(0)?, row.get::<_, String>(1)?)),
        )
        .optional()?;
    found
        .map(|(id, fingerprint)| {
            Uuid::parse_str(&id)
                .map(|id| (id, fingerprint))
                .map_err(|_| StoreError::Corrupt(format!("job id `{id}` is not a UUID")))
        })
        .transpose()
}

impl JobStore for SqliteStore {
    fn insert_once(
        &self,
        job: &NewJob,
        key: &Idempotency,
        since: i64,
    ) -> Result<Inserted, StoreError> {
        self.write(|conn| {
            let tx = conn.transaction()?;
            if let Some((id, fingerprint)) = keyed_job(&tx, &job.tenant, &key.key, since)? {
                return Ok(Inserted::Existing {
                    id,
                    same_request: fingerprint == key.fingerprint,
                });
            }
            tx.execute(
                "INSERT INTO jobs (id, tenant, kind, status, spec, created_at) VALUES (?1, ?2, ?3, 'queued', ?4, ?5)",
                params![job.id.to_string(), job.tenant, job.kind.as_str(), job.spec, job.created_at],
            )?;
            // An expired key, or one whose job was deleted, is taken over.
            tx.execute(
                "INSERT OR REPLACE INTO idempotency (tenant, key, fingerprint, job_id, created_at) VALUES (?1, ?2, ?3, ?4, ?5)",
                params![job.tenant, key.key, key.fingerprint, job.id.to_string(), job.created_at],
            )?;
            tx.commit()?;
            Ok(Inserted::New)
        })
    }

    fn find_idempotent(
        &self,
        tenant: &str,
        key: &str,
        since: i64,
    ) -> Result<Option<(Uuid, String)>, StoreError> {
        self.read(|conn| keyed_job(conn, tenant, key, since))
    }

    fn queued_count(&self, tenant: &str) -> Result<usize, StoreError> {
        self.read(|conn| {
            let n: i64 = conn.query_row(
                "SELECT COUNT(*) FROM jobs WHERE tenant = ?1 AND status = 'queued'",
                params![tenant],
                |row| row.get(0),
            )?;
            Ok(n as usize)
        })
    }

    fn expire_idempotency(&self, before: i64) -> Result<usize, StoreError> {
        self.write(|conn| {
            Ok(conn.execute(
                "DELETE FROM idempotency WHERE created_at < ?1",
                params![before],
            )?)
        })
    }

    fn insert(&self, job: &NewJob) -> Result<(), StoreError> {
        self.write(|conn| {
            conn.execute(
                "INSERT INTO jobs (id, tenant, kind, status, spec, created_at) VALUES (?1, ?2, ?3, 'queued', ?4, ?5)",
                params![job.id.to_string(), job.tenant, job.kind.as_str(), job.spec, job.created_at],
            )?;
            Ok(())
        })
    }

    fn get(&self, id: Uuid) -> Result<Option<JobRecord>, StoreError> {
        self.read(|conn| {
            let sql = format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1");
            let mut stmt = conn.prepare_cached(&sql)?;
            match stmt
                .query_row(params![id.to_string()], record_from_row)
                .optional()?
            {
                Some(record) => Ok(Some(record?)),
                None => Ok(None),
            }
        })
    }

    fn list(&self, query: &ListQuery) -> Result<Vec<JobRecord>, StoreError> {
        let before = query.before_seq.unwrap_or(i64::MAX);
        let limit = i64::try_from(query.limit).unwrap_or(i64::MAX);
        self.read(|conn| match query.status {
            Some(status) => query_records(
                conn,
                &format!(
                    "SELECT {COLUMNS} FROM jobs WHERE tenant = ?1 AND status = ?2 AND seq < ?3 ORDER BY seq DESC LIMIT ?4"
                ),
                params![query.tenant, status.as_str(), before, limit],
            ),
            None => query_records(
                conn,
                &format!(
                    "SELECT {COLUMNS} FROM jobs WHERE tenant = ?1 AND seq < ?2 ORDER BY seq DESC LIMIT ?3"
                ),
                params![query.tenant, before, limit],
            ),
        })
    }

    fn claim_next(&self, now: i64) -> Result<Option<JobRecord>, StoreError> {
        self.write(|conn| {
            // Tenants in turn: the queued job of the tenant with the fewest
            // running jobs, then of the one served least recently, then the
            // oldest. One tenant's full queue then delays another tenant's
            // job by one run at most, not by the whole queue.
            let sql = format!(
                "UPDATE jobs SET status = 'running', started_at = ?1, attempts = attempts + 1, \
                 error_code = NULL, error_message = NULL \
                 WHERE seq = (SELECT q.seq FROM jobs q WHERE q.status = 'queued' ORDER BY \
                   (SELECT COUNT(*) FROM jobs r WHERE r.tenant = q.tenant AND r.status = 'running'), \
                   COALESCE((SELECT MAX(s.started_at) FROM jobs s WHERE s.tenant = q.tenant), 0), \
                   q.seq LIMIT 1) \
                 RETURNING {COLUMNS}"
            );
            let mut records = query_records(conn, &sql, params![now])?;
            Ok(records.pop())
        })
    }

    fn finish(&self, id: Uuid, finish: &Finish, now: i64) -> Result<bool, StoreError> {
        let (status, code, message, summary) = finish.columns();
        self.write(|conn| {
            let changed = conn.execute(
                "UPDATE jobs SET status = ?2, finished_at = ?3, error_code = ?4, error_message = ?5, summary = ?6 \
                 WHERE id = ?1 AND status = 'running'",
                params![id.to_string(), status, now, code, message, summary],
            )?;
            Ok(changed == 1)
        })
    }

    fn cancel_queued(&self, id: Uuid, now: i64) -> Result<bool, StoreError> {
        self.write(|conn| {
            let changed = conn.execute(
                "UPDATE jobs SET status = 'cancelled', finished_at = ?2, error_code = 'cancelled', \
                 error_message = 'the job was cancelled' WHERE id = ?1 AND status = 'queued'",
                params![id.to_string(), now],
            )?;
            Ok(changed == 1)
        })
    }

    fn request_cancel(&self, id: Uuid) -> Result<bool, StoreError> {
        self.write(|conn| {
            let changed = conn.execute(
                "UPDATE jobs SET cancel_requested = 1 WHERE id = ?1 AND status = 'running'",
                params![id.to_string()],
            )?;
            Ok(changed == 1)
        })
    }

    fn requeue(&self, id: Uuid) -> Result<bool, StoreError> {
        self.write(|conn| {
            let changed = conn.execute(
                "UPDATE jobs SET status = 'queued', started_at = NULL, attempts = MAX(attempts - 1, 0) \
                 WHERE id = ?1 AND status = 'running'",
                params![id.to_string()],
            )?;
            Ok(changed == 1)
        })
    }

    fn retry_later(&self, id: Uuid, code: &str, message: &str) -> Result<bool, StoreError> {
        self.write(|conn| {
            let changed = conn.execute(
                "UPDATE jobs SET status = 'queued', started_at = NULL, error_code = ?2, error_message = ?3 \
                 WHERE id = ?1 AND status = 'running'",
                params![id.to_string(), code, message],
            )?;
            Ok(changed == 1)
        })
    }

    fn recover(&self, max_attempts: u32, now: i64) -> Result<Recovery, StoreError> {
        self.write(|conn| {
            let tx = conn.transaction()?;
            // `queued` too: a graceful stop may have put a job back in the
            // queue just as its cancellation was recorded.
            let cancelled = tx.execute(
                "UPDATE jobs SET status = 'cancelled', finished_at = ?1, error_code = 'cancelled', \
                 error_message = 'the job was cancelled' \
                 WHERE status IN ('running', 'queued') AND cancel_requested = 1",
                params![now],
            )?;
            let abandoned = tx.execute(
                "UPDATE jobs SET status = 'failed', finished_at = ?2, error_code = 'interrupted', \
                 error_message = 'the server stopped during each of the ' || attempts || ' runs of this job' \
                 WHERE status = 'running' AND attempts >= ?1",
                params![max_attempts, now],
            )?;
            let requeued = tx.execute(
                "UPDATE jobs SET status = 'queued', started_at = NULL WHERE status = 'running'",
                [],
            )?;
            tx.commit()?;
            Ok(Recovery {
                requeued,
                abandoned,
                cancelled,
            })
        })
    }

    fn delete_finished(&self, id: Uuid) -> Result<bool, StoreError> {
        self.write(|conn| {
            let changed = conn.execute(
                "DELETE FROM jobs WHERE id = ?1 AND status IN ('succeeded', 'failed', 'cancelled')",
                params![id.to_string()],
            )?;
            Ok(changed == 1)
        })
    }

    fn finished_before(&self, cutoff: i64, limit: usize) -> Result<Vec<Uuid>, StoreError> {
        self.read(|conn| {
            let mut stmt = conn.prepare_cached(
                "SELECT id FROM jobs WHERE status IN ('succeeded', 'failed', 'cancelled') AND finished_at < ?1 ORDER BY finished_at LIMIT ?2",
            )?;
            let ids = stmt
                .query_map(params![cutoff, limit as i64], |row| row.get::<_, String>(0))?
                .collect::<Result<Vec<_>, _>>()?;
            ids.iter()
                .map(|id| {
                    Uuid::parse_str(id)
                        .map_err(|_| StoreError::Corrupt(format!("job id `{id}` is not a UUID")))
                })
                .collect()
        })
    }

    fn counts(&self) -> Result<Vec<(JobStatus, u64)>, StoreError> {
        self.read(|conn| {
            let mut stmt =
                conn.prepare_cached("SELECT status, COUNT(*) FROM jobs GROUP BY status")?;
            let rows = stmt.query_map([], |row| {
                Ok((row.get::<_, String>(0)?, row.get::<_, i64>(1)?))
            })?;
            status_counts(rows.collect::<Result<Vec<_>, _>>()?)
        })
    }

    fn all_ids(&self) -> Result<Vec<Uuid>, StoreError> {
        self.read(|conn| {
            let mut stmt = conn.prepare_cached("SELECT id FROM jobs")?;
            let rows = stmt.query_map([], |row| row.get::<_, String>(0))?;
            let mut ids = Vec::new();
            for row in rows {
                let id = row?;
                ids.push(
                    Uuid::parse_str(&id)
                        .map_err(|_| StoreError::Corrupt(format!("job id `{id}`")))?,
                );
            }
            Ok(ids)
        })
    }

    fn ping(&self) -> Result<(), StoreError> {
        self.read(|conn| {
            conn.query_row("SELECT 1", [], |_| Ok(()))?;
            Ok(())
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A queued mesh job of `tenant` (for the stores' tests).
    pub(crate) fn job(tenant: &str, created_at: i64) -> NewJob {
        NewJob {
            id: Uuid::new_v4(),
            tenant: tenant.to_string(),
            kind: JobKind::Mesh,
            spec: "{}".to_string(),
            created_at,
        }
    }

    #[test]
    fn jobs_move_through_their_states_once() {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open(&dir.path().join("jobs.db"), 2).unwrap();
        let a = job("t1", 1);
        let b = job("t1", 2);
        store.insert(&a).unwrap();
        store.insert(&b).unwrap();

        // Oldest first; a claimed job cannot be cancelled as queued.
        let claimed = store.claim_next(10).unwrap().unwrap();
        assert_eq!(claimed.id, a.id);
        assert_eq!(claimed.status, JobStatus::Running);
        assert_eq!(claimed.attempts, 1);
        assert!(!store.cancel_queued(a.id, 11).unwrap());
        assert!(store.cancel_queued(b.id, 11).unwrap());
        assert!(store.claim_next(12).unwrap().is_none());

        // Only a running job finishes, and only once.
        let done = Finish::Succeeded {
            summary: "{\"nodes\":8}".into(),
        };
        assert!(store.finish(a.id, &done, 20).unwrap());
        assert!(!store.finish(a.id, &Finish::Cancelled, 21).unwrap());
        let a_now = store.get(a.id).unwrap().unwrap();
        assert_eq!(a_now.status, JobStatus::Succeeded);
        assert_eq!(a_now.finished_at, Some(20));
        assert_eq!(a_now.summary.as_deref(), Some("{\"nodes\":8}"));

        let counts = store.counts().unwrap();
        assert!(counts.contains(&(JobStatus::Succeeded, 1)));
        assert!(counts.contains(&(JobStatus::Cancelled, 1)));
        assert!(counts.contains(&(JobStatus::Queued, 0)));

        assert!(store.delete_finished(a.id).unwrap());
        assert!(store.get(a.id).unwrap().is_none());
    }

    #[test]
    fn lists_are_newest_first_per_tenant_with_a_cursor_and_a_filter() {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open(&dir.path().join("jobs.db"), 1).unwrap();
        let jobs: Vec<NewJob> = (0..5).map(|i| job("t1", i)).collect();
        for j in &jobs {
            store.insert(j).unwrap();
        }
        store.insert(&job("t2", 9)).unwrap();
        let first = store
            .list(&ListQuery {
                tenant: "t1".into(),
                status: None,
                before_seq: None,
                limit: 2,
            })
            .unwrap();
        assert_eq!(
            first.iter().map(|r| r.id).collect::<Vec<_>>(),
            vec![jobs[4].id, jobs[3].id]
        );
        let second = store
            .list(&ListQuery {
                tenant: "t1".into(),
                status: None,
                before_seq: Some(first[1].seq),
                limit: 10,
            })
            .unwrap();
        assert_eq!(
            second.iter().map(|r| r.id).collect::<Vec<_>>(),
            vec![jobs[2].id, jobs[1].id, jobs[0].id]
        );
        store.claim_next(5).unwrap();
        let running = store
            .list(&ListQuery {
                tenant: "t1".into(),
                status: Some(JobStatus::Running),
                before_seq: None,
                limit: 10,
            })
            .unwrap();
        assert_eq!(running.len(), 1);
        assert_eq!(running[0].id, jobs[0].id);
    }

    #[test]
    fn a_cancel_requested_during_a_run_survives_a_crash() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("jobs.db");
        let (a, b) = (job("t", 1), job("t", 2));
        {
            let store = SqliteStore::open(&path, 1).unwrap();
            store.insert(&a).unwrap();
            store.insert(&b).unwrap();
            assert!(!store.request_cancel(a.id).unwrap(), "a is not running yet");
            store.claim_next(3).unwrap();
            store.claim_next(3).unwrap();
            assert!(store.request_cancel(a.id).unwrap());
            assert!(store.get(a.id).unwrap().unwrap().cancel_requested);
            // Killed before the run reached a checkpoint.
        }
        let store = SqliteStore::open(&path, 1).unwrap();
        assert_eq!(
            store.recover(3, 4).unwrap(),
            Recovery {
                requeued: 1,
                abandoned: 0,
                cancelled: 1,
            }
        );
        let a_now = store.get(a.id).unwrap().unwrap();
        assert_eq!(a_now.status, JobStatus::Cancelled);
        assert_eq!(a_now.finished_at, Some(4));
        assert_eq!(a_now.error_code.as_deref(), Some("cancelled"));
        assert_eq!(store.get(b.id).unwrap().unwrap().status, JobStatus::Queued);
        assert_eq!(store.claim_next(5).unwrap().unwrap().id, b.id);
        assert!(
            store.claim_next(5).unwrap().is_none(),
            "a is never run again"
        );
    }

    #[test]
    fn a_database_of_the_previous_schema_is_migrated() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("jobs.db");
        let id = Uuid::new_v4();
        {
            let conn = Connection::open(&path).unwrap();
            conn.execute_batch(
                "CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE, \
                 tenant TEXT NOT NULL, kind TEXT NOT NULL, status TEXT NOT NULL, spec TEXT NOT NULL, \
                 created_at INTEGER NOT NULL, started_at INTEGER, finished_at INTEGER, \
                 attempts INTEGER NOT NULL DEFAULT 0, error_code TEXT, error_message TEXT, summary TEXT);",
            )
            .unwrap();
            conn.execute(
                "INSERT INTO jobs (id, tenant, kind, status, spec, created_at, started_at, attempts) \
                 VALUES (?1, 't', 'mesh', 'running', '{}', 1, 2, 1)",
                params![id.to_string()],
            )
            .unwrap();
        }
        let store = SqliteStore::open(&path, 1).unwrap();
        let record = store.get(id).unwrap().unwrap();
        assert!(!record.cancel_requested);
        assert!(store.request_cancel(id).unwrap());
        assert_eq!(store.recover(3, 5).unwrap().cancelled, 1);
    }

    #[test]
    fn recovery_requeues_interrupted_runs_and_gives_up_on_repeat_offenders() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("jobs.db");
        let (a, b) = (job("t", 1), job("t", 2));
        {
            let store = SqliteStore::open(&path, 1).unwrap();
            store.insert(&a).unwrap();
            store.insert(&b).unwrap();
            store.claim_next(3).unwrap();
            // The store is dropped mid-run, as a kill -9 would leave it.
        }
        let store = SqliteStore::open(&path, 1).unwrap();
        assert_eq!(
            store.recover(3, 4).unwrap(),
            Recovery {
                requeued: 1,
                abandoned: 0,
                cancelled: 0,
            }
        );
        assert_eq!(store.get(a.id).unwrap().unwrap().status, JobStatus::Queued);
        // a was started once; two more interrupted starts exhaust its three attempts.
        for _ in 0..2 {
            assert_eq!(store.claim_next(5).unwrap().unwrap().id, a.id);
            store.recover(3, 6).unwrap();
        }
        let a_now = store.get(a.id).unwrap().unwrap();
        assert_eq!(a_now.status, JobStatus::Failed);
        assert_eq!(a_now.error_code.as_deref(), Some("interrupted"));
        assert_eq!(store.get(b.id).unwrap().unwrap().status, JobStatus::Queued);
    }
}
