//! [`Store`] on SQLite (rusqlite with SQLite compiled in).
//!
//! One writing connection behind a mutex (SQLite serialises writers anyway) and, for a file
//! database, a small pool of read-only connections ([`READERS`]): a file database runs in WAL
//! mode, where readers see the last committed state without waiting for a write in progress, so
//! reads (listings, `/readyz`, the job runner's look-ups) never queue behind a slow write or a
//! long transaction (a crash loses at most the last transaction); foreign keys are on. An
//! in-memory database is private to its one connection, which then serves reads too. The schema
//! is a list of migrations; `PRAGMA user_version` records how many have run, and
//! [`SqliteStore::open`] runs the missing ones in order, each in its own transaction.

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, MutexGuard, TryLockError};
use std::time::Duration;

use rusqlite::{Connection, OpenFlags, OptionalExtension, TransactionBehavior, params};
use serde_json::Value;

use super::time::now_ms;
use super::{
    DatasetFormat, DatasetInfo, DatasetRecord, Documents, JobOutcome, JobRecord, JobStatus, Lease,
    ListFilter, ModelInfo, ModelRecord, NewDataset, NewJob, NewModel, NewPlan, PlanRecord, RobotId,
    RobotRecord, Store, StoreError, StoreResult, filter_params, from_json, new_id, not_held,
    opt_json, robot_id, to_json,
};
use crate::robot::RobotSpec;

/// Schema migrations, in order; entry `i` brings the schema from version `i` to `i + 1`.
/// Never edit a released entry: append a new one.
const MIGRATIONS: &[&str] = &[
    // 1: all tables of the first service release.
    r#"
    CREATE TABLE meta (
        key   TEXT PRIMARY KEY,
        value TEXT NOT NULL
    );
    CREATE TABLE robots (
        id                 TEXT PRIMARY KEY,
        spec               TEXT NOT NULL,
        next_model_version INTEGER NOT NULL DEFAULT 1,
        created_at         INTEGER NOT NULL,
        updated_at         INTEGER NOT NULL
    );
    CREATE TABLE models (
        robot_id   TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        version    INTEGER NOT NULL,
        method     TEXT NOT NULL,
        document   TEXT NOT NULL,
        metrics    TEXT NOT NULL,
        active     INTEGER NOT NULL DEFAULT 0 CHECK (active IN (0, 1)),
        created_at INTEGER NOT NULL,
        PRIMARY KEY (robot_id, version)
    );
    CREATE UNIQUE INDEX models_one_active ON models(robot_id) WHERE active = 1;
    CREATE TABLE plans (
        id         TEXT PRIMARY KEY,
        robot_id   TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        request    TEXT NOT NULL,
        plan       TEXT NOT NULL,
        created_at INTEGER NOT NULL
    );
    CREATE INDEX plans_robot ON plans(robot_id, created_at);
    CREATE TABLE datasets (
        id         TEXT PRIMARY KEY,
        robot_id   TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        summary    TEXT NOT NULL,
        format     TEXT NOT NULL,
        content    BLOB NOT NULL,
        created_at INTEGER NOT NULL
    );
    CREATE INDEX datasets_robot ON datasets(robot_id, created_at);
    CREATE TABLE jobs (
        id               TEXT PRIMARY KEY,
        robot_id         TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        kind             TEXT NOT NULL,
        status           TEXT NOT NULL
                         CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
        settings         TEXT NOT NULL,
        progress         TEXT,
        result           TEXT,
        error            TEXT,
        cancel_requested INTEGER NOT NULL DEFAULT 0,
        created_at       INTEGER NOT NULL,
        started_at       INTEGER,
        finished_at      INTEGER,
        updated_at       INTEGER NOT NULL
    );
    CREATE INDEX jobs_status ON jobs(status, created_at);
    CREATE INDEX jobs_robot ON jobs(robot_id, created_at);
    "#,
    // 2: work cycles, stored like plans.
    r#"
    CREATE TABLE cycles (
        id         TEXT PRIMARY KEY,
        robot_id   TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        request    TEXT NOT NULL,
        plan       TEXT NOT NULL,
        created_at INTEGER NOT NULL
    );
    CREATE INDEX cycles_robot ON cycles(robot_id, created_at);
    "#,
    // 3: job leases: the claim count (fencing token), who holds a running job and until when.
    r#"
    ALTER TABLE jobs ADD COLUMN attempt INTEGER NOT NULL DEFAULT 0;
    ALTER TABLE jobs ADD COLUMN lease_owner TEXT;
    ALTER TABLE jobs ADD COLUMN lease_expires_at INTEGER;
    "#,
];

/// The schema version this build writes.
pub const SCHEMA_VERSION: i64 = MIGRATIONS.len() as i64;

/// Read-only connections of a file database.
pub const READERS: usize = 4;

/// The SQLite store.
pub struct SqliteStore {
    /// Read-only connections (none in memory: reads use `conn`). Declared first so that they
    /// close before the writer, which as the last connection checkpoints the WAL.
    readers: Vec<Mutex<Connection>>,
    conn: Mutex<Connection>,
    /// Where a read that finds every reader busy waits.
    next_reader: AtomicUsize,
}

impl SqliteStore {
    /// Opens (creating the file and its directory if needed) and migrates a database file.
    pub fn open(path: &Path) -> StoreResult<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| {
                StoreError::Backend(format!("cannot create directory {}: {e}", dir.display()))
            })?;
        }
        let conn = Connection::open(path).map_err(|e| {
            StoreError::Backend(format!("cannot open database {}: {e}", path.display()))
        })?;
        let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
        if !mode.eq_ignore_ascii_case("wal") {
            tracing::warn!(journal_mode = %mode, "SQLite did not switch to WAL");
        }
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        let mut store = Self::setup(conn)?;
        // After the migrations, so that readers see the current schema.
        for _ in 0..READERS {
            let reader = Connection::open_with_flags(
                path,
                OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
            )
            .map_err(|e| {
                StoreError::Backend(format!("cannot open database {}: {e}", path.display()))
            })?;
            reader.busy_timeout(Duration::from_secs(5))?;
            store.readers.push(Mutex::new(reader));
        }
        Ok(store)
    }

    /// A fresh database in memory (tests, `--db :memory:`).
    pub fn in_memory() -> StoreResult<Self> {
        Self::setup(Connection::open_in_memory()?)
    }

    fn setup(mut conn: Connection) -> StoreResult<Self> {
        conn.busy_timeout(Duration::from_secs(5))?;
        conn.pragma_update(None, "foreign_keys", "ON")?;
        migrate(&mut conn)?;
        Ok(Self {
            readers: Vec::new(),
            conn: Mutex::new(conn),
            next_reader: AtomicUsize::new(0),
        })
    }

    /// Bounds the database's size to about `max_bytes` (at least what it holds now): a write
    /// that would grow it beyond fails as [`StoreError::Unavailable`], like a full disk.
    /// Returns the bound in bytes, a whole number of pages.
    pub fn limit_size(&self, max_bytes: u64) -> StoreResult<u64> {
        let conn = self.conn();
        let page_size: i64 = conn.pragma_query_value(None, "page_size", |r| r.get(0))?;
        let page_size = u64::try_from(page_size).unwrap_or(4096).max(1);
        let pages = (max_bytes / page_size).clamp(1, i64::MAX as u64);
        let set: i64 = conn.query_row(&format!("PRAGMA max_page_count = {pages}"), [], |r| {
            r.get(0)
        })?;
        Ok(u64::try_from(set).unwrap_or(0) * page_size)
    }

    /// The schema version of the open database.
    pub fn schema_version(&self) -> StoreResult<i64> {
        Ok(self
            .conn()
            .pragma_query_value(None, "user_version", |r| r.get(0))?)
    }

    /// Runs SQL on the connection that writes (tests: failures injected with `TEMP` triggers).
    #[cfg(test)]
    pub(crate) fn execute_batch(&self, sql: &str) -> StoreResult<()> {
        Ok(self.conn().execute_batch(sql)?)
    }

    /// A connection for reads: a free reader, else (all busy) one of them in turn; the writer
    /// for an in-memory database.
    pub(super) fn reader(&self) -> MutexGuard<'_, Connection> {
        for reader in &self.readers {
            match reader.try_lock() {
                Ok(guard) => return guard,
                Err(TryLockError::Poisoned(e)) => return e.into_inner(),
                Err(TryLockError::WouldBlock) => {}
            }
        }
        if self.readers.is_empty() {
            return self.conn();
        }
        let i = self.next_reader.fetch_add(1, Ordering::Relaxed) % self.readers.len();
        self.readers[i].lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The connection that writes.
    pub(super) fn conn(&self) -> MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave a half-done transaction behind (rusqlite
        // rolls back on drop), so a poisoned lock is still usable.
        self.conn.lock().unwrap_or_else(|e| e.into_inner())
    }
}

fn migrate(conn: &mut Connection) -> StoreResult<()> {
    let version: i64 = conn.pragma_query_value(None, "user_version", |r| r.get(0))?;
    if version > SCHEMA_VERSION {
        return Err(StoreError::Backend(format!(
            "the database has schema version {version}, newer than this jouleplan's \
             {SCHEMA_VERSION}: use a newer jouleplan"
        )));
    }
    for (i, sql) in MIGRATIONS
        .iter()
        .enumerate()
        .skip(usize::try_from(version).unwrap_or(0))
    {
        let tx = conn.transaction()?;
        tx.execute_batch(sql)?;
        tx.pragma_update(None, "user_version", (i + 1) as i64)?;
        tx.commit()?;
        tracing::info!(schema_version = i + 1, "migrated the database");
    }
    Ok(())
}

/// Whether an error is a uniqueness (primary key) violation.
fn is_unique_violation(e: &rusqlite::Error) -> bool {
    matches!(
        e,
        rusqlite::Error::SqliteFailure(f, _)
            if f.extended_code.get() == rusqlite::ffi::SQLITE_CONSTRAINT_PRIMARYKEY
                || f.extended_code.get() == rusqlite::ffi::SQLITE_CONSTRAINT_UNIQUE
    )
}

/// A row read into the tuple of its columns, in SELECT order (rusqlite's `TryFrom<&Row>`).
fn columns<T>(r: &rusqlite::Row<'_>) -> rusqlite::Result<T>
where
    for<'a> T: TryFrom<&'a rusqlite::Row<'a>, Error = rusqlite::Error>,
{
    T::try_from(r)
}

const ROBOT_SELECT: &str = "SELECT r.id, r.spec, r.created_at, r.updated_at, \
     (SELECT m.version FROM models m WHERE m.robot_id = r.id AND m.active = 1) \
     FROM robots r";

type RobotRow = (String, String, i64, i64, Option<i64>);

fn robot_record((id, spec, created_at, updated_at, active): RobotRow) -> StoreResult<RobotRecord> {
    Ok(RobotRecord {
        id: robot_id(id)?,
        spec: from_json(&spec)?,
        active_model_version: active,
        created_at,
        updated_at,
    })
}

fn get_robot(conn: &Connection, id: &RobotId) -> StoreResult<Option<RobotRecord>> {
    conn.query_row(
        &format!("{ROBOT_SELECT} WHERE r.id = ?1"),
        [id.as_str()],
        columns::<RobotRow>,
    )
    .optional()?
    .map(robot_record)
    .transpose()
}

/// Enqueues `job` (status `queued`) on `conn`, inside the caller's transaction if any.
fn insert_job(conn: &Connection, job: &NewJob) -> StoreResult<JobRecord> {
    if !robot_exists(conn, &job.robot_id)? {
        return Err(StoreError::not_found("robot", &job.robot_id));
    }
    let id = new_id("job");
    let now = now_ms();
    conn.execute(
        "INSERT INTO jobs (id, robot_id, kind, status, settings, created_at, updated_at) \
         VALUES (?1, ?2, ?3, 'queued', ?4, ?5, ?5)",
        params![
            id,
            job.robot_id.as_str(),
            job.kind,
            to_json(&job.settings)?,
            now
        ],
    )?;
    require_job(conn, &id)
}

fn robot_exists(conn: &Connection, id: &RobotId) -> StoreResult<bool> {
    Ok(conn
        .query_row("SELECT 1 FROM robots WHERE id = ?1", [id.as_str()], |_| {
            Ok(())
        })
        .optional()?
        .is_some())
}

const MODEL_SELECT: &str =
    "SELECT robot_id, version, method, document, metrics, active, created_at FROM models";

type ModelRow = (String, i64, String, String, String, bool, i64);

fn model_record(
    (robot, version, method, document, metrics, active, created_at): ModelRow,
) -> StoreResult<ModelRecord> {
    Ok(ModelRecord {
        robot_id: robot_id(robot)?,
        version,
        method,
        document,
        metrics: from_json(&metrics)?,
        active,
        created_at,
    })
}

const MODEL_INFO_SELECT: &str = "SELECT robot_id, version, method, metrics, active, \
     length(CAST(document AS BLOB)), created_at FROM models";

type ModelInfoRow = (String, i64, String, String, bool, i64, i64);

fn model_info(
    (robot, version, method, metrics, active, size, created_at): ModelInfoRow,
) -> StoreResult<ModelInfo> {
    Ok(ModelInfo {
        robot_id: robot_id(robot)?,
        version,
        method,
        metrics: from_json(&metrics)?,
        active,
        size,
        created_at,
    })
}

fn get_model_info(
    conn: &Connection,
    robot: &RobotId,
    version: i64,
) -> StoreResult<Option<ModelInfo>> {
    conn.query_row(
        &format!("{MODEL_INFO_SELECT} WHERE robot_id = ?1 AND version = ?2"),
        params![robot.as_str(), version],
        columns::<ModelInfoRow>,
    )
    .optional()?
    .map(model_info)
    .transpose()
}

fn get_model(conn: &Connection, robot: &RobotId, version: i64) -> StoreResult<Option<ModelRecord>> {
    conn.query_row(
        &format!("{MODEL_SELECT} WHERE robot_id = ?1 AND version = ?2"),
        params![robot.as_str(), version],
        columns::<ModelRow>,
    )
    .optional()?
    .map(model_record)
    .transpose()
}

type PlanRow = (String, String, String, String, i64);

fn plan_record((id, robot, request, plan, created_at): PlanRow) -> StoreResult<PlanRecord> {
    Ok(PlanRecord {
        id,
        robot_id: robot_id(robot)?,
        request: from_json(&request)?,
        plan: from_json(&plan)?,
        created_at,
    })
}

const DATASET_INFO_SELECT: &str =
    "SELECT id, robot_id, summary, format, length(content), created_at FROM datasets";

type DatasetRow = (String, String, String, String, i64, i64);

fn dataset_info(
    (id, robot, summary, format, size, created_at): DatasetRow,
) -> StoreResult<DatasetInfo> {
    Ok(DatasetInfo {
        id,
        robot_id: robot_id(robot)?,
        summary: from_json(&summary)?,
        format: DatasetFormat::parse(&format)
            .ok_or_else(|| StoreError::Backend(format!("unknown dataset format {format:?}")))?,
        size,
        created_at,
    })
}

const JOB_SELECT: &str = "SELECT id, robot_id, kind, status, settings, progress, result, error, \
     cancel_requested, created_at, started_at, finished_at, updated_at, attempt, lease_owner, \
     lease_expires_at FROM jobs";

struct JobRow {
    id: String,
    robot_id: String,
    kind: String,
    status: String,
    settings: String,
    progress: Option<String>,
    result: Option<String>,
    error: Option<String>,
    cancel_requested: bool,
    created_at: i64,
    started_at: Option<i64>,
    finished_at: Option<i64>,
    updated_at: i64,
    attempt: i64,
    lease_owner: Option<String>,
    lease_expires_at: Option<i64>,
}

fn job_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<JobRow> {
    Ok(JobRow {
        id: r.get(0)?,
        robot_id: r.get(1)?,
        kind: r.get(2)?,
        status: r.get(3)?,
        settings: r.get(4)?,
        progress: r.get(5)?,
        result: r.get(6)?,
        error: r.get(7)?,
        cancel_requested: r.get(8)?,
        created_at: r.get(9)?,
        started_at: r.get(10)?,
        finished_at: r.get(11)?,
        updated_at: r.get(12)?,
        attempt: r.get(13)?,
        lease_owner: r.get(14)?,
        lease_expires_at: r.get(15)?,
    })
}

fn job_record(row: JobRow) -> StoreResult<JobRecord> {
    Ok(JobRecord {
        status: JobStatus::parse(&row.status)
            .ok_or_else(|| StoreError::Backend(format!("unknown job status {:?}", row.status)))?,
        id: row.id,
        robot_id: robot_id(row.robot_id)?,
        kind: row.kind,
        settings: from_json(&row.settings)?,
        progress: opt_json(row.progress)?,
        result: opt_json(row.result)?,
        error: row.error,
        cancel_requested: row.cancel_requested,
        created_at: row.created_at,
        started_at: row.started_at,
        finished_at: row.finished_at,
        updated_at: row.updated_at,
        attempt: row.attempt,
        lease_owner: row.lease_owner,
        lease_expires_at: row.lease_expires_at,
    })
}

fn get_job(conn: &Connection, id: &str) -> StoreResult<Option<JobRecord>> {
    conn.query_row(&format!("{JOB_SELECT} WHERE id = ?1"), [id], job_row)
        .optional()?
        .map(job_record)
        .transpose()
}

fn require_job(conn: &Connection, id: &str) -> StoreResult<JobRecord> {
    get_job(conn, id)?.ok_or_else(|| StoreError::not_found("job", id))
}

/// Inserts a model as its robot's next version (and makes it the active one if asked), inside
/// the caller's transaction.
fn insert_model(tx: &Connection, model: &NewModel) -> StoreResult<ModelInfo> {
    let version: i64 = tx
        .query_row(
            "UPDATE robots SET next_model_version = next_model_version + 1 WHERE id = ?1 \
             RETURNING next_model_version - 1",
            [model.robot_id.as_str()],
            |r| r.get(0),
        )
        .optional()?
        .ok_or_else(|| StoreError::not_found("robot", &model.robot_id))?;
    if model.activate {
        tx.execute(
            "UPDATE models SET active = 0 WHERE robot_id = ?1 AND active = 1",
            [model.robot_id.as_str()],
        )?;
    }
    tx.execute(
        "INSERT INTO models (robot_id, version, method, document, metrics, active, created_at) \
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
        params![
            model.robot_id.as_str(),
            version,
            model.method,
            model.document,
            to_json(&model.metrics)?,
            model.activate,
            now_ms()
        ],
    )?;
    get_model_info(tx, &model.robot_id, version)?
        .ok_or_else(|| StoreError::not_found("model", version))
}

/// The condition of a write under claim `?N` (`NULL`: any running or queued job may be
/// written), and of a takeover at time `?M` (`NULL`: whatever the lease says; a job without
/// a lease expires [`LEGACY_LEASE_MS`](super::LEGACY_LEASE_MS) after its last write, as
/// [`JobRecord::lease_expired`] says).
fn held(n: usize, m: usize) -> String {
    format!(
        "(?{n} IS NULL OR (status = 'running' AND attempt = ?{n})) \
         AND (?{m} IS NULL OR lease_expires_at <= ?{m} \
              OR (lease_expires_at IS NULL AND updated_at <= ?{m} - {legacy}))",
        legacy = super::LEGACY_LEASE_MS
    )
}

/// The job after a conditional write that changed `changed` rows; when it matched nothing,
/// `None` for a takeover (`expired` given), else why: `NotFound`, or `Conflict` (see
/// [`not_held`]).
fn held_or_conflict(
    conn: &Connection,
    id: &str,
    attempt: Option<i64>,
    expired: Option<i64>,
    changed: usize,
) -> StoreResult<Option<JobRecord>> {
    if changed == 0 && expired.is_some() {
        return Ok(None);
    }
    let job = require_job(conn, id)?;
    if changed == 0 {
        return Err(not_held(&job, attempt));
    }
    Ok(Some(job))
}

/// Ends a queued or running job (under claim `attempt`, if given), releasing its lease;
/// `Conflict` if it has already ended or another claim holds it. With `expired`, only if the
/// job's lease has run out by then (a takeover); `Ok(None)` when nothing matched then.
fn end_job(
    conn: &Connection,
    id: &str,
    attempt: Option<i64>,
    expired: Option<i64>,
    outcome: &JobOutcome,
) -> StoreResult<Option<JobRecord>> {
    let (status, result, error) = match outcome {
        JobOutcome::Succeeded(v) => (JobStatus::Succeeded, Some(to_json(v)?), None),
        JobOutcome::Failed(e) => (JobStatus::Failed, None, Some(e.as_str())),
        JobOutcome::Canceled => (JobStatus::Canceled, None, None),
    };
    let changed = conn.execute(
        &format!(
            "UPDATE jobs SET status = ?2, result = ?3, error = ?4, finished_at = ?5, \
             updated_at = ?5, lease_expires_at = NULL \
             WHERE id = ?1 AND status IN ('queued', 'running') AND {}",
            held(6, 7)
        ),
        params![
            id,
            status.as_str(),
            result,
            error,
            now_ms(),
            attempt,
            expired
        ],
    )?;
    held_or_conflict(conn, id, attempt, expired, changed)
}

/// [`end_job`] without a takeover condition.
fn finish_job(
    conn: &Connection,
    id: &str,
    attempt: Option<i64>,
    outcome: &JobOutcome,
) -> StoreResult<JobRecord> {
    end_job(conn, id, attempt, None, outcome)?.ok_or_else(|| StoreError::not_found("job", id))
}

/// Puts a running job (under claim `attempt`, if given) back in the queue; with `expired`, only
/// if its lease has run out by then (`Ok(None)` otherwise).
fn requeue_job(
    conn: &Connection,
    id: &str,
    attempt: Option<i64>,
    expired: Option<i64>,
) -> StoreResult<Option<JobRecord>> {
    let changed = conn.execute(
        &format!(
            "UPDATE jobs SET status = 'queued', started_at = NULL, progress = NULL, \
             lease_expires_at = NULL, updated_at = ?2 WHERE id = ?1 AND status = 'running' \
             AND {}",
            held(3, 4)
        ),
        params![id, now_ms(), attempt, expired],
    )?;
    held_or_conflict(conn, id, attempt, expired, changed)
}

impl SqliteStore {
    fn insert_document(&self, kind: Documents, doc: &NewPlan) -> StoreResult<PlanRecord> {
        let conn = self.conn();
        if !robot_exists(&conn, &doc.robot_id)? {
            return Err(StoreError::not_found("robot", &doc.robot_id));
        }
        let record = PlanRecord {
            id: new_id(kind.id_prefix()),
            robot_id: doc.robot_id.clone(),
            request: doc.request.clone(),
            plan: doc.plan.clone(),
            created_at: now_ms(),
        };
        conn.execute(
            &format!(
                "INSERT INTO {} (id, robot_id, request, plan, created_at) \
                 VALUES (?1, ?2, ?3, ?4, ?5)",
                kind.table()
            ),
            params![
                record.id,
                record.robot_id.as_str(),
                to_json(&record.request)?,
                to_json(&record.plan)?,
                record.created_at
            ],
        )?;
        Ok(record)
    }

    fn get_document(&self, kind: Documents, id: &str) -> StoreResult<Option<PlanRecord>> {
        self.reader()
            .query_row(
                &format!(
                    "SELECT id, robot_id, request, plan, created_at FROM {} WHERE id = ?1",
                    kind.table()
                ),
                [id],
                columns::<PlanRow>,
            )
            .optional()?
            .map(plan_record)
            .transpose()
    }

    /// Newest first; `summaries`: each document without its bulky `samples` member.
    fn list_documents(
        &self,
        kind: Documents,
        filter: &ListFilter,
        summaries: bool,
    ) -> StoreResult<Vec<PlanRecord>> {
        let conn = self.reader();
        let (robot, _, _, limit) = filter_params(filter);
        let document = if summaries {
            "json_remove(plan, '$.samples')"
        } else {
            "plan"
        };
        let mut stmt = conn.prepare(&format!(
            "SELECT id, robot_id, request, {document}, created_at FROM {} \
             WHERE (?1 IS NULL OR robot_id = ?1) \
             ORDER BY created_at DESC, rowid DESC LIMIT ?2",
            kind.table()
        ))?;
        let rows = stmt
            .query_map(params![robot, limit], columns::<PlanRow>)?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter().map(plan_record).collect()
    }

    fn delete_document(&self, kind: Documents, id: &str) -> StoreResult<bool> {
        Ok(self
            .conn()
            .execute(&format!("DELETE FROM {} WHERE id = ?1", kind.table()), [id])?
            > 0)
    }
}

impl Store for SqliteStore {
    fn ping(&self) -> StoreResult<()> {
        self.reader().query_row("SELECT 1", [], |_| Ok(()))?;
        Ok(())
    }

    fn probe_write(&self) -> StoreResult<()> {
        // Never wait behind a write in progress (readiness must not queue behind writes): that
        // write's own outcome tells whether the store takes writes.
        let conn = match self.conn.try_lock() {
            Ok(conn) => conn,
            Err(TryLockError::Poisoned(e)) => e.into_inner(),
            Err(TryLockError::WouldBlock) => return Ok(()),
        };
        conn.execute(
            "INSERT INTO meta (key, value) VALUES ('write_probe', ?1) \
             ON CONFLICT (key) DO UPDATE SET value = excluded.value",
            [now_ms().to_string()],
        )?;
        Ok(())
    }

    fn get_meta(&self, key: &str) -> StoreResult<Option<String>> {
        Ok(self
            .reader()
            .query_row("SELECT value FROM meta WHERE key = ?1", [key], |r| r.get(0))
            .optional()?)
    }

    fn set_meta(&self, key: &str, value: &str) -> StoreResult<()> {
        self.conn().execute(
            "INSERT INTO meta (key, value) VALUES (?1, ?2) \
             ON CONFLICT (key) DO UPDATE SET value = excluded.value",
            [key, value],
        )?;
        Ok(())
    }

    fn create_robot(&self, id: &RobotId, spec: &RobotSpec) -> StoreResult<RobotRecord> {
        let conn = self.conn();
        let now = now_ms();
        let inserted = conn.execute(
            "INSERT INTO robots (id, spec, created_at, updated_at) VALUES (?1, ?2, ?3, ?3)",
            params![id.as_str(), to_json(spec)?, now],
        );
        match inserted {
            Ok(_) => {}
            Err(e) if is_unique_violation(&e) => {
                return Err(StoreError::Conflict(format!("robot {id} already exists")));
            }
            Err(e) => return Err(e.into()),
        }
        get_robot(&conn, id)?.ok_or_else(|| StoreError::not_found("robot", id))
    }

    fn get_robot(&self, id: &RobotId) -> StoreResult<Option<RobotRecord>> {
        get_robot(&self.reader(), id)
    }

    fn list_robots(&self) -> StoreResult<Vec<RobotRecord>> {
        let conn = self.reader();
        let mut stmt = conn.prepare(&format!("{ROBOT_SELECT} ORDER BY r.id"))?;
        let rows = stmt
            .query_map([], columns::<RobotRow>)?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter().map(robot_record).collect()
    }

    fn robot_exists(&self, id: &RobotId) -> StoreResult<bool> {
        robot_exists(&self.reader(), id)
    }

    fn replace_robot(&self, id: &RobotId, spec: &RobotSpec) -> StoreResult<RobotRecord> {
        let conn = self.conn();
        let changed = conn.execute(
            "UPDATE robots SET spec = ?2, updated_at = ?3 WHERE id = ?1",
            params![id.as_str(), to_json(spec)?, now_ms()],
        )?;
        if changed == 0 {
            return Err(StoreError::not_found("robot", id));
        }
        get_robot(&conn, id)?.ok_or_else(|| StoreError::not_found("robot", id))
    }

    fn delete_robot(&self, id: &RobotId) -> StoreResult<bool> {
        Ok(self
            .conn()
            .execute("DELETE FROM robots WHERE id = ?1", [id.as_str()])?
            > 0)
    }

    fn insert_model(&self, model: &NewModel) -> StoreResult<ModelInfo> {
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        let info = insert_model(&tx, model)?;
        tx.commit()?;
        Ok(info)
    }

    fn finish_job_with_model(
        &self,
        job_id: &str,
        attempt: Option<i64>,
        model: &NewModel,
        result: &dyn Fn(&ModelInfo) -> Value,
    ) -> StoreResult<(ModelInfo, JobRecord)> {
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        let job = require_job(&tx, job_id)?;
        if !job.writable_under(attempt) {
            return Err(not_held(&job, attempt));
        }
        if job.robot_id != model.robot_id {
            return Err(StoreError::Conflict(format!(
                "job {job_id} belongs to robot {}, not {}",
                job.robot_id, model.robot_id
            )));
        }
        let info = insert_model(&tx, model)?;
        let job = finish_job(&tx, job_id, attempt, &JobOutcome::Succeeded(result(&info)))?;
        // Dropping `tx` on an error above rolls the model back with the job's end.
        tx.commit()?;
        Ok((info, job))
    }

    fn get_model(&self, robot_id: &RobotId, version: i64) -> StoreResult<Option<ModelRecord>> {
        get_model(&self.reader(), robot_id, version)
    }

    fn get_model_info(&self, robot_id: &RobotId, version: i64) -> StoreResult<Option<ModelInfo>> {
        get_model_info(&self.reader(), robot_id, version)
    }

    fn list_models(&self, robot_id: &RobotId) -> StoreResult<Vec<ModelInfo>> {
        let conn = self.reader();
        let mut stmt = conn.prepare(&format!(
            "{MODEL_INFO_SELECT} WHERE robot_id = ?1 ORDER BY version DESC"
        ))?;
        let rows = stmt
            .query_map([robot_id.as_str()], columns::<ModelInfoRow>)?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter().map(model_info).collect()
    }

    fn active_model(&self, robot_id: &RobotId) -> StoreResult<Option<ModelRecord>> {
        self.reader()
            .query_row(
                &format!("{MODEL_SELECT} WHERE robot_id = ?1 AND active = 1"),
                [robot_id.as_str()],
                columns::<ModelRow>,
            )
            .optional()?
            .map(model_record)
            .transpose()
    }

    fn set_active_model(&self, robot_id: &RobotId, version: i64) -> StoreResult<ModelInfo> {
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        if get_model_info(&tx, robot_id, version)?.is_none() {
            return Err(StoreError::not_found(
                "model",
                format!("{robot_id} version {version}"),
            ));
        }
        tx.execute(
            "UPDATE models SET active = 0 WHERE robot_id = ?1 AND active = 1",
            [robot_id.as_str()],
        )?;
        tx.execute(
            "UPDATE models SET active = 1 WHERE robot_id = ?1 AND version = ?2",
            params![robot_id.as_str(), version],
        )?;
        let info = get_model_info(&tx, robot_id, version)?
            .ok_or_else(|| StoreError::not_found("model", version))?;
        tx.commit()?;
        Ok(info)
    }

    fn delete_model(&self, robot_id: &RobotId, version: i64) -> StoreResult<bool> {
        Ok(self.conn().execute(
            "DELETE FROM models WHERE robot_id = ?1 AND version = ?2",
            params![robot_id.as_str(), version],
        )? > 0)
    }

    fn insert_plan(&self, plan: &NewPlan) -> StoreResult<PlanRecord> {
        self.insert_document(Documents::Plans, plan)
    }

    fn get_plan(&self, id: &str) -> StoreResult<Option<PlanRecord>> {
        self.get_document(Documents::Plans, id)
    }

    fn list_plans(&self, filter: &ListFilter) -> StoreResult<Vec<PlanRecord>> {
        self.list_documents(Documents::Plans, filter, false)
    }

    fn list_plan_summaries(&self, filter: &ListFilter) -> StoreResult<Vec<PlanRecord>> {
        self.list_documents(Documents::Plans, filter, true)
    }

    fn delete_plan(&self, id: &str) -> StoreResult<bool> {
        self.delete_document(Documents::Plans, id)
    }

    fn insert_cycle(&self, cycle: &NewPlan) -> StoreResult<PlanRecord> {
        self.insert_document(Documents::Cycles, cycle)
    }

    fn get_cycle(&self, id: &str) -> StoreResult<Option<PlanRecord>> {
        self.get_document(Documents::Cycles, id)
    }

    fn list_cycle_summaries(&self, filter: &ListFilter) -> StoreResult<Vec<PlanRecord>> {
        self.list_documents(Documents::Cycles, filter, true)
    }

    fn delete_cycle(&self, id: &str) -> StoreResult<bool> {
        self.delete_document(Documents::Cycles, id)
    }

    fn insert_dataset(&self, dataset: &NewDataset) -> StoreResult<DatasetInfo> {
        let conn = self.conn();
        if !robot_exists(&conn, &dataset.robot_id)? {
            return Err(StoreError::not_found("robot", &dataset.robot_id));
        }
        let info = DatasetInfo {
            id: new_id("ds"),
            robot_id: dataset.robot_id.clone(),
            summary: dataset.summary.clone(),
            format: dataset.format,
            size: i64::try_from(dataset.content.len()).unwrap_or(i64::MAX),
            created_at: now_ms(),
        };
        conn.execute(
            "INSERT INTO datasets (id, robot_id, summary, format, content, created_at) \
             VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![
                info.id,
                info.robot_id.as_str(),
                to_json(&info.summary)?,
                info.format.as_str(),
                dataset.content,
                info.created_at
            ],
        )?;
        Ok(info)
    }

    fn get_dataset(&self, id: &str) -> StoreResult<Option<DatasetRecord>> {
        let mut conn = self.reader();
        // One snapshot for both queries: a delete in between cannot split them.
        let conn = conn.transaction()?;
        let Some(row) = conn
            .query_row(
                &format!("{DATASET_INFO_SELECT} WHERE id = ?1"),
                [id],
                columns::<DatasetRow>,
            )
            .optional()?
        else {
            return Ok(None);
        };
        let content: Vec<u8> =
            conn.query_row("SELECT content FROM datasets WHERE id = ?1", [id], |r| {
                r.get(0)
            })?;
        Ok(Some(DatasetRecord {
            info: dataset_info(row)?,
            content,
        }))
    }

    fn list_datasets(&self, filter: &ListFilter) -> StoreResult<Vec<DatasetInfo>> {
        let conn = self.reader();
        let (robot, _, _, limit) = filter_params(filter);
        let mut stmt = conn.prepare(&format!(
            "{DATASET_INFO_SELECT} WHERE (?1 IS NULL OR robot_id = ?1) \
             ORDER BY created_at DESC, rowid DESC LIMIT ?2"
        ))?;
        let rows = stmt
            .query_map(params![robot, limit], columns::<DatasetRow>)?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter().map(dataset_info).collect()
    }

    fn delete_dataset(&self, id: &str) -> StoreResult<bool> {
        Ok(self
            .conn()
            .execute("DELETE FROM datasets WHERE id = ?1", [id])?
            > 0)
    }

    fn insert_job(&self, job: &NewJob) -> StoreResult<JobRecord> {
        let conn = self.conn();
        insert_job(&conn, job)
    }

    fn insert_job_within(&self, job: &NewJob, limit: usize) -> StoreResult<Option<JobRecord>> {
        let mut conn = self.conn();
        // IMMEDIATE: the write lock before the count, so that another process on the file
        // cannot enqueue between the two.
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        let queued: i64 = tx.query_row(
            "SELECT count(*) FROM jobs WHERE status = 'queued' AND kind = ?1",
            [&job.kind],
            |r| r.get(0),
        )?;
        if usize::try_from(queued).map_or(true, |q| q >= limit) {
            return Ok(None);
        }
        let record = insert_job(&tx, job)?;
        tx.commit()?;
        Ok(Some(record))
    }

    fn get_job(&self, id: &str) -> StoreResult<Option<JobRecord>> {
        get_job(&self.reader(), id)
    }

    fn list_jobs(&self, filter: &ListFilter) -> StoreResult<Vec<JobRecord>> {
        let conn = self.reader();
        let (robot, kind, status, limit) = filter_params(filter);
        let mut stmt = conn.prepare(&format!(
            "{JOB_SELECT} WHERE (?1 IS NULL OR robot_id = ?1) AND (?2 IS NULL OR kind = ?2) \
             AND (?3 IS NULL OR status = ?3) ORDER BY created_at DESC, rowid DESC LIMIT ?4"
        ))?;
        let rows = stmt
            .query_map(params![robot, kind, status, limit], job_row)?
            .collect::<Result<Vec<_>, _>>()?;
        rows.into_iter().map(job_record).collect()
    }

    fn claim_next_job(&self, kinds: &[&str], lease: &Lease<'_>) -> StoreResult<Option<JobRecord>> {
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        let kinds_json = to_json(&kinds)?;
        let id: Option<String> = tx
            .query_row(
                "SELECT id FROM jobs WHERE status = 'queued' \
                 AND (json_array_length(?1) = 0 OR kind IN (SELECT value FROM json_each(?1))) \
                 ORDER BY created_at, rowid LIMIT 1",
                [kinds_json],
                |r| r.get(0),
            )
            .optional()?;
        let Some(id) = id else {
            return Ok(None);
        };
        let now = now_ms();
        tx.execute(
            "UPDATE jobs SET status = 'running', started_at = ?2, updated_at = ?2, \
             attempt = attempt + 1, lease_owner = ?3, lease_expires_at = ?4 WHERE id = ?1",
            params![id, now, lease.owner, lease.until(now)],
        )?;
        let job = require_job(&tx, &id)?;
        tx.commit()?;
        Ok(Some(job))
    }

    fn renew_job_lease(&self, id: &str, attempt: i64, lease: &Lease<'_>) -> StoreResult<JobRecord> {
        let conn = self.conn();
        let now = now_ms();
        let changed = conn.execute(
            "UPDATE jobs SET lease_owner = ?3, lease_expires_at = ?4 \
             WHERE id = ?1 AND status = 'running' AND attempt = ?2",
            params![id, attempt, lease.owner, lease.until(now)],
        )?;
        held_or_conflict(&conn, id, Some(attempt), None, changed)?
            .ok_or_else(|| StoreError::not_found("job", id))
    }

    fn update_job_progress(
        &self,
        id: &str,
        attempt: i64,
        progress: &Value,
    ) -> StoreResult<JobRecord> {
        let conn = self.conn();
        let changed = conn.execute(
            "UPDATE jobs SET progress = ?2, updated_at = ?3 \
             WHERE id = ?1 AND status = 'running' AND attempt = ?4",
            params![id, to_json(progress)?, now_ms(), attempt],
        )?;
        held_or_conflict(&conn, id, Some(attempt), None, changed)?
            .ok_or_else(|| StoreError::not_found("job", id))
    }

    fn finish_job(
        &self,
        id: &str,
        attempt: Option<i64>,
        outcome: &JobOutcome,
    ) -> StoreResult<JobRecord> {
        finish_job(&self.conn(), id, attempt, outcome)
    }

    fn take_over_job(
        &self,
        id: &str,
        attempt: i64,
        outcome: Option<&JobOutcome>,
    ) -> StoreResult<Option<JobRecord>> {
        let conn = self.conn();
        let now = Some(now_ms());
        match outcome {
            None => requeue_job(&conn, id, Some(attempt), now),
            Some(outcome) => end_job(&conn, id, Some(attempt), now, outcome),
        }
    }

    fn request_job_cancel(&self, id: &str) -> StoreResult<JobRecord> {
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate)?;
        let job = require_job(&tx, id)?;
        let now = now_ms();
        match job.status {
            JobStatus::Queued => {
                tx.execute(
                    "UPDATE jobs SET status = 'canceled', cancel_requested = 1, finished_at = ?2, \
                     updated_at = ?2 WHERE id = ?1",
                    params![id, now],
                )?;
            }
            JobStatus::Running => {
                tx.execute(
                    "UPDATE jobs SET cancel_requested = 1, updated_at = ?2 WHERE id = ?1",
                    params![id, now],
                )?;
            }
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Canceled => return Ok(job),
        }
        let job = require_job(&tx, id)?;
        tx.commit()?;
        Ok(job)
    }

    fn fail_interrupted_jobs(&self, reason: &str) -> StoreResult<usize> {
        Ok(self.conn().execute(
            "UPDATE jobs SET status = 'failed', error = ?1, finished_at = ?2, updated_at = ?2 \
             WHERE status = 'running'",
            params![reason, now_ms()],
        )?)
    }

    fn delete_job(&self, id: &str) -> StoreResult<bool> {
        Ok(self
            .conn()
            .execute("DELETE FROM jobs WHERE id = ?1", [id])?
            > 0)
    }

    fn requeue_job(&self, id: &str, attempt: Option<i64>) -> StoreResult<JobRecord> {
        requeue_job(&self.conn(), id, attempt, None)?
            .ok_or_else(|| StoreError::not_found("job", id))
    }
}
