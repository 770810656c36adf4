//! The job store on PostgreSQL, shared by several replicas of the service
//! (`roimesh serve --database-url postgres://…`).
//!
//! What several writers need beyond [`super::store::SqliteStore`]:
//! - **Claims and leases.** A replica claims the next queued job with
//!   `SELECT … FOR UPDATE SKIP LOCKED` (two replicas never claim the same
//!   row, and neither waits for the other) and holds it under a lease: the
//!   job's row names the replica (`lease_owner`) and a deadline on the
//!   database's clock (`lease_expires_at`, so replicas' clocks need not
//!   agree). The replica renews its leases every tick ([`JobStore::renew`]),
//!   storing each job's progress on the way and reading back whether a
//!   client asked to cancel it. A replica that dies stops renewing; once a
//!   lease has expired any replica puts the job back in the queue
//!   ([`JobStore::reap_expired`]; attempts counted, failed after
//!   [`super::worker::MAX_ATTEMPTS`]). Every end of a run (`finish`,
//!   `requeue`, `retry_later`) is conditional on the lease still being the
//!   caller's, so a replica whose job was taken over cannot overwrite the
//!   new run's outcome: it learns at its next renewal or at its `finish`
//!   that the lease is gone, stops, and discards its result.
//! - **Admission in one place.** Queue capacity, the tenant's share and the
//!   idempotency keys are checked and the job inserted in one transaction
//!   under a transaction-scoped advisory lock ([`JobStore::admit`]), so two
//!   replicas cannot both take a queue's last slot or both insert a job
//!   for one key.
//! - **Migrations** are versioned (`roimesh_migrations`) and applied at
//!   start-up under a session advisory lock: replicas starting at once apply
//!   each version once, the later ones wait and find nothing to do.
//!
//! The client is the synchronous `postgres` crate (the store's trait
//! blocks; its callers are on blocking threads), pooled by r2d2. Tables are
//! prefixed `roimesh_` so the service can share a database with others.

use super::store::{
    Admitted, Finish, Idempotency, Inserted, JobKind, JobRecord, JobStatus, JobStore, Lease,
    ListQuery, NewJob, QueueLimits, Recovery, StoreError,
};
use postgres::types::Type;
use postgres::{NoTls, Row};
use r2d2_postgres::PostgresConnectionManager;
use std::str::FromStr;
use std::time::{Duration, Instant};
use uuid::Uuid;

type Pool = r2d2::Pool<PostgresConnectionManager<NoTls>>;
type Connection = r2d2::PooledConnection<PostgresConnectionManager<NoTls>>;

/// The schema, one entry per version; a version, once released, never changes.
const MIGRATIONS: &[(i32, &str)] = &[(
    1,
    "CREATE TABLE roimesh_jobs (
        seq BIGSERIAL PRIMARY KEY,
        id UUID NOT NULL UNIQUE,
        tenant TEXT NOT NULL,
        kind TEXT NOT NULL,
        status TEXT NOT NULL,
        spec TEXT NOT NULL,
        created_at BIGINT NOT NULL,
        started_at BIGINT,
        finished_at BIGINT,
        attempts INTEGER NOT NULL DEFAULT 0,
        error_code TEXT,
        error_message TEXT,
        summary TEXT,
        cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
        lease_owner TEXT,
        lease_expires_at BIGINT,
        progress_stage TEXT,
        progress_fraction DOUBLE PRECISION,
        finished_by TEXT
    );
    CREATE INDEX roimesh_jobs_by_tenant ON roimesh_jobs (tenant, seq);
    CREATE INDEX roimesh_jobs_by_status ON roimesh_jobs (status, seq);
    CREATE INDEX roimesh_jobs_by_tenant_status ON roimesh_jobs (tenant, status);
    CREATE INDEX roimesh_jobs_by_tenant_start ON roimesh_jobs (tenant, started_at);
    CREATE INDEX roimesh_jobs_leases ON roimesh_jobs (lease_expires_at) WHERE status = 'running';
    CREATE INDEX roimesh_jobs_cancel_requested ON roimesh_jobs (status) WHERE cancel_requested;
    CREATE TABLE roimesh_idempotency (
        tenant TEXT NOT NULL,
        key TEXT NOT NULL,
        fingerprint TEXT NOT NULL,
        job_id UUID NOT NULL,
        created_at BIGINT NOT NULL,
        PRIMARY KEY (tenant, key)
    );",
)];

/// Advisory lock keys (arbitrary, fixed): migrations, and admissions.
const MIGRATION_LOCK: i64 = 0x726f_696d_6d69_6772;
const ADMISSION_LOCK: i64 = 0x726f_696d_6164_6d69;

/// The database's clock in milliseconds: leases are timed by it alone.
const DB_NOW_MS: &str = "(EXTRACT(EPOCH FROM clock_timestamp()) * 1000)::BIGINT";
/// The same, fixed for a whole transaction (a lease must not expire
/// between two statements of one recovery).
const TX_NOW_MS: &str = "(EXTRACT(EPOCH FROM transaction_timestamp()) * 1000)::BIGINT";

const COLUMNS: &str = "seq, id, tenant, kind, status, spec, created_at, started_at, finished_at, \
                       attempts, error_code, error_message, summary, cancel_requested, \
                       progress_stage, progress_fraction, finished_by";

/// How a replica connects and holds its jobs.
#[derive(Clone, Debug)]
pub struct PgOptions {
    /// `postgres://user@host:port/database` (libpq URL or key=value form).
    pub url: String,
    /// This replica's name in the leases (unique among the replicas).
    pub replica: String,
    /// How long a claim lasts without renewal.
    pub lease: Duration,
    /// Pooled connections at most.
    pub connections: u32,
    /// How long a statement waits for a connection before the call fails
    /// as [`StoreError::Unavailable`].
    pub connect_timeout: Duration,
}

/// The job store on PostgreSQL; see the module docs.
pub struct PgStore {
    /// `None` only while being dropped.
    pool: Option<Pool>,
    /// Connections of their own for the lease renewals, so that a burst of
    /// status reads cannot make a lease lapse.
    lease_pool: Option<Pool>,
    /// Holds the session lock on this replica's name for the life of the
    /// process: a second process under the same name is refused.
    name_lock: Option<std::sync::Mutex<postgres::Client>>,
    replica: String,
    lease_ms: i64,
}

impl Drop for PgStore {
    fn drop(&mut self) {
        // The synchronous client starts a runtime as it closes, which Tokio
        // forbids on a thread that drives async tasks (the service drops its
        // store there at the end of a graceful stop).
        let (pool, lease_pool, name_lock) = (
            self.pool.take(),
            self.lease_pool.take(),
            self.name_lock.take(),
        );
        off_runtime(move || drop((pool, lease_pool, name_lock)));
    }
}

fn unavailable(e: impl std::fmt::Display) -> StoreError {
    StoreError::Unavailable(e.to_string())
}

impl PgStore {
    /// Connects, and applies the migrations this version knows; retries
    /// while the database does not answer, for `wait` at most (replicas
    /// may start before the database).
    pub fn open(options: &PgOptions, wait: Duration) -> Result<PgStore, StoreError> {
        let mut config = postgres::Config::from_str(&options.url)
            .map_err(|e| StoreError::Unavailable(format!("--database-url: {e}")))?;
        // A connection that stops answering (a half-open TCP connection, a
        // server gone without a word) fails within a few seconds rather than
        // hanging a lease renewal for minutes; no statement runs longer than
        // STATEMENT_TIMEOUT.
        config
            .connect_timeout(options.connect_timeout)
            .keepalives(true)
            .keepalives_idle(Duration::from_secs(5))
            .keepalives_interval(Duration::from_secs(1))
            .keepalives_retries(3)
            .tcp_user_timeout(options.connect_timeout.max(Duration::from_secs(1)))
            // The server's side of each session gives up on a dead client
            // as fast (else a crashed replica's name lock lingers for the
            // system's two-hour keepalive default).
            .options(&format!(
                "-c statement_timeout={} -c tcp_keepalives_idle=5 -c tcp_keepalives_interval=1 -c tcp_keepalives_count=3",
                STATEMENT_TIMEOUT.as_millis()
            ))
            .application_name(&format!("roimesh {}", options.replica));
        let deadline = Instant::now() + wait;
        let name_lock = loop {
            let attempt = migrate(&config).and_then(|()| lock_name(&config, &options.replica));
            match attempt {
                Ok(Some(client)) => break client,
                Ok(None) if Instant::now() < deadline => {
                    // A rolling restart: the previous process under this
                    // name is still stopping.
                    std::thread::sleep(Duration::from_millis(500));
                }
                Ok(None) => {
                    return Err(StoreError::NameInUse(options.replica.clone()));
                }
                Err(e) if e.is_unavailable() && Instant::now() < deadline => {
                    tracing::warn!("the job database does not answer yet: {e}");
                    std::thread::sleep(Duration::from_millis(500));
                }
                Err(e) => return Err(e),
            }
        };
        // Unchecked: connections are made as statements need them, so a
        // database that goes away later makes calls fail (and recover), not
        // the pool.
        // The main pool skips r2d2's test query at each checkout (a round
        // trip per status poll): reads are tried again on another connection
        // when theirs turns out closed (`read`), and writes check theirs
        // first (`conn`). The lease pool keeps the test.
        let pool = |size: u32, test: bool| {
            r2d2::Pool::builder()
                .max_size(size)
                .min_idle(Some(1))
                .test_on_check_out(test)
                .connection_timeout(options.connect_timeout)
                .build_unchecked(PostgresConnectionManager::new(config.clone(), NoTls))
        };
        Ok(PgStore {
            pool: Some(pool(options.connections.max(1), false)),
            lease_pool: Some(pool(2, true)),
            name_lock: Some(std::sync::Mutex::new(name_lock)),
            replica: options.replica.clone(),
            lease_ms: i64::try_from(options.lease.as_millis()).unwrap_or(i64::MAX / 4),
        })
    }

    /// This replica's name in the leases.
    pub fn replica(&self) -> &str {
        &self.replica
    }

    /// A connection for a write: checked with an empty query first, since
    /// a write is not tried again (it might have been applied). An idle
    /// pooled connection does not learn by itself that the server went
    /// away; a failed check marks it closed and r2d2 drops it.
    fn conn(&self) -> Result<Connection, StoreError> {
        let pool = self.pool.as_ref().expect("pool until dropped");
        for _ in 0..=pool.max_size() {
            let mut conn = pool.get().map_err(unavailable)?;
            if conn.simple_query("").is_ok() {
                return Ok(conn);
            }
        }
        Err(StoreError::Unavailable(
            "no connection to the job database answers".into(),
        ))
    }

    /// Runs a read, again on another connection while the one it had turns
    /// out closed (after a server restart every pooled connection is).
    fn read<T>(
        &self,
        f: impl Fn(&mut Connection) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        let pool = self.pool.as_ref().expect("pool until dropped");
        for _ in 0..pool.max_size() {
            let mut conn = pool.get().map_err(unavailable)?;
            match f(&mut conn) {
                Err(e) if e.is_unavailable() && conn.is_closed() => continue,
                other => return other,
            }
        }
        let mut conn = pool.get().map_err(unavailable)?;
        f(&mut conn)
    }

    fn lease_conn(&self) -> Result<Connection, StoreError> {
        self.lease_pool
            .as_ref()
            .expect("pool until dropped")
            .get()
            .map_err(unavailable)
    }
}

/// No statement may run longer (the longest, a claim over a long queue,
/// takes milliseconds).
const STATEMENT_TIMEOUT: Duration = Duration::from_secs(10);

/// A connection holding the session lock on the replica's name, or `None`
/// when another process holds it.
fn lock_name(
    config: &postgres::Config,
    replica: &str,
) -> Result<Option<postgres::Client>, StoreError> {
    let mut client = config.connect(NoTls)?;
    let locked: bool = client
        .query_one(
            "SELECT pg_try_advisory_lock(hashtext('roimesh replica ' || $1))",
            &[&replica],
        )?
        .get(0);
    Ok(locked.then_some(client))
}

/// Applies the missing migrations on a connection of its own, so the
/// session lock goes with it whatever happens.
fn migrate(config: &postgres::Config) -> Result<(), StoreError> {
    let mut client = config.connect(NoTls)?;
    client.execute("SELECT pg_advisory_lock($1)", &[&MIGRATION_LOCK])?;
    client.batch_execute(
        "CREATE TABLE IF NOT EXISTS roimesh_migrations (
            version INTEGER PRIMARY KEY,
            applied_at TIMESTAMPTZ NOT NULL DEFAULT now()
        )",
    )?;
    for &(version, sql) in MIGRATIONS {
        let mut tx = client.transaction()?;
        let applied = tx
            .query_opt(
                "SELECT 1 FROM roimesh_migrations WHERE version = $1",
                &[&version],
            )?
            .is_some();
        if !applied {
            tx.batch_execute(sql)?;
            tx.execute(
                "INSERT INTO roimesh_migrations (version) VALUES ($1)",
                &[&version],
            )?;
            tracing::info!(version, "job database migrated");
        }
        tx.commit()?;
    }
    let newest: Option<i32> = client
        .query_one("SELECT MAX(version) FROM roimesh_migrations", &[])?
        .get(0);
    let known = MIGRATIONS.last().map_or(0, |m| m.0);
    if newest.unwrap_or(0) > known {
        return Err(StoreError::Corrupt(format!(
            "the job database is at schema version {} and this roimesh knows versions up to {known}: run the newer roimesh",
            newest.unwrap_or(0)
        )));
    }
    Ok(())
}

fn record(row: &Row) -> Result<JobRecord, StoreError> {
    let kind: String = row.try_get(3)?;
    let status: String = row.try_get(4)?;
    let attempts: i32 = row.try_get(9)?;
    let stage: Option<String> = row.try_get(14)?;
    let fraction: Option<f64> = row.try_get(15)?;
    let finished_by: Option<String> = row.try_get(16)?;
    Ok(JobRecord {
        seq: row.try_get(0)?,
        id: row.try_get(1)?,
        tenant: row.try_get(2)?,
        kind: JobKind::parse(&kind)
            .ok_or_else(|| StoreError::Corrupt(format!("job kind `{kind}`")))?,
        status: JobStatus::parse(&status)
            .ok_or_else(|| StoreError::Corrupt(format!("job status `{status}`")))?,
        spec: row.try_get(5)?,
        created_at: row.try_get(6)?,
        started_at: row.try_get(7)?,
        finished_at: row.try_get(8)?,
        attempts: u32::try_from(attempts).unwrap_or(0),
        error_code: row.try_get(10)?,
        error_message: row.try_get(11)?,
        summary: row.try_get(12)?,
        cancel_requested: row.try_get(13)?,
        progress: stage.zip(fraction),
        finished_by,
    })
}

fn records(rows: &[Row]) -> Result<Vec<JobRecord>, StoreError> {
    rows.iter().map(record).collect()
}

/// The job a key names, if keyed after `since` and the job still exists.
fn keyed_job(
    client: &mut impl postgres::GenericClient,
    tenant: &str,
    key: &str,
    since: i64,
) -> Result<Option<(Uuid, String)>, StoreError> {
    Ok(client
        .query_opt(
            "SELECT i.job_id, i.fingerprint FROM roimesh_idempotency i \
             JOIN roimesh_jobs j ON j.id = i.job_id \
             WHERE i.tenant = $1 AND i.key = $2 AND i.created_at >= $3",
            &[&tenant, &key, &since],
        )?
        .map(|row| (row.get(0), row.get(1))))
}

fn insert_job(client: &mut impl postgres::GenericClient, job: &NewJob) -> Result<(), StoreError> {
    client.execute(
        "INSERT INTO roimesh_jobs (id, tenant, kind, status, spec, created_at) \
         VALUES ($1, $2, $3, 'queued', $4, $5)",
        &[
            &job.id,
            &job.tenant,
            &job.kind.as_str(),
            &job.spec,
            &job.created_at,
        ],
    )?;
    Ok(())
}

/// Inserts the job and its key (an expired key, or one whose job was
/// deleted, is taken over) unless the key names a live job.
fn insert_keyed(
    tx: &mut postgres::Transaction,
    job: &NewJob,
    key: &Idempotency,
    since: i64,
) -> Result<Inserted, StoreError> {
    if let Some((id, fingerprint)) = keyed_job(tx, &job.tenant, &key.key, since)? {
        return Ok(Inserted::Existing {
            id,
            same_request: fingerprint == key.fingerprint,
        });
    }
    insert_job(tx, job)?;
    tx.execute(
        "INSERT INTO roimesh_idempotency (tenant, key, fingerprint, job_id, created_at) \
         VALUES ($1, $2, $3, $4, $5) ON CONFLICT (tenant, key) DO UPDATE SET \
         fingerprint = EXCLUDED.fingerprint, job_id = EXCLUDED.job_id, created_at = EXCLUDED.created_at",
        &[&job.tenant, &key.key, &key.fingerprint, &job.id, &job.created_at],
    )?;
    Ok(Inserted::New)
}

fn count(row: &Row, i: usize) -> usize {
    usize::try_from(row.get::<_, i64>(i)).unwrap_or(0)
}

impl JobStore for PgStore {
    fn insert(&self, job: &NewJob) -> Result<(), StoreError> {
        insert_job(&mut *self.conn()?, job)
    }

    fn insert_once(
        &self,
        job: &NewJob,
        key: &Idempotency,
        since: i64,
    ) -> Result<Inserted, StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        // Serialised with every admission: two replicas given the same key
        // at once must not both insert.
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&ADMISSION_LOCK])?;
        let inserted = insert_keyed(&mut tx, job, key, since)?;
        tx.commit()?;
        Ok(inserted)
    }

    fn admit(
        &self,
        job: &NewJob,
        key: Option<&Idempotency>,
        since: i64,
        limits: &QueueLimits,
    ) -> Result<Admitted, StoreError> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&ADMISSION_LOCK])?;
        if let Some(key) = key {
            if let Some((id, fingerprint)) = keyed_job(&mut tx, &job.tenant, &key.key, since)? {
                return Ok(Admitted::Inserted(Inserted::Existing {
                    id,
                    same_request: fingerprint == key.fingerprint,
                }));
            }
        }
        let row = tx.query_one(
            "SELECT COUNT(*), COUNT(*) FILTER (WHERE tenant = $1) FROM roimesh_jobs WHERE status = 'queued'",
            &[&job.tenant],
        )?;
        let (queued, tenant_queued) = (count(&row, 0), count(&row, 1));
        if queued >= limits.capacity {
            return Ok(Admitted::QueueFull { queued });
        }
        if limits.tenant.is_some_and(|limit| tenant_queued >= limit) {
            return Ok(Admitted::TenantFull {
                queued: tenant_queued,
            });
        }
        let inserted = match key {
            Some(key) => insert_keyed(&mut tx, job, key, since)?,
            None => {
                insert_job(&mut tx, job)?;
                Inserted::New
            }
        };
        tx.commit()?;
        Ok(Admitted::Inserted(inserted))
    }

    fn find_idempotent(
        &self,
        tenant: &str,
        key: &str,
        since: i64,
    ) -> Result<Option<(Uuid, String)>, StoreError> {
        self.read(|conn| keyed_job(&mut **conn, tenant, key, since))
    }

    fn queued_count(&self, tenant: &str) -> Result<usize, StoreError> {
        let row = self.read(|conn| {
            Ok(conn.query_typed_one(
                "SELECT COUNT(*) FROM roimesh_jobs WHERE tenant = $1 AND status = 'queued'",
                &[(&tenant, Type::TEXT)],
            )?)
        })?;
        Ok(count(&row, 0))
    }

    fn expire_idempotency(&self, before: i64) -> Result<usize, StoreError> {
        let n = self.conn()?.execute(
            "DELETE FROM roimesh_idempotency WHERE created_at < $1",
            &[&before],
        )?;
        Ok(n as usize)
    }

    fn get(&self, id: Uuid) -> Result<Option<JobRecord>, StoreError> {
        // Typed: one round trip, no prepared statement (the status poll).
        let sql = format!("SELECT {COLUMNS} FROM roimesh_jobs WHERE id = $1");
        self.read(|conn| {
            conn.query_typed_opt(sql.as_str(), &[(&id, Type::UUID)])?
                .map(|row| record(&row))
                .transpose()
        })
    }

    fn list(&self, query: &ListQuery) -> Result<Vec<JobRecord>, StoreError> {
        let before = query.before_seq.unwrap_or(i64::MAX);
        let limit = i64::try_from(query.limit).unwrap_or(i64::MAX);
        let rows = self.read(|conn| Ok(match query.status {
            Some(status) => conn.query_typed(
                format!(
                    "SELECT {COLUMNS} FROM roimesh_jobs WHERE tenant = $1 AND status = $2 AND seq < $3 \
                     ORDER BY seq DESC LIMIT $4"
                )
                .as_str(),
                &[
                    (&query.tenant, Type::TEXT),
                    (&status.as_str(), Type::TEXT),
                    (&before, Type::INT8),
                    (&limit, Type::INT8),
                ],
            )?,
            None => conn.query_typed(
                format!(
                    "SELECT {COLUMNS} FROM roimesh_jobs WHERE tenant = $1 AND seq < $2 \
                     ORDER BY seq DESC LIMIT $3"
                )
                .as_str(),
                &[
                    (&query.tenant, Type::TEXT),
                    (&before, Type::INT8),
                    (&limit, Type::INT8),
                ],
            )?,
        }))?;
        records(&rows)
    }

    fn claim_next(&self, now: i64) -> Result<Option<JobRecord>, StoreError> {
        // The same order as SQLite's (tenants in turn: fewest running, then
        // least recently served, then the oldest job), skipping rows another
        // replica is claiming this instant.
        let sql = format!(
            "WITH next AS ( \
               SELECT q.seq FROM roimesh_jobs q WHERE q.status = 'queued' ORDER BY \
                 (SELECT COUNT(*) FROM roimesh_jobs r WHERE r.tenant = q.tenant AND r.status = 'running'), \
                 COALESCE((SELECT MAX(s.started_at) FROM roimesh_jobs s WHERE s.tenant = q.tenant), 0), \
                 q.seq \
               LIMIT 1 FOR UPDATE SKIP LOCKED) \
             UPDATE roimesh_jobs SET status = 'running', started_at = $1, attempts = attempts + 1, \
               error_code = NULL, error_message = NULL, lease_owner = $2, \
               lease_expires_at = {DB_NOW_MS} + $3, progress_stage = NULL, progress_fraction = NULL \
             FROM next WHERE roimesh_jobs.seq = next.seq \
             RETURNING {}",
            COLUMNS
                .split(", ")
                .map(|c| format!("roimesh_jobs.{}", c.trim()))
                .collect::<Vec<_>>()
                .join(", ")
        );
        let rows = self.conn()?.query_typed(
            sql.as_str(),
            &[
                (&now, Type::INT8),
                (&self.replica, Type::TEXT),
                (&self.lease_ms, Type::INT8),
            ],
        )?;
        Ok(records(&rows)?.pop())
    }

    fn finish(&self, id: Uuid, finish: &Finish, now: i64) -> Result<bool, StoreError> {
        self.finish_where(id, None, finish, now)
    }

    fn finish_run(
        &self,
        id: Uuid,
        attempt: u32,
        finish: &Finish,
        now: i64,
    ) -> Result<bool, StoreError> {
        self.finish_where(id, Some(attempt), finish, now)
    }

    fn cancel_queued(&self, id: Uuid, now: i64) -> Result<bool, StoreError> {
        let changed = self.conn()?.execute(
            "UPDATE roimesh_jobs SET status = 'cancelled', finished_at = $2, error_code = 'cancelled', \
             error_message = 'the job was cancelled' WHERE id = $1 AND status = 'queued'",
            &[&id, &now],
        )?;
        Ok(changed == 1)
    }

    fn request_cancel(&self, id: Uuid) -> Result<bool, StoreError> {
        let changed = self.conn()?.execute(
            "UPDATE roimesh_jobs SET cancel_requested = TRUE WHERE id = $1 AND status = 'running'",
            &[&id],
        )?;
        Ok(changed == 1)
    }

    fn requeue(&self, id: Uuid) -> Result<bool, StoreError> {
        let changed = self.conn()?.execute(
            "UPDATE roimesh_jobs SET status = 'queued', started_at = NULL, attempts = GREATEST(attempts - 1, 0), \
             lease_owner = NULL, lease_expires_at = NULL, progress_stage = NULL, progress_fraction = NULL \
             WHERE id = $1 AND status = 'running' AND lease_owner = $2",
            &[&id, &self.replica],
        )?;
        Ok(changed == 1)
    }

    fn retry_later(&self, id: Uuid, code: &str, message: &str) -> Result<bool, StoreError> {
        let changed = self.conn()?.execute(
            "UPDATE roimesh_jobs SET status = 'queued', started_at = NULL, error_code = $2, error_message = $3, \
             lease_owner = NULL, lease_expires_at = NULL, progress_stage = NULL, progress_fraction = NULL \
             WHERE id = $1 AND status = 'running' AND lease_owner = $4",
            &[&id, &code, &message, &self.replica],
        )?;
        Ok(changed == 1)
    }

    /// At a replica's start: the jobs a previous process under this
    /// replica's name held, recovered at once (it is gone: a name is one
    /// process at a time). Other replicas' expired leases are left to the
    /// lease loop, which waits until the database has answered it for a
    /// lease's time.
    fn recover(&self, max_attempts: u32, now: i64) -> Result<Recovery, StoreError> {
        self.recover_leases(max_attempts, now, Some(&self.replica), false)
    }

    fn delete_finished(&self, id: Uuid) -> Result<bool, StoreError> {
        let changed = self.conn()?.execute(
            "DELETE FROM roimesh_jobs WHERE id = $1 AND status IN ('succeeded', 'failed', 'cancelled')",
            &[&id],
        )?;
        Ok(changed == 1)
    }

    fn finished_before(&self, cutoff: i64, limit: usize) -> Result<Vec<Uuid>, StoreError> {
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        let rows = self.conn()?.query(
            "SELECT id FROM roimesh_jobs WHERE status IN ('succeeded', 'failed', 'cancelled') \
             AND finished_at < $1 ORDER BY finished_at LIMIT $2",
            &[&cutoff, &limit],
        )?;
        Ok(rows.iter().map(|row| row.get(0)).collect())
    }

    fn counts(&self) -> Result<Vec<(JobStatus, u64)>, StoreError> {
        let rows = self.read(|conn| {
            Ok(conn.query_typed(
                "SELECT status, COUNT(*) FROM roimesh_jobs GROUP BY status",
                &[],
            )?)
        })?;
        super::store::status_counts(rows.iter().map(|row| (row.get(0), row.get(1))))
    }

    fn all_ids(&self) -> Result<Vec<Uuid>, StoreError> {
        let rows = self.read(|conn| Ok(conn.query_typed("SELECT id FROM roimesh_jobs", &[])?))?;
        Ok(rows.iter().map(|row| row.get(0)).collect())
    }

    fn ping(&self) -> Result<(), StoreError> {
        self.read(|conn| Ok(conn.simple_query("SELECT 1").map(drop)?))
    }

    fn is_shared(&self) -> bool {
        true
    }

    fn replica(&self) -> Option<&str> {
        Some(&self.replica)
    }

    fn renew(
        &self,
        running: &[(Uuid, Option<(String, f64)>)],
    ) -> Result<Vec<(Uuid, Lease)>, StoreError> {
        if running.is_empty() {
            // Still a round trip: the caller counts a renewal as the
            // database answering.
            self.lease_conn()?.simple_query("SELECT 1")?;
            return Ok(Vec::new());
        }
        let ids: Vec<Uuid> = running.iter().map(|(id, _)| *id).collect();
        let stages: Vec<Option<&str>> = running
            .iter()
            .map(|(_, p)| p.as_ref().map(|(s, _)| s.as_str()))
            .collect();
        let fractions: Vec<Option<f64>> = running
            .iter()
            .map(|(_, p)| p.as_ref().map(|(_, f)| *f))
            .collect();
        let sql = format!(
            "UPDATE roimesh_jobs SET lease_expires_at = {DB_NOW_MS} + $2, \
               progress_stage = COALESCE(v.stage, progress_stage), \
               progress_fraction = COALESCE(v.fraction, progress_fraction) \
             FROM unnest($3::uuid[], $4::text[], $5::float8[]) AS v(id, stage, fraction) \
             WHERE roimesh_jobs.id = v.id AND roimesh_jobs.status = 'running' \
               AND roimesh_jobs.lease_owner = $1 \
             RETURNING roimesh_jobs.id, roimesh_jobs.cancel_requested"
        );
        let rows = self.lease_conn()?.query_typed(
            sql.as_str(),
            &[
                (&self.replica, Type::TEXT),
                (&self.lease_ms, Type::INT8),
                (&ids, Type::UUID_ARRAY),
                (&stages, Type::TEXT_ARRAY),
                (&fractions, Type::FLOAT8_ARRAY),
            ],
        )?;
        let held: std::collections::HashMap<Uuid, bool> =
            rows.iter().map(|row| (row.get(0), row.get(1))).collect();
        Ok(ids
            .into_iter()
            .map(|id| {
                let lease = match held.get(&id) {
                    Some(&cancel_requested) => Lease::Held { cancel_requested },
                    None => Lease::Lost,
                };
                (id, lease)
            })
            .collect())
    }

    fn reap_expired(&self, max_attempts: u32, now: i64) -> Result<Recovery, StoreError> {
        self.recover_leases(max_attempts, now, None, true)
    }
}

impl PgStore {
    /// Ends a running job this replica holds (with `attempt`, only if it is
    /// still that start's run); records which replica's run it was.
    fn finish_where(
        &self,
        id: Uuid,
        attempt: Option<u32>,
        finish: &Finish,
        now: i64,
    ) -> Result<bool, StoreError> {
        let (status, code, message, summary) = finish.columns();
        let attempt = attempt.map(|a| i32::try_from(a).unwrap_or(i32::MAX));
        let changed = self.conn()?.execute(
            "UPDATE roimesh_jobs SET status = $2, finished_at = $3, error_code = $4, error_message = $5, \
             summary = $6, finished_by = lease_owner, lease_owner = NULL, lease_expires_at = NULL \
             WHERE id = $1 AND status = 'running' AND lease_owner = $7 \
               AND ($8::INTEGER IS NULL OR attempts = $8)",
            &[&id, &status, &now, &code, &message, &summary, &self.replica, &attempt],
        )?;
        Ok(changed == 1)
    }

    /// Recovers, in one transaction and as SQLite's start-up recovery does,
    /// the running jobs that `owner` held, and with `expired` those whose
    /// lease expired: cancelled if a cancel was asked, failed after
    /// `max_attempts` starts, else back in the queue.
    fn recover_leases(
        &self,
        max_attempts: u32,
        now: i64,
        owner: Option<&str>,
        expired: bool,
    ) -> Result<Recovery, StoreError> {
        let max_attempts = i32::try_from(max_attempts).unwrap_or(i32::MAX);
        let lost = |owner: usize| match expired {
            true => format!("(lease_expires_at < {TX_NOW_MS} OR lease_owner = ${owner})"),
            false => format!("lease_owner = ${owner}"),
        };
        let mut conn = self.lease_conn()?;
        let mut tx = conn.transaction()?;
        // `queued` too: a stopping replica may have put a job back in the
        // queue just as its cancellation was recorded.
        let cancelled = tx.execute(
            format!(
                "UPDATE roimesh_jobs SET status = 'cancelled', finished_at = $1, error_code = 'cancelled', \
                 error_message = 'the job was cancelled', lease_owner = NULL, lease_expires_at = NULL \
                 WHERE cancel_requested AND (status = 'queued' OR (status = 'running' AND {}))",
                lost(2)
            )
            .as_str(),
            &[&now, &owner],
        )?;
        let abandoned = tx.execute(
            format!(
                "UPDATE roimesh_jobs SET status = 'failed', finished_at = $1, error_code = 'interrupted', \
                 error_message = 'the server stopped during each of the ' || attempts || ' runs of this job', \
                 lease_owner = NULL, lease_expires_at = NULL \
                 WHERE status = 'running' AND attempts >= $2 AND {}",
                lost(3)
            )
            .as_str(),
            &[&now, &max_attempts, &owner],
        )?;
        let requeued = tx.execute(
            format!(
                "UPDATE roimesh_jobs SET status = 'queued', started_at = NULL, lease_owner = NULL, \
                 lease_expires_at = NULL, progress_stage = NULL, progress_fraction = NULL \
                 WHERE status = 'running' AND {}",
                lost(1)
            )
            .as_str(),
            &[&owner],
        )?;
        tx.commit()?;
        Ok(Recovery {
            requeued: requeued as usize,
            abandoned: abandoned as usize,
            cancelled: cancelled as usize,
        })
    }
}

/// The environment variable naming the PostgreSQL server the tests use
/// (`postgres://postgres@127.0.0.1:5432/test` under `.ci/run`); without it
/// the PostgreSQL tests say they were skipped.
pub const TEST_DATABASE_ENV: &str = "ROIMESH_TEST_DATABASE_URL";

/// A throwaway database on the server of an admin URL, dropped (with
/// its connections) when this goes out of scope: each PostgreSQL test
/// gets a schema of its own.
pub struct ScratchDatabase {
    admin: String,
    name: String,
    /// The URL of the scratch database.
    pub url: String,
}

impl ScratchDatabase {
    /// Creates `roimesh_scratch_<random>` on the server `admin_url` names.
    /// May be called from async code (the client runs on a thread of its own).
    pub fn create(admin_url: &str) -> Result<ScratchDatabase, StoreError> {
        let name = format!("roimesh_scratch_{}", Uuid::new_v4().simple());
        off_runtime(|| {
            let mut admin = postgres::Client::connect(admin_url, NoTls)?;
            admin.batch_execute(&format!("CREATE DATABASE {name}"))
        })?;
        // The URL with its path (the database) replaced, query kept.
        let (base, query) = admin_url.split_once('?').unwrap_or((admin_url, ""));
        let authority_end = base
            .find("://")
            .map(|i| i + 3)
            .and_then(|start| base[start..].find('/').map(|j| start + j))
            .unwrap_or(base.len());
        let mut url = format!("{}/{name}", &base[..authority_end]);
        if !query.is_empty() {
            url = format!("{url}?{query}");
        }
        Ok(ScratchDatabase {
            admin: admin_url.to_string(),
            name,
            url,
        })
    }

    /// The scratch database of the server [`TEST_DATABASE_ENV`] names, or
    /// `None` (after saying the test is skipped) when it is not set; under
    /// CI (`CI=true`) a missing server fails the test instead.
    pub fn for_test(test: &str) -> Option<ScratchDatabase> {
        match std::env::var(TEST_DATABASE_ENV) {
            Ok(url) => Some(
                ScratchDatabase::create(&url)
                    .unwrap_or_else(|e| panic!("{test}: cannot create a database on {url}: {e}")),
            ),
            Err(_) if std::env::var("CI").as_deref() == Ok("true") => {
                panic!("{test}: {TEST_DATABASE_ENV} is not set, and CI needs the PostgreSQL tests")
            }
            Err(_) => {
                eprintln!(
                    "{test}: skipped: set {TEST_DATABASE_ENV} to a PostgreSQL server to run it"
                );
                None
            }
        }
    }
}

impl Drop for ScratchDatabase {
    fn drop(&mut self) {
        let (admin, name) = (&self.admin, &self.name);
        off_runtime(|| {
            if let Ok(mut admin) = postgres::Client::connect(admin, NoTls) {
                let _ =
                    admin.batch_execute(&format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"));
            }
        });
    }
}

/// Runs `f` on a thread of its own: the synchronous client starts a
/// runtime, which Tokio forbids on a thread that drives async tasks.
fn off_runtime<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    std::thread::scope(|s| s.spawn(f).join()).unwrap_or_else(|p| std::panic::resume_unwind(p))
}

#[cfg(test)]
mod tests {
    use super::super::store::tests::job;
    use super::*;

    fn options(url: &str, replica: &str, lease_ms: u64) -> PgOptions {
        PgOptions {
            url: url.to_string(),
            replica: replica.to_string(),
            lease: Duration::from_millis(lease_ms),
            connections: 4,
            connect_timeout: Duration::from_secs(3),
        }
    }

    #[test]
    fn replicas_starting_at_once_migrate_once() {
        let Some(db) = ScratchDatabase::for_test("replicas_starting_at_once_migrate_once") else {
            return;
        };
        let stores: Vec<PgStore> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..4)
                .map(|i| {
                    let url = db.url.clone();
                    s.spawn(move || {
                        PgStore::open(&options(&url, &format!("r{i}"), 30_000), Duration::ZERO)
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().unwrap().unwrap())
                .collect()
        });
        let versions: i64 = stores[0]
            .conn()
            .unwrap()
            .query_one("SELECT COUNT(*) FROM roimesh_migrations", &[])
            .unwrap()
            .get(0);
        assert_eq!(versions, MIGRATIONS.len() as i64);
        // A newer database than this code is refused, not used.
        stores[0]
            .conn()
            .unwrap()
            .execute("INSERT INTO roimesh_migrations (version) VALUES (999)", &[])
            .unwrap();
        let newer = PgStore::open(&options(&db.url, "late", 30_000), Duration::ZERO);
        assert!(matches!(newer, Err(StoreError::Corrupt(_))));
    }

    #[test]
    fn two_replicas_never_claim_one_job_and_only_the_holder_ends_it() {
        let Some(db) = ScratchDatabase::for_test("two_replicas_never_claim_one_job") else {
            return;
        };
        let a = PgStore::open(&options(&db.url, "a", 30_000), Duration::ZERO).unwrap();
        let b = PgStore::open(&options(&db.url, "b", 30_000), Duration::ZERO).unwrap();
        let jobs: Vec<NewJob> = (0..200).map(|i| job(&format!("t{}", i % 3), i)).collect();
        for j in &jobs {
            a.insert(j).unwrap();
        }
        // Both replicas claim as fast as they can, from two threads each.
        let claimed: Vec<(String, Uuid)> = std::thread::scope(|s| {
            let handles: Vec<_> = [&a, &b, &a, &b]
                .into_iter()
                .map(|store| {
                    s.spawn(move || {
                        let mut mine = Vec::new();
                        while let Some(job) = store.claim_next(1).unwrap() {
                            mine.push((store.replica().to_string(), job.id));
                        }
                        mine
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().unwrap())
                .collect()
        });
        assert_eq!(claimed.len(), jobs.len());
        let distinct: std::collections::HashSet<Uuid> = claimed.iter().map(|c| c.1).collect();
        assert_eq!(distinct.len(), jobs.len(), "a job was claimed twice");
        assert!(claimed.iter().any(|c| c.0 == "a") && claimed.iter().any(|c| c.0 == "b"));
        let (owner, id) = claimed[0].clone();
        let (holder, other) = if owner == "a" { (&a, &b) } else { (&b, &a) };
        let done = Finish::Succeeded {
            summary: "{}".into(),
        };
        assert!(
            !other.finish(id, &done, 5).unwrap(),
            "a non-holder ended the job"
        );
        assert!(!other.requeue(id).unwrap());
        assert!(holder.finish(id, &done, 5).unwrap());
        assert_eq!(a.get(id).unwrap().unwrap().status, JobStatus::Succeeded);
    }

    #[test]
    fn an_expired_lease_is_taken_over_and_the_old_holder_learns_it() {
        let Some(db) = ScratchDatabase::for_test("an_expired_lease_is_taken_over") else {
            return;
        };
        let a = PgStore::open(&options(&db.url, "a", 300), Duration::ZERO).unwrap();
        let b = PgStore::open(&options(&db.url, "b", 300), Duration::ZERO).unwrap();
        let j = job("t", 1);
        a.insert(&j).unwrap();
        let claimed = a.claim_next(2).unwrap().unwrap();
        assert_eq!(claimed.attempts, 1);
        // Renewed with progress, within the lease: nothing to reap.
        let progress = Some(("fit".to_string(), 0.5));
        assert_eq!(
            a.renew(&[(j.id, progress.clone())]).unwrap(),
            vec![(
                j.id,
                Lease::Held {
                    cancel_requested: false
                }
            )]
        );
        assert_eq!(b.reap_expired(3, 3).unwrap(), Recovery::default());
        assert_eq!(b.get(j.id).unwrap().unwrap().progress, progress);
        // A cancel recorded through b reaches a at its next renewal.
        assert!(b.request_cancel(j.id).unwrap());
        assert_eq!(
            a.renew(&[(j.id, None)]).unwrap()[0].1,
            Lease::Held {
                cancel_requested: true
            }
        );
        b.conn()
            .unwrap()
            .execute(
                "UPDATE roimesh_jobs SET cancel_requested = FALSE WHERE id = $1",
                &[&j.id],
            )
            .unwrap();
        // a stops renewing (it died); after the lease, b re-queues and runs it.
        std::thread::sleep(Duration::from_millis(400));
        let reaped = b.reap_expired(3, 4).unwrap();
        assert_eq!(reaped.requeued, 1);
        let again = b.claim_next(5).unwrap().unwrap();
        assert_eq!((again.id, again.attempts), (j.id, 2));
        assert_eq!(again.progress, None);
        assert_eq!(a.renew(&[(j.id, None)]).unwrap()[0].1, Lease::Lost);
        let done = Finish::Succeeded {
            summary: "{}".into(),
        };
        assert!(!a.finish(j.id, &done, 6).unwrap());
        assert!(b.finish(j.id, &done, 6).unwrap());
        // Started MAX times without an end: failed, not run forever.
        let k = job("t", 7);
        a.insert(&k).unwrap();
        for _ in 0..3 {
            a.claim_next(8).unwrap().unwrap();
            std::thread::sleep(Duration::from_millis(400));
            b.reap_expired(3, 9).unwrap();
        }
        let failed = b.get(k.id).unwrap().unwrap();
        assert_eq!(failed.status, JobStatus::Failed);
        assert_eq!(failed.error_code.as_deref(), Some("interrupted"));
    }

    #[test]
    fn a_restarted_replica_takes_its_jobs_back_at_once() {
        let Some(db) = ScratchDatabase::for_test("a_restarted_replica_takes_its_jobs_back") else {
            return;
        };
        let first = PgStore::open(&options(&db.url, "a", 60_000), Duration::ZERO).unwrap();
        let other = PgStore::open(&options(&db.url, "b", 60_000), Duration::ZERO).unwrap();
        let (j, k) = (job("t", 1), job("t", 2));
        first.insert(&j).unwrap();
        first.insert(&k).unwrap();
        first.claim_next(3).unwrap().unwrap();
        other.claim_next(3).unwrap().unwrap();
        drop(first);
        let again = PgStore::open(&options(&db.url, "a", 60_000), Duration::ZERO).unwrap();
        let recovery = again.recover(3, 4).unwrap();
        // Its own job back in the queue; b's, whose lease holds, untouched.
        assert_eq!(recovery.requeued, 1);
        assert_eq!(again.get(j.id).unwrap().unwrap().status, JobStatus::Queued);
        assert_eq!(again.get(k.id).unwrap().unwrap().status, JobStatus::Running);
    }

    #[test]
    fn admissions_from_several_replicas_keep_the_limits_and_the_keys() {
        let Some(db) = ScratchDatabase::for_test("admissions_keep_the_limits") else {
            return;
        };
        let stores: Vec<PgStore> = (0..3)
            .map(|i| PgStore::open(&options(&db.url, &format!("r{i}"), 30_000), Duration::ZERO))
            .collect::<Result<_, _>>()
            .unwrap();
        let limits = QueueLimits {
            capacity: 10,
            tenant: Some(6),
        };
        // 3 replicas x 8 threads submit at once: 10 admitted, never more,
        // and no tenant past its 6.
        let outcomes: Vec<Admitted> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..24)
                .map(|i| {
                    let store = &stores[i % 3];
                    let limits = &limits;
                    s.spawn(move || {
                        let tenant = if i % 2 == 0 { "even" } else { "odd" };
                        store
                            .admit(&job(tenant, i as i64), None, 0, limits)
                            .unwrap()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let inserted = outcomes
            .iter()
            .filter(|o| matches!(o, Admitted::Inserted(Inserted::New)))
            .count();
        assert_eq!(inserted, 10, "{outcomes:?}");
        for tenant in ["even", "odd"] {
            assert!(stores[0].queued_count(tenant).unwrap() <= 6);
        }
        // One key sent to every replica at once: one job.
        let key = Idempotency {
            key: "k1".into(),
            fingerprint: "f".into(),
        };
        let roomy = QueueLimits {
            capacity: 100,
            tenant: None,
        };
        let keyed: Vec<Admitted> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..9)
                .map(|i| {
                    let (store, key, roomy) = (&stores[i % 3], &key, &roomy);
                    s.spawn(move || store.admit(&job("keyed", 50), Some(key), 0, roomy).unwrap())
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        let new = keyed
            .iter()
            .filter(|o| matches!(o, Admitted::Inserted(Inserted::New)))
            .count();
        assert_eq!(new, 1, "{keyed:?}");
        assert!(keyed.iter().all(|o| matches!(
            o,
            Admitted::Inserted(
                Inserted::New
                    | Inserted::Existing {
                        same_request: true,
                        ..
                    }
            )
        )));
        assert_eq!(stores[1].queued_count("keyed").unwrap(), 1);
    }

    #[test]
    fn tenants_take_turns_whichever_replica_claims() {
        let Some(db) = ScratchDatabase::for_test("tenants_take_turns") else {
            return;
        };
        let a = PgStore::open(&options(&db.url, "a", 30_000), Duration::ZERO).unwrap();
        let b = PgStore::open(&options(&db.url, "b", 30_000), Duration::ZERO).unwrap();
        // One tenant fills the queue first; another's job comes last.
        let busy: Vec<NewJob> = (0..5).map(|i| job("busy", i)).collect();
        for j in &busy {
            a.insert(j).unwrap();
        }
        let late = job("late", 10);
        b.insert(&late).unwrap();
        let first = a.claim_next(11).unwrap().unwrap();
        assert_eq!(first.id, busy[0].id);
        // The other replica's next claim goes to the tenant with nothing
        // running, not to the busy tenant's next job.
        let second = b.claim_next(12).unwrap().unwrap();
        assert_eq!(second.id, late.id);
        let third = a.claim_next(13).unwrap().unwrap();
        assert_eq!(third.id, busy[1].id);
    }

    #[test]
    fn an_unreachable_database_is_reported_as_unavailable() {
        // Nothing listens on port 1: no server is needed for this one.
        let url = "postgres://postgres@127.0.0.1:1/none";
        let Err(e) = PgStore::open(&options(url, "a", 1000), Duration::ZERO) else {
            panic!("opened a store on a closed port");
        };
        assert!(e.is_unavailable(), "{e}");
    }
}
