//! htsched: a drift-aware hyperparameter scheduler for reinforcement-learning trainers, and an
//! offline engine that certifies paths of tabular MDPs.
//!
//! Layout: `online/` (sessions, replay windows, proxies, smoothing, schedules) and `certify/`
//! (the exact numeric engine) are domain cores that know nothing of HTTP; `api/` is the thin
//! axum layer over them; `startup`, `config`, `telemetry` and `metrics` wire the service.

pub mod api;
pub mod certify;
pub mod cli;
pub mod config;
pub mod durability;
#[doc(hidden)]
pub mod fuzzing;
pub mod json;
pub mod metrics;
pub mod online;
pub mod server;
pub mod startup;
pub mod state;
pub mod telemetry;
pub mod wire;
