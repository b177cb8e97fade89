//! Sessions (SPEC §1.6): create, list, read and delete, plus the router of every session route.
//!
//! A session is created two ways with the same answer: `POST /v1/sessions` with the id (or none)
//! in the body, and `PUT /v1/sessions/{id}` with the id in the path. The second exists for
//! sharded deployments: a proxy that routes by a hash of the id (deploy/nginx, deploy/k8s) can
//! read a path but not a JSON body, so behind one every session is created by `PUT`.
//!
//! The per-session resources live in sibling modules: [`crate::api::ingest`] (transitions and
//! Q snapshots) and [`crate::api::schedule`] (schedule, long-poll, Server-Sent Events, history).
//! Bodies are read and decoded by [`crate::api::extract`], like on every route, into the wire
//! types of [`crate::wire::session`], which convert into the core's `CreateSession`.

use axum::extract::{Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::api::auth::Sessions;
use crate::api::extract::{decode, json_body, Path};
use crate::api::{ApiError, Json};
use crate::online::{self, OnlineError, SessionConfig, SessionSummary};
use crate::state::AppState;
use crate::wire::session::{CreateSession, CreateSessionAt};

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(create_session, list_sessions))
        .routes(routes!(get_session, delete_session, put_session))
        .routes(routes!(crate::api::ingest::post_transitions))
        .routes(routes!(crate::api::ingest::post_q_snapshot))
        .routes(routes!(crate::api::schedule::get_schedule))
        .routes(routes!(crate::api::schedule::schedule_stream))
        .routes(routes!(crate::api::schedule::get_history))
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
    let bytes = json_body(request).await?;
    let body: CreateSession = decode_create(&bytes)?;
    create_and_answer(&state, &sessions, body.into()).await
}

/// Create the session named by the path: `{config?, labels?}` → 201 with the same answer as
/// `POST /v1/sessions`. The id in the path is what a hashing proxy routes on, so behind one
/// (deploy/nginx, deploy/k8s) sessions are created this way.
#[utoipa::path(put, path = "/v1/sessions/{id}", tag = "sessions",
    params(("id" = String, Path, description = "the new session's id: 1–128 characters of `[A-Za-z0-9._-]`")),
    request_body(content = CreateSessionAt, description = "`{config?, labels?}` (SPEC §1.1); an empty body takes every default; an `id` in the body is refused (the path names the session)", content_type = "application/json"),
    responses(
        (status = 201, description = "`{id, config, labels, schedule, derived_bounds}`, as `POST /v1/sessions`", body = CreatedSession),
        (status = 400, description = "bad config or bad id; `field` names it (`id` also when the body carries one)"),
        (status = 409, description = "the id exists (`session_exists`, as `POST` answers)"),
        (status = 415, description = "not `application/json`"),
        (status = 429, description = "session cap reached"),
    ))]
pub async fn put_session(
    State(state): State<AppState>,
    sessions: Sessions,
    Path(id): Path<String>,
    request: Request,
) -> Result<Response, ApiError> {
    let bytes = json_body(request).await?;
    let at: CreateSessionAt = decode_create(&bytes)?;
    if at.has_id() {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "invalid_config",
            format!(
                "the session id is the path's (`PUT /v1/sessions/{id}`): leave `id` out of the \
                 body, or create with `POST /v1/sessions`"
            ),
        )
        .with_field("id"));
    }
    create_and_answer(&state, &sessions, at.at(id)).await
}

/// A creation body: empty means every default. A well-formed body of the wrong shape is a bad
/// config here (400, field named); a non-finite number stays the 422 `invalid_input` it is on
/// every route.
fn decode_create<T: serde::de::DeserializeOwned + Default>(bytes: &[u8]) -> Result<T, ApiError> {
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return Ok(T::default());
    }
    decode(bytes).map_err(|mut e| {
        if e.code == "invalid_json" {
            e.status = StatusCode::BAD_REQUEST;
            e.code = "invalid_config";
        }
        e
    })
}

/// Create, wait until the creation is durable, record the base schedule's series, answer 201.
async fn create_and_answer(
    state: &AppState,
    sessions: &Sessions,
    create: online::CreateSession,
) -> Result<Response, ApiError> {
    let input = create.config.clone();
    let handle = sessions.create(create).map_err(create_error)?;
    handle.durable(handle.last_lsn()).await?;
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
    let lsn = sessions.delete(&id)?;
    state.metrics.remove_session(&sessions.series(&id));
    sessions.durable(lsn).await?;
    Ok(StatusCode::NO_CONTENT)
}
