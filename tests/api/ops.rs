//! Health, readiness, metrics and the docs page.

use crate::helpers::TestApp;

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
