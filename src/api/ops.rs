//! Liveness, readiness, Prometheus metrics and the OpenAPI document.
//!
//! `/metrics` renders on the blocking pool, never on the async runtime (with 10,000 sessions a
//! scrape is ~14 MiB and ~0.5 s of CPU), and concurrent scrapes share one rendering: a scrape
//! that finds one running waits for it and reuses its text when that rendering began after the
//! scrape arrived (so an answer never shows the state from before its request), and renders
//! anew otherwise. Two scrapers in a loop then cost one core, not two plus the runtime.

use std::time::Instant;

use axum::body::Bytes;
use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::api::auth::Tenant;
use crate::api::{ApiError, Json};
use crate::config::MetricsAccess;
use crate::state::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
}

#[derive(Serialize, ToSchema)]
pub struct Health {
    status: &'static str,
    version: &'static str,
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", tag = "ops", responses((status = 200, body = Health)))]
pub async fn healthz() -> Json<Health> {
    Json(Health {
        status: "ok",
        version: env!("CARGO_PKG_VERSION"),
    })
}

#[derive(Serialize, ToSchema)]
pub struct Ready {
    /// `ready`, or `storage_failed` (503) once the write-ahead log cannot be written.
    status: &'static str,
    sessions: usize,
    /// `durable`: sessions are kept in a write-ahead log under `server.data_dir`; `memory`:
    /// no data directory is set, and everything is lost when the process exits.
    storage: &'static str,
}

/// Readiness: the service accepts work, and whether what it accepts is kept.
#[utoipa::path(get, path = "/readyz", tag = "ops", responses(
    (status = 200, body = Ready),
    (status = 503, description = "the write-ahead log failed: nothing more is acknowledged", body = Ready),
))]
pub async fn readyz(State(state): State<AppState>) -> (axum::http::StatusCode, Json<Ready>) {
    let journal = state.sessions.journal();
    let failed = journal.is_some_and(|j| !j.healthy());
    let status = if failed {
        axum::http::StatusCode::SERVICE_UNAVAILABLE
    } else {
        axum::http::StatusCode::OK
    };
    (
        status,
        Json(Ready {
            status: if failed { "storage_failed" } else { "ready" },
            sessions: state.sessions.len(),
            storage: if journal.is_some() {
                "durable"
            } else {
                "memory"
            },
        }),
    )
}

/// Prometheus text exposition format. With `auth.metrics = "token"` a tenant's token is needed
/// and the per-session series are the tenant's own (all of them for a `scrape_all` tenant).
#[utoipa::path(get, path = "/metrics", tag = "ops",
    responses(
        (status = 200, description = "Prometheus text format", content_type = "text/plain"),
        (status = 401, description = "`auth.metrics = \"token\"` and no valid bearer token"),
    ))]
pub async fn metrics(
    State(state): State<AppState>,
    tenant: Tenant,
) -> Result<impl IntoResponse, ApiError> {
    let arrived = Instant::now();
    state.metrics.sessions.set(state.sessions.len() as i64);
    let limits = state.sessions.limits();
    let clamp = |bytes: u64| i64::try_from(bytes).unwrap_or(i64::MAX);
    state
        .metrics
        .session_reserved_bytes
        .set(clamp(state.sessions.reserved_bytes()));
    state
        .metrics
        .session_budget_bytes
        .set(clamp(limits.max_total_session_bytes));
    let auth = &state.config.auth;
    let metrics = state.metrics.clone();
    let text: Bytes = if auth.enabled && auth.metrics == MetricsAccess::Token {
        // per tenant: rendered for this request alone
        tokio::task::spawn_blocking(move || {
            Bytes::from(metrics.encode_sessions(|session| tenant.owns_series(session)))
        })
        .await
        .map_err(ApiError::internal)?
    } else {
        let mut last = state.metrics_render.lock().await;
        match &*last {
            Some((began, text)) if *began >= arrived => text.clone(),
            _ => {
                let began = Instant::now();
                let text = tokio::task::spawn_blocking(move || Bytes::from(metrics.encode()))
                    .await
                    .map_err(ApiError::internal)?;
                *last = Some((began, text.clone()));
                text
            }
        }
    };
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text))
}
