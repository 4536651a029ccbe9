//! `/v1/robots/{id}/cycles`: energy-optimal work cycles (waypoints, a takt, fly-by points and
//! payloads), stored like plans.
//!
//! The body of `POST .../cycles` is the planner's cycle document
//! ([`crate::planner::cycle::CycleSpec`], the same file `jouleplan cycle --cycle`
//! reads) plus the service's `dynamics` and `model_version`, as for plans. The answer is 200
//! with the cycle document ([`crate::planner::Cycle`]) plus `id`, `robot_id`,
//! `created_at`, `dynamics` and `model_version`; `GET .../cycles/{cycle_id}` returns the same.
//! A takt shorter than the ratings allow is 422 `infeasible` with `shortest_duration_s` (the
//! shortest feasible `cycle_time_s`, stopping at every waypoint) and the pointer
//! `/cycle_time_s`. A waypoint may be a tool pose (`{"pose": POSE}` instead of `{"q": [...]}`):
//! its inverse-kinematics branch is chosen for least estimated energy
//! ([`crate::planner::cycle::plan_cycle_task`]), and a pose out of reach is 422 `unreachable`
//! naming it (`/waypoints/2/pose`).

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::http::header::CONTENT_TYPE;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{ApiError, Binary, Problem, responses};
use super::extract::{ApiJson, ApiPath, ApiQuery};
use super::plans::{
    DEFAULT_LIST_LIMIT, ListParams, MAX_LIST_LIMIT, MAX_STREAM_SAMPLES, STREAM_CHUNK,
    SamplesParams, document_view, figure_content_type, format_samples, joint_names, store_document,
};
use super::resolve::{self, DynamicsChoice, RobotContext};
use super::robots::path_id;
use crate::planner::cycle::{self, Cycle, CycleSpec};
use crate::planner::{self, PlanError};
use crate::store::time::rfc3339;
use crate::store::{ListFilter, NewPlan, PlanRecord};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_cycle, list_cycles))
        .routes(routes!(get_cycle, delete_cycle))
        .routes(routes!(cycle_samples))
        .routes(routes!(cycle_plot))
}

/// A cycle request: the cycle document and the dynamics to plan with. Unknown members are
/// rejected.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct CycleBody {
    /// `model` (default): an identified model; `known`: the robot's known dynamics.
    #[serde(default)]
    pub dynamics: DynamicsChoice,
    /// The model version for `dynamics: model`; default the active one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_version: Option<i64>,
    #[serde(flatten)]
    pub cycle: CycleSpec,
}

impl CycleBody {
    /// The body from its members (the service's two and exactly a cycle document).
    fn parse(raw: serde_json::Map<String, Value>) -> Result<Self, ApiError> {
        let (dynamics, model_version, cycle) = resolve::split_body::<CycleSpec>(raw)?;
        Ok(Self {
            dynamics,
            model_version,
            cycle,
        })
    }
}

/// A cycle as the API returns it (and `GET .../cycles/{cycle_id}` reads back): the planner's
/// cycle document with the members the service adds.
// The handlers write these members into the stored JSON document; this type is their schema
// (the API tests check a cycle against it).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct CycleDocument {
    /// Absent when the cycle could not be stored (`stored: false`).
    #[schema(example = "cycle_0193c5a1f0e2_7f3a9c01d2e4b5a6")]
    pub id: Option<String>,
    #[schema(example = "food-robot-6dof")]
    pub robot_id: String,
    /// RFC 3339 UTC; absent when the cycle could not be stored.
    pub created_at: Option<String>,
    /// Whether the cycle was stored. `false` when the store could not take it (disk full,
    /// read-only): the cycle is returned all the same, without `id`, and `store_error` says
    /// why.
    pub stored: bool,
    /// Why the cycle was not stored (only with `stored: false`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub store_error: Option<String>,
    /// The dynamics the cycle was planned with.
    pub dynamics: DynamicsChoice,
    /// The model version used (`null` for known dynamics).
    pub model_version: Option<i64>,
    #[serde(flatten)]
    pub cycle: Cycle,
}

/// One stored cycle in a listing.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct CycleSummary {
    pub id: String,
    pub created_at: String,
    pub dynamics: Option<String>,
    pub model_version: Option<i64>,
    pub waypoints: usize,
    pub cycle_time_s: Option<f64>,
    pub energy_j: Option<f64>,
}

/// A robot's stored cycles, newest first.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct CycleList {
    pub robot_id: String,
    pub cycles: Vec<CycleSummary>,
}

fn cycle_error(err: &PlanError) -> ApiError {
    match ApiError::plan(err, "") {
        ApiError::Infeasible {
            detail,
            field: None,
            shortest_duration_s,
        } => ApiError::Infeasible {
            detail,
            field: Some("/cycle_time_s".to_owned()),
            shortest_duration_s,
        },
        other => other,
    }
}

/// Plan an energy-optimal work cycle.
///
/// Waypoints (2 to 32; `stop: false` for fly-by points), optional per-segment payloads and
/// durations, and a takt `cycle_time_s` shared among the segments for least energy. Plans with
/// the robot's active identified model (or `model_version`, or `dynamics: known`), stores the
/// cycle and returns it with its baselines (stopping at every point with an equal and with the
/// optimal split of the takt, the synchronised trapezoid per segment). CPU-bound: runs on the
/// plan workers.
#[utoipa::path(
    post,
    path = "/robots/{id}/cycles",
    tag = "cycles",
    params(("id" = String, Path, description = "Robot id")),
    request_body = CycleBody,
    responses(
        (status = 200, description = "Planned and stored: the cycle document with `id`, \
                                      `robot_id`, `created_at`, `dynamics`, `model_version`",
         body = CycleDocument),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 409, description = "`dynamics: model` but the robot has no active model",
         body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Wrong shape or invalid value (`field` names it); a takt \
                                      too short (`infeasible`, with `shortest_duration_s`); a \
                                      pose waypoint out of reach (`unreachable`, with \
                                      `distance_m`)",
         body = Problem, content_type = "application/problem+json"),
        (status = 503, description = "Not done within the request timeout", body = Problem,
         content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn create_cycle(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiJson(raw): ApiJson<serde_json::Map<String, Value>>,
) -> Result<Json<Value>, ApiError> {
    let rid = path_id(&id)?;
    // Parsed and checked in full before the robot is loaded, the model resolved or a worker
    // taken (the output samples' bound, planner::MAX_SAMPLES, included).
    let body = CycleBody::parse(raw)?;
    let task = body.cycle.to_task().map_err(|e| cycle_error(&e))?;
    let ctx = RobotContext::load(&state, rid).await?;
    let resolved = resolve::resolve(&state, &ctx, body.dynamics, body.model_version, "").await?;
    let robot = ctx.robot.clone();
    let model = resolved.dynamics.clone();
    let planned = state
        .compute("cycle", move |cancel| {
            cycle::plan_cycle_task(&robot, model.as_ref(), &task, Some(cancel))
        })
        .await?
        .map_err(|e| cycle_error(&e))?;
    let mut document = serde_json::to_value(&planned)
        .map_err(|e| ApiError::Internal(format!("cycle document: {e}")))?;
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
            .map_err(|e| ApiError::Internal(format!("cycle request: {e}")))?,
        plan: document,
    };
    store_document(&state, "insert_cycle", |s, row| s.insert_cycle(row), row)
        .await
        .map(Json)
}

/// List a robot's stored cycles.
///
/// Newest first, each with its dynamics, model version, waypoint count, takt and energy
/// (without samples).
#[utoipa::path(
    get,
    path = "/robots/{id}/cycles",
    tag = "cycles",
    params(("id" = String, Path, description = "Robot id"), ListParams),
    responses(
        (status = 200, description = "The robot's cycles", body = CycleList),
        (status = 400, description = "Malformed path or query parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn list_cycles(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiQuery(params): ApiQuery<ListParams>,
) -> Result<Json<CycleList>, ApiError> {
    let rid = path_id(&id)?;
    let limit = params.limit.unwrap_or(DEFAULT_LIST_LIMIT);
    if !(1..=MAX_LIST_LIMIT).contains(&limit) {
        return Err(ApiError::InvalidParameter(format!(
            "limit must be 1 to {MAX_LIST_LIMIT}, got {limit}"
        )));
    }
    let key = rid.clone();
    let records = state
        .store("list_cycles", move |s| {
            if !s.robot_exists(&key)? {
                return Err(crate::store::StoreError::not_found("robot", &key));
            }
            let filter = ListFilter {
                limit: Some(limit),
                ..ListFilter::robot(&key)
            };
            s.list_cycle_summaries(&filter)
        })
        .await?;
    let summary = |r: &PlanRecord| CycleSummary {
        id: r.id.clone(),
        created_at: rfc3339(r.created_at),
        dynamics: r
            .plan
            .get("dynamics")
            .and_then(Value::as_str)
            .map(str::to_owned),
        model_version: r.plan.get("model_version").and_then(Value::as_i64),
        waypoints: r
            .plan
            .get("waypoints")
            .and_then(Value::as_array)
            .map_or(0, Vec::len),
        cycle_time_s: r.plan.get("cycle_time_s").and_then(Value::as_f64),
        energy_j: r.plan.get("energy_j").and_then(Value::as_f64),
    };
    Ok(Json(CycleList {
        robot_id: rid.to_string(),
        cycles: records.iter().map(summary).collect(),
    }))
}

async fn stored_cycle(
    state: &AppState,
    id: &str,
    cycle_id: String,
) -> Result<PlanRecord, ApiError> {
    let rid = path_id(id)?;
    let key = cycle_id.clone();
    state
        .store("get_cycle", move |s| s.get_cycle(&key))
        .await?
        .filter(|p| p.robot_id == rid)
        .ok_or(ApiError::NotFound {
            what: "cycle",
            id: cycle_id,
        })
}

/// Read a stored cycle.
///
/// The cycle document `POST .../cycles` returned: segments, waypoints, energy, baselines and
/// the solver's report.
#[utoipa::path(
    get,
    path = "/robots/{id}/cycles/{cycle_id}",
    tag = "cycles",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("cycle_id" = String, Path, description = "Cycle id")
    ),
    responses(
        (status = 200, description = "The cycle document", body = CycleDocument),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or cycle", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn get_cycle(
    State(state): State<AppState>,
    ApiPath((id, cycle_id)): ApiPath<(String, String)>,
) -> Result<Json<Value>, ApiError> {
    let record = stored_cycle(&state, &id, cycle_id).await?;
    document_view(&record).map(Json)
}

/// Delete a stored cycle.
///
/// Answers 204 with no body; the robot and its other cycles and plans stay.
#[utoipa::path(
    delete,
    path = "/robots/{id}/cycles/{cycle_id}",
    tag = "cycles",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("cycle_id" = String, Path, description = "Cycle id")
    ),
    responses(
        (status = 204, description = "Deleted"),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or cycle", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn delete_cycle(
    State(state): State<AppState>,
    ApiPath((id, cycle_id)): ApiPath<(String, String)>,
) -> Result<axum::http::StatusCode, ApiError> {
    let record = stored_cycle(&state, &id, cycle_id).await?;
    let key = record.id.clone();
    if state
        .store("delete_cycle", move |s| s.delete_cycle(&key))
        .await?
    {
        Ok(axum::http::StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound {
            what: "cycle",
            id: record.id,
        })
    }
}

/// A cycle's figure (SVG).
///
/// Joint positions, velocities and accelerations over the whole takt, dwells included, one
/// panel each, one line per joint (named as in the robot's description), with a dashed line
/// where each segment starts and ends. The body is `image/svg+xml`; a request whose `Accept`
/// starts with `application/octet-stream` gets the same bytes under that type.
#[utoipa::path(
    get,
    path = "/robots/{id}/cycles/{cycle_id}/plot.svg",
    tag = "cycles",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("cycle_id" = String, Path, description = "Cycle id")
    ),
    responses(
        (status = 200, description = "The figure (SVG)",
         content((String = "image/svg+xml"), (Binary = "application/octet-stream"))),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or cycle", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn cycle_plot(
    State(state): State<AppState>,
    ApiPath((id, cycle_id)): ApiPath<(String, String)>,
    headers: axum::http::HeaderMap,
) -> Result<Response, ApiError> {
    let content_type = figure_content_type(&headers);
    let record = stored_cycle(&state, &id, cycle_id).await?;
    let planned: Cycle = serde_json::from_value(record.plan)
        .map_err(|e| ApiError::Internal(format!("stored cycle {}: {e}", record.id)))?;
    let names = joint_names(&state, record.robot_id.clone()).await?;
    let svg = state
        .compute("plot", move |_| crate::plot::cycle_svg(&planned, &names))
        .await?
        .map_err(|e| ApiError::Internal(format!("plot: {e}")))?;
    Ok(([(CONTENT_TYPE, content_type)], svg).into_response())
}

/// Stream a stored cycle's samples.
///
/// On a controller's clock across the whole cycle (dwells
/// included, at rest): `t, q, qd, qdd, tau, power` at every tick `k * control_period_s` from
/// the start of the cycle, and its end. Torques come from the dynamics the cycle was made with,
/// each segment with its payload. Chunked as it is computed.
#[utoipa::path(
    get,
    path = "/robots/{id}/cycles/{cycle_id}/samples",
    tag = "cycles",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("cycle_id" = String, Path, description = "Cycle id"),
        SamplesParams
    ),
    responses(
        (status = 200, description = "The samples, CSV or NDJSON, chunked",
         content((String = "text/csv"), (String = "application/x-ndjson"))),
        (status = 400, description = "Malformed path or query parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or cycle", body = Problem,
         content_type = "application/problem+json"),
        (status = 409, description = "The cycle's model is gone", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "A bad or missing control_period_s or format", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn cycle_samples(
    State(state): State<AppState>,
    ApiPath((id, cycle_id)): ApiPath<(String, String)>,
    ApiQuery(params): ApiQuery<SamplesParams>,
) -> Result<Response, ApiError> {
    let record = stored_cycle(&state, &id, cycle_id).await?;
    let planned: Cycle = serde_json::from_value(record.plan.clone())
        .map_err(|e| ApiError::Internal(format!("stored cycle {}: {e}", record.id)))?;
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
        .or(planned.control_period_s)
        .ok_or_else(|| {
            invalid(
                "/control_period_s",
                "control_period_s: is required (the cycle was made without one)".to_owned(),
            )
        })?;
    if !(period.is_finite() && (planner::MIN_CONTROL_PERIOD..=1.0).contains(&period))
        || planned.cycle_time_s / period > MAX_STREAM_SAMPLES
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
    let power = crate::energy::PowerModel::new(&ctx.robot, planned.energy_model)
        .map_err(|e| ApiError::Internal(format!("stored cycle {}: {e}", record.id)))?;
    let n = ctx.robot.dof();
    let times = Arc::new(planner::sample_times(planned.cycle_time_s, period));
    let work = Arc::new((ctx.robot.clone(), resolved.dynamics, power, planned));
    let header = csv.then(|| {
        let mut cols = vec!["t".to_owned()];
        for prefix in ["q", "qd", "qdd", "tau"] {
            cols.extend((1..=n).map(|i| format!("{prefix}{i}")));
        }
        cols.push("power".to_owned());
        cols.join(",") + "\n"
    });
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
                let (robot, dynamics, power, planned) = &*work;
                cycle::cycle_samples(robot, dynamics.as_ref(), power, planned, &times[start..end])
                    .map(|samples| format_samples(&samples, csv))
            })
            .await;
            match chunk {
                Ok(Ok(text)) => Some((Ok(text), (end, None))),
                Ok(Err(e)) => {
                    tracing::error!("streaming cycle samples: {e}");
                    Some((
                        Err(std::io::Error::other(e.to_string())),
                        (usize::MAX, None),
                    ))
                }
                Err(e) => {
                    tracing::error!("streaming cycle samples: {e}");
                    Some((
                        Err(std::io::Error::other(e.to_string())),
                        (usize::MAX, None),
                    ))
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
