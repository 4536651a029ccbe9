//! Training jobs as a client sees them: progress, live events, cancellation, the bounded queue,
//! a failing job, metrics, and a restart on the same SQLite file with queued and running jobs.
//!
//! [`JobsApp`] is a [`TestApp`] that keeps its [`AppState`], so a test can drive the job runner:
//! with `train_workers: 0` nothing runs until the test calls [`JobsApp::run_pending`]
//! (deterministic); with workers, [`JobsApp::wait_idle`] waits for the queue to drain.

use std::ops::Deref;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{Method, Request};
use http_body_util::BodyExt;
use jouleplan::service::{self, AppConfig, AppState};
use jouleplan::store::{Lease, SqliteStore, Store};
use serde_json::{Value, json};
use tower::ServiceExt;

use jouleplan::store::scratch::ScratchDatabase;

use crate::helpers::{TestApp, TestResponse, fresh_store, off_runtime, small_robot};

/// The lease of jobs the tests claim by hand, as a worker of a process that then dies: none
/// left, so a restart takes them over at once on PostgreSQL too (SQLite, one process per
/// file, takes over whatever their lease says).
const TEST_LEASE: Lease<'static> = Lease {
    owner: "a-dead-process",
    duration_ms: 0,
};

/// The 200-sample reference dataset.
pub const CSV: &str = include_str!("../../fixtures/datasets/food-robot-6dof-200.csv");

/// Uploads go here.
pub const UPLOAD: &str = "/v1/robots/food-robot-6dof/datasets";

/// A training budget that ends in well under a second.
pub const TINY: &str = "method=iwoa-rbf&population=4&iterations=2&seed=3";

pub struct JobsApp {
    pub app: TestApp,
    pub state: AppState,
}

impl Deref for JobsApp {
    type Target = TestApp;

    fn deref(&self) -> &TestApp {
        &self.app
    }
}

/// No training worker: jobs run in [`JobsApp::run_pending`] only.
pub fn manual() -> AppConfig {
    AppConfig {
        train_workers: 0,
        ..AppConfig::default()
    }
}

impl JobsApp {
    /// On a fresh store ([`fresh_store`]: SQLite, or PostgreSQL by choice).
    pub fn new(config: AppConfig) -> Self {
        let (store, db) = fresh_store();
        Self::on_db(store, config, db)
    }

    pub fn on(store: Arc<dyn Store>, config: AppConfig) -> Self {
        Self::on_db(store, config, None)
    }

    fn on_db(store: Arc<dyn Store>, config: AppConfig, db: Option<Arc<ScratchDatabase>>) -> Self {
        let state = off_runtime(|| {
            service::seed_defaults(store.as_ref()).unwrap();
            AppState::new(store.clone(), config)
        });
        let router = service::app(state.clone());
        Self {
            app: TestApp {
                router,
                store,
                _db: db,
            },
            state,
        }
    }

    /// Runs the queued jobs to their end; returns how many ran.
    pub async fn run_pending(&self) -> usize {
        let runner = self.state.jobs_handle();
        tokio::task::spawn_blocking(move || runner.run_pending())
            .await
            .unwrap()
    }

    pub async fn wait_idle(&self) {
        let runner = self.state.jobs_handle();
        let idle = tokio::task::spawn_blocking(move || runner.wait_idle(Duration::from_secs(60)))
            .await
            .unwrap();
        assert!(idle, "the jobs did not end within a minute");
    }

    pub async fn upload_csv(&self, query: &str, body: &str) -> TestResponse {
        self.call(
            Method::POST,
            &format!("{UPLOAD}?{query}"),
            Some("text/csv"),
            body.to_owned(),
        )
        .await
    }

    /// Polls the job until `done(job)`, for at most `within`; returns the job.
    pub async fn poll(&self, id: &str, within: Duration, done: impl Fn(&Value) -> bool) -> Value {
        let deadline = Instant::now() + within;
        loop {
            let job = self.get(&format!("/v1/jobs/{id}")).await.json();
            if done(&job) {
                return job;
            }
            assert!(Instant::now() < deadline, "gave up waiting: {job:#}");
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    }
}

fn status_is(status: &'static str) -> impl Fn(&Value) -> bool {
    move |job: &Value| job["status"] == status
}

#[tokio::test]
async fn a_job_shows_its_progress_history_and_result() {
    let app = JobsApp::new(manual());
    let accepted = app.upload_csv(TINY, CSV).await;
    assert_eq!(accepted.status, 202, "{}", accepted.text());
    let id = accepted.json()["id"].as_str().unwrap().to_owned();
    let queued = app.get(&format!("/v1/jobs/{id}")).await.json();
    assert_eq!(queued["status"], "queued");
    assert_eq!(queued["kind"], "train");
    assert_eq!(queued["progress"], Value::Null);
    assert_eq!(queued["started_at"], Value::Null);
    assert_eq!(queued["settings"]["training"]["population"], 4);
    assert_eq!(queued["settings"]["activate"], true);
    assert_eq!(queued["settings"]["on_restart"], "requeue");

    assert_eq!(app.run_pending().await, 1);
    let job = app.get(&format!("/v1/jobs/{id}")).await.json();
    assert_eq!(job["status"], "succeeded", "{job:#}");
    assert_eq!(job["robot_id"], "food-robot-6dof");
    assert!(job["started_at"].as_str().unwrap() <= job["finished_at"].as_str().unwrap());
    assert_eq!(job["progress"]["iteration"], 2);
    assert_eq!(job["progress"]["total"], 2);
    assert_eq!(job["progress"]["eta_s"], 0.0);
    assert!(job["progress"]["elapsed_s"].as_f64().unwrap() > 0.0);
    // The best error after the initial population and after each iteration, never rising.
    let history: Vec<f64> = job["history"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(history.len(), 3);
    assert!(history.windows(2).all(|w| w[1] <= w[0]), "{history:?}");
    assert_eq!(
        job["progress"]["best_error"].as_f64(),
        history.last().copied()
    );
    assert_eq!(job["result"]["method"], "iwoa-rbf");
    assert_eq!(job["result"]["activated"], true);
    assert!(job["result"]["metrics"]["test"]["rmse"].as_f64().unwrap() > 0.0);
    assert_eq!(job["error"], Value::Null);
}

#[tokio::test]
async fn jobs_are_listed_and_filtered() {
    let app = JobsApp::new(manual());
    assert_eq!(app.upload_csv("method=physical", CSV).await.status, 202);
    assert_eq!(app.upload_csv("method=physical", CSV).await.status, 202);
    app.run_pending().await;
    let queued = app.upload_csv("method=physical", CSV).await.json();
    let all = app.get("/v1/jobs").await.json();
    assert_eq!(all["jobs"].as_array().unwrap().len(), 3);
    assert_eq!(all["jobs"][0]["id"], queued["id"], "newest first");
    let done = app
        .get("/v1/jobs?robot_id=food-robot-6dof&status=succeeded")
        .await
        .json();
    assert_eq!(done["jobs"].as_array().unwrap().len(), 2);
    let waiting = app
        .get("/v1/jobs?status=queued&kind=train&limit=5")
        .await
        .json();
    assert_eq!(waiting["jobs"].as_array().unwrap().len(), 1);
    let none = app.get("/v1/jobs?robot_id=someone-else").await.json();
    assert!(none["jobs"].as_array().unwrap().is_empty());
    for bad in [
        "/v1/jobs?status=paused",
        "/v1/jobs?robot_id=Not%20A%20Slug",
        "/v1/jobs?limit=0",
        "/v1/jobs?colour=red",
    ] {
        app.get(bad).await.problem(400);
    }
    app.get("/v1/jobs/job_nope").await.problem(404);
}

#[tokio::test]
async fn a_running_job_is_canceled_within_an_iteration() {
    let app = JobsApp::new(AppConfig::default());
    // A budget far beyond the test: it is still running when canceled.
    let accepted = app
        .upload_csv("method=iwoa-rbf&population=4&iterations=100000", CSV)
        .await;
    assert_eq!(accepted.status, 202, "{}", accepted.text());
    let id = accepted.json()["id"].as_str().unwrap().to_owned();
    let running = app
        .poll(&id, Duration::from_secs(60), |job| {
            job["status"] == "running" && job["progress"]["iteration"].as_u64() >= Some(1)
        })
        .await;
    assert!(running["progress"]["eta_s"].as_f64().unwrap() > 0.0);
    // Cancellation is checked between optimiser iterations: it must land within about one
    // (the mean so far, which also counts the set-up before the first, over-estimates it).
    let per_iteration = running["progress"]["elapsed_s"].as_f64().unwrap()
        / running["progress"]["iteration"].as_f64().unwrap();
    let asked = app
        .call(
            Method::POST,
            &format!("/v1/jobs/{id}/cancel"),
            None,
            Body::empty(),
        )
        .await;
    assert_eq!(asked.status, 202, "{}", asked.text());
    assert_eq!(asked.json()["cancel_requested"], true);
    let asked_at = Instant::now();
    let canceled = app
        .poll(&id, Duration::from_secs(10), status_is("canceled"))
        .await;
    let took = asked_at.elapsed();
    let bound = Duration::from_secs_f64(0.5 + 2.0 * per_iteration);
    assert!(
        took < bound,
        "canceled after {took:?}, one iteration takes about {per_iteration:.3} s"
    );
    assert!(canceled["finished_at"].is_string());
    assert_eq!(canceled["result"], Value::Null);
    // An ended job cannot be canceled again.
    let again = app
        .call(
            Method::POST,
            &format!("/v1/jobs/{id}/cancel"),
            None,
            Body::empty(),
        )
        .await;
    let problem = again.problem(409);
    assert!(problem.detail.contains("canceled"), "{}", problem.detail);
    app.delete(&format!("/v1/jobs/{id}")).await.problem(409);
    app.wait_idle().await;
}

#[tokio::test]
async fn a_queued_job_is_canceled_at_once() {
    let app = JobsApp::new(manual());
    let first = app.upload_csv(TINY, CSV).await.json();
    let second = app.upload_csv(TINY, CSV).await.json();
    let canceled = app
        .call(
            Method::POST,
            &format!("/v1/jobs/{}/cancel", first["id"].as_str().unwrap()),
            None,
            Body::empty(),
        )
        .await;
    assert_eq!(canceled.status, 200, "{}", canceled.text());
    assert_eq!(canceled.json()["status"], "canceled");
    let deleted = app
        .delete(&format!("/v1/jobs/{}", second["id"].as_str().unwrap()))
        .await;
    assert_eq!(deleted.status, 200, "{}", deleted.text());
    assert_eq!(deleted.json()["status"], "canceled");
    assert_eq!(app.run_pending().await, 0);
    app.delete("/v1/jobs/job_nope").await.problem(404);
}

#[tokio::test]
async fn a_full_queue_answers_429_with_retry_after_and_stores_nothing() {
    let app = JobsApp::new(AppConfig {
        max_queued_jobs: 2,
        ..manual()
    });
    for _ in 0..2 {
        assert_eq!(app.upload_csv(TINY, CSV).await.status, 202);
    }
    let refused = app.upload_csv(TINY, CSV).await;
    let problem = refused.problem(429);
    assert!(problem.detail.contains("queued"), "{}", problem.detail);
    let retry: u64 = refused.header("retry-after").unwrap().parse().unwrap();
    assert!((1..=600).contains(&retry));
    let datasets = app.get(UPLOAD).await.json();
    assert_eq!(datasets["datasets"].as_array().unwrap().len(), 2);
    // Training on a stored dataset is refused the same way.
    let stored = datasets["datasets"][0]["id"].as_str().unwrap();
    let train = app
        .post_json(&format!("{UPLOAD}/{stored}/train"), &json!({}))
        .await;
    train.problem(429);
    assert!(train.header("retry-after").is_some());
    // Storing without training is still fine.
    assert_eq!(app.upload_csv("train=false", CSV).await.status, 201);
    assert_eq!(app.run_pending().await, 2);
    assert_eq!(app.upload_csv(TINY, CSV).await.status, 202);
}

#[tokio::test]
async fn a_failing_job_records_its_reason() {
    let app = JobsApp::new(manual());
    let id = app.upload_csv("method=physical", CSV).await.json()["id"]
        .as_str()
        .unwrap()
        .to_owned();
    // The robot loses four joints before the job runs: the data no longer fits.
    let replaced = app
        .put_json(
            "/v1/robots/food-robot-6dof",
            &json!({"robot": small_robot("food-robot-6dof")}),
        )
        .await;
    assert_eq!(replaced.status, 200, "{}", replaced.text());
    app.run_pending().await;
    let job = app.get(&format!("/v1/jobs/{id}")).await.json();
    assert_eq!(job["status"], "failed");
    let error = job["error"].as_str().unwrap();
    assert!(error.contains("6 joint") && error.contains("2"), "{error}");
    assert_eq!(job["result"], Value::Null);
    // The runner carries on.
    let robot = app.get("/v1/robots/food-robot-6dof").await.json();
    assert_eq!(robot["dof"], 2);
}

/// The body of a streamed response, as it arrives, until the stream ends.
async fn events_of(
    app: &JobsApp,
    id: &str,
) -> (u16, Option<String>, tokio::task::JoinHandle<String>) {
    let request = Request::builder()
        .uri(format!("/v1/jobs/{id}/events"))
        .body(Body::empty())
        .unwrap();
    let response = app.router.clone().oneshot(request).await.unwrap();
    let status = response.status().as_u16();
    let content_type = response
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_owned());
    let body = tokio::spawn(async move {
        let bytes = response.into_body().collect().await.unwrap().to_bytes();
        String::from_utf8(bytes.to_vec()).unwrap()
    });
    (status, content_type, body)
}

/// `(event, data)` pairs of an event stream.
fn parse_events(text: &str) -> Vec<(String, Value)> {
    text.split("\n\n")
        .filter_map(|block| {
            let mut name = None;
            let mut data = None;
            for line in block.lines() {
                if let Some(n) = line.strip_prefix("event: ") {
                    name = Some(n.to_owned());
                } else if let Some(d) = line.strip_prefix("data: ") {
                    data = Some(serde_json::from_str(d).unwrap());
                }
            }
            Some((name?, data?))
        })
        .collect()
}

#[tokio::test]
async fn events_stream_every_iteration_and_end_with_the_job() {
    let app = JobsApp::new(manual());
    let id = app.upload_csv(TINY, CSV).await.json()["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let (status, content_type, body) = events_of(&app, &id).await;
    assert_eq!(status, 200);
    assert_eq!(content_type.as_deref(), Some("text/event-stream"));
    app.run_pending().await;
    let text = tokio::time::timeout(Duration::from_secs(30), body)
        .await
        .expect("the stream did not end with the job")
        .unwrap();
    let events = parse_events(&text);
    let names: Vec<&str> = events.iter().map(|(n, _)| n.as_str()).collect();
    // Queued, running, a progress event per iteration (then the final refinement's rounds,
    // reported at the last iteration), and the end.
    let count = names.len();
    assert!(count >= 6, "{text}");
    assert_eq!(names[..2], ["status", "status"], "{text}");
    assert!(
        names[2..count - 1].iter().all(|n| *n == "progress"),
        "{text}"
    );
    assert_eq!(names[count - 1], "end", "{text}");
    assert_eq!(events[0].1["status"], "queued");
    assert_eq!(events[1].1["status"], "running");
    let mut iterations: Vec<u64> = events[2..count - 1]
        .iter()
        .map(|(_, p)| p["iteration"].as_u64().unwrap())
        .collect();
    iterations.dedup();
    assert_eq!(iterations, [0, 1, 2]);
    // The search's reports, then the refinement's, each with an estimate of what is left.
    let stages: Vec<&str> = events[2..count - 1]
        .iter()
        .map(|(_, p)| p["stage"].as_str().unwrap())
        .collect();
    let searched = stages.iter().take_while(|s| **s == "search").count();
    assert!(searched >= 3, "{text}");
    assert!(
        stages[searched..].iter().all(|s| *s == "refinement") && searched < stages.len(),
        "{text}"
    );
    let last = &events[count - 2].1;
    assert!(last["eta_s"].as_f64().unwrap() >= 0.0, "{text}");
    let end = &events[count - 1].1;
    assert_eq!(end["status"], "succeeded");
    assert_eq!(end["history"].as_array().unwrap().len(), 3);

    // An ended job's stream is its end event alone.
    let (_, _, body) = events_of(&app, &id).await;
    let events = parse_events(&body.await.unwrap());
    assert_eq!(events.len(), 1);
    assert_eq!(events[0].0, "end");
    assert!(events[0].1["result"]["model_version"].is_i64());
    app.get("/v1/jobs/job_nope/events").await.problem(404);
}

#[tokio::test]
async fn job_metrics_are_exported() {
    let app = JobsApp::new(manual());
    app.upload_csv("method=physical", CSV).await;
    app.run_pending().await;
    app.upload_csv("method=physical", CSV).await;
    let text = app.get("/metrics").await.text();
    let has = |needle: &str| text.lines().any(|l| l.starts_with(needle));
    assert!(has("jouleplan_jobs_queued"), "{text}");
    assert!(has("jouleplan_jobs_running"), "{text}");
    assert!(
        has(r#"jouleplan_jobs_total{kind="train",outcome="succeeded"}"#),
        "{text}"
    );
    assert!(
        has(r#"jouleplan_job_duration_seconds_bucket{kind="train",outcome="succeeded""#),
        "{text}"
    );
}

#[tokio::test]
async fn a_restart_resumes_queued_and_interrupted_jobs() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("jouleplan.sqlite3");
    let open = || -> Arc<dyn Store> { Arc::new(SqliteStore::open(&db).unwrap()) };
    let ids = {
        let app = JobsApp::on(open(), manual());
        let mut ids = Vec::new();
        for query in [
            "method=physical",
            "method=physical&on_restart=fail",
            TINY,
            "method=physical",
        ] {
            let accepted = app.upload_csv(query, CSV).await;
            assert_eq!(accepted.status, 202, "{}", accepted.text());
            ids.push(accepted.json()["id"].as_str().unwrap().to_owned());
        }
        // The first two are taken by a worker when the process stops.
        for _ in 0..2 {
            app.with_store(|s| s.claim_next_job(&["train"], &TEST_LEASE).unwrap().unwrap());
        }
        let running = app.get("/v1/jobs?status=running").await.json();
        assert_eq!(running["jobs"].as_array().unwrap().len(), 2);
        ids
    };
    let app = JobsApp::on(open(), AppConfig::default());
    app.wait_idle().await;
    let job = |i: usize| {
        let id = ids[i].clone();
        let app = &app;
        async move { app.get(&format!("/v1/jobs/{id}")).await.json() }
    };
    let resumed = job(0).await;
    assert_eq!(resumed["status"], "succeeded", "{resumed:#}");
    let failed = job(1).await;
    assert_eq!(failed["status"], "failed");
    assert!(
        failed["error"].as_str().unwrap().contains("interrupted"),
        "{failed:#}"
    );
    for i in [2, 3] {
        assert_eq!(job(i).await["status"], "succeeded");
    }
    // The resumed job ran first again (it kept its place in the queue).
    let started = |v: &Value| v["started_at"].as_str().unwrap().to_owned();
    assert!(started(&resumed) <= started(&job(2).await));
    let robot = app.get("/v1/robots/food-robot-6dof").await.json();
    assert_eq!(
        robot["active_model_version"],
        job(3).await["result"]["model_version"]
    );
}

/// A blocking HTTP/1.1 request with `Connection: close`; returns the status and body.
fn http(
    addr: std::net::SocketAddr,
    method: &str,
    path: &str,
    ct: &str,
    body: &str,
) -> (u16, String) {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    write!(
        stream,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\
         Content-Type: {ct}\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).unwrap();
    let status = response.split(' ').nth(1).unwrap().parse().unwrap();
    let body = response
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_owned())
        .unwrap_or_default();
    (status, body)
}

/// SIGTERM while a job runs and a client follows its events: the client is let go, the
/// process exits promptly, and the job is back in the queue for the next start.
#[test]
fn sigterm_lets_followers_go_and_requeues_the_running_job() {
    use std::io::{BufRead, BufReader, Read, Write};
    use std::process::{Command, Stdio};
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("db.sqlite3");
    let mut child = Command::new(env!("CARGO_BIN_EXE_jouleplan"))
        .env("JOULEPLAN_ADDR", "127.0.0.1:0")
        .env("JOULEPLAN_DB", &db)
        .env("JOULEPLAN_LOG_FORMAT", "json")
        .env("RUST_LOG", "info")
        .env_remove("JOULEPLAN_API_KEYS")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let addr: std::net::SocketAddr = loop {
        let line = lines.next().expect("the service ended").unwrap();
        let Ok(event) = serde_json::from_str::<Value>(&line) else {
            continue;
        };
        if let Some(addr) = event["addr"].as_str()
            && event["message"]
                .as_str()
                .is_some_and(|m| m.starts_with("listening"))
        {
            break addr.parse().unwrap();
        }
    };
    let drain = std::thread::spawn(move || lines.map_while(Result::ok).count());

    let (status, body) = http(
        addr,
        "POST",
        &format!("{UPLOAD}?method=iwoa-rbf&population=16&iterations=100000"),
        "text/csv",
        CSV,
    );
    assert_eq!(status, 202, "{body}");
    let id = serde_json::from_str::<Value>(&body).unwrap()["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let mut events = std::net::TcpStream::connect(addr).unwrap();
    events
        .set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    write!(
        events,
        "GET /v1/jobs/{id}/events HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut events = BufReader::new(events);
    let mut line = String::new();
    while !line.starts_with("event: progress") {
        line.clear();
        assert!(
            events.read_line(&mut line).unwrap() > 0,
            "no progress event"
        );
    }

    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let asked = Instant::now();
    let exit = loop {
        if let Some(exit) = child.try_wait().unwrap() {
            break exit;
        }
        assert!(
            asked.elapsed() < Duration::from_secs(20),
            "the service did not stop"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(exit.success(), "{exit:?}");
    // The follower's stream ended (the connection is closed, no hang).
    let mut rest = String::new();
    events.read_to_string(&mut rest).unwrap();
    drain.join().unwrap();
    let store = SqliteStore::open(&db).unwrap();
    let job = store.get_job(&id).unwrap().unwrap();
    assert_eq!(job.status, jouleplan::store::JobStatus::Queued);
}
