//! `POST .../fk` and `POST .../ik`: tool poses and inverse-kinematics branches, and their errors.

use jouleplan::kinematics::{Pose, fk};
use jouleplan::robot::Robot;
use serde_json::{Value, json};

use crate::helpers::{FIXTURE, REF, TestApp, robot_spec, small_robot};

fn uri(robot: &str, what: &str) -> String {
    format!("/v1/robots/{robot}/{what}")
}

fn reference() -> Robot {
    Robot::from_json(FIXTURE).unwrap()
}

const Q: [f64; 6] = [0.4, 0.6, -0.5, 0.3, 0.8, -1.2];

fn pose_json(q: &[f64]) -> Value {
    serde_json::to_value(fk(&reference(), q).unwrap()).unwrap()
}

#[tokio::test]
async fn fk_answers_the_core_poses_in_order() {
    let app = TestApp::new();
    let qs = vec![
        vec![0.0; 6],
        Q.to_vec(),
        vec![1.0, 0.2, -1.0, -1.5, 1.5, 3.0],
    ];
    let answer = app.post_json(&uri(REF, "fk"), &json!({"q": qs})).await.ok();
    assert_eq!(answer["robot_id"], REF);
    let poses = answer["poses"].as_array().unwrap();
    assert_eq!(poses.len(), 3);
    for (q, pose) in qs.iter().zip(poses) {
        assert_eq!(pose, &pose_json(q));
    }
    // The zero configuration: the flange below the base, turned half a turn about x.
    let p: Pose = serde_json::from_value(poses[0].clone()).unwrap();
    assert!((p.position()[0] - 0.9294).abs() < 1e-12 && (p.position()[2] + 0.5594).abs() < 1e-12);
    let empty = app.post_json(&uri(REF, "fk"), &json!({"q": []})).await.ok();
    assert_eq!(empty["poses"], json!([]));
}

#[tokio::test]
async fn fk_uses_the_robot_tool() {
    let app = TestApp::new();
    let mut spec = robot_spec();
    spec["name"] = json!("Tooled");
    spec["tool"] = json!({"position_m": [0.0, 0.0, 0.1], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]});
    app.post_json("/v1/robots", &json!({"id": "tooled", "robot": spec}))
        .await;
    let stored = app.get("/v1/robots/tooled").await.ok();
    assert_eq!(
        stored["robot"]["tool"],
        json!({"position_m": [0.0, 0.0, 0.1], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}),
        "{stored}"
    );
    let answer = app
        .post_json(
            &uri("tooled", "fk"),
            &json!({"q": [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]}),
        )
        .await
        .ok();
    let p: Pose = serde_json::from_value(answer["poses"][0].clone()).unwrap();
    // The flange's z axis points down at zero: the TCP is 0.1 m lower.
    assert!((p.position()[2] - (-0.5594 - 0.1)).abs() < 1e-12, "{p:?}");
}

#[tokio::test]
async fn fk_rejects_bad_joint_vectors_naming_them() {
    let app = TestApp::new();
    let problem = app
        .post_json(&uri(REF, "fk"), &json!({"q": [Q, [0.0, 0.0]]}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/q/1"));
    assert!(problem.detail.contains("6 joints"), "{}", problem.detail);
    let text = json!({"q": [Q]}).to_string().replacen("0.3,", "1e999,", 1);
    let problem = app.post_raw(&uri(REF, "fk"), &text).await.problem(422);
    assert_eq!(problem.field.as_deref(), Some("/q/0/3"));
    let many: Vec<[f64; 6]> = (0..10_001).map(|_| [0.0; 6]).collect();
    let problem = app
        .post_json(&uri(REF, "fk"), &json!({"q": many}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/q"));
    app.post_json(&uri("nobody", "fk"), &json!({"q": []}))
        .await
        .problem(404);
}

#[tokio::test]
async fn ik_answers_every_branch_with_the_source_among_them() {
    let app = TestApp::new();
    let pose = pose_json(&Q);
    let answer = app
        .post_json(&uri(REF, "ik"), &json!({"pose": pose}))
        .await
        .ok();
    assert_eq!(answer["robot_id"], REF);
    let solutions = answer["solutions"].as_array().unwrap();
    assert!(!solutions.is_empty());
    let target: Pose = serde_json::from_value(pose.clone()).unwrap();
    let mut has_source = false;
    for s in solutions {
        let q: Vec<f64> = serde_json::from_value(s["q"].clone()).unwrap();
        assert!(s["position_error_m"].as_f64().unwrap() <= 1e-9);
        assert!(s["orientation_error_rad"].as_f64().unwrap() <= 1e-9);
        let at = fk(&reference(), &q).unwrap();
        assert!(at.position_error(&target) <= 1e-9 && at.orientation_error(&target) <= 1e-9);
        has_source |= q.iter().zip(&Q).all(|(a, b)| (a - b).abs() < 1e-7);
    }
    assert!(has_source, "{answer}");
    // With a seed, the solution nearest it comes first; the answer is deterministic.
    let seeded = app
        .post_json(&uri(REF, "ik"), &json!({"pose": pose, "seed": Q}))
        .await
        .ok();
    let first: Vec<f64> = serde_json::from_value(seeded["solutions"][0]["q"].clone()).unwrap();
    assert!(first.iter().zip(&Q).all(|(a, b)| (a - b).abs() < 1e-9));
    assert_eq!(
        seeded["solutions"].as_array().unwrap().len(),
        solutions.len()
    );
    let again = app
        .post_json(&uri(REF, "ik"), &json!({"pose": pose}))
        .await
        .ok();
    assert_eq!(again, answer);
}

#[tokio::test]
async fn an_unreachable_pose_is_422_naming_the_distance() {
    let app = TestApp::new();
    let far = json!({"position_m": [4.0, 0.0, 0.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]});
    let response = app.post_json(&uri(REF, "ik"), &json!({"pose": far})).await;
    let problem = response.problem(422);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:unreachable");
    assert_eq!(problem.field.as_deref(), Some("/pose"));
    let distance = problem.distance_m.unwrap();
    assert!(distance > 2.0 && distance < 4.0, "{distance}");
    assert!(problem.detail.contains("unreachable"), "{}", problem.detail);
    assert_eq!(problem.closest_q.as_ref().map(Vec::len), Some(6));
    let raw: Value = serde_json::from_slice(&response.body).unwrap();
    assert_eq!(raw["distance_m"], json!(distance));
    assert!(raw["angle_rad"].is_f64());
}

#[tokio::test]
async fn ik_rejects_bad_input_naming_the_field() {
    let app = TestApp::new();
    let pose = |q: Value| json!({"position_m": [0.9, 0.0, -0.5], "quaternion_wxyz": q});
    let problem = app
        .post_json(
            &uri(REF, "ik"),
            &json!({"pose": pose(json!([1.0, 1.0, 0.0, 0.0]))}),
        )
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/pose/quaternion_wxyz"));
    assert!(
        problem.detail.contains("unit quaternion"),
        "{}",
        problem.detail
    );
    let problem = app
        .post_json(
            &uri(REF, "ik"),
            &json!({"pose": pose(json!([1.0, 0.0, 0.0]))}),
        )
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/pose/quaternion_wxyz"));
    let problem = app
        .post_json(
            &uri(REF, "ik"),
            &json!({"pose": pose(json!([1.0, 0.0, 0.0, 0.0])), "seed": [0.0, 1.0]}),
        )
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/seed"));
    let text = json!({"pose": pose(json!([1.0, 0.0, 0.0, 0.0]))})
        .to_string()
        .replacen("0.9", "1e999", 1);
    let problem = app.post_raw(&uri(REF, "ik"), &text).await.problem(422);
    assert_eq!(problem.field.as_deref(), Some("/pose/position_m/0"));
    app.post_json(
        &uri(REF, "ik"),
        &json!({"pose": pose(json!([1.0, 0.0, 0.0, 0.0])), "tool": {}}),
    )
    .await
    .problem(422);
    // Inverse kinematics needs 6 joints.
    app.post_json(
        "/v1/robots",
        &json!({"id": "arm", "robot": small_robot("Arm")}),
    )
    .await;
    let problem = app
        .post_json(
            &uri("arm", "ik"),
            &json!({"pose": pose(json!([1.0, 0.0, 0.0, 0.0]))}),
        )
        .await
        .problem(422);
    assert_eq!(
        problem.problem_type,
        "urn:jouleplan:problem:unsupported-robot"
    );
    // A robot whose tool is not a unit quaternion is refused when registered.
    let mut spec = robot_spec();
    spec["name"] = json!("Bad tool");
    spec["tool"] = json!({"position_m": [0.0, 0.0, 0.1], "quaternion_wxyz": [0.5, 0.0, 0.0, 0.0]});
    let problem = app
        .post_json("/v1/robots", &json!({"id": "bad-tool", "robot": spec}))
        .await
        .problem(422);
    assert_eq!(
        problem.field.as_deref(),
        Some("/robot/tool/quaternion_wxyz")
    );
}
