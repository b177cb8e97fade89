//! Errors of the online core. Every variant names the offending field (and index where there
//! is one) so the HTTP layer can answer with a precise message.

/// Result alias for the online core.
pub type Result<T, E = OnlineError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OnlineError {
    /// A config field is out of range or inconsistent with another (400).
    #[error("invalid config field `{field}`: {message}")]
    InvalidConfig { field: String, message: String },
    /// A batch or snapshot is malformed: NaN/inf, ragged, wrong dimension, out-of-range id (422).
    #[error("invalid input at `{field}`: {message}")]
    InvalidInput { field: String, message: String },
    /// A step below the session's current step (409).
    #[error("step conflict at `{field}`: {message}")]
    StepConflict { field: String, message: String },
    /// The session does not exist (404).
    #[error("session `{id}` not found")]
    SessionNotFound { id: String },
    /// A session with this id already exists (409).
    #[error("session `{id}` already exists")]
    SessionExists { id: String },
    /// A server cap (sessions, per-session memory) would be exceeded (429 for the session cap,
    /// 413/400 for memory, decided at the edge).
    #[error("limit `{limit}` exceeded: {message}")]
    LimitExceeded { limit: String, message: String },
    /// The journal could not make an applied mutation durable (503); the details are logged.
    #[error("storage unavailable: {message}")]
    Storage { message: String },
}
