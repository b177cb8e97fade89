//! Sessions (SPEC §1.6): create, list, read and delete, plus the router of every session route.
//!
//! The per-session resources live in sibling modules: [`crate::api::ingest`] (transitions and
//! Q snapshots) and [`crate::api::schedule`] (schedule, long-poll, Server-Sent Events, history).
//! Request bodies are parsed here with [`parse_json`] rather than axum's `Json`, so that every
//! rejection names the JSON path at fault (`r[3]`, `config.w2`) in our own error body.

use axum::body::Bytes;
use axum::extract::{FromRequest, Path, Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::error::Category;
use utoipa::ToSchema;
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::api::auth::Sessions;
use crate::api::{ApiError, Json};
use crate::online::{CreateSession, OnlineError, SessionConfig, SessionSummary};
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_session, list_sessions))
        .routes(routes!(get_session, delete_session))
        .routes(routes!(crate::api::ingest::post_transitions))
        .routes(routes!(crate::api::ingest::post_q_snapshot))
        .routes(routes!(crate::api::schedule::get_schedule))
        .routes(routes!(crate::api::schedule::schedule_stream))
        .routes(routes!(crate::api::schedule::get_history))
}

/// Read the whole body under the router's `DefaultBodyLimit` (413 in our error body past it).
pub(crate) async fn read_body(request: Request) -> Result<Bytes, ApiError> {
    Bytes::from_request(request, &())
        .await
        .map_err(|rejection| {
            let status = rejection.status();
            if status == StatusCode::PAYLOAD_TOO_LARGE {
                ApiError::new(
                    status,
                    "body_too_large",
                    "request body is larger than `limits.max_body_bytes`",
                )
            } else {
                ApiError::new(status, "bad_body", rejection.body_text())
            }
        })
}

/// Deserialise `bytes` as `T`, turning every failure into an [`ApiError`] whose `field` is the
/// JSON path at fault: malformed JSON (including `NaN` tokens) is a 400, a well-formed document
/// of the wrong shape a 422, and a number outside the f64 range (`1e400`, which would be ±inf)
/// a 422 `invalid_input`, since the service never accepts non-finite values.
pub(crate) fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    let value = serde_path_to_error::deserialize(&mut deserializer).map_err(json_error)?;
    deserializer
        .end()
        .map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, "malformed_json", e.to_string()))?;
    Ok(value)
}

/// Like [`parse_json`] for an already parsed value (NDJSON lines).
pub(crate) fn from_value<T: DeserializeOwned>(value: serde_json::Value) -> Result<T, ApiError> {
    serde_path_to_error::deserialize(value).map_err(json_error)
}

pub(crate) fn json_error(error: serde_path_to_error::Error<serde_json::Error>) -> ApiError {
    let path = error.path().to_string();
    let field = (path != ".").then_some(path);
    let inner = error.inner();
    let at = field
        .as_deref()
        .map(|f| format!(" at `{f}`"))
        .unwrap_or_default();
    let api = match inner.classify() {
        Category::Data => ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_json",
            format!("invalid JSON value{at}: {inner}"),
        ),
        Category::Syntax if inner.to_string().starts_with("number out of range") => ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_input",
            format!("non-finite number{at} (outside the f64 range): {inner}"),
        ),
        Category::Syntax | Category::Eof | Category::Io => ApiError::new(
            StatusCode::BAD_REQUEST,
            "malformed_json",
            format!("malformed JSON{at}: {inner}"),
        ),
    };
    match field {
        Some(field) => api.with_field(field),
        None => api,
    }
}

/// The content types a body may declare; anything else is a 415.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum BodyKind {
    Json,
    Ndjson,
}

pub(crate) fn body_kind(request: &Request, allow_ndjson: bool) -> Result<BodyKind, ApiError> {
    let content_type = request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let media = content_type
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    match media.as_str() {
        "application/json" => Ok(BodyKind::Json),
        "application/x-ndjson" | "application/jsonl" if allow_ndjson => Ok(BodyKind::Ndjson),
        _ => {
            let expected = if allow_ndjson {
                "`application/json` or `application/x-ndjson`"
            } else {
                "`application/json`"
            };
            let got = if content_type.is_empty() {
                "none".to_owned()
            } else {
                format!("`{content_type}`")
            };
            Err(ApiError::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_media_type",
                format!("expected Content-Type {expected}, got {got}"),
            )
            .with_field("content-type"))
        }
    }
}

/// The core reports every cap as `LimitExceeded`, which the shared mapping sends as 429. Only the
/// session count is a "come back later" cap; a config whose memory estimate is over the
/// per-session budget is a bad config (SPEC §1.1: 400 naming the field).
pub(crate) fn create_error(error: OnlineError) -> ApiError {
    match &error {
        OnlineError::LimitExceeded { limit, message }
            if limit.contains("bytes") || limit.contains("memory") =>
        {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "invalid_config",
                format!("limit `{limit}` exceeded: {message}"),
            )
            .with_field(limit.clone())
        }
        _ => ApiError::from(error),
    }
}

/// The `POST /v1/sessions` answer (`GET /v1/sessions/{id}` answers the core's `SessionDetail`).
#[derive(Serialize, ToSchema)]
pub struct CreatedSession {
    pub id: String,
    pub config: SessionConfig,
    pub labels: std::collections::BTreeMap<String, String>,
    pub schedule: crate::online::Schedule,
    /// Bounds on η, ν, λ that the service derived from the base values sent (a base is never
    /// clipped silently: a base outside bounds that were sent is refused with 400).
    pub derived_bounds: Vec<crate::online::config::DerivedBound>,
}

/// Create a session: `{id?, config?, labels?}` → 201 with the resolved config and the base
/// schedule (version 0).
#[utoipa::path(post, path = "/v1/sessions", tag = "sessions",
    request_body(content = CreateSession, description = "`{id?, config?, labels?}` (SPEC §1.1)", content_type = "application/json"),
    responses(
        (status = 201, description = "`{id, config, labels, schedule}`", body = CreatedSession),
        (status = 400, description = "bad config; `field` names it (also: more than `limits.max_labels` labels, or one over `limits.max_label_bytes`)"),
        (status = 409, description = "the id exists"),
        (status = 415, description = "not `application/json`"),
        (status = 429, description = "session cap reached"),
    ))]
pub async fn create_session(
    State(state): State<AppState>,
    sessions: Sessions,
    request: Request,
) -> Result<Response, ApiError> {
    body_kind(&request, false)?;
    let bytes = read_body(request).await?;
    let create: CreateSession = if bytes.iter().all(u8::is_ascii_whitespace) {
        CreateSession::default()
    } else {
        // A well-formed body of the wrong shape is a bad config here (400, field named).
        parse_json(&bytes).map_err(|mut e| {
            if e.status == StatusCode::UNPROCESSABLE_ENTITY {
                e.status = StatusCode::BAD_REQUEST;
                e.code = "invalid_config";
            }
            e
        })?
    };
    let input = create.config.clone();
    let handle = sessions.create(create).map_err(create_error)?;
    let detail = handle.detail();
    let derived_bounds = detail.config.derived_bounds(&input);
    state
        .metrics
        .record_schedule(&sessions.series(&detail.id), &detail.schedule);
    let location = format!("/v1/sessions/{}", detail.id);
    let body = CreatedSession {
        id: detail.id,
        config: detail.config,
        labels: detail.labels,
        schedule: detail.schedule,
        derived_bounds,
    };
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        Json(body),
    )
        .into_response())
}

#[derive(Serialize, ToSchema)]
pub struct SessionList {
    pub sessions: Vec<SessionSummary>,
}

/// List sessions: id, step, regime, version and last activity of each.
#[utoipa::path(get, path = "/v1/sessions", tag = "sessions",
    responses((status = 200, description = "`{sessions: [{id, step, regime, version, last_activity_ms}]}`", body = SessionList)))]
pub async fn list_sessions(sessions: Sessions) -> Json<SessionList> {
    let mut sessions = sessions.list();
    sessions.sort_by(|a, b| a.id.cmp(&b.id));
    Json(SessionList { sessions })
}

/// One session: config, counters, window fill, raw and smoothed proxies, schedule.
#[utoipa::path(get, path = "/v1/sessions/{id}", tag = "sessions",
    params(("id" = String, Path, description = "session id")),
    responses(
        (status = 200, description = "session detail", body = crate::online::SessionDetail),
        (status = 404, description = "unknown session"),
    ))]
pub async fn get_session(sessions: Sessions, Path(id): Path<String>) -> Result<Response, ApiError> {
    let handle = sessions.get(&id)?;
    Ok(Json(handle.detail()).into_response())
}

/// Delete a session and its metric series; its schedule streams end.
#[utoipa::path(delete, path = "/v1/sessions/{id}", tag = "sessions",
    params(("id" = String, Path, description = "session id")),
    responses(
        (status = 204, description = "deleted"),
        (status = 404, description = "unknown session"),
    ))]
pub async fn delete_session(
    State(state): State<AppState>,
    sessions: Sessions,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    sessions.delete(&id)?;
    state.metrics.remove_session(&sessions.series(&id));
    Ok(StatusCode::NO_CONTENT)
}
