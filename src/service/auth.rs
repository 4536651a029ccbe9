//! API-key access control for `/v1`.
//!
//! When the service is configured with API keys, every `/v1` request must carry
//! `Authorization: Bearer <key>` with one of them; otherwise it gets 401 problem details and a
//! `WWW-Authenticate: Bearer` challenge. With no keys configured the API is open (local use).
//! Health, readiness, metrics, the OpenAPI document and the docs page are always open.

use axum::extract::{Request, State};
use axum::http::header::AUTHORIZATION;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::AppState;
use super::error::ApiError;

/// Middleware: checks the bearer token against the configured keys.
/// [`require_api_key`] for paths under `/v1` (routed or not); every other path is open.
pub async fn require_api_key_under_v1(
    state: State<AppState>,
    request: Request,
    next: Next,
) -> Response {
    let path = request.uri().path();
    if path == "/v1" || path.starts_with("/v1/") {
        require_api_key(state, request, next).await
    } else {
        next.run(request).await
    }
}

pub async fn require_api_key(
    State(state): State<AppState>,
    request: Request,
    next: Next,
) -> Response {
    let keys = &state.config().api_keys;
    if keys.is_empty() {
        return next.run(request).await;
    }
    let header = request
        .headers()
        .get(AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    let token = header.and_then(|h| {
        let (scheme, token) = h.trim().split_once(' ')?;
        scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
    });
    match token {
        None => ApiError::Unauthorized {
            detail: "this API needs an API key: send `Authorization: Bearer <key>`".to_owned(),
            invalid_token: header.is_some(),
        }
        .into_response(),
        Some(token)
            if keys
                .iter()
                .any(|k| constant_time_eq(k.as_bytes(), token.as_bytes())) =>
        {
            next.run(request).await
        }
        Some(_) => ApiError::Unauthorized {
            detail: "the API key is not valid".to_owned(),
            invalid_token: true,
        }
        .into_response(),
    }
}

/// Compares without an early exit on the first differing byte, so timing does not reveal how
/// much of a key was right (the length is not secret).
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::constant_time_eq;

    #[test]
    fn compares_keys() {
        assert!(constant_time_eq(b"secret", b"secret"));
        assert!(!constant_time_eq(b"secret", b"secreT"));
        assert!(!constant_time_eq(b"secret", b"secre"));
    }
}
