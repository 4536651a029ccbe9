//! The OpenAPI document: the checked-in copy is current, the served one is the same, and it
//! lists every response the service gives.

use std::collections::BTreeSet;

use axum::body::Body;
use axum::http::{Method, Request};
use jouleplan::service::{self, AppConfig};
use serde_json::{Value, json};

use crate::helpers::{TestApp, robot_spec, small_robot};

fn checked_in() -> String {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json");
    std::fs::read_to_string(path).unwrap_or_default()
}

#[test]
fn checked_in_document_is_current() {
    let generated = service::openapi_json();
    assert!(
        generated == checked_in(),
        "openapi/openapi.json is out of date: regenerate it with \
         `cargo run -- openapi > openapi/openapi.json` and review the diff"
    );
}

#[tokio::test]
async fn served_document_is_the_checked_in_one() {
    let app = TestApp::new();
    let served = app.get("/openapi.json").await;
    assert_eq!(served.status, 200);
    assert_eq!(served.text(), service::openapi_json());
    let doc = served.json();
    assert_eq!(doc["openapi"], "3.1.0");
    for path in [
        "/v1/robots",
        "/v1/robots/{id}",
        "/v1/robots/{id}/models",
        "/v1/robots/{id}/models/{version}",
        "/v1/robots/{id}/models/{version}/document",
        "/v1/robots/{id}/models/{version}/activate",
        "/v1/robots/{id}/plans",
        "/v1/robots/{id}/plans/{plan_id}",
        "/v1/robots/{id}/plans/{plan_id}/plot.svg",
        "/v1/robots/{id}/plan-batches",
        "/v1/robots/{id}/predict",
        "/v1/robots/{id}/simulate",
        "/healthz",
        "/readyz",
        "/metrics",
    ] {
        assert!(doc["paths"].get(path).is_some(), "{path} missing");
    }
}

fn doc() -> Value {
    serde_json::to_value(service::openapi()).unwrap()
}

fn operations(doc: &Value) -> Vec<(String, String, Value)> {
    let mut out = Vec::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            out.push((method.to_uppercase(), path.clone(), op.clone()));
        }
    }
    out
}

#[test]
fn every_error_response_is_a_problem_and_v1_needs_a_key() {
    let doc = doc();
    assert!(doc["components"]["schemas"].get("Problem").is_some());
    assert_eq!(
        doc["components"]["securitySchemes"]["api_key"]["scheme"],
        "bearer"
    );
    assert_eq!(doc["security"], json!([{}, {"api_key": []}]));
    for (method, path, op) in operations(&doc) {
        let responses = op["responses"].as_object().unwrap();
        for (status, response) in responses {
            if status.starts_with('4') || status.starts_with('5') {
                assert_eq!(
                    response["content"]["application/problem+json"]["schema"]["$ref"],
                    "#/components/schemas/Problem",
                    "{method} {path} {status}"
                );
            }
        }
        if path.starts_with("/v1/") {
            assert!(responses.contains_key("401"), "{method} {path}");
            // Inherits the document's "no key, or the bearer key": keys are optional.
            assert!(op.get("security").is_none(), "{method} {path}");
            assert!(responses.contains_key("500"), "{method} {path}");
        } else {
            assert_eq!(op["security"], json!([]), "{method} {path}");
        }
        if op.get("requestBody").is_some() {
            for status in ["400", "413", "415", "422"] {
                assert!(responses.contains_key(status), "{method} {path} {status}");
            }
        }
    }
}

/// Sends one request of each kind the tests know and checks that its status is documented for
/// its operation.
#[tokio::test]
async fn every_status_the_service_gives_is_documented() {
    let app = TestApp::with_config(AppConfig {
        api_keys: vec!["key".into()],
        body_limit: 16 * 1024,
        ..AppConfig::default()
    });
    let request = |method: Method, uri: &str, key: bool, ct: Option<&str>, body: String| {
        let mut b = Request::builder().method(method).uri(uri);
        if key {
            b = b.header("authorization", "Bearer key");
        }
        if let Some(ct) = ct {
            b = b.header("content-type", ct);
        }
        b.body(Body::from(body)).unwrap()
    };
    let json_ct = Some("application/json");
    let good = json!({"id": "arm", "robot": small_robot("arm")}).to_string();
    let good_put = json!({"robot": small_robot("arm")}).to_string();
    let mut invalid = robot_spec();
    invalid["joints"][0]["q_max"] = json!(-5.0);
    let invalid = json!({"robot": invalid}).to_string();
    let huge = json!({"robot": small_robot(&"x".repeat(20_000))}).to_string();
    let broken = "{".to_owned();

    use Method as M;
    let cases: Vec<(&str, Request<Body>)> = vec![
        (
            "/v1/robots",
            request(M::POST, "/v1/robots", true, json_ct, good.clone()),
        ),
        (
            "/v1/robots",
            request(M::POST, "/v1/robots", true, json_ct, good.clone()),
        ),
        (
            "/v1/robots",
            request(M::POST, "/v1/robots", true, json_ct, broken.clone()),
        ),
        (
            "/v1/robots",
            request(M::POST, "/v1/robots", true, json_ct, invalid.clone()),
        ),
        (
            "/v1/robots",
            request(M::POST, "/v1/robots", true, json_ct, huge.clone()),
        ),
        (
            "/v1/robots",
            request(M::POST, "/v1/robots", true, Some("text/csv"), good.clone()),
        ),
        (
            "/v1/robots",
            request(M::POST, "/v1/robots", false, json_ct, good.clone()),
        ),
        (
            "/v1/robots",
            request(M::GET, "/v1/robots", true, None, String::new()),
        ),
        (
            "/v1/robots",
            request(M::GET, "/v1/robots", false, None, String::new()),
        ),
        (
            "/v1/robots/{id}",
            request(M::GET, "/v1/robots/arm", true, None, String::new()),
        ),
        (
            "/v1/robots/{id}",
            request(M::GET, "/v1/robots/zzz", true, None, String::new()),
        ),
        (
            "/v1/robots/{id}",
            request(M::GET, "/v1/robots/arm", false, None, String::new()),
        ),
        (
            "/v1/robots/{id}",
            request(M::PUT, "/v1/robots/arm", true, json_ct, good_put.clone()),
        ),
        (
            "/v1/robots/{id}",
            request(M::PUT, "/v1/robots/zzz", true, json_ct, good_put.clone()),
        ),
        (
            "/v1/robots/{id}",
            request(M::PUT, "/v1/robots/arm", true, json_ct, broken.clone()),
        ),
        (
            "/v1/robots/{id}",
            request(M::PUT, "/v1/robots/arm", true, json_ct, invalid.clone()),
        ),
        (
            "/v1/robots/{id}",
            request(M::PUT, "/v1/robots/arm", true, json_ct, huge.clone()),
        ),
        (
            "/v1/robots/{id}",
            request(M::PUT, "/v1/robots/arm", true, None, good_put.clone()),
        ),
        (
            "/v1/robots/{id}",
            request(M::PUT, "/v1/robots/arm", false, json_ct, good_put.clone()),
        ),
        (
            "/v1/robots/{id}",
            request(M::DELETE, "/v1/robots/arm", false, None, String::new()),
        ),
        (
            "/v1/robots/{id}",
            request(M::DELETE, "/v1/robots/arm", true, None, String::new()),
        ),
        (
            "/v1/robots/{id}",
            request(M::DELETE, "/v1/robots/arm", true, None, String::new()),
        ),
        (
            "/healthz",
            request(M::GET, "/healthz", false, None, String::new()),
        ),
        (
            "/readyz",
            request(M::GET, "/readyz", false, None, String::new()),
        ),
        (
            "/metrics",
            request(M::GET, "/metrics", false, None, String::new()),
        ),
    ];
    let doc = doc();
    let mut seen = BTreeSet::new();
    for (template, req) in cases {
        let method = req.method().as_str().to_lowercase();
        let response = app.send(req).await;
        let status = response.status.as_u16().to_string();
        let documented = doc["paths"][template][&method]["responses"]
            .get(&status)
            .is_some();
        assert!(
            documented,
            "{method} {template} answered {status}, which its OpenAPI entry does not list: {}",
            response.text()
        );
        seen.insert((method, template, status));
    }
    // The cases above really reached every kind of status (guards against a case going stale).
    let statuses: BTreeSet<_> = seen.iter().map(|(_, _, s)| s.as_str()).collect();
    for s in [
        "200", "201", "204", "400", "401", "404", "409", "413", "415", "422",
    ] {
        assert!(statuses.contains(s), "no case produced {s}: {seen:?}");
    }
}

/// The new endpoints' statuses, each checked against its OpenAPI entry.
#[tokio::test]
async fn every_status_of_the_model_plan_predict_and_simulate_endpoints_is_documented() {
    use crate::helpers::{MODEL_FIXTURE, plan_body, with};

    let app = TestApp::new();
    app.post_json(
        "/v1/robots",
        &json!({"id": "arm", "robot": small_robot("arm")}),
    )
    .await;
    let r = "/v1/robots/food-robot-6dof";
    let plan = app
        .post_json(&format!("{r}/plans"), &plan_body())
        .await
        .json();
    let pid = plan["id"].as_str().unwrap().to_owned();
    let req = |method: Method, uri: String, body: Option<String>| {
        let mut b = Request::builder().method(method).uri(uri);
        if body.is_some() {
            b = b.header("content-type", "application/json");
        }
        b.body(Body::from(body.unwrap_or_default())).unwrap()
    };
    let body = |v: serde_json::Value| Some(v.to_string());
    let plan_json = body(plan_body());
    let two_states =
        body(json!({"states": [{"q": [0.0, 0.0], "qd": [0.0, 0.0], "qdd": [0.0, 0.0]}]}));
    use Method as M;
    let cases: Vec<(&str, Request<Body>)> = vec![
        (
            "/v1/robots/{id}/models",
            req(M::GET, format!("{r}/models"), None),
        ),
        (
            "/v1/robots/{id}/models",
            req(M::GET, "/v1/robots/x/models".into(), None),
        ),
        (
            "/v1/robots/{id}/models",
            req(M::POST, format!("{r}/models"), Some(MODEL_FIXTURE.into())),
        ),
        (
            "/v1/robots/{id}/models",
            req(
                M::POST,
                format!("{r}/models?activate=no"),
                Some(MODEL_FIXTURE.into()),
            ),
        ),
        (
            "/v1/robots/{id}/models",
            req(
                M::POST,
                "/v1/robots/arm/models".into(),
                Some(MODEL_FIXTURE.into()),
            ),
        ),
        (
            "/v1/robots/{id}/models",
            req(
                M::POST,
                "/v1/robots/x/models".into(),
                Some(MODEL_FIXTURE.into()),
            ),
        ),
        (
            "/v1/robots/{id}/models/{version}",
            req(M::GET, format!("{r}/models/1"), None),
        ),
        (
            "/v1/robots/{id}/models/{version}",
            req(M::GET, format!("{r}/models/9"), None),
        ),
        (
            "/v1/robots/{id}/models/{version}/document",
            req(M::GET, format!("{r}/models/1/document"), None),
        ),
        (
            "/v1/robots/{id}/models/{version}/document",
            req(M::GET, format!("{r}/models/9/document"), None),
        ),
        (
            "/v1/robots/{id}/models/{version}/activate",
            req(M::POST, format!("{r}/models/1/activate"), None),
        ),
        (
            "/v1/robots/{id}/models/{version}/activate",
            req(M::POST, format!("{r}/models/9/activate"), None),
        ),
        (
            "/v1/robots/{id}/models/{version}",
            req(M::DELETE, format!("{r}/models/2"), None),
        ),
        (
            "/v1/robots/{id}/models/{version}",
            req(M::DELETE, format!("{r}/models/2"), None),
        ),
        (
            "/v1/robots/{id}/plans",
            req(M::POST, format!("{r}/plans"), plan_json.clone()),
        ),
        (
            "/v1/robots/{id}/plans",
            req(M::POST, format!("{r}/plans"), Some("{".into())),
        ),
        (
            "/v1/robots/{id}/plans",
            req(
                M::POST,
                format!("{r}/plans"),
                body(with(&plan_body(), json!({"duration_s": 0.1}))),
            ),
        ),
        (
            "/v1/robots/{id}/plans",
            req(
                M::POST,
                "/v1/robots/arm/plans".into(),
                body(json!({"start": [0.0, 0.0], "goal": [0.1, 0.1], "duration_s": 2.0})),
            ),
        ),
        (
            "/v1/robots/{id}/plans",
            req(M::POST, "/v1/robots/x/plans".into(), plan_json.clone()),
        ),
        (
            "/v1/robots/{id}/plans",
            req(M::GET, format!("{r}/plans"), None),
        ),
        (
            "/v1/robots/{id}/plans",
            req(M::GET, format!("{r}/plans?limit=0"), None),
        ),
        (
            "/v1/robots/{id}/plans/{plan_id}",
            req(M::GET, format!("{r}/plans/{pid}"), None),
        ),
        (
            "/v1/robots/{id}/plans/{plan_id}",
            req(M::GET, format!("{r}/plans/nope"), None),
        ),
        (
            "/v1/robots/{id}/plans/{plan_id}/plot.svg",
            req(M::GET, format!("{r}/plans/{pid}/plot.svg"), None),
        ),
        (
            "/v1/robots/{id}/plans/{plan_id}/plot.svg",
            req(M::GET, format!("{r}/plans/nope/plot.svg"), None),
        ),
        (
            "/v1/robots/{id}/plans/{plan_id}",
            req(M::DELETE, format!("{r}/plans/{pid}"), None),
        ),
        (
            "/v1/robots/{id}/plans/{plan_id}",
            req(M::DELETE, format!("{r}/plans/{pid}"), None),
        ),
        (
            "/v1/robots/{id}/plan-batches",
            req(
                M::POST,
                format!("{r}/plan-batches"),
                body(json!({"tasks": [plan_body()]})),
            ),
        ),
        (
            "/v1/robots/{id}/plan-batches",
            req(
                M::POST,
                format!("{r}/plan-batches"),
                body(json!({"tasks": []})),
            ),
        ),
        (
            "/v1/robots/{id}/plan-batches",
            req(
                M::POST,
                "/v1/robots/x/plan-batches".into(),
                body(json!({"tasks": [1]})),
            ),
        ),
        (
            "/v1/robots/{id}/predict",
            req(M::POST, format!("{r}/predict"), body(json!({"states": []}))),
        ),
        (
            "/v1/robots/{id}/predict",
            req(M::POST, "/v1/robots/arm/predict".into(), two_states.clone()),
        ),
        (
            "/v1/robots/{id}/predict",
            req(M::POST, format!("{r}/predict"), two_states.clone()),
        ),
        (
            "/v1/robots/{id}/predict",
            req(M::POST, "/v1/robots/x/predict".into(), two_states),
        ),
        (
            "/v1/robots/{id}/simulate",
            req(
                M::POST,
                format!("{r}/simulate"),
                body(json!({"samples": 20})),
            ),
        ),
        (
            "/v1/robots/{id}/simulate",
            req(
                M::POST,
                format!("{r}/simulate"),
                body(json!({"samples": 20, "format": "csv"})),
            ),
        ),
        (
            "/v1/robots/{id}/simulate",
            req(M::POST, "/v1/robots/arm/simulate".into(), body(json!({}))),
        ),
        (
            "/v1/robots/{id}/simulate",
            req(M::POST, "/v1/robots/x/simulate".into(), body(json!({}))),
        ),
    ];
    let doc = doc();
    let mut seen = BTreeSet::new();
    for (template, req) in cases {
        let method = req.method().as_str().to_lowercase();
        let uri = req.uri().to_string();
        let response = app.send(req).await;
        let status = response.status.as_u16().to_string();
        let entry = &doc["paths"][template][&method];
        assert!(entry.is_object(), "{method} {template} is not documented");
        assert!(
            entry["responses"].get(&status).is_some(),
            "{method} {uri} answered {status}, which its OpenAPI entry does not list: {}",
            response.text()
        );
        seen.insert(status);
    }
    for s in ["200", "201", "204", "400", "404", "409", "422"] {
        assert!(seen.contains(s), "no case produced {s}: {seen:?}");
    }
}

/// Every `$ref` names a schema the document has (a dangling one stops validators, and
/// generators drop the operation).
#[test]
fn every_reference_resolves() {
    fn walk(value: &Value, doc: &Value, refs: &mut usize) {
        match value {
            Value::Object(map) => {
                if let Some(Value::String(target)) = map.get("$ref") {
                    let pointer = target.trim_start_matches('#');
                    assert!(doc.pointer(pointer).is_some(), "dangling $ref {target}");
                    *refs += 1;
                }
                map.values().for_each(|v| walk(v, doc, refs));
            }
            Value::Array(items) => items.iter().for_each(|v| walk(v, doc, refs)),
            _ => {}
        }
    }
    let doc = doc();
    let mut refs = 0;
    walk(&doc, &doc, &mut refs);
    assert!(refs > 100, "{refs} references");
}

/// Document-wide settings: servers, contact, a description on every operation, and the
/// request id as a request and a response header everywhere.
#[test]
fn every_operation_is_described_and_documents_the_request_id() {
    let doc = doc();
    assert!(
        doc["servers"][0]["url"]
            .as_str()
            .is_some_and(|u| u.starts_with("http"))
    );
    assert!(doc["info"]["contact"]["name"].as_str().is_some());
    for (method, path, op) in operations(&doc) {
        let description = op["description"].as_str().unwrap_or("");
        assert!(description.len() > 20, "{method} {path}: {description:?}");
        assert!(op["summary"].as_str().is_some(), "{method} {path}");
        let params = op["parameters"].as_array().cloned().unwrap_or_default();
        assert!(
            params
                .iter()
                .any(|p| p["name"] == "x-request-id" && p["in"] == "header"),
            "{method} {path}"
        );
        for (status, response) in op["responses"].as_object().unwrap() {
            // 414 and 431 are the HTTP server's own answers, written before any middleware
            // sees the request: they carry no request id, and the document says so.
            let from_server = status == "414" || status == "431";
            assert_eq!(
                response["headers"].get("x-request-id").is_some(),
                !from_server,
                "{method} {path} {status}"
            );
        }
    }
}

/// Field names that break mainstream generators are not used: openapi-python-client's
/// `from_dict` has a local `d` that a property named `d` shadows.
#[test]
fn no_property_is_named_d() {
    fn walk(value: &Value, at: &str) {
        match value {
            Value::Object(map) => {
                if let Some(Value::Object(props)) = map.get("properties") {
                    assert!(!props.contains_key("d"), "a property `d` in {at}");
                }
                for (k, v) in map {
                    walk(v, &format!("{at}/{k}"));
                }
            }
            Value::Array(items) => items.iter().for_each(|v| walk(v, at)),
            _ => {}
        }
    }
    walk(&doc(), "");
}
