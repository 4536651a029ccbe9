//! `/v1/jobs`: background training jobs - read, list, cancel and follow them live.
//!
//! Jobs are created by uploading a dataset (`POST /v1/robots/{id}/datasets`) or by asking to
//! train on a stored one (`POST /v1/robots/{id}/datasets/{dataset_id}/train`); both answer
//! `202 Accepted` with the [`JobView`] and `Location: /v1/jobs/{id}`. The
//! [`JobRunner`](crate::service::runner::JobRunner) executes them off the async runtime; this module only
//! shows them. `GET /v1/jobs/{id}/events` streams server-sent events: `status` (the job view,
//! first and when a worker takes the job), `progress` (one per optimiser iteration) and `end`
//! (the final job view), after which the stream closes.

use std::convert::Infallible;
use std::time::Duration;

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::http::header::{LOCATION, RETRY_AFTER};
use axum::http::{HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures_util::Stream;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::sync::broadcast;
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::AppState;
use super::error::{ApiError, Problem, responses};
use super::extract::ApiPath;
use crate::service::runner::{EnqueueError, JobEvent, JobProgress, JobSnapshot, TrainResult};
use crate::store::time::rfc3339;
use crate::store::{JobStatus, ListFilter, MAX_LIST, RobotId, StoreError};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(list_jobs))
        .routes(routes!(get_job, delete_job))
        .routes(routes!(cancel_job))
        .routes(routes!(job_events))
}

/// A background job.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct JobView {
    #[schema(example = "job_019b1a2b3c4d_5e6f7a8b9c0d1e2f")]
    pub id: String,
    #[schema(example = "food-robot-6dof")]
    pub robot_id: String,
    /// The dataset the job trains on.
    pub dataset_id: Option<String>,
    /// `train`.
    #[schema(example = "train")]
    pub kind: String,
    pub status: JobStatus,
    /// RFC 3339 UTC.
    pub enqueued_at: String,
    /// When a worker took the job (RFC 3339 UTC).
    pub started_at: Option<String>,
    /// When the job ended (RFC 3339 UTC).
    pub finished_at: Option<String>,
    /// A cancel was asked for (a running job stops within one optimiser iteration).
    pub cancel_requested: bool,
    /// How many times a worker has taken the job: 1 once it starts, more if it was run again
    /// (after a restart, or taken over from a replica that stopped renewing its lease).
    #[schema(example = 1)]
    pub attempt: i64,
    /// The worker that runs the job, or ran it last: `host:process id:random part` of its
    /// replica (`null` before a worker takes it).
    #[schema(example = "jouleplan-1:7:3f9a0c12")]
    pub runner: Option<String>,
    /// Until when the running job's lease holds (RFC 3339 UTC): its replica renews it every
    /// third of `--job-lease`; past it, another replica takes the job over. `null` unless
    /// running.
    pub lease_expires_at: Option<String>,
    /// `{"dataset_id", "training": {method, preset, seed, overrides...}, "activate",
    /// "on_restart"}`.
    #[schema(value_type = Object)]
    pub settings: Value,
    /// The latest progress report (`null` before the first).
    pub progress: Option<JobProgress>,
    /// The best error (RMSE, N*m) after the initial population and after each iteration.
    pub history: Vec<Option<f64>>,
    /// What a succeeded job produced.
    pub result: Option<TrainResult>,
    /// Why a job failed.
    pub error: Option<String>,
}

impl From<JobSnapshot> for JobView {
    fn from(s: JobSnapshot) -> Self {
        let r = s.record;
        Self {
            dataset_id: r
                .settings
                .get("dataset_id")
                .and_then(Value::as_str)
                .map(str::to_owned),
            id: r.id,
            robot_id: r.robot_id.to_string(),
            kind: r.kind,
            status: r.status,
            enqueued_at: rfc3339(r.created_at),
            started_at: r.started_at.map(rfc3339),
            finished_at: r.finished_at.map(rfc3339),
            cancel_requested: r.cancel_requested,
            attempt: r.attempt,
            runner: r.lease_owner,
            lease_expires_at: r.lease_expires_at.map(rfc3339),
            settings: r.settings,
            progress: s.progress,
            history: s.history,
            result: r.result.and_then(|v| serde_json::from_value(v).ok()),
            error: r.error,
        }
    }
}

/// Jobs, newest first.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct JobList {
    pub jobs: Vec<JobView>,
}

/// Filters of `GET /v1/jobs`.
#[derive(Debug, Clone, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct JobsQuery {
    /// Only this robot's jobs.
    pub robot_id: Option<String>,
    /// Only jobs in this status.
    #[param(value_type = Option<JobStatus>)]
    pub status: Option<JobStatus>,
    /// Only jobs of this kind (`train`).
    pub kind: Option<String>,
    /// At most this many (default 100, at most 1000).
    pub limit: Option<u32>,
}

/// The default page size of job listings.
const DEFAULT_LIMIT: u32 = 100;

/// An error response: problem details, sometimes with extra headers or members.
pub struct Rejection(Response);

impl From<ApiError> for Rejection {
    fn from(e: ApiError) -> Self {
        Self(e.into_response())
    }
}

impl From<Response> for Rejection {
    fn from(r: Response) -> Self {
        Self(r)
    }
}

impl From<EnqueueError> for Rejection {
    fn from(e: EnqueueError) -> Self {
        match e {
            EnqueueError::Store(e) => ApiError::from(e).into(),
            EnqueueError::QueueFull { limit, retry_after } => {
                let detail = format!(
                    "{limit} training jobs are queued, the most this service accepts: retry in \
                     about {} s (Retry-After), or cancel a queued job",
                    retry_after.as_secs()
                );
                let mut response =
                    ApiError::Http(StatusCode::TOO_MANY_REQUESTS, detail).into_response();
                response
                    .headers_mut()
                    .insert(RETRY_AFTER, HeaderValue::from(retry_after.as_secs()));
                Self(response)
            }
            EnqueueError::ShuttingDown => {
                ApiError::Unavailable("the service is shutting down".to_owned()).into()
            }
        }
    }
}

impl IntoResponse for Rejection {
    fn into_response(self) -> Response {
        self.0
    }
}

/// Runs blocking work (store calls through the job runner) on the blocking pool, inside the
/// request's tracing span.
pub(crate) async fn blocking<T, F>(op: &'static str, f: F) -> Result<T, ApiError>
where
    T: Send + 'static,
    F: FnOnce() -> Result<T, StoreError> + Send + 'static,
{
    let span = tracing::Span::current();
    match tokio::task::spawn_blocking(move || span.in_scope(f)).await {
        Ok(Ok(value)) => Ok(value),
        Ok(Err(e)) => {
            if let StoreError::Backend(cause) = &e {
                super::metrics::store_error(op);
                tracing::error!(op, %cause, "store call failed");
            }
            Err(e.into())
        }
        Err(join) => Err(ApiError::Internal(format!("{op} did not finish: {join}"))),
    }
}

/// `202 Accepted` (or `status`) with `Location: /v1/jobs/{id}` and `body`.
pub(crate) fn accepted(
    status: StatusCode,
    job_id: &str,
    body: impl Serialize,
) -> Result<Response, ApiError> {
    let location = HeaderValue::try_from(format!("/v1/jobs/{job_id}"))
        .map_err(|e| ApiError::Internal(format!("location header: {e}")))?;
    Ok((status, [(LOCATION, location)], Json(body)).into_response())
}

fn not_found(id: &str) -> ApiError {
    ApiError::NotFound {
        what: "job",
        id: id.to_owned(),
    }
}

/// List jobs.
///
/// Newest first, with their latest progress.
#[utoipa::path(
    get,
    path = "/jobs",
    tag = "jobs",
    params(JobsQuery),
    responses(
        (status = 200, description = "The jobs, newest first", body = JobList),
        (status = 400, description = "Malformed query parameter", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn list_jobs(
    State(state): State<AppState>,
    query: Result<Query<JobsQuery>, QueryRejection>,
) -> Result<Json<JobList>, ApiError> {
    let Query(query) = query.map_err(|e| ApiError::InvalidParameter(e.body_text()))?;
    let robot_id = query
        .robot_id
        .as_deref()
        .map(RobotId::parse)
        .transpose()
        .map_err(|e| ApiError::InvalidParameter(format!("robot_id: {e}")))?;
    let limit = query.limit.unwrap_or(DEFAULT_LIMIT);
    if !(1..=MAX_LIST).contains(&limit) {
        return Err(ApiError::InvalidParameter(format!(
            "limit: must be 1 to {MAX_LIST}, got {limit}"
        )));
    }
    let filter = ListFilter {
        robot_id,
        kind: query.kind,
        status: query.status,
        limit: Some(limit),
    };
    let runner = state.jobs_handle();
    let jobs = blocking("list_jobs", move || runner.list(&filter)).await?;
    Ok(Json(JobList {
        jobs: jobs.into_iter().map(JobView::from).collect(),
    }))
}

/// Read a job.
///
/// Status, settings, the latest progress (fresher than the store's while the job runs), the
/// best error per iteration, and the result or the error once it has ended.
#[utoipa::path(
    get,
    path = "/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, description = "The job", body = JobView),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such job", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn get_job(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<JobView>, ApiError> {
    let runner = state.jobs_handle();
    let key = id.clone();
    blocking("get_job", move || runner.get(&key))
        .await?
        .map(|s| Json(JobView::from(s)))
        .ok_or_else(|| not_found(&id))
}

async fn cancel(state: AppState, id: String) -> Result<Response, ApiError> {
    let runner = state.jobs_handle();
    let key = id.clone();
    let record = blocking("cancel_job", move || runner.cancel(&key))
        .await
        .map_err(|e| match e {
            ApiError::NotFound { .. } => not_found(&id),
            other => other,
        })?;
    let status = if record.status == JobStatus::Canceled {
        StatusCode::OK
    } else {
        StatusCode::ACCEPTED
    };
    Ok((
        status,
        Json(JobView::from(JobSnapshot::from_record(record))),
    )
        .into_response())
}

/// Cancel a job.
///
/// A queued job is canceled at once (200, status `canceled`); a running one is asked to stop
/// (202, `cancel_requested: true`) and ends `canceled` within one optimiser iteration. A job
/// that has already ended cannot be canceled (409).
#[utoipa::path(
    post,
    path = "/jobs/{id}/cancel",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, description = "The queued job is canceled", body = JobView),
        (status = 202, description = "The running job will stop within one iteration",
         body = JobView),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such job", body = Problem,
         content_type = "application/problem+json"),
        (status = 409, description = "The job has already ended", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn cancel_job(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> Result<Response, ApiError> {
    cancel(state, id).await
}

/// Cancel a job (same as `POST /v1/jobs/{id}/cancel`).
///
/// The job's record stays (with status `canceled`); jobs are removed with their robot.
#[utoipa::path(
    delete,
    path = "/jobs/{id}",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, description = "The queued job is canceled", body = JobView),
        (status = 202, description = "The running job will stop within one iteration",
         body = JobView),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such job", body = Problem,
         content_type = "application/problem+json"),
        (status = 409, description = "The job has already ended", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn delete_job(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> Result<Response, ApiError> {
    cancel(state, id).await
}

/// Where the event stream is.
enum Follow {
    /// The first event is still to send.
    Start(Event, Option<broadcast::Receiver<JobEvent>>),
    Following(broadcast::Receiver<JobEvent>),
    Done,
}

fn view_event(name: &'static str, view: JobView) -> Event {
    Event::default()
        .event(name)
        .json_data(view)
        .unwrap_or_else(|e| Event::default().event("error").data(e.to_string()))
}

fn progress_event(progress: &JobProgress) -> Event {
    Event::default()
        .event("progress")
        .json_data(progress)
        .unwrap_or_else(|e| Event::default().event("error").data(e.to_string()))
}

/// The next event of a job's stream, or `None` at its end.
async fn next_event(state: Follow) -> Option<(Result<Event, Infallible>, Follow)> {
    let mut rx = match state {
        Follow::Done => return None,
        Follow::Start(first, None) => return Some((Ok(first), Follow::Done)),
        Follow::Start(first, Some(rx)) => return Some((Ok(first), Follow::Following(rx))),
        Follow::Following(rx) => rx,
    };
    loop {
        match rx.recv().await {
            Ok(JobEvent::Progress(p)) => {
                return Some((Ok(progress_event(&p)), Follow::Following(rx)));
            }
            Ok(JobEvent::Started(record)) => {
                let view = JobView::from(JobSnapshot::from_record(record));
                return Some((Ok(view_event("status", view)), Follow::Following(rx)));
            }
            Ok(JobEvent::Finished(record)) => {
                let view = JobView::from(JobSnapshot::from_record(record));
                return Some((Ok(view_event("end", view)), Follow::Done));
            }
            // A slow client skips progress events; it still gets the end.
            Err(broadcast::error::RecvError::Lagged(_)) => {}
            Err(broadcast::error::RecvError::Closed) => return None,
        }
    }
}

/// Follow a job live (server-sent events).
///
/// `text/event-stream` with three event types, each with a JSON `data` line:
/// `status` (the job view: first, and again when a worker takes the job), `progress` (the
/// progress report, one per optimiser iteration) and `end` (the final job view, with the
/// result or the error), after which the stream closes. For a job that has already ended, the
/// stream is the `end` event alone. Try `curl -N /v1/jobs/{id}/events`.
#[utoipa::path(
    get,
    path = "/jobs/{id}/events",
    tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, description = "Server-sent events until the job ends", body = String,
         content_type = "text/event-stream",
         example = "event: progress\ndata: {\"iteration\":3,\"total\":30,\"best_error\":1.92,\
                    \"evaluations\":64,\"elapsed_s\":1.4,\"stage\":\"search\",\"eta_s\":12.6}\n\n"),
        (status = 400, description = "Malformed path parameter", body = Problem,
         content_type = "application/problem+json"),
        (status = 404, description = "No such job", body = Problem,
         content_type = "application/problem+json"),
        responses::EveryCall
    )
)]
pub async fn job_events(
    State(state): State<AppState>,
    ApiPath(id): ApiPath<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let runner = state.jobs_handle();
    let key = id.clone();
    let subscription = blocking("subscribe_job", move || runner.subscribe(&key))
        .await?
        .ok_or_else(|| not_found(&id))?;
    let view = JobView::from(subscription.snapshot);
    let start = match subscription.events {
        None => Follow::Start(view_event("end", view), None),
        Some(rx) => Follow::Start(view_event("status", view), Some(rx)),
    };
    let stream = futures_util::stream::unfold(start, next_event);
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}
