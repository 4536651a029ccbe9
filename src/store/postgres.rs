//! [`Store`] on PostgreSQL, for several service replicas sharing one database.
//!
//! # Client and pool
//!
//! The synchronous [`postgres`] client (rust-postgres; each connection drives its own small
//! tokio runtime) in a bounded [`r2d2`](r2d2_postgres::r2d2) pool: [`Store`] is blocking by
//! design and the service already calls it on the blocking pool (`spawn_blocking`) or on the job
//! runner's own threads, so a blocking client fits the trait as it is, with no async bridge.
//! The pool holds at most [`PostgresOptions::pool_size`] connections (`--db-pool-size`); a call
//! that finds them all busy waits up to [`PostgresOptions::acquire_timeout`] and then fails as
//! [`StoreError::Unavailable`] (503 with `Retry-After`), as does a call that finds the server
//! gone: a connection is checked before it is handed out, and a broken one is replaced.
//!
//! Consequence of the blocking client: never call a [`PostgresStore`] from async code on a
//! tokio worker thread (the client would start a runtime inside a runtime). Dropping the store
//! closes its connections on a thread of its own, so the last handle may go anywhere.
//!
//! # Schema and migrations
//!
//! The same tables as the SQLite store, in PostgreSQL types: documents are `TEXT` holding the
//! JSON exactly as written (a model document is returned byte for byte), dataset contents are
//! `BYTEA`, times are Unix milliseconds in `BIGINT`. Tables listed newest first carry a `seq`
//! identity column that breaks ties between rows of the same millisecond (SQLite's `rowid`).
//! Robots are listed in byte order (`COLLATE "C"`), as SQLite does, whatever the database's
//! locale.
//!
//! [`MIGRATIONS`] is the versioned schema; the `schema_migrations` table records each applied
//! version. [`PostgresStore::open`] applies the missing ones in order, each in its own
//! transaction, while holding a session-level advisory lock ([`MIGRATION_LOCK`]): replicas that
//! start at once queue on the lock, and each later one finds the schema current. A database
//! newer than this build is refused.
//!
//! # Concurrency
//!
//! Several processes write at once, so every read-modify-write is one statement or one
//! transaction that locks what it changes: the next model version is taken with
//! `UPDATE robots ... RETURNING` (which locks the robot's row, so versions never repeat),
//! activating a model locks the robot's row first, a job is claimed with
//! `FOR UPDATE SKIP LOCKED` (two replicas never take the same job, and neither waits for the
//! other), and a job's end or cancel is a conditional `UPDATE` on its status.
//!
//! # Errors
//!
//! Connection trouble (refused, closed, timed out, no free connection in the pool), a server
//! shutting down or out of resources (disk full, too many connections), a read-only server, a
//! statement cancelled by a timeout, and serialization failures or deadlocks are
//! [`StoreError::Unavailable`]: nothing was written and the same call may succeed later.
//! Everything else is [`StoreError::Backend`].

use std::error::Error as _;
use std::time::Duration;

use postgres::error::SqlState;
use postgres::{GenericClient, NoTls, Row};
use r2d2_postgres::PostgresConnectionManager;
use r2d2_postgres::r2d2::{self, Pool, PooledConnection};
use serde_json::Value;

use super::time::now_ms;
use super::{
    DatasetFormat, DatasetInfo, DatasetRecord, Documents, JobOutcome, JobRecord, JobStatus, Lease,
    ListFilter, ModelInfo, ModelRecord, NewDataset, NewJob, NewModel, NewPlan, PlanRecord, RobotId,
    RobotRecord, Store, StoreError, StoreResult, filter_params, from_json, new_id, not_held,
    opt_json, robot_id, to_json,
};
use crate::robot::RobotSpec;

/// Schema migrations, in order: `(version, description, SQL)`, versions counting from 1.
/// Never edit a released entry: append a new one.
pub const MIGRATIONS: &[(i64, &str, &str)] = &[
    (
        1,
        "robots, models, plans, cycles, datasets, jobs",
        r#"
    CREATE TABLE meta (
        key   TEXT PRIMARY KEY,
        value TEXT NOT NULL
    );
    CREATE TABLE robots (
        id                 TEXT PRIMARY KEY,
        spec               TEXT NOT NULL,
        next_model_version BIGINT NOT NULL DEFAULT 1,
        created_at         BIGINT NOT NULL,
        updated_at         BIGINT NOT NULL
    );
    CREATE TABLE models (
        robot_id   TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        version    BIGINT NOT NULL,
        method     TEXT NOT NULL,
        document   TEXT NOT NULL,
        metrics    TEXT NOT NULL,
        active     BOOLEAN NOT NULL DEFAULT FALSE,
        created_at BIGINT NOT NULL,
        PRIMARY KEY (robot_id, version)
    );
    CREATE UNIQUE INDEX models_one_active ON models(robot_id) WHERE active;
    CREATE TABLE plans (
        seq        BIGINT GENERATED ALWAYS AS IDENTITY,
        id         TEXT PRIMARY KEY,
        robot_id   TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        request    TEXT NOT NULL,
        plan       TEXT NOT NULL,
        created_at BIGINT NOT NULL
    );
    CREATE INDEX plans_robot ON plans(robot_id, created_at, seq);
    CREATE INDEX plans_created ON plans(created_at, seq);
    CREATE TABLE cycles (
        seq        BIGINT GENERATED ALWAYS AS IDENTITY,
        id         TEXT PRIMARY KEY,
        robot_id   TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        request    TEXT NOT NULL,
        plan       TEXT NOT NULL,
        created_at BIGINT NOT NULL
    );
    CREATE INDEX cycles_robot ON cycles(robot_id, created_at, seq);
    CREATE INDEX cycles_created ON cycles(created_at, seq);
    CREATE TABLE datasets (
        seq        BIGINT GENERATED ALWAYS AS IDENTITY,
        id         TEXT PRIMARY KEY,
        robot_id   TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        summary    TEXT NOT NULL,
        format     TEXT NOT NULL,
        content    BYTEA NOT NULL,
        created_at BIGINT NOT NULL
    );
    CREATE INDEX datasets_robot ON datasets(robot_id, created_at, seq);
    CREATE TABLE jobs (
        seq              BIGINT GENERATED ALWAYS AS IDENTITY,
        id               TEXT PRIMARY KEY,
        robot_id         TEXT NOT NULL REFERENCES robots(id) ON DELETE CASCADE,
        kind             TEXT NOT NULL,
        status           TEXT NOT NULL
                         CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
        settings         TEXT NOT NULL,
        progress         TEXT,
        result           TEXT,
        error            TEXT,
        cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
        created_at       BIGINT NOT NULL,
        started_at       BIGINT,
        finished_at      BIGINT,
        updated_at       BIGINT NOT NULL
    );
    CREATE INDEX jobs_status ON jobs(status, created_at, seq);
    CREATE INDEX jobs_robot ON jobs(robot_id, created_at, seq);
    "#,
    ),
    (
        2,
        "job leases: the claim count (fencing token), who holds a running job and until when",
        r#"
    ALTER TABLE jobs ADD COLUMN attempt BIGINT NOT NULL DEFAULT 0;
    ALTER TABLE jobs ADD COLUMN lease_owner TEXT;
    ALTER TABLE jobs ADD COLUMN lease_expires_at BIGINT;
    "#,
    ),
];

/// The schema version this build writes.
pub const SCHEMA_VERSION: i64 = MIGRATIONS.len() as i64;

/// The advisory lock held while migrating (any 64-bit key; this one spells `jouleplan`'s
/// first eight bytes), shared by every replica on the database.
pub const MIGRATION_LOCK: i64 = 0x6a6f_756c_6570_6c61;
/// Transaction-level advisory lock key of [`Store::insert_job_within`]: one bounded enqueue at
/// a time across replicas.
const ENQUEUE_LOCK: i64 = 0x6a6f_756c_6571_7565;

/// The advisory lock of [`Store::with_startup_lock`] (seeding), another key than
/// [`MIGRATION_LOCK`].
pub const STARTUP_LOCK: i64 = MIGRATION_LOCK + 1;

/// The default of [`PostgresOptions::pool_size`] (`--db-pool-size`).
pub const DEFAULT_POOL_SIZE: u32 = 8;

/// How the PostgreSQL store connects.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PostgresOptions {
    /// The most connections open at once (at least 2: [`Store::with_startup_lock`] holds one
    /// while its work uses another).
    pub pool_size: u32,
    /// Longest a call waits for a free connection (or for a new one to connect) before it fails
    /// as unavailable.
    pub acquire_timeout: Duration,
    /// Longest a new connection may take to connect, unless the URL sets `connect_timeout`.
    pub connect_timeout: Duration,
}

impl Default for PostgresOptions {
    fn default() -> Self {
        Self {
            pool_size: DEFAULT_POOL_SIZE,
            acquire_timeout: Duration::from_secs(5),
            connect_timeout: Duration::from_secs(5),
        }
    }
}

/// How long a statement waits for a row lock before it fails as unavailable, unless the URL's
/// `options` set `lock_timeout`.
pub const LOCK_TIMEOUT_MS: u32 = 5000;

/// How long `ping` (`/readyz`) waits for a connection: readiness must answer quickly.
const PING_TIMEOUT: Duration = Duration::from_secs(2);

type Manager = PostgresConnectionManager<NoTls>;
type Conn = PooledConnection<Manager>;

/// The PostgreSQL store; see the module documentation.
pub struct PostgresStore {
    /// `None` only while dropping (see [`Drop`]).
    pool: Option<Pool<Manager>>,
}

impl std::fmt::Debug for PostgresStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PostgresStore").finish_non_exhaustive()
    }
}

impl Drop for PostgresStore {
    fn drop(&mut self) {
        // Each connection owns a tokio runtime, which must not be dropped inside an async
        // context (a handler's or a test's): close them on a plain thread.
        if let Some(pool) = self.pool.take() {
            let closing = std::thread::Builder::new()
                .name("jouleplan-pg-close".into())
                .spawn(move || drop(pool));
            if let Ok(handle) = closing {
                let _ = handle.join();
            }
        }
    }
}

/// Whether `db` names a PostgreSQL database (`postgres://` or `postgresql://` URL) rather than
/// an SQLite file.
pub fn is_postgres_url(db: &str) -> bool {
    let lower = db.trim_start().to_ascii_lowercase();
    lower.starts_with("postgres://") || lower.starts_with("postgresql://")
}

/// The URL with its password (if any) replaced by `***`, for logs.
pub fn redact_url(url: &str) -> String {
    let Some(scheme_end) = url.find("://") else {
        return url.to_owned();
    };
    let rest = &url[scheme_end + 3..];
    let authority_end = rest.find(['/', '?']).unwrap_or(rest.len());
    let authority = &rest[..authority_end];
    let Some(at) = authority.rfind('@') else {
        return url.to_owned();
    };
    let userinfo = &authority[..at];
    let Some(colon) = userinfo.find(':') else {
        return url.to_owned();
    };
    format!(
        "{}{}:***{}",
        &url[..scheme_end + 3],
        &userinfo[..colon],
        &rest[at..]
    )
}

impl PostgresStore {
    /// Connects to `url` (`postgres://user:password@host:port/database?...`, or libpq's
    /// `key=value` form), applies the missing migrations under the advisory lock and keeps a
    /// pool of connections. Fails if the server does not answer within the timeouts.
    pub fn open(url: &str, options: &PostgresOptions) -> StoreResult<Self> {
        let mut config: postgres::Config = url.parse().map_err(|e| {
            StoreError::Backend(format!(
                "not a PostgreSQL connection URL ({}): {e}",
                redact_url(url)
            ))
        })?;
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(options.connect_timeout);
        }
        if config.get_application_name().is_none() {
            config.application_name("jouleplan");
        }
        // A lock held past 5 s fails the waiting call as unavailable (SQLite's busy timeout),
        // instead of holding a connection and a request indefinitely.
        let options_text = config.get_options().unwrap_or_default().to_owned();
        if !options_text.contains("lock_timeout") {
            config.options(format!("{options_text} -c lock_timeout={LOCK_TIMEOUT_MS}").trim());
        }
        let manager = PostgresConnectionManager::new(config, NoTls);
        let pool = Pool::builder()
            .max_size(options.pool_size.max(2))
            .min_idle(Some(1))
            .connection_timeout(options.acquire_timeout)
            .error_handler(Box::new(LogErrors))
            .build(manager)
            .map_err(|e| {
                StoreError::Unavailable(format!(
                    "cannot connect to PostgreSQL at {}: {e}",
                    redact_url(url)
                ))
            })?;
        let store = Self { pool: Some(pool) };
        store.migrate()?;
        Ok(store)
    }

    /// The schema version of the database.
    pub fn schema_version(&self) -> StoreResult<i64> {
        let mut conn = self.conn()?;
        Ok(conn
            .query_one(
                "SELECT COALESCE(max(version), 0) FROM schema_migrations",
                &[],
            )?
            .try_get(0)?)
    }

    /// Runs SQL on one of the store's connections (tests: failures injected with triggers).
    #[cfg(test)]
    pub(crate) fn execute_batch(&self, sql: &str) -> StoreResult<()> {
        Ok(self.conn()?.batch_execute(sql)?)
    }

    fn pool(&self) -> StoreResult<&Pool<Manager>> {
        self.pool
            .as_ref()
            .ok_or_else(|| StoreError::Unavailable("the store is closing".to_owned()))
    }

    /// A connection from the pool, waiting up to the acquire timeout.
    fn conn(&self) -> StoreResult<Conn> {
        let pool = self.pool()?;
        pool.get().map_err(|e| unavailable_pool(pool, &e))
    }

    fn migrate(&self) -> StoreResult<()> {
        let mut conn = self.conn()?;
        with_advisory_lock(&mut conn, MIGRATION_LOCK, migrate_locked)
    }

    fn insert_document(&self, kind: Documents, doc: &NewPlan) -> StoreResult<PlanRecord> {
        let mut conn = self.conn()?;
        if !robot_exists(&mut *conn, &doc.robot_id)? {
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
                 VALUES ($1, $2, $3, $4, $5)",
                kind.table()
            ),
            &[
                &record.id,
                &record.robot_id.as_str(),
                &to_json(&record.request)?,
                &to_json(&record.plan)?,
                &record.created_at,
            ],
        )
        .map_err(|e| robot_gone(e, &doc.robot_id))?;
        Ok(record)
    }

    fn get_document(&self, kind: Documents, id: &str) -> StoreResult<Option<PlanRecord>> {
        self.conn()?
            .query_opt(
                &format!(
                    "SELECT id, robot_id, request, plan, created_at FROM {} WHERE id = $1",
                    kind.table()
                ),
                &[&id],
            )?
            .map(|r| plan_record(&r))
            .transpose()
    }

    /// Newest first; `summaries`: each document without its bulky `samples` member.
    fn list_documents(
        &self,
        kind: Documents,
        filter: &ListFilter,
        summaries: bool,
    ) -> StoreResult<Vec<PlanRecord>> {
        let (robot, _, _, limit) = filter_params(filter);
        // The server drops the samples (no need to send them), except from a document jsonb
        // cannot hold (an escaped NUL character): that one is trimmed here.
        let document = if summaries {
            "CASE WHEN strpos(plan, '\\u0000') = 0 AND jsonb_typeof(plan::jsonb) = 'object' \
             THEN (plan::jsonb - 'samples')::text ELSE plan END"
        } else {
            "plan"
        };
        let rows = self.conn()?.query(
            &format!(
                "SELECT id, robot_id, request, {document}, created_at FROM {} \
                 WHERE ($1::text IS NULL OR robot_id = $1) \
                 ORDER BY created_at DESC, seq DESC LIMIT $2",
                kind.table()
            ),
            &[&robot, &limit],
        )?;
        let mut records = rows
            .iter()
            .map(plan_record)
            .collect::<StoreResult<Vec<_>>>()?;
        if summaries {
            for record in &mut records {
                if let Value::Object(document) = &mut record.plan {
                    document.remove("samples");
                }
            }
        }
        Ok(records)
    }

    fn delete_document(&self, kind: Documents, id: &str) -> StoreResult<bool> {
        Ok(self.conn()?.execute(
            &format!("DELETE FROM {} WHERE id = $1", kind.table()),
            &[&id],
        )? > 0)
    }
}

/// Logs the pool's connection failures (r2d2 would otherwise send them to the `log` crate).
#[derive(Debug)]
struct LogErrors;

impl r2d2::HandleError<postgres::Error> for LogErrors {
    fn handle_error(&self, error: postgres::Error) {
        tracing::warn!(error = %describe(&error), "PostgreSQL connection failed");
    }
}

fn unavailable_pool(pool: &Pool<Manager>, e: &r2d2::Error) -> StoreError {
    let state = pool.state();
    StoreError::Unavailable(format!(
        "no PostgreSQL connection ({} open, {} idle): {e}",
        state.connections, state.idle_connections
    ))
}

/// Runs `f` on `conn` while holding the session-level advisory lock `key` (held across `f`'s
/// own transactions, released after it or, if this process dies, with its connection),
/// waiting for it however long another process holds it (no lock timeout).
fn with_advisory_lock<T>(
    conn: &mut Conn,
    key: i64,
    f: impl FnOnce(&mut Conn) -> StoreResult<T>,
) -> StoreResult<T> {
    conn.batch_execute("SET lock_timeout = 0")?;
    conn.execute("SELECT pg_advisory_lock($1)", &[&key])?;
    let done = f(conn);
    let unlocked = conn.execute("SELECT pg_advisory_unlock($1)", &[&key]);
    let reset = conn.batch_execute("RESET lock_timeout");
    let done = done?;
    unlocked?;
    reset?;
    Ok(done)
}

fn migrate_locked(conn: &mut Conn) -> StoreResult<()> {
    conn.batch_execute(
        "CREATE TABLE IF NOT EXISTS schema_migrations (
             version     BIGINT PRIMARY KEY,
             description TEXT NOT NULL,
             applied_at  BIGINT NOT NULL
         )",
    )?;
    let version: i64 = conn
        .query_one(
            "SELECT COALESCE(max(version), 0) FROM schema_migrations",
            &[],
        )?
        .try_get(0)?;
    if version > SCHEMA_VERSION {
        return Err(StoreError::Backend(format!(
            "the database has schema version {version}, newer than this jouleplan's \
             {SCHEMA_VERSION}: use a newer jouleplan"
        )));
    }
    for (number, description, sql) in MIGRATIONS.iter().filter(|(n, _, _)| *n > version) {
        let mut tx = conn.transaction()?;
        tx.batch_execute(sql)?;
        tx.execute(
            "INSERT INTO schema_migrations (version, description, applied_at) \
             VALUES ($1, $2, $3)",
            &[number, description, &now_ms()],
        )?;
        tx.commit()?;
        tracing::info!(schema_version = number, "migrated the database");
    }
    Ok(())
}

/// A readable message: the server's own text and SQLSTATE for database errors.
fn describe(e: &postgres::Error) -> String {
    if let Some(db) = e.as_db_error() {
        let mut text = format!("{} (SQLSTATE {})", db.message(), db.code().code());
        if let Some(detail) = db.detail() {
            text.push_str(": ");
            text.push_str(detail);
        }
        return text;
    }
    match e.source() {
        Some(cause) => format!("{e}: {cause}"),
        None => e.to_string(),
    }
}

/// Whether a failure is the database not taking calls now (see the module documentation).
fn is_unavailable(e: &postgres::Error) -> bool {
    if let Some(code) = e.code() {
        let code = code.code();
        return code.starts_with("08") // connection exception
            || code.starts_with("53") // insufficient resources: disk full, out of memory, connections
            || code.starts_with("57P") // admin or crash shutdown, cannot connect now
            || [
                SqlState::T_R_SERIALIZATION_FAILURE.code(),
                SqlState::T_R_DEADLOCK_DETECTED.code(),
                SqlState::LOCK_NOT_AVAILABLE.code(),
                SqlState::QUERY_CANCELED.code(),
                SqlState::READ_ONLY_SQL_TRANSACTION.code(),
            ]
            .contains(&code);
    }
    e.is_closed()
        || e.source()
            .is_some_and(|cause| cause.downcast_ref::<std::io::Error>().is_some())
}

impl From<postgres::Error> for StoreError {
    fn from(e: postgres::Error) -> Self {
        if is_unavailable(&e) {
            Self::Unavailable(describe(&e))
        } else {
            Self::Backend(describe(&e))
        }
    }
}

fn has_code(e: &postgres::Error, state: &SqlState) -> bool {
    e.code() == Some(state)
}

/// A foreign-key failure on insert means the robot was deleted meanwhile: `NotFound`.
fn robot_gone(e: postgres::Error, robot: &RobotId) -> StoreError {
    if has_code(&e, &SqlState::FOREIGN_KEY_VIOLATION) {
        StoreError::not_found("robot", robot)
    } else {
        e.into()
    }
}

const ROBOT_SELECT: &str = "SELECT r.id, r.spec, r.created_at, r.updated_at, \
     (SELECT m.version FROM models m WHERE m.robot_id = r.id AND m.active) \
     FROM robots r";

fn robot_record(r: &Row) -> StoreResult<RobotRecord> {
    Ok(RobotRecord {
        id: robot_id(r.try_get(0)?)?,
        spec: from_json(r.try_get(1)?)?,
        created_at: r.try_get(2)?,
        updated_at: r.try_get(3)?,
        active_model_version: r.try_get(4)?,
    })
}

fn get_robot(conn: &mut impl GenericClient, id: &RobotId) -> StoreResult<Option<RobotRecord>> {
    conn.query_opt(&format!("{ROBOT_SELECT} WHERE r.id = $1"), &[&id.as_str()])?
        .map(|r| robot_record(&r))
        .transpose()
}

/// Enqueues `job` (status `queued`) on `conn`, inside the caller's transaction if any.
fn insert_job(conn: &mut impl GenericClient, job: &NewJob) -> StoreResult<JobRecord> {
    if !robot_exists(conn, &job.robot_id)? {
        return Err(StoreError::not_found("robot", &job.robot_id));
    }
    let row = conn
        .query_one(
            &format!(
                "INSERT INTO jobs (id, robot_id, kind, status, settings, created_at, \
                 updated_at) VALUES ($1, $2, $3, 'queued', $4, $5, $5) \
                 RETURNING {JOB_COLUMNS}"
            ),
            &[
                &new_id("job"),
                &job.robot_id.as_str(),
                &job.kind,
                &to_json(&job.settings)?,
                &now_ms(),
            ],
        )
        .map_err(|e| robot_gone(e, &job.robot_id))?;
    job_record(&row)
}

fn robot_exists(conn: &mut impl GenericClient, id: &RobotId) -> StoreResult<bool> {
    Ok(conn
        .query_opt("SELECT 1 FROM robots WHERE id = $1", &[&id.as_str()])?
        .is_some())
}

const MODEL_SELECT: &str =
    "SELECT robot_id, version, method, document, metrics, active, created_at FROM models";

fn model_record(r: &Row) -> StoreResult<ModelRecord> {
    Ok(ModelRecord {
        robot_id: robot_id(r.try_get(0)?)?,
        version: r.try_get(1)?,
        method: r.try_get(2)?,
        document: r.try_get(3)?,
        metrics: from_json(r.try_get(4)?)?,
        active: r.try_get(5)?,
        created_at: r.try_get(6)?,
    })
}

const MODEL_INFO_SELECT: &str = "SELECT robot_id, version, method, metrics, active, \
     octet_length(document)::bigint, created_at FROM models";

fn model_info(r: &Row) -> StoreResult<ModelInfo> {
    Ok(ModelInfo {
        robot_id: robot_id(r.try_get(0)?)?,
        version: r.try_get(1)?,
        method: r.try_get(2)?,
        metrics: from_json(r.try_get(3)?)?,
        active: r.try_get(4)?,
        size: r.try_get(5)?,
        created_at: r.try_get(6)?,
    })
}

fn get_model_info(
    conn: &mut impl GenericClient,
    robot: &RobotId,
    version: i64,
) -> StoreResult<Option<ModelInfo>> {
    conn.query_opt(
        &format!("{MODEL_INFO_SELECT} WHERE robot_id = $1 AND version = $2"),
        &[&robot.as_str(), &version],
    )?
    .map(|r| model_info(&r))
    .transpose()
}

fn plan_record(r: &Row) -> StoreResult<PlanRecord> {
    Ok(PlanRecord {
        id: r.try_get(0)?,
        robot_id: robot_id(r.try_get(1)?)?,
        request: from_json(r.try_get(2)?)?,
        plan: from_json(r.try_get(3)?)?,
        created_at: r.try_get(4)?,
    })
}

const DATASET_INFO_COLUMNS: &str =
    "id, robot_id, summary, format, octet_length(content)::bigint, created_at";

fn dataset_info(r: &Row) -> StoreResult<DatasetInfo> {
    let format: String = r.try_get(3)?;
    Ok(DatasetInfo {
        id: r.try_get(0)?,
        robot_id: robot_id(r.try_get(1)?)?,
        summary: from_json(r.try_get(2)?)?,
        format: DatasetFormat::parse(&format)
            .ok_or_else(|| StoreError::Backend(format!("unknown dataset format {format:?}")))?,
        size: r.try_get(4)?,
        created_at: r.try_get(5)?,
    })
}

const JOB_COLUMNS: &str = "id, robot_id, kind, status, settings, progress, result, error, \
     cancel_requested, created_at, started_at, finished_at, updated_at, attempt, lease_owner, \
     lease_expires_at";

fn job_record(r: &Row) -> StoreResult<JobRecord> {
    let status: String = r.try_get(3)?;
    Ok(JobRecord {
        status: JobStatus::parse(&status)
            .ok_or_else(|| StoreError::Backend(format!("unknown job status {status:?}")))?,
        id: r.try_get(0)?,
        robot_id: robot_id(r.try_get(1)?)?,
        kind: r.try_get(2)?,
        settings: from_json(r.try_get(4)?)?,
        progress: opt_json(r.try_get(5)?)?,
        result: opt_json(r.try_get(6)?)?,
        error: r.try_get(7)?,
        cancel_requested: r.try_get(8)?,
        created_at: r.try_get(9)?,
        started_at: r.try_get(10)?,
        finished_at: r.try_get(11)?,
        updated_at: r.try_get(12)?,
        attempt: r.try_get(13)?,
        lease_owner: r.try_get(14)?,
        lease_expires_at: r.try_get(15)?,
    })
}

fn get_job(conn: &mut impl GenericClient, id: &str) -> StoreResult<Option<JobRecord>> {
    conn.query_opt(
        &format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1"),
        &[&id],
    )?
    .map(|r| job_record(&r))
    .transpose()
}

fn require_job(conn: &mut impl GenericClient, id: &str) -> StoreResult<JobRecord> {
    get_job(conn, id)?.ok_or_else(|| StoreError::not_found("job", id))
}

/// Inserts a model as its robot's next version (and makes it the active one if asked), inside
/// the caller's transaction; taking the version locks the robot's row until it ends.
fn insert_model(tx: &mut impl GenericClient, model: &NewModel) -> StoreResult<ModelInfo> {
    let robot = model.robot_id.as_str();
    let version: i64 = tx
        .query_opt(
            "UPDATE robots SET next_model_version = next_model_version + 1 WHERE id = $1 \
             RETURNING next_model_version - 1",
            &[&robot],
        )?
        .ok_or_else(|| StoreError::not_found("robot", &model.robot_id))?
        .try_get(0)?;
    if model.activate {
        tx.execute(
            "UPDATE models SET active = FALSE WHERE robot_id = $1 AND active",
            &[&robot],
        )?;
    }
    tx.execute(
        "INSERT INTO models (robot_id, version, method, document, metrics, active, created_at) \
         VALUES ($1, $2, $3, $4, $5, $6, $7)",
        &[
            &robot,
            &version,
            &model.method,
            &model.document,
            &to_json(&model.metrics)?,
            &model.activate,
            &now_ms(),
        ],
    )?;
    get_model_info(tx, &model.robot_id, version)?
        .ok_or_else(|| StoreError::not_found("model", version))
}

/// The condition of a write under claim `$N` (`NULL`: any running or queued job may be
/// written), and of a takeover at time `$M` (`NULL`: whatever the lease says; a job without
/// a lease expires [`LEGACY_LEASE_MS`](super::LEGACY_LEASE_MS) after its last write, as
/// [`JobRecord::lease_expired`] says).
fn held(n: usize, m: usize) -> String {
    format!(
        "(${n}::bigint IS NULL OR (status = 'running' AND attempt = ${n})) \
         AND (${m}::bigint IS NULL OR lease_expires_at <= ${m} \
              OR (lease_expires_at IS NULL AND updated_at <= ${m}::bigint - {legacy}))",
        legacy = super::LEGACY_LEASE_MS
    )
}

/// Ends a queued or running job (under claim `attempt`, if given), releasing its lease;
/// `Conflict` if it has already ended or another claim holds it. With `expired`, only if the
/// job's lease has run out by then (a takeover); `Ok(None)` when nothing matched then.
fn end_job(
    conn: &mut impl GenericClient,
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
    let ended = conn.query_opt(
        &format!(
            "UPDATE jobs SET status = $2, result = $3, error = $4, finished_at = $5, \
             updated_at = $5, lease_expires_at = NULL \
             WHERE id = $1 AND status IN ('queued', 'running') AND {} \
             RETURNING {JOB_COLUMNS}",
            held(6, 7)
        ),
        &[
            &id,
            &status.as_str(),
            &result,
            &error,
            &now_ms(),
            &attempt,
            &expired,
        ],
    )?;
    held_or_conflict(conn, id, attempt, expired, ended)
}

/// [`end_job`] without a takeover condition.
fn finish_job(
    conn: &mut impl GenericClient,
    id: &str,
    attempt: Option<i64>,
    outcome: &JobOutcome,
) -> StoreResult<JobRecord> {
    end_job(conn, id, attempt, None, outcome)?.ok_or_else(|| StoreError::not_found("job", id))
}

/// Puts a running job (under claim `attempt`, if given) back in the queue; with `expired`, only
/// if its lease has run out by then (`Ok(None)` otherwise).
fn requeue_job(
    conn: &mut impl GenericClient,
    id: &str,
    attempt: Option<i64>,
    expired: Option<i64>,
) -> StoreResult<Option<JobRecord>> {
    let updated = conn.query_opt(
        &format!(
            "UPDATE jobs SET status = 'queued', started_at = NULL, progress = NULL, \
             lease_expires_at = NULL, updated_at = $2 WHERE id = $1 AND status = 'running' \
             AND {} RETURNING {JOB_COLUMNS}",
            held(3, 4)
        ),
        &[&id, &now_ms(), &attempt, &expired],
    )?;
    held_or_conflict(conn, id, attempt, expired, updated)
}

/// The job a conditional update returned; when it matched nothing, `None` for a takeover
/// (`expired` given), else why: `NotFound`, or `Conflict` (see [`not_held`]).
fn held_or_conflict(
    conn: &mut impl GenericClient,
    id: &str,
    attempt: Option<i64>,
    expired: Option<i64>,
    updated: Option<Row>,
) -> StoreResult<Option<JobRecord>> {
    match updated {
        Some(row) => job_record(&row).map(Some),
        None if expired.is_some() => Ok(None),
        None => Err(not_held(&require_job(conn, id)?, attempt)),
    }
}

impl Store for PostgresStore {
    fn with_startup_lock(&self, f: &mut dyn FnMut() -> StoreResult<()>) -> StoreResult<()> {
        let mut conn = self.conn()?;
        with_advisory_lock(&mut conn, STARTUP_LOCK, |_| f())
    }

    fn ping(&self) -> StoreResult<()> {
        let pool = self.pool()?;
        let mut conn = pool
            .get_timeout(PING_TIMEOUT)
            .map_err(|e| unavailable_pool(pool, &e))?;
        conn.simple_query("SELECT 1")?;
        Ok(())
    }

    fn probe_write(&self) -> StoreResult<()> {
        // Never wait for a connection (readiness must not queue behind busy calls): with none
        // free, the calls holding them tell whether the store takes writes.
        let Some(mut conn) = self.pool()?.try_get() else {
            return Ok(());
        };
        conn.execute(
            "INSERT INTO meta (key, value) VALUES ('write_probe', $1) \
             ON CONFLICT (key) DO UPDATE SET value = excluded.value",
            &[&now_ms().to_string()],
        )?;
        Ok(())
    }

    fn get_meta(&self, key: &str) -> StoreResult<Option<String>> {
        Ok(self
            .conn()?
            .query_opt("SELECT value FROM meta WHERE key = $1", &[&key])?
            .map(|r| r.try_get(0))
            .transpose()?)
    }

    fn set_meta(&self, key: &str, value: &str) -> StoreResult<()> {
        self.conn()?.execute(
            "INSERT INTO meta (key, value) VALUES ($1, $2) \
             ON CONFLICT (key) DO UPDATE SET value = excluded.value",
            &[&key, &value],
        )?;
        Ok(())
    }

    fn create_robot(&self, id: &RobotId, spec: &RobotSpec) -> StoreResult<RobotRecord> {
        let mut conn = self.conn()?;
        let inserted = conn.execute(
            "INSERT INTO robots (id, spec, created_at, updated_at) VALUES ($1, $2, $3, $3)",
            &[&id.as_str(), &to_json(spec)?, &now_ms()],
        );
        match inserted {
            Ok(_) => {}
            Err(e) if has_code(&e, &SqlState::UNIQUE_VIOLATION) => {
                return Err(StoreError::Conflict(format!("robot {id} already exists")));
            }
            Err(e) => return Err(e.into()),
        }
        get_robot(&mut *conn, id)?.ok_or_else(|| StoreError::not_found("robot", id))
    }

    fn get_robot(&self, id: &RobotId) -> StoreResult<Option<RobotRecord>> {
        get_robot(&mut *self.conn()?, id)
    }

    fn list_robots(&self) -> StoreResult<Vec<RobotRecord>> {
        let rows = self
            .conn()?
            .query(&format!("{ROBOT_SELECT} ORDER BY r.id COLLATE \"C\""), &[])?;
        rows.iter().map(robot_record).collect()
    }

    fn robot_exists(&self, id: &RobotId) -> StoreResult<bool> {
        robot_exists(&mut *self.conn()?, id)
    }

    fn replace_robot(&self, id: &RobotId, spec: &RobotSpec) -> StoreResult<RobotRecord> {
        let mut conn = self.conn()?;
        let changed = conn.execute(
            "UPDATE robots SET spec = $2, updated_at = $3 WHERE id = $1",
            &[&id.as_str(), &to_json(spec)?, &now_ms()],
        )?;
        if changed == 0 {
            return Err(StoreError::not_found("robot", id));
        }
        get_robot(&mut *conn, id)?.ok_or_else(|| StoreError::not_found("robot", id))
    }

    fn delete_robot(&self, id: &RobotId) -> StoreResult<bool> {
        Ok(self
            .conn()?
            .execute("DELETE FROM robots WHERE id = $1", &[&id.as_str()])?
            > 0)
    }

    fn insert_model(&self, model: &NewModel) -> StoreResult<ModelInfo> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let info = insert_model(&mut tx, model)?;
        tx.commit()?;
        Ok(info)
    }

    fn get_model(&self, robot_id: &RobotId, version: i64) -> StoreResult<Option<ModelRecord>> {
        self.conn()?
            .query_opt(
                &format!("{MODEL_SELECT} WHERE robot_id = $1 AND version = $2"),
                &[&robot_id.as_str(), &version],
            )?
            .map(|r| model_record(&r))
            .transpose()
    }

    fn get_model_info(&self, robot_id: &RobotId, version: i64) -> StoreResult<Option<ModelInfo>> {
        get_model_info(&mut *self.conn()?, robot_id, version)
    }

    fn list_models(&self, robot_id: &RobotId) -> StoreResult<Vec<ModelInfo>> {
        let rows = self.conn()?.query(
            &format!("{MODEL_INFO_SELECT} WHERE robot_id = $1 ORDER BY version DESC"),
            &[&robot_id.as_str()],
        )?;
        rows.iter().map(model_info).collect()
    }

    fn active_model(&self, robot_id: &RobotId) -> StoreResult<Option<ModelRecord>> {
        self.conn()?
            .query_opt(
                &format!("{MODEL_SELECT} WHERE robot_id = $1 AND active"),
                &[&robot_id.as_str()],
            )?
            .map(|r| model_record(&r))
            .transpose()
    }

    fn set_active_model(&self, robot_id: &RobotId, version: i64) -> StoreResult<ModelInfo> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let robot = robot_id.as_str();
        // Lock the robot's row: two activations of one robot run one after the other.
        tx.query_opt("SELECT 1 FROM robots WHERE id = $1 FOR UPDATE", &[&robot])?;
        if get_model_info(&mut tx, robot_id, version)?.is_none() {
            return Err(StoreError::not_found(
                "model",
                format!("{robot_id} version {version}"),
            ));
        }
        tx.execute(
            "UPDATE models SET active = FALSE WHERE robot_id = $1 AND active",
            &[&robot],
        )?;
        tx.execute(
            "UPDATE models SET active = TRUE WHERE robot_id = $1 AND version = $2",
            &[&robot, &version],
        )?;
        let info = get_model_info(&mut tx, robot_id, version)?
            .ok_or_else(|| StoreError::not_found("model", version))?;
        tx.commit()?;
        Ok(info)
    }

    fn delete_model(&self, robot_id: &RobotId, version: i64) -> StoreResult<bool> {
        Ok(self.conn()?.execute(
            "DELETE FROM models WHERE robot_id = $1 AND version = $2",
            &[&robot_id.as_str(), &version],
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
        let mut conn = self.conn()?;
        if !robot_exists(&mut *conn, &dataset.robot_id)? {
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
             VALUES ($1, $2, $3, $4, $5, $6)",
            &[
                &info.id,
                &info.robot_id.as_str(),
                &to_json(&info.summary)?,
                &info.format.as_str(),
                &dataset.content,
                &info.created_at,
            ],
        )
        .map_err(|e| robot_gone(e, &dataset.robot_id))?;
        Ok(info)
    }

    fn get_dataset(&self, id: &str) -> StoreResult<Option<DatasetRecord>> {
        // One statement, one snapshot: the content always belongs to the listed row.
        let Some(row) = self.conn()?.query_opt(
            &format!("SELECT {DATASET_INFO_COLUMNS}, content FROM datasets WHERE id = $1"),
            &[&id],
        )?
        else {
            return Ok(None);
        };
        Ok(Some(DatasetRecord {
            info: dataset_info(&row)?,
            content: row.try_get(6)?,
        }))
    }

    fn list_datasets(&self, filter: &ListFilter) -> StoreResult<Vec<DatasetInfo>> {
        let (robot, _, _, limit) = filter_params(filter);
        let rows = self.conn()?.query(
            &format!(
                "SELECT {DATASET_INFO_COLUMNS} FROM datasets \
                 WHERE ($1::text IS NULL OR robot_id = $1) \
                 ORDER BY created_at DESC, seq DESC LIMIT $2"
            ),
            &[&robot, &limit],
        )?;
        rows.iter().map(dataset_info).collect()
    }

    fn delete_dataset(&self, id: &str) -> StoreResult<bool> {
        Ok(self
            .conn()?
            .execute("DELETE FROM datasets WHERE id = $1", &[&id])?
            > 0)
    }

    fn insert_job(&self, job: &NewJob) -> StoreResult<JobRecord> {
        insert_job(&mut *self.conn()?, job)
    }

    fn insert_job_within(&self, job: &NewJob, limit: usize) -> StoreResult<Option<JobRecord>> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        // Every replica's bounded enqueue takes this lock until its transaction ends, so the
        // count below sees every job another replica enqueued before it (read committed: each
        // statement reads what was committed when it started).
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&ENQUEUE_LOCK])?;
        let queued: i64 = tx
            .query_one(
                "SELECT count(*) FROM jobs WHERE status = 'queued' AND kind = $1",
                &[&job.kind],
            )?
            .try_get(0)?;
        if usize::try_from(queued).map_or(true, |q| q >= limit) {
            return Ok(None);
        }
        let record = insert_job(&mut tx, job)?;
        tx.commit()?;
        Ok(Some(record))
    }

    fn get_job(&self, id: &str) -> StoreResult<Option<JobRecord>> {
        get_job(&mut *self.conn()?, id)
    }

    fn list_jobs(&self, filter: &ListFilter) -> StoreResult<Vec<JobRecord>> {
        let (robot, kind, status, limit) = filter_params(filter);
        let rows = self.conn()?.query(
            &format!(
                "SELECT {JOB_COLUMNS} FROM jobs WHERE ($1::text IS NULL OR robot_id = $1) \
                 AND ($2::text IS NULL OR kind = $2) AND ($3::text IS NULL OR status = $3) \
                 ORDER BY created_at DESC, seq DESC LIMIT $4"
            ),
            &[&robot, &kind, &status, &limit],
        )?;
        rows.iter().map(job_record).collect()
    }

    fn claim_next_job(&self, kinds: &[&str], lease: &Lease<'_>) -> StoreResult<Option<JobRecord>> {
        // `SKIP LOCKED`: a job another replica is claiming right now is passed over, not waited
        // for; the re-check of `status` under the row lock makes the claim exclusive.
        let now = now_ms();
        self.conn()?
            .query_opt(
                &format!(
                    "UPDATE jobs SET status = 'running', started_at = $2, updated_at = $2, \
                     attempt = attempt + 1, lease_owner = $3, lease_expires_at = $4 \
                     WHERE id = (SELECT id FROM jobs WHERE status = 'queued' \
                       AND (cardinality($1::text[]) = 0 OR kind = ANY($1::text[])) \
                       ORDER BY created_at, seq LIMIT 1 FOR UPDATE SKIP LOCKED) \
                     RETURNING {JOB_COLUMNS}"
                ),
                &[&kinds, &now, &lease.owner, &lease.until(now)],
            )?
            .map(|r| job_record(&r))
            .transpose()
    }

    fn renew_job_lease(&self, id: &str, attempt: i64, lease: &Lease<'_>) -> StoreResult<JobRecord> {
        let mut conn = self.conn()?;
        let updated = conn.query_opt(
            &format!(
                "UPDATE jobs SET lease_owner = $3, lease_expires_at = $4 \
                 WHERE id = $1 AND status = 'running' AND attempt = $2 RETURNING {JOB_COLUMNS}"
            ),
            &[&id, &attempt, &lease.owner, &lease.until(now_ms())],
        )?;
        held_or_conflict(&mut *conn, id, Some(attempt), None, updated)?
            .ok_or_else(|| StoreError::not_found("job", id))
    }

    fn update_job_progress(
        &self,
        id: &str,
        attempt: i64,
        progress: &Value,
    ) -> StoreResult<JobRecord> {
        let mut conn = self.conn()?;
        let updated = conn.query_opt(
            &format!(
                "UPDATE jobs SET progress = $2, updated_at = $3 \
                 WHERE id = $1 AND status = 'running' AND attempt = $4 RETURNING {JOB_COLUMNS}"
            ),
            &[&id, &to_json(progress)?, &now_ms(), &attempt],
        )?;
        held_or_conflict(&mut *conn, id, Some(attempt), None, updated)?
            .ok_or_else(|| StoreError::not_found("job", id))
    }

    fn finish_job(
        &self,
        id: &str,
        attempt: Option<i64>,
        outcome: &JobOutcome,
    ) -> StoreResult<JobRecord> {
        finish_job(&mut *self.conn()?, id, attempt, outcome)
    }

    fn take_over_job(
        &self,
        id: &str,
        attempt: i64,
        outcome: Option<&JobOutcome>,
    ) -> StoreResult<Option<JobRecord>> {
        let mut conn = self.conn()?;
        let now = Some(now_ms());
        match outcome {
            None => requeue_job(&mut *conn, id, Some(attempt), now),
            Some(outcome) => end_job(&mut *conn, id, Some(attempt), now, outcome),
        }
    }

    fn exclusive(&self) -> bool {
        false
    }

    fn finish_job_with_model(
        &self,
        job_id: &str,
        attempt: Option<i64>,
        model: &NewModel,
        result: &dyn Fn(&ModelInfo) -> Value,
    ) -> StoreResult<(ModelInfo, JobRecord)> {
        let mut conn = self.conn()?;
        let mut tx = conn.transaction()?;
        let job = tx
            .query_opt(
                &format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1 FOR UPDATE"),
                &[&job_id],
            )?
            .map(|r| job_record(&r))
            .transpose()?
            .ok_or_else(|| StoreError::not_found("job", job_id))?;
        if !job.writable_under(attempt) {
            return Err(not_held(&job, attempt));
        }
        if job.robot_id != model.robot_id {
            return Err(StoreError::Conflict(format!(
                "job {job_id} belongs to robot {}, not {}",
                job.robot_id, model.robot_id
            )));
        }
        let info = insert_model(&mut tx, model)?;
        let job = finish_job(
            &mut tx,
            job_id,
            attempt,
            &JobOutcome::Succeeded(result(&info)),
        )?;
        // Dropping `tx` on an error above rolls the model back with the job's end.
        tx.commit()?;
        Ok((info, job))
    }

    fn request_job_cancel(&self, id: &str) -> StoreResult<JobRecord> {
        let mut conn = self.conn()?;
        // One statement: a queued job ends canceled, a running one is flagged.
        let updated = conn.query_opt(
            &format!(
                "UPDATE jobs SET cancel_requested = TRUE, updated_at = $2, \
                 finished_at = CASE WHEN status = 'queued' THEN $2 ELSE finished_at END, \
                 status = CASE WHEN status = 'queued' THEN 'canceled' ELSE status END \
                 WHERE id = $1 AND status IN ('queued', 'running') RETURNING {JOB_COLUMNS}"
            ),
            &[&id, &now_ms()],
        )?;
        match updated {
            Some(row) => job_record(&row),
            // Ended already (returned unchanged), or missing.
            None => require_job(&mut *conn, id),
        }
    }

    fn fail_interrupted_jobs(&self, reason: &str) -> StoreResult<usize> {
        let failed = self.conn()?.execute(
            "UPDATE jobs SET status = 'failed', error = $1, finished_at = $2, updated_at = $2 \
             WHERE status = 'running'",
            &[&reason, &now_ms()],
        )?;
        Ok(usize::try_from(failed).unwrap_or(usize::MAX))
    }

    fn delete_job(&self, id: &str) -> StoreResult<bool> {
        Ok(self
            .conn()?
            .execute("DELETE FROM jobs WHERE id = $1", &[&id])?
            > 0)
    }

    fn requeue_job(&self, id: &str, attempt: Option<i64>) -> StoreResult<JobRecord> {
        requeue_job(&mut *self.conn()?, id, attempt, None)?
            .ok_or_else(|| StoreError::not_found("job", id))
    }
}
