//! Operational endpoints: liveness, readiness, Prometheus metrics and the OpenAPI document.
//! None of them needs an API key.

use axum::body::Bytes;
use axum::extract::State;
use axum::http::header::CONTENT_TYPE;
use axum::response::IntoResponse;
use axum::{Extension, Json};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use super::error::{ApiError, Problem};
use super::{AppState, STORE_FAILURE_WINDOW};

pub(super) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
}

/// The answer of the health endpoints.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Health {
    /// `ok` (alive) or `ready` (store reachable).
    #[schema(example = "ok")]
    pub status: String,
    /// The service's version.
    #[schema(example = "0.1.0")]
    pub version: String,
}

/// Liveness: the process answers.
///
/// Always 200 while the process runs, with the service's version; it does not touch the
/// store (see `/readyz`). Never needs an API key.
#[utoipa::path(
    get,
    path = "/healthz",
    tag = "ops",
    responses((status = 200, description = "The service is alive", body = Health))
)]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok".to_owned(),
        version: env!("CARGO_PKG_VERSION").to_owned(),
    })
}

/// Readiness: the store answers and takes writes.
///
/// Not ready (503 `unavailable`, with `Retry-After`) when the store does not answer a read,
/// refuses a one-row write, or failed a call as unavailable (disk or size limit full,
/// read-only, failing) within the last 30 s: a larger write than the probe's can fail while
/// the probe succeeds.
#[utoipa::path(
    get,
    path = "/readyz",
    tag = "ops",
    responses(
        (status = 200, description = "The service can serve requests", body = Health),
        (status = 503, description = "The store does not answer or is not writable", body = Problem,
         content_type = "application/problem+json")
    )
)]
pub async fn readyz(State(state): State<AppState>) -> Result<Json<Health>, ApiError> {
    let not_ready = |detail: String| {
        tracing::warn!(%detail, "not ready");
        ApiError::Unavailable(detail)
    };
    if let Err(e) = state.store("ping", |s| s.ping()).await {
        return Err(not_ready(format!("the store does not answer: {e}")));
    }
    if let Err(e) = state.store("probe_write", |s| s.probe_write()).await {
        return Err(not_ready(format!("the store is not writable: {e}")));
    }
    if let Some((ago, cause)) = state.store_health().recent_failure(STORE_FAILURE_WINDOW) {
        return Err(not_ready(format!(
            "the store is not writable: a call failed {:.0} s ago ({cause})",
            ago.as_secs_f64()
        )));
    }
    Ok(Json(Health {
        status: "ready".to_owned(),
        version: env!("CARGO_PKG_VERSION").to_owned(),
    }))
}

/// Prometheus metrics.
///
/// The text exposition format: request counts and durations by route template and status,
/// store errors, panics, plans by dynamics and outcome, training-job gauges and counters.
/// Never needs an API key.
#[utoipa::path(
    get,
    path = "/metrics",
    tag = "ops",
    responses((status = 200, description = "Prometheus text format", body = String,
               content_type = "text/plain; version=0.0.4"))
)]
pub async fn metrics(State(state): State<AppState>) -> impl IntoResponse {
    state.metrics.run_upkeep();
    (
        [(CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")],
        state.metrics.render(),
    )
}

/// The OpenAPI document, rendered once when the app is built.
#[derive(Clone)]
pub(super) struct OpenApiDocument(pub Bytes);

pub(super) async fn openapi_document(
    Extension(OpenApiDocument(document)): Extension<OpenApiDocument>,
) -> impl IntoResponse {
    ([(CONTENT_TYPE, "application/json")], document)
}
