//! `POST .../simulate`: the dataset of the CLI's `simulate`, as JSON or CSV, and its errors.

use jouleplan::dataset::{self, SimulationConfig};
use jouleplan::robot::Robot;
use serde_json::json;

use crate::helpers::{FIXTURE, REF, TestApp, small_robot};

fn uri(robot: &str) -> String {
    format!("/v1/robots/{robot}/simulate")
}

fn reference(samples: usize, seed: u64, noise_tau: f64) -> dataset::Dataset {
    let robot = Robot::from_json(FIXTURE).unwrap();
    let config = SimulationConfig {
        samples,
        seed,
        noise_tau,
        ..SimulationConfig::default()
    };
    dataset::simulate_robot(&robot, &config).unwrap()
}

#[tokio::test]
async fn json_by_default_and_the_same_as_the_cli() {
    let app = TestApp::new();
    let answer = app
        .post_json(
            &uri(REF),
            &json!({"samples": 50, "seed": 3, "noise_tau": 0.1}),
        )
        .await;
    assert_eq!(answer.status, 200, "{}", answer.text());
    assert_eq!(answer.header("content-type"), Some("application/json"));
    assert_eq!(answer.text(), dataset::to_json(&reference(50, 3, 0.1)));
    let parsed = dataset::parse_json(&answer.text(), Some(6)).unwrap();
    assert_eq!(parsed.len(), 50);
    assert!((parsed.t()[1] - 0.25).abs() < 1e-12);
}

/// `safety` is the simulation's: 1 gives the CLI's `--safety 1` dataset, not the default's.
#[tokio::test]
async fn safety_is_the_simulations() {
    let app = TestApp::new();
    let answer = app
        .post_json(&uri(REF), &json!({"samples": 30, "seed": 4, "safety": 1.0}))
        .await;
    assert_eq!(answer.status, 200, "{}", answer.text());
    let robot = Robot::from_json(FIXTURE).unwrap();
    let config = |safety| SimulationConfig {
        samples: 30,
        seed: 4,
        safety,
        ..SimulationConfig::default()
    };
    let full = dataset::simulate_robot(&robot, &config(1.0)).unwrap();
    assert_eq!(answer.text(), dataset::to_json(&full));
    let default = dataset::simulate_robot(&robot, &config(0.9)).unwrap();
    assert_ne!(answer.text(), dataset::to_json(&default));
}

#[tokio::test]
async fn csv_on_request() {
    let app = TestApp::new();
    let answer = app
        .post_json(
            &uri(REF),
            &json!({"samples": 40, "period_s": 0.1, "format": "csv"}),
        )
        .await;
    assert_eq!(answer.status, 200, "{}", answer.text());
    assert_eq!(
        answer.header("content-type"),
        Some("text/csv; charset=utf-8")
    );
    let text = answer.text();
    assert!(
        text.starts_with("t,q1,q2,q3,q4,q5,q6,qd1,"),
        "{}",
        &text[..60]
    );
    let parsed = dataset::parse_csv(&text, Some(6)).unwrap();
    assert_eq!(parsed.len(), 40);
    assert!((parsed.t()[1] - 0.1).abs() < 1e-12);
    // An empty body takes every default (2000 samples).
    let defaults = app.post_raw(&uri(REF), "{}").await;
    assert_eq!(defaults.status, 200);
    assert_eq!(
        dataset::parse_json(&defaults.text(), Some(6))
            .unwrap()
            .len(),
        2000
    );
}

#[tokio::test]
async fn invalid_settings_are_422_naming_the_field() {
    let app = TestApp::new();
    for (body, field) in [
        (json!({"period_s": 0.0}), "/period_s"),
        (json!({"period_s": -1.0}), "/period_s"),
        (json!({"samples": 5}), "/samples"),
        (json!({"samples": 20_001}), "/samples"),
        (json!({"noise_tau": -0.1}), "/noise_tau"),
        (json!({"harmonics": 0}), "/harmonics"),
        // Found by schemathesis: the default cycle count overflowed (a 500).
        (
            json!({"harmonics": 18_446_744_073_709_551_614_u64}),
            "/harmonics",
        ),
        (json!({"safety": 0.0}), "/safety"),
        (json!({"safety": 1.5}), "/safety"),
        (json!({"format": "xml"}), "/format"),
        (json!({"samples": "many"}), "/samples"),
    ] {
        let problem = app.post_json(&uri(REF), &body).await.problem(422);
        assert_eq!(
            problem.field.as_deref(),
            Some(field),
            "{body}: {}",
            problem.detail
        );
    }
    let problem = app
        .post_json(&uri(REF), &json!({"noise": 1}))
        .await
        .problem(422);
    assert!(
        problem.detail.contains("unknown field"),
        "{}",
        problem.detail
    );
}

#[tokio::test]
async fn a_robot_without_known_dynamics_cannot_be_simulated() {
    let app = TestApp::new();
    app.post_json(&uri("nobody"), &json!({})).await.problem(404);
    app.post_json(
        "/v1/robots",
        &json!({"id": "arm", "robot": small_robot("Arm")}),
    )
    .await;
    let problem = app
        .post_json(&uri("arm"), &json!({"samples": 20}))
        .await
        .problem(422);
    assert_eq!(
        problem.problem_type,
        "urn:jouleplan:problem:no-known-dynamics"
    );
}
