//! `/v1/robots/{id}/plans`: energy-optimal point-to-point plans, stored and retrievable, with a
//! figure, and a batch form.
//!
//! The body of `POST .../plans` is the planner's request document ([`PlanSpec`]: `start`,
//! `goal`, `duration_s` or `duration_range_s`, `energy_model`, `regeneration`, `optimizer`,
//! `sample_period_s`, `time_weight`) plus the service's `dynamics` (`model`, the default, or
//! `known`) and `model_version` (default: the active model). Unknown fields are rejected.
//! The answer is 200 with the plan document (the planner's [`Plan`](crate::planner::Plan)) plus `id`, `robot_id`,
//! `created_at`, `dynamics` and `model_version`; the same document is stored and is what
//! `GET .../plans/{plan_id}` returns.
//!
//! `start` and `goal` are each a joint vector or a tool pose ([`planner::Target`]): with a pose
//! every inverse-kinematics branch is planned ([`planner::plan_task`]) and the least-energy
//! plan returned, with the branches it compared in `branches`.
//!
//! Errors: a field the planner rejects is 422 with that field as the pointer (`/start/4`); no
//! feasible move is 422 `infeasible` with the `shortest_duration_s` extension member; a pose no
//! joint vector inside the limits reaches is 422 `unreachable` naming it (`/goal`) with
//! `distance_m`, `angle_rad` and `closest_q`; no model
//! for `dynamics: model` is 409 `no-model`; `dynamics: known` on a robot without masses and
//! inertias is 422 `no-known-dynamics`.
//!
//! `POST .../plan-batches` plans up to [`MAX_BATCH`] tasks (each a plan body) and answers 200
//! with one result per task, in order: `status` 200 and the stored `plan`, or the task's
//! `problem` (its `field` pointing into the batch body, `/tasks/3/start/4`). One bad task never
//! fails the others; only a body that is not JSON, not `{"tasks": [...]}`, or holds too many
//! tasks fails as a whole. The batch itself is not stored, its plans are. Tasks run through
//! the same worker permits as single plans, at most `--plan-workers` of them in flight at a
//! time, so a request that arrives during a long batch waits for one task, not the whole batch.

use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::extract::State;
use axum::http::header::CONTENT_TYPE;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use serde_json::value::RawValue;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{ApiError, Binary, Problem, responses};
use super::extract::{ApiJson, ApiPath, ApiQuery, parse_json};
use super::metrics;
use super::resolve::{self, DynamicsChoice, RobotContext};
use super::robots::path_id;
use crate::planner::{self, DurationSpec, PlanRequest, PlanSpec, PlanTask};
use crate::store::time::rfc3339;
use crate::store::{ListFilter, NewPlan, PlanRecord, Store, StoreResult};
use crate::trajectory::{JointPolynomial, Trajectory};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_plan, list_plans))
        .routes(routes!(get_plan, delete_plan))
        .routes(routes!(plan_plot))
        .routes(routes!(plan_samples))
        .routes(routes!(create_plan_batch))
}

/// The most tasks one batch may hold.
pub const MAX_BATCH: usize = 100;
/// The default and the largest `limit` of a plan listing.
pub const DEFAULT_LIST_LIMIT: u32 = 20;
pub const MAX_LIST_LIMIT: u32 = 100;

/// A planning request: the planner's request document (`start`, `goal`, `duration_s` or
/// `duration_range_s`, the energy model, the optimiser, ...) plus the dynamics to plan with
/// (SI units: rad, s). Unknown members are rejected.
// In the API document its schema is one closed object: the plan document's members and the
// service's two (`contract::CLOSED_EXTENSIONS`).
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[schema(example = json!({
    "start": [0.0, 0.2, -0.8, -0.5, 0.3, -1.0],
    "goal": [1.2, 1.0, 0.0, 0.6, 1.2, 1.5],
    "duration_s": 3.0
}))]
pub struct PlanBody {
    /// `model` (default): an identified model; `known`: the robot's known dynamics.
    #[serde(default)]
    pub dynamics: DynamicsChoice,
    /// The model version for `dynamics: model`; default the active one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_version: Option<i64>,
    #[serde(flatten)]
    pub spec: PlanSpec,
}

impl PlanBody {
    /// The body from its members (the service's two and exactly a plan document); errors
    /// name their field.
    pub fn parse(raw: serde_json::Map<String, Value>) -> Result<Self, ApiError> {
        let (dynamics, model_version, spec) = resolve::split_body::<PlanSpec>(raw)?;
        Ok(Self {
            dynamics,
            model_version,
            spec,
        })
    }

    /// The body of a JSON document (as [`parse_json`] reads it). Public for the fuzz targets
    /// (`fuzz/`).
    #[doc(hidden)]
    pub fn from_json(bytes: &[u8]) -> Result<Self, ApiError> {
        Self::parse(parse_json(bytes)?)
    }
}

/// A plan body checked as far as it can be without the robot and its dynamics: what the
/// handlers plan. Made once per request (per task of a batch), before the robot is loaded,
/// the model resolved or a worker permit taken.
#[derive(Debug, Clone)]
pub struct ValidPlan {
    /// The body as sent (stored with the plan, its `model_version` resolved).
    pub body: PlanBody,
    /// The planner's task: both ends and the checked request.
    pub task: PlanTask,
}

impl ValidPlan {
    /// Parses and checks a body; `prefix` is its pointer (`/tasks/3` in a batch).
    /// A body that fails is counted in the plan metrics as `invalid` (under its dynamics when
    /// it got as far as naming them).
    fn new(raw: serde_json::Map<String, Value>, prefix: &str) -> Result<Self, ApiError> {
        let body = PlanBody::parse(raw).map_err(|e| {
            metrics::plan_outcome("unknown", "invalid");
            e.prefixed(prefix)
        })?;
        match task_of(&body, prefix) {
            Ok(task) => Ok(Self { body, task }),
            Err(e) => {
                metrics::plan_outcome(body.dynamics.as_str(), "invalid");
                Err(e)
            }
        }
    }
}

/// A plan as the API returns it (and `GET .../plans/{plan_id}` reads back): the planner's plan
/// document with the members the service adds.
// The handlers write these members into the stored JSON document; this type is their schema
// (the API tests check a plan against it).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PlanDocument {
    /// Absent when the plan could not be stored (`stored: false`).
    #[schema(example = "plan_0193c5a1f0e2_7f3a9c01d2e4b5a6")]
    pub id: Option<String>,
    #[schema(example = "food-robot-6dof")]
    pub robot_id: String,
    /// RFC 3339 UTC; absent when the plan could not be stored.
    pub created_at: Option<String>,
    /// Whether the plan was stored. `false` when the store could not take it (disk full,
    /// read-only): the plan is returned all the same, without `id`, and `store_error` says why.
    pub stored: bool,
    /// Why the plan was not stored (only with `stored: false`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub store_error: Option<String>,
    /// The dynamics the plan was made with.
    pub dynamics: DynamicsChoice,
    /// The model version used (`null` for known dynamics).
    pub model_version: Option<i64>,
    #[serde(flatten)]
    pub plan: planner::Plan,
}

/// A batch of plan requests.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BatchBody {
    /// 1 to 100 plan requests, each like the body of `POST /v1/robots/{id}/plans`.
    #[schema(value_type = Vec<PlanBody>)]
    pub tasks: Vec<Box<RawValue>>,
}

/// The outcome of one task of a batch.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct BatchResult {
    /// The task's position in `tasks`, from 0.
    pub index: usize,
    /// 200 when planned, else the status the task alone would have got.
    pub status: u16,
    /// The stored plan (as `GET .../plans/{plan_id}` returns it), when planned.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<PlanDocument>)]
    pub plan: Option<Value>,
    /// Why the task failed; `field` points into the batch body (`/tasks/3/start/4`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub problem: Option<Problem>,
}

/// The results of a batch, in task order.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct BatchResponse {
    pub robot_id: String,
    pub succeeded: usize,
    pub failed: usize,
    pub results: Vec<BatchResult>,
}

/// One plan in a listing.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct PlanSummary {
    pub id: String,
    /// RFC 3339 UTC.
    pub created_at: String,
    /// `model` or `known`.
    pub dynamics: Option<String>,
    pub model_version: Option<i64>,
    /// rad.
    pub start: Option<Vec<f64>>,
    /// rad.
    pub goal: Option<Vec<f64>>,
    /// s.
    pub duration_s: Option<f64>,
    /// J.
    pub energy_j: Option<f64>,
    /// `paper`, `mechanical` or `electrical`.
    pub energy_model: Option<String>,
}

/// A robot's plans, newest first.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct PlanList {
    pub robot_id: String,
    pub plans: Vec<PlanSummary>,
}

/// Options of a plan listing.
#[derive(Debug, Clone, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct ListParams {
    /// At most this many plans, 1 to 100 (default 20).
    pub limit: Option<u32>,
}

/// The plan document to return: the stored one with its id, robot and time.
/// A stored plan or cycle as the API returns it: the document with its id, robot and time.
pub(super) fn document_view(record: &PlanRecord) -> Result<Value, ApiError> {
    let Value::Object(mut map) = record.plan.clone() else {
        return Err(ApiError::Internal(format!(
            "stored document {} is not an object",
            record.id
        )));
    };
    map.insert("id".into(), Value::from(record.id.clone()));
    map.insert("robot_id".into(), Value::from(record.robot_id.to_string()));
    map.insert("created_at".into(), Value::from(rfc3339(record.created_at)));
    map.insert("stored".into(), Value::Bool(true));
    Ok(Value::Object(map))
}

/// Stores a computed plan or cycle (`insert` names the table) and returns its view. When the
/// store cannot take it now (disk full, read-only: 503 `unavailable`), the computed document
/// is still returned, with `stored: false`, no `id` and the reason in `store_error`, rather
/// than thrown away after its CPU work.
pub(super) async fn store_document(
    state: &AppState,
    op: &'static str,
    insert: fn(&dyn Store, &NewPlan) -> StoreResult<PlanRecord>,
    row: NewPlan,
) -> Result<Value, ApiError> {
    let robot_id = row.robot_id.to_string();
    let document = row.plan.clone();
    match state.store(op, move |s| insert(s, &row)).await {
        Ok(record) => document_view(&record),
        Err(error @ ApiError::Unavailable(_)) => {
            let Value::Object(mut map) = document else {
                return Err(error);
            };
            map.insert("robot_id".into(), Value::from(robot_id));
            map.insert("stored".into(), Value::Bool(false));
            map.insert("store_error".into(), Value::from(error.to_string()));
            Ok(Value::Object(map))
        }
        Err(other) => Err(other),
    }
}

fn plan_summary(record: &PlanRecord) -> PlanSummary {
    let p = &record.plan;
    let vector = |v: &Value, key: &str| -> Option<Vec<f64>> {
        v.get(key)?.as_array()?.iter().map(Value::as_f64).collect()
    };
    PlanSummary {
        id: record.id.clone(),
        created_at: rfc3339(record.created_at),
        dynamics: p.get("dynamics").and_then(Value::as_str).map(str::to_owned),
        model_version: p.get("model_version").and_then(Value::as_i64),
        start: vector(&record.request, "start"),
        goal: vector(&record.request, "goal"),
        duration_s: p.get("duration_s").and_then(Value::as_f64),
        energy_j: p.get("energy_j").and_then(Value::as_f64),
        energy_model: p
            .pointer("/energy_model/name")
            .and_then(Value::as_str)
            .map(str::to_owned),
    }
}

/// The longest move time a request allows, s.
fn longest(request: &PlanRequest) -> f64 {
    match request.duration {
        DurationSpec::Fixed(t) => t,
        DurationSpec::Range(_, b) => b,
    }
}

/// The planner's task a body describes (its ends, joint vectors or poses, and the request,
/// with the bound on the output samples); the robot and the dynamics are checked by the
/// planner. Public for the fuzz targets only (`fuzz/`).
#[doc(hidden)]
pub fn task_of(body: &PlanBody, prefix: &str) -> Result<PlanTask, ApiError> {
    body.spec.to_task().map_err(|e| ApiError::plan(&e, prefix))
}

/// A planner error, with an infeasible duration pointing at the duration field.
fn plan_error(err: &planner::PlanError, request: &PlanRequest, prefix: &str) -> ApiError {
    match ApiError::plan(err, prefix) {
        ApiError::Infeasible {
            detail,
            field: None,
            shortest_duration_s: Some(shortest),
        } if shortest > longest(request) => {
            let name = match request.duration {
                DurationSpec::Fixed(_) => "duration_s",
                DurationSpec::Range(..) => "duration_range_s",
            };
            ApiError::Infeasible {
                detail,
                field: Some(format!("{prefix}/{name}")),
                shortest_duration_s: Some(shortest),
            }
        }
        other => other,
    }
}

/// Plans one request and stores the plan; records the plan metrics.
async fn plan_one(
    state: &AppState,
    ctx: &RobotContext,
    valid: ValidPlan,
    prefix: &str,
) -> Result<Value, ApiError> {
    let dynamics = valid.body.dynamics;
    let result = plan_and_store(state, ctx, valid, prefix).await;
    metrics::plan_outcome(dynamics.as_str(), outcome(&result));
    result
}

fn outcome<T>(result: &Result<T, ApiError>) -> &'static str {
    match result {
        Ok(_) => "ok",
        Err(ApiError::Infeasible { .. }) => "infeasible",
        Err(
            ApiError::InvalidField { .. }
            | ApiError::InvalidBody { .. }
            | ApiError::Unreachable { .. },
        ) => "invalid",
        Err(ApiError::NoModel(_)) => "no_model",
        Err(ApiError::NoKnownDynamics { .. }) => "no_known_dynamics",
        Err(ApiError::Unavailable(_)) => "cancelled",
        Err(_) => "error",
    }
}

async fn plan_and_store(
    state: &AppState,
    ctx: &RobotContext,
    valid: ValidPlan,
    prefix: &str,
) -> Result<Value, ApiError> {
    let ValidPlan { body, task } = valid;
    let resolved = resolve::resolve(state, ctx, body.dynamics, body.model_version, prefix).await?;
    let robot = ctx.robot.clone();
    let model = resolved.dynamics.clone();
    let planning = task.clone();
    let (planned, seconds) = state
        .compute("plan", move |cancel| {
            let started = Instant::now();
            let planned = planner::plan_task(&robot, model.as_ref(), &planning, Some(cancel));
            (planned, started.elapsed().as_secs_f64())
        })
        .await?;
    let result_label = match &planned {
        Ok(_) => "ok",
        Err(planner::PlanError::Infeasible { .. }) => "infeasible",
        Err(planner::PlanError::Cancelled) => "cancelled",
        Err(_) => "invalid",
    };
    metrics::plan_seconds(resolved.choice.as_str(), result_label, seconds);
    let plan = planned.map_err(|e| plan_error(&e, &task.request, prefix))?;
    let mut document = serde_json::to_value(&plan)
        .map_err(|e| ApiError::Internal(format!("plan document: {e}")))?;
    if let Value::Object(map) = &mut document {
        map.insert("dynamics".into(), Value::from(resolved.choice.as_str()));
        map.insert(
            "model_version".into(),
            resolved.model_version.map_or(Value::Null, Value::from),
        );
    }
    let mut sent = body;
    sent.model_version = resolved.model_version;
    let row = NewPlan {
        robot_id: ctx.id.clone(),
        request: serde_json::to_value(&sent)
            .map_err(|e| ApiError::Internal(format!("plan request: {e}")))?,
        plan: document,
    };
    store_document(state, "insert_plan", |s, row| s.insert_plan(row), row).await
}

/// Plan an energy-optimal move.
///
/// Plans with the robot's active identified model (or `model_version`, or its known dynamics
/// with `dynamics: known`), stores the plan and returns it. CPU-bound: requests beyond the
/// `--plan-workers` limit wait for a worker.
#[utoipa::path(
    post,
    path = "/robots/{id}/plans",
    tag = "plans",
    params(("id" = String, Path, description = "Robot id")),
    request_body = PlanBody,
    responses(
        (status = 200, description = "Planned and stored", body = PlanDocument),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 409, description = "`dynamics: model` but the robot has no active model \
                                      (`no-model`)", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "Wrong shape or invalid value (`field` names it); no \
                                      feasible move (`infeasible`, with `shortest_duration_s`); \
                                      a pose out of reach (`unreachable`, `field` names it, with \
                                      `distance_m`); `dynamics: known` without known dynamics \
                                      (`no-known-dynamics`)",
         body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Not done within the request timeout", body = Problem,
         content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn create_plan(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiJson(raw): ApiJson<serde_json::Map<String, Value>>,
) -> Result<Json<Value>, ApiError> {
    let rid = path_id(&id)?;
    let valid = ValidPlan::new(raw, "")?;
    let ctx = RobotContext::load(&state, rid).await?;
    plan_one(&state, &ctx, valid, "").await.map(Json)
}

/// Plan many moves at once.
///
/// Each task is planned and stored like a single plan; the answer lists one result per task,
/// in order, with the plan or the task's problem. One bad task does not fail the others.
#[utoipa::path(
    post,
    path = "/robots/{id}/plan-batches",
    tag = "plans",
    params(("id" = String, Path, description = "Robot id")),
    request_body = BatchBody,
    responses(
        (status = 200, description = "One result per task", body = BatchResponse),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "Not `{\"tasks\": [...]}`, no task, or more than 100",
         body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Not done within the request timeout", body = Problem,
         content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn create_plan_batch(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiJson(body): ApiJson<BatchBody>,
) -> Result<Json<BatchResponse>, ApiError> {
    let count = body.tasks.len();
    if count == 0 || count > MAX_BATCH {
        return Err(ApiError::InvalidField {
            detail: format!("tasks: give 1 to {MAX_BATCH} tasks, got {count}"),
            field: "/tasks".to_owned(),
        });
    }
    let ctx = Arc::new(RobotContext::load(&state, path_id(&id)?).await?);
    // At most `plan_workers` tasks of the batch wait for or hold a worker at a time: the worker
    // queue is FIFO, so a request arriving during a batch waits for one task, not the batch.
    let window = state.config().plan_workers.max(1);
    let mut pending = body.tasks.into_iter().enumerate();
    let mut running = tokio::task::JoinSet::new();
    let mut spawn_next = |running: &mut tokio::task::JoinSet<_>| {
        let Some((index, task)) = pending.next() else {
            return;
        };
        let state = state.clone();
        let ctx = ctx.clone();
        running.spawn(async move {
            let prefix = format!("/tasks/{index}");
            let valid = parse_json::<serde_json::Map<String, Value>>(task.get().as_bytes())
                .map_err(|e| {
                    metrics::plan_outcome("unknown", "invalid");
                    e.prefixed(&prefix)
                })
                .and_then(|raw| ValidPlan::new(raw, &prefix));
            let result = match valid {
                Ok(valid) => plan_one(&state, &ctx, valid, &prefix).await,
                Err(e) => Err(e),
            };
            (index, result)
        });
    };
    for _ in 0..window {
        spawn_next(&mut running);
    }
    let mut results: Vec<Option<BatchResult>> = vec![None; count];
    while let Some(joined) = running.join_next().await {
        spawn_next(&mut running);
        let (index, result) =
            joined.map_err(|e| ApiError::Internal(format!("a batch task did not finish: {e}")))?;
        let entry = match result {
            Ok(plan) => BatchResult {
                index,
                status: 200,
                plan: Some(plan),
                problem: None,
            },
            Err(e) => {
                if matches!(e, ApiError::Internal(_)) {
                    tracing::error!(index, error = %e, "a batch task failed");
                }
                let problem = e.problem();
                BatchResult {
                    index,
                    status: problem.status,
                    plan: None,
                    problem: Some(problem),
                }
            }
        };
        if let Some(slot) = results.get_mut(index) {
            *slot = Some(entry);
        }
    }
    let results: Vec<BatchResult> = results.into_iter().flatten().collect();
    let succeeded = results.iter().filter(|r| r.status == 200).count();
    Ok(Json(BatchResponse {
        robot_id: ctx.id.to_string(),
        succeeded,
        failed: results.len() - succeeded,
        results,
    }))
}

/// List a robot's plans.
///
/// Newest first, without their samples.
#[utoipa::path(
    get,
    path = "/robots/{id}/plans",
    tag = "plans",
    params(("id" = String, Path, description = "Robot id"), ListParams),
    responses(
        (status = 200, description = "The robot's plans", body = PlanList),
        (status = 400, description = "Malformed path or query parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn list_plans(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiQuery(params): ApiQuery<ListParams>,
) -> Result<Json<PlanList>, ApiError> {
    let rid = path_id(&id)?;
    let limit = params.limit.unwrap_or(DEFAULT_LIST_LIMIT);
    if !(1..=MAX_LIST_LIMIT).contains(&limit) {
        return Err(ApiError::InvalidParameter(format!(
            "limit must be 1 to {MAX_LIST_LIMIT}, got {limit}"
        )));
    }
    let key = rid.clone();
    let records = state
        .store("list_plans", move |s| {
            if !s.robot_exists(&key)? {
                return Err(crate::store::StoreError::not_found("robot", &key));
            }
            let filter = ListFilter {
                limit: Some(limit),
                ..ListFilter::robot(&key)
            };
            s.list_plan_summaries(&filter)
        })
        .await?;
    Ok(Json(PlanList {
        robot_id: rid.to_string(),
        plans: records.iter().map(plan_summary).collect(),
    }))
}

/// The stored plan `plan_id` of robot `id` (404 when either does not exist).
async fn stored_plan(state: &AppState, id: &str, plan_id: String) -> Result<PlanRecord, ApiError> {
    let rid = path_id(id)?;
    let not_found = |plan_id: &str| ApiError::NotFound {
        what: "plan",
        id: plan_id.to_owned(),
    };
    let key = plan_id.clone();
    state
        .store("get_plan", move |s| s.get_plan(&key))
        .await?
        .filter(|p| p.robot_id == rid)
        .ok_or_else(|| not_found(&plan_id))
}

/// Read a stored plan.
///
/// The plan document `POST .../plans` returned, with its id, robot, dynamics and model
/// version.
#[utoipa::path(
    get,
    path = "/robots/{id}/plans/{plan_id}",
    tag = "plans",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("plan_id" = String, Path, description = "Plan id")
    ),
    responses(
        (status = 200, description = "The plan", body = PlanDocument),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or plan", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn get_plan(
    State(state): State<AppState>,
    ApiPath((id, plan_id)): ApiPath<(String, String)>,
) -> Result<Json<Value>, ApiError> {
    let record = stored_plan(&state, &id, plan_id).await?;
    document_view(&record).map(Json)
}

/// Delete a stored plan.
///
/// Answers 204 with no body; the robot and its other plans stay.
#[utoipa::path(
    delete,
    path = "/robots/{id}/plans/{plan_id}",
    tag = "plans",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("plan_id" = String, Path, description = "Plan id")
    ),
    responses(
        (status = 204, description = "Deleted"),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or plan", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn delete_plan(
    State(state): State<AppState>,
    ApiPath((id, plan_id)): ApiPath<(String, String)>,
) -> Result<axum::http::StatusCode, ApiError> {
    let record = stored_plan(&state, &id, plan_id).await?;
    let key = record.id.clone();
    if state
        .store("delete_plan", move |s| s.delete_plan(&key))
        .await?
    {
        Ok(axum::http::StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound {
            what: "plan",
            id: record.id,
        })
    }
}

/// The part of a stored plan the figure needs.
#[derive(Deserialize)]
struct PlotInput {
    duration_s: f64,
    polynomials: Vec<Vec<f64>>,
    energy_j: Option<f64>,
    #[serde(default)]
    energy_model: Option<Value>,
    #[serde(default)]
    dynamics: Option<String>,
}

/// The content type of a figure: `image/svg+xml`, or the same bytes as
/// `application/octet-stream` when `Accept` starts with it (for clients that type binary
/// bodies as files).
pub(super) fn figure_content_type(headers: &axum::http::HeaderMap) -> &'static str {
    if super::extract::first_accepted(headers, "application/octet-stream") {
        "application/octet-stream"
    } else {
        "image/svg+xml"
    }
}

/// The robot's joint names as its description gives them (empty where one has none, or for
/// every joint if the robot is gone), to label a figure's lines.
pub(super) async fn joint_names(
    state: &AppState,
    robot_id: crate::store::RobotId,
) -> Result<Vec<String>, ApiError> {
    Ok(state
        .store("get_robot", move |s| s.get_robot(&robot_id))
        .await?
        .map(|r| {
            r.spec
                .joints
                .iter()
                .map(|j| j.name.clone().unwrap_or_default())
                .collect()
        })
        .unwrap_or_default())
}

/// A plan's figure (SVG).
///
/// Joint positions, velocities and accelerations over time, one panel each, one line per joint
/// (named as in the robot's description). The body is `image/svg+xml`; a request whose
/// `Accept` starts with `application/octet-stream` gets the same bytes under that type (for
/// clients that type binary bodies as files).
#[utoipa::path(
    get,
    path = "/robots/{id}/plans/{plan_id}/plot.svg",
    tag = "plans",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("plan_id" = String, Path, description = "Plan id")
    ),
    responses(
        (status = 200, description = "The figure (SVG)",
         content((String = "image/svg+xml"), (Binary = "application/octet-stream"))),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or plan", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn plan_plot(
    State(state): State<AppState>,
    ApiPath((id, plan_id)): ApiPath<(String, String)>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let content_type = figure_content_type(&headers);
    let record = stored_plan(&state, &id, plan_id).await?;
    let names = joint_names(&state, record.robot_id.clone()).await?;
    let input: PlotInput = serde_json::from_value(record.plan)
        .map_err(|e| ApiError::Internal(format!("stored plan {}: {e}", record.id)))?;
    let svg = state
        .compute("plot", move |_| {
            let joints = input
                .polynomials
                .iter()
                .map(|c| JointPolynomial::from_coefficients(c))
                .collect::<Result<Vec<_>, _>>()
                .and_then(|joints| Trajectory::new(input.duration_s, joints))
                .map_err(|e| crate::plot::PlotError::InvalidTrajectory(e.to_string()))?;
            let model = input
                .energy_model
                .as_ref()
                .and_then(|m| m.get("name"))
                .and_then(Value::as_str)
                .unwrap_or("?");
            let caption = format!(
                "Energy-optimal plan: {:.3} s, {} ({model} energy model, {} dynamics)",
                input.duration_s,
                input
                    .energy_j
                    .map_or_else(|| "? J".to_owned(), |e| format!("{e:.3} J")),
                input.dynamics.as_deref().unwrap_or("?"),
            );
            crate::plot::trajectory_svg(&joints, &names, &caption)
        })
        .await?
        .map_err(|e| ApiError::Internal(format!("plot: {e}")))?;
    Ok(([(CONTENT_TYPE, content_type)], svg).into_response())
}

/// Samples per chunk of a streamed sample listing (one blocking computation each).
pub(super) const STREAM_CHUNK: usize = 1000;
/// The most samples one stream may hold (a day of motion at 1 kHz would not fit anyway).
pub const MAX_STREAM_SAMPLES: f64 = 10_000_000.0;

/// Query of `GET .../plans/{plan_id}/samples`.
#[derive(Debug, Clone, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct SamplesParams {
    /// The controller's tick, s, in [0.0001, 1]; default the plan's own `control_period_s`.
    pub control_period_s: Option<f64>,
    /// `csv` (default: header `t,q1..qN,qd1..qdN,qdd1..qdN,tau1..tauN,power`) or `ndjson`
    /// (one sample object per line).
    pub format: Option<String>,
}

/// One chunk of samples as CSV rows or NDJSON lines.
pub(super) fn format_samples(samples: &[planner::PlanSample], csv: bool) -> String {
    let mut out = String::with_capacity(samples.len() * 200);
    for s in samples {
        if csv {
            let mut row = vec![s.t.to_string()];
            for v in [&s.q, &s.qd, &s.qdd, &s.tau] {
                row.extend(v.iter().map(f64::to_string));
            }
            row.push(s.power.to_string());
            out += &row.join(",");
        } else {
            out += &serde_json::to_string(s).unwrap_or_default();
        }
        out.push('\n');
    }
    out
}

/// Stream a stored plan's samples.
///
/// On a controller's clock: `t, q, qd, qdd, tau, power` at every
/// tick `k * control_period_s` (and the end point, if the duration is not a whole number of
/// ticks; a plan made with that `control_period_s` ends exactly on a tick, at the goal at
/// rest). Torques come from the dynamics the plan was made with. The body is streamed in
/// chunks as it is computed: a long move is never built in memory first.
#[utoipa::path(
    get,
    path = "/robots/{id}/plans/{plan_id}/samples",
    tag = "plans",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("plan_id" = String, Path, description = "Plan id"),
        SamplesParams
    ),
    responses(
        (status = 200, description = "The samples, CSV or NDJSON, chunked",
         content((String = "text/csv"), (String = "application/x-ndjson"))),
        (status = 400, description = "Malformed path or query parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or plan", body = Problem,
         content_type = "application/problem+json"),
        (status = 409, description = "The plan's model is gone", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "A bad or missing control_period_s or format", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn plan_samples(
    State(state): State<AppState>,
    ApiPath((id, plan_id)): ApiPath<(String, String)>,
    ApiQuery(params): ApiQuery<SamplesParams>,
) -> Result<Response, ApiError> {
    let record = stored_plan(&state, &id, plan_id).await?;
    let plan: planner::Plan = serde_json::from_value(record.plan.clone())
        .map_err(|e| ApiError::Internal(format!("stored plan {}: {e}", record.id)))?;
    let invalid = |field: &str, detail: String| ApiError::InvalidField {
        detail,
        field: field.to_owned(),
    };
    let csv = match params.format.as_deref() {
        None | Some("csv") => true,
        Some("ndjson") => false,
        Some(other) => {
            return Err(invalid(
                "/format",
                format!("format: unknown format {other:?}: expected csv or ndjson"),
            ));
        }
    };
    let period = params
        .control_period_s
        .or(plan.control_period_s)
        .ok_or_else(|| {
            invalid(
                "/control_period_s",
                "control_period_s: is required (the plan was made without one)".to_owned(),
            )
        })?;
    if !(period.is_finite() && (planner::MIN_CONTROL_PERIOD..=1.0).contains(&period))
        || plan.duration_s / period > MAX_STREAM_SAMPLES
    {
        return Err(invalid(
            "/control_period_s",
            format!(
                "control_period_s: must be a number of seconds in [{}, 1] giving at most {} \
                 samples, got {period}",
                planner::MIN_CONTROL_PERIOD,
                MAX_STREAM_SAMPLES
            ),
        ));
    }
    let choice = match record.plan.get("dynamics").and_then(Value::as_str) {
        Some("known") => DynamicsChoice::Known,
        _ => DynamicsChoice::Model,
    };
    let version = record.plan.get("model_version").and_then(Value::as_i64);
    let ctx = RobotContext::load(&state, record.robot_id.clone()).await?;
    let resolved = resolve::resolve(&state, &ctx, choice, version, "").await?;
    let power = crate::energy::PowerModel::new(&ctx.robot, plan.energy_model)
        .map_err(|e| ApiError::Internal(format!("stored plan {}: {e}", record.id)))?;
    let traj = plan
        .trajectory()
        .map_err(|e| ApiError::Internal(format!("stored plan {}: {e}", record.id)))?;
    // The coefficients' round-off moves the last tick off the goal by about 1e-15 rad: the
    // goal the plan was made for (the chosen branch's, for a pose) puts it exactly there.
    let goal = match &plan.branches {
        Some(b) => b.compared.get(b.chosen).map(|p| p.goal.clone()),
        None => record
            .request
            .get("goal")
            .and_then(|g| serde_json::from_value::<Vec<f64>>(g.clone()).ok()),
    };
    let traj = match goal {
        Some(goal) => traj.with_goal(&goal),
        None => traj,
    };
    let n = traj.dof();
    let times = Arc::new(planner::sample_times(traj.duration, period));
    let work = Arc::new((traj, resolved.dynamics, power));
    let header = if csv {
        let mut cols = vec!["t".to_owned()];
        for prefix in ["q", "qd", "qdd", "tau"] {
            cols.extend((1..=n).map(|i| format!("{prefix}{i}")));
        }
        cols.push("power".to_owned());
        Some(cols.join(",") + "\n")
    } else {
        None
    };
    let stream = futures_util::stream::unfold((0usize, header), move |(start, header)| {
        let (times, work) = (times.clone(), work.clone());
        async move {
            if let Some(h) = header {
                return Some((Ok::<_, std::io::Error>(h), (start, None)));
            }
            if start >= times.len() {
                return None;
            }
            let end = (start + STREAM_CHUNK).min(times.len());
            let chunk = tokio::task::spawn_blocking(move || {
                let (traj, dynamics, power) = &*work;
                let samples =
                    planner::sample_at(traj, dynamics.as_ref(), power, &times[start..end]);
                format_samples(&samples, csv)
            })
            .await;
            match chunk {
                Ok(text) => Some((Ok(text), (end, None))),
                // Abort the body (the client sees an incomplete chunked response, never a
                // silently shortened one); the stream then ends.
                Err(e) => {
                    tracing::error!("streaming plan samples: {e}");
                    let failed = std::io::Error::other(e.to_string());
                    Some((Err(failed), (usize::MAX, None)))
                }
            }
        }
    });
    let content_type = if csv {
        "text/csv; charset=utf-8"
    } else {
        "application/x-ndjson"
    };
    Ok((
        [(CONTENT_TYPE, content_type)],
        axum::body::Body::from_stream(stream),
    )
        .into_response())
}
