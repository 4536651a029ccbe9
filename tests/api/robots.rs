//! The robots endpoints, one test per behaviour a client relies on.

use jouleplan::store::{NewModel, RobotId};
use serde_json::json;

use crate::helpers::{TestApp, robot_spec, small_robot};

#[tokio::test]
async fn the_reference_robot_is_there_on_first_start() {
    let app = TestApp::new();
    let list = app.get("/v1/robots").await;
    assert_eq!(list.status, 200);
    let list = list.json();
    assert_eq!(
        list["robots"],
        json!([{
            "id": "food-robot-6dof",
            "name": "food-robot-6dof",
            "dof": 6,
            "has_known_dynamics": true,
            // The pre-trained reference model.
            "active_model_version": 1,
            "created_at": list["robots"][0]["created_at"],
            "updated_at": list["robots"][0]["updated_at"],
        }])
    );
    let one = app.get("/v1/robots/food-robot-6dof").await.json();
    assert_eq!(one["robot"]["joints"].as_array().unwrap().len(), 6);
    assert_eq!(one["robot"], robot_spec());
}

#[tokio::test]
async fn create_with_a_chosen_id_answers_201_with_location() {
    let app = TestApp::new();
    let created = app
        .post_json(
            "/v1/robots",
            &json!({"id": "arm-1", "robot": small_robot("Arm One")}),
        )
        .await;
    assert_eq!(created.status, 201, "{}", created.text());
    assert_eq!(created.header("location"), Some("/v1/robots/arm-1"));
    let body = created.json();
    assert_eq!(body["id"], "arm-1");
    assert_eq!(body["dof"], 2);
    assert_eq!(body["has_known_dynamics"], false);
    assert!(body["created_at"].as_str().unwrap().ends_with('Z'));
    // The stored document is the normalised one: defaults filled in.
    assert_eq!(body["robot"]["gravity"], json!([0.0, 0.0, -9.81]));
    assert_eq!(body["robot"]["joints"][0]["offset"], 0.0);

    let fetched = app.get("/v1/robots/arm-1").await;
    assert_eq!(fetched.status, 200);
    assert_eq!(fetched.json(), body);
}

#[tokio::test]
async fn create_without_an_id_makes_one_from_the_name() {
    let app = TestApp::new();
    let first = app
        .post_json(
            "/v1/robots",
            &json!({"robot": small_robot("Pick & Place #2")}),
        )
        .await;
    assert_eq!(first.status, 201, "{}", first.text());
    assert_eq!(first.json()["id"], "pick-place-2");
    let second = app
        .post_json(
            "/v1/robots",
            &json!({"robot": small_robot("Pick & Place #2")}),
        )
        .await;
    assert_eq!(second.status, 201);
    assert_eq!(second.json()["id"], "pick-place-2-2");
    assert_eq!(second.header("location"), Some("/v1/robots/pick-place-2-2"));
}

#[tokio::test]
async fn list_shows_summaries_by_id_with_the_active_model() {
    let app = TestApp::new();
    app.post_json(
        "/v1/robots",
        &json!({"id": "a-arm", "robot": small_robot("A")}),
    )
    .await;
    let rid = RobotId::parse("a-arm").unwrap();
    app.with_store(|s| {
        s.insert_model(&NewModel {
            robot_id: rid,
            method: "rbf-iwoa".into(),
            document: "{}".into(),
            metrics: json!({}),
            activate: true,
        })
        .unwrap()
    });
    let list = app.get("/v1/robots").await.json();
    let robots = list["robots"].as_array().unwrap();
    assert_eq!(robots.len(), 2);
    assert_eq!(robots[0]["id"], "a-arm");
    assert_eq!(robots[0]["name"], "A");
    assert_eq!(robots[0]["dof"], 2);
    assert_eq!(robots[0]["active_model_version"], 1);
    assert_eq!(robots[1]["id"], "food-robot-6dof");
    assert_eq!(
        app.get("/v1/robots/a-arm").await.json()["active_model_version"],
        1
    );
}

#[tokio::test]
async fn put_replaces_the_document_and_keeps_created_at() {
    let app = TestApp::new();
    let created = app
        .post_json(
            "/v1/robots",
            &json!({"id": "arm", "robot": small_robot("Old")}),
        )
        .await
        .json();
    let mut doc = small_robot("New");
    doc["description"] = json!("replaced");
    let replaced = app.put_json("/v1/robots/arm", &json!({"robot": doc})).await;
    assert_eq!(replaced.status, 200, "{}", replaced.text());
    let replaced = replaced.json();
    assert_eq!(replaced["robot"]["name"], "New");
    assert_eq!(replaced["robot"]["description"], "replaced");
    assert_eq!(replaced["created_at"], created["created_at"]);
    assert_eq!(app.get("/v1/robots/arm").await.json(), replaced);

    // The id in the body may repeat the path's.
    let same = app
        .put_json(
            "/v1/robots/arm",
            &json!({"id": "arm", "robot": small_robot("New")}),
        )
        .await;
    assert_eq!(same.status, 200);
}

#[tokio::test]
async fn put_with_a_different_body_id_is_rejected() {
    let app = TestApp::new();
    app.post_json(
        "/v1/robots",
        &json!({"id": "arm", "robot": small_robot("A")}),
    )
    .await;
    let problem = app
        .put_json(
            "/v1/robots/arm",
            &json!({"id": "other", "robot": small_robot("A")}),
        )
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/id"));
}

#[tokio::test]
async fn put_of_an_unknown_robot_is_404() {
    let app = TestApp::new();
    let problem = app
        .put_json("/v1/robots/ghost", &json!({"robot": small_robot("A")}))
        .await
        .problem(404);
    assert!(problem.detail.contains("ghost"), "{}", problem.detail);
}

#[tokio::test]
async fn delete_removes_the_robot_and_what_belongs_to_it() {
    let app = TestApp::new();
    app.post_json(
        "/v1/robots",
        &json!({"id": "arm", "robot": small_robot("A")}),
    )
    .await;
    let rid = RobotId::parse("arm").unwrap();
    app.with_store(|s| {
        s.insert_model(&NewModel {
            robot_id: rid.clone(),
            method: "m".into(),
            document: "{}".into(),
            metrics: json!({}),
            activate: true,
        })
        .unwrap()
    });
    let deleted = app.delete("/v1/robots/arm").await;
    assert_eq!(deleted.status, 204);
    assert!(deleted.body.is_empty());
    assert!(app.with_store(|s| s.list_models(&rid).unwrap().is_empty()));
    app.get("/v1/robots/arm").await.problem(404);
    app.delete("/v1/robots/arm").await.problem(404);
}

#[tokio::test]
async fn a_validation_error_names_the_field_under_robot() {
    let app = TestApp::new();
    let mut doc = robot_spec();
    doc["joints"][3]["q_max"] = doc["joints"][3]["q_min"].clone();
    let problem = app
        .post_json("/v1/robots", &json!({"id": "bad", "robot": doc}))
        .await
        .problem(422);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:invalid-field");
    assert_eq!(problem.field.as_deref(), Some("/robot/joints/3/q_max"));
    assert!(
        problem.detail.contains("greater than q_min"),
        "{}",
        problem.detail
    );
    app.get("/v1/robots/bad").await.problem(404);
}

#[tokio::test]
async fn an_invalid_chosen_id_is_rejected() {
    let app = TestApp::new();
    let problem = app
        .post_json(
            "/v1/robots",
            &json!({"id": "Not A Slug", "robot": small_robot("A")}),
        )
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/id"));
}

#[tokio::test]
async fn head_works_where_get_does() {
    let app = TestApp::new();
    let response = app
        .call(
            axum::http::Method::HEAD,
            "/v1/robots/food-robot-6dof",
            None,
            axum::body::Body::empty(),
        )
        .await;
    assert_eq!(response.status, 200);
    assert!(response.body.is_empty());
}

/// The D-H offset is written `d_m` (a bare `d` breaks openapi-python-client); documents with
/// the old name `d` are still read, for one release, to the same robot.
#[tokio::test]
async fn the_dh_offset_is_d_m_and_the_old_name_d_is_still_read() {
    let app = TestApp::new();
    let old = small_robot("old");
    assert!(old["joints"][0].get("d").is_some());
    let mut new = small_robot("new");
    for joint in new["joints"].as_array_mut().unwrap() {
        let d = joint.as_object_mut().unwrap().remove("d").unwrap();
        joint["d_m"] = d;
    }
    for (id, robot) in [("old", &old), ("new", &new)] {
        let created = app
            .post_json("/v1/robots", &json!({"id": id, "robot": robot}))
            .await;
        assert_eq!(created.status, 201, "{}", created.text());
        let view = app.get(&format!("/v1/robots/{id}")).await.ok();
        let joint = &view["robot"]["joints"][0];
        assert_eq!(joint["d_m"], json!(0.1), "{view}");
        assert!(joint.get("d").is_none(), "{view}");
    }
    // The reference robot's fixture still uses `d` and loads.
    let reference = app.get("/v1/robots/food-robot-6dof").await.ok();
    assert!(reference["robot"]["joints"][0].get("d_m").is_some());
    // Both names at once is ambiguous: 422.
    let mut both = new.clone();
    both["joints"][0]["d"] = json!(0.2);
    let problem = app
        .post_json("/v1/robots", &json!({"id": "both", "robot": both}))
        .await
        .problem(422);
    assert!(problem.detail.contains("d_m"), "{}", problem.detail);
}
