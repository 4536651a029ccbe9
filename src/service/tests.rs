//! Unit tests of the middleware stack on routes that only tests have (a panicking and a slow
//! handler), so production code carries no test hooks.

use std::time::Duration;

use axum::Router;
use axum::body::Body;
use axum::http::{Request, StatusCode};
use axum::routing::get;
use http_body_util::BodyExt;
use tower::ServiceExt;

use super::error::Problem;
use super::{AppConfig, PROBLEM_JSON, with_middleware};

async fn call(router: Router, uri: &str) -> (StatusCode, Option<String>, Vec<u8>) {
    let response = router
        .oneshot(Request::get(uri).body(Body::empty()).unwrap())
        .await
        .unwrap();
    let status = response.status();
    let content_type = response
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_owned());
    assert!(response.headers().contains_key("x-request-id"));
    let body = response.into_body().collect().await.unwrap().to_bytes();
    (status, content_type, body.to_vec())
}

fn test_router(timeout: Duration) -> Router {
    let config = AppConfig {
        request_timeout: timeout,
        ..AppConfig::default()
    };
    let router = Router::new()
        .route(
            "/panic",
            get(|| async {
                if true {
                    panic!("boom");
                }
                "unreachable"
            }),
        )
        .route(
            "/slow",
            get(|| async {
                tokio::time::sleep(Duration::from_secs(5)).await;
                "late"
            }),
        );
    with_middleware(router, &config)
}

#[tokio::test]
async fn a_panicking_handler_gives_a_500_problem_without_the_panic_text() {
    let (status, content_type, body) = call(test_router(Duration::from_secs(5)), "/panic").await;
    assert_eq!(status, StatusCode::INTERNAL_SERVER_ERROR);
    assert_eq!(content_type.as_deref(), Some(PROBLEM_JSON));
    let problem: Problem = serde_json::from_slice(&body).unwrap();
    assert_eq!(problem.status, 500);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:internal");
    assert!(!problem.detail.contains("boom"), "{}", problem.detail);
}

#[tokio::test]
async fn a_slow_handler_times_out_with_a_503_problem() {
    let (status, content_type, body) = call(test_router(Duration::from_millis(50)), "/slow").await;
    assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE);
    assert_eq!(content_type.as_deref(), Some(PROBLEM_JSON));
    let problem: Problem = serde_json::from_slice(&body).unwrap();
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:timeout");
    assert!(problem.detail.contains("0.05 s"), "{}", problem.detail);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_lets_the_request_in_flight_finish() {
    use std::io::{Read, Write};

    let router = Router::new().route(
        "/slow",
        get(|| async {
            tokio::time::sleep(Duration::from_millis(300)).await;
            "late"
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(super::serve(listener, router, async {
        let _ = stopped.await;
    }));
    let client = tokio::task::spawn_blocking(move || {
        let mut stream = std::net::TcpStream::connect(addr).unwrap();
        write!(
            stream,
            "GET /slow HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut response = String::new();
        stream.read_to_string(&mut response).unwrap();
        response
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    stop.send(()).unwrap();
    let response = client.await.unwrap();
    assert!(response.starts_with("HTTP/1.1 200"), "{response}");
    assert!(response.ends_with("late"), "{response}");
    tokio::time::timeout(Duration::from_secs(5), server)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
}
