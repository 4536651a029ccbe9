//! `/v1/robots/{id}/datasets`: upload logged samples, read, download and delete them, and train
//! identifiers on them.
//!
//! An upload is CSV (`Content-Type: text/csv`, columns `t,q1..qN,qd1..qdN,qdd1..qdN,tau1..tauN`,
//! `qd`/`qdd` optional) or JSON (`application/json`, `{"samples": [{"t", "q", "qd", "qdd",
//! "tau"}, ...]}`), in the formats of the [`crate::dataset`] module, with the robot's
//! joint count. It is parsed completely before anything is stored: a malformed upload is 422
//! with problem details whose `detail` names the line and column, and extension members
//! `line`, `column` and `column_name` (CSV, 1-based), or `field` (a JSON pointer such as
//! `/samples/3/q/2`) and `sample` (JSON), or `line` and `column` (JSON syntax). The stored
//! dataset keeps the uploaded bytes verbatim and a summary (samples, time span, per-joint
//! ranges, where `qd` and `qdd` come from, fingerprint).
//!
//! Unless `?train=false`, the upload also queues a training job (query parameters `method`,
//! `preset`, `seed`, `population`, `iterations`, `patience`, `time_budget_s`, `activate`,
//! `on_restart`) and answers `202 Accepted` with the job and `Location: /v1/jobs/{id}`; with
//! `?train=false` it answers `201 Created` with the dataset. When the job queue is full the
//! upload is refused (429 with `Retry-After`) and nothing is stored.

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::QueryRejection;
use axum::extract::{FromRequest, Query, Request, State};
use axum::http::header::{ACCEPT, CONTENT_DISPOSITION, CONTENT_TYPE, LOCATION};
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{
    ApiError, Binary, MAX_DETAIL_BYTES, PROBLEM_JSON, Problem, display_bounded, responses,
};
use super::extract::{ApiJson, ApiPath, BodyLimit, parse_json};
use super::jobs::{JobView, Rejection, accepted, blocking};
use crate::dataset::{self, Dataset, DatasetError, Location};
use crate::identify::SplitKind;
use crate::identify::model::Method;
use crate::identify::pipeline::{Preset, TrainingRequest};
use crate::identify::{IdentifyError, quality};
use crate::service::runner::{self, DatasetSource, EnqueueError, JobSnapshot, OnRestart};
use crate::store::time::rfc3339;
use crate::store::{DatasetFormat, DatasetInfo, ListFilter, NewDataset, RobotId, StoreError};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(upload_dataset, list_datasets))
        .routes(routes!(get_dataset, delete_dataset))
        .routes(routes!(get_dataset_content))
        .routes(routes!(train_dataset))
}

/// A stored dataset (without its content).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct DatasetView {
    #[schema(example = "ds_019b1a2b3c4d_5e6f7a8b9c0d1e2f")]
    pub id: String,
    #[schema(example = "food-robot-6dof")]
    pub robot_id: String,
    /// How the content is stored (as uploaded): `csv` or `json`.
    #[schema(example = "csv")]
    pub format: String,
    /// Bytes of content.
    pub size: i64,
    /// RFC 3339 UTC.
    pub created_at: String,
    /// `samples`, `joints`, `time` (`start`, `end`, `duration`, `mean_period`, `min_period`,
    /// `max_period`, s), per-joint `q`, `qd`, `qdd`, `tau` ranges (`{min, max}`), `tau_std`,
    /// `qd_source` and `qdd_source` (`{"kind": "measured"}` or `{"kind":
    /// "finite_difference", "from": "q"}` for estimated derivatives), `derivatives` (the same
    /// in words) and `fingerprint`.
    #[schema(value_type = Object)]
    pub summary: Value,
}

impl From<DatasetInfo> for DatasetView {
    fn from(d: DatasetInfo) -> Self {
        Self {
            id: d.id,
            robot_id: d.robot_id.to_string(),
            format: d.format.as_str().to_owned(),
            size: d.size,
            created_at: rfc3339(d.created_at),
            summary: d.summary,
        }
    }
}

/// A robot's datasets, newest first.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct DatasetList {
    pub datasets: Vec<DatasetView>,
}

/// The answer to an upload that queued a training job: the job, and the stored dataset.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct UploadAccepted {
    #[serde(flatten)]
    pub job: JobView,
    pub dataset: DatasetView,
}

/// An identification method (see `identify`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum TrainingMethod {
    /// The physical model plus IWOA-trained RBF networks on its residual (the default).
    GreyBox,
    /// Multi-kernel RBF networks trained by IWOA (the paper's method).
    IwoaRbf,
    /// The same networks trained by plain WOA.
    WoaRbf,
    /// A multilayer perceptron trained by backpropagation.
    Bp,
    /// Classical linear-in-parameters least squares on the D-H kinematics (instant).
    Physical,
}

/// How a dataset is split into training, validation and test sets (0.8 / 0.1 / 0.1).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TrainingSplit {
    /// Contiguous blocks in record order (the default): validation and test come after the
    /// training data, so every choice made on validation sees extrapolation in time.
    Time,
    /// Rows shuffled with the seed (the paper's).
    Random,
}

/// A training budget preset.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TrainingPreset {
    /// Small: 16 whales, 30 iterations (about a minute on the 2000-sample reference data with
    /// one training thread).
    Default,
    /// The paper's `Q = 200`, `Tmax = 400`, `mu = 1.03`.
    Paper,
}

/// Query parameters of an upload.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct UploadQuery {
    /// Queue a training job on the upload (default `true`); `false` only stores it.
    pub train: Option<bool>,
    /// Identification method (default `grey-box`).
    #[param(value_type = Option<TrainingMethod>)]
    pub method: Option<Method>,
    /// How the dataset is split: `time` (default: contiguous blocks in record order) or
    /// `random` (shuffled with the seed, the paper's).
    #[param(value_type = Option<TrainingSplit>)]
    pub split: Option<SplitKind>,
    /// Budget preset (default `default`).
    #[param(value_type = Option<TrainingPreset>)]
    pub preset: Option<Preset>,
    /// Seed of the 0.8/0.1/0.1 split and of every random draw of training (default 0).
    pub seed: Option<u64>,
    /// Whales (RBF methods), overriding the preset.
    #[param(minimum = 1)]
    pub population: Option<usize>,
    /// Iterations (RBF methods) or epochs (BP), overriding the preset.
    #[param(minimum = 1)]
    pub iterations: Option<usize>,
    /// Stop after this many iterations without improvement.
    pub patience: Option<usize>,
    /// Wall-time budget, s.
    pub time_budget_s: Option<f64>,
    /// Make the trained model the robot's active one (default `true`).
    pub activate: Option<bool>,
    /// What to do if the service stops while the job runs: `requeue` (default) or `fail`.
    #[param(value_type = Option<OnRestart>)]
    pub on_restart: Option<OnRestart>,
}

impl UploadQuery {
    fn training(&self) -> TrainingRequest {
        TrainingRequest {
            method: self.method,
            split: self.split,
            preset: self.preset.unwrap_or_default(),
            seed: self.seed.unwrap_or(0),
            population: self.population,
            iterations: self.iterations,
            patience: self.patience,
            time_budget_s: self.time_budget_s,
            ..TrainingRequest::default()
        }
    }
}

/// How to download a dataset's content.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum DownloadFormat {
    Csv,
    Json,
}

/// Query parameters of `GET /v1/robots/{id}/datasets/{dataset_id}`.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct DatasetQuery {
    /// The content's format: `csv` or `json` (default: as uploaded).
    #[param(inline)]
    pub format: Option<DownloadFormat>,
}

/// The body of `POST /v1/robots/{id}/datasets/{dataset_id}/train`: a training request (every
/// member optional) plus `activate` and `on_restart`. Unknown members are rejected.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"method": "iwoa-rbf", "preset": "default", "seed": 7,
                          "population": 16, "iterations": 30, "activate": true}))]
pub struct TrainBody {
    /// Identification method (default `grey-box`).
    pub method: Option<TrainingMethod>,
    /// `time` (default) or `random`.
    pub split: Option<TrainingSplit>,
    /// Budget preset (default `default`).
    #[schema(nullable = false)]
    pub preset: Option<TrainingPreset>,
    /// Seed of the split and of every random draw of training (default 0).
    #[schema(nullable = false)]
    pub seed: Option<u64>,
    /// Whales (RBF methods).
    pub population: Option<usize>,
    /// Iteration budget (RBF methods) or epoch limit (BP).
    pub iterations: Option<usize>,
    /// Singer map parameter (IWOA).
    pub mu: Option<f64>,
    /// IWOA's learning-target schedule: `as_printed` or `normalised`.
    pub lambda_schedule: Option<crate::optim::iwoa::LambdaSchedule>,
    /// `hybrid` (default) or `full`.
    pub encoding: Option<crate::identify::train::Encoding>,
    /// Neuron counts `[M, C, G]` (upper bounds for hybrid, fixed for full).
    #[schema(min_items = 3, max_items = 3)]
    pub neurons: Option<Vec<usize>>,
    /// Coulomb-friction extension of the RBF model (default true).
    pub friction: Option<bool>,
    /// Hybrid: how `G^` is formed: `network` (default, one output per joint) or `potential`
    /// (the gradient of a scalar RBF network; `neurons` then defaults to `[64, 8, 480]`).
    pub gravity: Option<crate::identify::rbf::Gravity>,
    /// Hybrid: how `M^`'s neurons serve its entries: `chain` (default, grouped by the serial
    /// chain's structure) or `shared` (one layer for every entry, the paper's).
    pub mass: Option<crate::identify::rbf::Mass>,
    /// Hybrid: largest M network during the search (0 = the final size; default 24).
    pub search_m_neurons: Option<usize>,
    /// Hybrid: training samples each whale is fitted on during the search (0 = all; default
    /// 800).
    pub search_samples: Option<usize>,
    /// Stop after this many iterations without improvement.
    pub patience: Option<usize>,
    /// Full encoding: samples per fitness evaluation.
    pub batch_size: Option<usize>,
    /// Wall-time budget, s.
    pub time_budget_s: Option<f64>,
    /// Tie the RBF ridge's floor to the noise level (default: on for `grey-box`, off for
    /// `iwoa-rbf` and `woa-rbf`).
    pub noise_floor: Option<bool>,
    /// Make the trained model the robot's active one (default true).
    pub activate: Option<bool>,
    /// What to do if the service stops while the job runs: `requeue` (default) or `fail`.
    pub on_restart: Option<OnRestart>,
}

/// A path id that is not a slug names no robot: 404, like any other unknown id.
fn robot_id(id: &str) -> Result<RobotId, ApiError> {
    RobotId::parse(id).map_err(|_| robot_not_found(id))
}

fn robot_not_found(id: &str) -> ApiError {
    ApiError::NotFound {
        what: "robot",
        id: id.to_owned(),
    }
}

fn dataset_not_found(id: &str) -> ApiError {
    ApiError::NotFound {
        what: "dataset",
        id: id.to_owned(),
    }
}

fn query<T>(query: Result<Query<T>, QueryRejection>) -> Result<T, ApiError> {
    query
        .map(|Query(q)| q)
        .map_err(|e| ApiError::InvalidParameter(e.body_text()))
}

/// A training setting the identification rejects; `prefix` is where settings live (`/` in a
/// body, empty for query parameters).
fn setting_error(e: IdentifyError, in_body: bool) -> ApiError {
    match e {
        IdentifyError::InvalidSetting { name, reason } if in_body => ApiError::InvalidField {
            // `neurons[0]` is the JSON pointer `/neurons/0`.
            field: format!("/{}", name.replace('[', "/").replace(']', "")),
            detail: format!("{name}: {reason}"),
        },
        IdentifyError::InvalidSetting { name, reason } => {
            ApiError::InvalidParameter(format!("{name}: {reason}"))
        }
        other if in_body => ApiError::InvalidBody {
            detail: other.to_string(),
            field: None,
        },
        other => ApiError::InvalidParameter(other.to_string()),
    }
}

/// The upload's format from its content type; `None` for `application/octet-stream` (a file
/// of either format, told apart by [`sniff_format`]).
fn upload_format(headers: &HeaderMap) -> Result<Option<DatasetFormat>, ApiError> {
    const SEND: &str =
        "send the samples as text/csv, application/json or application/octet-stream (a file)";
    let Some(value) = headers.get(CONTENT_TYPE) else {
        return Err(ApiError::UnsupportedMediaType(format!(
            "the request has no Content-Type: {SEND}"
        )));
    };
    let text = value.to_str().unwrap_or("");
    let essence = text
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    match essence.as_str() {
        "text/csv" => Ok(Some(DatasetFormat::Csv)),
        "application/json" => Ok(Some(DatasetFormat::Json)),
        "application/octet-stream" => Ok(None),
        e if e.starts_with("application/") && e.ends_with("+json") => Ok(Some(DatasetFormat::Json)),
        _ => Err(ApiError::UnsupportedMediaType(format!(
            "Content-Type {text:?} is not supported: {SEND}"
        ))),
    }
}

/// The format of an uploaded file: JSON when its first character other than white space (or
/// a byte-order mark) is `{`, else CSV (a CSV header starts with a column name).
fn sniff_format(bytes: &[u8]) -> DatasetFormat {
    let bytes = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
    match bytes.iter().find(|b| !b.is_ascii_whitespace()) {
        Some(b'{') => DatasetFormat::Json,
        _ => DatasetFormat::Csv,
    }
}

async fn read_body(request: Request) -> Result<Bytes, ApiError> {
    let limit = request.extensions().get::<BodyLimit>().map(|l| l.0);
    Bytes::from_request(request, &())
        .await
        .map_err(|rejection| {
            if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::PayloadTooLarge { limit }
            } else {
                ApiError::InvalidBody {
                    detail: format!("the request body could not be read: {rejection}"),
                    field: None,
                }
            }
        })
}

/// A 422 problem for a rejected upload, with the place as extension members.
fn invalid_dataset(detail: String, members: Map<String, Value>) -> Response {
    let field = members
        .get("field")
        .and_then(Value::as_str)
        .map(str::to_owned);
    let problem = ApiError::InvalidBody { detail, field }.problem();
    let mut body = match serde_json::to_value(&problem) {
        Ok(Value::Object(map)) => map,
        _ => Map::new(),
    };
    for (k, v) in members {
        body.entry(k).or_insert(v);
    }
    let mut response =
        (StatusCode::UNPROCESSABLE_ENTITY, Json(Value::Object(body))).into_response();
    response
        .headers_mut()
        .insert(CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
    response
}

/// The extension members locating a dataset error.
fn location_members(e: &DatasetError) -> Map<String, Value> {
    let mut m = Map::new();
    let line = |m: &mut Map<String, Value>, line: usize| {
        m.insert("line".into(), line.into());
    };
    let at = match e {
        DatasetError::CsvSyntax { line: l, .. }
        | DatasetError::JointGap { line: l, .. }
        | DatasetError::MissingColumns { line: l, .. }
        | DatasetError::RaggedRow { line: l, .. }
        | DatasetError::BlankLine { line: l } => {
            line(&mut m, *l);
            None
        }
        DatasetError::TooManyColumns { line: l, .. } => {
            line(&mut m, *l);
            None
        }
        DatasetError::UnknownColumns {
            line: l, columns, ..
        } => {
            line(&mut m, *l);
            if let Some(c) = columns.first() {
                m.insert("column".into(), c.number.into());
                m.insert("column_name".into(), c.name.clone().into());
            }
            None
        }
        DatasetError::DuplicateColumn {
            line: l,
            name,
            second,
            ..
        } => {
            line(&mut m, *l);
            m.insert("column".into(), (*second).into());
            m.insert("column_name".into(), name.clone().into());
            None
        }
        DatasetError::Json {
            line: l, column, ..
        } => {
            line(&mut m, *l);
            m.insert("column".into(), (*column).into());
            None
        }
        DatasetError::MixedOptional { sample, field, .. } => {
            m.insert("field".into(), format!("/samples/{sample}/{field}").into());
            m.insert("sample".into(), (*sample).into());
            None
        }
        DatasetError::InconsistentJoints { at, .. }
        | DatasetError::JointCountMismatch { at, .. }
        | DatasetError::NoJoints { at }
        | DatasetError::EmptyValue { at }
        | DatasetError::InvalidNumber { at, .. }
        | DatasetError::NonFinite { at, .. }
        | DatasetError::DerivativeOverflow { at }
        | DatasetError::NonIncreasingTime { at, .. } => Some(at),
        _ => None,
    };
    match at {
        Some(Location::Csv { line: l, column }) => {
            line(&mut m, *l);
            if let Some(c) = column {
                m.insert("column".into(), c.number.into());
                m.insert("column_name".into(), c.name.clone().into());
            }
        }
        Some(Location::Json {
            sample,
            field,
            index,
        }) => {
            let pointer = match index {
                Some(i) => format!("/samples/{sample}/{field}/{i}"),
                None => format!("/samples/{sample}/{field}"),
            };
            m.insert("field".into(), pointer.into());
            m.insert("sample".into(), (*sample).into());
        }
        Some(Location::Sample { sample, .. }) => {
            m.insert("sample".into(), (*sample).into());
        }
        None => {}
    }
    m
}

/// Parses an upload with the robot's joint count; the 422 response on failure. Public for the
/// fuzz targets only (`fuzz/`).
#[doc(hidden)]
pub fn parse_upload(
    bytes: &[u8],
    format: DatasetFormat,
    joints: usize,
) -> Result<Dataset, Response> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let valid = &bytes[..e.valid_up_to()];
        let line = valid.iter().filter(|b| **b == b'\n').count() + 1;
        let column = valid.iter().rev().take_while(|b| **b != b'\n').count() + 1;
        let mut m = Map::new();
        m.insert("line".into(), line.into());
        m.insert("column".into(), column.into());
        invalid_dataset(
            format!("line {line}, column {column}: the body is not UTF-8 text"),
            m,
        )
    })?;
    let parsed = match format {
        DatasetFormat::Json => dataset::parse_json(text, Some(joints)),
        _ => dataset::parse_csv(text, Some(joints)),
    };
    parsed.map_err(|e| invalid_dataset(display_bounded(&e, MAX_DETAIL_BYTES), location_members(&e)))
}

/// Upload a dataset (and train on it).
///
/// The body is the samples as CSV (`text/csv`: a header `t,q1..qN,qd1..qdN,qdd1..qdN,tau1..tauN`
/// with `qd` and `qdd` optional - estimated by finite differences when absent - and one line
/// per sample) or JSON (`application/json`: `{"samples": [{"t": 0, "q": [...], "qd": [...],
/// "qdd": [...], "tau": [...]}, ...]}`), with the robot's joint count and at least 10 samples.
///
/// Unless `train=false`, a training job is queued with the settings of the query parameters:
/// 202 with the job (and the stored dataset) and `Location: /v1/jobs/{id}`; follow it with
/// `GET /v1/jobs/{id}/events`. With `train=false`: 201 with the dataset.
///
/// A file of either format can be sent as `application/octet-stream` (what generated clients
/// send for a file): it is JSON when its first character other than white space is `{`, else
/// CSV. `text/csv` is accepted as well (`curl --data-binary @data.csv -H 'content-type:
/// text/csv'`), the same as a CSV file sent as `application/octet-stream`.
///
/// A rejected upload stores nothing. 422 problems of a malformed upload name the place in
/// `detail` and in extension members: `line`, `column`, `column_name` (CSV), `field` and
/// `sample` (JSON), `line` and `column` (JSON syntax).
#[utoipa::path(
    post,
    path = "/robots/{id}/datasets",
    tag = "datasets",
    params(("id" = String, Path, description = "Robot id"), UploadQuery),
    request_body(
        description = "The samples: a CSV or JSON file (`application/octet-stream`; `text/csv` \
                       is accepted too), or the dataset JSON",
        content(
            (Binary = "application/octet-stream"),
            (Object = "application/json",
             example = json!({"samples": [{"t": 0, "q": [0.1, -0.2], "qd": [0, 0],
                                           "qdd": [0, 0], "tau": [1.5, -3.25]}]}))
        )
    ),
    responses(
        (status = 201, description = "Stored (`train=false`)", body = DatasetView,
         headers(("Location" = String, description = "The dataset's URL"))),
        (status = 202, description = "Stored, and a training job queued", body = UploadAccepted,
         headers(("Location" = String, description = "The job's URL"))),
        (status = 400, description = "Malformed query parameter or training setting",
         body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        (status = 413, description = "The body is too large", body = Problem,
         content_type = "application/problem+json"),
        (status = 415, description = "The body is not text/csv, application/json or \
                                      application/octet-stream",
         body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Malformed samples: `detail` names the line and column \
                                      (extension members `line`, `column`, `column_name`, or \
                                      `field` and `sample` for JSON)",
         body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "The job queue is full: retry after `Retry-After` seconds",
         body = Problem, content_type = "application/problem+json",
         headers(("Retry-After" = u64, description = "Seconds to wait"))),
        (status = 503, description = "The service is shutting down", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn upload_dataset(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
    params: Result<Query<UploadQuery>, QueryRejection>,
    request: Request,
) -> Result<Response, Rejection> {
    let rid = robot_id(&id)?;
    let params = query(params)?;
    let format = upload_format(request.headers())?;
    let train = params.train.unwrap_or(true);
    let training = params.training();
    if train {
        runner::validate_request(&training).map_err(|e| setting_error(e, false))?;
    }
    let body = read_body(request).await?;
    let format = format.unwrap_or_else(|| sniff_format(&body));
    let key = rid.clone();
    let robot = state
        .store("get_robot", move |s| s.get_robot(&key))
        .await?
        .ok_or_else(|| robot_not_found(&id))?;
    let joints = robot.spec.joints.len();
    let model = crate::robot::Robot::from_spec(robot.spec.clone()).ok();
    let method = training.method;
    let parsed = tokio::task::spawn_blocking(move || {
        parse_upload(&body, format, joints).map(|dataset| {
            // The dataset quality report (coverage, excitation, warnings) for the method that
            // will train on it (the default one when the upload only stores).
            let quality = model
                .as_ref()
                .and_then(|r| quality::assess_dataset(r, &dataset, method).ok());
            (dataset.summary(), quality, body)
        })
    })
    .await
    .map_err(|e| ApiError::Internal(format!("parsing the upload did not finish: {e}")))?;
    let (summary, quality, body) = parsed?;
    let mut summary = serde_json::to_value(&summary)
        .map_err(|e| ApiError::Internal(format!("dataset summary: {e}")))?;
    if let (Some(q), Value::Object(map)) = (quality, &mut summary) {
        map.insert(
            "quality".to_owned(),
            serde_json::to_value(&q)
                .map_err(|e| ApiError::Internal(format!("quality report: {e}")))?,
        );
    }
    let new = NewDataset {
        robot_id: rid.clone(),
        summary,
        format,
        content: body.to_vec(),
    };
    if !train {
        let info = state
            .store("insert_dataset", move |s| s.insert_dataset(&new))
            .await?;
        let location = HeaderValue::try_from(format!("/v1/robots/{rid}/datasets/{}", info.id))
            .map_err(|e| ApiError::Internal(format!("location header: {e}")))?;
        return Ok((
            StatusCode::CREATED,
            [(LOCATION, location)],
            Json(DatasetView::from(info)),
        )
            .into_response());
    }
    let runner = state.jobs_handle();
    let activate = params.activate.unwrap_or(true);
    let on_restart = params.on_restart.unwrap_or_default();
    let enqueued = tokio::task::spawn_blocking(move || {
        runner.enqueue_train(
            &rid,
            DatasetSource::New(new),
            training,
            activate,
            on_restart,
        )
    })
    .await
    .map_err(|e| ApiError::Internal(format!("enqueue did not finish: {e}")))??;
    let dataset = enqueued
        .dataset
        .ok_or_else(|| ApiError::Internal("the upload's dataset was not stored".to_owned()))?;
    let job_id = enqueued.job.id.clone();
    let body = UploadAccepted {
        job: JobView::from(JobSnapshot::from_record(enqueued.job)),
        dataset: DatasetView::from(dataset),
    };
    Ok(accepted(StatusCode::ACCEPTED, &job_id, body)?)
}

/// List a robot's datasets.
///
/// Newest first, with their summaries (not their content).
#[utoipa::path(
    get,
    path = "/robots/{id}/datasets",
    tag = "datasets",
    params(("id" = String, Path, description = "Robot id")),
    responses(
        (status = 200, description = "The robot's datasets, newest first", body = DatasetList),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn list_datasets(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<DatasetList>, ApiError> {
    let rid = robot_id(&id)?;
    let found = state
        .store("list_datasets", move |s| {
            if !s.robot_exists(&rid)? {
                return Ok(None);
            }
            s.list_datasets(&ListFilter::robot(&rid)).map(Some)
        })
        .await?
        .ok_or_else(|| robot_not_found(&id))?;
    Ok(Json(DatasetList {
        datasets: found.into_iter().map(DatasetView::from).collect(),
    }))
}

/// Whether the client asked for CSV through `Accept` (its first listed type).
fn accepts_csv(headers: &HeaderMap) -> bool {
    headers
        .get(ACCEPT)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(',').next())
        .map(|first| first.split(';').next().unwrap_or("").trim())
        .is_some_and(|essence| essence.eq_ignore_ascii_case("text/csv"))
}

/// Read a dataset's summary.
///
/// Samples, time span, per-joint ranges, where `qd` and `qdd` come from, fingerprint and the
/// quality report. The content is downloaded from `GET .../datasets/{dataset_id}/content`.
/// (Deprecated, still served for one release: `?format=csv|json` here, or an `Accept` starting
/// with `text/csv`, answers the content as `.../content` does.)
#[utoipa::path(
    get,
    path = "/robots/{id}/datasets/{dataset_id}",
    tag = "datasets",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("dataset_id" = String, Path, description = "Dataset id")
    ),
    responses(
        (status = 200, description = "The summary",
         content(
            (DatasetView = "application/json"),
            (String = "text/csv")
         )),
        (status = 400, description = "Malformed parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or dataset", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn get_dataset(
    State(state): State<AppState>,
    ApiPath((id, dataset_id)): ApiPath<(String, String)>,
    params: Result<Query<DatasetQuery>, QueryRejection>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let rid = robot_id(&id)?;
    let params = query(params)?;
    let download = params
        .format
        .or_else(|| accepts_csv(&headers).then_some(DownloadFormat::Csv));
    let key = dataset_id.clone();
    let record = state
        .store("get_dataset", move |s| s.get_dataset(&key))
        .await?
        .filter(|d| d.info.robot_id == rid)
        .ok_or_else(|| dataset_not_found(&dataset_id))?;
    match download {
        None => Ok(Json(DatasetView::from(record.info)).into_response()),
        Some(download) => content_response(record, Some(download)).await,
    }
}

/// Download a dataset's content.
///
/// In `format` (`csv` or `json`; default: the format it was uploaded in): the uploaded bytes
/// when the format is the one uploaded, else converted (derivatives that were estimated at
/// upload are then written out as columns). CSV is `text/csv`, JSON the dataset JSON as
/// `application/json`; generated clients get the text either way.
#[utoipa::path(
    get,
    path = "/robots/{id}/datasets/{dataset_id}/content",
    tag = "datasets",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("dataset_id" = String, Path, description = "Dataset id"),
        DatasetQuery
    ),
    responses(
        (status = 200, description = "The content, CSV or the dataset JSON",
         headers(("Content-Disposition" = String,
                  description = "`attachment; filename=\"<dataset id>.csv\"` (or `.json`)")),
         content((String = "text/csv"), (Object = "application/json"))),
        (status = 400, description = "Malformed parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or dataset", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn get_dataset_content(
    State(state): State<AppState>,
    ApiPath((id, dataset_id)): ApiPath<(String, String)>,
    params: Result<Query<DatasetQuery>, QueryRejection>,
) -> Result<Response, ApiError> {
    let rid = robot_id(&id)?;
    let params = query(params)?;
    let key = dataset_id.clone();
    let record = state
        .store("get_dataset", move |s| s.get_dataset(&key))
        .await?
        .filter(|d| d.info.robot_id == rid)
        .ok_or_else(|| dataset_not_found(&dataset_id))?;
    content_response(record, params.format).await
}

/// A stored dataset's content in `download` (default: as stored).
async fn content_response(
    record: crate::store::DatasetRecord,
    download: Option<DownloadFormat>,
) -> Result<Response, ApiError> {
    let stored_as = match record.info.format {
        DatasetFormat::Csv => Some(DownloadFormat::Csv),
        DatasetFormat::Json => Some(DownloadFormat::Json),
        _ => None,
    };
    let download = download.or(stored_as).unwrap_or(DownloadFormat::Csv);
    let (content_type, extension) = match download {
        DownloadFormat::Csv => ("text/csv; charset=utf-8", "csv"),
        DownloadFormat::Json => ("application/json", "json"),
    };
    let disposition = HeaderValue::try_from(format!(
        "attachment; filename=\"{}.{extension}\"",
        record.info.id
    ))
    .map_err(|e| ApiError::Internal(format!("content disposition: {e}")))?;
    let content = if stored_as == Some(download) {
        record.content
    } else {
        tokio::task::spawn_blocking(move || {
            let dataset = runner::parse_stored(&record, None).map_err(|e| {
                ApiError::Internal(format!(
                    "stored dataset {} is unreadable: {e}",
                    record.info.id
                ))
            })?;
            Ok::<_, ApiError>(match download {
                DownloadFormat::Csv => dataset::to_csv(&dataset),
                DownloadFormat::Json => dataset::to_json(&dataset),
            })
        })
        .await
        .map_err(|e| ApiError::Internal(format!("converting the dataset did not finish: {e}")))??
        .into_bytes()
    };
    Ok((
        [
            (CONTENT_TYPE, HeaderValue::from_static(content_type)),
            (CONTENT_DISPOSITION, disposition),
        ],
        content,
    )
        .into_response())
}

/// Delete a dataset.
///
/// Models trained on it stay. A dataset that a queued or running job needs cannot be deleted
/// (409): cancel the job first.
#[utoipa::path(
    delete,
    path = "/robots/{id}/datasets/{dataset_id}",
    tag = "datasets",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("dataset_id" = String, Path, description = "Dataset id")
    ),
    responses(
        (status = 204, description = "Deleted"),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or dataset", body = Problem,
         content_type = "application/problem+json"),
        (status = 409, description = "A queued or running job needs the dataset", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn delete_dataset(
    State(state): State<AppState>,
    ApiPath((id, dataset_id)): ApiPath<(String, String)>,
) -> Result<StatusCode, ApiError> {
    let rid = robot_id(&id)?;
    let runner = state.jobs_handle();
    let key = dataset_id.clone();
    if blocking("delete_dataset", move || runner.delete_dataset(&rid, &key)).await? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(dataset_not_found(&dataset_id))
    }
}

/// Splits a train body into the training request and `activate`, `on_restart`, and checks the
/// request. Public for the fuzz targets only (`fuzz/`).
#[doc(hidden)]
pub fn train_body(
    mut body: Map<String, Value>,
) -> Result<(TrainingRequest, bool, OnRestart), ApiError> {
    let activate = match body.remove("activate") {
        None | Some(Value::Null) => true,
        Some(Value::Bool(b)) => b,
        Some(other) => {
            return Err(ApiError::InvalidBody {
                detail: format!("activate: expected a boolean, got {other}"),
                field: Some("/activate".to_owned()),
            });
        }
    };
    let on_restart = match body.remove("on_restart") {
        None | Some(Value::Null) => OnRestart::default(),
        Some(value) => {
            serde_json::from_value(value.clone()).map_err(|_| ApiError::InvalidBody {
                detail: format!("on_restart: expected \"requeue\" or \"fail\", got {value}"),
                field: Some("/on_restart".to_owned()),
            })?
        }
    };
    let rest = serde_json::to_vec(&Value::Object(body))
        .map_err(|e| ApiError::Internal(format!("train body: {e}")))?;
    let training: TrainingRequest = parse_json(&rest)?;
    runner::validate_request(&training).map_err(|e| setting_error(e, true))?;
    Ok((training, activate, on_restart))
}

/// Train on a stored dataset.
///
/// Queues a training job on the dataset with the body's settings (all optional; `{}` trains
/// IWOA-RBF with the default preset and seed 0) and answers 202 with the job and its
/// `Location`. The new model becomes the robot's active one unless `activate` is false.
#[utoipa::path(
    post,
    path = "/robots/{id}/datasets/{dataset_id}/train",
    tag = "datasets",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("dataset_id" = String, Path, description = "Dataset id")
    ),
    request_body = TrainBody,
    responses(
        (status = 202, description = "A training job is queued", body = JobView,
         headers(("Location" = String, description = "The job's URL"))),
        (status = 400, description = "The body is not JSON", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such robot or dataset", body = Problem,
         content_type = "application/problem+json"),
        (status = 422, description = "Wrong shape or invalid setting; `field` names it",
         body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "The job queue is full: retry after `Retry-After` seconds",
         body = Problem, content_type = "application/problem+json",
         headers(("Retry-After" = u64, description = "Seconds to wait"))),
        (status = 503, description = "The service is shutting down", body = Problem,
         content_type = "application/problem+json"),
        responses::JsonBody,
        responses::EveryCall
    )
)]
pub async fn train_dataset(
    State(state): State<AppState>,
    ApiPath((id, dataset_id)): ApiPath<(String, String)>,
    ApiJson(body): ApiJson<Map<String, Value>>,
) -> Result<Response, Rejection> {
    let rid = robot_id(&id)?;
    let (training, activate, on_restart) = train_body(body)?;
    let runner = state.jobs_handle();
    let key = dataset_id.clone();
    let enqueued = tokio::task::spawn_blocking(move || {
        runner.enqueue_train(
            &rid,
            DatasetSource::Stored(key),
            training,
            activate,
            on_restart,
        )
    })
    .await
    .map_err(|e| ApiError::Internal(format!("enqueue did not finish: {e}")))?
    .map_err(|e| match e {
        EnqueueError::Store(StoreError::NotFound {
            what: "dataset", ..
        }) => Rejection::from(dataset_not_found(&dataset_id)),
        other => Rejection::from(other),
    })?;
    let job_id = enqueued.job.id.clone();
    let view = JobView::from(JobSnapshot::from_record(enqueued.job));
    Ok(accepted(StatusCode::ACCEPTED, &job_id, view)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The documented train body lists exactly the training request's members plus
    /// `activate` and `on_restart` (guards the schema against drift from the core's type).
    #[test]
    fn train_body_schema_matches_the_training_request() {
        use utoipa::PartialSchema;
        let schema = serde_json::to_value(TrainBody::schema()).unwrap();
        let mut documented: Vec<String> = schema["properties"]
            .as_object()
            .unwrap()
            .keys()
            .cloned()
            .collect();
        documented.sort();
        let request = serde_json::to_value(TrainingRequest::default()).unwrap();
        let mut expected: Vec<String> = request.as_object().unwrap().keys().cloned().collect();
        expected.extend(["activate".to_owned(), "on_restart".to_owned()]);
        expected.sort();
        assert_eq!(documented, expected);
    }

    #[test]
    fn train_body_takes_activate_and_on_restart_apart() {
        let body =
            serde_json::json!({"method": "physical", "activate": false, "on_restart": "fail"});
        let (request, activate, on_restart) =
            train_body(body.as_object().unwrap().clone()).unwrap();
        assert_eq!(request.method, Some(Method::Physical));
        assert!(!activate);
        assert_eq!(on_restart, OnRestart::Fail);
        let bad = serde_json::json!({"populaton": 4});
        let e = train_body(bad.as_object().unwrap().clone()).unwrap_err();
        assert_eq!(e.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let bad = serde_json::json!({"population": 0});
        let e = train_body(bad.as_object().unwrap().clone()).unwrap_err();
        assert_eq!(e.problem().field.as_deref(), Some("/population"), "{e:?}");
    }
}
