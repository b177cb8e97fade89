//! The set of live sessions. Each session sits behind its own mutex so a tick in one session
//! never blocks another; a `watch` channel per session carries schedule changes to long-polls and
//! Server-Sent Events.
//!
//! Namespaces: every session belongs to one tenant, and ids are unique only within it. Every
//! lookup names the tenant, so one tenant's ids cannot reach, list or collide with another's; a
//! [`Namespace`] is the store seen by one tenant. The tenant `""` is the single namespace of a
//! server without authentication. The session cap counts every tenant's sessions.
//!
//! Locking: the store's map lock is held only to look up, insert or remove an `Arc`; all work on
//! a session happens under that session's own `std::sync::Mutex` (ticks are short, CPU-bound and
//! never await). A poisoned session mutex (a panic mid-ingest) is recovered rather than
//! propagated: validation runs before any mutation, so the state is consistent.

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock, RwLock};

use tokio::sync::watch;

use crate::durability::Lsn;
use crate::online::journal::{self, Journal};
use crate::online::session::{labels_bytes, now_ms, DEFAULT_HISTORY_LEN, HISTORY_ENTRY_BYTES};
use crate::online::{
    HistoryEntry, IngestOutcome, OnlineError, QSnapshot, Result, Schedule, Session, SessionConfig,
    SessionConfigInput, SessionDetail, SessionSummary, SnapshotOutcome, TransitionBatch,
};

/// Server-wide caps the store enforces.
#[derive(Clone, Debug)]
pub struct StoreLimits {
    pub max_sessions: usize,
    /// A session whose config's memory estimate (labels included) exceeds this is refused at
    /// creation.
    pub max_session_bytes: u64,
    /// Labels per session at most.
    pub max_labels: usize,
    /// Bytes of one label (key plus value) at most.
    pub max_label_bytes: usize,
    /// The sum of every live session's reservation (its memory estimate at full windows and a
    /// full history ring, labels included) at most; a creation past it is refused (429). It is
    /// what keeps `max_sessions` full-sized sessions from outgrowing the machine.
    pub max_total_session_bytes: u64,
}

/// Defaults of the label caps (the config's `limits.max_labels`, `limits.max_label_bytes`).
pub const DEFAULT_MAX_LABELS: usize = 64;
pub const DEFAULT_MAX_LABEL_BYTES: usize = 1024;

/// What a session is created from: an id (a fresh uuid when `None`), the partial config and the
/// labels. The HTTP bodies that carry it are `crate::wire::session`'s.
#[derive(Clone, Debug, Default)]
pub struct CreateSession {
    pub id: Option<String>,
    pub config: SessionConfigInput,
    pub labels: BTreeMap<String, String>,
}

/// A [`CreateSession`] from the JSON object `{id?, config?, labels?}` (the core's own tests).
#[cfg(test)]
pub(crate) fn create_body(body: serde_json::Value) -> CreateSession {
    let object = body.as_object().expect("an object");
    assert!(
        object
            .keys()
            .all(|k| ["id", "config", "labels"].contains(&k.as_str())),
        "{body}"
    );
    CreateSession {
        id: object
            .get("id")
            .map(|id| id.as_str().expect("a string id").to_owned()),
        config: object
            .get("config")
            .map(|c| serde_json::from_value(c.clone()).expect("a config"))
            .unwrap_or_default(),
        labels: object
            .get("labels")
            .map(|l| serde_json::from_value(l.clone()).expect("labels"))
            .unwrap_or_default(),
    }
}

/// Longest accepted session id; ids are also limited to `[A-Za-z0-9._-]` so they are safe in
/// paths and metric labels.
pub const MAX_ID_LEN: usize = 128;

/// Sessions by tenant, then by id.
type Tenants = HashMap<String, HashMap<String, Arc<SessionHandle>>>;

pub struct SessionStore {
    limits: StoreLimits,
    history_len: usize,
    sessions: RwLock<Tenants>,
    /// The write-ahead log, when the server has a data directory (attached before serving).
    journal: OnceLock<Arc<Journal>>,
    /// The serial number of the next session incarnation (see `online::journal`).
    next_sid: AtomicU64,
    /// The sum of live sessions' reservations; changed only under the map's write lock.
    reserved_bytes: AtomicU64,
}

fn check_id(id: &str) -> Result<()> {
    let ok = !id.is_empty()
        && id.len() <= MAX_ID_LEN
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(())
    } else {
        Err(OnlineError::InvalidConfig {
            field: "id".into(),
            message: format!("must be 1..={MAX_ID_LEN} characters of [A-Za-z0-9._-], got {id:?}"),
        })
    }
}

impl SessionStore {
    pub fn new(limits: StoreLimits) -> Self {
        SessionStore {
            limits,
            history_len: DEFAULT_HISTORY_LEN,
            sessions: RwLock::new(HashMap::new()),
            journal: OnceLock::new(),
            next_sid: AtomicU64::new(1),
            reserved_bytes: AtomicU64::new(0),
        }
    }

    /// What a session of `config` and `labels` may grow to: full windows, a full history ring
    /// and its labels. Reserved against `max_total_session_bytes` while the session lives.
    fn reservation(&self, config: &SessionConfig, labels: &BTreeMap<String, String>) -> u64 {
        config.memory_estimate_bytes()
            + self.history_len as u64 * HISTORY_ENTRY_BYTES
            + labels_bytes(labels)
    }

    /// The sum of every live session's reservation (see [`StoreLimits::max_total_session_bytes`]).
    pub fn reserved_bytes(&self) -> u64 {
        self.reserved_bytes.load(Ordering::SeqCst)
    }

    /// Bound every new session's per-tick history ring (the server's `limits.history_len`).
    pub fn with_history_len(mut self, history_len: usize) -> Self {
        self.history_len = history_len;
        self
    }

    pub fn limits(&self) -> &StoreLimits {
        &self.limits
    }

    /// Log every accepted mutation from now on (`online::journal::Journal::open` does this).
    pub(crate) fn attach_journal(&self, journal: Arc<Journal>) {
        let _ = self.journal.set(journal);
    }

    /// The journal, when the sessions are durable.
    pub fn journal(&self) -> Option<&Arc<Journal>> {
        self.journal.get()
    }

    /// Resolve once record `lsn` (0: none) is acknowledged by the journal's fsync policy; at
    /// once without a journal.
    pub async fn durable(&self, lsn: Lsn) -> Result<()> {
        match self.journal.get() {
            Some(journal) if lsn > 0 => journal.wait(lsn).await,
            _ => Ok(()),
        }
    }

    pub(crate) fn next_sid(&self) -> u64 {
        self.next_sid.load(Ordering::SeqCst)
    }

    pub(crate) fn set_next_sid(&self, sid: u64) {
        self.next_sid.fetch_max(sid, Ordering::SeqCst);
    }

    /// Every live session with its tenant (for snapshots and start-up metrics).
    pub fn handles(&self) -> Vec<(String, Arc<SessionHandle>)> {
        self.map_read()
            .iter()
            .flat_map(|(tenant, own)| own.values().map(|h| (tenant.clone(), h.clone())))
            .collect()
    }

    /// Put a recovered session back, without logging and whatever the caps (it was accepted
    /// under the caps of its time).
    pub(crate) fn restore(
        &self,
        tenant: &str,
        sid: u64,
        mut session: Session,
        last_lsn: Lsn,
    ) -> Arc<SessionHandle> {
        session.set_history_len(self.history_len);
        let id = session.id.clone();
        let reserved = self.reservation(&session.config, &session.labels);
        let handle = Arc::new(SessionHandle::with_identity(
            session,
            sid,
            self.journal.get().cloned(),
            reserved,
        ));
        handle.set_last_lsn(last_lsn);
        let mut map = self.map_write();
        if let Some(old) = map
            .entry(tenant.to_owned())
            .or_default()
            .insert(id, handle.clone())
        {
            self.release(&old);
        }
        self.reserved_bytes.fetch_add(reserved, Ordering::SeqCst);
        handle
    }

    /// Give back the reservation of a session just taken out of the map (map lock held).
    fn release(&self, handle: &SessionHandle) {
        self.reserved_bytes
            .fetch_sub(handle.reserved_bytes, Ordering::SeqCst);
    }

    /// Remove the recovered session `handle` (a logged delete), leaving a newer one of the
    /// same id alone.
    pub(crate) fn remove_incarnation(&self, handle: &SessionHandle) {
        let mut map = self.map_write();
        for own in map.values_mut() {
            if own.get(handle.id()).is_some_and(|h| h.sid == handle.sid) {
                if let Some(removed) = own.remove(handle.id()) {
                    self.release(&removed);
                }
            }
        }
        map.retain(|_, own| !own.is_empty());
    }

    fn map_read(&self) -> std::sync::RwLockReadGuard<'_, Tenants> {
        self.sessions.read().unwrap_or_else(|e| e.into_inner())
    }

    fn map_write(&self) -> std::sync::RwLockWriteGuard<'_, Tenants> {
        self.sessions.write().unwrap_or_else(|e| e.into_inner())
    }

    /// Labels within `max_labels` and `max_label_bytes` (400 naming the label otherwise).
    fn check_labels(&self, labels: &BTreeMap<String, String>) -> Result<()> {
        if labels.len() > self.limits.max_labels {
            return Err(OnlineError::InvalidConfig {
                field: "labels".into(),
                message: format!(
                    "{} labels, above the server's limit of {} (`limits.max_labels`)",
                    labels.len(),
                    self.limits.max_labels
                ),
            });
        }
        for (key, value) in labels {
            let bytes = key.len() + value.len();
            if bytes > self.limits.max_label_bytes {
                let shown: String = key.chars().take(64).collect();
                return Err(OnlineError::InvalidConfig {
                    field: format!("labels.{shown}"),
                    message: format!(
                        "label of {bytes} bytes (key and value), above the server's limit of {} \
                         (`limits.max_label_bytes`)",
                        self.limits.max_label_bytes
                    ),
                });
            }
        }
        Ok(())
    }

    /// The store as `tenant` sees it.
    pub fn namespace(self: &Arc<Self>, tenant: &str) -> Namespace {
        Namespace {
            store: Arc::clone(self),
            tenant: Arc::from(tenant),
        }
    }

    /// Create a session of `tenant` (a fresh id when none is given). Refuses an id the tenant
    /// already has, a bad config, or a server cap.
    pub fn create(&self, tenant: &str, request: CreateSession) -> Result<Arc<SessionHandle>> {
        let config = SessionConfig::resolve(&request.config)?;
        self.check_labels(&request.labels)?;
        let estimate = self.reservation(&config, &request.labels);
        if estimate > self.limits.max_session_bytes {
            return Err(OnlineError::InvalidConfig {
                field: "w1".into(),
                message: format!(
                    "memory estimate {estimate} bytes exceeds the per-session budget of {} bytes \
                     (lower w1, transitions_per_step or the feature dimension)",
                    self.limits.max_session_bytes
                ),
            });
        }
        let id = match request.id {
            Some(id) => {
                check_id(&id)?;
                id
            }
            None => uuid::Uuid::new_v4().to_string(),
        };
        let mut map = self.map_write();
        if map.get(tenant).is_some_and(|own| own.contains_key(&id)) {
            return Err(OnlineError::SessionExists { id });
        }
        let live: usize = map.values().map(HashMap::len).sum();
        if live >= self.limits.max_sessions {
            return Err(OnlineError::LimitExceeded {
                limit: "max_sessions".into(),
                message: format!("{live} sessions are live already"),
            });
        }
        let reserved = self.reserved_bytes();
        if reserved.saturating_add(estimate) > self.limits.max_total_session_bytes {
            return Err(OnlineError::LimitExceeded {
                limit: "max_total_session_bytes".into(),
                message: format!(
                    "the live sessions reserve {reserved} bytes; this one needs {estimate} more, \
                     past the server's budget of {} bytes (delete sessions, or lower w1 or \
                     `limits.history_len`)",
                    self.limits.max_total_session_bytes
                ),
            });
        }
        let mut session = Session::new(id.clone(), request.labels, config);
        session.set_history_len(self.history_len);
        let sid = self.next_sid.fetch_add(1, Ordering::SeqCst);
        let journal = self.journal.get().cloned();
        // Logged under the map lock, so a create and a delete of one id are logged in order.
        let lsn = journal.as_ref().map_or(0, |j| {
            j.append(&journal::encode_create(
                sid,
                tenant,
                &session,
                &session.config,
            ))
        });
        let handle = Arc::new(SessionHandle::with_identity(
            session, sid, journal, estimate,
        ));
        handle.set_last_lsn(lsn);
        map.entry(tenant.to_owned())
            .or_default()
            .insert(id, handle.clone());
        self.reserved_bytes.fetch_add(estimate, Ordering::SeqCst);
        Ok(handle)
    }

    /// `tenant`'s session `id`; another tenant's session of the same id is not found.
    pub fn get(&self, tenant: &str, id: &str) -> Result<Arc<SessionHandle>> {
        self.map_read()
            .get(tenant)
            .and_then(|own| own.get(id))
            .cloned()
            .ok_or_else(|| OnlineError::SessionNotFound { id: id.to_string() })
    }

    /// Every session of `tenant`, summarised, sorted by id.
    pub fn list(&self, tenant: &str) -> Vec<SessionSummary> {
        let handles: Vec<Arc<SessionHandle>> = self
            .map_read()
            .get(tenant)
            .map(|own| own.values().cloned().collect())
            .unwrap_or_default();
        let mut out: Vec<SessionSummary> = handles.iter().map(|h| h.summary()).collect();
        out.sort_by(|a, b| a.id.cmp(&b.id));
        out
    }

    /// Delete `tenant`'s session `id`; returns the LSN of the logged delete (0 without a
    /// journal), to wait on with [`SessionStore::durable`] before acknowledging.
    pub fn delete(&self, tenant: &str, id: &str) -> Result<Lsn> {
        let mut map = self.map_write();
        let own = map
            .get_mut(tenant)
            .ok_or_else(|| OnlineError::SessionNotFound { id: id.to_string() })?;
        let handle = own
            .remove(id)
            .ok_or_else(|| OnlineError::SessionNotFound { id: id.to_string() })?;
        if own.is_empty() {
            map.remove(tenant);
        }
        self.release(&handle);
        Ok(self.log_delete(&handle))
    }

    fn log_delete(&self, handle: &SessionHandle) -> Lsn {
        self.journal
            .get()
            .map_or(0, |j| j.append(&journal::encode_delete(handle.sid)))
    }

    /// Remove every session whose last accepted request is more than `ttl_ms` before `now_ms`;
    /// returns the `(tenant, id)` of each one removed. Sessions in use by a request right now
    /// are kept for the next sweep: only the map lock is taken, a session's own lock is tried.
    pub fn expire_idle(&self, now_ms: u64, ttl_ms: u64) -> Vec<(String, String)> {
        let idle = |handle: &SessionHandle| match handle.state.try_lock() {
            Ok(session) => session.last_activity_ms.saturating_add(ttl_ms) < now_ms,
            Err(_) => false,
        };
        let mut expired = Vec::new();
        let mut map = self.map_write();
        for (tenant, own) in map.iter_mut() {
            own.retain(|id, handle| {
                let keep = !idle(handle);
                if !keep {
                    expired.push((tenant.clone(), id.clone()));
                    self.release(handle);
                    self.log_delete(handle);
                }
                keep
            });
        }
        map.retain(|_, own| !own.is_empty());
        expired
    }

    /// Live sessions over every tenant.
    pub fn len(&self) -> usize {
        self.map_read().values().map(HashMap::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The store as one tenant sees it: every call stays inside the tenant's namespace. Cheap to
/// clone.
#[derive(Clone)]
pub struct Namespace {
    store: Arc<SessionStore>,
    tenant: Arc<str>,
}

impl Namespace {
    pub fn tenant(&self) -> &str {
        &self.tenant
    }

    pub fn create(&self, request: CreateSession) -> Result<Arc<SessionHandle>> {
        self.store.create(&self.tenant, request)
    }

    pub fn get(&self, id: &str) -> Result<Arc<SessionHandle>> {
        self.store.get(&self.tenant, id)
    }

    pub fn list(&self) -> Vec<SessionSummary> {
        self.store.list(&self.tenant)
    }

    pub fn delete(&self, id: &str) -> Result<Lsn> {
        self.store.delete(&self.tenant, id)
    }

    /// See [`SessionStore::durable`].
    pub async fn durable(&self, lsn: Lsn) -> Result<()> {
        self.store.durable(lsn).await
    }
}

/// A live session: the state behind a mutex and the channel that announces schedule changes.
pub struct SessionHandle {
    id: String,
    /// The incarnation's serial number in the journal.
    sid: u64,
    state: Mutex<Session>,
    updates: watch::Sender<Schedule>,
    journal: Option<Arc<Journal>>,
    /// LSN of the last logged mutation in the state; written under the session lock.
    last_lsn: AtomicU64,
    /// What the session holds of the store's `max_total_session_bytes` budget.
    reserved_bytes: u64,
}

impl SessionHandle {
    pub fn new(session: Session) -> Self {
        Self::with_identity(session, 0, None, 0)
    }

    fn with_identity(
        session: Session,
        sid: u64,
        journal: Option<Arc<Journal>>,
        reserved_bytes: u64,
    ) -> Self {
        let (updates, _) = watch::channel(session.schedule().clone());
        SessionHandle {
            id: session.id.clone(),
            sid,
            state: Mutex::new(session),
            updates,
            journal,
            last_lsn: AtomicU64::new(0),
            reserved_bytes,
        }
    }

    pub(crate) fn sid(&self) -> u64 {
        self.sid
    }

    /// LSN of the last logged mutation applied to this session (0 without a journal).
    pub fn last_lsn(&self) -> Lsn {
        self.last_lsn.load(Ordering::SeqCst)
    }

    pub(crate) fn set_last_lsn(&self, lsn: Lsn) {
        self.last_lsn.store(lsn, Ordering::SeqCst);
    }

    /// Tell subscribers the current schedule (after recovery rebuilt the state).
    pub(crate) fn announce(&self) {
        self.updates.send_replace(self.schedule());
    }

    /// Resolve once record `lsn` (from an outcome) is acknowledged by the fsync policy.
    pub async fn durable(&self, lsn: Lsn) -> Result<()> {
        match &self.journal {
            Some(journal) if lsn > 0 => journal.wait(lsn).await,
            _ => Ok(()),
        }
    }

    pub fn id(&self) -> &str {
        &self.id
    }

    fn lock(&self) -> MutexGuard<'_, Session> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Run `f` on the session under its lock (tests, snapshots, advanced callers).
    pub fn with_session<T>(&self, f: impl FnOnce(&mut Session) -> T) -> T {
        f(&mut self.lock())
    }

    /// Validate and apply a batch; notify subscribers if the schedule version moved. With a
    /// journal the batch is logged (`outcome.lsn`); wait on [`SessionHandle::durable`] before
    /// acknowledging it.
    pub fn ingest(&self, batch: TransitionBatch) -> Result<IngestOutcome> {
        // Encoded before the lock; the logged time replaces the session's clock read, so a
        // replay sets the same `last_activity_ms`.
        let ts = now_ms();
        let record = self
            .journal
            .as_ref()
            .map(|j| (j, journal::encode_ingest(self.sid, ts, &batch)));
        let mut session = self.lock();
        let mut outcome = session.ingest(batch)?;
        if let Some((journal, record)) = record {
            session.last_activity_ms = ts;
            outcome.lsn = journal.append(&record);
            self.set_last_lsn(outcome.lsn);
        }
        drop(session);
        if outcome.updates > 0 {
            self.updates.send_replace(outcome.schedule.clone());
        }
        Ok(outcome)
    }

    /// Record a Q snapshot (logged like a batch).
    pub fn q_snapshot(&self, snapshot: QSnapshot) -> Result<SnapshotOutcome> {
        let ts = now_ms();
        let record = self
            .journal
            .as_ref()
            .map(|j| (j, journal::encode_q_snapshot(self.sid, ts, &snapshot)));
        let mut session = self.lock();
        let mut outcome = session.q_snapshot(snapshot)?;
        if let Some((journal, record)) = record {
            session.last_activity_ms = ts;
            outcome.lsn = journal.append(&record);
            self.set_last_lsn(outcome.lsn);
        }
        Ok(outcome)
    }

    pub fn schedule(&self) -> Schedule {
        self.lock().schedule().clone()
    }

    /// Receives the schedule after every applied update (for long-poll and SSE).
    pub fn subscribe(&self) -> tokio::sync::watch::Receiver<Schedule> {
        self.updates.subscribe()
    }

    pub fn detail(&self) -> SessionDetail {
        self.lock().detail()
    }

    pub fn summary(&self) -> SessionSummary {
        self.lock().summary()
    }

    pub fn history(&self) -> Vec<HistoryEntry> {
        self.lock().history()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn store(max_sessions: usize) -> Arc<SessionStore> {
        Arc::new(SessionStore::new(StoreLimits {
            max_sessions,
            max_session_bytes: 64 * 1024 * 1024,
            max_labels: 4,
            max_label_bytes: 32,
            max_total_session_bytes: u64::MAX,
        }))
    }

    fn create(store: &SessionStore, body: serde_json::Value) -> Result<Arc<SessionHandle>> {
        store.create("", create_body(body))
    }

    fn batch(n: usize) -> TransitionBatch {
        serde_json::from_value(json!({
            "s": vec![0; n], "a": vec![0; n], "r": vec![1.0; n], "s_next": vec![0; n]
        }))
        .unwrap()
    }

    #[test]
    fn sessions_are_created_listed_found_and_deleted() {
        let store = store(10);
        let a = create(&store, json!({"id": "run-1", "labels": {"env": "ring"}})).unwrap();
        assert_eq!(a.id(), "run-1");
        let b = create(&store, json!({})).unwrap();
        assert_eq!(b.id().len(), 36, "a fresh uuid");
        assert_eq!(store.len(), 2);
        let ids: Vec<String> = store.list("").into_iter().map(|s| s.id).collect();
        let mut sorted = ids.clone();
        sorted.sort();
        assert_eq!(ids, sorted);
        assert_eq!(
            store.get("", "run-1").unwrap().detail().labels["env"],
            "ring"
        );
        store.delete("", "run-1").unwrap();
        assert!(matches!(
            store.get("", "run-1"),
            Err(OnlineError::SessionNotFound { .. })
        ));
        assert!(matches!(
            store.delete("", "run-1"),
            Err(OnlineError::SessionNotFound { .. })
        ));
        assert_eq!(store.len(), 1);
    }

    #[test]
    fn duplicate_ids_caps_bad_ids_and_bad_configs_are_refused() {
        let store = store(2);
        create(&store, json!({"id": "x"})).unwrap();
        assert!(matches!(
            create(&store, json!({"id": "x"})),
            Err(OnlineError::SessionExists { .. })
        ));
        assert!(matches!(
            create(&store, json!({"id": "a/b"})),
            Err(OnlineError::InvalidConfig { field, .. }) if field == "id"
        ));
        assert!(matches!(
            create(&store, json!({"config": {"w2": 7}})),
            Err(OnlineError::InvalidConfig { field, .. }) if field == "w2"
        ));
        create(&store, json!({})).unwrap();
        assert!(matches!(
            create(&store, json!({})),
            Err(OnlineError::LimitExceeded { limit, .. }) if limit == "max_sessions"
        ));
    }

    #[test]
    fn sessions_reserve_their_full_size_against_the_total_budget() {
        let limits = |budget: u64| StoreLimits {
            max_sessions: 100,
            max_session_bytes: u64::MAX,
            max_labels: 4,
            max_label_bytes: 32,
            max_total_session_bytes: budget,
        };
        let probe = SessionStore::new(limits(u64::MAX)).with_history_len(100);
        create(&probe, json!({"id": "one"})).unwrap();
        let one = probe.reserved_bytes();
        // full windows and a full ring, though nothing was ingested yet
        let config = SessionConfig::resolve(&SessionConfigInput::default()).unwrap();
        assert_eq!(
            one,
            config.memory_estimate_bytes() + 100 * HISTORY_ENTRY_BYTES
        );
        probe.delete("", "one").unwrap();
        assert_eq!(
            probe.reserved_bytes(),
            0,
            "a delete gives the reservation back"
        );

        // room for two and a half default sessions: the third is refused, by name
        let store = SessionStore::new(limits(one * 5 / 2)).with_history_len(100);
        create(&store, json!({"id": "a"})).unwrap();
        create(&store, json!({"id": "b"})).unwrap();
        assert!(matches!(
            create(&store, json!({"id": "c"})),
            Err(OnlineError::LimitExceeded { limit, .. }) if limit == "max_total_session_bytes"
        ));
        // a smaller session still fits; labels count in what it reserves
        create(
            &store,
            json!({"id": "small", "config": {"w1": 100, "w2": 300, "h": 50}}),
        )
        .unwrap();
        store.delete("", "a").unwrap();
        create(&store, json!({"id": "c"})).unwrap();
        // expiry gives reservations back too
        let before = store.reserved_bytes();
        assert!(before > 0);
        assert_eq!(store.expire_idle(u64::MAX, 0).len(), 3);
        assert_eq!(store.reserved_bytes(), 0);
    }

    #[test]
    fn tenants_have_separate_namespaces_and_share_the_session_cap() {
        let store = store(3);
        let a = store.namespace("team-a");
        let b = store.namespace("team-b");
        let body = |id: &str| create_body(json!({"id": id}));
        a.create(body("run-1")).unwrap();
        // the same id in another namespace is another session
        b.create(body("run-1")).unwrap();
        assert!(matches!(
            a.create(body("run-1")),
            Err(OnlineError::SessionExists { .. })
        ));
        a.get("run-1").unwrap().ingest(batch(3)).unwrap();
        assert_eq!(a.get("run-1").unwrap().summary().step, 3);
        assert_eq!(b.get("run-1").unwrap().summary().step, 0);
        a.create(body("only-a")).unwrap();
        let ids = |ns: &Namespace| ns.list().into_iter().map(|s| s.id).collect::<Vec<_>>();
        assert_eq!(ids(&a), ["only-a", "run-1"]);
        assert_eq!(ids(&b), ["run-1"]);
        assert!(matches!(
            b.get("only-a"),
            Err(OnlineError::SessionNotFound { .. })
        ));
        assert!(matches!(
            b.delete("only-a"),
            Err(OnlineError::SessionNotFound { .. })
        ));
        assert!(store.namespace("").list().is_empty());
        // three sessions over both tenants reach the cap of 3
        assert!(matches!(
            store.namespace("team-c").create(body("x")),
            Err(OnlineError::LimitExceeded { .. })
        ));
        b.delete("run-1").unwrap();
        assert!(a.get("run-1").is_ok(), "b's delete left a's session alone");
        assert_eq!(store.len(), 2);
    }

    #[test]
    fn labels_are_capped_in_count_and_size_and_counted_in_the_sessions_memory() {
        let store = store(10);
        let labels = |n: usize, len: usize| -> serde_json::Value {
            (0..n)
                .map(|i| (format!("k{i}"), serde_json::Value::from("v".repeat(len))))
                .collect::<serde_json::Map<_, _>>()
                .into()
        };
        assert!(matches!(
            create(&store, json!({"labels": labels(5, 1)})),
            Err(OnlineError::InvalidConfig { field, message }) if field == "labels" && message.contains("max_labels")
        ));
        assert!(matches!(
            create(&store, json!({"labels": labels(1, 31)})),
            Err(OnlineError::InvalidConfig { field, message }) if field == "labels.k0" && message.contains("max_label_bytes")
        ));
        let bare = create(&store, json!({})).unwrap().detail().memory_bytes;
        let labelled = create(&store, json!({"labels": labels(4, 30)}))
            .unwrap()
            .detail()
            .memory_bytes;
        assert!(labelled >= bare + 4 * 32, "{bare} → {labelled}");
        assert!(store.len() == 2);
    }

    #[test]
    fn idle_sessions_expire_and_active_ones_stay() {
        let store = store(10);
        let a = store.namespace("team-a");
        let body = |id: &str| create_body(json!({"id": id}));
        let old = a.create(body("old")).unwrap();
        a.create(body("fresh")).unwrap();
        store.namespace("").create(body("other")).unwrap();
        let now = crate::online::session::now_ms();
        old.with_session(|s| s.last_activity_ms = now - 10_000);
        assert!(store.expire_idle(now, 60_000).is_empty());
        assert_eq!(
            store.expire_idle(now, 5_000),
            vec![("team-a".to_owned(), "old".to_owned())]
        );
        assert!(a.get("old").is_err());
        assert!(a.get("fresh").is_ok());
        assert_eq!(store.len(), 2);
    }

    #[test]
    fn a_session_over_the_memory_budget_is_refused_at_creation() {
        let store = store(10);
        let huge = json!({"config": {"w1": 10_000_000, "features": {"vector": {"dim": 512}}}});
        assert!(matches!(
            create(&store, huge),
            Err(OnlineError::InvalidConfig { field, message }) if field == "w1" && message.contains("budget")
        ));
        assert!(store.is_empty());
    }

    #[test]
    fn subscribers_see_every_applied_update_and_only_those() {
        let store = store(10);
        let h = create(
            &store,
            json!({"config": {"w1": 4, "w2": 4, "h": 4, "min_samples": 1, "minibatch": 0}}),
        )
        .unwrap();
        let mut rx = h.subscribe();
        assert_eq!(rx.borrow_and_update().version, 0);
        // Constant rewards: no drift, the schedule is held, nothing is announced.
        h.ingest(batch(12)).unwrap();
        assert!(!rx.has_changed().unwrap());
        let mut drifting = batch(4);
        drifting.r = vec![5.0; 4];
        let out = h.ingest(drifting).unwrap();
        assert_eq!(out.updates, 1);
        assert!(rx.has_changed().unwrap());
        assert_eq!(rx.borrow_and_update().version, 1);
        assert_eq!(h.schedule().version, 1);
        assert_eq!(h.history().len(), 4);
        assert_eq!(h.summary().version, 1);
    }

    #[test]
    fn the_history_ring_is_bounded_by_the_store_setting() {
        let store = SessionStore::new(StoreLimits {
            max_sessions: 10,
            max_session_bytes: 64 * 1024 * 1024,
            max_labels: 4,
            max_label_bytes: 32,
            max_total_session_bytes: u64::MAX,
        })
        .with_history_len(3);
        let h = create(&store, json!({"config": {"h": 1, "w1": 2, "w2": 2}})).unwrap();
        h.ingest(batch(10)).unwrap();
        let ticks: Vec<u64> = h.history().iter().map(|e| e.tick).collect();
        assert_eq!(ticks, [8, 9, 10]);
        let d = h.detail();
        assert_eq!((d.ticks_total, d.transitions_total), (10, 10));
        assert!(d.memory_bytes > 0);
    }
}

#[cfg(test)]
mod reservation_tests {
    use super::*;
    use serde_json::json;

    /// Stream `batches` batches of 2,000 transitions from `row(i) -> (s or key, a, next)` and
    /// return the largest `memory_bytes` seen next to the session's reservation.
    fn worst_against_reserved(
        config: serde_json::Value,
        vector: bool,
        batches: u64,
        row: impl Fn(u64) -> (u64, u64, u64),
    ) -> (u64, u64) {
        let store = SessionStore::new(StoreLimits {
            max_sessions: 10,
            max_session_bytes: u64::MAX,
            max_labels: 4,
            max_label_bytes: 32,
            max_total_session_bytes: u64::MAX,
        });
        let session = store
            .create("", create_body(json!({"config": config})))
            .unwrap();
        let reserved = store.reserved_bytes();
        let mut worst = 0;
        for b in 0..batches {
            let rows: Vec<_> = (b * 2_000..(b + 1) * 2_000).map(|i| (row(i), i)).collect();
            let r: Vec<f64> = rows.iter().map(|&(_, i)| ((i * 31) % 17) as f64).collect();
            let a: Vec<u64> = rows.iter().map(|&((_, a, _), _)| a).collect();
            let body = if vector {
                let key: Vec<u64> = rows.iter().map(|&((k, _, _), _)| k).collect();
                let phi: Vec<[f64; 2]> =
                    rows.iter().map(|&((_, _, x), _)| [x as f64, 1.0]).collect();
                json!({"key": key, "a": a, "r": r, "phi_next": phi})
            } else {
                let s: Vec<u64> = rows.iter().map(|&((s, _, _), _)| s).collect();
                let x: Vec<u64> = rows.iter().map(|&((_, _, x), _)| x).collect();
                json!({"s": s, "a": a, "r": r, "s_next": x})
            };
            session
                .ingest(serde_json::from_value(body).unwrap())
                .unwrap();
            worst = worst.max(session.detail().memory_bytes);
        }
        (worst, reserved)
    }

    /// A worst-case stream: its name, the session config, whether it is a vector session, how
    /// many batches, and each row's (state or key, action, next state).
    type Case = (
        &'static str,
        serde_json::Value,
        bool,
        u64,
        fn(u64) -> (u64, u64, u64),
    );

    /// The reservation is an upper bound of what a session holds, on the streams that make it
    /// largest: every transition its own key and next state (default windows), every key of a
    /// declared key space eligible (the tracking signal's references fill), and a vector
    /// session whose every transition is its own key and cluster.
    #[test]
    fn a_session_never_holds_more_than_it_reserved() {
        let cases: [Case; 4] = [
            (
                "distinct keys, default windows",
                json!({}),
                false,
                12,
                |i| (i, 0, i),
            ),
            (
                "distinct keys, small windows",
                json!({"w1": 200, "w2": 600, "h": 50}),
                false,
                6,
                |i| (i, 0, i % 1000),
            ),
            (
                "a declared key space, every key eligible",
                json!({"w1": 2000, "w2": 6000, "h": 500, "preset": "tracking",
                       "features": {"tabular": {"n_states": 200, "n_actions": 4}}}),
                false,
                12,
                |i| ((i % 800) / 4, i % 4, (i * 7) % 200),
            ),
            (
                "a vector session, distinct keys",
                json!({"w1": 500, "w2": 1500, "h": 100, "features": {"vector": {"dim": 2}}}),
                true,
                6,
                |i| (i, i % 3, i % 97),
            ),
        ];
        for (name, config, vector, batches, row) in cases {
            let (worst, reserved) = worst_against_reserved(config, vector, batches, row);
            assert!(
                worst <= reserved,
                "{name}: held {worst} bytes, reserved {reserved}"
            );
        }
    }
}
