//! Certificate jobs, reports and the ring example (SPEC §2.5).
//!
//! CONTRACT (skeleton): the certificate-API owner fills this router.

use utoipa_axum::router::OpenApiRouter;

use crate::startup::AppState;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
}
