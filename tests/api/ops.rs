//! Health, readiness, metrics and the docs page.

use jouleplan::service::AppConfig;
use jouleplan::store::SqliteStore;
use serde_json::json;

use crate::helpers::{MODEL_FIXTURE, REF, TestApp, plan_body, with};

#[tokio::test]
async fn healthz_and_readyz_answer() {
    let app = TestApp::new();
    let health = app.get("/healthz").await;
    assert_eq!(health.status, 200);
    assert_eq!(health.json()["status"], "ok");
    let ready = app.get("/readyz").await;
    assert_eq!(ready.status, 200);
    assert_eq!(ready.json()["status"], "ready");
}

#[tokio::test]
async fn metrics_count_requests_per_route_template_and_status() {
    let app = TestApp::new();
    app.get("/v1/robots/food-robot-6dof").await;
    app.get("/v1/robots/nobody").await;
    app.get("/no-such-route").await;
    let metrics = app.get("/metrics").await;
    assert_eq!(metrics.status, 200);
    assert!(
        metrics
            .header("content-type")
            .unwrap()
            .starts_with("text/plain")
    );
    let text = metrics.text();
    // The recorder is process-wide: other tests add to the same counters, so look for lines,
    // not exact totals.
    let has = |needle: &str| text.lines().any(|l| l.contains(needle));
    assert!(
        has(r#"http_requests_total{method="GET",route="/v1/robots/{id}",status="200"}"#),
        "{text}"
    );
    assert!(has(r#"route="/v1/robots/{id}",status="404""#), "{text}");
    assert!(has(r#"route="unmatched",status="404""#), "{text}");
    assert!(has("http_request_duration_seconds_bucket{"), "{text}");
    // Raw ids never become labels.
    assert!(!text.contains("nobody"));
}

#[tokio::test]
async fn docs_page_is_served_offline() {
    let app = TestApp::new();
    let redirect = app.get("/docs").await;
    assert!(redirect.status.is_redirection(), "{}", redirect.status);
    let page = app.get("/docs/").await;
    assert_eq!(page.status, 200);
    assert!(
        page.text().to_lowercase().contains("swagger"),
        "{}",
        page.text()
    );
    // The UI's assets come from the binary, not a CDN.
    let css = app.get("/docs/swagger-ui.css").await;
    assert_eq!(css.status, 200);
    assert!(css.body.len() > 1000);
    let init = app.get("/docs/swagger-initializer.js").await;
    assert_eq!(init.status, 200);
    assert!(init.text().contains("/openapi.json"), "{}", init.text());
}

/// A store that cannot take writes (its size limit reached, as on a full disk): a plan is
/// still returned, unstored and saying so; other writes are 503 `unavailable` with
/// `Retry-After`; reads go on; readiness reports the store as not writable.
#[tokio::test]
async fn a_full_store_returns_plans_unstored_answers_503_and_is_not_ready() {
    let sqlite = std::sync::Arc::new(SqliteStore::in_memory().unwrap());
    let app = TestApp::over(sqlite.clone(), AppConfig::default());
    assert_eq!(app.get("/readyz").await.status, 200);
    sqlite.limit_size(0).unwrap();

    let body = with(&plan_body(), json!({"sample_period_s": 0.01}));
    let plan = app
        .post_json(&format!("/v1/robots/{REF}/plans"), &body)
        .await
        .ok();
    assert_eq!(plan["stored"], false, "{plan}");
    assert!(plan.get("id").is_none());
    assert_eq!(plan["robot_id"], REF);
    assert!(plan["energy_j"].as_f64().unwrap() > 0.0);
    let reason = plan["store_error"].as_str().unwrap();
    assert!(reason.contains("full"), "{reason}");

    let model: serde_json::Value = serde_json::from_str(MODEL_FIXTURE).unwrap();
    let refused = app
        .post_json(&format!("/v1/robots/{REF}/models"), &model)
        .await;
    let problem = refused.problem(503);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:unavailable");
    assert_eq!(refused.header("retry-after"), Some("5"));

    let listed = app.get(&format!("/v1/robots/{REF}/plans")).await.ok();
    assert_eq!(listed["plans"].as_array().unwrap().len(), 0, "{listed}");

    let ready = app.get("/readyz").await;
    let problem = ready.problem(503);
    assert!(
        problem.detail.contains("not writable"),
        "{}",
        problem.detail
    );
    assert!(problem.detail.contains("full"), "{}", problem.detail);
    assert_eq!(ready.header("retry-after"), Some("5"));

    // Room again: plans are stored as before.
    sqlite.limit_size(1 << 30).unwrap();
    let plan = app
        .post_json(&format!("/v1/robots/{REF}/plans"), &plan_body())
        .await
        .ok();
    assert_eq!(plan["stored"], true);
    assert!(plan["id"].as_str().unwrap().starts_with("plan_"));
}
