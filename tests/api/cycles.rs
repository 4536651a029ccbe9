//! The cycle endpoints: plan, store, read, list, stream samples, plot, delete, and the errors.

use serde_json::{Value, json};

use crate::helpers::{REF, TestApp, fast, with};

const CYCLE: &str = include_str!("../../fixtures/cycles/pick-and-place.json");

fn cycles_uri(robot: &str) -> String {
    format!("/v1/robots/{robot}/cycles")
}

/// The shipped pick-and-place cycle with a small budget and known dynamics.
fn body() -> Value {
    let cycle: Value = serde_json::from_str(CYCLE).unwrap();
    with(
        &cycle,
        json!({"optimizer": with(&fast(), json!({"refine_iterations": 4})), "dynamics": "known"}),
    )
}

#[tokio::test]
async fn a_cycle_is_planned_stored_listed_streamed_and_deleted() {
    let app = TestApp::new();
    let cycle = app.post_json(&cycles_uri(REF), &body()).await.ok();
    let id = cycle["id"].as_str().unwrap().to_owned();
    assert!(id.starts_with("cycle_"));
    assert_eq!(cycle["dynamics"], "known");
    assert_eq!(cycle["cycle_time_s"], 11.0);
    let segments = cycle["segments"].as_array().unwrap();
    assert_eq!(segments.len(), 5);
    let total: f64 = segments
        .iter()
        .map(|s| s["duration_s"].as_f64().unwrap() + s["dwell_before_s"].as_f64().unwrap())
        .sum();
    assert!((total + 0.0 - 11.0).abs() < 1e-9, "{total}");
    assert_eq!(segments[2]["payload"]["mass_kg"], 2.0);
    assert!(segments[0].get("payload").is_none());
    assert!(
        cycle["baselines"]["stop_optimal_split"]["energy_j"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    assert!(cycle["saving_percent"]["vs_stop_optimal_split"].is_number());
    assert!(cycle["solver"]["fly_by"]["accepted"].is_boolean());
    // The answer is typed in the OpenAPI document (the core's cycle document and the service's
    // members): every member sent is documented, every required member is sent.
    let doc = serde_json::to_value(jouleplan::service::openapi()).unwrap();
    let schema = &doc["components"]["schemas"]["CycleDocument"];
    crate::plans::assert_documented(&doc, schema, &cycle, "");
    let required = crate::plans::required(&doc, schema);
    for name in [
        "robot_id",
        "stored",
        "dynamics",
        "cycle_time_s",
        "energy_j",
        "segments",
    ] {
        assert!(
            required.contains(&name.to_owned()),
            "{name} not required: {required:?}"
        );
    }
    for name in &required {
        assert!(cycle.get(name).is_some(), "{name} required but not sent");
    }
    for name in crate::plans::properties(&doc, schema) {
        assert!(
            cycle.get(&name).is_some()
                || [
                    "store_error",
                    "branches",
                    "samples",
                    "control_period_s",
                    // Only from a model with a domain (this cycle used known dynamics).
                    "model_domain",
                ]
                .contains(&name.as_str()),
            "{name} documented but not sent"
        );
    }
    for op in ["post", "get"] {
        let path = if op == "post" {
            "/v1/robots/{id}/cycles"
        } else {
            "/v1/robots/{id}/cycles/{cycle_id}"
        };
        assert_eq!(
            doc["paths"][path][op]["responses"]["200"]["content"]["application/json"]["schema"]["$ref"],
            "#/components/schemas/CycleDocument"
        );
    }

    let read = app.get(&format!("{}/{id}", cycles_uri(REF))).await.ok();
    assert_eq!(read, cycle);
    let list = app.get(&cycles_uri(REF)).await.ok();
    assert_eq!(list["cycles"][0]["id"], id.as_str());
    assert_eq!(list["cycles"][0]["waypoints"], 6);

    let csv = app
        .get(&format!(
            "{}/{id}/samples?control_period_s=0.5",
            cycles_uri(REF)
        ))
        .await;
    assert_eq!(csv.status, 200);
    let text = csv.text();
    let lines: Vec<&str> = text.lines().collect();
    // Header, then ticks 0, 0.5, ..., 11.
    assert_eq!(lines.len(), 1 + 23);
    assert!(lines[0].starts_with("t,q1,"));
    assert!(lines[23].starts_with("11,"));
    // The cycle ends exactly at its last waypoint, at rest.
    let last: Vec<f64> = lines[23].split(',').map(|v| v.parse().unwrap()).collect();
    let end: Vec<f64> = serde_json::from_value(cycle["waypoints"][5]["q"].clone()).unwrap();
    assert_eq!(last[1..7], end[..]);
    assert!(last[7..13].iter().all(|v| *v == 0.0), "at rest: {last:?}");

    let svg = app.get(&format!("{}/{id}/plot.svg", cycles_uri(REF))).await;
    assert_eq!(svg.status, 200);
    assert_eq!(svg.header("content-type"), Some("image/svg+xml"));
    let text = svg.text();
    assert!(text.starts_with("<svg"), "{}", &text[..80.min(text.len())]);
    for needle in [
        "Work cycle: 5 segments, 2 fly-by points, 11.000 s",
        "Joint positions",
        "Joint accelerations",
        "time t (s)",
    ] {
        assert!(text.contains(needle), "missing {needle:?}");
    }
    app.get(&format!("{}/cycle_nothing/plot.svg", cycles_uri(REF)))
        .await
        .problem(404);

    assert_eq!(
        app.delete(&format!("{}/{id}", cycles_uri(REF)))
            .await
            .status,
        204
    );
    app.get(&format!("{}/{id}", cycles_uri(REF)))
        .await
        .problem(404);
}

/// A cycle from the seeded model (the paper's black-box RBF networks) is kept inside the
/// model's data by default and says so; `allow` lets it leave; known dynamics have no domain.
#[tokio::test]
async fn a_cycle_from_a_model_reports_its_domain_policy() {
    let app = TestApp::new();
    let uri = cycles_uri(REF);
    let model = with(&body(), json!({"dynamics": "model"}));
    let cycle = app.post_json(&uri, &model).await.ok();
    assert_eq!(cycle["model_domain"]["policy"], "avoid");
    assert!(cycle["model_domain"]["max_distance"].as_f64().unwrap() >= 0.0);
    let allowed = with(&model, json!({"outside_model_domain": "allow"}));
    let cycle = app.post_json(&uri, &allowed).await.ok();
    assert_eq!(cycle["model_domain"]["policy"], "allow");
    assert_eq!(cycle["model_domain"]["within_ranges"], false);
    let known = app.post_json(&uri, &body()).await.ok();
    assert!(known.get("model_domain").is_none());
    let bad = with(&model, json!({"outside_model_domain": "never"}));
    let p = app.post_json(&uri, &bad).await.problem(422);
    assert_eq!(p.field.as_deref(), Some("/outside_model_domain"));
}

#[tokio::test]
async fn bad_cycles_get_422_naming_the_field() {
    let app = TestApp::new();
    let uri = cycles_uri(REF);
    let mut first_flies = body();
    first_flies["waypoints"][0]["stop"] = json!(false);
    let p = app.post_json(&uri, &first_flies).await.problem(422);
    assert_eq!(p.field.as_deref(), Some("/waypoints/0/stop"));

    let mut unknown_payload = body();
    unknown_payload["segments"][2]["payload"] = json!("box");
    let p = app.post_json(&uri, &unknown_payload).await.problem(422);
    assert_eq!(p.field.as_deref(), Some("/segments/2/payload"));

    let mut bad_mass = body();
    bad_mass["payloads"]["tray"]["mass_kg"] = json!(-1.0);
    let p = app.post_json(&uri, &bad_mass).await.problem(422);
    assert_eq!(p.field.as_deref(), Some("/payloads/tray/mass_kg"));

    let mut too_short = body();
    too_short["cycle_time_s"] = json!(2.0);
    let p = app.post_json(&uri, &too_short).await.problem(422);
    assert_eq!(p.field.as_deref(), Some("/cycle_time_s"));
    assert!(p.shortest_duration_s.unwrap() > 2.0, "{}", p.detail);

    let unknown_member = with(&body(), json!({"takt": 3}));
    let p = app.post_json(&uri, &unknown_member).await.problem(422);
    assert!(p.detail.contains("takt"), "{}", p.detail);

    let mut nan = body();
    nan["waypoints"][1]["q"][0] = json!("NaN");
    app.post_json(&uri, &nan).await.problem(422);

    // More output samples than a document holds (planner::MAX_SAMPLES): 11 s every 1 ms,
    // whether the samples come from sample_period_s or, without it, control_period_s.
    for member in ["sample_period_s", "control_period_s"] {
        let mut too_many = body();
        too_many[member] = json!(0.001);
        let p = app.post_json(&uri, &too_many).await.problem(422);
        assert_eq!(
            p.field.as_deref(),
            Some(format!("/{member}").as_str()),
            "{}",
            p.detail
        );
        let bound = jouleplan::planner::MAX_SAMPLES.to_string();
        assert!(p.detail.contains(&bound), "{}", p.detail);
    }

    app.post_json(&cycles_uri("no-such-robot"), &body())
        .await
        .problem(404);
}

#[tokio::test]
async fn pose_waypoints_get_a_branch_each_and_bad_ones_422() {
    let app = TestApp::new();
    let uri = cycles_uri(REF);
    // The pick waypoint as the pose of its configuration.
    let fk = app
        .post_json(
            &format!("/v1/robots/{REF}/fk"),
            &json!({"q": [[0.9, 0.9, -0.1, 0.2, 0.8, 0.6]]}),
        )
        .await
        .ok();
    let pose = fk["poses"][0].clone();
    let mut posed = body();
    posed["waypoints"][2] = json!({"pose": pose, "dwell_s": 0.3});
    let cycle = app.post_json(&uri, &posed).await.ok();
    let report = &cycle["branches"]["waypoints"][0];
    assert_eq!(report["waypoint"], 2);
    let candidates = report["candidates"].as_array().unwrap();
    assert!(!candidates.is_empty());
    let chosen = &candidates[report["chosen"].as_u64().unwrap() as usize];
    assert_eq!(cycle["waypoints"][2]["q"], chosen["q"]);
    assert_eq!(chosen["estimate_j"], cycle["branches"]["estimate_j"]);
    let read = app
        .get(&format!("{uri}/{}", cycle["id"].as_str().unwrap()))
        .await
        .ok();
    assert_eq!(read, cycle);

    let mut both = body();
    both["waypoints"][2]["pose"] = pose.clone();
    let p = app.post_json(&uri, &both).await.problem(422);
    assert_eq!(p.field.as_deref(), Some("/waypoints/2/pose"));

    let mut far = body();
    far["waypoints"][2] =
        json!({"pose": {"position_m": [4.0, 0.0, 0.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}});
    let p = app.post_json(&uri, &far).await.problem(422);
    assert_eq!(p.problem_type, "urn:jouleplan:problem:unreachable");
    assert_eq!(p.field.as_deref(), Some("/waypoints/2/pose"));
    assert!(p.distance_m.unwrap() > 1.0);

    let mut malformed = body();
    malformed["waypoints"][2] = json!({"pose": {"position_m": [0.9, 0.3]}});
    let p = app.post_json(&uri, &malformed).await.problem(422);
    assert!(
        p.field
            .as_deref()
            .unwrap_or_default()
            .starts_with("/waypoints/2/pose"),
        "{:?} {}",
        p.field,
        p.detail
    );
}
