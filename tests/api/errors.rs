//! Every error class comes back as problem details with a useful detail, never axum's plain
//! text, a panic or a 500.

use axum::body::Body;
use axum::http::{Method, Request};
use jouleplan::service::AppConfig;
use serde_json::json;

use crate::helpers::{TestApp, robot_spec, small_robot};

#[tokio::test]
async fn malformed_json_is_400() {
    let app = TestApp::new();
    let problem = app
        .post_raw("/v1/robots", r#"{"robot": {"name": "#)
        .await
        .problem(400);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:malformed-json");
    assert!(
        problem.detail.contains("not valid JSON"),
        "{}",
        problem.detail
    );
    let body = format!(r#"{{"robot": {}}} trailing"#, small_robot("a"));
    let problem = app.post_raw("/v1/robots", &body).await.problem(400);
    assert!(problem.detail.contains("trailing"), "{}", problem.detail);
    let problem = app.post_raw("/v1/robots", "").await.problem(400);
    assert!(problem.detail.contains("empty"), "{}", problem.detail);
}

#[tokio::test]
async fn a_wrong_type_is_422_naming_the_field() {
    let app = TestApp::new();
    let mut doc = robot_spec();
    doc["joints"][2]["d"] = json!("zero");
    let problem = app
        .post_json("/v1/robots", &json!({"robot": doc}))
        .await
        .problem(422);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:invalid-body");
    assert_eq!(problem.field.as_deref(), Some("/robot/joints/2/d"));
    assert!(
        problem.detail.contains("invalid type"),
        "{}",
        problem.detail
    );
}

#[tokio::test]
async fn an_unknown_field_is_422_naming_it() {
    let app = TestApp::new();
    let mut doc = robot_spec();
    doc["joints"][1]["q_maximum"] = json!(1.0);
    let problem = app
        .post_json("/v1/robots", &json!({"robot": doc}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/robot/joints/1/q_maximum"));
    assert!(
        problem.detail.contains("unknown field `q_maximum`"),
        "{}",
        problem.detail
    );
    // At the top level too.
    let problem = app
        .post_json(
            "/v1/robots",
            &json!({"robot": small_robot("a"), "colour": "red"}),
        )
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/colour"));
}

#[tokio::test]
async fn a_missing_field_is_422_naming_it() {
    let app = TestApp::new();
    let mut doc = robot_spec();
    doc["joints"][0]["drive"]
        .as_object_mut()
        .unwrap()
        .remove("voltage");
    let problem = app
        .post_json("/v1/robots", &json!({"robot": doc}))
        .await
        .problem(422);
    assert_eq!(
        problem.field.as_deref(),
        Some("/robot/joints/0/drive/voltage")
    );
    assert!(
        problem.detail.contains("missing field"),
        "{}",
        problem.detail
    );
    let problem = app.post_json("/v1/robots", &json!({})).await.problem(422);
    assert_eq!(problem.field.as_deref(), Some("/robot"));
}

#[tokio::test]
async fn nan_and_overflowing_numbers_are_rejected_with_a_hint() {
    let app = TestApp::new();
    let text = robot_spec().to_string();
    // `1e999` is valid JSON but no 64-bit float: 422 naming the field.
    let body = format!(
        r#"{{"robot": {}}}"#,
        text.replacen(r#""a":0.1172"#, r#""a":1e999"#, 1)
    );
    assert!(body.contains("1e999"));
    let problem = app.post_raw("/v1/robots", &body).await.problem(422);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:invalid-body");
    assert_eq!(problem.field.as_deref(), Some("/robot/joints/0/a"));
    assert!(problem.detail.contains("JSON has no NaN or Infinity"));
    // The non-JSON literals are syntax errors: 400.
    for bad in ["NaN", "Infinity", "-Infinity"] {
        let body = format!(
            r#"{{"robot": {}}}"#,
            text.replacen(r#""a":0.1172"#, &format!(r#""a":{bad}"#), 1)
        );
        assert!(body.contains(bad));
        let problem = app.post_raw("/v1/robots", &body).await.problem(400);
        assert_eq!(problem.problem_type, "urn:jouleplan:problem:malformed-json");
        assert!(
            problem.detail.contains("JSON has no NaN or Infinity"),
            "{bad}: {}",
            problem.detail
        );
    }
}

#[tokio::test]
async fn an_unknown_robot_is_404() {
    let app = TestApp::new();
    let problem = app.get("/v1/robots/nobody").await.problem(404);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:not-found");
    assert!(problem.detail.contains("nobody"));
    // Not even a slug: still just not found.
    app.get("/v1/robots/NOT_A_SLUG").await.problem(404);
}

#[tokio::test]
async fn a_duplicate_id_is_409() {
    let app = TestApp::new();
    let body = json!({"id": "food-robot-6dof", "robot": small_robot("x")});
    let problem = app.post_json("/v1/robots", &body).await.problem(409);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:conflict");
    assert!(
        problem.detail.contains("already exists"),
        "{}",
        problem.detail
    );
}

#[tokio::test]
async fn an_oversized_body_is_413() {
    let app = TestApp::with_config(AppConfig {
        body_limit: 1024,
        ..AppConfig::default()
    });
    let big = json!({"robot": small_robot(&"x".repeat(2000))});
    // With a Content-Length (rejected before reading) ...
    let problem = app.post_json("/v1/robots", &big).await.problem(413);
    assert_eq!(
        problem.problem_type,
        "urn:jouleplan:problem:payload-too-large"
    );
    assert!(problem.detail.contains("1024 bytes"), "{}", problem.detail);
    // ... and streamed without one (rejected while reading).
    let chunks: Vec<Result<String, std::io::Error>> = vec![
        Ok(big.to_string()[..600].to_owned()),
        Ok(big.to_string()[600..].to_owned()),
    ];
    let stream = Body::from_stream(futures_util::stream::iter(chunks));
    let request = Request::builder()
        .method(Method::POST)
        .uri("/v1/robots")
        .header("content-type", "application/json")
        .body(stream)
        .unwrap();
    let response = app.send(request).await;
    let problem = response.problem(413);
    assert!(problem.detail.contains("1024 bytes"), "{}", problem.detail);
}

#[tokio::test]
async fn a_wrong_or_missing_content_type_is_415() {
    let app = TestApp::new();
    let body = json!({"robot": small_robot("a")}).to_string();
    let problem = app
        .call(Method::POST, "/v1/robots", Some("text/plain"), body.clone())
        .await
        .problem(415);
    assert_eq!(
        problem.problem_type,
        "urn:jouleplan:problem:unsupported-media-type"
    );
    assert!(problem.detail.contains("text/plain"), "{}", problem.detail);
    let problem = app
        .call(Method::POST, "/v1/robots", None, body.clone())
        .await
        .problem(415);
    assert!(
        problem.detail.contains("no Content-Type"),
        "{}",
        problem.detail
    );
    // Parameters and +json types are fine.
    let ok = app
        .call(
            Method::POST,
            "/v1/robots",
            Some("application/json; charset=utf-8"),
            body,
        )
        .await;
    assert_eq!(ok.status, 201, "{}", ok.text());
}

#[tokio::test]
async fn api_keys_guard_v1_only() {
    let app = TestApp::with_config(AppConfig {
        api_keys: vec!["k1".into(), "k2".into()],
        ..AppConfig::default()
    });
    let missing = app.get("/v1/robots").await;
    let problem = missing.problem(401);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:unauthorized");
    assert_eq!(
        missing.header("www-authenticate"),
        Some(r#"Bearer realm="jouleplan""#)
    );

    let with = |key: &str| {
        Request::get("/v1/robots")
            .header("authorization", key)
            .body(Body::empty())
            .unwrap()
    };
    let wrong = app.send(with("Bearer nope")).await;
    wrong.problem(401);
    assert!(
        wrong
            .header("www-authenticate")
            .unwrap()
            .contains("invalid_token")
    );
    app.send(with("Basic azE6")).await.problem(401);
    assert_eq!(app.send(with("Bearer k2")).await.status, 200);
    assert_eq!(app.send(with("bearer k1")).await.status, 200);

    // A write without a key is refused before the body is looked at.
    app.post_raw("/v1/robots", "not json").await.problem(401);
    // Unknown /v1 routes and wrong methods are authenticated first: no probing without a key.
    for uri in ["/v1/nope", "/v1/robots/a/b", "/v1"] {
        app.get(uri).await.problem(401);
    }
    app.call(Method::PATCH, "/v1/robots", None, Body::empty())
        .await
        .problem(401);
    let known = Request::get("/v1/nope")
        .header("authorization", "Bearer k1")
        .body(Body::empty())
        .unwrap();
    assert_eq!(app.send(known).await.status, 404);
    // Open endpoints stay open.
    for open in ["/healthz", "/readyz", "/metrics", "/openapi.json", "/docs/"] {
        assert_eq!(app.get(open).await.status, 200, "{open}");
    }
}

#[tokio::test]
async fn an_unknown_route_is_404_problem() {
    let app = TestApp::new();
    for uri in ["/nope", "/v1/nope", "/v1/robots/a/b", "/v2/robots"] {
        let problem = app.get(uri).await.problem(404);
        assert_eq!(problem.problem_type, "about:blank");
        assert_eq!(problem.title, "Not Found");
        assert!(problem.detail.contains(uri), "{}", problem.detail);
    }
}

#[tokio::test]
async fn a_wrong_method_is_405_problem_with_allow() {
    let app = TestApp::new();
    let response = app
        .call(
            Method::PATCH,
            "/v1/robots/food-robot-6dof",
            None,
            Body::empty(),
        )
        .await;
    let problem = response.problem(405);
    assert_eq!(problem.problem_type, "about:blank");
    let allow = response.header("allow").unwrap().to_owned();
    for m in ["GET", "PUT", "DELETE"] {
        assert!(allow.contains(m), "{allow}");
    }
    assert!(problem.detail.contains("PATCH"), "{}", problem.detail);
    app.call(Method::DELETE, "/healthz", None, Body::empty())
        .await
        .problem(405);
}

#[tokio::test]
async fn every_error_carries_a_request_id() {
    let app = TestApp::new();
    let response = app.get("/v1/robots/nobody").await;
    assert!(
        response
            .header("x-request-id")
            .is_some_and(|id| !id.is_empty())
    );
    // A client's own id is kept.
    let request = Request::get("/nope")
        .header("x-request-id", "client-123")
        .body(Body::empty())
        .unwrap();
    assert_eq!(
        app.send(request).await.header("x-request-id"),
        Some("client-123")
    );
    // An id that is too long, not printable or repeated is replaced by a generated one (the
    // service would otherwise repeat it in every response and log line).
    let long = "x".repeat(jouleplan::service::MAX_REQUEST_ID_LEN + 1);
    let fine = "y".repeat(jouleplan::service::MAX_REQUEST_ID_LEN);
    for (ids, kept) in [
        (vec![long.as_str()], false),
        (vec!["has space"], false),
        (vec!["a", "b"], false),
        (vec![fine.as_str()], true),
    ] {
        let mut request = Request::get("/healthz");
        for id in &ids {
            request = request.header("x-request-id", *id);
        }
        let response = app.send(request.body(Body::empty()).unwrap()).await;
        let got = response
            .header("x-request-id")
            .unwrap_or_default()
            .to_owned();
        assert_eq!(got == ids[0], kept, "{ids:?} -> {got}");
        assert!(!got.is_empty() && got.len() <= jouleplan::service::MAX_REQUEST_ID_LEN);
    }
}

/// No error answer repeats a large input without a bound: an unknown member named by a
/// megabyte-long key, in a plan body, a robot document and a JSON dataset upload, gives a 4xx
/// of a few kilobytes that still names the member's start.
#[tokio::test]
async fn errors_quote_at_most_a_bounded_part_of_a_huge_input() {
    let app = TestApp::new();
    let key = "k".repeat(1 << 20);
    let mut plan = crate::helpers::plan_body();
    plan[key.as_str()] = json!(1);
    let mut robot = robot_spec();
    robot["joints"][0][key.as_str()] = json!(1);
    let dataset = format!(r#"{{"samples": [], "{key}": 1}}"#);
    let answers = [
        app.post_json("/v1/robots/food-robot-6dof/plans", &plan)
            .await,
        app.post_json("/v1/robots", &json!({"id": "huge", "robot": robot}))
            .await,
        app.call(
            Method::POST,
            "/v1/robots/food-robot-6dof/datasets",
            Some("application/json"),
            dataset,
        )
        .await,
    ];
    for answer in answers {
        assert_eq!(answer.status, 422, "{}", answer.text());
        assert!(answer.body.len() < 4096, "{} bytes", answer.body.len());
        let problem = answer.problem(422);
        assert!(problem.detail.contains("kkkk"), "{}", problem.detail);
        assert!(problem.detail.contains("more bytes"), "{}", problem.detail);
    }
}
