//! The service's one error type, [`ApiError`], and its RFC 9457 problem-details rendering.
//!
//! Every error response of the service is `application/problem+json`:
//!
//! ```json
//! {"type": "urn:jouleplan:problem:invalid-field", "title": "Invalid field value", "status": 422,
//!  "detail": "joints[3].q_max: must be greater than q_min (0.5 rad), got 0.2 rad",
//!  "field": "/robot/joints/3/q_max"}
//! ```
//!
//! `type` is a URN naming the kind of problem (stable, for clients to branch on), or
//! `about:blank` for plain HTTP conditions (no such route, method not allowed); `field` is an
//! RFC 6901 JSON pointer into the request body when one field is at fault. Internal errors log
//! their cause and tell the client only that something failed, with the request id to quote.
//!
//! [`problem_for_plain_errors`] turns the few error responses produced outside the handlers
//! (axum's 404 and 405, tower-http's 413 and timeout) into the same format, so no plain-text
//! error ever leaves the service.

use axum::body::Body;
use axum::extract::Request;
use axum::http::header::{ALLOW, CONTENT_TYPE, RETRY_AFTER, WWW_AUTHENTICATE};
use axum::http::{HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::energy::EnergyError;
use crate::kinematics::KinematicsError;
use crate::planner::PlanError;
use crate::robot::RobotError;
use crate::store::StoreError;

/// The media type of every error body.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// The longest `detail` a problem carries, bytes: error messages quote the input they reject
/// (an unknown member's name, a path), and the input can be as large as the body limit.
pub const MAX_DETAIL_BYTES: usize = 2048;
/// The longest `field` pointer a problem carries, bytes.
pub const MAX_FIELD_BYTES: usize = 512;

/// Seconds a `503 unavailable` answer asks the client to wait (`Retry-After`).
pub const UNAVAILABLE_RETRY_AFTER_S: u64 = 5;

pub use crate::field::{bounded, display_bounded};

/// An RFC 9457 problem-details document: the body of every error response.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(example = json!({
    "type": "urn:jouleplan:problem:invalid-field",
    "title": "Invalid field value",
    "status": 422,
    "detail": "joints[3].q_max: must be greater than q_min (0.5 rad), got 0.2 rad",
    "field": "/robot/joints/3/q_max"
}))]
pub struct Problem {
    /// The kind of problem: `urn:jouleplan:problem:<name>` or `about:blank`. Names:
    /// `malformed-json`, `invalid-body`, `invalid-field`, `invalid-parameter`,
    /// `unsupported-media-type`, `payload-too-large`, `not-found`, `conflict`, `no-model`,
    /// `no-known-dynamics`, `infeasible`, `unreachable`, `unsupported-robot`, `unauthorized`,
    /// `timeout`, `unavailable`, `internal`.
    #[serde(rename = "type")]
    pub problem_type: String,
    /// A short summary of the kind of problem.
    pub title: String,
    /// The HTTP status code.
    pub status: u16,
    /// What went wrong in this occurrence, for a person.
    pub detail: String,
    /// The offending field of the request body, as an RFC 6901 JSON pointer (`/robot/joints/3/q_max`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// Extension member of `infeasible` problems: the shortest move time, s, that the joints'
    /// velocity and acceleration ratings allow from this start to this goal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shortest_duration_s: Option<f64>,
    /// Extension member of `unreachable` problems: by how far, m, the closest configuration
    /// the inverse-kinematics search found misses the pose's position.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance_m: Option<f64>,
    /// Extension member of `unreachable` problems: by how much, rad, that configuration misses
    /// the pose's orientation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub angle_rad: Option<f64>,
    /// Extension member of `unreachable` problems: that configuration, rad.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closest_q: Option<Vec<f64>>,
}

/// The schema of a binary body (`type: string`, `format: binary`): a file's bytes, which
/// generated clients type as a file.
#[derive(ToSchema)]
#[schema(value_type = String, format = Binary)]
pub struct Binary(pub Vec<u8>);

/// Why a request failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ApiError {
    /// The body is not JSON (syntax error, truncated, NaN, ...).
    #[error("{0}")]
    MalformedJson(String),
    /// The body is JSON but not of the expected shape (wrong type, unknown or missing field).
    #[error("{detail}")]
    InvalidBody {
        detail: String,
        field: Option<String>,
    },
    /// A field has a value the model rejects.
    #[error("{detail}")]
    InvalidField { detail: String, field: String },
    /// A path or query parameter is malformed.
    #[error("{0}")]
    InvalidParameter(String),
    /// The body is not `application/json`.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// The body exceeds the configured limit (bytes, when known).
    #[error("the request body is larger than the limit")]
    PayloadTooLarge { limit: Option<usize> },
    /// A resource does not exist.
    #[error("{what} {id:?} does not exist")]
    NotFound { what: &'static str, id: String },
    /// No route matches the path.
    #[error("no route {0}")]
    NoRoute(String),
    /// The route exists but not with this method.
    #[error("method {method} is not allowed here")]
    MethodNotAllowed {
        method: Method,
        allow: Option<HeaderValue>,
    },
    /// The request clashes with the current state (duplicate id, ...).
    #[error("{0}")]
    Conflict(String),
    /// The robot has no identified model to use (none active, or none at all).
    #[error("{0}")]
    NoModel(String),
    /// The request needs the robot's known dynamics (masses and inertias), which it lacks.
    #[error("{detail}")]
    NoKnownDynamics {
        detail: String,
        field: Option<String>,
    },
    /// No trajectory of the family meets the limits; `shortest_duration_s` says what would.
    #[error("{detail}")]
    Infeasible {
        detail: String,
        field: Option<String>,
        shortest_duration_s: Option<f64>,
    },
    /// No joint vector inside the limits reaches a pose (inverse kinematics).
    #[error("{detail}")]
    Unreachable {
        detail: String,
        field: Option<String>,
        distance_m: f64,
        angle_rad: f64,
        closest_q: Vec<f64>,
    },
    /// The robot does not support the operation (inverse kinematics of a robot that has not
    /// 6 joints).
    #[error("{0}")]
    UnsupportedRobot(String),
    /// Missing or wrong API key.
    #[error("{detail}")]
    Unauthorized { detail: String, invalid_token: bool },
    /// The request took longer than the configured timeout (seconds).
    #[error("the request did not complete within {0} s")]
    Timeout(f64),
    /// A dependency (the store) is not available.
    #[error("{0}")]
    Unavailable(String),
    /// Another HTTP error without a more specific kind.
    #[error("{1}")]
    Http(StatusCode, String),
    /// A bug or an infrastructure failure. The text is logged, never sent.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    /// The status code of this error.
    pub fn status(&self) -> StatusCode {
        match self {
            Self::MalformedJson(_) | Self::InvalidParameter(_) => StatusCode::BAD_REQUEST,
            Self::InvalidBody { .. }
            | Self::InvalidField { .. }
            | Self::NoKnownDynamics { .. }
            | Self::Infeasible { .. }
            | Self::Unreachable { .. }
            | Self::UnsupportedRobot(_) => StatusCode::UNPROCESSABLE_ENTITY,
            Self::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Self::PayloadTooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            Self::NotFound { .. } | Self::NoRoute(_) => StatusCode::NOT_FOUND,
            Self::MethodNotAllowed { .. } => StatusCode::METHOD_NOT_ALLOWED,
            Self::Conflict(_) | Self::NoModel(_) => StatusCode::CONFLICT,
            Self::Unauthorized { .. } => StatusCode::UNAUTHORIZED,
            Self::Timeout(_) | Self::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            Self::Http(status, _) => *status,
            Self::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The problem-details document of this error.
    pub fn problem(&self) -> Problem {
        let status = self.status();
        let (name, title) = match self {
            Self::MalformedJson(_) => ("malformed-json", "Malformed JSON"),
            Self::InvalidBody { .. } => ("invalid-body", "Request body does not match the schema"),
            Self::InvalidField { .. } => ("invalid-field", "Invalid field value"),
            Self::InvalidParameter(_) => ("invalid-parameter", "Invalid parameter"),
            Self::UnsupportedMediaType(_) => ("unsupported-media-type", "Unsupported media type"),
            Self::PayloadTooLarge { .. } => ("payload-too-large", "Request body too large"),
            Self::NotFound { .. } => ("not-found", "Resource not found"),
            Self::Conflict(_) => ("conflict", "Conflict"),
            Self::NoModel(_) => ("no-model", "No identified model"),
            Self::NoKnownDynamics { .. } => {
                ("no-known-dynamics", "The robot has no known dynamics")
            }
            Self::Infeasible { .. } => ("infeasible", "No feasible trajectory"),
            Self::Unreachable { .. } => ("unreachable", "The pose is unreachable"),
            Self::UnsupportedRobot(_) => (
                "unsupported-robot",
                "The robot does not support this operation",
            ),
            Self::Unauthorized { .. } => ("unauthorized", "Authentication required"),
            Self::Timeout(_) => ("timeout", "Request timed out"),
            Self::Unavailable(_) => ("unavailable", "Service unavailable"),
            Self::Internal(_) => ("internal", "Internal server error"),
            Self::NoRoute(_) | Self::MethodNotAllowed { .. } | Self::Http(..) => {
                ("", status.canonical_reason().unwrap_or("Error"))
            }
        };
        let problem_type = if name.is_empty() {
            "about:blank".to_owned()
        } else {
            format!("urn:jouleplan:problem:{name}")
        };
        let detail = match self {
            Self::PayloadTooLarge { limit: Some(limit) } => {
                format!("the request body is larger than the limit of {limit} bytes")
            }
            Self::NoRoute(path) => format!("no route matches {path}"),
            Self::MethodNotAllowed { method, allow } => match allow
                .as_ref()
                .and_then(|a| a.to_str().ok())
                .filter(|a| !a.is_empty())
            {
                Some(allow) => format!("method {method} is not allowed here; allowed: {allow}"),
                None => format!("method {method} is not allowed here"),
            },
            Self::Internal(_) => "an internal error occurred; quote the x-request-id response \
                                  header when reporting it"
                .to_owned(),
            other => other.to_string(),
        };
        let field = match self {
            Self::InvalidBody { field, .. }
            | Self::NoKnownDynamics { field, .. }
            | Self::Infeasible { field, .. }
            | Self::Unreachable { field, .. } => field.clone(),
            Self::InvalidField { field, .. } => Some(field.clone()),
            _ => None,
        };
        let shortest_duration_s = match self {
            Self::Infeasible {
                shortest_duration_s,
                ..
            } => *shortest_duration_s,
            _ => None,
        };
        let (distance_m, angle_rad, closest_q) = match self {
            Self::Unreachable {
                distance_m,
                angle_rad,
                closest_q,
                ..
            } => (Some(*distance_m), Some(*angle_rad), Some(closest_q.clone())),
            _ => (None, None, None),
        };
        Problem {
            problem_type,
            title: title.to_owned(),
            status: status.as_u16(),
            detail: bounded(detail, MAX_DETAIL_BYTES),
            field: field.map(|f| bounded(f, MAX_FIELD_BYTES)),
            shortest_duration_s,
            distance_m,
            angle_rad,
            closest_q,
        }
    }

    /// A robot document rejected by the core; `prefix` is the pointer of the document in the
    /// request body (`/robot`).
    pub fn robot(err: &RobotError, prefix: &str) -> Self {
        Self::InvalidField {
            detail: err.to_string(),
            field: format!("{prefix}{}", err.field().json_pointer()),
        }
    }

    /// This error with its field pointer put under `prefix` (a part of a larger body, such
    /// as one task of a batch: `/tasks/3`).
    pub fn prefixed(self, prefix: &str) -> Self {
        let under = |field: String| format!("{prefix}{field}");
        match self {
            Self::InvalidBody { detail, field } => Self::InvalidBody {
                detail,
                field: Some(under(field.unwrap_or_default())),
            },
            Self::InvalidField { detail, field } => Self::InvalidField {
                detail,
                field: under(field),
            },
            Self::NoKnownDynamics { detail, field } => Self::NoKnownDynamics {
                detail,
                field: field.map(under),
            },
            Self::Infeasible {
                detail,
                field,
                shortest_duration_s,
            } => Self::Infeasible {
                detail,
                field: field.map(under),
                shortest_duration_s,
            },
            Self::Unreachable {
                detail,
                field,
                distance_m,
                angle_rad,
                closest_q,
            } => Self::Unreachable {
                detail,
                field: field.map(under),
                distance_m,
                angle_rad,
                closest_q,
            },
            other => other,
        }
    }

    /// A planning error of the core; `prefix` is the pointer of the request in the body (empty
    /// for a single plan, `/tasks/3` in a batch).
    pub fn plan(err: &PlanError, prefix: &str) -> Self {
        match err {
            PlanError::Invalid { field, reason } => Self::InvalidField {
                detail: format!("{field}: {reason}"),
                field: format!("{prefix}{}", field.json_pointer()),
            },
            PlanError::Infeasible {
                reason,
                shortest_duration_s,
            } => Self::Infeasible {
                detail: reason.clone(),
                field: None,
                shortest_duration_s: *shortest_duration_s,
            },
            PlanError::Energy(e) => {
                let field = match e {
                    EnergyError::Regeneration(_) => "/regeneration",
                    _ => "/energy_model",
                };
                Self::InvalidField {
                    detail: e.to_string(),
                    field: format!("{prefix}{field}"),
                }
            }
            // Only a request whose client went away (or timed out) is cancelled.
            PlanError::Cancelled => Self::Unavailable("planning was cancelled".to_owned()),
            PlanError::Unreachable {
                field,
                distance_m,
                angle_rad,
                closest_q,
            } => Self::Unreachable {
                detail: err.to_string(),
                field: Some(format!("{prefix}{}", field.json_pointer())),
                distance_m: *distance_m,
                angle_rad: *angle_rad,
                closest_q: closest_q.clone(),
            },
        }
    }

    /// A kinematics error of the core; `prefix` is the pointer of the request in the body, and
    /// `pose` the pointer of the pose an unreachable error is about.
    pub fn kinematics(err: &KinematicsError, prefix: &str, pose: &str) -> Self {
        match err {
            KinematicsError::Invalid { field, reason } => Self::InvalidField {
                detail: format!("{field}: {reason}"),
                field: format!("{prefix}{}", field.json_pointer()),
            },
            KinematicsError::Unsupported(detail) => Self::UnsupportedRobot(detail.clone()),
            KinematicsError::Unreachable {
                distance_m,
                angle_rad,
                closest_q,
            } => Self::Unreachable {
                detail: err.to_string(),
                field: Some(format!("{prefix}{pose}")),
                distance_m: *distance_m,
                angle_rad: *angle_rad,
                closest_q: closest_q.clone(),
            },
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound { what, id } => Self::NotFound { what, id },
            StoreError::Conflict(detail) => Self::Conflict(detail),
            StoreError::Unavailable(cause) => Self::Unavailable(format!(
                "the store cannot take the request now ({cause}); retry later"
            )),
            StoreError::Backend(cause) => Self::Internal(cause),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        if let Self::Internal(cause) = &self {
            tracing::error!(%cause, "internal error");
        } else if status.is_server_error() {
            tracing::warn!(error = %self, "request failed");
        }
        let body = serde_json::to_vec(&self.problem()).unwrap_or_else(|_| {
            br#"{"type":"about:blank","title":"Error","status":500,"detail":"error"}"#.to_vec()
        });
        let mut response = (status, body).into_response();
        let headers = response.headers_mut();
        headers.insert(CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        match self {
            Self::Unauthorized { invalid_token, .. } => {
                let value = if invalid_token {
                    r#"Bearer realm="jouleplan", error="invalid_token""#
                } else {
                    r#"Bearer realm="jouleplan""#
                };
                headers.insert(WWW_AUTHENTICATE, HeaderValue::from_static(value));
            }
            Self::MethodNotAllowed {
                allow: Some(allow), ..
            } => {
                headers.insert(ALLOW, allow);
            }
            Self::Unavailable(_) => {
                headers.insert(RETRY_AFTER, HeaderValue::from(UNAVAILABLE_RETRY_AFTER_S));
            }
            _ => {}
        }
        response
    }
}

/// What [`problem_for_plain_errors`] needs to word its details.
#[derive(Debug, Clone, Copy)]
pub struct PlainErrorContext {
    pub body_limit: usize,
    pub timeout_secs: f64,
}

/// Middleware: rewrites error responses that are not problem details yet (axum's 404 and 405,
/// tower-http's 413 and timeout, anything else) into problem details.
pub async fn problem_for_plain_errors(
    context: PlainErrorContext,
    request: Request,
    next: Next,
) -> Response {
    let method = request.method().clone();
    let path = request.uri().path().to_owned();
    let response = next.run(request).await;
    let status = response.status();
    if !(status.is_client_error() || status.is_server_error()) || is_problem(&response) {
        return response;
    }
    let error = match status {
        StatusCode::NOT_FOUND => ApiError::NoRoute(path),
        StatusCode::METHOD_NOT_ALLOWED => ApiError::MethodNotAllowed {
            method,
            allow: response.headers().get(ALLOW).cloned(),
        },
        StatusCode::PAYLOAD_TOO_LARGE => ApiError::PayloadTooLarge {
            limit: Some(context.body_limit),
        },
        // The only plain 503 is tower-http's timeout response.
        StatusCode::SERVICE_UNAVAILABLE => ApiError::Timeout(context.timeout_secs),
        other => ApiError::Http(
            other,
            other
                .canonical_reason()
                .unwrap_or("the request failed")
                .to_lowercase(),
        ),
    };
    let mut rewritten = error.into_response();
    // Keep the headers the original carried (request id, Allow, ...), except its body's.
    for (name, value) in response.headers() {
        if name != CONTENT_TYPE && name != axum::http::header::CONTENT_LENGTH {
            rewritten
                .headers_mut()
                .entry(name)
                .or_insert_with(|| value.clone());
        }
    }
    rewritten
}

fn is_problem(response: &Response) -> bool {
    response
        .headers()
        .get(CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with(PROBLEM_JSON))
}

/// The response for a handler that panicked (tower-http `CatchPanicLayer`).
pub fn panic_response(panic: Box<dyn std::any::Any + Send + 'static>) -> Response<Body> {
    let message = panic
        .downcast_ref::<&str>()
        .map(|s| (*s).to_owned())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(non-text panic payload)".to_owned());
    metrics::counter!("http_panics_total").increment(1);
    ApiError::Internal(format!("handler panicked: {message}")).into_response()
}

/// OpenAPI problem responses shared by many operations, listed in a handler's
/// `#[utoipa::path(responses(...))]` beside its own.
pub mod responses {
    use std::collections::BTreeMap;

    use utoipa::openapi::{ContentBuilder, Ref, RefOr, Response, ResponseBuilder};

    use super::{PROBLEM_JSON, Problem, ToSchema};

    /// `(status, description)` pairs as problem-details responses.
    fn problems(list: &[(u16, &str)]) -> BTreeMap<String, RefOr<Response>> {
        list.iter()
            .map(|&(status, description)| {
                let content = ContentBuilder::new()
                    .schema(Some(Ref::from_schema_name(<Problem as ToSchema>::name())))
                    .build();
                let response = ResponseBuilder::new()
                    .description(description)
                    .content(PROBLEM_JSON, content)
                    .build();
                (status.to_string(), RefOr::T(response))
            })
            .collect()
    }

    /// What every `/v1` call can answer: 401 (API keys configured, none or a wrong one sent)
    /// and 500.
    pub struct EveryCall;

    impl utoipa::IntoResponses for EveryCall {
        fn responses() -> BTreeMap<String, RefOr<Response>> {
            problems(&[(401, "Missing or invalid API key"), (500, "Internal error")])
        }
    }

    /// What every call with a JSON body can answer: 413 and 415.
    pub struct JsonBody;

    impl utoipa::IntoResponses for JsonBody {
        fn responses() -> BTreeMap<String, RefOr<Response>> {
            problems(&[
                (413, "The body is too large"),
                (415, "The body is not application/json"),
            ])
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounded_keeps_short_text_and_cuts_long_text_on_a_character_boundary() {
        assert_eq!(bounded("short".to_owned(), 64), "short");
        let long = "é".repeat(10_000);
        let cut = bounded(long.clone(), MAX_DETAIL_BYTES);
        assert!(cut.len() <= MAX_DETAIL_BYTES, "{}", cut.len());
        assert!(cut.ends_with("more bytes)"), "{cut}");
        let kept = cut.split("... (").next().unwrap_or_default();
        assert!(long.starts_with(kept));
        let more: usize = cut
            .rsplit("... (")
            .next()
            .and_then(|t| t.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or(0);
        assert_eq!(kept.len() + more, long.len());
    }

    #[test]
    fn display_bounded_agrees_with_bounded_and_keeps_a_prefix() {
        for text in ["", "short", &"ab".repeat(5000), &"é€".repeat(3000)] {
            assert_eq!(display_bounded(&text, 100), bounded(text.to_owned(), 100));
        }
        let pieces = format!("{}{}{}", "x".repeat(90), "é".repeat(10), "y".repeat(500));
        let cut = display_bounded(
            &format_args!("{}{}{}", "x".repeat(90), "é".repeat(10), "y".repeat(500)),
            100,
        );
        assert_eq!(cut, bounded(pieces, 100));
    }

    #[test]
    fn a_problem_never_repeats_more_than_its_bounds_of_the_input() {
        let key = "k".repeat(1_000_000);
        let error = ApiError::InvalidBody {
            detail: format!("unknown field `{key}`"),
            field: Some(format!("/{key}")),
        };
        let problem = error.problem();
        assert!(problem.detail.len() <= MAX_DETAIL_BYTES);
        assert!(problem.detail.starts_with("unknown field `kkk"));
        let field = problem.field.unwrap_or_default();
        assert!(
            field.len() <= MAX_FIELD_BYTES && field.starts_with("/kkk"),
            "{field}"
        );
    }

    #[test]
    fn a_store_that_cannot_take_a_write_is_503_with_retry_after() {
        let error = ApiError::from(StoreError::Unavailable(
            "database or disk is full".to_owned(),
        ));
        assert_eq!(error.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert!(error.to_string().contains("database or disk is full"));
        let response = error.into_response();
        assert_eq!(
            response.headers().get(RETRY_AFTER),
            Some(&HeaderValue::from(UNAVAILABLE_RETRY_AFTER_S))
        );
    }
}
