//! Errors of the certificate engine. Validation errors name τ (knot index), state, action and
//! field so a user can find the bad row.

pub type Result<T, E = CertifyError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum CertifyError {
    /// Wrong shapes, non-finite numbers, bad γ, τ not increasing, asymmetric metric (400/422).
    #[error("invalid input at `{field}`: {message}")]
    InvalidInput { field: String, message: String },
    /// Valid input the engine cannot handle within its limits (e.g. exact transport too large) (422).
    #[error("unsupported: {message}")]
    Unsupported { message: String },
    /// A solve failed (singular system, residual above tolerance) (500).
    #[error("numerical failure: {message}")]
    Numerical { message: String },
    /// The job would exceed (or, running, did exceed) a limit the caller set: `field` names the
    /// input option that drives it, `limit` the limit (a `certify.*` config key) (422).
    #[error("over a limit at `{field}`: {message}")]
    OverLimit {
        field: String,
        limit: &'static str,
        message: String,
    },
    /// The caller asked to stop ([`super::Progress::cancelled`]): a deleted job, or shutdown.
    #[error("cancelled before it finished")]
    Cancelled,
}
