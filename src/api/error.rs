//! The one place where domain errors become HTTP responses.

use axum::extract::rejection::JsonRejection;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::certify::CertifyError;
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

    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", message)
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
        let mut response = (self.status, axum::Json(body)).into_response();
        if matches!(
            self.status,
            StatusCode::TOO_MANY_REQUESTS | StatusCode::SERVICE_UNAVAILABLE
        ) {
            response
                .headers_mut()
                .insert(axum::http::header::RETRY_AFTER, retry_after());
        }
        if self.status == StatusCode::UNAUTHORIZED {
            // RFC 6750 §3: a 401 names the scheme it expects.
            response.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer realm=\"htsched\""),
            );
        }
        response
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

impl From<JsonRejection> for ApiError {
    fn from(rejection: JsonRejection) -> Self {
        let message = rejection.body_text();
        match rejection {
            JsonRejection::JsonDataError(_) => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_json", message)
            }
            JsonRejection::JsonSyntaxError(_) => {
                ApiError::new(StatusCode::BAD_REQUEST, "malformed_json", message)
            }
            JsonRejection::MissingJsonContentType(_) => ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                "expected `Content-Type: application/json`",
            ),
            JsonRejection::BytesRejection(rejection) => {
                let status = rejection.status();
                if status == StatusCode::PAYLOAD_TOO_LARGE {
                    ApiError::new(status, "body_too_large", rejection.body_text())
                } else {
                    ApiError::new(status, "bad_body", rejection.body_text())
                }
            }
            other => ApiError::new(other.status(), "bad_request", other.body_text()),
        }
    }
}

/// The pause every 429 and 503 asks for, in seconds: the caps behind them (sessions, the
/// certificate pool, concurrent requests, a server stopping) free within about that long.
pub const RETRY_AFTER_SECONDS: u64 = 1;

pub fn retry_after() -> axum::http::HeaderValue {
    axum::http::HeaderValue::from(RETRY_AFTER_SECONDS)
}

/// Result alias for handlers.
pub type ApiResult<T> = Result<T, ApiError>;
