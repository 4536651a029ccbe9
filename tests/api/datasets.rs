//! Dataset uploads (CSV and JSON), downloads, deletion and training on a stored dataset; every
//! malformed upload is a clear 4xx and stores nothing.

use axum::body::Body;
use axum::http::{Method, Request};
use jouleplan::dataset;
use jouleplan::service::{self, AppConfig};
use jouleplan::store::RobotId;
use serde_json::{Value, json};

use crate::helpers::{TestResponse, plan_body};
use crate::jobs::{CSV, JobsApp, TINY, UPLOAD, manual};

fn reference() -> RobotId {
    RobotId::parse("food-robot-6dof").unwrap()
}

/// The fixture with line `line` (1-based, the header is line 1) changed by `edit`.
fn edited(line: usize, edit: impl Fn(&str) -> String) -> String {
    CSV.lines()
        .enumerate()
        .map(|(i, l)| if i + 1 == line { edit(l) } else { l.to_owned() })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Asserts that nothing was stored: no dataset, no job.
async fn nothing_stored(app: &JobsApp) {
    let datasets = app.get(UPLOAD).await.json();
    assert_eq!(datasets["datasets"], json!([]), "{datasets:#}");
    let jobs = app.get("/v1/jobs").await.json();
    assert_eq!(jobs["jobs"], json!([]), "{jobs:#}");
}

fn problem_json(response: &TestResponse) -> Value {
    serde_json::from_slice(&response.body).unwrap()
}

/// The paper's loop: upload CSV, the job trains in the background, the model becomes active,
/// plans use it.
#[tokio::test]
async fn an_uploaded_csv_is_trained_on_and_its_model_becomes_active() {
    let app = JobsApp::new(manual());
    let before = app.get("/v1/robots/food-robot-6dof").await.json();
    let accepted = app.upload_csv(TINY, CSV).await;
    assert_eq!(accepted.status, 202, "{}", accepted.text());
    let body = accepted.json();
    let id = body["id"].as_str().unwrap();
    assert_eq!(
        accepted.header("location"),
        Some(format!("/v1/jobs/{id}").as_str())
    );
    assert_eq!(body["status"], "queued");
    assert_eq!(body["kind"], "train");
    assert!(body["enqueued_at"].as_str().unwrap().ends_with('Z'));
    let dataset_id = body["dataset_id"].as_str().unwrap();
    assert_eq!(body["dataset"]["id"], dataset_id);
    assert_eq!(body["dataset"]["format"], "csv");
    assert_eq!(body["dataset"]["size"], CSV.len());
    let summary = &body["dataset"]["summary"];
    assert_eq!(summary["samples"], 200);
    assert_eq!(summary["joints"], 6);
    assert_eq!(summary["time"]["start"], 0.0);
    assert_eq!(summary["time"]["duration"], 49.75);
    assert_eq!(summary["q"].as_array().unwrap().len(), 6);
    assert_eq!(summary["qd_source"]["kind"], "measured");
    assert_eq!(summary["fingerprint"].as_str().unwrap().len(), 16);

    assert_eq!(app.run_pending().await, 1);
    let job = app.get(&format!("/v1/jobs/{id}")).await.json();
    assert_eq!(job["status"], "succeeded", "{job:#}");
    let version = job["result"]["model_version"].as_i64().unwrap();
    let after = app.get("/v1/robots/food-robot-6dof").await.json();
    assert_eq!(after["active_model_version"], version);
    assert_ne!(
        after["active_model_version"],
        before["active_model_version"]
    );
    // The models table has it, trained on this dataset.
    let model = app.with_store(|s| s.active_model(&reference()).unwrap().unwrap());
    assert_eq!(model.version, version);
    assert_eq!(model.method, "iwoa-rbf");
    let document: Value = serde_json::from_str(&model.document).unwrap();
    assert_eq!(document["dataset_fingerprint"], summary["fingerprint"]);
    assert_eq!(document["seed"], 3);
    // Plans now use it: the active model by default.
    let plan = app
        .post_json("/v1/robots/food-robot-6dof/plans", &plan_body())
        .await
        .ok();
    assert_eq!(plan["dynamics"], "model");
    assert_eq!(plan["model_version"], version);
    assert!(plan["energy_j"].as_f64().unwrap() > 0.0);
}

#[tokio::test]
async fn an_uploaded_json_dataset_is_accepted() {
    let app = JobsApp::new(manual());
    let json_text = dataset::to_json(&dataset::parse_csv(CSV, Some(6)).unwrap());
    let accepted = app
        .call(
            Method::POST,
            &format!("{UPLOAD}?method=physical&activate=false"),
            Some("application/json"),
            json_text.clone(),
        )
        .await;
    assert_eq!(accepted.status, 202, "{}", accepted.text());
    let body = accepted.json();
    assert_eq!(body["dataset"]["format"], "json");
    assert_eq!(body["dataset"]["summary"]["samples"], 200);
    // The quality report comes with the upload: coverage per joint, excitation, warnings.
    let quality = &body["dataset"]["summary"]["quality"];
    assert_eq!(quality["samples"], 200);
    assert_eq!(quality["joints"].as_array().unwrap().len(), 6);
    assert!(quality["excited_parameters"].as_u64().unwrap() > 0);
    assert!(quality["warnings"].is_array());
    app.run_pending().await;
    let job = app
        .get(&format!("/v1/jobs/{}", body["id"].as_str().unwrap()))
        .await
        .json();
    assert_eq!(job["status"], "succeeded", "{job:#}");
    assert_eq!(job["result"]["method"], "physical");
    assert_eq!(job["result"]["activated"], false);
    let version = job["result"]["model_version"].as_i64().unwrap();
    let model = app.with_store(|s| s.get_model(&reference(), version).unwrap().unwrap());
    assert!(!model.active);
    // The same samples as the CSV: the same fingerprint.
    let csv = app.upload_csv("train=false", CSV).await.json();
    assert_eq!(
        csv["summary"]["fingerprint"],
        body["dataset"]["summary"]["fingerprint"]
    );
}

#[tokio::test]
async fn derivatives_left_out_are_estimated_and_said_so() {
    let app = JobsApp::new(manual());
    let header_keep: Vec<usize> = CSV
        .lines()
        .next()
        .unwrap()
        .split(',')
        .enumerate()
        .filter(|(_, name)| !name.starts_with("qd"))
        .map(|(i, _)| i)
        .collect();
    let without: String = CSV
        .lines()
        .map(|l| {
            let fields: Vec<&str> = l.split(',').collect();
            header_keep
                .iter()
                .map(|&i| fields[i])
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect::<Vec<_>>()
        .join("\n");
    let created = app.upload_csv("train=false", &without).await;
    assert_eq!(created.status, 201, "{}", created.text());
    let summary = &created.json()["summary"];
    assert_eq!(summary["qd_source"]["kind"], "finite_difference");
    assert_eq!(summary["qdd_source"]["from"], "q");
    assert!(
        summary["derivatives"]
            .as_str()
            .unwrap()
            .contains("estimated"),
        "{summary:#}"
    );
}

#[tokio::test]
async fn a_stored_dataset_is_listed_read_downloaded_and_deleted() {
    let app = JobsApp::new(manual());
    let created = app.upload_csv("train=false", CSV).await;
    assert_eq!(created.status, 201, "{}", created.text());
    let view = created.json();
    let id = view["id"].as_str().unwrap();
    let url = format!("{UPLOAD}/{id}");
    assert_eq!(created.header("location"), Some(url.as_str()));
    assert_eq!(app.get("/v1/jobs").await.json()["jobs"], json!([]));

    let list = app.get(UPLOAD).await.json();
    assert_eq!(list["datasets"], json!([view.clone()]));
    assert_eq!(app.get(&url).await.json(), view);

    // Downloads: the uploaded bytes, or converted.
    let csv = app.get(&format!("{url}?format=csv")).await;
    assert_eq!(csv.status, 200);
    assert!(csv.header("content-type").unwrap().starts_with("text/csv"));
    assert!(csv.header("content-disposition").unwrap().contains(".csv"));
    assert_eq!(csv.text(), CSV);
    let accept = app
        .send(
            Request::get(&url)
                .header("accept", "text/csv")
                .body(Body::empty())
                .unwrap(),
        )
        .await;
    assert_eq!(accept.text(), CSV);
    let json_text = app.get(&format!("{url}?format=json")).await;
    assert_eq!(json_text.status, 200);
    let back = dataset::parse_json(&json_text.text(), Some(6)).unwrap();
    assert_eq!(back.fingerprint(), view["summary"]["fingerprint"]);
    app.get(&format!("{url}?format=xml")).await.problem(400);

    // Another robot does not see it.
    app.post_json(
        "/v1/robots",
        &json!({"id": "arm", "robot": crate::helpers::small_robot("arm")}),
    )
    .await;
    app.get(&format!("/v1/robots/arm/datasets/{id}"))
        .await
        .problem(404);
    assert_eq!(
        app.delete(&format!("/v1/robots/arm/datasets/{id}"))
            .await
            .status,
        404
    );

    assert_eq!(app.delete(&url).await.status, 204);
    app.get(&url).await.problem(404);
    app.delete(&url).await.problem(404);
    assert_eq!(app.get(UPLOAD).await.json()["datasets"], json!([]));
    app.get("/v1/robots/nobody/datasets").await.problem(404);
}

#[tokio::test]
async fn training_on_a_stored_dataset() {
    let app = JobsApp::new(manual());
    let stored = app.upload_csv("train=false", CSV).await.json();
    let url = format!("{UPLOAD}/{}/train", stored["id"].as_str().unwrap());
    let before = app.get("/v1/robots/food-robot-6dof").await.json()["active_model_version"].clone();
    let accepted = app
        .post_json(
            &url,
            &json!({"method": "physical", "seed": 9, "activate": false}),
        )
        .await;
    assert_eq!(accepted.status, 202, "{}", accepted.text());
    let job = accepted.json();
    let id = job["id"].as_str().unwrap();
    assert_eq!(
        accepted.header("location"),
        Some(format!("/v1/jobs/{id}").as_str())
    );
    assert_eq!(job["dataset_id"], stored["id"]);
    assert_eq!(job["settings"]["training"]["seed"], 9);
    assert_eq!(job["settings"]["activate"], false);

    // A dataset a job needs cannot be deleted.
    let in_use = app
        .delete(&format!("{UPLOAD}/{}", stored["id"].as_str().unwrap()))
        .await
        .problem(409);
    assert!(in_use.detail.contains(id), "{}", in_use.detail);

    app.run_pending().await;
    let done = app.get(&format!("/v1/jobs/{id}")).await.json();
    assert_eq!(done["status"], "succeeded", "{done:#}");
    // Not activated: the robot's active model is unchanged, the new version stored.
    let robot = app.get("/v1/robots/food-robot-6dof").await.json();
    assert_eq!(robot["active_model_version"], before);
    let version = done["result"]["model_version"].as_i64().unwrap();
    assert!(app.with_store(|s| s.get_model(&reference(), version).unwrap().is_some()));

    // The body is checked like any other.
    let problem = app
        .post_json(&url, &json!({"populaton": 4}))
        .await
        .problem(422);
    assert!(problem.detail.contains("populaton"), "{}", problem.detail);
    let problem = app
        .post_json(&url, &json!({"population": 0}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/population"));
    let problem = app
        .post_json(&url, &json!({"activate": "yes"}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/activate"));
    let problem = app
        .post_json(&url, &json!({"mass": "dense"}))
        .await
        .problem(422);
    assert!(problem.detail.contains("mass"), "{}", problem.detail);
    let problem = app
        .post_json(&url, &json!({"mass": "chain", "neurons": [300, 8, 120]}))
        .await
        .problem(422);
    assert_eq!(problem.field.as_deref(), Some("/neurons/0"));
    // A time budget no duration can hold is refused up front (it used to panic the worker),
    // for the RBF methods and BP alike, in the body and in the upload's query.
    for method in ["grey-box", "iwoa-rbf", "bp"] {
        let problem = app
            .post_json(&url, &json!({"method": method, "time_budget_s": 1e308}))
            .await
            .problem(422);
        assert_eq!(problem.field.as_deref(), Some("/time_budget_s"), "{method}");
    }
    // A header of a million empty column names is refused by its width, with a short answer
    // (it used to list every column: a 191 MB answer to a 16 MB upload).
    let wide = format!("t{}\n", ",".repeat(1_000_000));
    let answer = app.upload_csv("train=false", &wide).await;
    assert!(answer.body.len() < 2000, "{} bytes", answer.body.len());
    let problem = answer.problem(422);
    assert!(problem.detail.contains("at most"), "{}", problem.detail);
    // (A query parameter's problem is 400, the service's rule for query parameters.)
    let problem = app
        .upload_csv("time_budget_s=1e308", CSV)
        .await
        .problem(400);
    assert!(
        problem.detail.contains("time_budget_s"),
        "{}",
        problem.detail
    );
    assert!(
        problem.detail.len() < 200,
        "the value is not echoed in full"
    );
    // A positive budget too small for a duration is the shortest budget, not a refused zero
    // (schemathesis sent 3.4e-165 s and BP answered 400 "must be positive").
    let mut tiny: Vec<String> = Vec::new();
    for method in ["bp", "iwoa-rbf"] {
        let accepted = app
            .upload_csv(
                &format!("method={method}&iterations=1&time_budget_s=3.4e-165"),
                CSV,
            )
            .await;
        assert_eq!(accepted.status, 202, "{method}: {}", accepted.text());
        let job = accepted.json();
        assert_eq!(
            job["settings"]["training"]["time_budget_s"], 3.4e-165,
            "{job:#}"
        );
        tiny.push(job["id"].as_str().unwrap().to_owned());
    }
    app.run_pending().await;
    for id in tiny {
        let done = app.get(&format!("/v1/jobs/{id}")).await.json();
        assert_eq!(done["status"], "succeeded", "{done:#}");
    }
    app.post_raw(&url, "{").await.problem(400);
    app.call(Method::POST, &url, Some("text/plain"), "{}")
        .await
        .problem(415);
    app.post_json(&format!("{UPLOAD}/ds_nope/train"), &json!({}))
        .await
        .problem(404);
    app.post_json("/v1/robots/nobody/datasets/ds_nope/train", &json!({}))
        .await
        .problem(404);
}

#[tokio::test]
async fn a_ragged_row_is_422_naming_the_line() {
    let app = JobsApp::new(manual());
    let body = edited(5, |l| l.rsplit_once(',').unwrap().0.to_owned());
    let response = app.upload_csv(TINY, &body).await;
    let problem = response.problem(422);
    assert!(problem.detail.contains("line 5"), "{}", problem.detail);
    assert_eq!(problem_json(&response)["line"], 5);
    nothing_stored(&app).await;
}

#[tokio::test]
async fn a_nan_is_422_naming_the_line_and_column() {
    let app = JobsApp::new(manual());
    let body = edited(7, |l| {
        let mut fields: Vec<&str> = l.split(',').collect();
        fields[2] = "NaN";
        fields.join(",")
    });
    let response = app.upload_csv(TINY, &body).await;
    let problem = response.problem(422);
    assert_eq!(problem.problem_type, "urn:jouleplan:problem:invalid-body");
    assert!(
        problem.detail.contains("line 7") && problem.detail.contains("column 3"),
        "{}",
        problem.detail
    );
    let members = problem_json(&response);
    assert_eq!(members["line"], 7);
    assert_eq!(members["column"], 3);
    assert_eq!(members["column_name"], "q2");
    nothing_stored(&app).await;

    // JSON has no NaN: a syntax error with its line and column.
    let json_text = dataset::to_json(&dataset::parse_csv(CSV, Some(6)).unwrap());
    let broken = json_text.replacen("\"tau\": [", "\"tau\": [NaN, ", 1);
    let response = app
        .call(Method::POST, UPLOAD, Some("application/json"), broken)
        .await;
    let problem = response.problem(422);
    assert!(problem.detail.contains("line 2"), "{}", problem.detail);
    let members = problem_json(&response);
    assert_eq!(members["line"], 2);
    assert!(members["column"].as_u64().unwrap() > 1);
    nothing_stored(&app).await;
}

#[tokio::test]
async fn a_wrong_joint_count_is_422() {
    let app = JobsApp::new(manual());
    let two_joints = "t,q1,q2,tau1,tau2\n".to_owned()
        + &(0..20)
            .map(|i| format!("{i},0.1,0.2,1.0,2.0\n"))
            .collect::<String>();
    let response = app.upload_csv(TINY, &two_joints).await;
    let problem = response.problem(422);
    assert!(
        problem.detail.contains("2 joint") && problem.detail.contains("6"),
        "{}",
        problem.detail
    );
    assert_eq!(problem_json(&response)["line"], 1);
    // In JSON the place is a pointer.
    let sample = json!({"t": 0, "q": [0.1, 0.2], "tau": [1.0, 2.0]});
    let response = app
        .post_json(UPLOAD, &json!({"samples": vec![sample; 20]}))
        .await;
    let problem = response.problem(422);
    assert_eq!(problem.field.as_deref(), Some("/samples/0/q"));
    assert_eq!(problem_json(&response)["sample"], 0);
    nothing_stored(&app).await;
}

#[tokio::test]
async fn too_few_samples_is_422() {
    let app = JobsApp::new(manual());
    let short: String = CSV.lines().take(6).collect::<Vec<_>>().join("\n");
    let problem = app.upload_csv(TINY, &short).await.problem(422);
    assert!(
        problem.detail.contains("too few samples"),
        "{}",
        problem.detail
    );
    let empty = app.upload_csv(TINY, "").await.problem(422);
    assert!(empty.detail.contains("empty"), "{}", empty.detail);
    nothing_stored(&app).await;
}

#[tokio::test]
async fn a_wrong_content_type_is_415() {
    let app = JobsApp::new(manual());
    // (`application/octet-stream` is a file of either format: see the file-upload test.)
    for content_type in [Some("text/plain"), Some("image/png"), None] {
        let problem = app
            .call(Method::POST, UPLOAD, content_type, CSV.to_owned())
            .await
            .problem(415);
        assert!(problem.detail.contains("text/csv"), "{}", problem.detail);
        assert!(
            problem.detail.contains("application/octet-stream"),
            "{}",
            problem.detail
        );
    }
    nothing_stored(&app).await;
}

#[tokio::test]
async fn an_oversized_body_is_413() {
    let app = JobsApp::new(AppConfig {
        body_limit: 32 * 1024,
        ..manual()
    });
    let problem = app.upload_csv(TINY, CSV).await.problem(413);
    assert!(problem.detail.contains("32768"), "{}", problem.detail);
    // Also without a Content-Length (a streamed body).
    let stream = futures_util::stream::iter(
        CSV.as_bytes()
            .chunks(4096)
            .map(|c| Ok::<_, std::io::Error>(c.to_vec()))
            .collect::<Vec<_>>(),
    );
    let response = app
        .send(
            Request::post(UPLOAD)
                .header("content-type", "text/csv")
                .body(Body::from_stream(stream))
                .unwrap(),
        )
        .await;
    response.problem(413);
    nothing_stored(&app).await;
}

#[tokio::test]
async fn other_bad_uploads_are_clear_4xx() {
    let app = JobsApp::new(manual());
    // Not UTF-8.
    let mut bytes = CSV.as_bytes()[..200].to_vec();
    bytes.extend([0xff, 0xfe]);
    let response = app
        .call(Method::POST, UPLOAD, Some("text/csv"), bytes)
        .await;
    let problem = response.problem(422);
    assert!(problem.detail.contains("UTF-8"), "{}", problem.detail);
    // Time going backwards.
    let body = edited(9, |l| {
        let (_, rest) = l.split_once(',').unwrap();
        format!("0.5,{rest}")
    });
    let problem = app.upload_csv(TINY, &body).await.problem(422);
    assert!(problem.detail.contains("line 9"), "{}", problem.detail);
    // Unknown or invalid query parameters, an unknown robot.
    let problem = app.upload_csv("colour=red", CSV).await.problem(400);
    assert!(problem.detail.contains("colour"), "{}", problem.detail);
    let problem = app.upload_csv("population=0", CSV).await.problem(400);
    assert!(problem.detail.contains("population"), "{}", problem.detail);
    app.upload_csv("method=magic", CSV).await.problem(400);
    app.call(
        Method::POST,
        "/v1/robots/nobody/datasets",
        Some("text/csv"),
        CSV.to_owned(),
    )
    .await
    .problem(404);
    nothing_stored(&app).await;
}

/// Every status these routes gave in a run of requests is in their OpenAPI entries.
#[tokio::test]
async fn every_status_of_the_dataset_and_job_routes_is_documented() {
    let app = JobsApp::new(AppConfig {
        max_queued_jobs: 1,
        api_keys: vec!["key".into()],
        body_limit: 64 * 1024,
        ..manual()
    });
    let doc = serde_json::to_value(service::openapi()).unwrap();
    let send = |method: Method, uri: String, ct: Option<&str>, body: String, key: bool| {
        let mut b = Request::builder().method(method).uri(uri);
        if key {
            b = b.header("authorization", "Bearer key");
        }
        if let Some(ct) = ct {
            b = b.header("content-type", ct);
        }
        b.body(Body::from(body)).unwrap()
    };
    let small: String = CSV.lines().take(60).collect::<Vec<_>>().join("\n");
    let datasets = "/v1/robots/{id}/datasets";
    let dataset = "/v1/robots/{id}/datasets/{dataset_id}";
    let train = "/v1/robots/{id}/datasets/{dataset_id}/train";
    let mut seen = Vec::new();
    let mut check = async |template: &str, request: Request<Body>| {
        let method = request.method().as_str().to_lowercase();
        let response = app.send(request).await;
        let status = response.status.as_u16().to_string();
        assert!(
            doc["paths"][template][&method]["responses"]
                .get(&status)
                .is_some(),
            "{method} {template} answered {status}, undocumented: {}",
            response.text()
        );
        seen.push(status);
        response
    };
    let up = |q: &str| format!("/v1/robots/food-robot-6dof/datasets?{q}");
    let created = check(
        datasets,
        send(
            Method::POST,
            up("train=false"),
            Some("text/csv"),
            small.clone(),
            true,
        ),
    )
    .await
    .json();
    let ds = created["id"].as_str().unwrap().to_owned();
    let job = check(
        datasets,
        send(
            Method::POST,
            up("method=physical"),
            Some("text/csv"),
            small.clone(),
            true,
        ),
    )
    .await
    .json();
    let job = job["id"].as_str().unwrap().to_owned();
    for (q, ct, body) in [
        ("method=physical", Some("text/csv"), small.clone()),
        ("train=false", Some("text/plain"), small.clone()),
        ("train=false", Some("text/csv"), "t,q1\n".to_owned()),
        ("train=false", Some("text/csv"), CSV.to_owned()),
        ("colour=red", Some("text/csv"), small.clone()),
    ] {
        check(datasets, send(Method::POST, up(q), ct, body, true)).await;
    }
    check(
        datasets,
        send(Method::POST, up(""), Some("text/csv"), small.clone(), false),
    )
    .await;
    check(
        datasets,
        send(
            Method::GET,
            "/v1/robots/food-robot-6dof/datasets".into(),
            None,
            String::new(),
            true,
        ),
    )
    .await;
    let ds_url = format!("/v1/robots/food-robot-6dof/datasets/{ds}");
    for uri in [
        ds_url.clone(),
        format!("{ds_url}?format=csv"),
        format!("{ds_url}?x=1"),
    ] {
        check(dataset, send(Method::GET, uri, None, String::new(), true)).await;
    }
    let train_url = format!("{ds_url}/train");
    for body in ["{}", "{\"population\": 0}", "{"] {
        check(
            train,
            send(
                Method::POST,
                train_url.clone(),
                Some("application/json"),
                body.into(),
                true,
            ),
        )
        .await;
    }
    check(
        train,
        send(Method::POST, train_url.clone(), None, "{}".into(), true),
    )
    .await;
    let jobs = "/v1/jobs";
    check(
        jobs,
        send(Method::GET, "/v1/jobs".into(), None, String::new(), true),
    )
    .await;
    check(
        jobs,
        send(
            Method::GET,
            "/v1/jobs?limit=0".into(),
            None,
            String::new(),
            true,
        ),
    )
    .await;
    let job_url = format!("/v1/jobs/{job}");
    check(
        "/v1/jobs/{id}",
        send(Method::GET, job_url.clone(), None, String::new(), true),
    )
    .await;
    check(
        "/v1/jobs/{id}",
        send(
            Method::GET,
            "/v1/jobs/job_nope".into(),
            None,
            String::new(),
            true,
        ),
    )
    .await;
    check(
        "/v1/jobs/{id}/cancel",
        send(
            Method::POST,
            format!("{job_url}/cancel"),
            None,
            String::new(),
            true,
        ),
    )
    .await;
    check(
        "/v1/jobs/{id}/cancel",
        send(
            Method::POST,
            format!("{job_url}/cancel"),
            None,
            String::new(),
            true,
        ),
    )
    .await;
    check(
        "/v1/jobs/{id}",
        send(Method::DELETE, job_url.clone(), None, String::new(), true),
    )
    .await;
    check(
        "/v1/jobs/{id}/events",
        send(
            Method::GET,
            format!("{job_url}/events"),
            None,
            String::new(),
            true,
        ),
    )
    .await;
    check(
        dataset,
        send(Method::DELETE, ds_url.clone(), None, String::new(), true),
    )
    .await;
    check(
        dataset,
        send(Method::DELETE, ds_url.clone(), None, String::new(), true),
    )
    .await;
    for s in [
        "200", "201", "202", "204", "400", "401", "404", "409", "413", "415", "422", "429",
    ] {
        assert!(seen.iter().any(|x| x == s), "no request gave {s}: {seen:?}");
    }
}

/// A file sent as `application/octet-stream` (what generated clients send) is stored in the
/// format its first character says, and `GET .../content` gives the content back: as uploaded
/// by default, converted on request; the deprecated `?format=` of the summary still works.
#[tokio::test]
async fn a_file_upload_is_stored_in_its_format_and_its_content_downloaded() {
    let app = JobsApp::new(manual());
    let octet = Some("application/octet-stream");
    let csv = app
        .call(Method::POST, &format!("{UPLOAD}?train=false"), octet, CSV)
        .await;
    assert_eq!(csv.status, 201, "{}", csv.text());
    let csv = csv.json();
    assert_eq!(csv["format"], "csv");
    let id = csv["id"].as_str().unwrap();
    let content = app.get(&format!("{UPLOAD}/{id}/content")).await;
    assert_eq!(content.status, 200);
    assert!(
        content
            .header("content-type")
            .is_some_and(|t| t.starts_with("text/csv"))
    );
    assert_eq!(content.text(), CSV);
    let json = app.get(&format!("{UPLOAD}/{id}/content?format=json")).await;
    assert_eq!(json.header("content-type"), Some("application/json"));
    let samples = json.json()["samples"].as_array().unwrap().len();
    assert_eq!(
        samples,
        csv["summary"]["samples"].as_u64().unwrap() as usize
    );
    // The same JSON, sent back as a file (white space and all before its `{`), is JSON.
    let file = format!("\n  {}", json.text());
    let stored = app
        .call(Method::POST, &format!("{UPLOAD}?train=false"), octet, file)
        .await;
    assert_eq!(stored.status, 201, "{}", stored.text());
    let stored = stored.json();
    assert_eq!(stored["format"], "json");
    assert_eq!(
        stored["summary"]["fingerprint"], csv["summary"]["fingerprint"],
        "the same samples"
    );
    // The summary's deprecated download still answers the content.
    let old = app.get(&format!("{UPLOAD}/{id}?format=csv")).await;
    assert_eq!(old.text(), CSV);
    app.get(&format!("{UPLOAD}/{id}/content?format=xml"))
        .await
        .problem(400);
    app.get(&format!("{UPLOAD}/nope/content"))
        .await
        .problem(404);
}
