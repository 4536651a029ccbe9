//! Background jobs: identifiers trained on stored datasets, off the async runtime.
//!
//! The paper's workflow as a service: a line controller uploads logged samples, the service
//! trains an identifier (IWOA-RBF by default) in the background, and plans use the new model
//! once it is ready. A training job is a row of the store's `jobs` table (kind [`TRAIN`]) whose
//! settings are a [`TrainSettings`]; the [`JobRunner`] executes them.
//!
//! # Life of a job
//!
//! `queued -> running -> succeeded | failed | canceled` (meilisearch's task statuses). A queued
//! job can be canceled at once; a running one gets its cancel flag raised, which
//! [`pipeline::train`] checks after every optimiser iteration, so it ends `canceled` within
//! one iteration. A cancel recorded in the store by another process (a replica on the same
//! PostgreSQL database) is seen at the job's next progress write or lease renewal, both of
//! which return the stored row: it ends within one iteration plus the shorter of
//! `persist_interval` and one heartbeat. A succeeded job's model is inserted as the robot's next model version and,
//! unless its settings say `activate: false`, made the active one, in the same transaction
//! that marks the job succeeded ([`Store::finish_job_with_model`]): a crash or a failed write
//! never leaves a stored model behind a job that is queued again and trains a duplicate;
//! older versions stay. A job whose training fails or panics ends `failed` with the reason
//! (the panic is caught; the worker carries on).
//!
//! # Where the work runs
//!
//! `workers` plain `std::thread`s take jobs from the store (oldest first) and run each inside
//! [`rayon::ThreadPool::install`] on a dedicated rayon pool of `workers + idle_threads`
//! threads: the optimisers evaluate their population with rayon, and without their own pool
//! they would take every core of the process's global pool from the requests. The
//! `idle_threads` run at the lowest scheduling priority (Linux: `SCHED_IDLE`), so they train
//! on cores nothing else wants and give way to requests the moment one runs (a contended
//! core gives them next to nothing); `workers` cores train at normal priority whatever else
//! is running (with `idle_threads = 0`, exactly that many and no more), and nothing
//! CPU-heavy ever runs on a tokio worker thread. With `workers = 0` no thread is started and
//! jobs run only when [`JobRunner::run_pending`] is called (deterministic tests, one-shot
//! tools).
//!
//! # Bounded queue
//!
//! [`JobRunner::enqueue_train`] refuses a job while `max_queued` jobs are already queued
//! ([`EnqueueError::QueueFull`], with a retry delay estimated from the running jobs' ETA), so
//! the backlog never grows without bound. The limit is the database's, not one runner's: the
//! store counts the queued jobs and inserts the new one in one atomic step
//! ([`Store::insert_job_within`]), so replicas enqueueing at once cannot push the shared queue
//! past `max_queued` together.
//!
//! # Progress
//!
//! Every optimiser iteration updates the job's in-memory [`JobProgress`] and best-error history
//! and is broadcast to subscribers ([`JobRunner::subscribe`], the server-sent events of the
//! API). The store gets the progress at most every `persist_interval` (0.5 s by default) and
//! once more at the end, so a fast optimiser does not turn into a stream of database writes;
//! readers ([`JobRunner::get`]) see the fresher in-memory state while the job runs here.
//!
//! # Restarts, replicas and leases
//!
//! The store is the queue: queued jobs survive a restart and are taken in their original
//! order, by whichever runner on the database has a free worker (PostgreSQL: `FOR UPDATE
//! SKIP LOCKED`). A claim counts in the job's `attempt`, which is the claim's fencing token,
//! and gives the runner a lease of [`RunnerConfig::lease`] (30 s by default) that a heartbeat
//! thread renews every third of it. Every write a runner makes for a job it runs (progress,
//! the end, the model with the end) carries the token and is refused once the job runs under
//! another claim, so a runner that lost its job stores nothing, not even a model.
//!
//! The restart rule: a job found running without its runner is put back in the queue (to
//! train again from the start, with the same seed), or marked failed when its settings say
//! `"on_restart": "fail"`, or canceled when a cancel had been requested. It applies
//! - at start on an exclusive store (SQLite, one process per file): to every running job;
//! - on a shared store (PostgreSQL), at start and then every second: to running jobs whose
//!   lease has expired (their replica was killed, or could not reach the database for a whole
//!   lease), each in one conditional write, so two replicas never both take a job over, and a
//!   lease renewed at the last moment keeps its job. A job is taken over within its lease plus
//!   about a second. The runner that lost it learns so at its next renewal or progress write
//!   and stops within one iteration.
//!
//! On shutdown ([`JobRunner::shutdown`], or dropping the runner) running jobs are stopped
//! within one iteration and handled by the same rule at once.
//!
//! # Following a job from any replica
//!
//! Subscribers of a job this runner executes get every iteration's progress. Those of a job
//! queued here, or running on another replica, are followed from the store by the same
//! background thread: `Started` when a runner takes it, `Progress` when its stored progress
//! changes (every `persist_interval` at most) and `Finished` at the end.
//!
//! All transitions of a job (claim, cancel, finish, enqueue) happen under one lock together
//! with the store call that records them, so a cancel can never be lost between a claim and
//! the start of training, and a subscriber never misses the terminal event.
//!
//! # Metrics
//!
//! `jouleplan_jobs_queued` and `jouleplan_jobs_running` (gauges: queue depth and jobs in
//! progress), `jouleplan_jobs_total{kind,outcome}` (counter; outcome `succeeded`, `failed`,
//! `canceled`, `interrupted`, `lost`: taken over by another runner),
//! `jouleplan_jobs_taken_over_total{kind}` (counter: jobs this runner took over from a runner
//! whose lease expired), `jouleplan_jobs_rejected_total{kind,reason}` (counter: enqueue
//! refused, reason `queue_full`) and `jouleplan_job_duration_seconds{kind,outcome}` (histogram:
//! run time from claim to end).

#[cfg(test)]
mod tests;

use std::collections::HashMap;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::sync::broadcast;
use utoipa::ToSchema;

use crate::dataset::{self, Dataset, DatasetError};
use crate::identify::IdentifyError;
use crate::identify::model::ModelDocument;
use crate::identify::pipeline::{self, TrainingRequest};
use crate::identify::train::TrainingProgress;
use crate::robot::Robot;
use crate::store::time::now_ms;
use crate::store::{
    DatasetFormat, DatasetInfo, DatasetRecord, JobOutcome, JobRecord, JobStatus, Lease, ListFilter,
    MAX_LIST, ModelInfo, NewDataset, NewJob, NewModel, RobotId, Store, StoreError, StoreResult,
    new_id,
};

/// The job kind of identifier training.
pub const TRAIN: &str = "train";

/// The default of [`RunnerConfig::max_queued`].
pub const DEFAULT_MAX_QUEUED: usize = 16;

/// The default of [`RunnerConfig::persist_interval`].
pub const DEFAULT_PERSIST_INTERVAL: Duration = Duration::from_millis(500);

/// The default of [`RunnerConfig::lease`].
pub const DEFAULT_LEASE: Duration = Duration::from_secs(30);
// A job claimed by a build from before leases expires after the default lease (store docs).
const _: () = assert!(DEFAULT_LEASE.as_millis() == crate::store::LEGACY_LEASE_MS as u128);

/// The shortest lease a runner takes: its heartbeat renews it every third.
pub const MIN_LEASE: Duration = Duration::from_secs(1);

/// How often the runner looks for running jobs whose lease expired (their runner is gone), at
/// most: so a job is taken over within its lease plus this (plus one poll).
const TAKEOVER_SCAN: Duration = Duration::from_secs(1);

/// The error of a job that was running when its process stopped, with `on_restart: fail`.
pub const INTERRUPTED: &str =
    "interrupted: the service stopped while the job ran (its settings say on_restart: fail)";

/// How long an idle worker sleeps before looking at the store again (jobs are normally handed
/// over at once; this only picks up rows another tool inserted).
const POLL: Duration = Duration::from_secs(1);

/// Buffered events per subscriber; a slower subscriber skips progress events, never the end.
const EVENT_BUFFER: usize = 256;

/// Settings of a [`JobRunner`].
#[derive(Debug, Clone, PartialEq)]
pub struct RunnerConfig {
    /// Jobs trained at once, and the threads of the training rayon pool; 0 starts no thread
    /// (jobs run in [`JobRunner::run_pending`] only).
    pub workers: usize,
    /// Further threads of the training pool at the lowest scheduling priority: they help the
    /// running jobs while the machine is otherwise idle and give way to everything else (see
    /// the module documentation). 0: none.
    pub idle_threads: usize,
    /// Queued jobs beyond which [`JobRunner::enqueue_train`] refuses new ones (at least 1).
    pub max_queued: usize,
    /// Shortest time between two progress writes of one job to the store; also how often
    /// event streams of jobs running elsewhere (another replica) are brought up to date.
    pub persist_interval: Duration,
    /// How long a claimed job is this runner's without a renewal (at least [`MIN_LEASE`]).
    /// A heartbeat renews the leases of the running jobs every third of it; a job whose lease
    /// ran out (its runner was killed, or lost the database for that long) is taken over by
    /// whichever runner sees it first, by the restart rule (see the module documentation).
    pub lease: Duration,
}

impl Default for RunnerConfig {
    fn default() -> Self {
        Self {
            workers: 1,
            idle_threads: 0,
            max_queued: DEFAULT_MAX_QUEUED,
            persist_interval: DEFAULT_PERSIST_INTERVAL,
            lease: DEFAULT_LEASE,
        }
    }
}

impl RunnerConfig {
    /// How often the heartbeat renews the leases: a third of the lease.
    pub fn heartbeat(&self) -> Duration {
        self.lease / 3
    }
}

/// What trains a model: [`PipelineTrainer`] in the service; tests substitute their own.
pub trait Trainer: Send + Sync {
    /// Trains on `dataset` of `robot`; must check `cancel` regularly (see [`pipeline::train`]).
    fn train(
        &self,
        robot: &Robot,
        dataset: &Dataset,
        request: &TrainingRequest,
        observer: &mut dyn FnMut(&TrainingProgress),
        cancel: &AtomicBool,
    ) -> Result<ModelDocument, IdentifyError>;
}

/// [`pipeline::train`].
#[derive(Debug, Clone, Copy, Default)]
pub struct PipelineTrainer;

impl Trainer for PipelineTrainer {
    fn train(
        &self,
        robot: &Robot,
        dataset: &Dataset,
        request: &TrainingRequest,
        observer: &mut dyn FnMut(&TrainingProgress),
        cancel: &AtomicBool,
    ) -> Result<ModelDocument, IdentifyError> {
        pipeline::train(robot, dataset, request, observer, Some(cancel))
    }
}

/// What to do with a job found `running` when the service starts (its process stopped).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum OnRestart {
    /// Put it back in the queue (training starts over with the same seed).
    #[default]
    Requeue,
    /// Mark it failed ([`INTERRUPTED`]).
    Fail,
}

/// The settings of a [`TRAIN`] job, as stored in the job's row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSettings {
    /// The dataset to train on (of the job's robot).
    pub dataset_id: String,
    /// Method, preset, seed and overrides.
    #[serde(default)]
    pub training: TrainingRequest,
    /// Make the new model the robot's active one.
    #[serde(default = "yes")]
    pub activate: bool,
    #[serde(default)]
    pub on_restart: OnRestart,
}

fn yes() -> bool {
    true
}

impl TrainSettings {
    /// The settings as stored: the training request without its unset (null) members.
    pub fn to_json(&self) -> Value {
        let mut value = serde_json::to_value(self).unwrap_or(Value::Null);
        if let Some(Value::Object(training)) = value.get_mut("training") {
            training.retain(|_, v| !v.is_null());
        }
        value
    }
}

/// Checks that a training request resolves to valid settings for its method, naming the
/// offending setting.
pub fn validate_request(request: &TrainingRequest) -> Result<(), IdentifyError> {
    use crate::identify::model::Method;
    match request.method() {
        Method::IwoaRbf | Method::WoaRbf | Method::GreyBox => request.rbf_settings().map(drop),
        Method::Bp => request.mlp_settings().map(drop),
        Method::Physical => Ok(()),
    }
}

/// A running job's latest progress report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobProgress {
    /// Optimiser iterations (BP: epochs) completed; 0 after the initial population.
    pub iteration: usize,
    /// The iteration budget.
    pub total: usize,
    /// Best fitness so far as an RMSE, N*m (`None` while no candidate was finite).
    pub best_error: Option<f64>,
    /// Objective evaluations so far (the final refinement's fits included).
    pub evaluations: u64,
    /// Seconds since training started.
    pub elapsed_s: f64,
    /// `search` (the optimiser's iterations, or BP's epochs) or `refinement` (the hybrid RBF
    /// encoding's final full-size fits, after the last iteration).
    #[serde(default)]
    pub stage: TrainingStage,
    /// Estimated seconds left (`None` before the first iteration): during the search, to the
    /// end of its iteration budget (the hybrid encoding's refinement follows); during the
    /// refinement, to its fit budget (an upper bound: it may stop earlier); 0 once the job has
    /// succeeded. Never beyond the time budget.
    pub eta_s: Option<f64>,
}

/// Which stage of training a progress report is from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TrainingStage {
    #[default]
    Search,
    Refinement,
}

impl JobProgress {
    fn of(p: &TrainingProgress, time_budget_s: Option<f64>) -> Self {
        let mut eta = match p.refinement {
            Some(r) if r.fits > 0 => {
                Some(r.elapsed_s / r.fits as f64 * r.max_fits.saturating_sub(r.fits) as f64)
            }
            Some(_) => None,
            None => (p.iteration > 0).then(|| {
                let per_iteration = p.elapsed_s / p.iteration as f64;
                per_iteration * p.total.saturating_sub(p.iteration) as f64
            }),
        };
        if let (Some(e), Some(budget)) = (eta, time_budget_s.filter(|b| *b > 0.0)) {
            eta = Some(e.min((budget - p.elapsed_s).max(0.0)));
        }
        Self {
            iteration: p.iteration,
            total: p.total,
            best_error: Some(p.best_error).filter(|e| e.is_finite()),
            evaluations: p.evaluations,
            elapsed_s: p.elapsed_s,
            stage: match p.refinement {
                Some(_) => TrainingStage::Refinement,
                None => TrainingStage::Search,
            },
            eta_s: eta,
        }
    }
}

/// The `progress` column of a job: the latest report and the best error per iteration.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ProgressRecord {
    pub latest: Option<JobProgress>,
    /// Best error after the initial population and after each iteration (the last entry
    /// includes the final refinement of RBF training).
    pub history: Vec<Option<f64>>,
}

/// What a succeeded [`TRAIN`] job produced (its `result` column).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrainResult {
    /// The stored model's version.
    pub model_version: i64,
    /// `iwoa-rbf`, `woa-rbf`, `bp` or `physical`.
    pub method: String,
    /// Whether the model was made the robot's active one.
    pub activated: bool,
    /// The model's metrics (the paper's Table 2 row: errors on the train, validation and test
    /// parts of the split, training time).
    #[schema(value_type = Object)]
    pub metrics: Value,
    /// Iterations (or epochs) run.
    pub iterations: usize,
    /// Why training stopped (`max_iterations`, `patience`, `time_budget`, `solved`, ...).
    pub termination: String,
}

/// A job with its freshest progress: the store's record, with the in-memory progress of a job
/// running here.
#[derive(Debug, Clone, PartialEq)]
pub struct JobSnapshot {
    pub record: JobRecord,
    pub progress: Option<JobProgress>,
    pub history: Vec<Option<f64>>,
}

/// What subscribers of a job receive.
#[derive(Debug, Clone, PartialEq)]
pub enum JobEvent {
    /// A worker took the job.
    Started(JobRecord),
    /// An iteration ended.
    Progress(JobProgress),
    /// The job ended (the last event).
    Finished(JobRecord),
}

/// A job's state now and the events that follow (`None` when it has already ended). The event
/// channel closes after [`JobEvent::Finished`], or without it when the runner shuts down.
#[derive(Debug)]
pub struct Subscription {
    pub snapshot: JobSnapshot,
    pub events: Option<broadcast::Receiver<JobEvent>>,
}

/// Where the data of a new job comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum DatasetSource {
    /// Stored together with the job (an upload), or not at all if the job is refused.
    New(NewDataset),
    /// A stored dataset of the job's robot.
    Stored(String),
}

/// A job that [`JobRunner::enqueue_train`] accepted.
#[derive(Debug, Clone, PartialEq)]
pub struct Enqueued {
    /// The dataset stored with it ([`DatasetSource::New`]).
    pub dataset: Option<DatasetInfo>,
    pub job: JobRecord,
}

/// Why a job was not enqueued.
#[derive(Debug, thiserror::Error)]
pub enum EnqueueError {
    #[error(transparent)]
    Store(#[from] StoreError),
    /// `limit` jobs are queued already.
    #[error("{limit} jobs are queued, the most this service accepts: retry later")]
    QueueFull { limit: usize, retry_after: Duration },
    /// The runner is stopping.
    #[error("the job runner is shutting down")]
    ShuttingDown,
}

/// What [`JobRunner`] did at start with the jobs a previous process left running.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Recovery {
    pub requeued: usize,
    pub failed: usize,
    pub canceled: usize,
}

/// A job this process knows while it is queued or running: one it queued, executes, or has
/// subscribers for (which may run on another replica).
struct Live {
    status: JobStatus,
    /// The claim this runner executes the job under; `None` if it runs elsewhere or waits.
    attempt: Option<i64>,
    cancel: Arc<AtomicBool>,
    /// A client asked to cancel (as opposed to a shutdown stopping the job).
    user_cancel: bool,
    /// Another runner took the job over (this one's lease ran out): stop, and write nothing.
    lost: bool,
    progress: Option<JobProgress>,
    history: Vec<Option<f64>>,
    /// For a job running elsewhere: the stored progress last forwarded to subscribers.
    forwarded: Option<Value>,
    events: broadcast::Sender<JobEvent>,
}

impl Live {
    fn new(status: JobStatus) -> Self {
        Self {
            status,
            attempt: None,
            cancel: Arc::new(AtomicBool::new(false)),
            user_cancel: false,
            lost: false,
            progress: None,
            history: Vec::new(),
            forwarded: None,
            events: broadcast::channel(EVENT_BUFFER).0,
        }
    }

    /// Stops the job: another runner holds it now.
    fn lose(&mut self) {
        self.lost = true;
        self.cancel.store(true, Ordering::SeqCst);
    }
}

#[derive(Default)]
struct Shared {
    live: HashMap<String, Live>,
    /// Jobs being executed.
    busy: usize,
    /// Jobs claimed so far, so [`JobRunner::wait_idle`] can tell that none was taken while
    /// it counted the queue without the lock.
    claims: u64,
}

struct Inner {
    store: Arc<dyn Store>,
    config: RunnerConfig,
    /// This runner's name in the leases it takes (host, process id and a random part).
    owner: String,
    /// Signalled when the runner stops (wakes the watcher).
    tick: Condvar,
    trainer: Arc<dyn Trainer>,
    shared: Mutex<Shared>,
    /// Signalled when a job is queued or the runner stops.
    work: Condvar,
    /// Signalled when a job ends.
    idle: Condvar,
    shutdown: AtomicBool,
    pool: OnceLock<Result<rayon::ThreadPool, String>>,
    /// Runs in [`JobRunner::wait_idle`] just before it counts the queue without the lock, so
    /// a test can let a worker claim a job in that window.
    #[cfg(test)]
    before_idle_count: Mutex<Option<Box<dyn FnMut() + Send>>>,
}

/// A claimed job on its way through a worker.
struct Claimed {
    record: JobRecord,
    cancel: Arc<AtomicBool>,
}

impl Claimed {
    /// The claim's fencing token.
    fn attempt(&self) -> i64 {
        self.record.attempt
    }
}

/// A trained model ready to be stored, with what the job's result says about it.
struct Trained {
    model: NewModel,
    iterations: usize,
    termination: String,
}

impl Trained {
    fn result(&self, stored: &ModelInfo) -> TrainResult {
        TrainResult {
            model_version: stored.version,
            method: self.model.method.clone(),
            activated: self.model.activate,
            metrics: self.model.metrics.clone(),
            iterations: self.iterations,
            termination: self.termination.clone(),
        }
    }
}

/// How an execution ended.
enum Outcome {
    /// Trained; the model is stored together with the job's end ([`Inner::finish`]).
    Succeeded(Box<Trained>),
    Failed(String),
    Canceled,
    /// Stopped by a shutdown.
    Interrupted(OnRestart),
    /// Another runner took the job over after this one's lease ran out; nothing is written.
    Lost,
}

/// The training-job runner; see the module documentation.
pub struct JobRunner {
    inner: Arc<Inner>,
    threads: Mutex<Vec<JoinHandle<()>>>,
}

impl std::fmt::Debug for JobRunner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("JobRunner")
            .field("config", &self.inner.config)
            .finish_non_exhaustive()
    }
}

impl JobRunner {
    /// Recovers the jobs of a previous process and starts the workers, training with
    /// [`pipeline::train`].
    pub fn start(store: Arc<dyn Store>, config: RunnerConfig) -> Self {
        Self::with_trainer(store, config, Arc::new(PipelineTrainer))
    }

    /// [`start`](Self::start) with another trainer.
    pub fn with_trainer(
        store: Arc<dyn Store>,
        config: RunnerConfig,
        trainer: Arc<dyn Trainer>,
    ) -> Self {
        describe_metrics();
        let inner = Arc::new(Inner {
            store,
            config: RunnerConfig {
                max_queued: config.max_queued.max(1),
                lease: config.lease.max(MIN_LEASE),
                ..config
            },
            owner: runner_name(),
            tick: Condvar::new(),
            trainer,
            shared: Mutex::new(Shared::default()),
            work: Condvar::new(),
            idle: Condvar::new(),
            shutdown: AtomicBool::new(false),
            pool: OnceLock::new(),
            #[cfg(test)]
            before_idle_count: Mutex::new(None),
        });
        match inner.recover() {
            Ok(r) if r != Recovery::default() => tracing::warn!(
                requeued = r.requeued,
                failed = r.failed,
                canceled = r.canceled,
                "recovered training jobs a previous run left running"
            ),
            Ok(_) => {}
            Err(e) => tracing::error!(error = %e, "cannot recover the jobs of a previous run"),
        }
        inner.refresh_gauges();
        let mut threads = Vec::new();
        let watcher = inner.clone();
        match std::thread::Builder::new()
            .name("jouleplan-job-watch".to_owned())
            .spawn(move || watcher.watch_loop())
        {
            Ok(handle) => threads.push(handle),
            Err(e) => tracing::error!(error = %e, "cannot start the job watcher"),
        }
        for i in 0..inner.config.workers {
            let worker = inner.clone();
            match std::thread::Builder::new()
                .name(format!("jouleplan-job-{i}"))
                .spawn(move || worker.work_loop())
            {
                Ok(handle) => threads.push(handle),
                Err(e) => tracing::error!(error = %e, "cannot start a job worker"),
            }
        }
        Self {
            inner,
            threads: Mutex::new(threads),
        }
    }

    pub fn config(&self) -> &RunnerConfig {
        &self.inner.config
    }

    /// This runner's name, as the leases of the jobs it runs show it.
    pub fn owner(&self) -> &str {
        &self.inner.owner
    }

    /// Takes over the running jobs whose lease has expired (their runner is gone), by the
    /// restart rule; the watcher does this every second. Returns what became of them.
    pub fn take_over_expired(&self) -> StoreResult<Recovery> {
        self.inner.take_over_expired()
    }

    /// Queues a training job on `dataset` (storing it first if it is new), unless the queue is
    /// full; nothing is stored when the job is refused.
    pub fn enqueue_train(
        &self,
        robot_id: &RobotId,
        dataset: DatasetSource,
        training: TrainingRequest,
        activate: bool,
        on_restart: OnRestart,
    ) -> Result<Enqueued, EnqueueError> {
        self.inner
            .enqueue(robot_id, dataset, training, activate, on_restart)
    }

    /// A job with its freshest progress.
    pub fn get(&self, id: &str) -> StoreResult<Option<JobSnapshot>> {
        let Some(record) = self.inner.store.get_job(id)? else {
            return Ok(None);
        };
        let shared = self.inner.lock();
        Ok(Some(snapshot(record, shared.live.get(id))))
    }

    /// Jobs matching `filter`, newest first, with their freshest progress.
    pub fn list(&self, filter: &ListFilter) -> StoreResult<Vec<JobSnapshot>> {
        let records = self.inner.store.list_jobs(filter)?;
        let shared = self.inner.lock();
        Ok(records
            .into_iter()
            .map(|r| {
                let live = shared.live.get(&r.id);
                snapshot(r, live)
            })
            .collect())
    }

    /// Cancels a queued job at once, or asks a running one to stop (it ends `canceled` within
    /// one iteration). `Conflict` if the job has already ended.
    pub fn cancel(&self, id: &str) -> StoreResult<JobRecord> {
        self.inner.cancel(id)
    }

    /// The job's state and, unless it has ended, its events from now on.
    pub fn subscribe(&self, id: &str) -> StoreResult<Option<Subscription>> {
        let mut shared = self.inner.lock();
        let Some(record) = self.inner.store.get_job(id)? else {
            return Ok(None);
        };
        if record.status.is_terminal() {
            return Ok(Some(Subscription {
                snapshot: snapshot(record, None),
                events: None,
            }));
        }
        let live = shared
            .live
            .entry(record.id.clone())
            .or_insert_with(|| Live::new(record.status));
        let events = Some(live.events.subscribe());
        let live = shared.live.get(id);
        Ok(Some(Subscription {
            snapshot: snapshot(record, live),
            events,
        }))
    }

    /// Deletes a dataset of `robot_id` unless a queued or running job needs it (`Conflict`
    /// naming the job); false if there is no such dataset.
    pub fn delete_dataset(&self, robot_id: &RobotId, dataset_id: &str) -> StoreResult<bool> {
        let _shared = self.inner.lock();
        let store = &self.inner.store;
        if !self.inner.owns_dataset(robot_id, dataset_id)? {
            return Ok(false);
        }
        for status in [JobStatus::Running, JobStatus::Queued] {
            let jobs = store.list_jobs(&ListFilter {
                robot_id: Some(robot_id.clone()),
                kind: Some(TRAIN.to_owned()),
                status: Some(status),
                limit: None,
            })?;
            if let Some(job) = jobs
                .iter()
                .find(|j| j.settings.get("dataset_id").and_then(Value::as_str) == Some(dataset_id))
            {
                return Err(StoreError::Conflict(format!(
                    "dataset {dataset_id} is used by job {} ({}): cancel the job first",
                    job.id,
                    status.as_str()
                )));
            }
        }
        store.delete_dataset(dataset_id)
    }

    /// Runs queued jobs on the calling thread until none is left; returns how many ran. The
    /// way to drive a runner with `workers = 0`.
    pub fn run_pending(&self) -> usize {
        let mut ran = 0;
        loop {
            let claimed = {
                let mut shared = self.inner.lock();
                if self.inner.shutdown.load(Ordering::SeqCst) {
                    break;
                }
                match self.inner.claim(&mut shared) {
                    Ok(Some(claimed)) => claimed,
                    Ok(None) => break,
                    Err(e) => {
                        tracing::error!(error = %e, "cannot take a job from the store");
                        break;
                    }
                }
            };
            self.inner.refresh_gauges();
            self.inner.execute(claimed);
            ran += 1;
        }
        ran
    }

    /// Waits until no job is queued or running (in this runner and in the store), at most
    /// `timeout`; true if idle. With `workers = 0` nothing runs by itself: see
    /// [`run_pending`](Self::run_pending).
    pub fn wait_idle(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        let mut shared = self.inner.lock();
        loop {
            if shared.busy == 0 {
                drop(shared);
                self.inner.follow_elsewhere();
                shared = self.inner.lock();
            }
            if shared.busy == 0 && shared.live.is_empty() {
                let claims = shared.claims;
                drop(shared);
                #[cfg(test)]
                if let Some(hook) = self
                    .inner
                    .before_idle_count
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .as_mut()
                {
                    hook();
                }
                let queued = self.inner.queued_count();
                shared = self.inner.lock();
                // Idle only if no worker took a job while the queue was counted: it may have
                // taken the last queued one, and even finished another, meanwhile.
                let untouched =
                    shared.claims == claims && shared.busy == 0 && shared.live.is_empty();
                match queued {
                    Ok(0) if untouched => return true,
                    Ok(_) => {}
                    Err(e) => tracing::warn!(error = %e, "cannot count the queued jobs"),
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            let wait = (deadline - now).min(Duration::from_millis(50));
            shared = self
                .inner
                .idle
                .wait_timeout(shared, wait)
                .map(|(guard, _)| guard)
                .unwrap_or_else(|e| e.into_inner().0);
        }
    }

    /// Stops taking jobs and tells the running ones to stop (within one iteration; they go
    /// back to the queue, or fail if their settings say `on_restart: fail`), without waiting.
    /// Event streams of queued jobs close now, those of running jobs when they have stopped,
    /// so a server's graceful shutdown is not held up by clients following a job.
    pub fn begin_shutdown(&self) {
        self.inner.begin_shutdown();
    }

    /// [`begin_shutdown`](Self::begin_shutdown), then waits up to `timeout` for the workers to
    /// end; true if they did.
    pub fn shutdown(&self, timeout: Duration) -> bool {
        self.inner.begin_shutdown();
        let deadline = Instant::now() + timeout;
        let handles = std::mem::take(&mut *self.threads.lock().unwrap_or_else(|e| e.into_inner()));
        let mut all = true;
        for handle in handles {
            while !handle.is_finished() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(10));
            }
            if handle.is_finished() {
                let _ = handle.join();
            } else {
                all = false;
            }
        }
        all
    }
}

impl Drop for JobRunner {
    fn drop(&mut self) {
        // Do not wait here: a drop should not block; `shutdown` waits.
        self.inner.begin_shutdown();
    }
}

impl JobSnapshot {
    /// A job as the store has it.
    pub fn from_record(record: JobRecord) -> Self {
        snapshot(record, None)
    }
}

/// The record with the freshest progress: this process's if the job runs here, else the
/// store's.
fn snapshot(record: JobRecord, live: Option<&Live>) -> JobSnapshot {
    if let Some(live) = live.filter(|l| l.progress.is_some()) {
        return JobSnapshot {
            progress: live.progress.clone(),
            history: live.history.clone(),
            record,
        };
    }
    let stored: ProgressRecord = record
        .progress
        .as_ref()
        .and_then(|v| serde_json::from_value(v.clone()).ok())
        .unwrap_or_default();
    JobSnapshot {
        progress: stored.latest,
        history: stored.history,
        record,
    }
}

/// Parses a stored dataset's content (with the robot's joint count, if given).
pub fn parse_stored(record: &DatasetRecord, joints: Option<usize>) -> Result<Dataset, String> {
    let text = std::str::from_utf8(&record.content)
        .map_err(|e| format!("the stored content is not UTF-8 text: {e}"))?;
    let parsed = match record.info.format {
        DatasetFormat::Csv => dataset::parse_csv(text, joints),
        DatasetFormat::Json => dataset::parse_json(text, joints),
        DatasetFormat::CsvGzip | DatasetFormat::JsonGzip => {
            return Err("compressed datasets are not supported by this build".to_owned());
        }
    };
    parsed.map_err(|e: DatasetError| e.to_string())
}

/// The model document of a training run as the store's [`NewModel`], with what the job's result
/// reports.
fn prepare_model(
    robot_id: &RobotId,
    document: &ModelDocument,
    activate: bool,
) -> Result<Trained, String> {
    let text = serde_json::to_string(document).map_err(|e| e.to_string())?;
    let metrics = serde_json::to_value(&document.metrics).map_err(|e| e.to_string())?;
    Ok(Trained {
        model: NewModel {
            robot_id: robot_id.clone(),
            method: document.method.name().to_owned(),
            // Stored verbatim: exporting the model gives back exactly these bytes.
            document: text,
            metrics,
            activate,
        },
        iterations: document.training.iterations,
        termination: document.training.termination.clone(),
    })
}

fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".to_owned())
}

impl Inner {
    fn lock(&self) -> MutexGuard<'_, Shared> {
        // The state stays consistent across a panic (every update is a single assignment).
        self.shared.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether `dataset_id` is a stored dataset of `robot_id`.
    fn owns_dataset(&self, robot_id: &RobotId, dataset_id: &str) -> StoreResult<bool> {
        Ok(self
            .store
            .get_dataset(dataset_id)?
            .is_some_and(|d| &d.info.robot_id == robot_id))
    }

    fn queued_filter(limit: Option<u32>) -> ListFilter {
        ListFilter {
            kind: Some(TRAIN.to_owned()),
            status: Some(JobStatus::Queued),
            limit,
            ..ListFilter::default()
        }
    }

    fn queued_count(&self) -> StoreResult<usize> {
        Ok(self.store.list_jobs(&Self::queued_filter(None))?.len())
    }

    fn refresh_gauges(&self) {
        match self.queued_count() {
            Ok(n) => metrics::gauge!("jouleplan_jobs_queued").set(n as f64),
            Err(e) => tracing::warn!(error = %e, "cannot count the queued jobs"),
        }
        let busy = self.lock().busy;
        metrics::gauge!("jouleplan_jobs_running").set(busy as f64);
    }

    fn running_jobs(&self) -> StoreResult<Vec<JobRecord>> {
        self.store.list_jobs(&ListFilter {
            kind: Some(TRAIN.to_owned()),
            status: Some(JobStatus::Running),
            limit: Some(MAX_LIST),
            ..ListFilter::default()
        })
    }

    /// At start: the jobs a previous process left running. On an exclusive store (SQLite) that
    /// is every running job, whatever its lease says; on a shared one only those whose lease
    /// has expired (the others run on live replicas; the watcher takes over the rest later).
    fn recover(&self) -> StoreResult<Recovery> {
        if !self.store.exclusive() {
            return self.take_over_expired();
        }
        let mut recovery = Recovery::default();
        for job in self.running_jobs()? {
            let attempt = Some(job.attempt);
            let done = match restart_rule(&job) {
                None => self.store.requeue_job(&job.id, attempt),
                Some(outcome) => self.store.finish_job(&job.id, attempt, &outcome),
            };
            match done {
                Ok(_) => recovery.count(&job),
                // Taken meanwhile (another runner on the same store, in tests).
                Err(StoreError::Conflict(_) | StoreError::NotFound { .. }) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(recovery)
    }

    /// Takes over the running jobs of other runners whose lease has expired, by the restart
    /// rule: each in one conditional write, so two runners never both take the same job, and
    /// a runner whose lease was renewed meanwhile keeps its job.
    fn take_over_expired(&self) -> StoreResult<Recovery> {
        let mut recovery = Recovery::default();
        let now = now_ms();
        let expired: Vec<JobRecord> = {
            let running = self.running_jobs()?;
            let shared = self.lock();
            running
                .into_iter()
                .filter(|job| job.lease_expired(now))
                .filter(|job| {
                    // Not a job executing here under its current claim (its heartbeat is late).
                    shared
                        .live
                        .get(&job.id)
                        .is_none_or(|l| l.attempt != Some(job.attempt))
                })
                .collect()
        };
        for job in expired {
            let outcome = restart_rule(&job);
            if let Some(taken) = self
                .store
                .take_over_job(&job.id, job.attempt, outcome.as_ref())?
            {
                tracing::warn!(
                    job = %job.id,
                    from = job.lease_owner.as_deref().unwrap_or("(unknown)"),
                    status = taken.status.as_str(),
                    "took over a job whose runner stopped renewing its lease"
                );
                metrics::counter!("jouleplan_jobs_taken_over_total", "kind" => TRAIN).increment(1);
                recovery.count(&job);
                if taken.status.is_terminal() {
                    let mut shared = self.lock();
                    if let Some(live) = shared.live.remove(&job.id) {
                        let _ = live.events.send(JobEvent::Finished(taken));
                    }
                }
            }
        }
        if recovery.requeued > 0 {
            self.work.notify_all();
        }
        Ok(recovery)
    }

    /// The background thread of the runner: every `persist_interval` (or more often) it brings the event
    /// streams of jobs running elsewhere up to date; every heartbeat it renews the leases of
    /// the jobs running here; every [`TAKEOVER_SCAN`] it takes over expired ones.
    fn watch_loop(&self) {
        let heartbeat = self.config.heartbeat();
        let tick = self
            .config
            .persist_interval
            .min(heartbeat)
            .min(TAKEOVER_SCAN)
            .max(Duration::from_millis(10));
        let mut last_beat = Instant::now();
        let mut last_scan = Instant::now();
        let mut shared = self.lock();
        while !self.shutdown.load(Ordering::SeqCst) {
            shared = self
                .tick
                .wait_timeout(shared, tick)
                .map(|(guard, _)| guard)
                .unwrap_or_else(|e| e.into_inner().0);
            if self.shutdown.load(Ordering::SeqCst) {
                break;
            }
            drop(shared);
            if last_beat.elapsed() >= heartbeat {
                last_beat = Instant::now();
                self.renew_leases();
            }
            self.follow_elsewhere();
            if last_scan.elapsed() >= TAKEOVER_SCAN {
                last_scan = Instant::now();
                match self.take_over_expired() {
                    Ok(_) => self.refresh_gauges(),
                    Err(e) => tracing::warn!(error = %e, "cannot look for jobs to take over"),
                }
            }
            shared = self.lock();
        }
    }

    /// The heartbeat: renews the lease of every job running here. A renewal answers with the
    /// job's row, so a cancel recorded by another replica reaches the job here within one
    /// heartbeat; a renewal refused because another runner took the job over stops it.
    fn renew_leases(&self) {
        let held: Vec<(String, i64)> = {
            let shared = self.lock();
            shared
                .live
                .iter()
                .filter_map(|(id, l)| Some((id.clone(), l.attempt?)))
                .collect()
        };
        for (id, attempt) in held {
            let renewed = self.store.renew_job_lease(&id, attempt, &self.lease());
            self.heard(&id, attempt, renewed);
        }
    }

    /// What a write under claim `attempt` of job `id` answered: a cancel recorded in the row
    /// stops the job (as a client's cancel); a refusal because the claim is gone stops it as
    /// lost. A failed write (the database is unreachable) changes nothing: the next heartbeat
    /// tries again, and if the lease runs out meanwhile another runner takes the job over.
    fn heard(&self, id: &str, attempt: i64, answer: StoreResult<JobRecord>) {
        let mut shared = self.lock();
        let Some(live) = shared
            .live
            .get_mut(id)
            .filter(|l| l.attempt == Some(attempt))
        else {
            return;
        };
        match answer {
            Ok(job) if job.cancel_requested => {
                live.user_cancel = true;
                live.cancel.store(true, Ordering::SeqCst);
            }
            Ok(_) => {}
            Err(e @ (StoreError::Conflict(_) | StoreError::NotFound { .. })) => {
                tracing::warn!(job = id, reason = %e, "lost the job: stopping it");
                live.lose();
            }
            Err(e) => tracing::warn!(job = id, error = %e, "cannot renew the job's lease"),
        }
    }

    fn lease(&self) -> Lease<'_> {
        Lease {
            owner: &self.owner,
            duration_ms: i64::try_from(self.config.lease.as_millis()).unwrap_or(i64::MAX),
        }
    }

    fn begin_shutdown(&self) {
        self.shutdown.store(true, Ordering::SeqCst);
        self.tick.notify_all();
        let mut shared = self.lock();
        for live in shared.live.values() {
            if live.status == JobStatus::Running {
                live.cancel.store(true, Ordering::SeqCst);
            }
        }
        // Dropping their senders ends the event streams of jobs that will not start here.
        shared
            .live
            .retain(|_, live| live.status == JobStatus::Running);
        drop(shared);
        self.work.notify_all();
        self.idle.notify_all();
    }

    fn work_loop(&self) {
        let mut shared = self.lock();
        loop {
            if self.shutdown.load(Ordering::SeqCst) {
                break;
            }
            match self.claim(&mut shared) {
                Ok(Some(claimed)) => {
                    drop(shared);
                    self.refresh_gauges();
                    self.execute(claimed);
                    shared = self.lock();
                    continue;
                }
                Ok(None) => {}
                Err(e) => tracing::error!(error = %e, "cannot take a job from the store"),
            }
            shared = self
                .work
                .wait_timeout(shared, POLL)
                .map(|(guard, _)| guard)
                .unwrap_or_else(|e| e.into_inner().0);
        }
    }

    /// Brings the jobs known here but not executed here up to date from the store: queued
    /// ones, and ones another replica runs. Their subscribers get `Started` when a runner
    /// takes the job, `Progress` when its stored progress changes (at most every
    /// `persist_interval`, as the runner writes it) and `Finished` at the end; jobs deleted
    /// (with their robot) are forgotten, closing their streams.
    fn follow_elsewhere(&self) {
        let ids: Vec<String> = {
            let shared = self.lock();
            shared
                .live
                .iter()
                .filter(|(_, l)| l.attempt.is_none())
                .map(|(id, _)| id.clone())
                .collect()
        };
        for id in ids {
            let stored = match self.store.get_job(&id) {
                Ok(stored) => stored,
                Err(e) => {
                    tracing::warn!(job = %id, error = %e, "cannot look up a job");
                    continue;
                }
            };
            let mut shared = self.lock();
            let Some(live) = shared.live.get_mut(&id).filter(|l| l.attempt.is_none()) else {
                continue;
            };
            match stored {
                Some(record) if !record.status.is_terminal() => {
                    if record.status == JobStatus::Running && live.status != JobStatus::Running {
                        live.status = JobStatus::Running;
                        let _ = live.events.send(JobEvent::Started(record.clone()));
                    }
                    if record.progress.is_some() && record.progress != live.forwarded {
                        live.forwarded = record.progress.clone();
                        let stored: ProgressRecord = record
                            .progress
                            .and_then(|v| serde_json::from_value(v).ok())
                            .unwrap_or_default();
                        if let Some(latest) = stored.latest {
                            let _ = live.events.send(JobEvent::Progress(latest));
                        }
                    }
                }
                ended => {
                    if let Some(live) = shared.live.remove(&id)
                        && let Some(record) = ended
                    {
                        let _ = live.events.send(JobEvent::Finished(record));
                    }
                    self.idle.notify_all();
                }
            }
        }
    }

    /// Takes the oldest queued job; call with the lock held.
    fn claim(&self, shared: &mut Shared) -> StoreResult<Option<Claimed>> {
        let Some(record) = self.store.claim_next_job(&[TRAIN], &self.lease())? else {
            return Ok(None);
        };
        let live = shared
            .live
            .entry(record.id.clone())
            .or_insert_with(|| Live::new(JobStatus::Running));
        live.status = JobStatus::Running;
        live.attempt = Some(record.attempt);
        live.lost = false;
        live.forwarded = None;
        if record.cancel_requested {
            live.user_cancel = true;
            live.cancel.store(true, Ordering::SeqCst);
        }
        let _ = live.events.send(JobEvent::Started(record.clone()));
        let cancel = live.cancel.clone();
        shared.busy += 1;
        shared.claims += 1;
        Ok(Some(Claimed { record, cancel }))
    }

    fn execute(&self, claimed: Claimed) {
        let started = Instant::now();
        let span = tracing::info_span!("job", id = %claimed.record.id, kind = TRAIN);
        let _entered = span.enter();
        tracing::info!(robot = %claimed.record.robot_id, "job started");
        let outcome = match catch_unwind(AssertUnwindSafe(|| self.run_train(&claimed))) {
            Ok(outcome) => outcome,
            Err(panic) => {
                let message = panic_message(panic.as_ref());
                tracing::error!(panic = %message, "the training panicked");
                Outcome::Failed(format!("the training panicked: {message}"))
            }
        };
        self.finish(&claimed, outcome, started.elapsed());
    }

    fn run_train(&self, claimed: &Claimed) -> Outcome {
        let record = &claimed.record;
        let settings: TrainSettings = match serde_json::from_value(record.settings.clone()) {
            Ok(s) => s,
            Err(e) => return Outcome::Failed(format!("the job's settings cannot be read: {e}")),
        };
        let robot = match self.store.get_robot(&record.robot_id) {
            Ok(Some(r)) => r,
            Ok(None) => {
                return Outcome::Failed(format!("robot {} no longer exists", record.robot_id));
            }
            Err(e) => return Outcome::Failed(format!("the store failed: {e}")),
        };
        let robot = match Robot::from_spec(robot.spec) {
            Ok(r) => r,
            Err(e) => return Outcome::Failed(format!("the robot's description is invalid: {e}")),
        };
        let stored = match self.store.get_dataset(&settings.dataset_id) {
            Ok(Some(d)) if d.info.robot_id == record.robot_id => d,
            Ok(_) => {
                return Outcome::Failed(format!(
                    "dataset {} of robot {} no longer exists",
                    settings.dataset_id, record.robot_id
                ));
            }
            Err(e) => return Outcome::Failed(format!("the store failed: {e}")),
        };
        let dataset = match parse_stored(&stored, Some(robot.dof())) {
            Ok(d) => d,
            Err(e) => {
                return Outcome::Failed(format!(
                    "dataset {} cannot be used: {e}",
                    settings.dataset_id
                ));
            }
        };
        drop(stored);
        let pool = match self.pool() {
            Ok(pool) => pool,
            Err(e) => return Outcome::Failed(e.clone()),
        };
        let budget = settings.training.time_budget_s;
        let mut last_persist = None;
        let mut observer = |p: &TrainingProgress| {
            self.observe(&record.id, claimed.attempt(), p, budget, &mut last_persist)
        };
        let trained = pool.install(|| {
            self.trainer.train(
                &robot,
                &dataset,
                &settings.training,
                &mut observer,
                &claimed.cancel,
            )
        });
        let (user_cancel, lost) = self
            .lock()
            .live
            .get(&record.id)
            .map_or((false, false), |l| (l.user_cancel, l.lost));
        match trained {
            _ if lost => Outcome::Lost,
            Ok(_) if user_cancel => Outcome::Canceled,
            Ok(document) => match prepare_model(&record.robot_id, &document, settings.activate) {
                Ok(trained) => Outcome::Succeeded(Box::new(trained)),
                Err(e) => Outcome::Failed(format!("the trained model could not be stored: {e}")),
            },
            Err(IdentifyError::Cancelled) if user_cancel => Outcome::Canceled,
            Err(IdentifyError::Cancelled) => Outcome::Interrupted(settings.on_restart),
            Err(e) => Outcome::Failed(format!("training failed: {e}")),
        }
    }

    fn pool(&self) -> &Result<rayon::ThreadPool, String> {
        self.pool.get_or_init(|| {
            let normal = self.config.workers.max(1);
            rayon::ThreadPoolBuilder::new()
                .num_threads(normal + self.config.idle_threads)
                .thread_name(move |i| {
                    if i < normal {
                        format!("jouleplan-train-{i}")
                    } else {
                        format!("jouleplan-train-idle-{i}")
                    }
                })
                .start_handler(move |i| {
                    if i >= normal && !lowest_priority() {
                        tracing::warn!(
                            thread = i,
                            "cannot lower a training thread's priority: it trains at normal priority"
                        );
                    }
                })
                .build()
                .map_err(|e| format!("cannot start the training threads: {e}"))
        })
    }

    fn observe(
        &self,
        id: &str,
        attempt: i64,
        p: &TrainingProgress,
        time_budget_s: Option<f64>,
        last_persist: &mut Option<Instant>,
    ) {
        let progress = JobProgress::of(p, time_budget_s);
        let due = last_persist.is_none_or(|t| t.elapsed() >= self.config.persist_interval);
        let record = {
            let mut shared = self.lock();
            let Some(live) = shared.live.get_mut(id) else {
                return;
            };
            // One entry per iteration: the final refinement reports at the last iteration, and
            // its rounds update that iteration's entry.
            if live.history.len() == progress.iteration + 1 {
                live.history[progress.iteration] = progress.best_error;
            } else {
                live.history.push(progress.best_error);
            }
            live.progress = Some(progress.clone());
            let _ = live.events.send(JobEvent::Progress(progress.clone()));
            due.then(|| ProgressRecord {
                latest: Some(progress),
                history: live.history.clone(),
            })
        };
        if let Some(record) = record {
            *last_persist = Some(Instant::now());
            // The write returns the stored row: a cancel recorded there by another replica (or
            // another process on the database) reaches the job here, within one interval.
            let stored = self.persist_progress(id, attempt, &record);
            self.heard(id, attempt, stored);
        }
    }

    /// Writes the progress to the store under claim `attempt`; the job's row as stored then.
    fn persist_progress(
        &self,
        id: &str,
        attempt: i64,
        record: &ProgressRecord,
    ) -> StoreResult<JobRecord> {
        let value = serde_json::to_value(record).unwrap_or(Value::Null);
        let stored = self.store.update_job_progress(id, attempt, &value);
        if let Err(e) = &stored {
            tracing::warn!(job = id, error = %e, "cannot record the job's progress");
        }
        stored
    }

    fn finish(&self, claimed: &Claimed, outcome: Outcome, elapsed: Duration) {
        let id = &claimed.record.id;
        let attempt = Some(claimed.attempt());
        let mut shared = self.lock();
        let live = shared.live.remove(id);
        shared.busy = shared.busy.saturating_sub(1);
        let lost = matches!(outcome, Outcome::Lost);
        if let Some(live) = live.as_ref().filter(|l| l.progress.is_some() && !lost) {
            let mut latest = live.progress.clone();
            if let (Outcome::Succeeded(_), Some(p)) = (&outcome, latest.as_mut()) {
                // Nothing is left (the refinement's estimate is an upper bound).
                p.eta_s = Some(0.0);
            }
            let _ = self.persist_progress(
                id,
                claimed.attempt(),
                &ProgressRecord {
                    latest,
                    history: live.history.clone(),
                },
            );
        }
        let (label, ended) = match outcome {
            Outcome::Succeeded(trained) => {
                // One transaction: a crash or a failed write never leaves the model stored and
                // the job running (to be queued again and train a duplicate version).
                let stored =
                    self.store
                        .finish_job_with_model(id, attempt, &trained.model, &|info| {
                            serde_json::to_value(trained.result(info)).unwrap_or(Value::Null)
                        });
                match stored {
                    Ok((_, record)) => ("succeeded", Ok(record)),
                    Err(e @ (StoreError::Backend(_) | StoreError::Unavailable(_))) => {
                        let reason = format!("the trained model could not be stored: {e}");
                        tracing::warn!(%reason, "job failed");
                        (
                            "failed",
                            self.store
                                .finish_job(id, attempt, &JobOutcome::Failed(reason)),
                        )
                    }
                    Err(e) => ("failed", Err(e)),
                }
            }
            Outcome::Failed(reason) => {
                tracing::warn!(%reason, "job failed");
                (
                    "failed",
                    self.store
                        .finish_job(id, attempt, &JobOutcome::Failed(reason)),
                )
            }
            Outcome::Canceled => (
                "canceled",
                self.store.finish_job(id, attempt, &JobOutcome::Canceled),
            ),
            Outcome::Interrupted(OnRestart::Requeue) => {
                ("interrupted", self.store.requeue_job(id, attempt))
            }
            Outcome::Interrupted(OnRestart::Fail) => (
                "interrupted",
                self.store
                    .finish_job(id, attempt, &JobOutcome::Failed(INTERRUPTED.to_owned())),
            ),
            Outcome::Lost => (
                "lost",
                Err(StoreError::Conflict(format!(
                    "job {id} was taken over by another runner; its outcome is theirs"
                ))),
            ),
        };
        match ended {
            Ok(record) if record.status.is_terminal() => {
                tracing::info!(
                    status = record.status.as_str(),
                    elapsed_s = elapsed.as_secs_f64(),
                    "job ended"
                );
                if let Some(live) = &live {
                    let _ = live.events.send(JobEvent::Finished(record));
                }
            }
            Ok(record) => tracing::info!(
                status = record.status.as_str(),
                elapsed_s = elapsed.as_secs_f64(),
                "job interrupted by the shutdown; it runs again at the next start"
            ),
            // The robot (and with it the job) was deleted meanwhile, or another runner took
            // the job over (this one's lease had run out): the job is theirs now.
            Err(e) => tracing::warn!(error = %e, "cannot record the end of the job"),
        }
        // The subscribers of a lost job follow it on the runner that took it over.
        let live = match live {
            Some(mut live) if lost => {
                live.attempt = None;
                live.lost = false;
                live.progress = None;
                live.history.clear();
                live.forwarded = None;
                shared.live.insert(id.clone(), live);
                None
            }
            live => live,
        };
        drop(shared);
        // Dropping the sender closes the subscribers' streams after the last event.
        drop(live);
        metrics::counter!("jouleplan_jobs_total", "kind" => TRAIN, "outcome" => label).increment(1);
        metrics::histogram!("jouleplan_job_duration_seconds", "kind" => TRAIN, "outcome" => label)
            .record(elapsed.as_secs_f64());
        self.refresh_gauges();
        self.idle.notify_all();
    }

    fn enqueue(
        &self,
        robot_id: &RobotId,
        source: DatasetSource,
        training: TrainingRequest,
        activate: bool,
        on_restart: OnRestart,
    ) -> Result<Enqueued, EnqueueError> {
        let mut shared = self.lock();
        if self.shutdown.load(Ordering::SeqCst) {
            return Err(EnqueueError::ShuttingDown);
        }
        let limit = self.config.max_queued;
        let queue_full = |shared: &Shared| {
            metrics::counter!("jouleplan_jobs_rejected_total", "kind" => TRAIN, "reason" => "queue_full")
                .increment(1);
            EnqueueError::QueueFull {
                limit,
                retry_after: retry_after(shared),
            }
        };
        let queued = self
            .store
            .list_jobs(&Self::queued_filter(u32::try_from(limit).ok()))?
            .len();
        if queued >= limit {
            return Err(queue_full(&shared));
        }
        let (dataset_id, dataset) = match source {
            DatasetSource::Stored(id) => {
                if !self.owns_dataset(robot_id, &id)? {
                    return Err(StoreError::not_found("dataset", id).into());
                }
                (id, None)
            }
            DatasetSource::New(new) => {
                let info = self.store.insert_dataset(&new)?;
                (info.id.clone(), Some(info))
            }
        };
        let settings = TrainSettings {
            dataset_id,
            training,
            activate,
            on_restart,
        };
        // The count above spares a full queue the dataset's upload; this insert counts again,
        // atomically, since another replica may have enqueued meanwhile.
        let inserted = self.store.insert_job_within(
            &NewJob {
                robot_id: robot_id.clone(),
                kind: TRAIN.to_owned(),
                settings: settings.to_json(),
            },
            limit,
        );
        let job = match inserted {
            Ok(Some(job)) => Ok(job),
            Ok(None) => Err(queue_full(&shared)),
            Err(e) => Err(e.into()),
        };
        let job = match job {
            Ok(job) => job,
            Err(e) => {
                // Nothing is stored for a refused job.
                if let Some(info) = &dataset
                    && let Err(undo) = self.store.delete_dataset(&info.id)
                {
                    tracing::error!(dataset = %info.id, error = %undo, "cannot remove the dataset of a failed enqueue");
                }
                return Err(e);
            }
        };
        shared
            .live
            .insert(job.id.clone(), Live::new(JobStatus::Queued));
        drop(shared);
        self.work.notify_one();
        self.refresh_gauges();
        Ok(Enqueued { dataset, job })
    }

    fn cancel(&self, id: &str) -> StoreResult<JobRecord> {
        let mut shared = self.lock();
        let before = self
            .store
            .get_job(id)?
            .ok_or_else(|| StoreError::not_found("job", id))?;
        if before.status.is_terminal() {
            return Err(StoreError::Conflict(format!(
                "job {id} has already ended ({})",
                before.status.as_str()
            )));
        }
        let after = self.store.request_job_cancel(id)?;
        match after.status {
            JobStatus::Canceled => {
                if let Some(live) = shared.live.remove(id) {
                    let _ = live.events.send(JobEvent::Finished(after.clone()));
                }
                drop(shared);
                metrics::counter!("jouleplan_jobs_total", "kind" => TRAIN, "outcome" => "canceled")
                    .increment(1);
                self.refresh_gauges();
                self.idle.notify_all();
            }
            JobStatus::Running => {
                if let Some(live) = shared.live.get_mut(id) {
                    live.user_cancel = true;
                    live.cancel.store(true, Ordering::SeqCst);
                }
            }
            _ => {
                return Err(StoreError::Conflict(format!(
                    "job {id} has already ended ({})",
                    after.status.as_str()
                )));
            }
        }
        Ok(after)
    }
}

/// What becomes of a job found running without its runner (a restart, or a takeover after
/// its lease ran out): canceled if a cancel was requested, failed ([`INTERRUPTED`]) if its
/// settings say `on_restart: fail`, else back in the queue (`None`).
fn restart_rule(job: &JobRecord) -> Option<JobOutcome> {
    let on_restart = serde_json::from_value::<TrainSettings>(job.settings.clone())
        .map(|s| s.on_restart)
        .unwrap_or_default();
    if job.cancel_requested {
        Some(JobOutcome::Canceled)
    } else if on_restart == OnRestart::Fail {
        Some(JobOutcome::Failed(INTERRUPTED.to_owned()))
    } else {
        None
    }
}

impl Recovery {
    /// Counts `job` by what [`restart_rule`] made of it.
    fn count(&mut self, job: &JobRecord) {
        match restart_rule(job) {
            None => self.requeued += 1,
            Some(JobOutcome::Canceled) => self.canceled += 1,
            Some(_) => self.failed += 1,
        }
    }
}

/// A runner's name in the leases: the host (`HOSTNAME`, as containers set it, else
/// `/etc/hostname`), the process id and a random part, so two runners never share one.
fn runner_name() -> String {
    let host = std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/etc/hostname").ok())
        .map(|h| h.trim().to_owned())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".to_owned());
    let random = new_id("runner");
    let tail = random.rsplit('_').next().unwrap_or(&random);
    format!(
        "{host}:{}:{}",
        std::process::id(),
        &tail[..tail.len().min(8)]
    )
}

/// When a queue slot is likely to free up: the soonest ETA of a running job, 1 s to 10 min;
/// 10 s when no running job has an estimate yet.
fn retry_after(shared: &Shared) -> Duration {
    let soonest = shared
        .live
        .values()
        .filter(|l| l.status == JobStatus::Running)
        .filter_map(|l| l.progress.as_ref()?.eta_s)
        .fold(f64::INFINITY, f64::min);
    if soonest.is_finite() {
        Duration::from_secs(soonest.ceil().clamp(1.0, 600.0) as u64)
    } else {
        Duration::from_secs(10)
    }
}

/// Describes the metrics to the process's recorder (idempotent; a no-op without a recorder).
fn describe_metrics() {
    metrics::describe_gauge!(
        "jouleplan_jobs_queued",
        "Training jobs waiting in the queue"
    );
    metrics::describe_gauge!("jouleplan_jobs_running", "Training jobs being executed");
    metrics::describe_counter!("jouleplan_jobs_total", "Ended jobs by kind and outcome");
    metrics::describe_counter!(
        "jouleplan_jobs_taken_over_total",
        "Running jobs taken over from a runner whose lease expired"
    );
    metrics::describe_counter!(
        "jouleplan_jobs_rejected_total",
        "Jobs refused at submission by kind and reason"
    );
    metrics::describe_histogram!(
        "jouleplan_job_duration_seconds",
        metrics::Unit::Seconds,
        "Job run time (claim to end) by kind and outcome"
    );
}

/// Gives the calling thread the lowest scheduling priority there is: Linux's `SCHED_IDLE`
/// policy, under which it runs only on a core no other thread wants and any other thread that
/// wakes up preempts it at once. Whether that worked: Linux only, and only for a thread of
/// this process.
#[cfg(target_os = "linux")]
fn lowest_priority() -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: `sched_setscheduler` with pid 0 changes the calling thread only; `param` is a
    // valid `sched_param` that outlives the call (SCHED_IDLE takes priority 0).
    unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) == 0 }
}

/// See the Linux version: elsewhere the idle threads train at normal priority.
#[cfg(not(target_os = "linux"))]
fn lowest_priority() -> bool {
    false
}
