//! Request extractors whose rejections are [`ApiError`]s (problem details) instead of axum's
//! plain-text rejections.
//!
//! [`ApiJson`] checks the content type (415), reads the body within the limit (413), parses it
//! (400 for malformed JSON, with a hint when the culprit is `NaN` or `Infinity`) and
//! deserialises it with `serde_path_to_error`, so a wrong type, an unknown or a missing field
//! comes back as 422 naming the field as a JSON pointer. A number such as `1e999` is valid JSON
//! but overflows a 64-bit float: it is 422 naming the field too (`/start/4`), the way a client
//! that serialised a NaN or an infinity as a huge literal learns which value was bad.
//!
//! [`ApiQuery`] and [`ApiPath`] turn malformed query strings and path parameters into 400
//! problems.

use axum::body::Bytes;
use axum::extract::rejection::PathRejection;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::header::CONTENT_TYPE;
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode};
use serde::de::DeserializeOwned;

use super::error::{ApiError, MAX_DETAIL_BYTES, MAX_FIELD_BYTES, display_bounded};
use crate::field::FieldPath;

/// The configured body limit, put in request extensions so extractors can name it.
#[derive(Debug, Clone, Copy)]
pub struct BodyLimit(pub usize);

/// A JSON request body; see the module documentation.
#[derive(Debug, Clone)]
pub struct ApiJson<T>(pub T);

impl<T, S> FromRequest<S> for ApiJson<T>
where
    T: DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let JsonBytes(bytes) = JsonBytes::from_request(req, state).await?;
        parse_json(&bytes).map(ApiJson)
    }
}

/// A JSON request body as bytes: content type and size checked like [`ApiJson`], not parsed
/// (for documents kept verbatim, such as an imported model).
#[derive(Debug, Clone)]
pub struct JsonBytes(pub Bytes);

impl<S> FromRequest<S> for JsonBytes
where
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        check_json_content_type(req.headers())?;
        let limit = req.extensions().get::<BodyLimit>().map(|l| l.0);
        let bytes = Bytes::from_request(req, state).await.map_err(|rejection| {
            if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::PayloadTooLarge { limit }
            } else {
                ApiError::MalformedJson(format!("the request body could not be read: {rejection}"))
            }
        })?;
        Ok(JsonBytes(bytes))
    }
}

fn check_json_content_type(headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(value) = headers.get(CONTENT_TYPE) else {
        return Err(ApiError::UnsupportedMediaType(
            "the request has no Content-Type: send the body as application/json".to_owned(),
        ));
    };
    let text = value.to_str().unwrap_or("");
    let essence = text
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    let is_json = essence == "application/json"
        || (essence.starts_with("application/") && essence.ends_with("+json"));
    if is_json {
        Ok(())
    } else {
        Err(ApiError::UnsupportedMediaType(format!(
            "Content-Type {text:?} is not supported: send the body as application/json"
        )))
    }
}

/// Parses a JSON document into `T`, with errors as problem details.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let value: T = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        // Bounded from the start: an unknown member's name can be as long as the body.
        let path = display_bounded(e.path(), MAX_FIELD_BYTES);
        body_error(bytes, &path, e.into_inner())
    })?;
    de.end().map_err(|e| body_error(bytes, ".", e))?;
    Ok(value)
}

fn body_error(bytes: &[u8], path: &str, e: serde_json::Error) -> ApiError {
    use serde_json::error::Category;
    match e.classify() {
        Category::Data => {
            let message = display_bounded(&e, MAX_DETAIL_BYTES);
            let at = FieldPath::parse_dotted(path);
            let location = if at.segments().is_empty() {
                String::new()
            } else {
                format!("{at}: ")
            };
            // serde reports a missing field at its parent: point at the field itself.
            let field = match backticked(&message, "missing field `") {
                Some(name) => at.at(name),
                None => at,
            };
            ApiError::InvalidBody {
                detail: format!("{location}{message}"),
                field: Some(field.json_pointer()),
            }
        }
        Category::Eof if bytes.iter().all(u8::is_ascii_whitespace) => {
            ApiError::MalformedJson("the request body is empty: send a JSON document".to_owned())
        }
        Category::Syntax if e.to_string().starts_with("number out of range") && path != "." => {
            let at = FieldPath::parse_dotted(path);
            ApiError::InvalidBody {
                detail: format!(
                    "{at}: the number is out of range{}",
                    non_finite_hint(bytes, &e).unwrap_or("")
                ),
                field: Some(at.json_pointer()),
            }
        }
        // A fixed-length array with more items (`"duration_range_s": [1, 2, 3]`) is valid JSON
        // that serde_json reports as trailing characters inside the array: a 422 naming it.
        Category::Syntax if e.to_string().starts_with("trailing characters") && path != "." => {
            let at = FieldPath::parse_dotted(path);
            ApiError::InvalidBody {
                detail: format!("{at}: the array has more items than this field takes"),
                field: Some(at.json_pointer()),
            }
        }
        Category::Syntax | Category::Eof | Category::Io => {
            let mut detail = format!("the request body is not valid JSON: {e}");
            if let Some(hint) = non_finite_hint(bytes, &e) {
                detail.push_str(hint);
            }
            ApiError::MalformedJson(detail)
        }
    }
}

/// The text between `prefix` and the next backtick of `message`, if `message` starts with it.
fn backticked<'a>(message: &'a str, prefix: &str) -> Option<&'a str> {
    let rest = message.strip_prefix(prefix)?;
    rest.split('`').next()
}

/// A hint when a syntax error is a non-finite number, which JSON cannot express.
fn non_finite_hint(bytes: &[u8], e: &serde_json::Error) -> Option<&'static str> {
    const HINT: &str = " (numbers must be finite: JSON has no NaN or Infinity, and a literal \
                        such as 1e999 overflows a 64-bit float)";
    if e.to_string().starts_with("number out of range") {
        return Some(HINT);
    }
    // serde_json's line and column (1-based) point at or just past the offending character.
    let line = bytes.split(|b| *b == b'\n').nth(e.line().checked_sub(1)?)?;
    let column = e.column().saturating_sub(1).min(line.len());
    let start = column.saturating_sub(9);
    let window = &line[start..(column + 9).min(line.len())];
    let window = String::from_utf8_lossy(window);
    ["NaN", "Infinity", "inf"]
        .iter()
        .any(|w| window.contains(w))
        .then_some(HINT)
}

/// A query string whose rejection is a 400 problem.
#[derive(Debug, Clone)]
pub struct ApiQuery<T>(pub T);

impl<T, S> FromRequestParts<S> for ApiQuery<T>
where
    T: DeserializeOwned + Send,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        axum::extract::Query::<T>::from_request_parts(parts, state)
            .await
            .map(|q| ApiQuery(q.0))
            .map_err(|e| ApiError::InvalidParameter(e.body_text()))
    }
}

/// A path parameter whose rejection is a 400 problem.
#[derive(Debug, Clone)]
pub struct ApiPath<T>(pub T);

impl<T, S> FromRequestParts<S> for ApiPath<T>
where
    T: DeserializeOwned + Send,
    S: Send + Sync,
{
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        axum::extract::Path::<T>::from_request_parts(parts, state)
            .await
            .map(|p| ApiPath(p.0))
            .map_err(|e: PathRejection| ApiError::InvalidParameter(e.body_text()))
    }
}

/// Whether the first media type of the request's `Accept` is `essence` (no parameters, case
/// insensitive).
pub fn first_accepted(headers: &HeaderMap, essence: &str) -> bool {
    headers
        .get(axum::http::header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(',').next())
        .map(|first| first.split(';').next().unwrap_or("").trim())
        .is_some_and(|first| first.eq_ignore_ascii_case(essence))
}
