//! The models endpoints: the seeded model, import (verbatim), export, activation, deletion and
//! every way an import can be wrong.

use jouleplan::identify::model::ModelDocument;
use serde_json::{Value, json};

use crate::helpers::{MODEL_FIXTURE, REF, TestApp, plan_body, robot_spec, small_robot};

fn model_json() -> Value {
    serde_json::from_str(MODEL_FIXTURE).unwrap()
}

async fn import(
    app: &TestApp,
    robot: &str,
    query: &str,
    text: &str,
) -> crate::helpers::TestResponse {
    app.post_raw(&format!("/v1/robots/{robot}/models{query}"), text)
        .await
}

#[tokio::test]
async fn the_reference_robot_starts_with_its_pre_trained_model() {
    let app = TestApp::new();
    let list = app.get(&format!("/v1/robots/{REF}/models")).await.ok();
    assert_eq!(list["robot_id"], REF);
    assert_eq!(list["active_version"], 1);
    let models = list["models"].as_array().unwrap();
    assert_eq!(models.len(), 1);
    let m = &models[0];
    let doc = ModelDocument::from_json(MODEL_FIXTURE).unwrap();
    assert_eq!(m["version"], 1);
    assert_eq!(m["method"], doc.method.name());
    assert_eq!(m["active"], true);
    assert_eq!(m["size_bytes"], MODEL_FIXTURE.len());
    // The Table 2 row, read from the document (so a regenerated fixture needs no change here).
    assert_eq!(m["rmse"]["train"], json!(doc.metrics.train.rmse));
    assert_eq!(m["rmse"]["validation"], json!(doc.metrics.validation.rmse));
    assert_eq!(m["rmse"]["test"], json!(doc.metrics.test.rmse));
    assert!(m["created_at"].as_str().unwrap().ends_with('Z'));

    let one = app.get(&format!("/v1/robots/{REF}/models/1")).await.ok();
    assert_eq!(one["robot_id"], REF);
    assert_eq!(one["version"], 1);
    assert_eq!(one["rmse"], m["rmse"]);
    assert_eq!(
        one["metrics"],
        serde_json::to_value(&doc.metrics).unwrap(),
        "the full metrics, per joint"
    );
    assert_eq!(
        one["metrics"]["test"]["rmse_per_joint"]
            .as_array()
            .unwrap()
            .len(),
        6
    );

    let export = app
        .get(&format!("/v1/robots/{REF}/models/1/document"))
        .await;
    assert_eq!(export.status, 200);
    assert_eq!(export.header("content-type"), Some("application/json"));
    assert_eq!(export.text(), MODEL_FIXTURE, "byte for byte");
}

#[tokio::test]
async fn an_import_is_stored_verbatim_and_becomes_active() {
    let app = TestApp::new();
    // Compact JSON with a different key order than the trainer writes: kept exactly.
    let text = model_json().to_string();
    assert_ne!(text, MODEL_FIXTURE);
    let created = import(&app, REF, "", &text).await;
    assert_eq!(created.status, 201, "{}", created.text());
    assert_eq!(
        created.header("location"),
        Some("/v1/robots/food-robot-6dof/models/2")
    );
    let body = created.json();
    assert_eq!(body["version"], 2);
    assert_eq!(body["active"], true);
    assert_eq!(body["metrics"], model_json()["metrics"]);

    let export = app
        .get(&format!("/v1/robots/{REF}/models/2/document"))
        .await;
    assert_eq!(export.status, 200);
    assert_eq!(export.text(), text);

    let list = app.get(&format!("/v1/robots/{REF}/models")).await.ok();
    assert_eq!(list["active_version"], 2);
    let versions: Vec<_> = list["models"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| (m["version"].clone(), m["active"].clone()))
        .collect();
    assert_eq!(
        versions,
        [(json!(2), json!(true)), (json!(1), json!(false))],
        "newest first, one active"
    );
    let robot = app.get(&format!("/v1/robots/{REF}")).await.ok();
    assert_eq!(robot["active_model_version"], 2);

    // A plan now uses version 2.
    let plan = app
        .post_json(&format!("/v1/robots/{REF}/plans"), &plan_body())
        .await
        .ok();
    assert_eq!(plan["model_version"], 2);
}

#[tokio::test]
async fn activate_false_keeps_the_active_model_and_activate_switches() {
    let app = TestApp::new();
    let created = import(&app, REF, "?activate=false", MODEL_FIXTURE).await;
    assert_eq!(created.status, 201, "{}", created.text());
    assert_eq!(created.json()["active"], false);
    let list = app.get(&format!("/v1/robots/{REF}/models")).await.ok();
    assert_eq!(list["active_version"], 1);

    let activated = app
        .post_empty(&format!("/v1/robots/{REF}/models/2/activate"))
        .await
        .ok();
    assert_eq!(activated["version"], 2);
    assert_eq!(activated["active"], true);
    assert_eq!(
        app.get(&format!("/v1/robots/{REF}/models/1")).await.ok()["active"],
        false
    );
    // Again: nothing changes.
    app.post_empty(&format!("/v1/robots/{REF}/models/2/activate"))
        .await
        .ok();
    app.post_empty(&format!("/v1/robots/{REF}/models/9/activate"))
        .await
        .problem(404);
    app.post_empty("/v1/robots/nobody/models/1/activate")
        .await
        .problem(404);
}

#[tokio::test]
async fn deleting_the_active_model_leaves_none_and_plans_say_so() {
    let app = TestApp::new();
    let deleted = app.delete(&format!("/v1/robots/{REF}/models/1")).await;
    assert_eq!(deleted.status, 204);
    assert!(deleted.body.is_empty());
    app.get(&format!("/v1/robots/{REF}/models/1"))
        .await
        .problem(404);
    app.get(&format!("/v1/robots/{REF}/models/1/document"))
        .await
        .problem(404);
    app.delete(&format!("/v1/robots/{REF}/models/1"))
        .await
        .problem(404);
    let list = app.get(&format!("/v1/robots/{REF}/models")).await.ok();
    assert_eq!(list["active_version"], Value::Null);
    assert_eq!(list["models"], json!([]));
    let problem = app
        .post_json(&format!("/v1/robots/{REF}/plans"), &plan_body())
        .await
        .problem(409);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:no-model");
    assert!(problem.detail.contains("train or import a model first"));
    // A version number is never reused.
    let created = import(&app, REF, "", MODEL_FIXTURE).await;
    assert_eq!(created.json()["version"], 2);
}

#[tokio::test]
async fn unknown_robots_and_versions_are_404() {
    let app = TestApp::new();
    app.get("/v1/robots/nobody/models").await.problem(404);
    let problem = app
        .get(&format!("/v1/robots/{REF}/models/7"))
        .await
        .problem(404);
    assert!(problem.detail.contains('7'), "{}", problem.detail);
    app.get(&format!("/v1/robots/{REF}/models/7/document"))
        .await
        .problem(404);
    let problem = import(&app, "nobody", "", MODEL_FIXTURE).await.problem(404);
    assert!(problem.detail.contains("robot"), "{}", problem.detail);
}

#[tokio::test]
async fn an_import_that_does_not_fit_the_robot_is_422_naming_dof() {
    let app = TestApp::new();
    app.post_json(
        "/v1/robots",
        &json!({"id": "arm", "robot": small_robot("Arm")}),
    )
    .await;
    let problem = import(&app, "arm", "", MODEL_FIXTURE).await.problem(422);
    assert_eq!(problem.field.as_deref(), Some("/dof"));
    assert!(problem.detail.contains("6 joints"), "{}", problem.detail);
    assert_eq!(
        app.get("/v1/robots/arm/models").await.ok()["models"],
        json!([])
    );
}

#[tokio::test]
async fn invalid_documents_are_422_naming_the_field() {
    let app = TestApp::new();
    let uri = format!("/v1/robots/{REF}/models");
    let cases: Vec<(Value, &str)> = vec![
        (
            {
                let mut m = model_json();
                m["format"] = json!("something-else");
                m
            },
            "/format",
        ),
        (
            {
                let mut m = model_json();
                m["version"] = json!(99);
                m
            },
            "/version",
        ),
        (
            {
                let mut m = model_json();
                m["dof"] = json!(5);
                m
            },
            "/dof",
        ),
        (
            {
                let mut m = model_json();
                m.as_object_mut().unwrap().remove("metrics");
                m
            },
            "/metrics",
        ),
        (
            {
                let mut m = model_json();
                m["surprise"] = json!(1);
                m
            },
            "/surprise",
        ),
        (
            {
                let mut m = model_json();
                m["method"] = json!("magic");
                m
            },
            "/method",
        ),
        // A robot description is no model document.
        (robot_spec(), "/description"),
    ];
    for (doc, field) in cases {
        let problem = app.post_json(&uri, &doc).await.problem(422);
        assert_eq!(
            problem.field.as_deref().unwrap_or(""),
            field,
            "{}",
            problem.detail
        );
    }
    // Nothing was stored.
    let list = app.get(&uri).await.ok();
    assert_eq!(list["models"].as_array().unwrap().len(), 1);
    // Not JSON, not JSON content.
    app.post_raw(&uri, "{\"format\": ").await.problem(400);
    let wrong_type = app
        .call(
            axum::http::Method::POST,
            &uri,
            Some("text/plain"),
            MODEL_FIXTURE.to_owned(),
        )
        .await;
    wrong_type.problem(415);
}

#[tokio::test]
async fn a_malformed_query_is_400() {
    let app = TestApp::new();
    let problem = import(&app, REF, "?activate=maybe", MODEL_FIXTURE)
        .await
        .problem(400);
    assert_eq!(
        problem.problem_type,
        "urn:jouleplan:problem:invalid-parameter"
    );
    import(&app, REF, "?actvate=false", MODEL_FIXTURE)
        .await
        .problem(400);
}

/// A robot deleted and registered again restarts at version 1: no parsed model of the old robot
/// may be used for it.
#[tokio::test]
async fn a_recreated_robot_does_not_see_its_predecessors_models() {
    let app = TestApp::new();
    let body = json!({"id": "six", "robot": robot_spec()});
    app.post_json("/v1/robots", &body).await;
    import(&app, "six", "", MODEL_FIXTURE).await;
    // Plan once: the parsed model is now cached.
    let with_version = crate::helpers::with(&plan_body(), json!({"model_version": 1}));
    app.post_json("/v1/robots/six/plans", &with_version)
        .await
        .ok();
    assert_eq!(app.delete("/v1/robots/six").await.status, 204);
    app.post_json("/v1/robots", &body).await;
    let problem = app
        .post_json("/v1/robots/six/plans", &with_version)
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/model_version"));
    app.post_json("/v1/robots/six/plans", &plan_body())
        .await
        .problem(409);
    // And a deleted version is gone for plans too.
    import(&app, "six", "", MODEL_FIXTURE).await;
    app.post_json("/v1/robots/six/plans", &with_version)
        .await
        .ok();
    app.delete("/v1/robots/six/models/1").await;
    app.post_json("/v1/robots/six/plans", &with_version)
        .await
        .problem(422);
}

/// A version that is not a number is a malformed path parameter (400 `invalid-parameter`, as
/// the errors table says), on every operation that takes one; a number that names no version
/// is 404.
#[tokio::test]
async fn a_version_that_is_not_a_number_is_400() {
    let app = TestApp::new();
    let base = format!("/v1/robots/{REF}/models");
    for response in [
        app.get(&format!("{base}/abc")).await,
        app.get(&format!("{base}/abc/document")).await,
        app.post_empty(&format!("{base}/abc/activate")).await,
        app.delete(&format!("{base}/abc")).await,
        app.get(&format!("{base}/1.5")).await,
    ] {
        let problem = response.problem(400);
        assert_eq!(
            problem.problem_type, "urn:jouleplan:problem:invalid-parameter",
            "{problem:?}"
        );
        assert!(problem.detail.contains("version"), "{}", problem.detail);
    }
    app.get(&format!("{base}/99")).await.problem(404);
    // The active model is untouched by the rejected calls.
    app.get(&format!("{base}/1")).await.ok();
}
