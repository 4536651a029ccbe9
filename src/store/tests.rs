//! The store's test-suite. Every test in [`on_both_backends!`] runs twice, as
//! `store::tests::sqlite::NAME` and `store::tests::postgres::NAME`: each is a function of the
//! [`Backend`] it opens its stores on. A PostgreSQL test works in a scratch database of its own
//! (created on the server of `JOULEPLAN_TEST_POSTGRES`, default the local one, dropped at the
//! end, also when the test fails) and fails loudly when no server answers;
//! `JOULEPLAN_TEST_POSTGRES=skip` leaves them out explicitly. Tests of one back end's own
//! features (SQLite's WAL and size limit; PostgreSQL's concurrent migrations, claims across
//! replicas and pool bound) follow the shared ones.

use std::sync::Arc;

use serde_json::json;

use super::scratch::{self, ScratchDatabase};
use super::time::now_ms;
use super::*;

/// A long lease: these tests take jobs over only where they say so.
const TEST_LEASE: Lease<'static> = Lease {
    owner: "test",
    duration_ms: 60_000,
};

const FIXTURE: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");

fn spec() -> RobotSpec {
    serde_json::from_str(FIXTURE).unwrap()
}

fn id(text: &str) -> RobotId {
    RobotId::parse(text).unwrap()
}

/// Which implementation a test runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Backend {
    Sqlite,
    Postgres,
}

/// A store under test, with what keeps it alive (a scratch database, a temporary directory).
struct TestStore {
    store: Arc<dyn Store>,
    kind: Kind,
    /// The directory of a file database (removed after the store has closed).
    _dir: Option<tempfile::TempDir>,
}

enum Kind {
    Sqlite(Arc<SqliteStore>),
    /// The store is dropped before the database (field order), which is then dropped too.
    Postgres(Arc<PostgresStore>, ScratchDatabase),
}

impl std::ops::Deref for TestStore {
    type Target = dyn Store;

    fn deref(&self) -> &Self::Target {
        self.store.as_ref()
    }
}

/// The tests' PostgreSQL server; panics (the test fails) when it is required and absent.
fn pg_server() -> String {
    scratch::test_server().expect("JOULEPLAN_TEST_POSTGRES=skip")
}

fn scratch_db() -> ScratchDatabase {
    ScratchDatabase::create(&pg_server()).unwrap_or_else(|e| panic!("{e}"))
}

impl Backend {
    /// A fresh, empty store (SQLite in memory).
    fn open(self) -> TestStore {
        match self {
            Self::Sqlite => TestStore::sqlite(SqliteStore::in_memory().unwrap(), None),
            Self::Postgres => {
                let db = scratch_db();
                let store = PostgresStore::open(db.url(), &PostgresOptions::default())
                    .unwrap_or_else(|e| panic!("cannot open {}: {e}", db.name()));
                TestStore::postgres(store, db)
            }
        }
    }

    /// A fresh store as the service keeps it: SQLite on a file (WAL, read connections).
    fn open_durable(self) -> TestStore {
        match self {
            Self::Sqlite => {
                let dir = tempfile::tempdir().unwrap();
                let store = SqliteStore::open(&dir.path().join("db.sqlite3")).unwrap();
                TestStore::sqlite(store, Some(dir))
            }
            Self::Postgres => self.open(),
        }
    }

    /// A fresh store holding the robot `arm`.
    fn with_robot(self) -> (TestStore, RobotId) {
        let store = self.open();
        let rid = id("arm");
        store.create_robot(&rid, &spec()).unwrap();
        (store, rid)
    }
}

impl TestStore {
    fn sqlite(store: SqliteStore, dir: Option<tempfile::TempDir>) -> Self {
        let store = Arc::new(store);
        Self {
            store: store.clone(),
            kind: Kind::Sqlite(store),
            _dir: dir,
        }
    }

    fn postgres(store: PostgresStore, db: ScratchDatabase) -> Self {
        let store = Arc::new(store);
        Self {
            store: store.clone(),
            kind: Kind::Postgres(store, db),
            _dir: None,
        }
    }

    /// Runs `sql` in a write transaction on a connection of its own (SQLite: the writing one),
    /// calls `while_open`, then rolls the transaction back.
    fn hold_write(&self, sql: &str, while_open: impl FnOnce()) {
        match &self.kind {
            Kind::Sqlite(s) => {
                let conn = s.conn();
                conn.execute_batch(&format!("BEGIN IMMEDIATE; {sql};"))
                    .unwrap();
                while_open();
                conn.execute_batch("ROLLBACK").unwrap();
            }
            Kind::Postgres(_, db) => {
                let mut client = ::postgres::Client::connect(db.url(), ::postgres::NoTls).unwrap();
                client.batch_execute(&format!("BEGIN; {sql};")).unwrap();
                while_open();
                client.batch_execute("ROLLBACK").unwrap();
            }
        }
    }

    fn shared(&self) -> Arc<dyn Store> {
        self.store.clone()
    }

    /// Another store on the same database, as a second process or replica opens it (SQLite:
    /// only for [`Backend::open_durable`]'s file).
    fn second_handle(&self) -> Arc<dyn Store> {
        match &self.kind {
            Kind::Sqlite(_) => {
                let dir = self._dir.as_ref().expect("a file database");
                Arc::new(SqliteStore::open(&dir.path().join("db.sqlite3")).unwrap())
            }
            Kind::Postgres(_, db) => {
                Arc::new(PostgresStore::open(db.url(), &PostgresOptions::default()).unwrap())
            }
        }
    }

    /// The schema version of the database and the one this build writes.
    fn schema_versions(&self) -> (i64, i64) {
        match &self.kind {
            Kind::Sqlite(s) => (s.schema_version().unwrap(), super::sqlite::SCHEMA_VERSION),
            Kind::Postgres(s, _) => (s.schema_version().unwrap(), super::postgres::SCHEMA_VERSION),
        }
    }

    /// Runs `sql` on the store's own connection (SQLite: the writer).
    fn execute(&self, sql: &str) {
        match &self.kind {
            Kind::Sqlite(s) => s.execute_batch(sql).unwrap(),
            Kind::Postgres(s, _) => s.execute_batch(sql).unwrap(),
        }
    }

    /// From now on every write ending a job `succeeded` fails, as a full disk would in the
    /// middle of the transaction (a trigger).
    fn fail_succeeded(&self) {
        match &self.kind {
            Kind::Sqlite(s) => s
                .execute_batch(
                    "CREATE TEMP TRIGGER fail_succeeded BEFORE UPDATE OF status ON jobs \
                     WHEN NEW.status = 'succeeded' \
                     BEGIN SELECT RAISE(ABORT, 'injected failure'); END;",
                )
                .unwrap(),
            Kind::Postgres(s, _) => s
                .execute_batch(
                    "CREATE OR REPLACE FUNCTION fail_succeeded() RETURNS trigger \
                     LANGUAGE plpgsql AS $$ BEGIN RAISE EXCEPTION 'injected failure'; END $$; \
                     CREATE TRIGGER fail_succeeded BEFORE UPDATE OF status ON jobs \
                     FOR EACH ROW WHEN (NEW.status = 'succeeded') \
                     EXECUTE FUNCTION fail_succeeded();",
                )
                .unwrap(),
        }
    }

    /// Undoes [`fail_succeeded`](Self::fail_succeeded).
    fn allow_succeeded(&self) {
        match &self.kind {
            Kind::Sqlite(s) => s.execute_batch("DROP TRIGGER fail_succeeded").unwrap(),
            Kind::Postgres(s, _) => s
                .execute_batch("DROP TRIGGER fail_succeeded ON jobs")
                .unwrap(),
        }
    }
}

/// Generates `mod sqlite` and `mod postgres`, each with one `#[test]` per named test function
/// (`fn NAME(backend: Backend)`), run on that back end.
macro_rules! on_both_backends {
    ($($name:ident),* $(,)?) => {
        mod sqlite {
            $(
                #[test]
                fn $name() {
                    super::$name(super::Backend::Sqlite);
                }
            )*
        }
        mod postgres {
            $(
                #[test]
                fn $name() {
                    if super::scratch::test_server().is_none() {
                        eprintln!("skipped: JOULEPLAN_TEST_POSTGRES=skip");
                        return;
                    }
                    super::$name(super::Backend::Postgres);
                }
            )*
        }
    };
}

on_both_backends!(
    migrates_to_the_current_version,
    meta_round_trips,
    robot_crud,
    model_versions_count_per_robot_and_one_is_active,
    plans_insert_get_list_delete,
    cycles_are_kept_apart_from_plans,
    datasets_keep_content_apart_from_listing,
    jobs_move_through_their_statuses,
    a_bounded_enqueue_counts_the_queued_jobs_of_its_kind,
    replicas_enqueueing_at_once_never_pass_the_limit,
    deleting_a_robot_deletes_what_refers_to_it,
    store_is_usable_as_a_shared_trait_object,
    a_running_job_can_be_put_back_in_the_queue,
    a_trained_model_and_its_job_end_are_stored_together,
    a_failure_ending_the_job_leaves_no_model,
    a_model_is_not_stored_for_a_job_that_has_ended,
    a_job_is_succeeded_iff_its_model_exists,
    a_claim_holds_a_lease_that_its_runner_renews,
    writes_under_a_lost_claim_are_refused_and_store_nothing,
    only_an_expired_lease_is_taken_over_and_only_once,
    a_job_claimed_before_leases_expires_after_its_last_write,
    reads_do_not_wait_for_a_write_in_progress,
    documents_come_back_as_stored,
);

fn model(robot: &RobotId, activate: bool) -> NewModel {
    NewModel {
        robot_id: robot.clone(),
        method: "rbf-iwoa".into(),
        document: "{\"weights\": [1.0,  2.0]}".into(),
        metrics: json!({"rmse": [0.1]}),
        activate,
    }
}

fn migrates_to_the_current_version(backend: Backend) {
    let store = backend.open();
    let (version, current) = store.schema_versions();
    assert_eq!(version, current);
    assert!(current >= 1);
    store.ping().unwrap();
    store.probe_write().unwrap();
}

#[test]
fn file_store_uses_wal_and_reopens_without_migrating_again() {
    use super::sqlite::SCHEMA_VERSION;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nested").join("db.sqlite3");
    {
        let store = SqliteStore::open(&path).unwrap();
        store.create_robot(&id("arm"), &spec()).unwrap();
        let mode: String = store
            .conn()
            .query_row("PRAGMA journal_mode", [], |r| r.get(0))
            .unwrap();
        assert_eq!(mode, "wal");
    }
    let store = SqliteStore::open(&path).unwrap();
    assert_eq!(store.schema_version().unwrap(), SCHEMA_VERSION);
    assert!(store.robot_exists(&id("arm")).unwrap());
}

#[test]
fn refuses_a_newer_schema() {
    use super::sqlite::SCHEMA_VERSION;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("db.sqlite3");
    {
        let conn = rusqlite::Connection::open(&path).unwrap();
        conn.pragma_update(None, "user_version", SCHEMA_VERSION + 1)
            .unwrap();
    }
    let Err(err) = SqliteStore::open(&path) else {
        panic!("opened a newer database");
    };
    assert!(err.to_string().contains("newer"), "{err}");
}

fn meta_round_trips(backend: Backend) {
    let store = backend.open();
    assert_eq!(store.get_meta("k").unwrap(), None);
    store.set_meta("k", "1").unwrap();
    store.set_meta("k", "2").unwrap();
    assert_eq!(store.get_meta("k").unwrap().as_deref(), Some("2"));
}

fn robot_crud(backend: Backend) {
    let store = backend.open();
    let rid = id("arm");
    let created = store.create_robot(&rid, &spec()).unwrap();
    assert_eq!(created.spec, spec());
    assert_eq!(created.active_model_version, None);
    assert_eq!(created.created_at, created.updated_at);
    assert!(matches!(
        store.create_robot(&rid, &spec()),
        Err(StoreError::Conflict(_))
    ));
    let mut changed = spec();
    changed.name = "renamed".into();
    let replaced = store.replace_robot(&rid, &changed).unwrap();
    assert_eq!(replaced.spec.name, "renamed");
    assert_eq!(replaced.created_at, created.created_at);
    assert!(matches!(
        store.replace_robot(&id("nope"), &changed),
        Err(StoreError::NotFound { .. })
    ));
    store.create_robot(&id("a-first"), &spec()).unwrap();
    let ids: Vec<_> = store
        .list_robots()
        .unwrap()
        .into_iter()
        .map(|r| r.id.to_string())
        .collect();
    assert_eq!(ids, ["a-first", "arm"]);
    assert!(store.delete_robot(&rid).unwrap());
    assert!(!store.delete_robot(&rid).unwrap());
    assert_eq!(store.get_robot(&rid).unwrap(), None);
}

fn model_versions_count_per_robot_and_one_is_active(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let other = id("other");
    store.create_robot(&other, &spec()).unwrap();
    let m1 = store.insert_model(&model(&rid, false)).unwrap();
    let m2 = store.insert_model(&model(&rid, true)).unwrap();
    let o1 = store.insert_model(&model(&other, true)).unwrap();
    assert_eq!((m1.version, m2.version, o1.version), (1, 2, 1));
    assert!(!m1.active && m2.active);
    // The document is kept byte for byte (spacing included); listings carry only its size.
    let full = store.get_model(&rid, 1).unwrap().unwrap();
    assert_eq!(full.document, model(&rid, false).document);
    assert_eq!(m1.size, full.document.len() as i64);
    assert_eq!(store.get_model_info(&rid, 1).unwrap(), Some(m1.clone()));
    assert_eq!(store.get_model_info(&rid, 7).unwrap(), None);
    assert_eq!(store.active_model(&rid).unwrap().unwrap().version, 2);
    assert_eq!(
        store.get_robot(&rid).unwrap().unwrap().active_model_version,
        Some(2)
    );

    let again = store.set_active_model(&rid, 1).unwrap();
    assert!(again.active);
    assert!(!store.get_model(&rid, 2).unwrap().unwrap().active);
    assert_eq!(store.active_model(&other).unwrap().unwrap().version, 1);
    assert!(matches!(
        store.set_active_model(&rid, 9),
        Err(StoreError::NotFound { .. })
    ));

    let versions: Vec<_> = store
        .list_models(&rid)
        .unwrap()
        .iter()
        .map(|m| m.version)
        .collect();
    assert_eq!(versions, [2, 1]);

    // Versions are never reused, even after deleting the newest.
    assert!(store.delete_model(&rid, 2).unwrap());
    assert_eq!(store.insert_model(&model(&rid, false)).unwrap().version, 3);
    assert!(matches!(
        store.insert_model(&model(&id("ghost"), false)),
        Err(StoreError::NotFound { .. })
    ));
}

fn plans_insert_get_list_delete(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let other = id("other");
    store.create_robot(&other, &spec()).unwrap();
    let new = |r: &RobotId, n: i64| NewPlan {
        robot_id: r.clone(),
        request: json!({"n": n}),
        plan: json!({"energy": n}),
    };
    let p1 = store.insert_plan(&new(&rid, 1)).unwrap();
    let p2 = store.insert_plan(&new(&rid, 2)).unwrap();
    store.insert_plan(&new(&other, 3)).unwrap();
    assert!(p1.id.starts_with("plan_"));
    assert_eq!(store.get_plan(&p1.id).unwrap().unwrap(), p1);
    let listed = store.list_plans(&ListFilter::robot(&rid)).unwrap();
    assert_eq!(
        listed.iter().map(|p| &p.id).collect::<Vec<_>>(),
        [&p2.id, &p1.id]
    );
    assert_eq!(store.list_plans(&ListFilter::default()).unwrap().len(), 3);
    let limited = ListFilter {
        limit: Some(1),
        ..ListFilter::default()
    };
    assert_eq!(store.list_plans(&limited).unwrap().len(), 1);
    // Summaries drop the samples and keep the rest.
    let sampled = store
        .insert_plan(&NewPlan {
            robot_id: rid.clone(),
            request: json!({}),
            plan: json!({"energy_j": 4.5, "samples": [{"t": 0.0}]}),
        })
        .unwrap();
    let summaries = store.list_plan_summaries(&ListFilter::robot(&rid)).unwrap();
    assert_eq!(summaries.len(), 3);
    assert_eq!(summaries[0].id, sampled.id);
    assert_eq!(summaries[0].plan, json!({"energy_j": 4.5}));
    assert_eq!(summaries[1].plan, p2.plan);
    assert!(store.delete_plan(&p1.id).unwrap());
    assert_eq!(store.get_plan(&p1.id).unwrap(), None);
    assert!(matches!(
        store.insert_plan(&new(&id("ghost"), 0)),
        Err(StoreError::NotFound { .. })
    ));
}

fn datasets_keep_content_apart_from_listing(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let content = b"t,q1\n0,0.5\n".to_vec();
    let info = store
        .insert_dataset(&NewDataset {
            robot_id: rid.clone(),
            summary: json!({"samples": 1}),
            format: DatasetFormat::Csv,
            content: content.clone(),
        })
        .unwrap();
    assert_eq!(info.size, content.len() as i64);
    let got = store.get_dataset(&info.id).unwrap().unwrap();
    assert_eq!(got.content, content);
    assert_eq!(got.info, info);
    assert_eq!(
        store.list_datasets(&ListFilter::robot(&rid)).unwrap(),
        std::slice::from_ref(&info)
    );
    assert!(
        store
            .list_datasets(&ListFilter::robot(&id("other")))
            .unwrap()
            .is_empty()
    );
    assert!(store.delete_dataset(&info.id).unwrap());
    assert_eq!(store.get_dataset(&info.id).unwrap(), None);
}

fn queued_count(store: &dyn Store, kind: &str) -> usize {
    store
        .list_jobs(&ListFilter {
            kind: Some(kind.into()),
            status: Some(JobStatus::Queued),
            ..ListFilter::default()
        })
        .unwrap()
        .len()
}

fn a_bounded_enqueue_counts_the_queued_jobs_of_its_kind(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let new = |kind: &str| NewJob {
        robot_id: rid.clone(),
        kind: kind.into(),
        settings: json!({}),
    };
    let first = store.insert_job_within(&new("train"), 2).unwrap().unwrap();
    assert_eq!(first.status, JobStatus::Queued);
    assert!(store.insert_job_within(&new("train"), 2).unwrap().is_some());
    // Jobs of another kind do not count, and a refusal writes nothing.
    store.insert_job(&new("plan")).unwrap();
    assert_eq!(store.insert_job_within(&new("train"), 2).unwrap(), None);
    assert_eq!(queued_count(&*store, "train"), 2);
    let plan = store.insert_job_within(&new("plan"), 2).unwrap().unwrap();
    assert_eq!(plan.kind, "plan");
    // A running job is no longer queued.
    store
        .claim_next_job(&["train"], &TEST_LEASE)
        .unwrap()
        .unwrap();
    assert!(store.insert_job_within(&new("train"), 2).unwrap().is_some());
    assert_eq!(store.insert_job_within(&new("train"), 2).unwrap(), None);
    assert_eq!(store.insert_job_within(&new("plan"), 0).unwrap(), None);
    let ghost = NewJob {
        robot_id: id("ghost"),
        ..new("train")
    };
    assert!(matches!(
        store.insert_job_within(&ghost, 10),
        Err(StoreError::NotFound { what: "robot", .. })
    ));
}

/// Eight threads on two handles of one database (two processes of one SQLite file, two
/// replicas of one PostgreSQL database) enqueue at once under one limit: exactly the limit
/// gets in.
fn replicas_enqueueing_at_once_never_pass_the_limit(backend: Backend) {
    const LIMIT: usize = 6;
    let first = backend.open_durable();
    let rid = id("arm");
    first.create_robot(&rid, &spec()).unwrap();
    let stores = [first.shared(), first.second_handle()];
    let start = Arc::new(std::sync::Barrier::new(8));
    let threads: Vec<_> = (0..8)
        .map(|t| {
            let store = stores[t % 2].clone();
            let (start, rid) = (start.clone(), rid.clone());
            std::thread::spawn(move || {
                start.wait();
                (0..4)
                    .filter(|n| {
                        let job = NewJob {
                            robot_id: rid.clone(),
                            kind: "train".into(),
                            settings: json!({"thread": t, "n": n}),
                        };
                        store.insert_job_within(&job, LIMIT).unwrap().is_some()
                    })
                    .count()
            })
        })
        .collect();
    let accepted: usize = threads.into_iter().map(|h| h.join().unwrap()).sum();
    assert_eq!(accepted, LIMIT);
    assert_eq!(queued_count(&*first, "train"), LIMIT);
}

fn jobs_move_through_their_statuses(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let new = |kind: &str| NewJob {
        robot_id: rid.clone(),
        kind: kind.into(),
        settings: json!({"iterations": 10}),
    };
    let a = store.insert_job(&new("identify")).unwrap();
    let b = store.insert_job(&new("plan")).unwrap();
    let c = store.insert_job(&new("identify")).unwrap();
    assert_eq!(a.status, JobStatus::Queued);
    assert!(a.started_at.is_none());

    // Oldest queued job of the asked kinds first.
    let claimed = store
        .claim_next_job(&["plan"], &TEST_LEASE)
        .unwrap()
        .unwrap();
    assert_eq!(claimed.id, b.id);
    assert_eq!(claimed.status, JobStatus::Running);
    assert!(claimed.started_at.is_some());
    let claimed = store.claim_next_job(&[], &TEST_LEASE).unwrap().unwrap();
    assert_eq!(claimed.id, a.id);

    let progressed = store
        .update_job_progress(
            &a.id,
            claimed.attempt,
            &json!({"step": "train", "fraction": 0.5}),
        )
        .unwrap();
    assert_eq!(
        progressed.progress,
        Some(json!({"step": "train", "fraction": 0.5}))
    );
    assert!(matches!(
        store.update_job_progress(&c.id, 0, &json!({})),
        Err(StoreError::Conflict(_))
    ));

    let done = store
        .finish_job(
            &a.id,
            None,
            &JobOutcome::Succeeded(json!({"model_version": 1})),
        )
        .unwrap();
    assert_eq!(done.status, JobStatus::Succeeded);
    assert_eq!(done.result, Some(json!({"model_version": 1})));
    assert!(done.finished_at.is_some());
    assert!(matches!(
        store.finish_job(&a.id, None, &JobOutcome::Canceled),
        Err(StoreError::Conflict(_))
    ));

    // Cancel: a queued job ends at once, a running one is flagged.
    let canceled = store.request_job_cancel(&c.id).unwrap();
    assert_eq!(canceled.status, JobStatus::Canceled);
    let flagged = store.request_job_cancel(&b.id).unwrap();
    assert_eq!(flagged.status, JobStatus::Running);
    assert!(flagged.cancel_requested);
    assert_eq!(store.request_job_cancel(&a.id).unwrap(), done);
    assert!(store.claim_next_job(&[], &TEST_LEASE).unwrap().is_none());

    let filter = ListFilter {
        robot_id: Some(rid.clone()),
        kind: Some("identify".into()),
        status: Some(JobStatus::Canceled),
        limit: None,
    };
    let listed = store.list_jobs(&filter).unwrap();
    assert_eq!(listed.len(), 1);
    assert_eq!(listed[0].id, c.id);
    assert_eq!(store.list_jobs(&ListFilter::default()).unwrap().len(), 3);

    // A restart fails what was running.
    assert_eq!(store.fail_interrupted_jobs("restarted").unwrap(), 1);
    let b = store.get_job(&b.id).unwrap().unwrap();
    assert_eq!(b.status, JobStatus::Failed);
    assert_eq!(b.error.as_deref(), Some("restarted"));

    assert!(store.delete_job(&b.id).unwrap());
    assert!(store.get_job(&b.id).unwrap().is_none());
    assert!(matches!(
        store.request_job_cancel("job_missing"),
        Err(StoreError::NotFound { .. })
    ));
}

fn deleting_a_robot_deletes_what_refers_to_it(backend: Backend) {
    let (store, rid) = backend.with_robot();
    store.insert_model(&model(&rid, true)).unwrap();
    let plan = store
        .insert_plan(&NewPlan {
            robot_id: rid.clone(),
            request: json!({}),
            plan: json!({}),
        })
        .unwrap();
    let ds = store
        .insert_dataset(&NewDataset {
            robot_id: rid.clone(),
            summary: json!({}),
            format: DatasetFormat::Json,
            content: b"[]".to_vec(),
        })
        .unwrap();
    let job = store
        .insert_job(&NewJob {
            robot_id: rid.clone(),
            kind: "identify".into(),
            settings: json!({}),
        })
        .unwrap();
    assert!(store.delete_robot(&rid).unwrap());
    assert!(store.list_models(&rid).unwrap().is_empty());
    assert!(store.get_plan(&plan.id).unwrap().is_none());
    assert!(store.get_dataset(&ds.id).unwrap().is_none());
    assert!(store.get_job(&job.id).unwrap().is_none());
}

fn store_is_usable_as_a_shared_trait_object(backend: Backend) {
    let backing = backend.open();
    let store = backing.shared();
    let handles: Vec<_> = (0..4)
        .map(|i| {
            let store = store.clone();
            std::thread::spawn(move || {
                let rid = RobotId::parse(&format!("arm-{i}")).unwrap();
                store.create_robot(&rid, &spec()).unwrap();
                store.insert_model(&model(&rid, true)).unwrap();
            })
        })
        .collect();
    for h in handles {
        h.join().unwrap();
    }
    assert_eq!(store.list_robots().unwrap().len(), 4);
}

fn a_running_job_can_be_put_back_in_the_queue(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let new = |n: i64| NewJob {
        robot_id: rid.clone(),
        kind: "train".into(),
        settings: json!({"n": n}),
    };
    let first = store.insert_job(&new(1)).unwrap();
    let second = store.insert_job(&new(2)).unwrap();
    let claimed = store
        .claim_next_job(&["train"], &TEST_LEASE)
        .unwrap()
        .unwrap();
    assert_eq!(claimed.id, first.id);
    store
        .update_job_progress(&first.id, claimed.attempt, &json!({"iteration": 3}))
        .unwrap();
    let requeued = store.requeue_job(&first.id, None).unwrap();
    assert_eq!(requeued.status, JobStatus::Queued);
    assert_eq!(requeued.started_at, None);
    assert_eq!(requeued.progress, None);
    assert_eq!(requeued.created_at, first.created_at);
    // It keeps its place at the head of the queue.
    let again = store
        .claim_next_job(&["train"], &TEST_LEASE)
        .unwrap()
        .unwrap();
    assert_eq!(again.id, first.id);
    assert!(matches!(
        store.requeue_job(&second.id, None),
        Err(StoreError::Conflict(_))
    ));
    assert!(matches!(
        store.requeue_job("job_missing", None),
        Err(StoreError::NotFound { .. })
    ));
}

fn running_job(store: &dyn Store, robot: &RobotId) -> JobRecord {
    let job = store
        .insert_job(&NewJob {
            robot_id: robot.clone(),
            kind: "train".into(),
            settings: json!({}),
        })
        .unwrap();
    let claimed = store.claim_next_job(&[], &TEST_LEASE).unwrap().unwrap();
    assert_eq!(claimed.id, job.id);
    claimed
}

fn job_of(store: &dyn Store, robot: &RobotId, settings: Value) -> JobRecord {
    store
        .insert_job(&NewJob {
            robot_id: robot.clone(),
            kind: "train".into(),
            settings,
        })
        .unwrap()
}

fn lease(owner: &str, duration_ms: i64) -> Lease<'_> {
    Lease { owner, duration_ms }
}

fn a_claim_holds_a_lease_that_its_runner_renews(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let job = job_of(&*store, &rid, json!({}));
    assert_eq!(job.attempt, 0);
    assert_eq!(job.lease_owner, None);
    assert_eq!(job.lease_expires_at, None);
    let before = now_ms();
    let claimed = store
        .claim_next_job(&[], &lease("replica-a", 60_000))
        .unwrap()
        .unwrap();
    assert_eq!(claimed.attempt, 1);
    assert_eq!(claimed.lease_owner.as_deref(), Some("replica-a"));
    let until = claimed.lease_expires_at.unwrap();
    assert!(
        until >= before + 60_000 && until <= now_ms() + 60_000,
        "{until}"
    );
    assert!(!claimed.lease_expired(now_ms()));
    assert!(claimed.lease_expired(until));

    // The heartbeat moves the end forward and answers with the row: a cancel shows in it.
    store.request_job_cancel(&job.id).unwrap();
    let renewed = store
        .renew_job_lease(&job.id, 1, &lease("replica-a", 120_000))
        .unwrap();
    assert!(renewed.lease_expires_at.unwrap() >= until + 59_000);
    assert!(renewed.cancel_requested);
    assert_eq!(renewed.status, JobStatus::Running);

    // The end releases the lease and keeps the owner (who ran it) and the attempt.
    let ended = store
        .finish_job(&job.id, Some(1), &JobOutcome::Canceled)
        .unwrap();
    assert_eq!(ended.status, JobStatus::Canceled);
    assert_eq!(ended.lease_expires_at, None);
    assert_eq!(ended.lease_owner.as_deref(), Some("replica-a"));
    assert_eq!(ended.attempt, 1);
    let err = store
        .renew_job_lease(&job.id, 1, &lease("replica-a", 1_000))
        .unwrap_err();
    assert!(matches!(err, StoreError::Conflict(_)), "{err:?}");
    assert!(err.to_string().contains("already ended"), "{err}");
    assert!(matches!(
        store.renew_job_lease("job_missing", 1, &lease("replica-a", 1_000)),
        Err(StoreError::NotFound { .. })
    ));

    // A requeued job counts its next claim.
    let job = job_of(&*store, &rid, json!({}));
    store.claim_next_job(&[], &lease("replica-a", 1)).unwrap();
    let requeued = store.requeue_job(&job.id, Some(1)).unwrap();
    assert_eq!(requeued.lease_expires_at, None);
    let again = store
        .claim_next_job(&[], &lease("replica-b", 60_000))
        .unwrap()
        .unwrap();
    assert_eq!((again.id.as_str(), again.attempt), (job.id.as_str(), 2));
    assert_eq!(again.lease_owner.as_deref(), Some("replica-b"));
}

/// A runner whose job was taken over (its lease ran out, another runner claimed the job
/// again) can no longer write anything for it: not its progress, not its end, not a model.
fn writes_under_a_lost_claim_are_refused_and_store_nothing(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let job = job_of(&*store, &rid, json!({}));
    let first = store
        .claim_next_job(&[], &lease("replica-a", 0))
        .unwrap()
        .unwrap();
    let taken = store.take_over_job(&job.id, first.attempt, None).unwrap();
    assert_eq!(taken.unwrap().status, JobStatus::Queued);
    let second = store
        .claim_next_job(&[], &lease("replica-b", 60_000))
        .unwrap()
        .unwrap();
    assert_eq!(second.attempt, first.attempt + 1);

    let lost = |e: StoreError| {
        assert!(matches!(e, StoreError::Conflict(_)), "{e:?}");
        assert!(e.to_string().contains("another runner took it over"), "{e}");
    };
    lost(
        store
            .update_job_progress(&job.id, first.attempt, &json!({"iteration": 9}))
            .unwrap_err(),
    );
    lost(
        store
            .renew_job_lease(&job.id, first.attempt, &lease("replica-a", 60_000))
            .unwrap_err(),
    );
    lost(
        store
            .finish_job(&job.id, Some(first.attempt), &JobOutcome::Canceled)
            .unwrap_err(),
    );
    lost(store.requeue_job(&job.id, Some(first.attempt)).unwrap_err());
    lost(
        store
            .finish_job_with_model(&job.id, Some(first.attempt), &model(&rid, true), &result_of)
            .unwrap_err(),
    );
    assert!(store.list_models(&rid).unwrap().is_empty());
    // The new claim's writes go through, and its model is the one stored.
    let stored = store.get_job(&job.id).unwrap().unwrap();
    assert_eq!(stored.status, JobStatus::Running);
    assert_eq!(stored.lease_owner.as_deref(), Some("replica-b"));
    store
        .update_job_progress(&job.id, second.attempt, &json!({"iteration": 1}))
        .unwrap();
    let (info, ended) = store
        .finish_job_with_model(
            &job.id,
            Some(second.attempt),
            &model(&rid, true),
            &result_of,
        )
        .unwrap();
    assert_eq!(info.version, 1);
    assert_eq!(ended.status, JobStatus::Succeeded);
    assert_eq!(store.list_models(&rid).unwrap().len(), 1);
}

/// A running job without a lease (a row a build from before leases claimed, as a rolling
/// upgrade leaves it) is not taken over while its runner keeps writing, and is once it has
/// been silent for `LEGACY_LEASE_MS`.
fn a_job_claimed_before_leases_expires_after_its_last_write(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let job = job_of(&*store, &rid, json!({}));
    let claim = store
        .claim_next_job(&[], &lease("replica-a", 0))
        .unwrap()
        .unwrap();
    let legacy = |silent_ms: i64| {
        store.execute(&format!(
            "UPDATE jobs SET lease_owner = NULL, lease_expires_at = NULL, updated_at = {} \
             WHERE id = '{}'",
            now_ms() - silent_ms,
            job.id
        ));
        store.get_job(&job.id).unwrap().unwrap()
    };
    // Written a second ago: alive, for the predicate and for the store's conditional write.
    let fresh = legacy(1_000);
    assert_eq!(fresh.lease_expires_at, None);
    assert!(!fresh.lease_expired(now_ms()));
    assert_eq!(
        store.take_over_job(&job.id, claim.attempt, None).unwrap(),
        None
    );
    assert_eq!(
        store.get_job(&job.id).unwrap().unwrap().status,
        JobStatus::Running
    );
    // Silent for longer than the legacy lease: expired, and taken over once.
    let silent = legacy(LEGACY_LEASE_MS + 1_000);
    assert!(silent.lease_expired(now_ms()));
    let taken = store.take_over_job(&job.id, claim.attempt, None).unwrap();
    assert_eq!(taken.map(|j| j.status), Some(JobStatus::Queued));
    assert_eq!(
        store.take_over_job(&job.id, claim.attempt, None).unwrap(),
        None
    );
}

fn only_an_expired_lease_is_taken_over_and_only_once(backend: Backend) {
    let (store, rid) = backend.with_robot();
    // A live lease is not taken over.
    let live = job_of(&*store, &rid, json!({}));
    let held = store
        .claim_next_job(&[], &lease("replica-a", 60_000))
        .unwrap()
        .unwrap();
    assert_eq!(
        store.take_over_job(&live.id, held.attempt, None).unwrap(),
        None
    );
    assert_eq!(
        store
            .take_over_job(&live.id, held.attempt, Some(&JobOutcome::Canceled))
            .unwrap(),
        None
    );
    assert_eq!(
        store.get_job(&live.id).unwrap().unwrap().status,
        JobStatus::Running
    );
    // An expired one is, once: the second taker (same stale view) finds nothing to take.
    let dead = job_of(&*store, &rid, json!({}));
    let claim = store
        .claim_next_job(&[], &lease("replica-a", 0))
        .unwrap()
        .unwrap();
    assert_eq!(claim.id, dead.id);
    let failed = JobOutcome::Failed("interrupted".into());
    let first = store
        .take_over_job(&dead.id, claim.attempt, Some(&failed))
        .unwrap();
    let first = first.unwrap();
    assert_eq!(first.status, JobStatus::Failed);
    assert_eq!(first.error.as_deref(), Some("interrupted"));
    assert_eq!(first.lease_expires_at, None);
    assert_eq!(
        store.take_over_job(&dead.id, claim.attempt, None).unwrap(),
        None
    );
    assert_eq!(
        store.get_job(&dead.id).unwrap().unwrap().status,
        JobStatus::Failed
    );
    // A lease renewed after the taker looked keeps its job: the taker's view is stale.
    let renewed = job_of(&*store, &rid, json!({}));
    let claim = store
        .claim_next_job(&[], &lease("replica-a", 0))
        .unwrap()
        .unwrap();
    assert_eq!(claim.id, renewed.id);
    assert!(
        store
            .get_job(&renewed.id)
            .unwrap()
            .unwrap()
            .lease_expired(now_ms())
    );
    store
        .renew_job_lease(&renewed.id, claim.attempt, &lease("replica-a", 60_000))
        .unwrap();
    assert_eq!(
        store
            .take_over_job(&renewed.id, claim.attempt, None)
            .unwrap(),
        None
    );
    assert_eq!(store.take_over_job("job_missing", 1, None).unwrap(), None);
}

fn result_of(info: &ModelInfo) -> Value {
    json!({"model_version": info.version})
}

fn a_trained_model_and_its_job_end_are_stored_together(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let job = running_job(&*store, &rid);
    let (info, ended) = store
        .finish_job_with_model(&job.id, None, &model(&rid, true), &result_of)
        .unwrap();
    assert_eq!(info.version, 1);
    assert!(info.active);
    assert_eq!(ended.status, JobStatus::Succeeded);
    assert_eq!(ended.result, Some(json!({"model_version": 1})));
    assert_eq!(store.get_job(&job.id).unwrap().unwrap(), ended);
    assert_eq!(store.active_model(&rid).unwrap().unwrap().version, 1);
}

fn a_failure_ending_the_job_leaves_no_model(backend: Backend) {
    let (store, rid) = backend.with_robot();
    store.insert_model(&model(&rid, true)).unwrap();
    let job = running_job(&*store, &rid);
    store.fail_succeeded();
    let err = store
        .finish_job_with_model(&job.id, None, &model(&rid, true), &result_of)
        .unwrap_err();
    assert!(matches!(err, StoreError::Backend(_)), "{err:?}");
    assert!(err.to_string().contains("injected failure"), "{err}");
    // Neither half happened: no version 2, version 1 still active, the job still running.
    let models = store.list_models(&rid).unwrap();
    assert_eq!(models.len(), 1, "{models:?}");
    assert_eq!(store.active_model(&rid).unwrap().unwrap().version, 1);
    assert_eq!(
        store.get_job(&job.id).unwrap().unwrap().status,
        JobStatus::Running
    );
    // The version number was not used up either.
    store.allow_succeeded();
    let (info, _) = store
        .finish_job_with_model(&job.id, None, &model(&rid, true), &result_of)
        .unwrap();
    assert_eq!(info.version, 2);
}

fn a_model_is_not_stored_for_a_job_that_has_ended(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let job = running_job(&*store, &rid);
    store
        .finish_job(&job.id, None, &JobOutcome::Canceled)
        .unwrap();
    let err = store
        .finish_job_with_model(&job.id, None, &model(&rid, true), &result_of)
        .unwrap_err();
    assert!(matches!(err, StoreError::Conflict(_)), "{err:?}");
    assert!(store.list_models(&rid).unwrap().is_empty());
    let gone = store
        .finish_job_with_model("job_missing", None, &model(&rid, true), &result_of)
        .unwrap_err();
    assert!(matches!(gone, StoreError::NotFound { .. }), "{gone:?}");
    assert!(store.list_models(&rid).unwrap().is_empty());
}

/// Whatever the job's state, a job is succeeded exactly when its model is stored.
fn a_job_is_succeeded_iff_its_model_exists(backend: Backend) {
    let (store, rid) = backend.with_robot();
    for inject in [false, true, false] {
        let job = running_job(&*store, &rid);
        if inject {
            store.fail_succeeded();
        }
        let stored = store.finish_job_with_model(&job.id, None, &model(&rid, false), &result_of);
        if inject {
            store.allow_succeeded();
        }
        let status = store.get_job(&job.id).unwrap().unwrap().status;
        assert_eq!(stored.is_ok(), !inject);
        let version = stored.ok().map(|(info, _)| info.version);
        let model_exists = version
            .map(|v| store.get_model(&rid, v).unwrap().is_some())
            .unwrap_or(false);
        assert_eq!(status == JobStatus::Succeeded, model_exists);
        // Clean up a job left running so the next iteration claims its own.
        if status == JobStatus::Running {
            store
                .finish_job(&job.id, None, &JobOutcome::Failed("x".into()))
                .unwrap();
        }
    }
    assert_eq!(
        store
            .list_models(&rid)
            .unwrap()
            .iter()
            .map(|m| m.version)
            .collect::<Vec<_>>(),
        vec![2, 1]
    );
}

/// Reads go to the read connections of a file database: they answer, with the last committed
/// state, while a write transaction holds the writing connection.
fn reads_do_not_wait_for_a_write_in_progress(backend: Backend) {
    use std::sync::mpsc;
    use std::time::Duration;

    let store = Arc::new(backend.open_durable());
    let rid = id("arm");
    store.create_robot(&rid, &spec()).unwrap();
    // A write made just before is visible to the reads at once.
    assert!(store.robot_exists(&rid).unwrap());

    let (held_tx, held_rx) = mpsc::channel();
    let (release_tx, release_rx) = mpsc::channel::<()>();
    let writer = {
        let store = store.clone();
        std::thread::spawn(move || {
            store.hold_write("DELETE FROM robots", || {
                held_tx.send(()).unwrap();
                let _ = release_rx.recv_timeout(Duration::from_secs(30));
            });
        })
    };
    held_rx.recv().unwrap();
    let (done_tx, done_rx) = mpsc::channel();
    let reader = {
        let store = store.clone();
        let rid = rid.clone();
        std::thread::spawn(move || {
            let answers = (
                store.ping().is_ok() && store.probe_write().is_ok(),
                store.list_robots().map(|r| r.len()).ok(),
                store.get_robot(&rid).map(|r| r.is_some()).ok(),
                store
                    .list_jobs(&ListFilter::default())
                    .map(|j| j.len())
                    .ok(),
            );
            let _ = done_tx.send(answers);
        })
    };
    let answers = done_rx.recv_timeout(Duration::from_secs(2));
    release_tx.send(()).unwrap();
    writer.join().unwrap();
    reader.join().unwrap();
    let answers = answers.expect("the reads waited for the write transaction");
    // The uncommitted delete is not seen.
    assert_eq!(answers, (true, Some(1), Some(true), Some(0)));
    // And rolled back it never happened.
    assert!(store.robot_exists(&rid).unwrap());
}

#[test]
fn a_store_at_its_size_limit_fails_writes_as_unavailable_and_still_reads() {
    let store = SqliteStore::in_memory().unwrap();
    let rid = id("arm");
    store.create_robot(&rid, &spec()).unwrap();
    store.limit_size(0).unwrap();
    // A document of many pages cannot fit in the pages the database already has.
    let big = NewPlan {
        robot_id: rid.clone(),
        request: json!({}),
        plan: json!({"samples": vec![1.0_f64; 50_000]}),
    };
    let err = store.insert_plan(&big).unwrap_err();
    assert!(matches!(err, StoreError::Unavailable(_)), "{err:?}");
    assert!(err.to_string().contains("full"), "{err}");
    assert!(store.get_robot(&rid).unwrap().is_some());
    assert!(
        store
            .list_plans(&ListFilter::robot(&rid))
            .unwrap()
            .is_empty()
    );
    // Room again: the same write goes through.
    store.limit_size(1 << 30).unwrap();
    store.insert_plan(&big).unwrap();
    store.probe_write().unwrap();
}

fn cycles_are_kept_apart_from_plans(backend: Backend) {
    let (store, rid) = backend.with_robot();
    let cycle = store
        .insert_cycle(&NewPlan {
            robot_id: rid.clone(),
            request: json!({"waypoints": 3}),
            plan: json!({"cycle_time_s": 2.5, "samples": [[0.0, 1.0]]}),
        })
        .unwrap();
    assert!(cycle.id.starts_with("cycle_"));
    assert_eq!(store.get_cycle(&cycle.id).unwrap().unwrap(), cycle);
    assert_eq!(store.get_plan(&cycle.id).unwrap(), None);
    assert!(
        store
            .list_plans(&ListFilter::robot(&rid))
            .unwrap()
            .is_empty()
    );
    let listed = store
        .list_cycle_summaries(&ListFilter::robot(&rid))
        .unwrap();
    assert_eq!(listed.len(), 1);
    assert_eq!(listed[0].plan, json!({"cycle_time_s": 2.5}));
    assert!(!store.delete_plan(&cycle.id).unwrap());
    assert!(store.delete_cycle(&cycle.id).unwrap());
    assert_eq!(store.get_cycle(&cycle.id).unwrap(), None);
    assert!(matches!(
        store.insert_cycle(&NewPlan {
            robot_id: id("ghost"),
            request: json!({}),
            plan: json!({}),
        }),
        Err(StoreError::NotFound { .. })
    ));
}

/// Documents, numbers and bytes come back exactly as they were stored, on either back end.
fn documents_come_back_as_stored(backend: Backend) {
    let (store, rid) = backend.with_robot();
    // A model document keeps its bytes: spacing, key order, escapes, non-ASCII text.
    let document = "{ \"z\": 1,\n  \"a\": [0.1, 1e-300, 12345678901234567890],\t\"name\": \"Gr\u{fc}\u{df}e \\u00e9 \\\"q\\\"\" }";
    let info = store
        .insert_model(&NewModel {
            document: document.to_owned(),
            ..model(&rid, true)
        })
        .unwrap();
    assert_eq!(info.size, document.len() as i64);
    assert_eq!(
        store
            .get_model(&rid, info.version)
            .unwrap()
            .unwrap()
            .document,
        document
    );
    // Values round-trip, also through a plan listing without samples.
    let plan = json!({
        "energy_j": 0.1 + 0.2,
        "tiny": 5e-324,
        "big": u64::MAX,
        "negative": -7,
        "text": "\u{1f916} \u{0} tab\t",
        "nested": {"samples": [1, 2]},
        "samples": [{"t": 0.0, "q": [1.0, -2.5]}],
    });
    let stored = store
        .insert_plan(&NewPlan {
            robot_id: rid.clone(),
            request: json!({"empty": {}, "list": []}),
            plan: plan.clone(),
        })
        .unwrap();
    let got = store.get_plan(&stored.id).unwrap().unwrap();
    assert_eq!(got.plan, plan);
    assert_eq!(got.request, json!({"empty": {}, "list": []}));
    let summary = &store.list_plan_summaries(&ListFilter::robot(&rid)).unwrap()[0];
    let mut expected = plan.clone();
    expected.as_object_mut().unwrap().remove("samples");
    assert_eq!(summary.plan, expected);
    // Dataset content is bytes, all 256 values.
    let content: Vec<u8> = (0..=255u8).chain([0, 0, 255]).collect();
    let ds = store
        .insert_dataset(&NewDataset {
            robot_id: rid.clone(),
            summary: json!({"samples": 0}),
            format: DatasetFormat::CsvGzip,
            content: content.clone(),
        })
        .unwrap();
    let got = store.get_dataset(&ds.id).unwrap().unwrap();
    assert_eq!(got.content, content);
    assert_eq!(got.info.format, DatasetFormat::CsvGzip);
    assert_eq!(got.info.size, content.len() as i64);
}

/// Tests of the PostgreSQL store's own features: several stores (replicas) on one database.
mod postgres_only {
    use std::sync::{Arc, Barrier};
    use std::time::{Duration, Instant};

    use super::super::postgres::{MIGRATIONS, SCHEMA_VERSION};
    use super::*;

    /// The server, or `None` (the test returns) when `JOULEPLAN_TEST_POSTGRES=skip`.
    fn server() -> Option<String> {
        let server = scratch::test_server();
        if server.is_none() {
            eprintln!("skipped: JOULEPLAN_TEST_POSTGRES=skip");
        }
        server
    }

    fn open(url: &str) -> PostgresStore {
        PostgresStore::open(url, &PostgresOptions::default()).unwrap()
    }

    fn client(url: &str) -> ::postgres::Client {
        ::postgres::Client::connect(url, ::postgres::NoTls).unwrap()
    }

    #[test]
    fn replicas_starting_at_once_migrate_once() {
        if server().is_none() {
            return;
        }
        let db = scratch_db();
        let start = Arc::new(Barrier::new(4));
        let starting: Vec<_> = (0..4)
            .map(|_| {
                let url = db.url().to_owned();
                let start = start.clone();
                std::thread::spawn(move || {
                    start.wait();
                    PostgresStore::open(&url, &PostgresOptions::default())
                })
            })
            .collect();
        let opened: Vec<_> = starting.into_iter().map(|h| h.join().unwrap()).collect();
        for store in &opened {
            let store = store.as_ref().unwrap();
            assert_eq!(store.schema_version().unwrap(), SCHEMA_VERSION);
        }
        drop(opened);
        let rows = client(db.url())
            .query(
                "SELECT version FROM schema_migrations ORDER BY version",
                &[],
            )
            .unwrap();
        let versions: Vec<i64> = rows.iter().map(|r| r.get(0)).collect();
        let expected: Vec<i64> = MIGRATIONS.iter().map(|(v, _, _)| *v).collect();
        assert_eq!(versions, expected);
        // Reopening finds nothing to do and keeps the data.
        let store = open(db.url());
        store.create_robot(&id("arm"), &spec()).unwrap();
        drop(store);
        assert!(open(db.url()).robot_exists(&id("arm")).unwrap());
    }

    /// Replicas starting at once on an empty database seed it once: one reference robot with
    /// one model.
    #[test]
    fn replicas_starting_at_once_seed_once() {
        if server().is_none() {
            return;
        }
        let db = scratch_db();
        let stores: Vec<Arc<dyn Store>> = (0..2)
            .map(|_| Arc::new(open(db.url())) as Arc<dyn Store>)
            .collect();
        let start = Arc::new(Barrier::new(4));
        let seeding: Vec<_> = (0..4)
            .map(|i| {
                let store = stores[i % 2].clone();
                let start = start.clone();
                std::thread::spawn(move || {
                    start.wait();
                    crate::service::seed_defaults(store.as_ref()).unwrap()
                })
            })
            .collect();
        let ran: Vec<Vec<&str>> = seeding.into_iter().map(|h| h.join().unwrap()).collect();
        // One of them ran both steps, the others none.
        assert_eq!(ran.iter().filter(|r| r.len() == 2).count(), 1, "{ran:?}");
        assert_eq!(ran.iter().filter(|r| r.is_empty()).count(), 3, "{ran:?}");
        let robots = stores[1].list_robots().unwrap();
        assert_eq!(robots.len(), 1);
        let models = stores[0].list_models(&robots[0].id).unwrap();
        assert_eq!(models.len(), 1, "{models:?}");
        assert_eq!(robots[0].active_model_version, Some(1));
    }

    #[test]
    fn refuses_a_newer_schema() {
        if server().is_none() {
            return;
        }
        let db = scratch_db();
        drop(open(db.url()));
        client(db.url())
            .execute(
                "INSERT INTO schema_migrations (version, description, applied_at) \
                 VALUES ($1, 'from the future', 0)",
                &[&(SCHEMA_VERSION + 1)],
            )
            .unwrap();
        let Err(err) = PostgresStore::open(db.url(), &PostgresOptions::default()) else {
            panic!("opened a newer database");
        };
        assert!(matches!(err, StoreError::Backend(_)), "{err:?}");
        assert!(err.to_string().contains("newer"), "{err}");
    }

    /// Two replicas claiming from one queue at once: every job is taken exactly once.
    #[test]
    fn replicas_never_claim_the_same_job() {
        if server().is_none() {
            return;
        }
        let db = scratch_db();
        let a: Arc<dyn Store> = Arc::new(open(db.url()));
        let b: Arc<dyn Store> = Arc::new(open(db.url()));
        let rid = id("arm");
        a.create_robot(&rid, &spec()).unwrap();
        let mut queued: Vec<String> = (0..40)
            .map(|n| {
                a.insert_job(&NewJob {
                    robot_id: rid.clone(),
                    kind: "train".into(),
                    settings: json!({"n": n}),
                })
                .unwrap()
                .id
            })
            .collect();
        let start = Arc::new(Barrier::new(4));
        let workers: Vec<_> = [&a, &a, &b, &b]
            .into_iter()
            .map(|store| {
                let store = store.clone();
                let start = start.clone();
                std::thread::spawn(move || {
                    start.wait();
                    let mut mine = Vec::new();
                    while let Some(job) = store.claim_next_job(&["train"], &TEST_LEASE).unwrap() {
                        assert_eq!(job.status, JobStatus::Running);
                        mine.push(job.id);
                    }
                    mine
                })
            })
            .collect();
        let mut claimed: Vec<String> = workers
            .into_iter()
            .flat_map(|h| h.join().unwrap())
            .collect();
        claimed.sort();
        queued.sort();
        assert_eq!(claimed, queued);
        assert!(b.claim_next_job(&[], &TEST_LEASE).unwrap().is_none());
    }

    /// A call that waits for a row lock longer than the lock timeout fails as unavailable, and
    /// a call that finds every pooled connection busy past the acquire timeout too; both pass
    /// once the lock is released.
    #[test]
    fn lock_and_pool_waits_fail_as_unavailable() {
        if server().is_none() {
            return;
        }
        let db = scratch_db();
        let url = format!("{}?options=-c%20lock_timeout%3D300", db.url());
        let options = PostgresOptions {
            pool_size: 2,
            // Shorter than the lock timeout: a call finds both connections held.
            acquire_timeout: Duration::from_millis(100),
            ..PostgresOptions::default()
        };
        let store = Arc::new(PostgresStore::open(&url, &options).unwrap());
        let rid = id("arm");
        store.create_robot(&rid, &spec()).unwrap();

        let mut locker = client(db.url());
        locker
            .batch_execute("BEGIN; SELECT * FROM robots WHERE id = 'arm' FOR UPDATE")
            .unwrap();
        // The next model version needs the robot's row: the lock timeout ends the wait.
        let started = Instant::now();
        let err = store.insert_model(&model(&rid, true)).unwrap_err();
        assert!(matches!(err, StoreError::Unavailable(_)), "{err:?}");
        assert!(started.elapsed() < Duration::from_secs(4));

        // While both connections wait for the lock, another call gets no connection.
        let waiting: Vec<_> = (0..2)
            .map(|_| {
                let store = store.clone();
                let rid = rid.clone();
                std::thread::spawn(move || {
                    let deadline = Instant::now() + Duration::from_secs(10);
                    loop {
                        match store.insert_model(&model(&rid, true)) {
                            Err(StoreError::Unavailable(_)) if Instant::now() < deadline => {}
                            other => return other,
                        }
                    }
                })
            })
            .collect();
        let deadline = Instant::now() + Duration::from_secs(10);
        let busy = loop {
            match store.get_robot(&rid) {
                Err(e @ StoreError::Unavailable(_)) => break e,
                Ok(_) if Instant::now() < deadline => {}
                other => panic!("expected no free connection: {other:?}"),
            }
        };
        assert!(
            busy.to_string().contains("no PostgreSQL connection"),
            "{busy}"
        );
        locker.batch_execute("ROLLBACK").unwrap();
        let mut versions: Vec<i64> = waiting
            .into_iter()
            .map(|h| h.join().unwrap().unwrap().version)
            .collect();
        versions.sort();
        assert_eq!(versions, [1, 2]);
        assert!(
            store
                .get_robot(&rid)
                .unwrap()
                .unwrap()
                .active_model_version
                .is_some()
        );
    }

    #[test]
    fn a_server_that_does_not_answer_is_unavailable() {
        let options = PostgresOptions {
            acquire_timeout: Duration::from_millis(500),
            connect_timeout: Duration::from_millis(500),
            ..PostgresOptions::default()
        };
        // Port 1: nothing listens there.
        let Err(err) = PostgresStore::open("postgres://postgres@127.0.0.1:1/none", &options) else {
            panic!("connected to nothing");
        };
        assert!(matches!(err, StoreError::Unavailable(_)), "{err:?}");
        let Err(err) = PostgresStore::open("mysql://nope", &options) else {
            panic!("took a URL of another database");
        };
        assert!(matches!(err, StoreError::Backend(_)), "{err:?}");
    }

    /// Connections the server closed (a restart, an administrator) are replaced unnoticed.
    #[test]
    fn closed_connections_are_replaced() {
        if server().is_none() {
            return;
        }
        let db = scratch_db();
        let store = open(db.url());
        store.create_robot(&id("arm"), &spec()).unwrap();
        let terminated = client(db.url())
            .query(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity \
                 WHERE datname = $1 AND pid <> pg_backend_pid()",
                &[&db.name()],
            )
            .unwrap();
        assert!(!terminated.is_empty());
        assert!(store.robot_exists(&id("arm")).unwrap());
        store.ping().unwrap();
    }

    /// The scratch database is gone once its guard is dropped, also after a failed test.
    #[test]
    fn scratch_databases_are_dropped() {
        let Some(server) = server() else {
            return;
        };
        let db = scratch_db();
        let name = db.name().to_owned();
        let panicked = std::panic::catch_unwind(move || {
            let _db = db;
            panic!("a failing test");
        });
        assert!(panicked.is_err());
        let exists = client(&server)
            .query_opt("SELECT 1 FROM pg_database WHERE datname = $1", &[&name])
            .unwrap();
        assert!(exists.is_none(), "{name} is still there");
    }
}
