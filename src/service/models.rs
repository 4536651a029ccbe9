//! `/v1/robots/{id}/models`: a robot's identified dynamics models, by version.
//!
//! A model is a [`ModelDocument`] (the JSON that `jouleplan train` writes). `POST` imports one:
//! the body is the document itself, checked by the core (`ModelDocument` parsing and `check`)
//! and against the robot (same `dof`); it becomes the robot's next version (1, 2, ...; never
//! reused) and, unless `?activate=false`, its active model, the one plans and predictions use
//! by default. The text is stored verbatim, so `GET .../document` exports exactly the bytes that
//! were imported (or trained). Listings show each version's Table 2 row (train, validation and
//! test RMSE); `GET .../{version}` adds the full metrics (per joint, relative).
//!
//! Activation is an action, `POST .../{version}/activate` (200 with the model), rather than a
//! `PUT` of an `active` flag: exactly one version is active, so "deactivating" one has no
//! meaning of its own. Deleting the active version leaves the robot without an active model.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::http::header::{CONTENT_TYPE, LOCATION};
use axum::http::{HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{ApiError, Problem, responses};
use super::extract::{ApiPath, ApiQuery, JsonBytes, parse_json};
use super::robots::path_id;
use crate::identify::model::{FORMAT, ModelDocument, VERSION};
use crate::store::time::rfc3339;
use crate::store::{ModelInfo, NewModel, RobotId, StoreError};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(import_model, list_models))
        .routes(routes!(get_model, delete_model))
        .routes(routes!(export_model))
        .routes(routes!(activate_model))
}

/// The paper's Table 2 row: torque RMSE on the three parts of the split, N*m.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RmseRow {
    pub train: Option<f64>,
    pub validation: Option<f64>,
    pub test: Option<f64>,
}

/// One model version in a listing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ModelSummary {
    #[schema(example = 1)]
    pub version: i64,
    /// How it was identified: `iwoa-rbf`, `woa-rbf`, `bp` or `physical`.
    #[schema(example = "iwoa-rbf")]
    pub method: String,
    /// Whether plans and predictions use it by default.
    pub active: bool,
    /// RFC 3339 UTC.
    pub created_at: String,
    /// Size of the document, bytes.
    pub size_bytes: i64,
    /// RMSE over all joints and samples, N*m.
    pub rmse: RmseRow,
    /// Wall time of training, s.
    pub training_time_s: Option<f64>,
}

/// One model version with its full metrics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ModelView {
    #[schema(example = "food-robot-6dof")]
    pub robot_id: String,
    #[serde(flatten)]
    pub summary: ModelSummary,
    /// The document's metrics: for `train`, `validation` and `test`, `rmse`,
    /// `rmse_per_joint`, `relative` and `relative_per_joint` (RMSE over the torques' standard
    /// deviation); `training_time_s`.
    #[schema(value_type = Object)]
    pub metrics: Value,
}

/// A robot's models, newest version first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ModelList {
    pub robot_id: String,
    /// The active version, `null` when none.
    pub active_version: Option<i64>,
    pub models: Vec<ModelSummary>,
}

/// Options of an import.
#[derive(Debug, Clone, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct ImportParams {
    /// Make the imported model the active one (default `true`).
    pub activate: Option<bool>,
}

fn number(metrics: &Value, pointer: &str) -> Option<f64> {
    metrics.pointer(pointer).and_then(Value::as_f64)
}

impl From<&ModelInfo> for ModelSummary {
    fn from(m: &ModelInfo) -> Self {
        Self {
            version: m.version,
            method: m.method.clone(),
            active: m.active,
            created_at: rfc3339(m.created_at),
            size_bytes: m.size,
            rmse: RmseRow {
                train: number(&m.metrics, "/train/rmse"),
                validation: number(&m.metrics, "/validation/rmse"),
                test: number(&m.metrics, "/test/rmse"),
            },
            training_time_s: number(&m.metrics, "/training_time_s"),
        }
    }
}

impl From<ModelInfo> for ModelView {
    fn from(m: ModelInfo) -> Self {
        Self {
            robot_id: m.robot_id.to_string(),
            summary: ModelSummary::from(&m),
            metrics: m.metrics,
        }
    }
}

/// The row to store for a checked document: `text` verbatim, the metrics copied out of it.
pub fn new_model(
    robot_id: &RobotId,
    text: String,
    document: &ModelDocument,
    activate: bool,
) -> Result<NewModel, serde_json::Error> {
    Ok(NewModel {
        robot_id: robot_id.clone(),
        method: document.method.name().to_owned(),
        document: text,
        metrics: serde_json::to_value(&document.metrics)?,
        activate,
    })
}

/// Parses and checks a model document; errors name the field.
pub fn parse_document(bytes: &[u8]) -> Result<(String, ModelDocument), ApiError> {
    let text = std::str::from_utf8(bytes)
        .map_err(|e| ApiError::MalformedJson(format!("the request body is not UTF-8: {e}")))?;
    let document: ModelDocument = parse_json(bytes)?;
    document.check().map_err(|e| {
        let field = if document.format != FORMAT {
            "/format"
        } else if document.version != VERSION {
            "/version"
        } else if document.model.as_dynamics().dof() != document.dof {
            "/dof"
        } else {
            "/model"
        };
        ApiError::InvalidField {
            detail: e.to_string(),
            field: field.to_owned(),
        }
    })?;
    Ok((text.to_owned(), document))
}

/// A model version path parameter: an integer (one that is not is a 400, as for any other
/// malformed parameter; a number that names no version is a 404).
fn parse_version(text: &str) -> Result<i64, ApiError> {
    text.parse::<i64>().map_err(|_| {
        ApiError::InvalidParameter(format!(
            "version: must be an integer (a model version such as 1), got {:?}",
            crate::field::bounded(text.to_owned(), 64)
        ))
    })
}

pub(super) fn model_not_found(version: impl ToString) -> ApiError {
    ApiError::NotFound {
        what: "model version",
        id: version.to_string(),
    }
}

fn robot_not_found(rid: &RobotId) -> StoreError {
    StoreError::not_found("robot", rid)
}

/// Import a model document.
///
/// The body is a model document as written by `jouleplan train` (`format`
/// `jouleplan-model`, `version` 1). It is checked (schema, header, joint count against the
/// robot) and stored verbatim as the robot's next version; unless `activate=false` it becomes
/// the active model.
#[utoipa::path(
    post,
    path = "/robots/{id}/models",
    tag = "models",
    params(("id" = String, Path, description = "Robot id"), ImportParams),
    request_body(content = Object, description = "A model document (`jouleplan train -o`)",
                 content_type = "application/json"),
    responses(
        (status = 201, description = "Stored as the next version", body = ModelView,
         headers(("Location" = String, description = "The model's URL"))),
        (status = 400, description = "The body is not JSON, or a malformed query", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "Not a valid model document, or not for this robot's \
                                      joint count; `field` names the field",
         body = Problem, content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn import_model(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    ApiQuery(params): ApiQuery<ImportParams>,
    JsonBytes(bytes): JsonBytes,
) -> Result<Response, ApiError> {
    let rid = path_id(&id)?;
    let key = rid.clone();
    let robot = state
        .store("get_robot", move |s| {
            s.get_robot(&key)?.ok_or_else(|| robot_not_found(&key))
        })
        .await?;
    let (text, document) = state
        .compute("parse_model", move |_| parse_document(&bytes))
        .await??;
    let dof = robot.spec.joints.len();
    if document.dof != dof {
        return Err(ApiError::InvalidField {
            detail: format!(
                "dof: the model has {} joints, robot {rid} has {dof}",
                document.dof
            ),
            field: "/dof".to_owned(),
        });
    }
    let activate = params.activate.unwrap_or(true);
    let row = new_model(&rid, text, &document, activate)
        .map_err(|e| ApiError::Internal(format!("model metrics: {e}")))?;
    let generation = state.models().generation();
    let info = state
        .store("insert_model", move |s| s.insert_model(&row))
        .await?;
    // Parsed already: the first plan with this model need not parse it again.
    state
        .models()
        .insert(&rid, info.version, Arc::new(document), generation);
    let location = HeaderValue::try_from(format!("/v1/robots/{rid}/models/{}", info.version))
        .map_err(|e| ApiError::Internal(format!("location header: {e}")))?;
    Ok((
        StatusCode::CREATED,
        [(LOCATION, location)],
        Json(ModelView::from(info)),
    )
        .into_response())
}

/// List a robot's models.
///
/// Newest version first, each with its Table 2 row (RMSE on train, validation and test sets).
#[utoipa::path(
    get,
    path = "/robots/{id}/models",
    tag = "models",
    params(("id" = String, Path, description = "Robot id")),
    responses(
        (status = 200, description = "The robot's models", body = ModelList),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn list_models(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<ModelList>, ApiError> {
    let rid = path_id(&id)?;
    let key = rid.clone();
    let models = state
        .store("list_models", move |s| {
            if !s.robot_exists(&key)? {
                return Err(robot_not_found(&key));
            }
            s.list_models(&key)
        })
        .await?;
    Ok(Json(ModelList {
        robot_id: rid.to_string(),
        active_version: models.iter().find(|m| m.active).map(|m| m.version),
        models: models.iter().map(ModelSummary::from).collect(),
    }))
}

/// Looks up one model version of an existing robot.
async fn model_info(state: &AppState, id: &str, version: &str) -> Result<ModelInfo, ApiError> {
    let rid = path_id(id)?;
    let version = parse_version(version)?;
    state
        .store("get_model_info", move |s| {
            if !s.robot_exists(&rid)? {
                return Err(robot_not_found(&rid));
            }
            s.get_model_info(&rid, version)
        })
        .await?
        .ok_or_else(|| model_not_found(version))
}

/// Read a model's summary and metrics.
///
/// The version's method, active flag, creation time, size and its full metrics: RMSE per
/// joint and overall on the training, validation and test sets, absolute and relative.
#[utoipa::path(
    get,
    path = "/robots/{id}/models/{version}",
    tag = "models",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("version" = i64, Path, description = "Model version")
    ),
    responses(
        (status = 200, description = "The model", body = ModelView),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or model version", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn get_model(
    State(state): State<AppState>,
    ApiPath((id, version)): ApiPath<(String, String)>,
) -> Result<Json<ModelView>, ApiError> {
    Ok(Json(ModelView::from(
        model_info(&state, &id, &version).await?,
    )))
}

/// Export a model document.
///
/// The exact bytes that were imported or trained, as `application/json`: save it and
/// `jouleplan predict --model` or another service can use it.
#[utoipa::path(
    get,
    path = "/robots/{id}/models/{version}/document",
    tag = "models",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("version" = i64, Path, description = "Model version")
    ),
    responses(
        (status = 200, description = "The model document", body = Object,
         content_type = "application/json"),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or model version", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn export_model(
    State(state): State<AppState>,
    ApiPath((id, version)): ApiPath<(String, String)>,
) -> Result<Response, ApiError> {
    let rid = path_id(&id)?;
    let version = parse_version(&version)?;
    let record = state
        .store("get_model", move |s| {
            if !s.robot_exists(&rid)? {
                return Err(robot_not_found(&rid));
            }
            s.get_model(&rid, version)
        })
        .await?
        .ok_or_else(|| model_not_found(version))?;
    Ok(([(CONTENT_TYPE, "application/json")], record.document).into_response())
}

/// Make a model version the active one.
///
/// Plans and predictions without a `model_version` use the active model. Activating the active
/// version again changes nothing.
#[utoipa::path(
    post,
    path = "/robots/{id}/models/{version}/activate",
    tag = "models",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("version" = i64, Path, description = "Model version")
    ),
    responses(
        (status = 200, description = "Now the active model", body = ModelView),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or model version", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn activate_model(
    State(state): State<AppState>,
    ApiPath((id, version)): ApiPath<(String, String)>,
) -> Result<Json<ModelView>, ApiError> {
    let rid = path_id(&id)?;
    let version = parse_version(&version)?;
    let info = state
        .store("set_active_model", move |s| {
            if !s.robot_exists(&rid)? {
                return Err(robot_not_found(&rid));
            }
            s.set_active_model(&rid, version)
        })
        .await
        .map_err(|e| match e {
            ApiError::NotFound { what: "model", .. } => model_not_found(version),
            other => other,
        })?;
    Ok(Json(ModelView::from(info)))
}

/// Delete a model version.
///
/// Deleting the active version leaves the robot without an active model: plans with
/// `dynamics: model` then need a `model_version` or another activation.
#[utoipa::path(
    delete,
    path = "/robots/{id}/models/{version}",
    tag = "models",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("version" = i64, Path, description = "Model version")
    ),
    responses(
        (status = 204, description = "Deleted"),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or model version", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn delete_model(
    State(state): State<AppState>,
    ApiPath((id, version)): ApiPath<(String, String)>,
) -> Result<StatusCode, ApiError> {
    let rid = path_id(&id)?;
    let version = parse_version(&version)?;
    let key = rid.clone();
    let deleted = state
        .store("delete_model", move |s| {
            if !s.robot_exists(&key)? {
                return Err(robot_not_found(&key));
            }
            s.delete_model(&key, version)
        })
        .await?;
    state.models().invalidate_robot(&rid);
    if deleted {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(model_not_found(version))
    }
}
