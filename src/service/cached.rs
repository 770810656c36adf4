//! An in-memory view of the job store, for the status polls.
//!
//! `GET /v1/jobs/{id}` is what clients repeat most. Served from SQLite, every
//! poll is a hand-off to a blocking thread and a database read, and under load
//! those hand-offs (thread wake-ups, a growing blocking pool queueing on the
//! reader connections) make the latency tail. [`CachedStore`] wraps the
//! durable store and keeps the job records in memory, so a poll is a map
//! lookup on the async thread ([`JobStore::peek`]).
//!
//! The durable store stays the source of truth. Every state change is written
//! there first; then the memory entry is replaced by the record read back
//! from the store. So a state is visible only once it is durable, and memory
//! never holds a state the store does not. Changes pass one ordering lock, so
//! two changes of the same job reach memory in the order they reached the
//! store; polls never take that lock (they read the map under a read-write
//! lock that writers hold only for an insert), so a poll never waits for a
//! write and its fsync.
//!
//! Sound only while this process is the only writer of the store (the
//! embedded SQLite store): a queue shared by several machines needs a change
//! feed from the database instead. Memory holds every job seen since start-up
//! that has not finished, and the `finished_capacity` most recently finished
//! ones; a job not in memory is read from the store (and kept) when asked for.

use super::store::{
    Finish, Idempotency, Inserted, JobRecord, JobStatus, JobStore, ListQuery, NewJob, Recovery,
    StoreError,
};
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Mutex, RwLock};
use uuid::Uuid;

/// Finished jobs kept in memory by default (about a kilobyte each).
pub const DEFAULT_FINISHED_CAPACITY: usize = 10_000;

#[derive(Default)]
struct View {
    jobs: HashMap<Uuid, JobRecord>,
    /// Finished jobs, oldest first, for eviction. May hold ids that have
    /// since been removed; eviction skips them.
    finished_order: VecDeque<Uuid>,
    /// Entries of `jobs` that are finished.
    finished: usize,
}

impl View {
    fn put(&mut self, record: JobRecord, capacity: usize) {
        let id = record.id;
        let was_finished = self.jobs.get(&id).map(|r| r.status.is_terminal());
        let now_finished = record.status.is_terminal();
        match (was_finished, now_finished) {
            (Some(true), false) => self.finished -= 1,
            (Some(false) | None, true) => {
                self.finished_order.push_back(id);
                self.finished += 1;
            }
            _ => {}
        }
        self.jobs.insert(id, record);
        while self.finished > capacity {
            let Some(oldest) = self.finished_order.pop_front() else {
                break;
            };
            if self
                .jobs
                .get(&oldest)
                .is_some_and(|r| r.status.is_terminal())
            {
                self.jobs.remove(&oldest);
                self.finished -= 1;
            }
        }
    }

    fn remove(&mut self, id: Uuid) {
        if let Some(record) = self.jobs.remove(&id) {
            if record.status.is_terminal() {
                self.finished -= 1;
            }
        }
        // Deleted jobs leave stale ids behind; drop them before they outgrow the view.
        if self.finished_order.len() > 2 * self.finished + 1024 {
            let jobs = &self.jobs;
            let mut seen = HashSet::new();
            self.finished_order.retain(|id| {
                jobs.get(id).is_some_and(|r| r.status.is_terminal()) && seen.insert(*id)
            });
        }
    }
}

/// A [`JobStore`] with its records mirrored in memory; see the module docs.
pub struct CachedStore<S> {
    inner: S,
    /// Held across "change the store, then update memory".
    order: Mutex<()>,
    view: RwLock<View>,
    finished_capacity: usize,
}

impl<S: JobStore> CachedStore<S> {
    pub fn new(inner: S, finished_capacity: usize) -> CachedStore<S> {
        CachedStore {
            inner,
            order: Mutex::new(()),
            view: RwLock::new(View::default()),
            finished_capacity,
        }
    }

    /// The durable store underneath.
    pub fn inner(&self) -> &S {
        &self.inner
    }

    /// Finished jobs now in memory.
    pub fn finished_in_memory(&self) -> usize {
        self.read_view().finished
    }

    fn read_view(&self) -> std::sync::RwLockReadGuard<'_, View> {
        // Plain map updates: the view stays consistent across a panic.
        self.view.read().unwrap_or_else(|e| e.into_inner())
    }

    fn write_view(&self) -> std::sync::RwLockWriteGuard<'_, View> {
        self.view.write().unwrap_or_else(|e| e.into_inner())
    }

    fn ordered(&self) -> std::sync::MutexGuard<'_, ()> {
        self.order.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Replaces the memory entry of `id` by what the store now holds. Called
    /// under the ordering lock, after every change (also a failed one: memory
    /// must not keep a state the store may have left).
    fn refresh(&self, id: Uuid) -> Result<Option<JobRecord>, StoreError> {
        match self.inner.get(id) {
            Ok(Some(record)) => {
                self.write_view()
                    .put(record.clone(), self.finished_capacity);
                Ok(Some(record))
            }
            Ok(None) => {
                self.write_view().remove(id);
                Ok(None)
            }
            Err(e) => {
                // Unknown state: forget it, so the next read asks the store.
                self.write_view().remove(id);
                Err(e)
            }
        }
    }

    /// Runs a change of job `id` on the store, then refreshes its memory entry.
    fn change<T>(
        &self,
        id: Uuid,
        f: impl FnOnce(&S) -> Result<T, StoreError>,
    ) -> Result<T, StoreError> {
        let _order = self.ordered();
        let result = f(&self.inner);
        if let Err(e) = self.refresh(id) {
            tracing::warn!(job = %id, "cannot read back a job after a change: {e}");
        }
        result
    }
}

impl<S: JobStore> JobStore for CachedStore<S> {
    fn insert(&self, job: &NewJob) -> Result<(), StoreError> {
        self.change(job.id, |s| s.insert(job))
    }

    fn insert_once(
        &self,
        job: &NewJob,
        key: &Idempotency,
        since: i64,
    ) -> Result<Inserted, StoreError> {
        self.change(job.id, |s| s.insert_once(job, key, since))
    }

    fn find_idempotent(
        &self,
        tenant: &str,
        key: &str,
        since: i64,
    ) -> Result<Option<(Uuid, String)>, StoreError> {
        self.inner.find_idempotent(tenant, key, since)
    }

    fn expire_idempotency(&self, before: i64) -> Result<usize, StoreError> {
        self.inner.expire_idempotency(before)
    }

    fn queued_count(&self, tenant: &str) -> Result<usize, StoreError> {
        self.inner.queued_count(tenant)
    }

    fn get(&self, id: Uuid) -> Result<Option<JobRecord>, StoreError> {
        if let Some(record) = self.peek(id) {
            return Ok(Some(record));
        }
        // Unknown ids are answered without the ordering lock; a job that
        // exists is read again under it, so no change can slip in between
        // the read and the memory update.
        if self.inner.get(id)?.is_none() {
            return Ok(None);
        }
        let _order = self.ordered();
        self.refresh(id)
    }

    fn list(&self, query: &ListQuery) -> Result<Vec<JobRecord>, StoreError> {
        self.inner.list(query)
    }

    fn claim_next(&self, now: i64) -> Result<Option<JobRecord>, StoreError> {
        let _order = self.ordered();
        let claimed = self.inner.claim_next(now)?;
        if let Some(record) = &claimed {
            // RETURNING gave the row as committed: no need to read it back.
            self.write_view()
                .put(record.clone(), self.finished_capacity);
        }
        Ok(claimed)
    }

    fn finish(&self, id: Uuid, finish: &Finish, now: i64) -> Result<bool, StoreError> {
        self.change(id, |s| s.finish(id, finish, now))
    }

    fn cancel_queued(&self, id: Uuid, now: i64) -> Result<bool, StoreError> {
        self.change(id, |s| s.cancel_queued(id, now))
    }

    fn request_cancel(&self, id: Uuid) -> Result<bool, StoreError> {
        self.change(id, |s| s.request_cancel(id))
    }

    fn requeue(&self, id: Uuid) -> Result<bool, StoreError> {
        self.change(id, |s| s.requeue(id))
    }

    fn retry_later(&self, id: Uuid, code: &str, message: &str) -> Result<bool, StoreError> {
        self.change(id, |s| s.retry_later(id, code, message))
    }

    fn recover(&self, max_attempts: u32, now: i64) -> Result<Recovery, StoreError> {
        let _order = self.ordered();
        let result = self.inner.recover(max_attempts, now);
        // Many rows may have changed; memory refills on the next reads.
        *self.write_view() = View::default();
        result
    }

    fn delete_finished(&self, id: Uuid) -> Result<bool, StoreError> {
        self.change(id, |s| s.delete_finished(id))
    }

    fn finished_before(&self, cutoff: i64, limit: usize) -> Result<Vec<Uuid>, StoreError> {
        self.inner.finished_before(cutoff, limit)
    }

    fn counts(&self) -> Result<Vec<(JobStatus, u64)>, StoreError> {
        self.inner.counts()
    }

    fn all_ids(&self) -> Result<Vec<Uuid>, StoreError> {
        self.inner.all_ids()
    }

    fn ping(&self) -> Result<(), StoreError> {
        self.inner.ping()
    }

    fn peek(&self, id: Uuid) -> Option<JobRecord> {
        self.read_view().jobs.get(&id).cloned()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::store::SqliteStore;
    use proptest::prelude::*;

    #[derive(Clone, Debug)]
    enum Op {
        Insert,
        Claim,
        Succeed(usize),
        Fail(usize),
        CancelRun(usize),
        CancelQueued(usize),
        RequestCancel(usize),
        Requeue(usize),
        Delete(usize),
        Get(usize),
        /// Drop the store (a kill -9) and open it again.
        Restart,
    }

    fn op() -> impl Strategy<Value = Op> {
        prop_oneof![
            3 => Just(Op::Insert),
            3 => Just(Op::Claim),
            2 => (0..8usize).prop_map(Op::Succeed),
            1 => (0..8usize).prop_map(Op::Fail),
            1 => (0..8usize).prop_map(Op::CancelRun),
            1 => (0..8usize).prop_map(Op::CancelQueued),
            1 => (0..8usize).prop_map(Op::RequestCancel),
            1 => (0..8usize).prop_map(Op::Requeue),
            1 => (0..8usize).prop_map(Op::Delete),
            2 => (0..8usize).prop_map(Op::Get),
            1 => Just(Op::Restart),
        ]
    }

    const CAPACITY: usize = 2;

    fn open(path: &std::path::Path) -> CachedStore<SqliteStore> {
        CachedStore::new(SqliteStore::open(path, 1).unwrap(), CAPACITY)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        /// After every change, what memory shows is what the database holds,
        /// and it is still there after a crash and a reopening.
        #[test]
        fn memory_shows_exactly_what_the_database_holds(ops in prop::collection::vec(op(), 1..30)) {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("jobs.db");
            let mut store = open(&path);
            let mut ids: Vec<Uuid> = Vec::new();
            let pick = |ids: &[Uuid], i: usize| (!ids.is_empty()).then(|| ids[i % ids.len()]);
            for (t, op) in ops.into_iter().enumerate() {
                let now = t as i64;
                match op {
                    Op::Insert => {
                        let id = Uuid::new_v4();
                        store.insert(&NewJob {
                            id,
                            tenant: "t".into(),
                            kind: crate::service::store::JobKind::Mesh,
                            spec: "{}".into(),
                            created_at: now,
                        }).unwrap();
                        ids.push(id);
                    }
                    Op::Claim => {
                        store.claim_next(now).unwrap();
                    }
                    Op::Succeed(i) | Op::Fail(i) | Op::CancelRun(i) => {
                        if let Some(id) = pick(&ids, i) {
                            let finish = match op {
                                Op::Succeed(_) => Finish::Succeeded { summary: "{\"nodes\":1}".into() },
                                Op::Fail(_) => Finish::Failed { code: "x".into(), message: "y".into() },
                                _ => Finish::Cancelled,
                            };
                            store.finish(id, &finish, now).unwrap();
                        }
                    }
                    Op::CancelQueued(i) => if let Some(id) = pick(&ids, i) {
                        store.cancel_queued(id, now).unwrap();
                    },
                    Op::RequestCancel(i) => if let Some(id) = pick(&ids, i) {
                        store.request_cancel(id).unwrap();
                    },
                    Op::Requeue(i) => if let Some(id) = pick(&ids, i) {
                        store.requeue(id).unwrap();
                    },
                    Op::Delete(i) => if let Some(id) = pick(&ids, i) {
                        store.delete_finished(id).unwrap();
                    },
                    Op::Get(i) => if let Some(id) = pick(&ids, i) {
                        prop_assert_eq!(store.get(id).unwrap(), store.inner().get(id).unwrap());
                    },
                    Op::Restart => {
                        let visible: Vec<JobRecord> = ids.iter().filter_map(|&id| store.peek(id)).collect();
                        drop(store);
                        store = open(&path);
                        // Before recovery rewrites the interrupted runs: every
                        // state a client could have seen was durable.
                        for record in &visible {
                            prop_assert_eq!(store.inner().get(record.id).unwrap(), Some(record.clone()));
                        }
                        store.recover(3, now).unwrap();
                        for record in &visible {
                            let now_status = store.get(record.id).unwrap().unwrap().status;
                            let expected = match record.status {
                                JobStatus::Running | JobStatus::Queued if record.cancel_requested => {
                                    vec![JobStatus::Cancelled]
                                }
                                JobStatus::Running => vec![JobStatus::Queued, JobStatus::Failed],
                                other => vec![other],
                            };
                            prop_assert!(
                                expected.contains(&now_status),
                                "{:?} became {:?} on restart", record, now_status
                            );
                        }
                    }
                }
                for &id in &ids {
                    if let Some(shown) = store.peek(id) {
                        prop_assert_eq!(Some(shown), store.inner().get(id).unwrap());
                    }
                }
                prop_assert!(store.finished_in_memory() <= CAPACITY);
            }
        }
    }

    #[test]
    fn unfinished_jobs_are_served_from_memory_and_old_finished_ones_from_the_store() {
        let dir = tempfile::tempdir().unwrap();
        let store = CachedStore::new(
            SqliteStore::open(&dir.path().join("jobs.db"), 1).unwrap(),
            1,
        );
        let new = |created_at| NewJob {
            id: Uuid::new_v4(),
            tenant: "t".into(),
            kind: crate::service::store::JobKind::Mesh,
            spec: "{}".into(),
            created_at,
        };
        let (a, b) = (new(1), new(2));
        store.insert(&a).unwrap();
        store.insert(&b).unwrap();
        assert_eq!(store.peek(a.id).unwrap().status, JobStatus::Queued);
        let claimed = store.claim_next(3).unwrap().unwrap();
        assert_eq!(store.peek(a.id), Some(claimed));
        for id in [a.id, b.id] {
            if id == b.id {
                store.claim_next(4).unwrap();
            }
            store
                .finish(
                    id,
                    &Finish::Succeeded {
                        summary: "{}".into(),
                    },
                    5,
                )
                .unwrap();
        }
        // Capacity 1: the older finished job left memory, the store still answers.
        assert_eq!(store.peek(a.id), None);
        assert_eq!(store.peek(b.id).unwrap().status, JobStatus::Succeeded);
        assert_eq!(
            store.get(a.id).unwrap().unwrap().status,
            JobStatus::Succeeded
        );
        assert_eq!(store.peek(a.id).unwrap().finished_at, Some(5));
        assert_eq!(store.peek(b.id), None, "reading a back evicted b");
        assert!(store.delete_finished(a.id).unwrap());
        assert_eq!(store.peek(a.id), None);
        assert_eq!(store.get(a.id).unwrap(), None);
    }
}
