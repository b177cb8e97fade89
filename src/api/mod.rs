//! The thin HTTP layer: one file per resource (extract → call the core → map the result).
//! Every error leaves through [`error::ApiError`], so the body is always
//! `{"error": {"code", "message", "field"?}}`.

pub mod auth;
pub mod certificates;
pub mod error;
pub mod extract;
pub mod ingest;
pub mod limits;
pub mod ops;
pub mod schedule;
pub mod sessions;
pub mod tenant_share;

pub use error::ApiError;
pub use extract::Json;
