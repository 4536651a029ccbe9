//! `/v1/robots`: register, list, read, replace and delete robot descriptions.
//!
//! The body of `POST` and `PUT` is an envelope `{"id": "<optional slug>", "robot": <RobotSpec>}`
//! rather than the bare document with an extra `id`: the document rejects unknown fields, and
//! keeping the service's id out of it lets the CLI and the API share one document format. The
//! core validates the document; a rejection is 422 with the field as a pointer under `/robot`.
//! The store keeps the normalised document (`Robot::to_spec`: joint names filled in, names
//! trimmed), which is what `GET` returns.

use axum::Json;
use axum::extract::State;
use axum::http::header::LOCATION;
use axum::http::{HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{ApiError, Problem, responses};
use super::extract::{ApiJson, ApiPath};
use crate::robot::{Robot, RobotSpec};
use crate::store::time::rfc3339;
use crate::store::{RobotId, RobotRecord, StoreError};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_robot, list_robots))
        .routes(routes!(get_robot, replace_robot, delete_robot))
}

/// How many numbered variants (`name-2`, `name-3`, ...) to try for an id made from a name.
const MAX_ID_SUFFIX: u32 = 1000;

/// A robot description to store.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RobotBody {
    /// The robot's id, a slug. On `POST`, optional: made from the name when absent (with a
    /// numeric suffix if that is taken). On `PUT`, optional but must equal the path's id.
    #[schema(pattern = "^[a-z0-9][a-z0-9-]{0,62}$", example = "food-robot-6dof")]
    pub id: Option<String>,
    /// The robot description document.
    pub robot: RobotSpec,
}

/// A stored robot.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct RobotView {
    #[schema(example = "food-robot-6dof")]
    pub id: String,
    /// The normalised description document.
    pub robot: RobotSpec,
    /// Number of joints.
    pub dof: usize,
    /// Whether the document carries masses and inertias (a simulator can run it).
    pub has_known_dynamics: bool,
    /// Version of the active identified model, `null` when none.
    pub active_model_version: Option<i64>,
    /// RFC 3339 UTC.
    pub created_at: String,
    /// RFC 3339 UTC.
    pub updated_at: String,
}

/// One robot in a listing.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct RobotSummary {
    #[schema(example = "food-robot-6dof")]
    pub id: String,
    pub name: String,
    pub dof: usize,
    pub has_known_dynamics: bool,
    pub active_model_version: Option<i64>,
    pub created_at: String,
    pub updated_at: String,
}

/// All robots, by id.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct RobotList {
    pub robots: Vec<RobotSummary>,
}

impl From<RobotRecord> for RobotView {
    fn from(r: RobotRecord) -> Self {
        Self {
            id: r.id.to_string(),
            dof: r.spec.joints.len(),
            has_known_dynamics: r.spec.known_dynamics.is_some(),
            robot: r.spec,
            active_model_version: r.active_model_version,
            created_at: rfc3339(r.created_at),
            updated_at: rfc3339(r.updated_at),
        }
    }
}

impl From<RobotRecord> for RobotSummary {
    fn from(r: RobotRecord) -> Self {
        Self {
            id: r.id.to_string(),
            name: r.spec.name.clone(),
            dof: r.spec.joints.len(),
            has_known_dynamics: r.spec.known_dynamics.is_some(),
            active_model_version: r.active_model_version,
            created_at: rfc3339(r.created_at),
            updated_at: rfc3339(r.updated_at),
        }
    }
}

/// Validates the document with the core and returns its normalised form.
fn validated(spec: RobotSpec) -> Result<RobotSpec, ApiError> {
    Robot::from_spec(spec)
        .map(|robot| robot.to_spec())
        .map_err(|e| ApiError::robot(&e, "/robot"))
}

fn body_id(id: &str) -> Result<RobotId, ApiError> {
    RobotId::parse(id).map_err(|e| ApiError::InvalidField {
        detail: format!("id: {e}"),
        field: "/id".to_owned(),
    })
}

/// A path id that is not a slug names no robot: 404, like any other unknown id.
pub(super) fn path_id(id: &str) -> Result<RobotId, ApiError> {
    RobotId::parse(id).map_err(|_| not_found(id))
}

pub(super) fn not_found(id: &str) -> ApiError {
    ApiError::NotFound {
        what: "robot",
        id: id.to_owned(),
    }
}

/// Register a robot.
///
/// Validates the description and stores it. Answers 201 with the stored robot and its
/// `Location`.
#[utoipa::path(
    post,
    path = "/robots",
    tag = "robots",
    request_body = RobotBody,
    responses(
        (status = 201, description = "Stored", body = RobotView,
         headers(("Location" = String, description = "The robot's URL"))),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 409, description = "The id is taken", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "Wrong shape or invalid value; `field` names it",
         body = Problem, content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn create_robot(
    State(state): State<AppState>,
    ApiJson(body): ApiJson<RobotBody>,
) -> Result<Response, ApiError> {
    let chosen = body.id.as_deref().map(body_id).transpose()?;
    let spec = validated(body.robot)?;
    let record = state
        .store("create_robot", move |store| match chosen {
            Some(id) => store.create_robot(&id, &spec),
            None => {
                let base = RobotId::from_name(&spec.name);
                let mut candidate = base.clone();
                for n in 2..=MAX_ID_SUFFIX + 1 {
                    match store.create_robot(&candidate, &spec) {
                        Err(StoreError::Conflict(_)) => candidate = base.with_suffix(n),
                        other => return other,
                    }
                }
                Err(StoreError::Conflict(format!(
                    "ids made from the name {:?} are all taken: choose an id",
                    spec.name
                )))
            }
        })
        .await?;
    let location = HeaderValue::try_from(format!("/v1/robots/{}", record.id))
        .map_err(|e| ApiError::Internal(format!("location header: {e}")))?;
    Ok((
        StatusCode::CREATED,
        [(LOCATION, location)],
        Json(RobotView::from(record)),
    )
        .into_response())
}

/// List robots.
///
/// Every registered robot's id, name, joint count, whether it has known dynamics, its active
/// model version and timestamps (not the descriptions: read one robot for that).
#[utoipa::path(
    get,
    path = "/robots",
    tag = "robots",
    responses(
        (status = 200, description = "All robots, by id", body = RobotList),
        responses::EveryCall
    )
)]
pub async fn list_robots(State(state): State<AppState>) -> Result<Json<RobotList>, ApiError> {
    let records = state.store("list_robots", |s| s.list_robots()).await?;
    Ok(Json(RobotList {
        robots: records.into_iter().map(RobotSummary::from).collect(),
    }))
}

/// Read a robot.
///
/// The robot's id, timestamps, active model version and its description as stored (normalised:
/// defaults filled in, quaternions normalised), the same document `POST` and `PUT` take.
#[utoipa::path(
    get,
    path = "/robots/{id}",
    tag = "robots",
    params(("id" = String, Path, description = "Robot id")),
    responses(
        (status = 200, description = "The robot", body = RobotView),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn get_robot(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<RobotView>, ApiError> {
    let rid = path_id(&id)?;
    state
        .store("get_robot", move |s| s.get_robot(&rid))
        .await?
        .map(|r| Json(RobotView::from(r)))
        .ok_or_else(|| not_found(&id))
}

/// Replace a robot's description.
///
/// Keeps the robot's models, plans and datasets. Models identified for the old description may
/// no longer fit it: re-identify after changing the kinematics.
#[utoipa::path(
    put,
    path = "/robots/{id}",
    tag = "robots",
    params(("id" = String, Path, description = "Robot id")),
    request_body = RobotBody,
    responses(
        (status = 200, description = "Replaced", body = RobotView),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "Wrong shape or invalid value; `field` names it",
         body = Problem, content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn replace_robot(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiJson(body): ApiJson<RobotBody>,
) -> Result<Json<RobotView>, ApiError> {
    let rid = path_id(&id)?;
    if let Some(given) = body.id.as_deref()
        && given != rid.as_str()
    {
        return Err(ApiError::InvalidField {
            detail: format!("id: {given:?} differs from the id in the path, {rid:?}"),
            field: "/id".to_owned(),
        });
    }
    let spec = validated(body.robot)?;
    let key = rid.clone();
    let record = state
        .store("replace_robot", move |s| s.replace_robot(&rid, &spec))
        .await
        .map_err(|e| match e {
            ApiError::NotFound { .. } => not_found(&id),
            other => other,
        })?;
    // The models themselves do not change, but a plan checks them against the new joints.
    state.models().invalidate_robot(&key);
    Ok(Json(RobotView::from(record)))
}

/// Delete a robot with its models, plans, datasets and jobs.
///
/// Everything stored for the robot goes with it; running jobs of the robot are cancelled.
/// Answers 204 with no body.
#[utoipa::path(
    delete,
    path = "/robots/{id}",
    tag = "robots",
    params(("id" = String, Path, description = "Robot id")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn delete_robot(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> Result<StatusCode, ApiError> {
    let rid = path_id(&id)?;
    let key = rid.clone();
    let deleted = state
        .store("delete_robot", move |s| s.delete_robot(&rid))
        .await?;
    // A robot registered again under this id restarts its model versions at 1.
    state.models().invalidate_robot(&key);
    if deleted {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(not_found(&id))
    }
}
