//! [`TestApp`]: the service's router over a fresh store, and small request helpers.
//!
//! The store is SQLite in memory, or, with `JOULEPLAN_TEST_API_STORE=postgres`, a scratch
//! PostgreSQL database of the test's own on the server of `JOULEPLAN_TEST_POSTGRES` (default
//! the local one), dropped with the app: the same tests, run on either back end
//! ([`fresh_store`]). The PostgreSQL client blocks, so whatever touches the store outside a
//! request runs off the async runtime ([`off_runtime`], [`TestApp::with_store`]).

use std::sync::Arc;

use axum::Router;
use axum::body::Body;
use axum::http::{HeaderMap, Method, Request, StatusCode};
use http_body_util::BodyExt;
use jouleplan::service::{self, AppConfig, AppState, PROBLEM_JSON, Problem};
use jouleplan::store::scratch::{self, ScratchDatabase};
use jouleplan::store::{PostgresOptions, PostgresStore, SqliteStore, Store};
use serde_json::Value;
use tower::ServiceExt;

pub const FIXTURE: &str = include_str!("../../fixtures/robots/food-robot-6dof.json");
/// The reference robot's pre-trained model (seeded as its version 1).
pub const MODEL_FIXTURE: &str = include_str!("../../fixtures/models/food-robot-6dof.json");
/// The reference robot's id.
pub const REF: &str = "food-robot-6dof";

/// A small optimiser budget: plans stay fast in the test build.
pub fn fast() -> Value {
    serde_json::json!({"population": 8, "iterations": 5})
}

/// The README's first plan request, with a small budget.
pub fn plan_body() -> Value {
    serde_json::json!({
        "start": [0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
        "goal": [1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
        "duration_s": 3.0,
        "optimizer": fast(),
    })
}

/// `base` with the fields of `changes` set (a shallow merge of two objects).
pub fn with(base: &Value, changes: Value) -> Value {
    let mut out = base.clone();
    if let (Some(o), Value::Object(c)) = (out.as_object_mut(), changes) {
        for (k, v) in c {
            o.insert(k, v);
        }
    }
    out
}

/// The reference robot's document.
pub fn robot_spec() -> Value {
    serde_json::from_str(FIXTURE).unwrap()
}

/// A smaller valid robot (two joints, no known dynamics).
pub fn small_robot(name: &str) -> Value {
    let joint = |n: &str| {
        serde_json::json!({
            "name": n, "d": 0.1, "a": 0.3, "alpha": 0.0,
            "q_min": -1.0, "q_max": 1.0,
            "drive": {"voltage": 48.0, "transmission": 0.01, "torque_constant": 0.12}
        })
    };
    serde_json::json!({"name": name, "joints": [joint("j1"), joint("j2")]})
}

/// The variable choosing the API tests' store: `sqlite` (the default) or `postgres`.
pub const STORE_VAR: &str = "JOULEPLAN_TEST_API_STORE";

/// A fresh, empty store of the back end [`STORE_VAR`] names, with the scratch database that
/// holds a PostgreSQL one.
pub fn fresh_store() -> (Arc<dyn Store>, Option<Arc<ScratchDatabase>>) {
    match std::env::var(STORE_VAR).as_deref() {
        Err(_) | Ok("" | "sqlite") => (Arc::new(SqliteStore::in_memory().unwrap()), None),
        Ok("postgres") => off_runtime(|| {
            let server = scratch::test_server()
                .expect("JOULEPLAN_TEST_API_STORE=postgres needs a server, not skip");
            let db = ScratchDatabase::create(&server).unwrap_or_else(|e| panic!("{e}"));
            let options = PostgresOptions {
                pool_size: 4,
                ..PostgresOptions::default()
            };
            let store = PostgresStore::open(db.url(), &options)
                .unwrap_or_else(|e| panic!("cannot open {}: {e}", db.name()));
            let store: Arc<dyn Store> = Arc::new(store);
            (store, Some(Arc::new(db)))
        }),
        Ok(other) => panic!("{STORE_VAR}={other}: use sqlite or postgres"),
    }
}

/// Runs `f` on a plain thread, off the async runtime, and returns what it returns.
pub fn off_runtime<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    std::thread::scope(|scope| {
        scope
            .spawn(f)
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))
    })
}

pub struct TestApp {
    pub router: Router,
    pub store: Arc<dyn Store>,
    /// The scratch database of a PostgreSQL run (dropped after the store).
    pub _db: Option<Arc<ScratchDatabase>>,
}

impl TestApp {
    /// Default configuration, seeded like a first start.
    pub fn new() -> Self {
        Self::with_config(AppConfig::default())
    }

    pub fn with_config(config: AppConfig) -> Self {
        let (store, db) = fresh_store();
        Self::on(store, config, db)
    }

    /// Over an SQLite store the test keeps a handle on (to limit its size, say), seeded.
    pub fn over(store: Arc<SqliteStore>, config: AppConfig) -> Self {
        Self::on(store, config, None)
    }

    /// Over `store`, seeded like a first start.
    pub fn on(store: Arc<dyn Store>, config: AppConfig, db: Option<Arc<ScratchDatabase>>) -> Self {
        let router = off_runtime(|| {
            service::seed_defaults(store.as_ref()).unwrap();
            service::app(AppState::new(store.clone(), config))
        });
        Self {
            router,
            store,
            _db: db,
        }
    }

    /// Runs `f` on the store, off the async runtime.
    pub fn with_store<T: Send>(&self, f: impl FnOnce(&dyn Store) -> T + Send) -> T {
        off_runtime(|| f(self.store.as_ref()))
    }

    pub async fn send(&self, request: Request<Body>) -> TestResponse {
        let response = self.router.clone().oneshot(request).await.unwrap();
        let status = response.status();
        let headers = response.headers().clone();
        let body = response
            .into_body()
            .collect()
            .await
            .unwrap()
            .to_bytes()
            .to_vec();
        TestResponse {
            status,
            headers,
            body,
        }
    }

    /// A request with an optional raw body and content type.
    pub async fn call(
        &self,
        method: Method,
        uri: &str,
        content_type: Option<&str>,
        body: impl Into<Body>,
    ) -> TestResponse {
        let mut builder = Request::builder().method(method).uri(uri);
        if let Some(ct) = content_type {
            builder = builder.header("content-type", ct);
        }
        self.send(builder.body(body.into()).unwrap()).await
    }

    pub async fn get(&self, uri: &str) -> TestResponse {
        self.call(Method::GET, uri, None, Body::empty()).await
    }

    pub async fn delete(&self, uri: &str) -> TestResponse {
        self.call(Method::DELETE, uri, None, Body::empty()).await
    }

    pub async fn post_empty(&self, uri: &str) -> TestResponse {
        self.call(Method::POST, uri, None, Body::empty()).await
    }

    pub async fn post_json(&self, uri: &str, body: &Value) -> TestResponse {
        self.call(
            Method::POST,
            uri,
            Some("application/json"),
            body.to_string(),
        )
        .await
    }

    pub async fn put_json(&self, uri: &str, body: &Value) -> TestResponse {
        self.call(Method::PUT, uri, Some("application/json"), body.to_string())
            .await
    }

    /// POST with a raw JSON text (for malformed bodies).
    pub async fn post_raw(&self, uri: &str, text: &str) -> TestResponse {
        self.call(Method::POST, uri, Some("application/json"), text.to_owned())
            .await
    }
}

#[derive(Debug)]
pub struct TestResponse {
    pub status: StatusCode,
    pub headers: HeaderMap,
    pub body: Vec<u8>,
}

impl TestResponse {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.get(name).map(|v| v.to_str().unwrap())
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    pub fn json(&self) -> Value {
        assert!(
            self.header("content-type")
                .is_some_and(|ct| ct.starts_with("application/json")),
            "not JSON: {:?} {}",
            self.header("content-type"),
            self.text()
        );
        serde_json::from_slice(&self.body).unwrap()
    }

    /// Asserts a 200 JSON answer and returns it.
    pub fn ok(&self) -> Value {
        assert_eq!(self.status.as_u16(), 200, "{}", self.text());
        self.json()
    }

    /// Asserts the status and that the body is problem details; returns them.
    pub fn problem(&self, status: u16) -> Problem {
        assert_eq!(self.status.as_u16(), status, "{}", self.text());
        assert_eq!(
            self.header("content-type"),
            Some(PROBLEM_JSON),
            "{}",
            self.text()
        );
        let problem: Problem = serde_json::from_slice(&self.body).unwrap();
        assert_eq!(problem.status, status);
        assert!(!problem.title.is_empty() && !problem.detail.is_empty());
        problem
    }
}
