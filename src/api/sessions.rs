//! Sessions, ingest, Q snapshots, schedules (long-poll and SSE) and history (SPEC §1.6).
//!
//! CONTRACT (skeleton): the online-API owner fills this router.

use utoipa_axum::router::OpenApiRouter;

use crate::startup::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
}
