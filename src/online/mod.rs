//! The online scheduler core (SPEC §1, paper §5): sessions, replay windows, drift proxies at
//! ticks, EMA smoothing with hysteresis, and the hyperparameter schedule.
//!
//! Nothing here knows about HTTP. Session state is plain serde data. Invariants:
//! - a batch is validated whole before anything is applied (a refused batch changes nothing);
//! - proxies are evaluated only at ticks (steps that are multiples of `h`) and depend only on the
//!   transitions with step ≤ tick, never on how the stream was cut into batches.

pub mod batch;
pub mod bellman;
pub mod config;
pub mod error;
pub mod features;
pub mod gap;
pub mod journal;
pub mod schedule;
pub mod session;
pub mod smoothing;
pub mod store;
pub mod tracking;
pub mod window;

pub use config::{SessionConfig, SessionConfigInput};
pub use error::{OnlineError, Result};
pub use schedule::{
    HistoryEntry, Multipliers, ProxyReport, RawProxies, Regime, Schedule, SmoothedProxies,
};
pub use session::{
    ActionColumn, IngestOutcome, QSnapshot, Session, SessionDetail, SessionSummary,
    SnapshotOutcome, TransitionBatch,
};
pub use store::{
    CreateSession, Namespace, SessionHandle, SessionStore, StoreLimits, DEFAULT_MAX_LABELS,
    DEFAULT_MAX_LABEL_BYTES,
};
