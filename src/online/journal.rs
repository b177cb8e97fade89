//! The sessions' journal: every accepted mutation (a session created, a batch or Q snapshot
//! applied, a session deleted or expired) as one record of the write-ahead log, and snapshots of
//! every session's state that let the log be truncated.
//!
//! Why replay reproduces the state exactly: a session is a deterministic function of its
//! resolved config and the sequence of mutations it accepted (its sampler is seeded from the
//! config and the tick; its clock reads are replaced by the time logged with each record). Each
//! record is appended while the session's own lock is held, right after the mutation was
//! applied, so the log orders a session's records as they were applied; a refused mutation is
//! never logged.
//!
//! Identity: every session incarnation gets a serial number `sid`, logged at its creation; later
//! records name the `sid`, not the id, so a request that raced a delete (and applied to the
//! removed session) can never replay onto a new session that reuses the id.
//!
//! Snapshots: the log is rotated at LSN `base`, then every session is serialised under its lock
//! with the LSN of its last record. At recovery a record is applied to a session only if it is
//! newer than the session's image, which makes records between `base` and the image harmless.
//! Format: CBOR (ciborium) for records and images, since session state holds maps keyed by
//! tuples and non-finite floats that JSON cannot carry exactly.

use std::collections::{BTreeMap, HashMap};
use std::io;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, Weak};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::durability::snapshot::{self, SnapshotWriter};
use crate::durability::wal::payload_crc;
use crate::durability::{self, Damage, FsyncPolicy, Lsn, Wal};
use crate::online::store::{SessionHandle, SessionStore};
use crate::online::{OnlineError, QSnapshot, Result, Session, SessionConfig, TransitionBatch};

/// What is written, borrowed from the request.
#[derive(Serialize)]
enum RecordOut<'a> {
    Create {
        sid: u64,
        tenant: &'a str,
        id: &'a str,
        labels: &'a BTreeMap<String, String>,
        config: &'a SessionConfig,
        ts: u64,
    },
    Ingest {
        sid: u64,
        ts: u64,
        batch: &'a TransitionBatch,
    },
    QSnapshot {
        sid: u64,
        ts: u64,
        snapshot: &'a QSnapshot,
    },
    Delete {
        sid: u64,
    },
}

/// What is read back: the same shape, owned.
#[derive(Deserialize)]
enum RecordIn {
    Create {
        sid: u64,
        tenant: String,
        id: String,
        labels: BTreeMap<String, String>,
        config: Box<SessionConfig>,
        ts: u64,
    },
    Ingest {
        sid: u64,
        ts: u64,
        batch: TransitionBatch,
    },
    QSnapshot {
        sid: u64,
        ts: u64,
        snapshot: QSnapshot,
    },
    Delete {
        sid: u64,
    },
}

/// A record encoded (outside any lock) and ready to append.
pub struct Encoded {
    bytes: Vec<u8>,
    crc: crc32fast::Hasher,
}

fn encode<T: Serialize>(value: &T) -> Encoded {
    let bytes = cbor(value);
    let crc = payload_crc(&bytes);
    Encoded { bytes, crc }
}

fn cbor<T: Serialize>(value: &T) -> Vec<u8> {
    let mut bytes = Vec::new();
    ciborium::into_writer(value, &mut bytes).expect("serialising to memory does not fail");
    bytes
}

pub(crate) fn encode_create(
    sid: u64,
    tenant: &str,
    session: &Session,
    config: &SessionConfig,
) -> Encoded {
    encode(&RecordOut::Create {
        sid,
        tenant,
        id: &session.id,
        labels: &session.labels,
        config,
        ts: session.created_ms,
    })
}

pub(crate) fn encode_ingest(sid: u64, ts: u64, batch: &TransitionBatch) -> Encoded {
    encode(&RecordOut::Ingest { sid, ts, batch })
}

pub(crate) fn encode_q_snapshot(sid: u64, ts: u64, snapshot: &QSnapshot) -> Encoded {
    encode(&RecordOut::QSnapshot { sid, ts, snapshot })
}

pub(crate) fn encode_delete(sid: u64) -> Encoded {
    encode(&RecordOut::Delete { sid })
}

#[derive(Serialize, Deserialize)]
struct Header {
    format: u32,
    next_sid: u64,
}

#[derive(Serialize)]
struct ImageOut<'a> {
    sid: u64,
    tenant: &'a str,
    last_lsn: Lsn,
    session: &'a Session,
}

#[derive(Deserialize)]
struct ImageIn {
    sid: u64,
    tenant: String,
    last_lsn: Lsn,
    session: Box<Session>,
}

const FORMAT: u32 = 1;

/// The snapshot image of one session, encoded under the session's lock (the image and its
/// `last_lsn` must agree). This is the one part of a snapshot that a request to the same session
/// waits for: docs/durability.md has its cost, measured by `examples/snapshot_lock.rs`.
pub fn encode_image(handle: &SessionHandle, tenant: &str) -> Vec<u8> {
    // No CRC here: the snapshot writer computes its own, outside the lock.
    handle.with_session(|session| {
        cbor(&ImageOut {
            sid: handle.sid(),
            tenant,
            last_lsn: handle.last_lsn(),
            session,
        })
    })
}

/// How the journal is kept (`[storage]`).
#[derive(Clone, Debug)]
pub struct JournalOptions {
    pub fsync: FsyncPolicy,
    /// Snapshot (and truncate the log) once this many bytes were logged since the last one.
    pub snapshot_log_bytes: u64,
}

/// What start-up found and did.
#[derive(Clone, Debug, Default)]
pub struct RecoveryReport {
    /// Sessions restored from the snapshot.
    pub from_snapshot: usize,
    /// Records of the log applied after it.
    pub records_replayed: u64,
    /// Records read but not applicable (their session was deleted in between).
    pub records_skipped: u64,
    /// Live sessions after recovery.
    pub sessions: usize,
    /// Where the log was cut short: the segment and why (a torn or corrupt tail).
    pub damage: Option<(PathBuf, Damage)>,
    /// Segments after the damage, not replayed.
    pub skipped_segments: Vec<PathBuf>,
    pub seconds: f64,
}

struct Stop {
    stopped: Mutex<bool>,
    wake: Condvar,
}

/// The open journal of a data directory.
pub struct Journal {
    dir: PathBuf,
    wal: Wal,
    options: JournalOptions,
    /// One snapshot at a time.
    snapshotting: Mutex<()>,
    stop: Arc<Stop>,
}

fn storage_error(error: impl std::fmt::Display) -> OnlineError {
    OnlineError::Storage {
        message: error.to_string(),
    }
}

impl Journal {
    /// Recover the sessions of `dir` into `store` (which must be empty), attach the journal to
    /// it, write a fresh snapshot so the log starts anew, and start the background snapshots.
    pub fn open(
        dir: &Path,
        options: JournalOptions,
        store: &Arc<SessionStore>,
    ) -> io::Result<(Arc<Journal>, RecoveryReport)> {
        let started = Instant::now();
        std::fs::create_dir_all(dir)?;
        let wal_dir = dir.join("wal");
        std::fs::create_dir_all(&wal_dir)?;
        let image = snapshot::read_latest(dir)?;
        let base = image.as_ref().map_or(1, |(base, _)| *base);
        let log = durability::read_log(&wal_dir, base)?;
        let next_lsn = log.next_lsn.max(base);
        let journal = Arc::new(Journal {
            dir: dir.to_owned(),
            wal: Wal::open(&wal_dir, next_lsn, options.fsync)?,
            options,
            snapshotting: Mutex::new(()),
            stop: Arc::new(Stop {
                stopped: Mutex::new(false),
                wake: Condvar::new(),
            }),
        });
        store.attach_journal(journal.clone());
        let mut report = RecoveryReport {
            damage: log.damage,
            skipped_segments: log.skipped_segments,
            ..RecoveryReport::default()
        };
        let invalid = |what: String| io::Error::new(io::ErrorKind::InvalidData, what);
        // sid → (handle, LSN of the last record in its state)
        let mut live: HashMap<u64, Arc<SessionHandle>> = HashMap::new();
        let mut next_sid = 1;
        if let Some((_, items)) = image {
            let mut items = items.into_iter();
            let header: Header = items
                .next()
                .ok_or_else(|| invalid("snapshot without a header".into()))
                .and_then(|b| {
                    ciborium::from_reader(&b[..]).map_err(|e| invalid(format!("header: {e}")))
                })?;
            if header.format != FORMAT {
                return Err(invalid(format!(
                    "snapshot format {} (this build reads {FORMAT})",
                    header.format
                )));
            }
            next_sid = header.next_sid;
            for bytes in items {
                let image: ImageIn = ciborium::from_reader(&bytes[..])
                    .map_err(|e| invalid(format!("session image: {e}")))?;
                next_sid = next_sid.max(image.sid + 1);
                let handle =
                    store.restore(&image.tenant, image.sid, *image.session, image.last_lsn);
                live.insert(image.sid, handle);
                report.from_snapshot += 1;
            }
        }
        for (lsn, bytes) in log.records {
            let record: RecordIn = match ciborium::from_reader(&bytes[..]) {
                Ok(record) => record,
                Err(e) => {
                    // The checksum held, so this is not a torn write: refuse rather than guess.
                    return Err(invalid(format!(
                        "log record {lsn} passes its checksum but cannot be read ({e})"
                    )));
                }
            };
            let applied = match record {
                RecordIn::Create {
                    sid,
                    tenant,
                    id,
                    labels,
                    config,
                    ts,
                } => {
                    next_sid = next_sid.max(sid + 1);
                    match live.entry(sid) {
                        std::collections::hash_map::Entry::Occupied(_) => false,
                        std::collections::hash_map::Entry::Vacant(slot) => {
                            let mut session = Session::new(id, labels, *config);
                            session.created_ms = ts;
                            session.last_activity_ms = ts;
                            slot.insert(store.restore(&tenant, sid, session, lsn));
                            true
                        }
                    }
                }
                RecordIn::Ingest { sid, ts, batch } => {
                    replay_on(&live, sid, lsn, ts, |s| s.ingest(batch).map(|_| ()))
                }
                RecordIn::QSnapshot { sid, ts, snapshot } => {
                    replay_on(&live, sid, lsn, ts, |s| s.q_snapshot(snapshot).map(|_| ()))
                }
                RecordIn::Delete { sid } => match live.get(&sid) {
                    Some(handle) if handle.last_lsn() < lsn => {
                        store.remove_incarnation(handle);
                        live.remove(&sid);
                        true
                    }
                    _ => false,
                },
            };
            if applied {
                report.records_replayed += 1;
            } else {
                report.records_skipped += 1;
            }
        }
        store.set_next_sid(next_sid);
        for handle in live.values() {
            handle.announce();
        }
        report.sessions = store.len();
        // The state now stands for every record before `next_lsn`: snapshot it there, and
        // the old segments (a damaged one included) go.
        journal.write_snapshot(store, false)?;
        // Segments that did not follow on are set aside, not deleted, and never read again:
        // the new log could otherwise grow up to their first LSN and make them look continuous.
        for path in &report.skipped_segments {
            let aside = path.with_extension("log.skipped");
            std::fs::rename(path, &aside)?;
            tracing::warn!(segment = %path.display(), moved_to = %aside.display(), "write-ahead log: a segment after the damage was set aside unread");
        }
        report.seconds = started.elapsed().as_secs_f64();
        journal.spawn_snapshotter(Arc::downgrade(store));
        Ok((journal, report))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn policy(&self) -> FsyncPolicy {
        self.wal.policy()
    }

    pub(crate) fn append(&self, record: &Encoded) -> Lsn {
        self.wal.append(&record.bytes, &record.crc)
    }

    /// Resolve once record `lsn` is durable under the fsync policy.
    pub async fn wait(&self, lsn: Lsn) -> Result<()> {
        self.wal.wait(lsn).await.map_err(storage_error)
    }

    /// Whether the log still acknowledges writes (no I/O error so far).
    pub fn healthy(&self) -> bool {
        self.wal.commit().error.is_none()
    }

    /// Snapshot every session and truncate the log before the snapshot.
    pub fn snapshot(&self, store: &SessionStore) -> io::Result<u64> {
        self.write_snapshot(store, true)
    }

    fn write_snapshot(&self, store: &SessionStore, rotate: bool) -> io::Result<u64> {
        let _one = self.snapshotting.lock().unwrap_or_else(|e| e.into_inner());
        // Without rotation (at start-up) nothing has been appended since the log was opened.
        let base = if rotate {
            self.wal.rotate()?
        } else {
            self.wal.next_lsn()
        };
        let mut writer = SnapshotWriter::create(&self.dir, base)?;
        writer.push(
            &encode(&Header {
                format: FORMAT,
                next_sid: store.next_sid(),
            })
            .bytes,
        )?;
        for (tenant, handle) in store.handles() {
            writer.push(&encode_image(&handle, &tenant))?;
        }
        let bytes = writer.finish()?;
        durability::remove_segments_before(&self.dir.join("wal"), base)?;
        Ok(bytes)
    }

    /// Snapshot in the background whenever `snapshot_log_bytes` were logged since the last one.
    fn spawn_snapshotter(self: &Arc<Self>, store: Weak<SessionStore>) {
        let journal = Arc::downgrade(self);
        let stop = self.stop.clone();
        let every = self.options.snapshot_log_bytes;
        let spawned = std::thread::Builder::new()
            .name("htsched-snapshot".into())
            .spawn(move || loop {
                {
                    let stopped = stop.stopped.lock().unwrap_or_else(|e| e.into_inner());
                    let (stopped, _) = stop
                        .wake
                        .wait_timeout(stopped, Duration::from_millis(500))
                        .unwrap_or_else(|e| e.into_inner());
                    if *stopped {
                        return;
                    }
                }
                let (Some(journal), Some(store)) = (journal.upgrade(), store.upgrade()) else {
                    return;
                };
                if journal.wal.bytes_since_rotation() < every {
                    continue;
                }
                let started = Instant::now();
                match journal.snapshot(&store) {
                    Ok(bytes) => tracing::info!(
                        bytes,
                        sessions = store.len(),
                        seconds = started.elapsed().as_secs_f64(),
                        "snapshot written; the log before it is truncated"
                    ),
                    Err(error) => tracing::error!(%error, "snapshot failed; the log keeps growing"),
                }
            });
        if let Err(error) = spawned {
            tracing::error!(%error, "could not start the snapshot thread");
        }
    }

    /// Stop the background snapshots and write and sync what the log holds.
    pub fn close(&self) {
        *self.stop.stopped.lock().unwrap_or_else(|e| e.into_inner()) = true;
        self.stop.wake.notify_all();
        self.wal.close();
    }
}

/// Apply a logged mutation to session `sid` unless its state already includes it.
fn replay_on(
    live: &HashMap<u64, Arc<SessionHandle>>,
    sid: u64,
    lsn: Lsn,
    ts: u64,
    apply: impl FnOnce(&mut Session) -> Result<()>,
) -> bool {
    let Some(handle) = live.get(&sid) else {
        return false;
    };
    if handle.last_lsn() >= lsn {
        return false;
    }
    let outcome = handle.with_session(|session| {
        let outcome = apply(session);
        session.last_activity_ms = ts;
        outcome
    });
    if let Err(error) = outcome {
        // Only accepted mutations are logged; this means the code changed under the log.
        tracing::error!(%error, sid, lsn, "a logged mutation was refused on replay");
    }
    handle.set_last_lsn(lsn);
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::online::store::StoreLimits;
    use crate::online::ActionColumn;
    use serde_json::json;

    fn store() -> Arc<SessionStore> {
        Arc::new(SessionStore::new(StoreLimits {
            max_sessions: 100,
            max_session_bytes: 64 << 20,
            max_labels: 8,
            max_label_bytes: 64,
            max_total_session_bytes: u64::MAX,
        }))
    }

    fn options() -> JournalOptions {
        JournalOptions {
            fsync: FsyncPolicy::Never,
            snapshot_log_bytes: u64::MAX,
        }
    }

    fn batch(i: u64) -> TransitionBatch {
        let n = 20;
        let steps: Vec<u64> = (i * n + 1..=(i + 1) * n).collect();
        let r: Vec<f64> = steps
            .iter()
            .map(|&t| ((t * 37 % 11) as f64 - 5.0) / 3.0 + (t as f64 / 500.0))
            .collect();
        let mut value = json!({
            "t": steps, "s": steps.iter().map(|t| t % 5).collect::<Vec<_>>(),
            "a": steps.iter().map(|t| t % 2).collect::<Vec<_>>(), "r": r,
            "s_next": steps.iter().map(|t| (t * 3) % 5).collect::<Vec<_>>(),
        });
        if i % 3 == 2 {
            value["snapshot"] = json!({"q": [[1.0, 0.5 + i as f64 / 100.0], [0.2, 0.1]]});
        }
        serde_json::from_value(value).unwrap()
    }

    fn create(store: &SessionStore, tenant: &str, id: &str) -> Arc<SessionHandle> {
        let body = json!({"id": id, "labels": {"k": "v"},
            "config": {"preset": "tracking", "w1": 60, "w2": 120, "h": 20, "min_samples": 2}});
        store
            .create(tenant, crate::online::store::create_body(body))
            .unwrap()
    }

    /// What must survive: the whole observable state.
    fn observed(handle: &SessionHandle) -> serde_json::Value {
        let mut detail = serde_json::to_value(handle.detail()).unwrap();
        detail.as_object_mut().unwrap().remove("memory_bytes");
        json!({"detail": detail, "history": handle.history(), "schedule": handle.schedule()})
    }

    #[test]
    fn snapshot_and_log_replay_reproduce_every_session_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let live = store();
        let (journal, report) = Journal::open(dir.path(), options(), &live).unwrap();
        assert_eq!(report.sessions, 0);
        let plain = store();
        let a = create(&live, "team-a", "run");
        let b = create(&live, "team-b", "run");
        let reference = create(&plain, "team-a", "run");
        for i in 0..30 {
            if i == 12 {
                // A snapshot mid-stream: the log before it goes.
                journal.snapshot(&live).unwrap();
            }
            a.ingest(batch(i)).unwrap();
            reference.ingest(batch(i)).unwrap();
            if i % 2 == 0 {
                b.ingest(batch(i / 2)).unwrap();
            }
        }
        let q: QSnapshot = serde_json::from_value(json!({"q": [[0.3, 0.29]]})).unwrap();
        a.q_snapshot(q.clone()).unwrap();
        reference.q_snapshot(q).unwrap();
        let doomed = create(&live, "team-a", "doomed");
        doomed.ingest(batch(0)).unwrap();
        live.delete("team-a", "doomed").unwrap();
        // A request that raced the delete applies to the removed session: never replayed.
        doomed.ingest(batch(1)).unwrap();
        create(&live, "team-a", "doomed");
        let expected_a = observed(&a);
        let expected_b = observed(&b);
        assert_eq!(
            observed(&reference)["history"],
            expected_a["history"],
            "journaling changes nothing"
        );
        journal.close();
        drop(journal);

        let recovered = store();
        let (journal, report) = Journal::open(dir.path(), options(), &recovered).unwrap();
        assert_eq!(report.sessions, 3);
        assert_eq!(report.from_snapshot, 2);
        assert!(report.records_replayed > 0 && report.damage.is_none());
        let a2 = recovered.get("team-a", "run").unwrap();
        assert_eq!(observed(&a2), expected_a);
        assert_eq!(
            observed(&recovered.get("team-b", "run").unwrap()),
            expected_b
        );
        assert_eq!(
            recovered.get("team-a", "doomed").unwrap().summary().step,
            0,
            "the new session of a reused id starts empty"
        );
        // The recovered session continues exactly as the uninterrupted one.
        for i in 30..40 {
            a2.ingest(batch(i)).unwrap();
            reference.ingest(batch(i)).unwrap();
        }
        assert_eq!(observed(&a2)["history"], observed(&reference)["history"]);
        assert_eq!(observed(&a2)["schedule"], observed(&reference)["schedule"]);
        journal.close();
    }

    #[test]
    fn both_logged_action_forms_are_written_as_plain_arrays_and_read_back_as_themselves() {
        // The format of existing data directories: the `a` column of a logged batch is the bare
        // array of ids or of action vectors, as it was before the JSON decoder moved to the wire.
        let ids = vec![0_u64, 3, 70_000];
        let vectors = vec![vec![0.5, -1.0], vec![2.0, 1e-3]];
        for (column, plain) in [
            (ActionColumn::Ids(ids.clone()), cbor(&ids)),
            (ActionColumn::Vectors(vectors.clone()), cbor(&vectors)),
            (ActionColumn::Ids(Vec::new()), cbor(&Vec::<u64>::new())),
        ] {
            assert_eq!(cbor(&column), plain, "{column:?}");
            let back: ActionColumn = ciborium::from_reader(plain.as_slice()).unwrap();
            assert_eq!(back, column);
        }
        let batch = TransitionBatch {
            a: Some(ActionColumn::Vectors(vectors)),
            r: vec![1.0, 0.0],
            phi_next: Some(vec![vec![0.1], vec![0.2]]),
            key: Some(vec![1, 2]),
            ..Default::default()
        };
        let record = encode_ingest(7, 11, &batch);
        match ciborium::from_reader(record.bytes.as_slice()).unwrap() {
            RecordIn::Ingest {
                sid,
                ts,
                batch: read,
            } => {
                assert_eq!((sid, ts), (7, 11));
                assert_eq!(read, batch);
            }
            _ => panic!("not an ingest record"),
        }
    }

    fn cbor<T: Serialize>(value: &T) -> Vec<u8> {
        encode(value).bytes
    }

    #[test]
    fn a_damaged_tail_is_reported_and_the_records_before_it_kept() {
        let dir = tempfile::tempdir().unwrap();
        let live = store();
        let (journal, _) = Journal::open(dir.path(), options(), &live).unwrap();
        let a = create(&live, "", "run");
        for i in 0..5 {
            a.ingest(batch(i)).unwrap();
        }
        journal.close();
        let (_, segment) = crate::durability::wal::list_segments(&dir.path().join("wal"))
            .unwrap()
            .pop()
            .unwrap();
        let len = std::fs::metadata(&segment).unwrap().len();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&segment)
            .unwrap()
            .set_len(len - 7)
            .unwrap();
        let recovered = store();
        let (journal, report) = Journal::open(dir.path(), options(), &recovered).unwrap();
        let damage = report.damage.expect("reported").1;
        assert!(damage.reason.contains("torn"), "{}", damage.reason);
        assert_eq!(recovered.get("", "run").unwrap().summary().step, 80);
        // The start-up snapshot took the damaged segment away: the next start is clean.
        journal.close();
        let again = store();
        let (journal, report) = Journal::open(dir.path(), options(), &again).unwrap();
        assert!(report.damage.is_none());
        assert_eq!(again.get("", "run").unwrap().summary().step, 80);
        journal.close();
    }
}
