//! The one place where domain errors become HTTP responses.

use axum::extract::rejection::{BytesRejection, PathRejection};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::certify::binary::BinaryError;
use crate::certify::CertifyError;
use crate::json::{JsonError, JsonErrorKind};
use crate::online::OnlineError;

/// An error on its way to the client: status, stable machine code, message and the field at
/// fault. 5xx messages are opaque; the detail goes to the log.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    pub field: Option<String>,
}

#[derive(Serialize)]
struct ErrorBody<'a> {
    error: ErrorDetail<'a>,
}

#[derive(Serialize)]
struct ErrorDetail<'a> {
    code: &'a str,
    message: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    field: Option<&'a str>,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        ApiError {
            status,
            code,
            message: message.into(),
            field: None,
        }
    }

    pub fn with_field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }

    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }

    /// 401: no token, or one that names no tenant (answered with `WWW-Authenticate: Bearer`).
    pub fn unauthorized(message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNAUTHORIZED, "unauthorized", message)
    }

    /// 400: a query parameter that does not decode or is out of its range; `field` should name it.
    pub fn bad_query(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_query", message)
    }

    pub fn internal(detail: impl std::fmt::Display) -> Self {
        tracing::error!(%detail, "internal error");
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "internal server error",
        )
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code,
                message: &self.message,
                field: self.field.as_deref(),
            },
        };
        error_response(self.status, body)
    }
}

impl From<OnlineError> for ApiError {
    fn from(error: OnlineError) -> Self {
        let message = error.to_string();
        match error {
            OnlineError::InvalidConfig { field, .. } => {
                ApiError::new(StatusCode::BAD_REQUEST, "invalid_config", message).with_field(field)
            }
            OnlineError::InvalidInput { field, .. } => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_input", message)
                    .with_field(field)
            }
            OnlineError::StepConflict { field, .. } => {
                ApiError::new(StatusCode::CONFLICT, "step_conflict", message).with_field(field)
            }
            OnlineError::SessionNotFound { .. } => {
                ApiError::new(StatusCode::NOT_FOUND, "session_not_found", message)
            }
            OnlineError::SessionExists { .. } => {
                ApiError::new(StatusCode::CONFLICT, "session_exists", message)
            }
            OnlineError::LimitExceeded { limit, .. } => {
                ApiError::new(StatusCode::TOO_MANY_REQUESTS, "limit_exceeded", message)
                    .with_field(limit)
            }
            // Applied in memory but not made durable: the client must not take it as done.
            OnlineError::Storage { .. } => ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "storage_unavailable",
                "the change could not be made durable (see the server log); it may or may not \
                 survive a restart",
            ),
        }
    }
}

impl From<CertifyError> for ApiError {
    fn from(error: CertifyError) -> Self {
        let message = error.to_string();
        match error {
            CertifyError::InvalidInput { field, .. } => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_input", message)
                    .with_field(field)
            }
            CertifyError::Unsupported { .. } => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "unsupported", message)
            }
            CertifyError::OverLimit { field, .. } => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "over_limit", message)
                    .with_field(field)
            }
            CertifyError::Numerical { .. } => ApiError::internal(message),
            CertifyError::Cancelled => ApiError::new(StatusCode::CONFLICT, "cancelled", message),
        }
    }
}

impl From<BinaryError> for ApiError {
    /// A refused binary path: its container is a 400, its header is classified as any JSON, and
    /// arrays that do not fit the path are a 422 `invalid_input` like the JSON's values.
    fn from(error: BinaryError) -> Self {
        match error {
            BinaryError::Malformed { message, field } => ApiError {
                status: StatusCode::BAD_REQUEST,
                code: "malformed_binary",
                message,
                field,
            },
            BinaryError::Header(json) => ApiError::from(json),
            BinaryError::Shape { message, field } => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_input", message)
                    .with_field(field)
            }
        }
    }
}

impl From<JsonError> for ApiError {
    /// The one classification of a refused JSON document (see `api::extract`).
    fn from(error: JsonError) -> Self {
        let (status, code) = match error.kind {
            JsonErrorKind::Syntax => (StatusCode::BAD_REQUEST, "malformed_json"),
            JsonErrorKind::NonFinite => (StatusCode::UNPROCESSABLE_ENTITY, "invalid_input"),
            JsonErrorKind::Shape => (StatusCode::UNPROCESSABLE_ENTITY, "invalid_json"),
        };
        ApiError {
            status,
            code,
            message: error.message,
            field: error.field,
        }
    }
}

impl From<BytesRejection> for ApiError {
    fn from(rejection: BytesRejection) -> Self {
        let status = rejection.status();
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(
                status,
                "body_too_large",
                "request body is larger than the server's limit (`limits.max_body_bytes`)",
            )
            .with_field("limits.max_body_bytes")
        } else {
            ApiError::new(status, "bad_body", rejection.body_text())
        }
    }
}

impl From<PathRejection> for ApiError {
    fn from(rejection: PathRejection) -> Self {
        let status = match rejection.status() {
            status if status.is_server_error() => return ApiError::internal(rejection.body_text()),
            status => status,
        };
        ApiError::new(status, "bad_path", rejection.body_text()).with_field("path")
    }
}

/// A 405 from the router, in our body (the router adds `Allow`).
pub async fn method_not_allowed(method: axum::http::Method) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("method {method} is not allowed on this route (see the `Allow` header)"),
    )
}

/// A route that does not exist, in our body.
pub async fn no_route(uri: axum::http::Uri) -> ApiError {
    ApiError::not_found(format!("no route for `{}`", uri.path()))
}

/// A handler that panicked (`CatchPanicLayer`): an opaque 500 in our body; the panic message
/// goes to the log only.
pub fn panicked(panic: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let detail = panic
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| panic.downcast_ref::<&str>().copied())
        .unwrap_or("a panic without a message");
    ApiError::internal(format!("handler panicked: {detail}")).into_response()
}

/// An error response with any body: the status's headers (`Retry-After` on 429 and 503,
/// `WWW-Authenticate` on 401) are added here, so no error path can forget them.
pub fn error_response(status: StatusCode, body: impl Serialize) -> Response {
    let mut response = (status, axum::Json(body)).into_response();
    if matches!(
        status,
        StatusCode::TOO_MANY_REQUESTS | StatusCode::SERVICE_UNAVAILABLE
    ) {
        response
            .headers_mut()
            .insert(axum::http::header::RETRY_AFTER, retry_after());
    }
    if status == StatusCode::UNAUTHORIZED {
        // RFC 6750 §3: a 401 names the scheme it expects.
        response.headers_mut().insert(
            axum::http::header::WWW_AUTHENTICATE,
            axum::http::HeaderValue::from_static("Bearer realm=\"htsched\""),
        );
    }
    response
}

/// The pause every 429 and 503 asks for, in seconds: the caps behind them (sessions, the
/// certificate pool, concurrent requests, a server stopping) free within about that long.
pub const RETRY_AFTER_SECONDS: u64 = 1;

pub fn retry_after() -> axum::http::HeaderValue {
    axum::http::HeaderValue::from(RETRY_AFTER_SECONDS)
}

/// Result alias for handlers.
pub type ApiResult<T> = Result<T, ApiError>;

/// The error body as the OpenAPI document shows it (`ErrorBody` above is what is sent).
#[derive(utoipa::ToSchema)]
#[allow(dead_code)]
pub struct ErrorResponse {
    error: ErrorObject,
}

/// `{code, message, field?}`; an NDJSON stream that ended at a bad line adds where it stopped.
#[derive(utoipa::ToSchema)]
#[allow(dead_code)]
pub struct ErrorObject {
    /// A stable machine code (`invalid_input`, `session_not_found`, …).
    code: String,
    message: String,
    /// The JSON path (`r[3]`, `config.w2`), header or parameter at fault.
    field: Option<String>,
    /// NDJSON only: the 1-based line that failed.
    line: Option<u64>,
    /// NDJSON only: non-empty lines before it, applied (they stay applied).
    applied_lines: Option<u64>,
    /// NDJSON only: transitions in those lines.
    applied_transitions: Option<u64>,
}

/// Give every 4xx and 5xx response of the document the error body's schema (run after the
/// other `document` passes, which add 401, 408 and 503).
pub fn document(openapi: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::{ContentBuilder, Ref, RefOr};
    use utoipa::{PartialSchema, ToSchema};
    let schemas = &mut openapi
        .components
        .get_or_insert_with(Default::default)
        .schemas;
    schemas.insert(ErrorResponse::name().into_owned(), ErrorResponse::schema());
    schemas.insert(ErrorObject::name().into_owned(), ErrorObject::schema());
    for item in openapi.paths.paths.values_mut() {
        let operations = [
            &mut item.get,
            &mut item.post,
            &mut item.delete,
            &mut item.put,
            &mut item.head,
            &mut item.patch,
        ];
        for operation in operations.into_iter().flatten() {
            for (status, response) in operation.responses.responses.iter_mut() {
                let RefOr::T(response) = response else {
                    continue;
                };
                if !(status.starts_with('4') || status.starts_with('5')) {
                    continue;
                }
                response.content.clear();
                response.content.insert(
                    "application/json".into(),
                    ContentBuilder::new()
                        .schema(Some(Ref::from_schema_name(ErrorResponse::name())))
                        .build(),
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body_util::BodyExt;

    #[tokio::test]
    async fn a_panic_becomes_an_opaque_500_in_the_error_shape() {
        for payload in [
            Box::new("index out of bounds") as Box<dyn std::any::Any + Send>,
            Box::new(String::from("secret detail")),
            Box::new(42_u8),
        ] {
            let response = panicked(payload);
            assert_eq!(response.status(), StatusCode::INTERNAL_SERVER_ERROR);
            let bytes = response.into_body().collect().await.unwrap().to_bytes();
            let body: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
            assert_eq!(body["error"]["code"], "internal", "{body}");
            assert_eq!(body["error"]["message"], "internal server error", "{body}");
        }
    }

    #[test]
    fn every_json_failure_kind_has_one_status() {
        let error = |kind| {
            ApiError::from(JsonError {
                kind,
                message: String::new(),
                field: None,
            })
        };
        assert_eq!(error(JsonErrorKind::Syntax).status, StatusCode::BAD_REQUEST);
        assert_eq!(
            error(JsonErrorKind::NonFinite).status,
            StatusCode::UNPROCESSABLE_ENTITY
        );
        assert_eq!(error(JsonErrorKind::NonFinite).code, "invalid_input");
        assert_eq!(error(JsonErrorKind::Shape).code, "invalid_json");
    }
}
