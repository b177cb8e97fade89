//! Liveness, readiness, Prometheus metrics and the OpenAPI document.

use axum::extract::State;
use axum::http::header;
use axum::response::IntoResponse;
use serde::Serialize;
use utoipa::ToSchema;
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::api::auth::Tenant;
use crate::api::Json;
use crate::config::MetricsAccess;
use crate::startup::AppState;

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
    status: &'static str,
    sessions: usize,
}

/// Readiness: the service accepts work.
#[utoipa::path(get, path = "/readyz", tag = "ops", responses((status = 200, body = Ready)))]
pub async fn readyz(State(state): State<AppState>) -> Json<Ready> {
    Json(Ready {
        status: "ready",
        sessions: state.sessions.len(),
    })
}

/// Prometheus text exposition format. With `auth.metrics = "token"` a tenant's token is needed
/// and the per-session series are the tenant's own (all of them for a `scrape_all` tenant).
#[utoipa::path(get, path = "/metrics", tag = "ops",
    responses(
        (status = 200, description = "Prometheus text format", content_type = "text/plain"),
        (status = 401, description = "`auth.metrics = \"token\"` and no valid bearer token"),
    ))]
pub async fn metrics(State(state): State<AppState>, tenant: Tenant) -> impl IntoResponse {
    state.metrics.sessions.set(state.sessions.len() as i64);
    let auth = &state.config.auth;
    let text = if auth.enabled && auth.metrics == MetricsAccess::Token {
        state
            .metrics
            .encode_sessions(|session| tenant.owns_series(session))
    } else {
        state.metrics.encode()
    };
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text)
}
