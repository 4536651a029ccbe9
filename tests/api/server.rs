//! Tests with real sockets, files and processes: a bound port, a restart on the same SQLite
//! file, and the binary started with no arguments.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use jouleplan::service::{self, AppConfig, AppState};
use jouleplan::store::{SqliteStore, Store};
use serde_json::{Value, json};

use crate::helpers::{MODEL_FIXTURE, plan_body, robot_spec, small_robot};

/// A blocking HTTP/1.1 request with `Connection: close`; returns the status and body.
fn http(addr: SocketAddr, method: &str, path: &str, body: Option<&str>) -> (u16, String) {
    let mut stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let body = body.unwrap_or("");
    write!(
        stream,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\
         Content-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).unwrap();
    let status = response
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap();
    let body = response
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_owned())
        .unwrap_or_default();
    (status, body)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_on_a_real_port_and_shuts_down_gracefully() {
    let store: Arc<dyn Store> = Arc::new(SqliteStore::in_memory().unwrap());
    service::seed_defaults(store.as_ref()).unwrap();
    let app = service::app(AppState::new(store, AppConfig::default()));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(service::serve(listener, app, async {
        let _ = stopped.await;
    }));

    let (status, body) = tokio::task::spawn_blocking(move || http(addr, "GET", "/healthz", None))
        .await
        .unwrap();
    assert_eq!(status, 200);
    assert!(body.contains(r#""status":"ok""#), "{body}");
    let (status, body) =
        tokio::task::spawn_blocking(move || http(addr, "GET", "/v1/robots/food-robot-6dof", None))
            .await
            .unwrap();
    assert_eq!(status, 200);
    assert!(body.contains(r#""dof":6"#), "{body}");

    stop.send(()).unwrap();
    tokio::time::timeout(Duration::from_secs(10), server)
        .await
        .expect("the server did not stop")
        .unwrap()
        .unwrap();
}

#[tokio::test]
async fn a_restart_on_the_same_file_finds_everything() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("data").join("jouleplan.sqlite3");
    let start = || {
        let store: Arc<dyn Store> = Arc::new(SqliteStore::open(&db).unwrap());
        service::seed_defaults(store.as_ref()).unwrap();
        crate::helpers::TestApp {
            router: service::app(AppState::new(store.clone(), AppConfig::default())),
            store,
        }
    };
    let (created, models, plan) = {
        let app = start();
        let created = app
            .post_json(
                "/v1/robots",
                &json!({"id": "arm", "robot": small_robot("Arm")}),
            )
            .await;
        assert_eq!(created.status, 201);
        let six = app
            .post_json("/v1/robots", &json!({"id": "six", "robot": robot_spec()}))
            .await;
        assert_eq!(six.status, 201);
        let imported = app.post_raw("/v1/robots/six/models", MODEL_FIXTURE).await;
        assert_eq!(imported.status, 201, "{}", imported.text());
        let plan = app
            .post_json("/v1/robots/six/plans", &plan_body())
            .await
            .ok();
        // Deleting the seeded robot must stick: seeding runs once per database.
        assert_eq!(app.delete("/v1/robots/food-robot-6dof").await.status, 204);
        (
            created.json(),
            app.get("/v1/robots/six/models").await.ok(),
            plan,
        )
    };
    let app = start();
    let fetched = app.get("/v1/robots/arm").await;
    assert_eq!(fetched.status, 200);
    assert_eq!(fetched.json(), created);
    let ids: Vec<Value> = app.get("/v1/robots").await.json()["robots"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].clone())
        .collect();
    assert_eq!(ids, [json!("arm"), json!("six")]);
    // Models and plans survive the restart, the model document byte for byte.
    assert_eq!(app.get("/v1/robots/six/models").await.ok(), models);
    let export = app.get("/v1/robots/six/models/1/document").await;
    assert_eq!(export.text(), MODEL_FIXTURE);
    let id = plan["id"].as_str().unwrap();
    assert_eq!(
        app.get(&format!("/v1/robots/six/plans/{id}")).await.ok(),
        plan
    );
    assert_eq!(
        app.get(&format!("/v1/robots/six/plans/{id}/plot.svg"))
            .await
            .status,
        200
    );
    // The restarted service plans with the stored model (parsed again from the store).
    let again = app
        .post_json("/v1/robots/six/plans", &plan_body())
        .await
        .ok();
    assert_eq!(again["polynomials"], plan["polynomials"]);
}

/// `jouleplan` with no arguments serves (with `JOULEPLAN_*` settings), answers its own
/// `healthcheck`, and exits cleanly on SIGTERM.
#[test]
fn the_binary_without_arguments_serves_and_stops_on_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let exe = env!("CARGO_BIN_EXE_jouleplan");
    let mut child = Command::new(exe)
        .env("JOULEPLAN_ADDR", "127.0.0.1:0")
        .env("JOULEPLAN_DB", dir.path().join("db.sqlite3"))
        .env("JOULEPLAN_LOG_FORMAT", "json")
        .env("RUST_LOG", "info")
        .env_remove("JOULEPLAN_API_KEYS")
        .stderr(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let mut lines = BufReader::new(stderr).lines();
    let addr: SocketAddr = loop {
        let line = lines
            .next()
            .expect("the service ended before listening")
            .unwrap();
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
    // Keep draining the log so the child never blocks on a full pipe.
    let drain = std::thread::spawn(move || lines.map_while(Result::ok).collect::<Vec<_>>());

    let health = Command::new(exe)
        .args(["healthcheck", "--addr", &addr.to_string()])
        .output()
        .unwrap();
    assert!(health.status.success(), "{health:?}");
    let (status, body) = http(addr, "GET", "/v1/robots", None);
    assert_eq!(status, 200);
    assert!(body.contains("food-robot-6dof"), "{body}");

    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let status = child.wait().unwrap();
    assert!(status.success(), "exit status {status:?}");
    let log = drain.join().unwrap();
    assert!(
        log.iter().any(|l| l.contains("request_id")),
        "request logs carry the request id: {log:#?}"
    );
    // Nothing answers any more.
    assert!(TcpStream::connect(addr).is_err());
}
