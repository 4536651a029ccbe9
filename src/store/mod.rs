//! Persistence for the service: robots, identified models, plans, datasets and jobs.
//!
//! [`Store`] is the one interface the HTTP layer sees (as `Arc<dyn Store>`). Its methods are
//! synchronous on purpose: both back ends block (rusqlite, and the synchronous `postgres`
//! client), and a plain trait stays object-safe without boxing futures (`async_trait`). The
//! service calls it through `tokio::task::spawn_blocking`, the same way it runs CPU-heavy
//! planning, and the CLI and tests can call it directly.
//!
//! Two implementations with the same semantics (one test-suite runs against both):
//!
//! - [`SqliteStore`], the embedded default: a file (WAL journal, schema migrations versioned by
//!   `PRAGMA user_version`) or memory for tests. One process per file.
//! - [`PostgresStore`] (`--db postgres://...`): several service replicas on one database, with
//!   a bounded connection pool, migrations recorded in a `schema_migrations` table and applied
//!   under an advisory lock, and jobs claimed with `FOR UPDATE SKIP LOCKED`.
//!
//! Documents (robot specs, model documents, plans, settings, results) are stored as JSON text,
//! so later modules define their shapes without a schema migration, and a model document comes
//! back byte for byte.
//!
//! Deleting a robot deletes everything that refers to it (models, plans, datasets, jobs):
//! foreign keys with `ON DELETE CASCADE`. [`StoreError`] means the same on both back ends; in
//! particular [`StoreError::Unavailable`] is trouble that may pass (disk full, lock timeouts,
//! a database server that does not answer), which the API answers 503 with `Retry-After`.

pub mod ids;
mod postgres;
pub mod scratch;
mod sqlite;
pub mod time;

#[cfg(test)]
mod tests;

use serde::{Deserialize, Serialize};
use serde_json::Value;

pub use self::postgres::{
    DEFAULT_POOL_SIZE, PostgresOptions, PostgresStore, is_postgres_url, redact_url,
};
use crate::robot::RobotSpec;
pub use ids::{InvalidRobotId, RobotId, new_id};
pub use sqlite::SqliteStore;

/// Why a store call failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The thing to read, change or refer to does not exist.
    #[error("{what} {id} does not exist")]
    NotFound { what: &'static str, id: String },
    /// The change clashes with what is stored (duplicate id, job already finished, ...).
    #[error("{0}")]
    Conflict(String),
    /// The database cannot take the call now, though nothing is wrong with the call: the disk
    /// (or the database's configured size limit) is full, the file is read-only or failing, or
    /// another process holds the lock past the busy timeout. Nothing was written; the same
    /// call may succeed later.
    #[error("store unavailable: {0}")]
    Unavailable(String),
    /// The database failed or holds something this version cannot read.
    #[error("store failure: {0}")]
    Backend(String),
}

impl StoreError {
    pub(crate) fn not_found(what: &'static str, id: impl ToString) -> Self {
        Self::NotFound {
            what,
            id: id.to_string(),
        }
    }
}

impl From<rusqlite::Error> for StoreError {
    fn from(e: rusqlite::Error) -> Self {
        use rusqlite::ErrorCode::{
            CannotOpen, DatabaseBusy, DatabaseLocked, DiskFull, FileLockingProtocolFailed,
            ReadOnly, SystemIoFailure,
        };
        match &e {
            rusqlite::Error::SqliteFailure(failure, _)
                if matches!(
                    failure.code,
                    DiskFull
                        | SystemIoFailure
                        | ReadOnly
                        | CannotOpen
                        | DatabaseBusy
                        | DatabaseLocked
                        | FileLockingProtocolFailed
                ) =>
            {
                Self::Unavailable(e.to_string())
            }
            _ => Self::Backend(e.to_string()),
        }
    }
}

impl From<serde_json::Error> for StoreError {
    fn from(e: serde_json::Error) -> Self {
        Self::Backend(format!("stored JSON cannot be read: {e}"))
    }
}

fn to_json(v: &impl serde::Serialize) -> StoreResult<String> {
    Ok(serde_json::to_string(v)?)
}

fn from_json<T: serde::de::DeserializeOwned>(text: &str) -> StoreResult<T> {
    Ok(serde_json::from_str(text)?)
}

fn opt_json(text: Option<String>) -> StoreResult<Option<Value>> {
    text.map(|t| from_json(&t)).transpose()
}

fn robot_id(text: String) -> StoreResult<RobotId> {
    RobotId::parse(&text).map_err(|e| StoreError::Backend(format!("stored robot id: {e}")))
}

/// The filter's robot, kind, status and limit as SQL parameters.
fn filter_params(filter: &ListFilter) -> (Option<&str>, Option<&str>, Option<&str>, i64) {
    (
        filter.robot_id.as_ref().map(RobotId::as_str),
        filter.kind.as_deref(),
        filter.status.map(JobStatus::as_str),
        i64::from(filter.effective_limit()),
    )
}

/// The tables of stored planning documents (plans and cycles share one layout).
#[derive(Clone, Copy)]
enum Documents {
    Plans,
    Cycles,
}

impl Documents {
    fn table(self) -> &'static str {
        match self {
            Self::Plans => "plans",
            Self::Cycles => "cycles",
        }
    }

    fn id_prefix(self) -> &'static str {
        match self {
            Self::Plans => "plan",
            Self::Cycles => "cycle",
        }
    }
}

/// Short for `Result<T, StoreError>`.
pub type StoreResult<T> = Result<T, StoreError>;

/// A stored robot.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotRecord {
    pub id: RobotId,
    /// The validated, normalised document (`Robot::to_spec`).
    pub spec: RobotSpec,
    /// Version of the robot's active identified model, if any.
    pub active_model_version: Option<i64>,
    /// Unix ms.
    pub created_at: i64,
    /// Unix ms.
    pub updated_at: i64,
}

/// A model to store: what an identification run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct NewModel {
    pub robot_id: RobotId,
    /// How it was identified (e.g. `iwoa-rbf`).
    pub method: String,
    /// The model document (weights, centres, ...) as JSON text. Stored verbatim, so an export
    /// gives back exactly the bytes that were imported or trained (the caller checks it).
    pub document: String,
    /// Fit quality (RMSE per joint, ...).
    pub metrics: Value,
    /// Make it the robot's active model in the same transaction.
    pub activate: bool,
}

/// A stored model without its document (what listings show); versions count 1, 2, ... per
/// robot and are never reused while the robot exists.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    pub robot_id: RobotId,
    pub version: i64,
    pub method: String,
    pub metrics: Value,
    pub active: bool,
    /// Bytes of the document.
    pub size: i64,
    pub created_at: i64,
}

/// A stored model with its document.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelRecord {
    pub robot_id: RobotId,
    pub version: i64,
    pub method: String,
    /// The document text exactly as stored.
    pub document: String,
    pub metrics: Value,
    pub active: bool,
    pub created_at: i64,
}

/// A plan to store.
#[derive(Debug, Clone, PartialEq)]
pub struct NewPlan {
    pub robot_id: RobotId,
    /// The planning request as the client sent it.
    pub request: Value,
    /// The planned trajectory and its energy.
    pub plan: Value,
}

/// A stored plan.
#[derive(Debug, Clone, PartialEq)]
pub struct PlanRecord {
    pub id: String,
    pub robot_id: RobotId,
    pub request: Value,
    pub plan: Value,
    pub created_at: i64,
}

/// How a dataset's content is encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DatasetFormat {
    /// CSV text.
    Csv,
    /// JSON text.
    Json,
    /// Gzip-compressed CSV.
    CsvGzip,
    /// Gzip-compressed JSON.
    JsonGzip,
}

impl DatasetFormat {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Csv => "csv",
            Self::Json => "json",
            Self::CsvGzip => "csv+gzip",
            Self::JsonGzip => "json+gzip",
        }
    }

    pub fn parse(text: &str) -> Option<Self> {
        [Self::Csv, Self::Json, Self::CsvGzip, Self::JsonGzip]
            .into_iter()
            .find(|f| f.as_str() == text)
    }
}

/// A dataset to store.
#[derive(Debug, Clone, PartialEq)]
pub struct NewDataset {
    pub robot_id: RobotId,
    /// Sample count, duration, ranges, ... (what listing shows without loading the content).
    pub summary: Value,
    pub format: DatasetFormat,
    pub content: Vec<u8>,
}

/// A stored dataset without its content.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetInfo {
    pub id: String,
    pub robot_id: RobotId,
    pub summary: Value,
    pub format: DatasetFormat,
    /// Bytes of content.
    pub size: i64,
    pub created_at: i64,
}

/// A stored dataset with its content.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetRecord {
    pub info: DatasetInfo,
    pub content: Vec<u8>,
}

/// Where a job is in its life: `queued -> running -> succeeded | failed | canceled`
/// (a queued job may also be canceled directly).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobStatus {
    Queued,
    Running,
    Succeeded,
    Failed,
    Canceled,
}

impl JobStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Canceled => "canceled",
        }
    }

    pub fn parse(text: &str) -> Option<Self> {
        [
            Self::Queued,
            Self::Running,
            Self::Succeeded,
            Self::Failed,
            Self::Canceled,
        ]
        .into_iter()
        .find(|s| s.as_str() == text)
    }

    /// Whether the job has ended (no further change).
    pub fn is_terminal(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Canceled)
    }
}

/// A job to enqueue.
#[derive(Debug, Clone, PartialEq)]
pub struct NewJob {
    pub robot_id: RobotId,
    /// What to do (`identify`, `plan`, ...): the job runner's vocabulary.
    pub kind: String,
    pub settings: Value,
}

/// A stored job.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    pub id: String,
    pub robot_id: RobotId,
    pub kind: String,
    pub status: JobStatus,
    pub settings: Value,
    /// The latest progress report of a running job.
    pub progress: Option<Value>,
    /// What a succeeded job produced.
    pub result: Option<Value>,
    /// Why a job failed.
    pub error: Option<String>,
    /// A client asked to cancel a running job; the runner checks this and stops.
    pub cancel_requested: bool,
    /// How many times a runner has claimed the job. The current claim's number is its fencing
    /// token: writes made under an older claim (a runner that lost its lease) are refused.
    pub attempt: i64,
    /// The runner that claimed the job last (see [`Lease`]).
    pub lease_owner: Option<String>,
    /// Until when a running job's lease holds (Unix ms); past it, another runner may take the
    /// job over. `None` once the job is not running.
    pub lease_expires_at: Option<i64>,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    pub updated_at: i64,
}

impl JobRecord {
    /// Whether a write under claim `attempt` may still end the job: it has not ended and, with
    /// a claim, runs under that claim (the SQL of both back ends states the same condition).
    pub(crate) fn writable_under(&self, attempt: Option<i64>) -> bool {
        match attempt {
            None => !self.status.is_terminal(),
            Some(a) => self.status == JobStatus::Running && self.attempt == a,
        }
    }

    /// Whether a running job's lease has run out at `now` (Unix ms): its runner stopped
    /// renewing it. A running job without a lease was claimed by a build from before leases
    /// (a rolling upgrade, or a crash of that build): it counts as expired
    /// [`LEGACY_LEASE_MS`] after its last write, since such a runner writes progress as it
    /// goes and nothing else says whether it is alive (both back ends' SQL states the same).
    pub fn lease_expired(&self, now: i64) -> bool {
        self.status == JobStatus::Running
            && self.lease_expires_at.map_or(
                self.updated_at.saturating_add(LEGACY_LEASE_MS) <= now,
                |t| t <= now,
            )
    }
}

/// How long after its last write a running job without a lease (claimed by a build from
/// before leases) counts as abandoned, ms: the default lease, so a replica of this build does
/// not take over a training that an older replica is still running during a rolling upgrade.
pub const LEGACY_LEASE_MS: i64 = 30_000;

/// A runner's hold on the job it claims or renews: who it is, and for how long the job is
/// its own without another renewal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lease<'a> {
    /// The runner's name (host, process and a random part), shown in the job's row.
    pub owner: &'a str,
    /// Milliseconds from now.
    pub duration_ms: i64,
}

impl Lease<'_> {
    /// When the lease ends if taken or renewed at `now`.
    pub(crate) fn until(&self, now: i64) -> i64 {
        now.saturating_add(self.duration_ms.max(0))
    }
}

/// Why a write under claim `attempt` (or, without one, a write to a running job) found the job
/// elsewhere: ended, taken over by another claim, or not running.
pub(crate) fn not_held(job: &JobRecord, attempt: Option<i64>) -> StoreError {
    let id = &job.id;
    let status = job.status.as_str();
    StoreError::Conflict(if job.status.is_terminal() {
        format!("job {id} has already ended ({status})")
    } else if let Some(a) = attempt.filter(|a| *a != job.attempt) {
        format!(
            "job {id} is no longer held by claim {a}: it is {status} as claim {} (another \
             runner took it over)",
            job.attempt
        )
    } else {
        format!("job {id} is {status}, not running")
    })
}

/// How a job ended.
#[derive(Debug, Clone, PartialEq)]
pub enum JobOutcome {
    Succeeded(Value),
    Failed(String),
    Canceled,
}

/// Which plans, datasets or jobs to list; all set fields must match. Newest first.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ListFilter {
    pub robot_id: Option<RobotId>,
    /// Jobs only.
    pub kind: Option<String>,
    /// Jobs only.
    pub status: Option<JobStatus>,
    /// At most this many (default and cap [`MAX_LIST`]).
    pub limit: Option<u32>,
}

/// The most rows one list call returns.
pub const MAX_LIST: u32 = 1000;

impl ListFilter {
    pub fn robot(robot_id: &RobotId) -> Self {
        Self {
            robot_id: Some(robot_id.clone()),
            ..Self::default()
        }
    }

    pub(crate) fn effective_limit(&self) -> u32 {
        self.limit.unwrap_or(MAX_LIST).min(MAX_LIST)
    }
}

/// Everything the service keeps. All methods are blocking; see the module documentation.
pub trait Store: Send + Sync {
    /// Checks that the database answers.
    fn ping(&self) -> StoreResult<()>;
    /// Checks that the database takes a write: commits a one-row update (in place, so it
    /// cannot tell whether a larger write would fit; the service also remembers recent write
    /// failures, see [`crate::service`]). Does not wait behind a write in progress in this
    /// process: it then returns `Ok` and leaves the verdict to that write.
    fn probe_write(&self) -> StoreResult<()>;

    /// A small persistent key-value setting (e.g. which defaults were seeded).
    fn get_meta(&self, key: &str) -> StoreResult<Option<String>>;
    fn set_meta(&self, key: &str, value: &str) -> StoreResult<()>;

    // Robots.
    /// Stores a new robot; `Conflict` if the id is taken.
    fn create_robot(&self, id: &RobotId, spec: &RobotSpec) -> StoreResult<RobotRecord>;
    fn get_robot(&self, id: &RobotId) -> StoreResult<Option<RobotRecord>>;
    /// All robots, by id.
    fn list_robots(&self) -> StoreResult<Vec<RobotRecord>>;
    fn robot_exists(&self, id: &RobotId) -> StoreResult<bool>;
    /// Replaces a robot's document, keeping its models, plans and datasets; `NotFound` if absent.
    fn replace_robot(&self, id: &RobotId, spec: &RobotSpec) -> StoreResult<RobotRecord>;
    /// Deletes a robot with its models, plans, datasets and jobs; false if it did not exist.
    fn delete_robot(&self, id: &RobotId) -> StoreResult<bool>;

    // Models.
    /// Stores a model as the robot's next version; `NotFound` if the robot does not exist.
    fn insert_model(&self, model: &NewModel) -> StoreResult<ModelInfo>;
    fn get_model(&self, robot_id: &RobotId, version: i64) -> StoreResult<Option<ModelRecord>>;
    /// One model without its document.
    fn get_model_info(&self, robot_id: &RobotId, version: i64) -> StoreResult<Option<ModelInfo>>;
    /// The robot's models without their documents, newest version first.
    fn list_models(&self, robot_id: &RobotId) -> StoreResult<Vec<ModelInfo>>;
    fn active_model(&self, robot_id: &RobotId) -> StoreResult<Option<ModelRecord>>;
    /// Makes one version the active one (and no other); `NotFound` if there is no such model.
    fn set_active_model(&self, robot_id: &RobotId, version: i64) -> StoreResult<ModelInfo>;
    fn delete_model(&self, robot_id: &RobotId, version: i64) -> StoreResult<bool>;

    // Plans.
    fn insert_plan(&self, plan: &NewPlan) -> StoreResult<PlanRecord>;
    fn get_plan(&self, id: &str) -> StoreResult<Option<PlanRecord>>;
    fn list_plans(&self, filter: &ListFilter) -> StoreResult<Vec<PlanRecord>>;
    /// Like [`list_plans`](Self::list_plans), but each plan document without its bulky
    /// `samples` member (for listings).
    fn list_plan_summaries(&self, filter: &ListFilter) -> StoreResult<Vec<PlanRecord>>;
    fn delete_plan(&self, id: &str) -> StoreResult<bool>;

    // Cycles: stored like plans (the document in `plan`), listed without samples.
    fn insert_cycle(&self, cycle: &NewPlan) -> StoreResult<PlanRecord>;
    fn get_cycle(&self, id: &str) -> StoreResult<Option<PlanRecord>>;
    fn list_cycle_summaries(&self, filter: &ListFilter) -> StoreResult<Vec<PlanRecord>>;
    fn delete_cycle(&self, id: &str) -> StoreResult<bool>;

    // Datasets.
    fn insert_dataset(&self, dataset: &NewDataset) -> StoreResult<DatasetInfo>;
    fn get_dataset(&self, id: &str) -> StoreResult<Option<DatasetRecord>>;
    /// Datasets without their content.
    fn list_datasets(&self, filter: &ListFilter) -> StoreResult<Vec<DatasetInfo>>;
    fn delete_dataset(&self, id: &str) -> StoreResult<bool>;

    // Jobs.
    /// Enqueues a job (status `queued`); `NotFound` if the robot does not exist.
    fn insert_job(&self, job: &NewJob) -> StoreResult<JobRecord>;
    /// Enqueues a job unless `limit` jobs of its kind are already queued (`Ok(None)`: the queue
    /// is full, nothing was written). The count and the insert are one atomic step for every
    /// process on the database, so replicas sharing a queue never push it past `limit`
    /// together; `NotFound` if the robot does not exist.
    fn insert_job_within(&self, job: &NewJob, limit: usize) -> StoreResult<Option<JobRecord>>;
    fn get_job(&self, id: &str) -> StoreResult<Option<JobRecord>>;
    fn list_jobs(&self, filter: &ListFilter) -> StoreResult<Vec<JobRecord>>;
    /// Atomically takes the oldest queued job of one of `kinds` (any kind when empty), marks
    /// it running, counts the claim in its `attempt` and gives it `lease`.
    fn claim_next_job(&self, kinds: &[&str], lease: &Lease<'_>) -> StoreResult<Option<JobRecord>>;
    /// Extends the lease of a job running under claim `attempt` (the runner's heartbeat) and
    /// returns its row (a cancel recorded meanwhile shows in it); `Conflict` if the job is no
    /// longer running under that claim (ended, or held by another claim), `NotFound` if it is gone.
    fn renew_job_lease(&self, id: &str, attempt: i64, lease: &Lease<'_>) -> StoreResult<JobRecord>;
    /// Records the progress of a job running under claim `attempt`; `Conflict` otherwise.
    fn update_job_progress(
        &self,
        id: &str,
        attempt: i64,
        progress: &Value,
    ) -> StoreResult<JobRecord>;
    /// Ends a queued or running job, or with `attempt`, a job running under that claim only;
    /// `Conflict` if it has already ended or another claim holds it.
    fn finish_job(
        &self,
        id: &str,
        attempt: Option<i64>,
        outcome: &JobOutcome,
    ) -> StoreResult<JobRecord>;
    /// Stores a trained model as its robot's next version (active if `model.activate`) and ends
    /// the job that trained it `succeeded` with `result(&stored)` as its result, in one
    /// transaction: both happen or neither, so a crash or a failed write can never leave a
    /// stored model behind a job that would run again. With `attempt`, only while the job runs
    /// under that claim: a runner that lost its lease stores nothing. `Conflict` (nothing
    /// stored) if the job has already ended, another claim holds it or it belongs to another
    /// robot; `NotFound` if the job or robot is gone.
    fn finish_job_with_model(
        &self,
        job_id: &str,
        attempt: Option<i64>,
        model: &NewModel,
        result: &dyn Fn(&ModelInfo) -> Value,
    ) -> StoreResult<(ModelInfo, JobRecord)>;
    /// Takes over a job whose runner is gone: if it is still running under claim `attempt` and
    /// its lease has expired by this store's clock, puts it back in the queue (`outcome`
    /// `None`, as [`requeue_job`](Self::requeue_job)) or ends it with `outcome`, in one
    /// conditional write. `None` if it is not so any more (the lease was renewed, another
    /// runner took it over first, it ended or is gone).
    fn take_over_job(
        &self,
        id: &str,
        attempt: i64,
        outcome: Option<&JobOutcome>,
    ) -> StoreResult<Option<JobRecord>>;
    /// Whether this process is the database's only user (SQLite: one process per file), so
    /// that jobs found running at start were left by a dead process whatever their lease
    /// says. PostgreSQL, shared by replicas, answers false: only expired leases are taken over.
    fn exclusive(&self) -> bool {
        true
    }
    /// Cancels a queued job at once, or flags a running one for its runner to stop; an ended
    /// job is returned unchanged.
    fn request_job_cancel(&self, id: &str) -> StoreResult<JobRecord>;
    /// Marks jobs left `running` by a previous process as failed; returns how many. Call at start.
    fn fail_interrupted_jobs(&self, reason: &str) -> StoreResult<usize>;
    fn delete_job(&self, id: &str) -> StoreResult<bool>;
    /// Runs `f` while no other process on the same database runs its own `f` here: start-up
    /// steps such as seeding, which two replicas starting at once must not both do. PostgreSQL
    /// holds an advisory lock meanwhile (on a connection of its own, so `f` may use the store);
    /// SQLite, one process per file, runs `f` at once.
    fn with_startup_lock(&self, f: &mut dyn FnMut() -> StoreResult<()>) -> StoreResult<()> {
        f()
    }
    /// Puts a running job back in the queue (status `queued`, start time, progress and lease
    /// cleared, enqueue time kept so it is taken first again); `Conflict` unless it is running
    /// (under claim `attempt`, if given). For jobs stopped by a shutdown or left running by a
    /// previous process.
    fn requeue_job(&self, id: &str, attempt: Option<i64>) -> StoreResult<JobRecord>;
}
