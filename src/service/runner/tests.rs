//! Unit tests of the job runner with scripted trainers: panics, cancellation, throttled progress
//! writes, the bounded queue, restart recovery, shutdown and event subscriptions.

use std::sync::mpsc;
use std::sync::{Arc, Mutex};

use super::*;
use crate::identify::model::Method;
use crate::service::{REFERENCE_ROBOT_ID, seed_defaults};
use crate::store::scratch::{self, ScratchDatabase};
use crate::store::{PostgresOptions, PostgresStore, SqliteStore};

const FIXTURE: &str = include_str!("../../../fixtures/datasets/food-robot-6dof-200.csv");

/// A long lease, for jobs these tests claim by hand.
const TEST_LEASE: Lease<'static> = Lease {
    owner: "test",
    duration_ms: 60_000,
};

const LONG: Duration = Duration::from_secs(30);

fn store() -> Arc<dyn Store> {
    let store: Arc<dyn Store> = Arc::new(SqliteStore::in_memory().unwrap());
    seed_defaults(store.as_ref()).unwrap();
    store
}

fn robot() -> RobotId {
    RobotId::parse(REFERENCE_ROBOT_ID).unwrap()
}

fn upload() -> DatasetSource {
    DatasetSource::New(NewDataset {
        robot_id: robot(),
        summary: serde_json::json!({}),
        format: DatasetFormat::Csv,
        content: FIXTURE.as_bytes().to_vec(),
    })
}

fn request(seed: u64) -> TrainingRequest {
    TrainingRequest {
        method: Some(Method::Physical),
        seed,
        ..TrainingRequest::default()
    }
}

fn config(workers: usize) -> RunnerConfig {
    RunnerConfig {
        workers,
        ..RunnerConfig::default()
    }
}

fn enqueue(runner: &JobRunner, seed: u64, on_restart: OnRestart) -> JobRecord {
    runner
        .enqueue_train(&robot(), upload(), request(seed), true, on_restart)
        .unwrap()
        .job
}

fn status(runner: &JobRunner, id: &str) -> JobStatus {
    runner.get(id).unwrap().unwrap().record.status
}

fn wait_for(runner: &JobRunner, id: &str, wanted: JobStatus) {
    let deadline = Instant::now() + LONG;
    while status(runner, id) != wanted {
        assert!(
            Instant::now() < deadline,
            "job {id} never became {wanted:?}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn progress(iteration: usize) -> TrainingProgress {
    TrainingProgress {
        iteration,
        total: 100,
        best_error: 10.0 / (iteration + 1) as f64,
        evaluations: iteration as u64 * 4,
        elapsed_s: iteration as f64 * 0.01,
        refinement: None,
    }
}

/// Trains the physical model; panics when the seed is 1.
struct Scripted;

impl Trainer for Scripted {
    fn train(
        &self,
        robot: &Robot,
        dataset: &Dataset,
        request: &TrainingRequest,
        observer: &mut dyn FnMut(&TrainingProgress),
        cancel: &AtomicBool,
    ) -> Result<ModelDocument, IdentifyError> {
        if request.seed == 1 {
            panic!("scripted failure");
        }
        PipelineTrainer.train(robot, dataset, request, observer, cancel)
    }
}

/// A trainer that reports progress until cancelled ([`Paced`] without an end).
fn until_cancel() -> Arc<Paced> {
    Paced::new(None).0
}

#[test]
fn a_panic_fails_the_job_and_the_worker_carries_on() {
    let store = store();
    let runner = JobRunner::with_trainer(store.clone(), config(1), Arc::new(Scripted));
    let bad = enqueue(&runner, 1, OnRestart::Requeue);
    let good = enqueue(&runner, 2, OnRestart::Requeue);
    assert!(runner.wait_idle(LONG));
    let bad = runner.get(&bad.id).unwrap().unwrap().record;
    assert_eq!(bad.status, JobStatus::Failed);
    let error = bad.error.unwrap();
    assert!(
        error.contains("panicked") && error.contains("scripted failure"),
        "{error}"
    );
    let good = runner.get(&good.id).unwrap().unwrap().record;
    assert_eq!(good.status, JobStatus::Succeeded, "{:?}", good.error);
    let result: TrainResult = serde_json::from_value(good.result.unwrap()).unwrap();
    assert_eq!(result.method, "physical");
    let active = store.active_model(&robot()).unwrap().unwrap();
    assert_eq!(active.version, result.model_version);
}

#[test]
fn a_cancelled_running_job_ends_canceled() {
    let runner = JobRunner::with_trainer(store(), config(1), until_cancel());
    let job = enqueue(&runner, 2, OnRestart::Requeue);
    wait_for(&runner, &job.id, JobStatus::Running);
    let asked = runner.cancel(&job.id).unwrap();
    assert_eq!(asked.status, JobStatus::Running);
    assert!(asked.cancel_requested);
    wait_for(&runner, &job.id, JobStatus::Canceled);
    assert!(matches!(
        runner.cancel(&job.id),
        Err(StoreError::Conflict(_))
    ));
}

/// A cancel recorded in the store past this runner (by another replica on the database)
/// reaches the running job at its next progress write.
#[test]
fn a_cancel_recorded_by_another_process_stops_the_running_job() {
    let store = store();
    let runner = JobRunner::with_trainer(
        store.clone(),
        RunnerConfig {
            workers: 1,
            persist_interval: Duration::from_millis(20),
            ..RunnerConfig::default()
        },
        until_cancel(),
    );
    let job = enqueue(&runner, 2, OnRestart::Requeue);
    wait_for(&runner, &job.id, JobStatus::Running);
    let asked = store.request_job_cancel(&job.id).unwrap();
    assert_eq!(asked.status, JobStatus::Running);
    assert!(asked.cancel_requested);
    wait_for(&runner, &job.id, JobStatus::Canceled);
    let ended = store.get_job(&job.id).unwrap().unwrap();
    assert_eq!(ended.status, JobStatus::Canceled);
    // Only the seeded model: nothing was stored for the canceled job.
    assert_eq!(store.list_models(&robot()).unwrap().len(), 1);
}

#[test]
fn a_queued_job_is_canceled_at_once() {
    let runner = JobRunner::start(store(), config(0));
    let job = enqueue(&runner, 2, OnRestart::Requeue);
    let canceled = runner.cancel(&job.id).unwrap();
    assert_eq!(canceled.status, JobStatus::Canceled);
    assert_eq!(runner.run_pending(), 0);
    assert!(runner.wait_idle(Duration::from_secs(1)));
}

/// Reports progress in two bursts and lets the test look at the store in between.
struct Stepped {
    at: Mutex<mpsc::Sender<usize>>,
    go: Mutex<mpsc::Receiver<()>>,
    pause: Duration,
}

impl Trainer for Stepped {
    fn train(
        &self,
        robot: &Robot,
        dataset: &Dataset,
        request: &TrainingRequest,
        observer: &mut dyn FnMut(&TrainingProgress),
        cancel: &AtomicBool,
    ) -> Result<ModelDocument, IdentifyError> {
        let step = |n: usize| {
            self.at.lock().unwrap().send(n).unwrap();
            self.go.lock().unwrap().recv().unwrap();
        };
        for i in 0..=5 {
            observer(&progress(i));
        }
        step(5);
        std::thread::sleep(self.pause);
        observer(&progress(6));
        step(6);
        PipelineTrainer.train(robot, dataset, request, observer, cancel)
    }
}

#[test]
fn progress_reaches_the_store_at_most_every_interval() {
    let store = store();
    let (at_tx, at) = mpsc::channel();
    let (go, go_rx) = mpsc::channel();
    let interval = Duration::from_millis(200);
    let trainer = Stepped {
        at: Mutex::new(at_tx),
        go: Mutex::new(go_rx),
        pause: interval + Duration::from_millis(50),
    };
    let runner = JobRunner::with_trainer(
        store.clone(),
        RunnerConfig {
            workers: 1,
            persist_interval: interval,
            ..RunnerConfig::default()
        },
        Arc::new(trainer),
    );
    let job = enqueue(&runner, 2, OnRestart::Requeue);
    let stored = |id: &str| -> ProgressRecord {
        serde_json::from_value(store.get_job(id).unwrap().unwrap().progress.unwrap()).unwrap()
    };
    assert_eq!(at.recv().unwrap(), 5);
    // The first report was written at once, the next five only kept in memory.
    assert_eq!(stored(&job.id).latest.unwrap().iteration, 0);
    let live = runner.get(&job.id).unwrap().unwrap();
    assert_eq!(live.progress.unwrap().iteration, 5);
    assert_eq!(live.history.len(), 6);
    go.send(()).unwrap();
    assert_eq!(at.recv().unwrap(), 6);
    assert_eq!(stored(&job.id).latest.unwrap().iteration, 6);
    go.send(()).unwrap();
    assert!(runner.wait_idle(LONG));
    let done = runner.get(&job.id).unwrap().unwrap();
    assert_eq!(done.record.status, JobStatus::Succeeded);
    assert_eq!(done.history.len(), 7);
    assert_eq!(done.history[0], Some(10.0));
}

#[test]
fn a_full_queue_refuses_jobs_and_stores_nothing() {
    let store = store();
    let runner = JobRunner::start(
        store.clone(),
        RunnerConfig {
            workers: 0,
            max_queued: 2,
            ..RunnerConfig::default()
        },
    );
    enqueue(&runner, 2, OnRestart::Requeue);
    enqueue(&runner, 3, OnRestart::Requeue);
    let datasets = store.list_datasets(&ListFilter::default()).unwrap().len();
    let refused = runner.enqueue_train(&robot(), upload(), request(4), true, OnRestart::Requeue);
    assert!(
        matches!(refused, Err(EnqueueError::QueueFull { limit: 2, retry_after }) if retry_after >= Duration::from_secs(1)),
        "{refused:?}"
    );
    assert_eq!(
        store.list_datasets(&ListFilter::default()).unwrap().len(),
        datasets
    );
    assert_eq!(runner.run_pending(), 2);
    // Room again.
    enqueue(&runner, 4, OnRestart::Requeue);
}

#[test]
fn a_restart_requeues_fails_or_cancels_the_jobs_left_running() {
    let store = store();
    let models_before = store.list_models(&robot()).unwrap().len();
    let (requeue, fail, cancel, queued) = {
        let runner = JobRunner::start(store.clone(), config(0));
        let jobs = [
            enqueue(&runner, 2, OnRestart::Requeue),
            enqueue(&runner, 3, OnRestart::Fail),
            enqueue(&runner, 4, OnRestart::Requeue),
            enqueue(&runner, 5, OnRestart::Requeue),
        ];
        // As if a worker had taken the first three when the process died.
        for _ in 0..3 {
            store
                .claim_next_job(&[TRAIN], &TEST_LEASE)
                .unwrap()
                .unwrap();
        }
        store.request_job_cancel(&jobs[2].id).unwrap();
        let [a, b, c, d] = jobs;
        (a, b, c, d)
    };
    let runner = JobRunner::start(store.clone(), config(0));
    assert_eq!(status(&runner, &requeue.id), JobStatus::Queued);
    let failed = runner.get(&fail.id).unwrap().unwrap().record;
    assert_eq!(failed.status, JobStatus::Failed);
    assert_eq!(failed.error.as_deref(), Some(INTERRUPTED));
    assert_eq!(status(&runner, &cancel.id), JobStatus::Canceled);
    assert_eq!(runner.run_pending(), 2);
    // The requeued job kept its place ahead of the one queued after it.
    let first = runner.get(&requeue.id).unwrap().unwrap().record;
    let second = runner.get(&queued.id).unwrap().unwrap().record;
    assert_eq!(first.status, JobStatus::Succeeded);
    assert_eq!(second.status, JobStatus::Succeeded);
    assert!(first.started_at <= second.started_at);
    // One model per succeeded job.
    assert_eq!(
        store.list_models(&robot()).unwrap().len(),
        models_before + 2
    );
}

#[test]
fn shutdown_puts_the_running_job_back_in_the_queue() {
    let store = store();
    let runner = JobRunner::with_trainer(store.clone(), config(1), until_cancel());
    let job = enqueue(&runner, 2, OnRestart::Requeue);
    wait_for(&runner, &job.id, JobStatus::Running);
    let waiting = enqueue(&runner, 3, OnRestart::Requeue);
    let mut running_events = runner.subscribe(&job.id).unwrap().unwrap().events.unwrap();
    let mut queued_events = runner
        .subscribe(&waiting.id)
        .unwrap()
        .unwrap()
        .events
        .unwrap();
    runner.begin_shutdown();
    // Followers of the queued job are let go at once, those of the running one once it stops.
    assert!(matches!(
        queued_events.blocking_recv(),
        Err(broadcast::error::RecvError::Closed)
    ));
    while running_events.blocking_recv().is_ok() {}
    assert!(runner.shutdown(LONG));
    let record = store.get_job(&job.id).unwrap().unwrap();
    assert_eq!(record.status, JobStatus::Queued);
    assert!(!record.cancel_requested);
    assert_eq!(status(&runner, &waiting.id), JobStatus::Queued);
    assert!(matches!(
        runner.enqueue_train(&robot(), upload(), request(3), true, OnRestart::Requeue),
        Err(EnqueueError::ShuttingDown)
    ));
}

#[test]
fn subscribers_see_the_start_every_iteration_and_the_end() {
    let runner = JobRunner::start(store(), config(0));
    let job = runner
        .enqueue_train(
            &robot(),
            upload(),
            TrainingRequest {
                method: Some(Method::IwoaRbf),
                population: Some(4),
                iterations: Some(2),
                neurons: Some([2, 2, 4]),
                ..TrainingRequest::default()
            },
            false,
            OnRestart::Requeue,
        )
        .unwrap()
        .job;
    let subscription = runner.subscribe(&job.id).unwrap().unwrap();
    assert_eq!(subscription.snapshot.record.status, JobStatus::Queued);
    let mut events = subscription.events.unwrap();
    assert_eq!(runner.run_pending(), 1);
    let mut seen = Vec::new();
    while let Ok(event) = events.blocking_recv() {
        seen.push(event);
    }
    assert!(
        matches!(seen.first(), Some(JobEvent::Started(_))),
        "{seen:?}"
    );
    let progress: Vec<(usize, u64)> = seen
        .iter()
        .filter_map(|e| match e {
            JobEvent::Progress(p) => Some((p.iteration, p.evaluations)),
            _ => None,
        })
        .collect();
    // Every iteration of the search, then the final refinement's rounds (reported at the last
    // iteration, with growing evaluation counts).
    let mut iterations: Vec<usize> = progress.iter().map(|p| p.0).collect();
    iterations.dedup();
    assert_eq!(iterations, [0, 1, 2], "{progress:?}");
    assert!(progress.windows(2).all(|w| w[1].1 > w[0].1), "{progress:?}");
    let Some(JobEvent::Finished(end)) = seen.last() else {
        panic!("no end event: {seen:?}");
    };
    assert_eq!(end.status, JobStatus::Succeeded, "{:?}", end.error);
    let result: TrainResult = serde_json::from_value(end.result.clone().unwrap()).unwrap();
    assert!(!result.activated);
    // A subscription to an ended job is its state alone.
    let after = runner.subscribe(&job.id).unwrap().unwrap();
    assert!(after.events.is_none());
    assert_eq!(after.snapshot.history.len(), 3);
}

#[test]
fn a_dataset_in_use_cannot_be_deleted() {
    let store = store();
    let runner = JobRunner::start(store.clone(), config(0));
    let enqueued = runner
        .enqueue_train(&robot(), upload(), request(2), true, OnRestart::Requeue)
        .unwrap();
    let dataset = enqueued.dataset.unwrap();
    assert!(matches!(
        runner.delete_dataset(&robot(), &dataset.id),
        Err(StoreError::Conflict(_))
    ));
    runner.run_pending();
    assert!(runner.delete_dataset(&robot(), &dataset.id).unwrap());
    assert!(!runner.delete_dataset(&robot(), &dataset.id).unwrap());
}

#[test]
fn a_failure_names_its_reason() {
    let store = store();
    let runner = JobRunner::start(store.clone(), config(0));
    let job = runner
        .enqueue_train(
            &robot(),
            upload(),
            TrainingRequest {
                method: Some(Method::IwoaRbf),
                population: Some(0),
                ..TrainingRequest::default()
            },
            true,
            OnRestart::Requeue,
        )
        .unwrap()
        .job;
    runner.run_pending();
    let record = store.get_job(&job.id).unwrap().unwrap();
    assert_eq!(record.status, JobStatus::Failed);
    let error = record.error.unwrap();
    assert!(error.contains("population"), "{error}");
}

#[test]
fn jobs_deleted_with_their_robot_are_forgotten() {
    let store = store();
    let runner = JobRunner::start(store.clone(), config(0));
    let job = enqueue(&runner, 2, OnRestart::Requeue);
    let mut events = runner.subscribe(&job.id).unwrap().unwrap().events.unwrap();
    assert!(store.delete_robot(&robot()).unwrap());
    assert!(runner.wait_idle(LONG));
    assert!(matches!(
        events.blocking_recv(),
        Err(broadcast::error::RecvError::Closed)
    ));
    assert!(runner.get(&job.id).unwrap().is_none());
}

#[test]
fn eta_covers_the_search_and_then_the_refinement() {
    use crate::identify::train::RefinementProgress;
    // Search: 10 of 100 iterations in 0.1 s leaves 0.9 s.
    let search = JobProgress::of(&progress(10), None);
    assert_eq!(search.stage, TrainingStage::Search);
    assert!((search.eta_s.unwrap() - 0.9).abs() < 1e-12);
    // Refinement: 4 of at most 40 fits in 2 s leaves at most 18 s, although the iteration
    // count is already at its budget.
    let refining = TrainingProgress {
        iteration: 100,
        refinement: Some(RefinementProgress {
            fits: 4,
            max_fits: 40,
            elapsed_s: 2.0,
        }),
        ..progress(100)
    };
    let p = JobProgress::of(&refining, None);
    assert_eq!(p.stage, TrainingStage::Refinement);
    assert!((p.eta_s.unwrap() - 18.0).abs() < 1e-12);
    // Never beyond the time budget (1.5 s of which 1 s is spent).
    let capped = JobProgress::of(&refining, Some(1.5));
    assert!((capped.eta_s.unwrap() - 0.5).abs() < 1e-12);
}

/// A write failure recording the job's success (as a full disk would give) must not leave the
/// trained model stored and active behind a job that never succeeded.
#[test]
fn a_failure_recording_success_stores_no_model() {
    let sqlite = Arc::new(SqliteStore::in_memory().unwrap());
    seed_defaults(sqlite.as_ref()).unwrap();
    sqlite
        .execute_batch(
            "CREATE TEMP TRIGGER fail_succeeded BEFORE UPDATE OF status ON jobs \
             WHEN NEW.status = 'succeeded' BEGIN SELECT RAISE(ABORT, 'injected failure'); END;",
        )
        .unwrap();
    let store: Arc<dyn Store> = sqlite;
    let before = store.list_models(&robot()).unwrap();
    let runner = JobRunner::start(store.clone(), config(0));
    let job = enqueue(&runner, 2, OnRestart::Requeue);
    assert_eq!(runner.run_pending(), 1);
    let record = store.get_job(&job.id).unwrap().unwrap();
    assert_eq!(record.status, JobStatus::Failed, "{record:?}");
    let error = record.error.unwrap_or_default();
    assert!(error.contains("could not be stored"), "{error}");
    assert!(error.contains("injected failure"), "{error}");
    assert_eq!(store.list_models(&robot()).unwrap(), before);
}

/// Reports `steps` progress events 10 ms apart (without end, until cancelled, when `None`),
/// then trains the physical model; says so on `stopped` when it returns.
struct Paced {
    steps: Option<usize>,
    stopped: Mutex<mpsc::Sender<()>>,
}

impl Paced {
    fn new(steps: Option<usize>) -> (Arc<Self>, mpsc::Receiver<()>) {
        let (tx, rx) = mpsc::channel();
        let trainer = Arc::new(Self {
            steps,
            stopped: Mutex::new(tx),
        });
        (trainer, rx)
    }
}

impl Trainer for Paced {
    fn train(
        &self,
        robot: &Robot,
        dataset: &Dataset,
        request: &TrainingRequest,
        observer: &mut dyn FnMut(&TrainingProgress),
        cancel: &AtomicBool,
    ) -> Result<ModelDocument, IdentifyError> {
        let mut i = 0;
        let trained = loop {
            if cancel.load(Ordering::Relaxed) {
                break Err(IdentifyError::Cancelled);
            }
            if self.steps.is_some_and(|n| i >= n) {
                break PipelineTrainer.train(robot, dataset, request, observer, cancel);
            }
            observer(&progress(i));
            i += 1;
            std::thread::sleep(Duration::from_millis(10));
        };
        let _ = self.stopped.lock().unwrap().send(());
        trained
    }
}

fn leased(workers: usize, lease: Duration) -> RunnerConfig {
    RunnerConfig {
        workers,
        persist_interval: Duration::from_millis(20),
        lease,
        ..RunnerConfig::default()
    }
}

/// A claim shows which runner holds the job; when another runner takes the job over (this
/// one's lease ran out), this one stops at its next write and stores nothing, not even the
/// job's end.
#[test]
fn a_runner_whose_job_was_taken_over_stops_and_writes_nothing() {
    let store = store();
    let models_before = store.list_models(&robot()).unwrap().len();
    let (trainer, stopped) = Paced::new(None);
    let runner = JobRunner::with_trainer(store.clone(), leased(1, Duration::from_secs(1)), trainer);
    let job = enqueue(&runner, 2, OnRestart::Requeue);
    wait_for(&runner, &job.id, JobStatus::Running);
    let held = store.get_job(&job.id).unwrap().unwrap();
    assert_eq!(held.attempt, 1);
    assert_eq!(held.lease_owner.as_deref(), Some(runner.owner()));
    // Another runner takes it over and claims it again.
    store.requeue_job(&job.id, Some(1)).unwrap();
    let again = store
        .claim_next_job(&[TRAIN], &TEST_LEASE)
        .unwrap()
        .unwrap();
    assert_eq!(again.attempt, 2);
    stopped
        .recv_timeout(LONG)
        .expect("the runner that lost the job did not stop it");
    std::thread::sleep(Duration::from_millis(100));
    let now = store.get_job(&job.id).unwrap().unwrap();
    assert_eq!(now.status, JobStatus::Running);
    assert_eq!(now.attempt, 2);
    assert_eq!(now.lease_owner.as_deref(), Some("test"));
    assert_eq!(now.progress, None, "the old runner wrote progress: {now:?}");
    assert_eq!(store.list_models(&robot()).unwrap().len(), models_before);
}

/// A cancel recorded in the store by another replica reaches a job whose progress writes are
/// far apart by the heartbeat, within a third of the lease.
#[test]
fn the_heartbeat_brings_a_cancel_from_another_replica() {
    let store = store();
    let (trainer, stopped) = Paced::new(None);
    let runner = JobRunner::with_trainer(
        store.clone(),
        RunnerConfig {
            persist_interval: Duration::from_secs(3600),
            ..leased(1, Duration::from_secs(1))
        },
        trainer,
    );
    let job = enqueue(&runner, 2, OnRestart::Requeue);
    wait_for(&runner, &job.id, JobStatus::Running);
    let asked = Instant::now();
    store.request_job_cancel(&job.id).unwrap();
    wait_for(&runner, &job.id, JobStatus::Canceled);
    stopped.recv_timeout(LONG).unwrap();
    // One heartbeat (333 ms) and one iteration (10 ms), with room for a busy machine.
    assert!(
        asked.elapsed() < Duration::from_secs(5),
        "{:?}",
        asked.elapsed()
    );
}

/// Subscribers on one replica follow a job another replica runs: its start, its progress as
/// stored, and its end.
#[test]
fn a_job_running_on_another_runner_can_be_followed() {
    let store = store();
    let follower = JobRunner::start(store.clone(), leased(0, Duration::from_secs(5)));
    let job = enqueue(&follower, 2, OnRestart::Requeue);
    let mut events = follower
        .subscribe(&job.id)
        .unwrap()
        .unwrap()
        .events
        .unwrap();
    let (trainer, _stopped) = Paced::new(Some(30));
    let _worker =
        JobRunner::with_trainer(store.clone(), leased(1, Duration::from_secs(5)), trainer);
    let mut seen = Vec::new();
    while let Ok(event) = events.blocking_recv() {
        seen.push(event);
    }
    assert!(
        matches!(seen.first(), Some(JobEvent::Started(_))),
        "{seen:?}"
    );
    let progress = seen
        .iter()
        .filter(|e| matches!(e, JobEvent::Progress(_)))
        .count();
    assert!(progress >= 1, "{seen:?}");
    let Some(JobEvent::Finished(end)) = seen.last() else {
        panic!("no end event: {seen:?}");
    };
    assert_eq!(end.status, JobStatus::Succeeded, "{:?}", end.error);
}

/// On PostgreSQL (shared by replicas), a job whose runner died is left alone while its lease
/// holds, then taken over by another runner, run again and stored once.
#[test]
fn a_job_whose_runner_died_is_taken_over_once_its_lease_expires() {
    let Some(server) = scratch::test_server() else {
        eprintln!("skipped: JOULEPLAN_TEST_POSTGRES=skip");
        return;
    };
    let db = ScratchDatabase::create(&server).unwrap();
    let store: Arc<dyn Store> =
        Arc::new(PostgresStore::open(db.url(), &PostgresOptions::default()).unwrap());
    seed_defaults(store.as_ref()).unwrap();
    let models_before = store.list_models(&robot()).unwrap().len();
    let job = {
        let queuer = JobRunner::start(store.clone(), config(0));
        let job = enqueue(&queuer, 2, OnRestart::Requeue);
        assert!(queuer.shutdown(LONG));
        job
    };
    // A replica claims it with a 3 s lease and dies at once.
    let dead = Lease {
        owner: "dead-replica",
        duration_ms: 3000,
    };
    let claimed = store.claim_next_job(&[TRAIN], &dead).unwrap().unwrap();
    let died = Instant::now();
    assert_eq!(claimed.id, job.id);
    let survivor = JobRunner::start(store.clone(), leased(1, Duration::from_secs(1)));
    // Its lease still holds: the job is left alone.
    std::thread::sleep(Duration::from_millis(500));
    if died.elapsed() < Duration::from_millis(2500) {
        let held = store.get_job(&job.id).unwrap().unwrap();
        assert_eq!((held.status, held.attempt), (JobStatus::Running, 1));
    }
    wait_for(&survivor, &job.id, JobStatus::Succeeded);
    let took = died.elapsed();
    let ended = store.get_job(&job.id).unwrap().unwrap();
    assert_eq!(ended.attempt, 2);
    assert_eq!(ended.lease_owner.as_deref(), Some(survivor.owner()));
    assert_eq!(
        store.list_models(&robot()).unwrap().len(),
        models_before + 1
    );
    // The lease (3 s), one takeover scan (1 s) and the training, with room for a busy machine.
    assert!(took >= Duration::from_secs(3), "taken over early: {took:?}");
    assert!(took < Duration::from_secs(20), "{took:?}");
    assert!(survivor.shutdown(LONG));
}

/// The training pool: `workers` threads at the process's scheduling policy and `idle_threads`
/// more under `SCHED_IDLE` (Linux), so they give way to requests.
#[cfg(target_os = "linux")]
#[test]
fn idle_training_threads_run_at_the_lowest_priority() {
    let runner = JobRunner::start(
        store(),
        RunnerConfig {
            workers: 0,
            idle_threads: 2,
            ..RunnerConfig::default()
        },
    );
    let pool = runner.inner.pool().as_ref().expect("the training pool");
    assert_eq!(
        pool.current_num_threads(),
        3,
        "one normal thread (workers 0 still trains) and two idle ones"
    );
    // SAFETY: pid 0 reads the calling thread's own policy.
    let policy = || unsafe { libc::sched_getscheduler(0) };
    let process = policy();
    assert_ne!(
        process,
        libc::SCHED_IDLE,
        "the test thread itself is not idle-priority"
    );
    let mut seen = pool.broadcast(|ctx| {
        let name = std::thread::current().name().map(String::from);
        (ctx.index(), name, policy())
    });
    seen.sort();
    assert_eq!(seen[0], (0, Some("jouleplan-train-0".into()), process));
    for (i, name, p) in &seen[1..] {
        assert_eq!(
            name.as_deref(),
            Some(format!("jouleplan-train-idle-{i}").as_str())
        );
        assert_eq!(*p, libc::SCHED_IDLE, "idle thread {i}");
    }
}

/// `wait_idle` counts the store's queue without the lock (for jobs this runner does not know,
/// such as those another process queued). A job claimed in that window leaves the queue empty
/// while it runs, and must not make `wait_idle` report idle: the race behind an earlier CI
/// failure, forced here through the runner's test hook.
#[test]
fn wait_idle_is_not_fooled_by_a_claim_while_it_counts_the_queue() {
    let store = store();
    // Queued by another process, which is gone.
    let job = enqueue(
        &JobRunner::start(store.clone(), config(0)),
        2,
        OnRestart::Requeue,
    );
    let (trainer, stopped) = Paced::new(None);
    let runner = JobRunner::with_trainer(store.clone(), config(0), trainer);
    let (go, go_rx) = mpsc::channel::<()>();
    let (id, hook_store) = (job.id.clone(), store.clone());
    let mut fired = false;
    *runner.inner.before_idle_count.lock().unwrap() = Some(Box::new(move || {
        if std::mem::replace(&mut fired, true) {
            return;
        }
        // Let the worker claim the job, and count only once it runs.
        go.send(()).unwrap();
        let deadline = Instant::now() + LONG;
        while hook_store.get_job(&id).unwrap().unwrap().status != JobStatus::Running {
            assert!(Instant::now() < deadline, "the job was never claimed");
            std::thread::sleep(Duration::from_millis(2));
        }
    }));
    let (idle, during, after) = std::thread::scope(|s| {
        let runner = &runner;
        s.spawn(move || {
            if go_rx.recv().is_ok() {
                runner.run_pending();
            }
        });
        // The queue reads empty now, but the job it lost runs: not idle.
        let idle = runner.wait_idle(Duration::from_millis(300));
        let during = status(runner, &job.id);
        // Whatever happened, end the job and the worker before asserting.
        let _ = runner.cancel(&job.id);
        let after = runner.wait_idle(LONG);
        runner.inner.before_idle_count.lock().unwrap().take();
        (idle, during, after)
    });
    assert!(!idle, "idle while the job claimed during the count ran");
    assert_eq!(during, JobStatus::Running);
    assert!(after);
    assert_eq!(status(&runner, &job.id), JobStatus::Canceled);
    stopped.recv_timeout(LONG).unwrap();
}
