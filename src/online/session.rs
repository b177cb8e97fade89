//! One training session: its replay windows, key accumulators, smoothing state and schedule.
//!
//! CONTRACT (skeleton): public types and method signatures are fixed; the online-core owner
//! implements the bodies and may add fields and methods, but renames none.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::online::{HistoryEntry, Result, Schedule, SessionConfig};

/// A columnar batch of transitions as sent on the wire (SPEC §1.6). Which columns are required
/// depends on the session's `features`: `tabular` needs `s`, `a`, `r`, `s_next`; `vector` needs
/// `a`, `r`, `phi_next` and either `key` or `state`. `t` is optional everywhere: when omitted,
/// transitions are numbered consecutively after the session's current step.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TransitionBatch {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t: Option<Vec<u64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s: Option<Vec<u64>>,
    /// Integer actions, or (vector sessions with continuous actions) action vectors.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub a: Option<serde_json::Value>,
    #[serde(default)]
    pub r: Vec<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub s_next: Option<Vec<u64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<Vec<u64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub phi_next: Option<Vec<Vec<f64>>>,
}

/// A Q-value snapshot (SPEC §1.3, §1.6): a B×A matrix `q` for discrete actions, or per state the
/// values of a few candidate actions (`candidates`, ragged allowed). Exactly one is given.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct QSnapshot {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub candidates: Option<Vec<Vec<f64>>>,
}

/// What an accepted batch did.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct IngestOutcome {
    /// Transitions applied (the whole batch).
    pub accepted: usize,
    /// The session's step after the batch.
    pub step: u64,
    /// Ticks evaluated while applying this batch.
    pub ticks: u64,
    /// Of those ticks, how many changed the schedule, and how many were held by hysteresis.
    pub updates: u64,
    pub holds: u64,
    pub schedule: Schedule,
    /// Wall time of each tick evaluated, for the `tick_duration_seconds` histogram.
    #[serde(skip)]
    pub tick_seconds: Vec<f64>,
}

/// What an accepted Q snapshot did.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SnapshotOutcome {
    /// min over the snapshot's states (or the configured aggregate) of best − second best.
    pub gap: f64,
    /// The kink indicator for this snapshot alone.
    pub kink: bool,
    pub schedule: Schedule,
}

/// One line of `GET /v1/sessions`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SessionSummary {
    pub id: String,
    pub step: u64,
    pub regime: crate::online::Regime,
    pub version: u64,
    /// Unix milliseconds of the last accepted request.
    pub last_activity_ms: u64,
}

/// `GET /v1/sessions/{id}`: config, counters, window fill, proxies and schedule.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SessionDetail {
    pub id: String,
    pub labels: BTreeMap<String, String>,
    pub config: SessionConfig,
    pub created_ms: u64,
    pub last_activity_ms: u64,
    pub transitions_total: u64,
    pub snapshots_total: u64,
    pub ticks_total: u64,
    pub schedule_updates_total: u64,
    pub hysteresis_holds_total: u64,
    /// Transitions currently held in the 2·w1 window, and keys with accumulators.
    pub window_transitions: u64,
    pub window_keys: u64,
    pub memory_bytes: u64,
    pub schedule: Schedule,
}

/// The session state. Plain data: serde-serialisable so it can be snapshotted.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Session {
    pub id: String,
    pub labels: BTreeMap<String, String>,
    pub config: SessionConfig,
    // … windows, accumulators, smoothing state, history (online-core owner).
}

impl Session {
    pub fn new(id: String, labels: BTreeMap<String, String>, config: SessionConfig) -> Self {
        let _ = (id, labels, config);
        todo!("online core")
    }

    /// Validate the whole batch, then apply it, evaluating every tick it crosses.
    /// On error the session is exactly as it was.
    pub fn ingest(&mut self, batch: TransitionBatch) -> Result<IngestOutcome> {
        let _ = batch;
        todo!("online core")
    }

    /// Record a Q snapshot (its gap counts at the tick that closes its period).
    pub fn q_snapshot(&mut self, snapshot: QSnapshot) -> Result<SnapshotOutcome> {
        let _ = snapshot;
        todo!("online core")
    }

    pub fn schedule(&self) -> &Schedule {
        todo!("online core")
    }

    /// The bounded per-tick history, oldest first.
    pub fn history(&self) -> Vec<HistoryEntry> {
        todo!("online core")
    }

    pub fn summary(&self) -> SessionSummary {
        todo!("online core")
    }

    pub fn detail(&self) -> SessionDetail {
        todo!("online core")
    }

    /// Bytes of state currently held (windows, accumulators, history).
    pub fn memory_bytes(&self) -> u64 {
        todo!("online core")
    }
}
