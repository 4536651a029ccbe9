use serde_json::json;

use super::sqlite::SCHEMA_VERSION;
use super::*;

const FIXTURE: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");

fn spec() -> RobotSpec {
    serde_json::from_str(FIXTURE).unwrap()
}

fn id(text: &str) -> RobotId {
    RobotId::parse(text).unwrap()
}

fn store_with_robot() -> (SqliteStore, RobotId) {
    let store = SqliteStore::in_memory().unwrap();
    let rid = id("arm");
    store.create_robot(&rid, &spec()).unwrap();
    (store, rid)
}

fn model(robot: &RobotId, activate: bool) -> NewModel {
    NewModel {
        robot_id: robot.clone(),
        method: "rbf-iwoa".into(),
        document: "{\"weights\": [1.0,  2.0]}".into(),
        metrics: json!({"rmse": [0.1]}),
        activate,
    }
}

#[test]
fn migrates_to_the_current_version() {
    let store = SqliteStore::in_memory().unwrap();
    assert_eq!(store.schema_version().unwrap(), SCHEMA_VERSION);
    store.ping().unwrap();
}

#[test]
fn file_store_uses_wal_and_reopens_without_migrating_again() {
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

#[test]
fn meta_round_trips() {
    let store = SqliteStore::in_memory().unwrap();
    assert_eq!(store.get_meta("k").unwrap(), None);
    store.set_meta("k", "1").unwrap();
    store.set_meta("k", "2").unwrap();
    assert_eq!(store.get_meta("k").unwrap().as_deref(), Some("2"));
}

#[test]
fn robot_crud() {
    let store = SqliteStore::in_memory().unwrap();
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

#[test]
fn model_versions_count_per_robot_and_one_is_active() {
    let (store, rid) = store_with_robot();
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

#[test]
fn plans_insert_get_list_delete() {
    let (store, rid) = store_with_robot();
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

#[test]
fn datasets_keep_content_apart_from_listing() {
    let (store, rid) = store_with_robot();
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

#[test]
fn jobs_move_through_their_statuses() {
    let (store, rid) = store_with_robot();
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
    let claimed = store.claim_next_job(&["plan"]).unwrap().unwrap();
    assert_eq!(claimed.id, b.id);
    assert_eq!(claimed.status, JobStatus::Running);
    assert!(claimed.started_at.is_some());
    let claimed = store.claim_next_job(&[]).unwrap().unwrap();
    assert_eq!(claimed.id, a.id);

    let progressed = store
        .update_job_progress(&a.id, &json!({"step": "train", "fraction": 0.5}))
        .unwrap();
    assert_eq!(
        progressed.progress,
        Some(json!({"step": "train", "fraction": 0.5}))
    );
    assert!(matches!(
        store.update_job_progress(&c.id, &json!({})),
        Err(StoreError::Conflict(_))
    ));

    let done = store
        .finish_job(&a.id, &JobOutcome::Succeeded(json!({"model_version": 1})))
        .unwrap();
    assert_eq!(done.status, JobStatus::Succeeded);
    assert_eq!(done.result, Some(json!({"model_version": 1})));
    assert!(done.finished_at.is_some());
    assert!(matches!(
        store.finish_job(&a.id, &JobOutcome::Canceled),
        Err(StoreError::Conflict(_))
    ));

    // Cancel: a queued job ends at once, a running one is flagged.
    let canceled = store.request_job_cancel(&c.id).unwrap();
    assert_eq!(canceled.status, JobStatus::Canceled);
    let flagged = store.request_job_cancel(&b.id).unwrap();
    assert_eq!(flagged.status, JobStatus::Running);
    assert!(flagged.cancel_requested);
    assert_eq!(store.request_job_cancel(&a.id).unwrap(), done);
    assert!(store.claim_next_job(&[]).unwrap().is_none());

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

#[test]
fn deleting_a_robot_deletes_what_refers_to_it() {
    let (store, rid) = store_with_robot();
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

#[test]
fn store_is_usable_as_a_shared_trait_object() {
    let store: std::sync::Arc<dyn Store> = std::sync::Arc::new(SqliteStore::in_memory().unwrap());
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

#[test]
fn a_running_job_can_be_put_back_in_the_queue() {
    let (store, rid) = store_with_robot();
    let new = |n: i64| NewJob {
        robot_id: rid.clone(),
        kind: "train".into(),
        settings: json!({"n": n}),
    };
    let first = store.insert_job(&new(1)).unwrap();
    let second = store.insert_job(&new(2)).unwrap();
    let claimed = store.claim_next_job(&["train"]).unwrap().unwrap();
    assert_eq!(claimed.id, first.id);
    store
        .update_job_progress(&first.id, &json!({"iteration": 3}))
        .unwrap();
    let requeued = store.requeue_job(&first.id).unwrap();
    assert_eq!(requeued.status, JobStatus::Queued);
    assert_eq!(requeued.started_at, None);
    assert_eq!(requeued.progress, None);
    assert_eq!(requeued.created_at, first.created_at);
    // It keeps its place at the head of the queue.
    let again = store.claim_next_job(&["train"]).unwrap().unwrap();
    assert_eq!(again.id, first.id);
    assert!(matches!(
        store.requeue_job(&second.id),
        Err(StoreError::Conflict(_))
    ));
    assert!(matches!(
        store.requeue_job("job_missing"),
        Err(StoreError::NotFound { .. })
    ));
}

/// A `TEMP` trigger that makes every write ending a job `succeeded` fail, as a full disk would
/// in the middle of the transaction.
const FAIL_SUCCEEDED: &str = "CREATE TEMP TRIGGER fail_succeeded BEFORE UPDATE OF status ON jobs \
     WHEN NEW.status = 'succeeded' BEGIN SELECT RAISE(ABORT, 'injected failure'); END;";

fn running_job(store: &SqliteStore, robot: &RobotId) -> JobRecord {
    let job = store
        .insert_job(&NewJob {
            robot_id: robot.clone(),
            kind: "train".into(),
            settings: json!({}),
        })
        .unwrap();
    let claimed = store.claim_next_job(&[]).unwrap().unwrap();
    assert_eq!(claimed.id, job.id);
    claimed
}

fn result_of(info: &ModelInfo) -> Value {
    json!({"model_version": info.version})
}

#[test]
fn a_trained_model_and_its_job_end_are_stored_together() {
    let (store, rid) = store_with_robot();
    let job = running_job(&store, &rid);
    let (info, ended) = store
        .finish_job_with_model(&job.id, &model(&rid, true), &result_of)
        .unwrap();
    assert_eq!(info.version, 1);
    assert!(info.active);
    assert_eq!(ended.status, JobStatus::Succeeded);
    assert_eq!(ended.result, Some(json!({"model_version": 1})));
    assert_eq!(store.get_job(&job.id).unwrap().unwrap(), ended);
    assert_eq!(store.active_model(&rid).unwrap().unwrap().version, 1);
}

#[test]
fn a_failure_ending_the_job_leaves_no_model() {
    let (store, rid) = store_with_robot();
    store.insert_model(&model(&rid, true)).unwrap();
    let job = running_job(&store, &rid);
    store.execute_batch(FAIL_SUCCEEDED).unwrap();
    let err = store
        .finish_job_with_model(&job.id, &model(&rid, true), &result_of)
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
    store.execute_batch("DROP TRIGGER fail_succeeded").unwrap();
    let (info, _) = store
        .finish_job_with_model(&job.id, &model(&rid, true), &result_of)
        .unwrap();
    assert_eq!(info.version, 2);
}

#[test]
fn a_model_is_not_stored_for_a_job_that_has_ended() {
    let (store, rid) = store_with_robot();
    let job = running_job(&store, &rid);
    store.finish_job(&job.id, &JobOutcome::Canceled).unwrap();
    let err = store
        .finish_job_with_model(&job.id, &model(&rid, true), &result_of)
        .unwrap_err();
    assert!(matches!(err, StoreError::Conflict(_)), "{err:?}");
    assert!(store.list_models(&rid).unwrap().is_empty());
    let gone = store
        .finish_job_with_model("job_missing", &model(&rid, true), &result_of)
        .unwrap_err();
    assert!(matches!(gone, StoreError::NotFound { .. }), "{gone:?}");
    assert!(store.list_models(&rid).unwrap().is_empty());
}

/// Whatever the job's state, a job is succeeded exactly when its model is stored.
#[test]
fn a_job_is_succeeded_iff_its_model_exists() {
    let (store, rid) = store_with_robot();
    for inject in [false, true, false] {
        let job = running_job(&store, &rid);
        if inject {
            store.execute_batch(FAIL_SUCCEEDED).unwrap();
        }
        let stored = store.finish_job_with_model(&job.id, &model(&rid, false), &result_of);
        if inject {
            store.execute_batch("DROP TRIGGER fail_succeeded").unwrap();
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
                .finish_job(&job.id, &JobOutcome::Failed("x".into()))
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
#[test]
fn reads_do_not_wait_for_a_write_in_progress() {
    use std::sync::{Arc, mpsc};
    use std::time::Duration;

    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(SqliteStore::open(&dir.path().join("db.sqlite3")).unwrap());
    let rid = id("arm");
    store.create_robot(&rid, &spec()).unwrap();
    // A write made just before is visible to the reads at once.
    assert!(store.robot_exists(&rid).unwrap());

    let (held_tx, held_rx) = mpsc::channel();
    let (release_tx, release_rx) = mpsc::channel::<()>();
    let writer = {
        let store = store.clone();
        std::thread::spawn(move || {
            let conn = store.conn();
            conn.execute_batch("BEGIN IMMEDIATE; DELETE FROM robots;")
                .unwrap();
            held_tx.send(()).unwrap();
            let _ = release_rx.recv_timeout(Duration::from_secs(30));
            conn.execute_batch("ROLLBACK").unwrap();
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
    let (store, rid) = store_with_robot();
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
