//! Tests with real sockets, files and processes: a bound port, a restart on the same SQLite
//! file, and the binary started with no arguments.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use jouleplan::service::{self, AppConfig, AppState, ServerConfig};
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

/// The connection closed no sooner than `lo` (the timeout, less scheduling slack) and well
/// before `hi`.
fn assert_closed_between(elapsed: Duration, lo: Duration, hi: Duration) {
    assert!(elapsed >= lo && elapsed < hi, "closed after {elapsed:?}");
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
            _db: None,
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

/// A server on a free port with the given connection bounds; dropping the sender stops it.
async fn start_bounded(
    config: ServerConfig,
) -> (
    SocketAddr,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<std::io::Result<()>>,
) {
    let store: Arc<dyn Store> = Arc::new(SqliteStore::in_memory().unwrap());
    service::seed_defaults(store.as_ref()).unwrap();
    let app = service::app(AppState::new(store, AppConfig::default()));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(service::serve_with(listener, app, config, async {
        let _ = stopped.await;
    }));
    (addr, stop, server)
}

fn bounds(header_read_ms: u64, idle_ms: u64, max_connections: usize) -> ServerConfig {
    ServerConfig {
        header_read_timeout: Duration::from_millis(header_read_ms),
        idle_timeout: Duration::from_millis(idle_ms),
        max_connections,
    }
}

/// Reads one HTTP/1.1 response with a `Content-Length`; `None` if the connection closes or
/// nothing complete arrives within the stream's read timeout.
fn read_response(stream: &mut TcpStream) -> Option<(u16, String)> {
    let mut data = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        if let Some(end) = data.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&data[..end]).to_string();
            let length: usize = head
                .lines()
                .find_map(|l| {
                    let (name, value) = l.split_once(':')?;
                    name.eq_ignore_ascii_case("content-length")
                        .then(|| value.trim().parse().ok())?
                })
                .unwrap_or(0);
            if data.len() >= end + 4 + length {
                let status = head.split(' ').nth(1)?.parse().ok()?;
                let body = String::from_utf8_lossy(&data[end + 4..end + 4 + length]).to_string();
                return Some((status, body));
            }
        }
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => return None,
            Ok(n) => data.extend_from_slice(&buf[..n]),
        }
    }
}

/// How long until the server closes `stream` (a read gives end of file or a reset), waiting at
/// most `limit`; `None` if it is still open then, `Some(Err(bytes))` if it sent something.
fn time_to_close(stream: &mut TcpStream, limit: Duration) -> Option<Result<Duration, String>> {
    let start = Instant::now();
    stream
        .set_read_timeout(Some(Duration::from_millis(20)))
        .unwrap();
    let mut buf = [0u8; 1024];
    while start.elapsed() < limit {
        match stream.read(&mut buf) {
            Ok(0) => return Some(Ok(start.elapsed())),
            Ok(n) => return Some(Err(String::from_utf8_lossy(&buf[..n]).to_string())),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(_) => return Some(Ok(start.elapsed())),
        }
    }
    None
}

fn keep_alive_get(addr: SocketAddr, path: &str) -> String {
    format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\n\r\n")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_client_sending_a_partial_header_is_disconnected() {
    let (addr, _stop, _server) = start_bounded(bounds(500, 30_000, 16)).await;
    let outcome = tokio::task::spawn_blocking(move || {
        let mut stream = TcpStream::connect(addr).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        let start = Instant::now();
        stream
            .write_all(format!("GET /healthz HTTP/1.1\r\nHost: {addr}\r\nX-Slow: ").as_bytes())
            .unwrap();
        let mut buf = [0u8; 1024];
        // A byte every 50 ms, never finishing the header, for at most 10 s.
        while start.elapsed() < Duration::from_secs(10) {
            if stream.write_all(b"a").is_err() {
                return Ok(start.elapsed());
            }
            match stream.read(&mut buf) {
                Ok(0) => return Ok(start.elapsed()),
                Ok(n) => return Err(String::from_utf8_lossy(&buf[..n]).to_string()),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) => {}
                Err(_) => return Ok(start.elapsed()),
            }
            std::thread::sleep(Duration::from_millis(30));
        }
        Err("still open after 10 s".to_owned())
    })
    .await
    .unwrap();
    let elapsed = outcome.expect("the slow client was not disconnected");
    assert_closed_between(elapsed, Duration::from_millis(450), Duration::from_secs(5));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_connection_that_sends_nothing_is_closed_after_the_header_timeout() {
    let (addr, _stop, _server) = start_bounded(bounds(500, 30_000, 16)).await;
    let closed = tokio::task::spawn_blocking(move || {
        let mut stream = TcpStream::connect(addr).unwrap();
        time_to_close(&mut stream, Duration::from_secs(10))
    })
    .await
    .unwrap();
    let elapsed = closed.expect("still open after 10 s").unwrap();
    assert_closed_between(elapsed, Duration::from_millis(450), Duration::from_secs(5));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_keep_alive_connection_is_closed_after_the_idle_timeout() {
    // The header timeout is shorter than the idle one: waiting between requests is not reading
    // a header.
    let (addr, _stop, _server) = start_bounded(bounds(300, 1500, 16)).await;
    let (second, closed) = tokio::task::spawn_blocking(move || {
        let mut stream = TcpStream::connect(addr).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        stream
            .write_all(keep_alive_get(addr, "/healthz").as_bytes())
            .unwrap();
        let first = read_response(&mut stream);
        assert_eq!(first.map(|r| r.0), Some(200));
        // Idle for longer than the header timeout, less than the idle one: still served.
        std::thread::sleep(Duration::from_millis(700));
        stream
            .write_all(keep_alive_get(addr, "/healthz").as_bytes())
            .unwrap();
        let second = read_response(&mut stream);
        (second, time_to_close(&mut stream, Duration::from_secs(10)))
    })
    .await
    .unwrap();
    assert_eq!(second.map(|r| r.0), Some(200));
    let elapsed = closed.expect("still open after 10 s").unwrap();
    assert_closed_between(elapsed, Duration::from_millis(1300), Duration::from_secs(6));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_request_in_flight_is_not_cut_by_the_timeouts() {
    let (addr, _stop, _server) = start_bounded(bounds(300, 300, 16)).await;
    let answer = tokio::task::spawn_blocking(move || {
        let body = json!({"id": "slow", "robot": small_robot("Slow")}).to_string();
        let (first, second) = body.as_bytes().split_at(body.len() / 2);
        let mut stream = TcpStream::connect(addr).unwrap();
        stream
            .set_read_timeout(Some(Duration::from_secs(10)))
            .unwrap();
        write!(
            stream,
            "POST /v1/robots HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\n\
             Content-Length: {}\r\n\r\n",
            body.len()
        )
        .unwrap();
        stream.write_all(first).unwrap();
        // The body's second half comes after both timeouts: the request is in flight.
        std::thread::sleep(Duration::from_millis(900));
        stream.write_all(second).unwrap();
        read_response(&mut stream)
    })
    .await
    .unwrap();
    let (status, body) = answer.expect("no answer");
    assert_eq!(status, 201, "{body}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_limit_wait_until_one_closes() {
    let (addr, _stop, _server) = start_bounded(bounds(10_000, 10_000, 2)).await;
    tokio::task::spawn_blocking(move || {
        let open = || {
            let mut stream = TcpStream::connect(addr).unwrap();
            stream
                .set_read_timeout(Some(Duration::from_secs(5)))
                .unwrap();
            stream
                .write_all(keep_alive_get(addr, "/healthz").as_bytes())
                .unwrap();
            stream
        };
        let mut first = open();
        assert_eq!(read_response(&mut first).map(|r| r.0), Some(200));
        let mut second = open();
        assert_eq!(read_response(&mut second).map(|r| r.0), Some(200));
        // Both are idle and kept alive: a third gets no answer while they are open...
        let mut third = open();
        third
            .set_read_timeout(Some(Duration::from_millis(700)))
            .unwrap();
        assert_eq!(read_response(&mut third), None);
        // ... and its answer once one of them closes.
        drop(first);
        third
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        let mut third = third;
        let _ = &mut second;
        assert_eq!(read_response(&mut third).map(|r| r.0), Some(200));
    })
    .await
    .unwrap();
}

/// Sends `head` (a raw request head) and reads the answer until the server closes.
fn raw_answer(addr: SocketAddr, head: &str) -> (u16, String, String) {
    let mut stream = TcpStream::connect(addr).unwrap();
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    // The server may answer and close before it has read everything.
    let _ = stream.write_all(head.as_bytes());
    let mut response = Vec::new();
    let _ = stream.read_to_end(&mut response);
    let response = String::from_utf8_lossy(&response).to_string();
    let (head, body) = response.split_once("\r\n\r\n").unwrap_or((&response, ""));
    let status = head
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    (status, head.to_ascii_lowercase(), body.to_owned())
}

/// hyper's own answers to heads it refuses (414, 431, 400) come with problem-details bodies.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refused_request_heads_are_answered_with_problem_details() {
    let (addr, stop, server) = start_bounded(ServerConfig::default()).await;
    let long_uri = format!("/v1/robots?x={}", "a".repeat(70_000));
    let many_headers: String = (0..150).map(|i| format!("x-h{i}: v\r\n")).collect();
    let cases = [
        (
            414,
            format!("GET {long_uri} HTTP/1.1\r\nHost: {addr}\r\n\r\n"),
        ),
        (
            431,
            format!("GET /healthz HTTP/1.1\r\nHost: {addr}\r\n{many_headers}\r\n"),
        ),
        (400, "GET /healthz BAD\r\n\r\n".to_owned()),
    ];
    let results = tokio::task::spawn_blocking(move || {
        cases
            .into_iter()
            .map(|(want, head)| (want, raw_answer(addr, &head)))
            .collect::<Vec<_>>()
    })
    .await
    .unwrap();
    for (want, (status, head, body)) in results {
        assert_eq!(status, want, "{head}\n{body}");
        assert!(
            head.contains("content-type: application/problem+json"),
            "{want}: {head}"
        );
        // As the OpenAPI document says of 414 and 431: no request id on these answers.
        assert!(
            !head.to_ascii_lowercase().contains("x-request-id"),
            "{head}"
        );
        let problem: Value = serde_json::from_str(&body).unwrap_or_default();
        assert_eq!(problem["status"], want, "{body}");
        assert_eq!(problem["type"], "about:blank", "{body}");
        assert!(problem["detail"].as_str().is_some_and(|d| !d.is_empty()));
    }
    // An ordinary request on a new connection is unaffected.
    let (status, _) = tokio::task::spawn_blocking(move || http(addr, "GET", "/healthz", None))
        .await
        .unwrap();
    assert_eq!(status, 200);
    drop(stop);
    server.await.unwrap().unwrap();
}
