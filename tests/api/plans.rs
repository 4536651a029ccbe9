//! The plan endpoints: the README's first request, the full flow, known dynamics, the batch,
//! listing, the figure, and every error a client can make.

use std::time::{Duration, Instant};

use jouleplan::service::AppConfig;
use serde_json::{Value, json};

use crate::helpers::{MODEL_FIXTURE, REF, TestApp, fast, plan_body, robot_spec, small_robot, with};

fn plans_uri(robot: &str) -> String {
    format!("/v1/robots/{robot}/plans")
}

#[tokio::test]
async fn the_readme_request_works_on_a_fresh_store() {
    let app = TestApp::new();
    // Exactly the README's first example: default optimiser, the seeded model.
    let body = json!({"start":[0,0.2,-0.8,-0.5,0.3,-1.0],"goal":[1.2,1.0,0.0,0.6,1.2,1.5],"duration_s":3.0});
    let plan = app.post_json(&plans_uri(REF), &body).await.ok();
    assert!(plan["id"].as_str().unwrap().starts_with("plan_"));
    assert_eq!(plan["robot_id"], REF);
    assert_eq!(plan["dynamics"], "model");
    assert_eq!(plan["model_version"], 1);
    assert_eq!(plan["duration_s"], 3.0);
    let joints = |v: &Value| -> Vec<f64> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    assert_eq!(joints(&plan["start"]), joints(&body["start"]));
    assert_eq!(joints(&plan["goal"]), joints(&body["goal"]));
    assert_eq!(plan["solver"]["algorithm"], "iwoa");
    assert_eq!(
        plan["solver"]["population"],
        jouleplan::planner::OptimizerSpec::default().population
    );
    assert_eq!(plan["energy_model"]["name"], "paper");
    assert!(plan["energy_j"].as_f64().unwrap() > 0.0);
    assert!(plan["saving_percent"]["vs_cubic"].as_f64().unwrap() > 0.0);
    assert_eq!(plan["polynomials"].as_array().unwrap().len(), 6);
    assert!(plan.get("samples").is_none());
}

#[tokio::test]
async fn create_robot_import_model_plan_fetch_and_plot() {
    let app = TestApp::new();
    let created = app
        .post_json("/v1/robots", &json!({"id": "arm-2", "robot": robot_spec()}))
        .await;
    assert_eq!(created.status, 201);
    assert_eq!(
        app.post_raw("/v1/robots/arm-2/models", MODEL_FIXTURE)
            .await
            .status,
        201
    );
    let body = with(&plan_body(), json!({"sample_period_s": 0.5}));
    let plan = app.post_json(&plans_uri("arm-2"), &body).await.ok();
    assert_eq!(plan["robot_id"], "arm-2");
    assert_eq!(plan["model_version"], 1);
    // Samples every 0.5 s over 3 s, both ends: 7.
    let samples = plan["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 7);
    assert_eq!(samples[0]["q"], json!([0.0, 0.2, -0.8, -0.5, 0.3, -1.0]));
    let id = plan["id"].as_str().unwrap();

    let fetched = app.get(&format!("{}/{id}", plans_uri("arm-2"))).await.ok();
    assert_eq!(fetched, plan, "the stored document is the one returned");

    let list = app.get(&plans_uri("arm-2")).await.ok();
    assert_eq!(list["robot_id"], "arm-2");
    let listed = &list["plans"][0];
    assert_eq!(listed["id"], id);
    assert_eq!(listed["dynamics"], "model");
    assert_eq!(listed["model_version"], 1);
    assert_eq!(listed["duration_s"], 3.0);
    assert_eq!(listed["energy_j"], plan["energy_j"]);
    assert_eq!(listed["energy_model"], "paper");
    assert_eq!(listed["start"], body["start"]);
    assert!(listed.get("samples").is_none());

    let svg = app
        .get(&format!("{}/{id}/plot.svg", plans_uri("arm-2")))
        .await;
    assert_eq!(svg.status, 200);
    assert_eq!(svg.header("content-type"), Some("image/svg+xml"));
    let text = svg.text();
    assert!(text.starts_with("<svg"), "{}", &text[..80.min(text.len())]);
    for needle in [
        "Joint positions",
        "Joint velocities",
        "Joint accelerations",
        "time t (s)",
        "position q (rad)",
        "velocity qd (rad/s)",
        "acceleration qdd (rad/s^2)",
        "\nj1\n</text>",
        "\nj6\n</text>",
    ] {
        assert!(text.contains(needle), "missing {needle:?}");
    }
    // Clients that type binary bodies as files ask for the same bytes as octet-stream.
    let request = axum::http::Request::builder()
        .uri(format!("{}/{id}/plot.svg", plans_uri("arm-2")))
        .header("accept", "application/octet-stream")
        .body(axum::body::Body::empty())
        .unwrap();
    let bytes = app.send(request).await;
    assert_eq!(bytes.status, 200);
    assert_eq!(
        bytes.header("content-type"),
        Some("application/octet-stream")
    );
    assert_eq!(bytes.text(), text);
    // Six joints in three panels.
    assert!(text.matches("<polyline").count() >= 18);

    // Plans survive nothing else: deleting one removes it.
    assert_eq!(
        app.delete(&format!("{}/{id}", plans_uri("arm-2")))
            .await
            .status,
        204
    );
    app.get(&format!("{}/{id}", plans_uri("arm-2")))
        .await
        .problem(404);
}

#[tokio::test]
async fn a_plan_with_known_dynamics() {
    let app = TestApp::new();
    let body = with(&plan_body(), json!({"dynamics": "known"}));
    let plan = app.post_json(&plans_uri(REF), &body).await.ok();
    assert_eq!(plan["dynamics"], "known");
    assert_eq!(plan["model_version"], Value::Null);
    assert!(plan["energy_j"].as_f64().unwrap() > 0.0);
    // The same seed gives the same plan.
    let again = app.post_json(&plans_uri(REF), &body).await.ok();
    assert_eq!(again["polynomials"], plan["polynomials"]);
    assert_ne!(again["id"], plan["id"]);
}

#[tokio::test]
async fn a_free_duration_plan_and_an_explicit_model_version() {
    let app = TestApp::new();
    let mut body = plan_body();
    body.as_object_mut().unwrap().remove("duration_s");
    let body = with(
        &body,
        json!({"duration_range_s": [2.0, 4.0], "model_version": 1, "energy_model": "mechanical",
               "optimizer": {"algorithm": "woa", "population": 8, "iterations": 5, "seed": 3}}),
    );
    let plan = app.post_json(&plans_uri(REF), &body).await.ok();
    let tf = plan["duration_s"].as_f64().unwrap();
    assert!((2.0..=4.0).contains(&tf), "{tf}");
    assert_eq!(plan["model_version"], 1);
    assert_eq!(plan["energy_model"]["name"], "mechanical");
    assert_eq!(plan["solver"]["algorithm"], "woa");
    assert_eq!(plan["solver"]["seed"], 3);
}

#[tokio::test]
async fn dynamics_known_without_known_dynamics_is_422() {
    let app = TestApp::new();
    app.post_json(
        "/v1/robots",
        &json!({"id": "arm", "robot": small_robot("Arm")}),
    )
    .await;
    let body = json!({"start": [0.0, 0.0], "goal": [0.5, 0.5], "duration_s": 2.0,
                      "dynamics": "known", "optimizer": fast()});
    let problem = app.post_json(&plans_uri("arm"), &body).await.problem(422);
    assert_eq!(
        problem.problem_type,
        "urn:jouleplan:problem:no-known-dynamics"
    );
    assert_eq!(problem.field.as_deref(), Some("/dynamics"));
    // And with its default dynamics: no model yet.
    let body = with(&body, json!({"dynamics": "model"}));
    let problem = app.post_json(&plans_uri("arm"), &body).await.problem(409);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:no-model");
    assert!(
        problem.detail.contains("train or import a model first")
            && problem.detail.contains("dynamics: known"),
        "{}",
        problem.detail
    );
}

#[tokio::test]
async fn unknown_robot_and_plan_are_404() {
    let app = TestApp::new();
    app.post_json(&plans_uri("nobody"), &plan_body())
        .await
        .problem(404);
    app.get(&plans_uri("nobody")).await.problem(404);
    app.get(&format!(
        "{}/plan_000000000000_0000000000000000",
        plans_uri(REF)
    ))
    .await
    .problem(404);
    app.get(&format!("{}/nothing/plot.svg", plans_uri(REF)))
        .await
        .problem(404);
    // A plan is found only under its own robot.
    let plan = app.post_json(&plans_uri(REF), &plan_body()).await.ok();
    app.post_json("/v1/robots", &json!({"id": "other", "robot": robot_spec()}))
        .await;
    app.get(&format!(
        "{}/{}",
        plans_uri("other"),
        plan["id"].as_str().unwrap()
    ))
    .await
    .problem(404);
}

/// Asserts a 422 on `field` for the plan body `body`; returns the problem.
async fn rejected(app: &TestApp, body: &Value, field: &str) -> jouleplan::service::Problem {
    let problem = app.post_json(&plans_uri(REF), body).await.problem(422);
    assert_eq!(
        problem.field.as_deref(),
        Some(field),
        "{body}: {}",
        problem.detail
    );
    problem
}

#[tokio::test]
async fn invalid_requests_are_422_naming_the_field() {
    let app = TestApp::new();
    let base = plan_body();

    // An overflowing number (how a NaN or infinity arrives in JSON).
    let text = base.to_string().replacen("0.3,", "1e999,", 1);
    assert!(text.contains("[0.0,0.2,-0.8,-0.5,1e999,-1.0]"), "{text}");
    let problem = app.post_raw(&plans_uri(REF), &text).await.problem(422);
    assert_eq!(problem.field.as_deref(), Some("/start/4"));

    // Wrong joint count.
    let problem = rejected(&app, &with(&base, json!({"start": [0.0, 0.2]})), "/start").await;
    assert!(problem.detail.contains("6 joints"), "{}", problem.detail);
    // Outside the position limits (joint 5 goes from 0 to pi/2).
    let problem = rejected(
        &app,
        &with(&base, json!({"goal": [1.2, 1.0, 0.0, 0.6, -0.5, 1.5]})),
        "/goal/4",
    )
    .await;
    assert!(problem.detail.contains("outside"), "{}", problem.detail);
    rejected(
        &app,
        &with(&base, json!({"start": [0.0, 0.2, -0.8, -0.5, -0.5, -1.0]})),
        "/start/4",
    )
    .await;
    // Both durations, neither, a bad range.
    rejected(
        &app,
        &with(&base, json!({"duration_range_s": [1.0, 2.0]})),
        "/duration_range_s",
    )
    .await;
    let mut none = base.clone();
    none.as_object_mut().unwrap().remove("duration_s");
    rejected(&app, &none, "/duration_s").await;
    // A range of three or one entries is valid JSON of the wrong shape: 422, not 400.
    for range in [json!([1.0, 2.0, 3.0]), json!([1.0])] {
        let problem = rejected(
            &app,
            &with(&none, json!({"duration_range_s": range})),
            "/duration_range_s",
        )
        .await;
        assert_eq!(problem.problem_type, "urn:jouleplan:problem:invalid-body");
    }
    rejected(
        &app,
        &with(&none, json!({"duration_range_s": [3.0, 2.0]})),
        "/duration_range_s",
    )
    .await;
    rejected(
        &app,
        &with(&base, json!({"duration_s": -1.0})),
        "/duration_s",
    )
    .await;
    // Unknown energy model, misplaced regeneration.
    let problem = rejected(
        &app,
        &with(&base, json!({"energy_model": "magic"})),
        "/energy_model",
    )
    .await;
    assert!(problem.detail.contains("magic"), "{}", problem.detail);
    rejected(
        &app,
        &with(&base, json!({"regeneration": 0.5})),
        "/regeneration",
    )
    .await;
    // Optimiser settings.
    rejected(
        &app,
        &with(&base, json!({"optimizer": {"algorithm": "pso"}})),
        "/optimizer/algorithm",
    )
    .await;
    rejected(
        &app,
        &with(&base, json!({"optimizer": {"population": 1}})),
        "/optimizer/population",
    )
    .await;
    rejected(
        &app,
        &with(&base, json!({"optimizer": {"iterations": 0}})),
        "/optimizer/iterations",
    )
    .await;
    // Too many samples, a model version that does not exist, a version with known dynamics.
    rejected(
        &app,
        &with(&base, json!({"sample_period_s": 0.0001})),
        "/sample_period_s",
    )
    .await;
    // A control period gives the document's samples too when there is no sample period: 3 s
    // every 0.1 ms is 30 000, beyond planner::MAX_SAMPLES.
    let problem = rejected(
        &app,
        &with(&base, json!({"control_period_s": 0.0001})),
        "/control_period_s",
    )
    .await;
    assert!(
        problem
            .detail
            .contains(&jouleplan::planner::MAX_SAMPLES.to_string()),
        "{}",
        problem.detail
    );
    rejected(
        &app,
        &with(&base, json!({"model_version": 9})),
        "/model_version",
    )
    .await;
    rejected(
        &app,
        &with(&base, json!({"model_version": 1, "dynamics": "known"})),
        "/model_version",
    )
    .await;
    // Unknown dynamics, unknown fields anywhere.
    let problem = rejected(
        &app,
        &with(&base, json!({"dynamics": "guess"})),
        "/dynamics",
    )
    .await;
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:invalid-body");
    let problem = rejected(&app, &with(&base, json!({"duration": 3.0})), "/duration").await;
    assert!(
        problem.detail.contains("unknown field"),
        "{}",
        problem.detail
    );
    rejected(
        &app,
        &with(&base, json!({"optimizer": {"populaton": 8}})),
        "/optimizer/populaton",
    )
    .await;
    // A missing field.
    let mut no_goal = base.clone();
    no_goal.as_object_mut().unwrap().remove("goal");
    rejected(&app, &no_goal, "/goal").await;
    // Nothing was stored.
    let list = app.get(&plans_uri(REF)).await.ok();
    assert_eq!(list["plans"], json!([]));
}

#[tokio::test]
async fn a_richer_family_plan_and_its_bad_settings() {
    let app = TestApp::new();
    let body = with(&plan_body(), json!({"polynomial_degree": 8}));
    let plan = app.post_json(&plans_uri(REF), &body).await.ok();
    assert_eq!(plan["polynomial_degree"], 8);
    assert_eq!(plan["rest_to_rest"], "velocity");
    assert!(
        plan["polynomials"]
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p.as_array().unwrap().len() == 9)
    );
    let r = &plan["solver"]["refinement"];
    assert!(r["start_energy_j"].as_f64().unwrap() >= plan["energy_j"].as_f64().unwrap());
    // Savings against the controller's default profiles are reported.
    assert!(plan["saving_percent"]["vs_trapezoid"].as_f64().unwrap() > 0.0);
    assert!(plan["saving_percent"]["vs_s_curve"].as_f64().unwrap() > 0.0);
    for (extra, field) in [
        (json!({"polynomial_degree": 3}), "/polynomial_degree"),
        (json!({"polynomial_degree": 13}), "/polynomial_degree"),
        (
            json!({"polynomial_degree": 5, "rest_to_rest": "acceleration"}),
            "/polynomial_degree",
        ),
        (json!({"rest_to_rest": "jerk"}), "/rest_to_rest"),
        (
            json!({"outside_model_domain": "ignore"}),
            "/outside_model_domain",
        ),
        (
            json!({"optimizer": {"refine_iterations": 20000}}),
            "/optimizer/refine_iterations",
        ),
    ] {
        let problem = rejected(&app, &with(&plan_body(), extra), field).await;
        assert!(problem.detail.contains("must be") || problem.detail.contains("unknown"));
    }
}

#[tokio::test]
async fn a_too_short_duration_is_infeasible_with_the_shortest_duration() {
    let app = TestApp::new();
    let response = app
        .post_json(
            &plans_uri(REF),
            &with(&plan_body(), json!({"duration_s": 0.2})),
        )
        .await;
    let problem = response.problem(422);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:infeasible");
    assert_eq!(problem.field.as_deref(), Some("/duration_s"));
    let shortest = problem.shortest_duration_s.unwrap();
    assert!(shortest > 0.2 && shortest < 3.0, "{shortest}");
    // The extension member is a top-level member of the problem document.
    let raw: Value = serde_json::from_slice(&response.body).unwrap();
    assert_eq!(raw["shortest_duration_s"], json!(shortest));
    // Just above it, the plan succeeds.
    let body = with(
        &plan_body(),
        json!({"duration_s": shortest * 1.01, "dynamics": "known"}),
    );
    let plan = app.post_json(&plans_uri(REF), &body).await.ok();
    assert!((plan["duration_s"].as_f64().unwrap() - shortest * 1.01).abs() < 1e-12);
}

#[tokio::test]
async fn a_batch_gives_one_result_per_task_and_bad_tasks_fail_alone() {
    let app = TestApp::new();
    let good = plan_body();
    let known = with(&good, json!({"dynamics": "known"}));
    let outside = with(&good, json!({"start": [0.0, 0.2, -0.8, -0.5, -0.5, -1.0]}));
    let unknown_field = with(&good, json!({"speed": 1}));
    let short = with(&good, json!({"duration_s": 0.2}));
    let tasks = format!(
        r#"{{"tasks": [{good}, {outside}, {known}, {unknown_field}, {short}, {}]}}"#,
        good.to_string().replacen("0.3,", "1e999,", 1)
    );
    let batch = app
        .post_raw(&format!("/v1/robots/{REF}/plan-batches"), &tasks)
        .await
        .ok();
    assert_eq!(batch["robot_id"], REF);
    assert_eq!(batch["succeeded"], 2);
    assert_eq!(batch["failed"], 4);
    let results = batch["results"].as_array().unwrap();
    let statuses: Vec<_> = results.iter().map(|r| r["status"].clone()).collect();
    assert_eq!(statuses, [200, 422, 200, 422, 422, 422]);
    for (i, r) in results.iter().enumerate() {
        assert_eq!(r["index"], i);
    }
    assert_eq!(results[0]["plan"]["dynamics"], "model");
    assert_eq!(results[2]["plan"]["dynamics"], "known");
    assert_eq!(results[1]["problem"]["field"], "/tasks/1/start/4");
    assert_eq!(results[3]["problem"]["field"], "/tasks/3/speed");
    assert_eq!(
        results[4]["problem"]["type"],
        "urn:jouleplan:problem:infeasible"
    );
    assert!(results[4]["problem"]["shortest_duration_s"].is_f64());
    assert_eq!(results[5]["problem"]["field"], "/tasks/5/start/4");
    // The successful ones are stored like single plans.
    let id = results[2]["plan"]["id"].as_str().unwrap();
    let fetched = app.get(&format!("{}/{id}", plans_uri(REF))).await.ok();
    assert_eq!(fetched, results[2]["plan"]);
    assert_eq!(
        app.get(&plans_uri(REF)).await.ok()["plans"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
}

#[tokio::test]
async fn an_oversized_or_empty_batch_fails_as_a_whole() {
    let app = TestApp::new();
    let uri = format!("/v1/robots/{REF}/plan-batches");
    let tasks: Vec<Value> = (0..101).map(|_| plan_body()).collect();
    let problem = app
        .post_json(&uri, &json!({"tasks": tasks}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/tasks"));
    assert!(problem.detail.contains("100"), "{}", problem.detail);
    let problem = app
        .post_json(&uri, &json!({"tasks": []}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/tasks"));
    app.post_json(&uri, &json!({"task": []})).await.problem(422);
    app.post_json(&uri, &json!({"tasks": [1, 2]})).await.ok();
    app.post_json(
        "/v1/robots/nobody/plan-batches",
        &json!({"tasks": [plan_body()]}),
    )
    .await
    .problem(404);
}

#[tokio::test]
async fn listing_is_newest_first_with_a_limit() {
    let app = TestApp::new();
    let mut ids = Vec::new();
    for seed in 0..3 {
        let body = with(
            &plan_body(),
            json!({"dynamics": "known", "optimizer": {"population": 8, "iterations": 2, "seed": seed}}),
        );
        ids.push(app.post_json(&plans_uri(REF), &body).await.ok()["id"].clone());
    }
    let list = app.get(&plans_uri(REF)).await.ok();
    let listed: Vec<_> = list["plans"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["id"].clone())
        .collect();
    ids.reverse();
    assert_eq!(listed, ids);
    let one = app.get(&format!("{}?limit=1", plans_uri(REF))).await.ok();
    assert_eq!(one["plans"].as_array().unwrap().len(), 1);
    assert_eq!(one["plans"][0]["id"], ids[0]);
    for bad in ["limit=0", "limit=101", "limit=x", "limt=2"] {
        app.get(&format!("{}?{bad}", plans_uri(REF)))
            .await
            .problem(400);
    }
}

/// Resolves a `$ref` of the OpenAPI document.
fn deref<'a>(doc: &'a Value, schema: &'a Value) -> &'a Value {
    match schema.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let name = r.trim_start_matches("#/components/schemas/");
            &doc["components"]["schemas"][name]
        }
        None => schema,
    }
}

/// The required property names of a schema (following `$ref` and `allOf`).
pub(crate) fn required(doc: &Value, schema: &Value) -> Vec<String> {
    let schema = deref(doc, schema);
    let mut out: Vec<String> = schema["required"]
        .as_array()
        .map(|r| {
            r.iter()
                .filter_map(Value::as_str)
                .map(str::to_owned)
                .collect()
        })
        .unwrap_or_default();
    if let Some(parts) = schema["allOf"].as_array() {
        for part in parts {
            out.extend(required(doc, part));
        }
    }
    out
}

/// The property names of a schema (following `$ref`, `oneOf` with null, and `allOf`).
pub(crate) fn properties(doc: &Value, schema: &Value) -> Vec<String> {
    let schema = deref(doc, schema);
    let mut out: Vec<String> = schema["properties"]
        .as_object()
        .map(|p| p.keys().cloned().collect())
        .unwrap_or_default();
    for key in ["allOf", "oneOf"] {
        if let Some(parts) = schema[key].as_array() {
            for part in parts {
                out.extend(properties(doc, part));
            }
        }
    }
    out
}

fn property<'a>(doc: &'a Value, schema: &'a Value, name: &str) -> &'a Value {
    let schema = deref(doc, schema);
    let direct = &schema["properties"][name];
    if !direct.is_null() {
        return direct;
    }
    for key in ["allOf", "oneOf"] {
        if let Some(parts) = schema[key].as_array() {
            for part in parts {
                let found = property(doc, part, name);
                if !found.is_null() {
                    return found;
                }
            }
        }
    }
    &Value::Null
}

/// Every member of `value` (recursively, objects only, first array element) is in `schema`.
pub(crate) fn assert_documented(doc: &Value, schema: &Value, value: &Value, at: &str) {
    let Some(object) = value.as_object() else {
        return;
    };
    let known = properties(doc, schema);
    for (key, member) in object {
        assert!(
            known.contains(key),
            "{at}/{key} is not in the OpenAPI schema (documented: {known:?})"
        );
        let mut sub = property(doc, schema, key);
        // Arrays: check the first element against the item schema.
        let member = match member {
            Value::Array(items) => {
                let items_schema = deref(doc, sub);
                sub = items_schema
                    .get("items")
                    .or_else(|| {
                        items_schema["oneOf"]
                            .as_array()
                            .and_then(|o| o.iter().find_map(|s| s.get("items")))
                    })
                    .unwrap_or(&Value::Null);
                match items.first() {
                    Some(first) => first,
                    None => continue,
                }
            }
            other => other,
        };
        if member.is_object() && !sub.is_null() {
            assert_documented(doc, sub, member, &format!("{at}/{key}"));
        }
    }
}

#[tokio::test]
async fn the_plan_document_matches_its_openapi_schema() {
    let app = TestApp::new();
    // A richer family, so that the refinement report and the piecewise baselines are there.
    let body = with(
        &plan_body(),
        json!({"sample_period_s": 1.0, "polynomial_degree": 6, "control_period_s": 0.5}),
    );
    let plan = app.post_json(&plans_uri(REF), &body).await.ok();
    assert!(plan["solver"]["refinement"].is_object());
    // The seeded model carries its training data's coverage: the plan says where it went.
    // It is the paper's black-box RBF model, so by default the plan is kept inside.
    assert_eq!(plan["model_domain"]["policy"], "avoid");
    assert!(plan["model_domain"]["max_distance"].as_f64().unwrap() >= 0.0);
    assert!(plan["baselines"]["trapezoid"]["pieces"].is_array());
    let doc = serde_json::to_value(jouleplan::service::openapi()).unwrap();
    let schema = &doc["components"]["schemas"]["PlanDocument"];
    assert!(schema.is_object());
    assert_documented(&doc, schema, &plan, "");
    // And the other way round: every documented top-level member is there.
    // (`store_error` is only in a plan the store could not take, `branches` only in a plan
    // with a pose end.)
    for name in properties(&doc, schema) {
        assert!(
            plan.get(&name).is_some() || name == "store_error" || name == "branches",
            "{name} documented but not sent"
        );
    }
    let required = required(&doc, schema);
    for name in [
        "robot_id",
        "stored",
        "dynamics",
        "energy_j",
        "polynomials",
        "solver",
    ] {
        assert!(
            required.contains(&name.to_owned()),
            "{name} not required: {required:?}"
        );
    }
    for name in &required {
        assert!(plan.get(name).is_some(), "{name} required but not sent");
    }
}

#[tokio::test]
async fn plan_metrics_count_outcomes_and_time_the_planner() {
    let app = TestApp::new();
    app.post_json(&plans_uri(REF), &plan_body()).await.ok();
    app.post_json(
        &plans_uri(REF),
        &with(&plan_body(), json!({"duration_s": 0.2})),
    )
    .await
    .problem(422);
    let text = app.get("/metrics").await.text();
    assert!(
        text.contains(r#"jouleplan_plans_total{dynamics="model",outcome="ok"}"#),
        "{text}"
    );
    assert!(text.contains(r#"jouleplan_plans_total{dynamics="model",outcome="infeasible"}"#));
    assert!(text.contains("jouleplan_plan_seconds_bucket{"));
    assert!(text.contains(r#"jouleplan_plan_seconds_count{dynamics="model",outcome="ok"}"#));
}

/// A plan far beyond the request timeout is answered 503 and stops: with a single worker, the
/// next small plan is served at once instead of waiting for the abandoned one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abandoned_plan_stops_and_frees_its_worker() {
    let app = TestApp::with_config(AppConfig {
        plan_workers: 1,
        request_timeout: Duration::from_millis(700),
        ..AppConfig::default()
    });
    let heavy = with(
        &plan_body(),
        json!({"dynamics": "known", "optimizer": {"population": 2000, "iterations": 2000}}),
    );
    let problem = app.post_json(&plans_uri(REF), &heavy).await.problem(503);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:timeout");
    let started = Instant::now();
    let small = with(&plan_body(), json!({"dynamics": "known"}));
    app.post_json(&plans_uri(REF), &small).await.ok();
    assert!(started.elapsed() < Duration::from_millis(700));
}

/// Cheap requests are answered while every planning worker is busy.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_plan_does_not_stall_other_requests() {
    let app = std::sync::Arc::new(TestApp::with_config(AppConfig {
        plan_workers: 1,
        ..AppConfig::default()
    }));
    let slow = with(
        &plan_body(),
        json!({"dynamics": "known", "optimizer": {"population": 100, "iterations": 100}}),
    );
    let background = {
        let app = app.clone();
        tokio::spawn(async move { app.post_json(&plans_uri(REF), &slow).await })
    };
    tokio::time::sleep(Duration::from_millis(20)).await;
    let started = Instant::now();
    assert_eq!(app.get("/healthz").await.status, 200);
    assert_eq!(app.get(&format!("/v1/robots/{REF}")).await.status, 200);
    let quick = started.elapsed();
    let slow = background.await.unwrap();
    assert_eq!(slow.status, 200, "{}", slow.text());
    let solve = slow.json()["solver"]["solve_time_s"].as_f64().unwrap();
    assert!(
        quick.as_secs_f64() < solve,
        "cheap requests took {quick:?}, the plan {solve} s"
    );
}

/// A batch keeps at most `plan_workers` tasks in flight: a plan sent while a long batch runs
/// is answered long before the batch is done.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_long_batch_does_not_hold_back_a_single_plan() {
    let app = std::sync::Arc::new(TestApp::with_config(AppConfig {
        plan_workers: 1,
        ..AppConfig::default()
    }));
    let task = with(
        &plan_body(),
        json!({"dynamics": "known", "optimizer": {"population": 40, "iterations": 40}}),
    );
    let tasks: Vec<Value> = (0..8).map(|_| task.clone()).collect();
    let batch = {
        let app = app.clone();
        tokio::spawn(async move {
            let response = app
                .post_json(
                    &format!("/v1/robots/{REF}/plan-batches"),
                    &json!({"tasks": tasks}),
                )
                .await;
            (response, Instant::now())
        })
    };
    tokio::time::sleep(Duration::from_millis(30)).await;
    let single = with(&plan_body(), json!({"dynamics": "known"}));
    app.post_json(&plans_uri(REF), &single).await.ok();
    let single_done = Instant::now();
    let (response, batch_done) = batch.await.unwrap();
    assert_eq!(response.ok()["succeeded"], 8);
    assert!(
        single_done < batch_done,
        "the single plan waited for the batch"
    );
}

#[tokio::test]
async fn samples_stream_on_the_controller_clock() {
    let app = TestApp::new();
    let body = with(
        &plan_body(),
        json!({"duration_s": 3.0011, "control_period_s": 0.004, "dynamics": "known"}),
    );
    let plan = app.post_json(&plans_uri(REF), &body).await.ok();
    // Rounded up to whole ticks; the document's samples fall on them.
    assert_eq!(plan["duration_s"], 751.0 * 0.004);
    assert_eq!(plan["control_period_s"], 0.004);
    assert_eq!(plan["samples"].as_array().unwrap().len(), 752);
    let id = plan["id"].as_str().unwrap();
    let uri = format!("{}/{id}/samples", plans_uri(REF));
    let csv = app.get(&uri).await;
    assert_eq!(csv.status, 200);
    assert!(csv.header("content-type").unwrap().starts_with("text/csv"));
    let text = csv.text();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 753, "header and 752 ticks");
    assert!(lines[0].starts_with("t,q1,q2,q3,q4,q5,q6,qd1,"));
    assert!(lines[0].ends_with(",tau6,power"));
    for (k, line) in lines[1..].iter().enumerate() {
        let t: f64 = line.split(',').next().unwrap().parse().unwrap();
        assert_eq!(t, k as f64 * 0.004, "tick {k}");
    }
    let last: Vec<f64> = lines[752].split(',').map(|v| v.parse().unwrap()).collect();
    assert_eq!(last[0], 3.004);
    assert_eq!(
        last[1..7],
        [1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
        "exactly at the goal"
    );
    assert!(last[7..13].iter().all(|v| *v == 0.0), "at rest: {last:?}");
    // NDJSON, another period: ticks plus the end point.
    let nd = app
        .get(&format!("{uri}?control_period_s=0.5&format=ndjson"))
        .await;
    assert_eq!(nd.status, 200);
    let rows: Vec<Value> = nd
        .text()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 8);
    assert_eq!(rows[7]["t"], 3.004);
    assert_eq!(rows[7]["q"], json!([1.2, 1.0, 0.0, 0.6, 1.2, 1.5]));
    assert_eq!(rows[1]["t"], 0.5);
    assert_eq!(rows[0]["q"], json!([0.0, 0.2, -0.8, -0.5, 0.3, -1.0]));
    // Bad queries name the parameter.
    for (query, field) in [
        ("?control_period_s=0", "/control_period_s"),
        ("?control_period_s=nan", "/control_period_s"),
        ("?format=xml", "/format"),
    ] {
        let p = app.get(&format!("{uri}{query}")).await.problem(422);
        assert_eq!(p.field.as_deref(), Some(field), "{query}: {}", p.detail);
    }
    // A plan made without a control period needs one in the query.
    let other = app.post_json(&plans_uri(REF), &plan_body()).await.ok();
    let p = app
        .get(&format!(
            "{}/{}/samples",
            plans_uri(REF),
            other["id"].as_str().unwrap()
        ))
        .await
        .problem(422);
    assert_eq!(p.field.as_deref(), Some("/control_period_s"));
    // And bad periods on a plan request name the field too.
    rejected(
        &app,
        &with(&plan_body(), json!({"control_period_s": -1.0})),
        "/control_period_s",
    )
    .await;
}

/// The pose of the README's `jouleplan ik` example (several branches inside the limits).
fn taught_pose() -> Value {
    json!({
        "position_m": [1.1216597699603295, 0.34383670384982384, -0.12367348191449258],
        "quaternion_wxyz": [0.2948245778083011, -0.7350046891526943, 0.5864058051295369, -0.1702198782577632]
    })
}

#[tokio::test]
async fn a_pose_goal_is_planned_on_every_branch_and_the_least_energy_one_chosen() {
    let app = TestApp::new();
    let body = with(
        &plan_body(),
        json!({"goal": taught_pose(), "dynamics": "known"}),
    );
    let plan = app.post_json(&plans_uri(REF), &body).await.ok();
    let branches = &plan["branches"];
    let compared = branches["compared"].as_array().unwrap();
    assert!(compared.len() >= 2, "{branches}");
    assert_eq!(branches["goal_solutions"], json!(compared.len()));
    let chosen = branches["chosen"].as_u64().unwrap() as usize;
    assert_eq!(compared[chosen]["feasible"], true);
    assert_eq!(compared[chosen]["energy_j"], plan["energy_j"]);
    let least = compared
        .iter()
        .filter(|b| b["feasible"] == true)
        .map(|b| b["energy_j"].as_f64().unwrap())
        .fold(f64::INFINITY, f64::min);
    assert_eq!(plan["energy_j"].as_f64().unwrap(), least);
    // The document's ends are the start asked for and the chosen branch's joint vector.
    assert_eq!(plan["start"], body["start"]);
    assert_eq!(plan["goal"], compared[chosen]["goal"]);
    for b in compared {
        assert_eq!(b["start"], body["start"]);
        assert_eq!(b["goal"].as_array().unwrap().len(), 6);
    }
    // Its branch report is documented.
    let doc = serde_json::to_value(jouleplan::service::openapi()).unwrap();
    assert_documented(
        &doc,
        &doc["components"]["schemas"]["PlanDocument"],
        &plan,
        "",
    );
    // The stored document is the one returned, branches included.
    let id = plan["id"].as_str().unwrap();
    let fetched = app.get(&format!("{}/{id}", plans_uri(REF))).await.ok();
    assert_eq!(fetched, plan);
    // A plan of joint vectors has no branches.
    let joints = app
        .post_json(
            &plans_uri(REF),
            &with(&plan_body(), json!({"dynamics": "known"})),
        )
        .await
        .ok();
    assert!(joints.get("branches").is_none());
}

#[tokio::test]
async fn an_unreachable_pose_is_422_unreachable_naming_the_field() {
    let app = TestApp::new();
    let far = json!({"position_m": [4.0, 0.0, 0.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]});
    let body = with(&plan_body(), json!({"goal": far, "dynamics": "known"}));
    let p = app.post_json(&plans_uri(REF), &body).await.problem(422);
    assert_eq!(p.problem_type, "urn:jouleplan:problem:unreachable");
    assert_eq!(p.field.as_deref(), Some("/goal"));
    assert!(p.distance_m.unwrap() > 1.0, "{}", p.detail);
    assert_eq!(p.closest_q.as_ref().map(Vec::len), Some(6));
    // The start too, and in a batch under the task's pointer.
    let body = with(&plan_body(), json!({"start": far, "dynamics": "known"}));
    let p = app.post_json(&plans_uri(REF), &body).await.problem(422);
    assert_eq!(p.field.as_deref(), Some("/start"));
    let batch = app
        .post_json(
            &format!("/v1/robots/{REF}/plan-batches"),
            &json!({"tasks": [plan_body(), body]}),
        )
        .await
        .ok();
    assert_eq!(batch["results"][1]["status"], 422);
    assert_eq!(batch["results"][1]["problem"]["field"], "/tasks/1/start");
}

#[tokio::test]
async fn a_malformed_pose_is_422_naming_the_field() {
    let app = TestApp::new();
    let cases = [
        (
            json!({"position_m": [0.9, 0.3], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}),
            "/goal/position_m",
        ),
        (json!({"position_m": [0.9, 0.3, 0.4]}), "/goal"),
        (
            json!({"position_m": [0.9, 0.3, 0.4], "quaternion_wxyz": [2.0, 0.0, 0.0, 0.0]}),
            "/goal/quaternion_wxyz",
        ),
        (
            json!({"position_m": [0.9, 0.3, 0.4], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0], "frame": "tool"}),
            "/goal",
        ),
        (json!("home"), "/goal"),
    ];
    for (goal, field) in cases {
        let body = with(&plan_body(), json!({"goal": goal, "dynamics": "known"}));
        let p = app.post_json(&plans_uri(REF), &body).await.problem(422);
        let got = p.field.as_deref().unwrap_or_default();
        assert!(got.starts_with(field), "{goal}: {got} ({})", p.detail);
    }
}
