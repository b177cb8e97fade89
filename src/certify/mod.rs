//! The offline certificate engine (SPEC §2, paper §3–4, App. C and F): exact solves along a path
//! of tabular MDPs, exact derivatives, PL/Curv/Φ, the path-integral bounds, tubes, gap-safe
//! regions and the multi-parameter ellipsoid. Nothing here knows about HTTP.
//!
//! CONTRACT (skeleton): `input`, `output`, `error` types and the entry points below are fixed;
//! the engine owner implements them and may add fields and modules, but renames none.

pub mod binary;
pub mod budget;
pub mod dual_norm;
pub mod ellipsoid;
pub mod engine;
pub mod error;
pub mod geometry;
pub mod input;
pub mod jobs;
pub mod options;
pub mod output;
pub mod path;
pub mod report;
pub mod ring;
pub mod solver;
pub mod testing;
pub mod tubes;

pub use budget::{Estimate, Limits};
pub use error::{CertifyError, Result};
pub use input::{
    CertifyOptions, DirectionInput, Interpolation, KnotInput, Metric, PathInput, PathSpec,
    TransitionsInput,
};
pub use output::Certificate;

/// Engine version recorded in every certificate.
pub const ENGINE_VERSION: &str = concat!("htsched-certify/", env!("CARGO_PKG_VERSION"));

/// Reports progress in [0, 1] while a certificate is computed, and asks whether to stop. Called
/// from the worker thread.
pub trait Progress: Send + Sync {
    fn report(&self, fraction: f64);

    /// True once the caller no longer wants the certificate: the engine then stops at its next
    /// checkpoint with [`CertifyError::Cancelled`]. Checkpoints: every batch of a segment, every
    /// policy-iteration step, correction sweep and series term inside the solver, every
    /// bisection step, Φ window and tube origin; none is further apart than one factorisation
    /// and one batched product (at most `budget::BATCH_BYTES` of columns).
    fn cancelled(&self) -> bool {
        false
    }
}

/// `Err(Cancelled)` once `progress` asks to stop.
pub(crate) fn checkpoint(progress: &dyn Progress) -> Result<()> {
    if progress.cancelled() {
        Err(CertifyError::Cancelled)
    } else {
        Ok(())
    }
}

/// Ignore progress.
pub struct NoProgress;
impl Progress for NoProgress {
    fn report(&self, _fraction: f64) {}
}

/// Validate the input (naming the failing τ, state, action and field) and compute the whole
/// certificate. CPU-bound: call from a blocking thread, never from the async runtime.
pub fn certify(input: &PathInput, progress: &dyn Progress) -> Result<Certificate> {
    engine::run(input, progress, &Limits::UNLIMITED)
}

/// [`certify`] held to `limits`: refused before any solve when the estimate is over them
/// ([`CertifyError::OverLimit`]), and stopped with the same error once the solves actually made
/// pass `limits.max_solves` (kinks cost solves the estimate cannot foresee).
pub fn certify_within(
    input: &PathInput,
    progress: &dyn Progress,
    limits: &Limits,
) -> Result<Certificate> {
    engine::run(input, progress, limits)
}

/// Validate only (cheap): used by the API to answer 400/422 before queueing a job.
pub fn validate(input: &PathInput) -> Result<()> {
    engine::validate(input).map(|_| ())
}

/// Validate and estimate the job's size (points, solves, work, bytes) without solving anything:
/// used by the API to refuse a job over the server's [`Limits`] before it is queued.
pub fn assess(input: &PathInput) -> Result<Estimate> {
    engine::validate(input)
}

/// Regimes of the paper's ring example (App. F).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RingRegime {
    Length,
    Curvature,
    Kink,
}

/// The paper's ring path (App. F, SPEC §2.5): `n` states on a ring, actions L/N/R, ε-uniform
/// mixing, a smooth von Mises reward bump whose continuous centre moves with τ; `k` knots.
pub fn ring_example(regime: RingRegime, n: usize, k: usize) -> Result<PathInput> {
    ring::ring_example(regime, n, k)
}
