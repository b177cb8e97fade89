//! The set of live sessions. Each session sits behind its own mutex so a tick in one session
//! never blocks another; a `watch` channel per session carries schedule changes to long-polls and
//! Server-Sent Events.
//!
//! CONTRACT (skeleton): public types and method signatures are fixed; bodies by the online-core
//! owner.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::Deserialize;

use crate::online::{
    HistoryEntry, IngestOutcome, QSnapshot, Result, Schedule, SessionConfigInput, SessionDetail,
    SessionSummary, SnapshotOutcome, TransitionBatch,
};

/// Server-wide caps the store enforces.
#[derive(Clone, Debug)]
pub struct StoreLimits {
    pub max_sessions: usize,
    /// A session whose config's memory estimate exceeds this is refused at creation.
    pub max_session_bytes: u64,
}

/// `POST /v1/sessions` body.
#[derive(Clone, Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateSession {
    pub id: Option<String>,
    #[serde(default)]
    pub config: SessionConfigInput,
    #[serde(default)]
    pub labels: BTreeMap<String, String>,
}

pub struct SessionStore {
    // … (online-core owner)
}

impl SessionStore {
    /// Cheap and infallible: the server builds the store at start-up.
    pub fn new(limits: StoreLimits) -> Self {
        let _ = limits;
        SessionStore {}
    }

    /// Create a session (a fresh id when none is given). Refuses an existing id, a bad config,
    /// or a server cap.
    pub fn create(&self, request: CreateSession) -> Result<Arc<SessionHandle>> {
        let _ = request;
        todo!("online core")
    }

    pub fn get(&self, id: &str) -> Result<Arc<SessionHandle>> {
        let _ = id;
        todo!("online core")
    }

    pub fn list(&self) -> Vec<SessionSummary> {
        todo!("online core")
    }

    pub fn delete(&self, id: &str) -> Result<()> {
        let _ = id;
        todo!("online core")
    }

    pub fn len(&self) -> usize {
        0 // skeleton: the online core counts live sessions
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A live session: the state behind a mutex and the channel that announces schedule changes.
pub struct SessionHandle {
    // … (online-core owner)
}

impl SessionHandle {
    pub fn id(&self) -> &str {
        todo!("online core")
    }

    /// Validate and apply a batch; notify subscribers if the schedule version moved.
    pub fn ingest(&self, batch: TransitionBatch) -> Result<IngestOutcome> {
        let _ = batch;
        todo!("online core")
    }

    pub fn q_snapshot(&self, snapshot: QSnapshot) -> Result<SnapshotOutcome> {
        let _ = snapshot;
        todo!("online core")
    }

    pub fn schedule(&self) -> Schedule {
        todo!("online core")
    }

    /// Receives the schedule after every applied update (for long-poll and SSE).
    pub fn subscribe(&self) -> tokio::sync::watch::Receiver<Schedule> {
        todo!("online core")
    }

    pub fn detail(&self) -> SessionDetail {
        todo!("online core")
    }

    pub fn summary(&self) -> SessionSummary {
        todo!("online core")
    }

    pub fn history(&self) -> Vec<HistoryEntry> {
        todo!("online core")
    }
}
