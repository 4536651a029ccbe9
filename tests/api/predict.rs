//! `POST .../predict`: torques from the model or the known dynamics, and its errors.

use jouleplan::dynamics::{InverseDynamics, Payload, RigidBodyModel, WithPayload};
use jouleplan::identify::model::ModelDocument;
use jouleplan::robot::Robot;
use serde_json::{Value, json};

use crate::helpers::{FIXTURE, MODEL_FIXTURE, REF, TestApp, small_robot};

fn uri(robot: &str) -> String {
    format!("/v1/robots/{robot}/predict")
}

fn states() -> Vec<Value> {
    (0..5)
        .map(|i| {
            let x = f64::from(i) * 0.1;
            json!({"q": [x, 0.2, -0.8, -0.5, 0.3 + x, -1.0],
                   "qd": [0.1, -0.2, 0.3, x, 0.0, 0.5],
                   "qdd": [1.0, 0.0, -1.0, 0.5, x, 0.0]})
        })
        .collect()
}

fn expected(model: &dyn InverseDynamics, states: &[Value]) -> Value {
    let v = |s: &Value, k: &str| -> Vec<f64> {
        s[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let rows: Vec<Vec<f64>> = states
        .iter()
        .map(|s| {
            let mut tau = vec![0.0; 6];
            model.inverse_dynamics(&v(s, "q"), &v(s, "qd"), &v(s, "qdd"), &mut tau);
            tau
        })
        .collect();
    json!(rows)
}

#[tokio::test]
async fn predicts_with_the_active_model_exactly_as_the_document_does() {
    let app = TestApp::new();
    let states = states();
    let answer = app
        .post_json(&uri(REF), &json!({"states": states}))
        .await
        .ok();
    assert_eq!(answer["robot_id"], REF);
    assert_eq!(answer["dynamics"], "model");
    assert_eq!(answer["model_version"], 1);
    let model = ModelDocument::from_json(MODEL_FIXTURE).unwrap();
    assert_eq!(answer["tau"], expected(&model, &states));
    // Naming the version gives the same.
    let named = app
        .post_json(&uri(REF), &json!({"model_version": 1, "states": states}))
        .await
        .ok();
    assert_eq!(named["tau"], answer["tau"]);
}

#[tokio::test]
async fn predicts_with_the_known_dynamics() {
    let app = TestApp::new();
    let states = states();
    let answer = app
        .post_json(&uri(REF), &json!({"dynamics": "known", "states": states}))
        .await
        .ok();
    assert_eq!(answer["dynamics"], "known");
    assert_eq!(answer["model_version"], Value::Null);
    let truth = RigidBodyModel::new(&Robot::from_json(FIXTURE).unwrap()).unwrap();
    assert_eq!(answer["tau"], expected(&truth, &states));
    // No states, no torques.
    let empty = app
        .post_json(&uri(REF), &json!({"dynamics": "known", "states": []}))
        .await
        .ok();
    assert_eq!(empty["tau"], json!([]));
}

#[tokio::test]
async fn a_payload_adds_its_own_torque_to_the_model() {
    let app = TestApp::new();
    let states = states();
    let tray = json!({"mass_kg": 2.0, "com_m": [0.0, 0.0, 0.08],
                      "inertia_kg_m2": [0.004, 0.004, 0.002, 0.0, 0.0, 0.0]});
    let answer = app
        .post_json(&uri(REF), &json!({"states": states, "payload": tray}))
        .await
        .ok();
    let model = ModelDocument::from_json(MODEL_FIXTURE).unwrap();
    let robot = Robot::from_json(FIXTURE).unwrap();
    let payload: Payload = serde_json::from_value(tray).unwrap();
    let carrying = WithPayload::new(&model, &robot, &payload);
    assert_eq!(answer["tau"], expected(&carrying, &states));
    assert_ne!(answer["tau"], expected(&model, &states));
    // A bad payload is 422 naming its field.
    let bad = json!({"states": states, "payload": {"mass_kg": -2.0}});
    let p = app.post_json(&uri(REF), &bad).await.problem(422);
    assert_eq!(p.field.as_deref(), Some("/payload/mass_kg"));
}

#[tokio::test]
async fn a_bad_state_is_422_naming_it() {
    let app = TestApp::new();
    let mut bad = states();
    bad[3]["qd"] = json!([0.0, 0.0]);
    let problem = app
        .post_json(&uri(REF), &json!({"states": bad}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/states/3/qd"));
    assert!(problem.detail.contains("6 joints"), "{}", problem.detail);

    // An overflowing number (a NaN or infinity written as a huge literal).
    let text = json!({"states": states()}).to_string().replacen(
        "\"qd\":[0.1,-0.2,0.3,0.30000000000000004",
        "\"qd\":[0.1,1e999,0.3,0.30000000000000004",
        1,
    );
    assert!(text.contains("1e999"), "{text}");
    let problem = app.post_raw(&uri(REF), &text).await.problem(422);
    assert_eq!(problem.field.as_deref(), Some("/states/3/qd/1"));

    // A missing member, an unknown one.
    let mut missing = states();
    missing[1].as_object_mut().unwrap().remove("qdd");
    let problem = app
        .post_json(&uri(REF), &json!({"states": missing}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/states/1/qdd"));
    app.post_json(&uri(REF), &json!({"states": [], "tau": []}))
        .await
        .problem(422);
}

#[tokio::test]
async fn too_many_states_are_422() {
    let app = TestApp::new();
    let zero = [0.0f64; 6];
    let one = json!({"q": zero, "qd": zero, "qdd": zero});
    let many: Vec<Value> = (0..10_001).map(|_| one.clone()).collect();
    let problem = app
        .post_json(&uri(REF), &json!({"states": many}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/states"));
    assert!(problem.detail.contains("10000"), "{}", problem.detail);
}

#[tokio::test]
async fn unknown_robot_missing_model_and_missing_dynamics() {
    let app = TestApp::new();
    app.post_json(&uri("nobody"), &json!({"states": []}))
        .await
        .problem(404);
    let problem = app
        .post_json(&uri(REF), &json!({"model_version": 4, "states": []}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/model_version"));
    app.post_json(
        "/v1/robots",
        &json!({"id": "arm", "robot": small_robot("Arm")}),
    )
    .await;
    let state = json!({"q": [0.0, 0.0], "qd": [0.0, 0.0], "qdd": [0.0, 0.0]});
    let problem = app
        .post_json(&uri("arm"), &json!({"states": [state]}))
        .await
        .problem(409);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:no-model");
    let problem = app
        .post_json(
            &uri("arm"),
            &json!({"dynamics": "known", "states": [state]}),
        )
        .await
        .problem(422);
    assert_eq!(
        problem.problem_type,
        "urn:jouleplan:problem:no-known-dynamics"
    );
}
