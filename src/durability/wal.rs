//! A write-ahead log of opaque records with group commit.
//!
//! Files: `wal/{first_lsn:020}.log` segments in the data directory. A segment is a sequence of
//! frames, `len: u32 LE | crc: u32 LE | payload | lsn: u64 LE`, where `len` counts payload and
//! lsn, and `crc` is CRC-32 (IEEE) over payload then lsn. Log sequence numbers (LSNs) start at 1
//! and go up by one per record across segments, so a reader can tell a gap from a boundary.
//!
//! Writing: [`Wal::append`] frames a record into an in-memory buffer under a short lock and
//! returns its LSN; one writer thread takes the whole buffer, writes it with one `write`, and
//! with [`FsyncPolicy::Always`] makes it durable with one `fdatasync`. Records appended while it
//! syncs go out together in the next round: concurrent writers share one fsync (group commit).
//! [`Wal::wait`] resolves once a record is acknowledged by the policy: written to the file
//! (`never`, `interval`; a `kill -9` of the process cannot lose it, the page cache keeps it) or
//! synced to the disk (`always`; neither can a power cut).
//!
//! Reading: [`read_frames`] stops at the first frame that is short, over-long, fails its
//! checksum or breaks the LSN sequence, and reports it as [`Damage`]: a torn tail from a crash
//! mid-write, or a corrupt record. Everything before it is returned intact.

use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::{mpsc, Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::watch;

use crate::durability::FsyncPolicy;

/// Log sequence number: the position of a record in the log, from 1.
pub type Lsn = u64;

/// Frame header: payload length then checksum.
const HEADER: usize = 8;
/// The LSN trailer of a frame.
const TRAILER: usize = 8;
/// A frame claiming more than this is corrupt, not a record (bodies are capped well below).
pub const MAX_FRAME: usize = 1 << 31;
/// Appends wait while this much is buffered and not yet taken by the writer, so a disk that
/// falls behind slows the writers down instead of growing the buffer without bound (an NDJSON
/// stream, for one, appends line after line without waiting for each to be written).
pub const MAX_PENDING_BYTES: usize = 64 << 20;

/// The CRC of a payload, computed outside any lock; [`frame_into`] adds the LSN.
pub fn payload_crc(payload: &[u8]) -> crc32fast::Hasher {
    let mut hasher = crc32fast::Hasher::new();
    hasher.update(payload);
    hasher
}

/// Append the frame of `payload` at `lsn` to `out`, given `payload_crc(payload)`.
pub fn frame_into(out: &mut Vec<u8>, lsn: Lsn, payload: &[u8], crc: &crc32fast::Hasher) {
    let mut crc = crc.clone();
    let lsn_bytes = lsn.to_le_bytes();
    crc.update(&lsn_bytes);
    out.reserve(HEADER + payload.len() + TRAILER);
    out.extend_from_slice(&((payload.len() + TRAILER) as u32).to_le_bytes());
    out.extend_from_slice(&crc.finalize().to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&lsn_bytes);
}

/// Where and why reading stopped before the end of the bytes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Damage {
    /// Offset of the first frame that could not be read.
    pub offset: u64,
    /// Bytes from there to the end, which are dropped.
    pub dropped_bytes: u64,
    pub reason: String,
}

/// The valid frames of `bytes`, in order, as `(lsn, payload)`, and the damage that ended them
/// early if any. `expect` is the LSN the first frame must carry (`None`: any).
pub fn read_frames(bytes: &[u8], mut expect: Option<Lsn>) -> (Vec<(Lsn, &[u8])>, Option<Damage>) {
    let mut records = Vec::new();
    let mut at = 0usize;
    let damage = |at: usize, reason: String| Damage {
        offset: at as u64,
        dropped_bytes: (bytes.len() - at) as u64,
        reason,
    };
    while at < bytes.len() {
        let rest = &bytes[at..];
        if rest.len() < HEADER {
            return (
                records,
                Some(damage(
                    at,
                    format!("torn frame header ({} bytes)", rest.len()),
                )),
            );
        }
        let len = u32::from_le_bytes(rest[0..4].try_into().expect("4 bytes")) as usize;
        let crc = u32::from_le_bytes(rest[4..8].try_into().expect("4 bytes"));
        if !(TRAILER..=MAX_FRAME).contains(&len) {
            return (
                records,
                Some(damage(at, format!("impossible frame length {len}"))),
            );
        }
        if rest.len() - HEADER < len {
            return (
                records,
                Some(damage(
                    at,
                    format!("torn frame: {} of {len} bytes present", rest.len() - HEADER),
                )),
            );
        }
        let body = &rest[HEADER..HEADER + len];
        if crc32fast::hash(body) != crc {
            return (records, Some(damage(at, "checksum mismatch".into())));
        }
        let (payload, lsn_bytes) = body.split_at(len - TRAILER);
        let lsn = u64::from_le_bytes(lsn_bytes.try_into().expect("8 bytes"));
        if let Some(want) = expect.filter(|&want| want != lsn) {
            return (
                records,
                Some(damage(
                    at,
                    format!("record {lsn} where {want} was expected"),
                )),
            );
        }
        records.push((lsn, payload));
        expect = Some(lsn + 1);
        at += HEADER + len;
    }
    (records, None)
}

/// The file name of the segment whose first record is `first`.
pub fn segment_name(first: Lsn) -> String {
    format!("{first:020}.log")
}

/// The segments in `dir`, oldest first, as `(first_lsn, path)`.
pub fn list_segments(dir: &Path) -> io::Result<Vec<(Lsn, PathBuf)>> {
    let mut out = Vec::new();
    if !dir.exists() {
        return Ok(out);
    }
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        let first = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".log"))
            .and_then(|n| n.parse::<Lsn>().ok());
        if let Some(first) = first {
            out.push((first, path));
        }
    }
    out.sort();
    Ok(out)
}

/// Make a directory entry (a created, renamed or removed file) durable.
pub fn sync_dir(dir: &Path) -> io::Result<()> {
    File::open(dir)?.sync_all()
}

/// What the writer has acknowledged so far.
#[derive(Clone, Debug, Default)]
pub struct Commit {
    /// Every record up to this LSN is in the file (survives a crash of the process).
    pub written: Lsn,
    /// Every record up to this LSN is on the disk (survives a crash of the machine).
    pub synced: Lsn,
    /// The first I/O error; after it nothing more is acknowledged.
    pub error: Option<Arc<str>>,
}

/// The log could not acknowledge a record.
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
#[error("write-ahead log: {0}")]
pub struct WalError(pub String);

struct Pending {
    buf: Vec<u8>,
    next_lsn: Lsn,
    /// Bytes appended since the last rotation.
    since_rotation: u64,
    rotate: Option<mpsc::Sender<io::Result<Lsn>>>,
    closing: bool,
}

struct Shared {
    pending: Mutex<Pending>,
    wake: Condvar,
    /// Signalled each time the writer takes the buffer.
    drained: Condvar,
    max_pending: usize,
    /// Appends that had to wait for the writer (see [`MAX_PENDING_BYTES`]).
    waits: std::sync::atomic::AtomicU64,
    commit: watch::Sender<Commit>,
    policy: FsyncPolicy,
    dir: PathBuf,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Pending> {
        self.pending.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The open log: appends go to the newest segment, through the writer thread.
pub struct Wal {
    shared: Arc<Shared>,
    writer: Mutex<Option<JoinHandle<()>>>,
}

impl Wal {
    /// Start a new segment in `dir` (created if missing) whose first record will be `next_lsn`.
    pub fn open(dir: &Path, next_lsn: Lsn, policy: FsyncPolicy) -> io::Result<Wal> {
        Self::open_bounded(dir, next_lsn, policy, MAX_PENDING_BYTES)
    }

    /// [`Wal::open`] with appends waiting once `max_pending` bytes are buffered.
    pub fn open_bounded(
        dir: &Path,
        next_lsn: Lsn,
        policy: FsyncPolicy,
        max_pending: usize,
    ) -> io::Result<Wal> {
        std::fs::create_dir_all(dir)?;
        let file = create_segment(dir, next_lsn)?;
        let last = next_lsn - 1;
        let (commit, _) = watch::channel(Commit {
            written: last,
            synced: last,
            error: None,
        });
        let shared = Arc::new(Shared {
            pending: Mutex::new(Pending {
                buf: Vec::new(),
                next_lsn,
                since_rotation: 0,
                rotate: None,
                closing: false,
            }),
            wake: Condvar::new(),
            drained: Condvar::new(),
            max_pending,
            waits: Default::default(),
            commit,
            policy,
            dir: dir.to_owned(),
        });
        let writer = {
            let shared = shared.clone();
            std::thread::Builder::new()
                .name("htsched-wal".into())
                .spawn(move || write_loop(&shared, file, last))?
        };
        Ok(Wal {
            shared,
            writer: Mutex::new(Some(writer)),
        })
    }

    pub fn policy(&self) -> FsyncPolicy {
        self.shared.policy
    }

    /// Queue `payload` (with `crc = payload_crc(payload)`) and return its LSN. The caller orders
    /// its appends by holding its own lock around the mutation and this call.
    /// Waits while the buffer is full ([`MAX_PENDING_BYTES`]) until the writer takes it.
    pub fn append(&self, payload: &[u8], crc: &crc32fast::Hasher) -> Lsn {
        let mut pending = self.shared.lock();
        while pending.buf.len() >= self.shared.max_pending && !pending.closing {
            self.shared
                .waits
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            pending = self
                .shared
                .drained
                .wait(pending)
                .unwrap_or_else(|e| e.into_inner());
        }
        let lsn = pending.next_lsn;
        pending.next_lsn += 1;
        let before = pending.buf.len();
        frame_into(&mut pending.buf, lsn, payload, crc);
        pending.since_rotation += (pending.buf.len() - before) as u64;
        drop(pending);
        self.shared.wake.notify_one();
        lsn
    }

    /// Appends so far that waited for the writer to take a full buffer.
    pub fn backpressure_waits(&self) -> u64 {
        self.shared.waits.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The LSN the next append will get.
    pub fn next_lsn(&self) -> Lsn {
        self.shared.lock().next_lsn
    }

    /// Bytes appended since the last rotation (what a snapshot would let go).
    pub fn bytes_since_rotation(&self) -> u64 {
        self.shared.lock().since_rotation
    }

    /// What is acknowledged now.
    pub fn commit(&self) -> Commit {
        self.shared.commit.borrow().clone()
    }

    fn acked(policy: FsyncPolicy, commit: &Commit) -> Lsn {
        match policy {
            FsyncPolicy::Always => commit.synced,
            FsyncPolicy::Interval { .. } | FsyncPolicy::Never => commit.written,
        }
    }

    /// Resolve once record `lsn` is acknowledged under the policy (see the module doc).
    pub async fn wait(&self, lsn: Lsn) -> Result<(), WalError> {
        let policy = self.shared.policy;
        let mut rx = self.shared.commit.subscribe();
        let commit = rx
            .wait_for(|c| c.error.is_some() || Self::acked(policy, c) >= lsn)
            .await
            .map_err(|_| WalError("the log writer stopped".into()))?;
        if Self::acked(policy, &commit) >= lsn {
            Ok(())
        } else {
            Err(WalError(
                commit.error.as_deref().unwrap_or("unknown").to_owned(),
            ))
        }
    }

    /// Close the current segment (after writing, and syncing unless the policy is `never`,
    /// everything appended so far) and start a new one. Returns the first LSN of the new
    /// segment: every record before it is in older segments.
    pub fn rotate(&self) -> io::Result<Lsn> {
        let (tx, rx) = mpsc::channel();
        {
            let mut pending = self.shared.lock();
            if pending.closing {
                return Err(io::Error::other("the log is closed"));
            }
            pending.rotate = Some(tx);
        }
        self.shared.wake.notify_one();
        rx.recv()
            .map_err(|_| io::Error::other("the log writer stopped"))?
    }

    /// Write and sync what is pending, then stop the writer. Appends after this are lost.
    pub fn close(&self) {
        self.shared.lock().closing = true;
        self.shared.wake.notify_one();
        self.shared.drained.notify_all();
        let writer = self.writer.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(writer) = writer {
            let _ = writer.join();
        }
    }

    pub fn dir(&self) -> &Path {
        &self.shared.dir
    }
}

impl Drop for Wal {
    fn drop(&mut self) {
        self.close();
    }
}

fn create_segment(dir: &Path, first: Lsn) -> io::Result<File> {
    let path = dir.join(segment_name(first));
    let file = OpenOptions::new()
        .create(true)
        .truncate(true)
        .write(true)
        .open(path)?;
    sync_dir(dir)?;
    Ok(file)
}

/// The writer thread: take the whole pending buffer, write it, sync per policy, publish.
fn write_loop(shared: &Shared, mut file: File, mut written: Lsn) {
    let mut synced = written;
    let mut last_sync = Instant::now();
    let mut failed: Option<Arc<str>> = None;
    let mut spare = Vec::new();
    loop {
        let (mut buf, last, rotate, closing) = {
            let mut pending = shared.lock();
            loop {
                if !pending.buf.is_empty() || pending.rotate.is_some() || pending.closing {
                    break;
                }
                let due = match shared.policy {
                    FsyncPolicy::Interval { every } if synced < written => {
                        Some(every.saturating_sub(last_sync.elapsed()))
                    }
                    _ => None,
                };
                pending = match due {
                    Some(wait) if wait.is_zero() => break,
                    Some(wait) => {
                        shared
                            .wake
                            .wait_timeout(pending, wait)
                            .unwrap_or_else(|e| e.into_inner())
                            .0
                    }
                    None => shared.wake.wait(pending).unwrap_or_else(|e| e.into_inner()),
                };
            }
            let buf = std::mem::replace(&mut pending.buf, std::mem::take(&mut spare));
            let rotate = pending.rotate.take();
            if rotate.is_some() {
                pending.since_rotation = 0;
            }
            shared.drained.notify_all();
            (buf, pending.next_lsn - 1, rotate, pending.closing)
        };
        if failed.is_none() && !buf.is_empty() {
            match file.write_all(&buf) {
                Ok(()) => written = last,
                Err(e) => io_error(&mut failed, e, "write"),
            }
        }
        let sync_now = failed.is_none()
            && synced < written
            && match shared.policy {
                FsyncPolicy::Always => true,
                FsyncPolicy::Interval { every } => {
                    last_sync.elapsed() >= every || rotate.is_some() || closing
                }
                FsyncPolicy::Never => false,
            };
        if sync_now {
            match file.sync_data() {
                Ok(()) => {
                    synced = written;
                    last_sync = Instant::now();
                }
                Err(e) => io_error(&mut failed, e, "fsync"),
            }
        }
        let error = failed.clone();
        shared.commit.send_modify(|c| {
            c.written = written;
            c.synced = synced;
            c.error = error;
        });
        buf.clear();
        spare = buf;
        if let Some(reply) = rotate {
            let result = match &failed {
                Some(message) => Err(io::Error::other(message.to_string())),
                None => create_segment(&shared.dir, last + 1).map(|new| {
                    file = new;
                    last + 1
                }),
            };
            let _ = reply.send(result);
        }
        if closing {
            return;
        }
    }
}

/// Keep the first I/O error: from it on nothing more is acknowledged.
fn io_error(failed: &mut Option<Arc<str>>, e: io::Error, what: &str) {
    tracing::error!(error = %e, "write-ahead log: {what} failed; no more requests will be acknowledged");
    failed.get_or_insert_with(|| Arc::from(format!("{what} failed: {e}")));
}

/// For tests: the interval policy with `ms` milliseconds.
pub fn interval(ms: u64) -> FsyncPolicy {
    FsyncPolicy::Interval {
        every: Duration::from_millis(ms),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(records: &[(Lsn, &[u8])]) -> Vec<u8> {
        let mut out = Vec::new();
        for (lsn, payload) in records {
            frame_into(&mut out, *lsn, payload, &payload_crc(payload));
        }
        out
    }

    #[test]
    fn frames_round_trip_in_order() {
        let bytes = frames(&[(1, b"one"), (2, b""), (3, b"three")]);
        let (records, damage) = read_frames(&bytes, Some(1));
        assert_eq!(damage, None);
        assert_eq!(
            records,
            vec![(1, &b"one"[..]), (2, &b""[..]), (3, &b"three"[..])]
        );
    }

    #[test]
    fn a_torn_tail_is_dropped_and_every_record_before_it_kept() {
        let bytes = frames(&[(1, b"one"), (2, b"two"), (3, b"three")]);
        let whole_two = frames(&[(1, b"one"), (2, b"two")]).len();
        // Every possible cut inside the third frame keeps exactly the first two.
        for cut in whole_two + 1..bytes.len() {
            let (records, damage) = read_frames(&bytes[..cut], Some(1));
            assert_eq!(records.len(), 2, "cut at {cut}");
            let damage = damage.expect("a torn tail is reported");
            assert_eq!(damage.offset, whole_two as u64);
            assert_eq!(damage.dropped_bytes, (cut - whole_two) as u64);
            assert!(damage.reason.contains("torn"), "{}", damage.reason);
        }
    }

    #[test]
    fn a_flipped_bit_anywhere_in_the_last_record_is_caught_by_the_checksum() {
        let bytes = frames(&[(1, b"one"), (2, b"the last record")]);
        let start = frames(&[(1, b"one")]).len();
        for at in start + 4..bytes.len() {
            let mut bad = bytes.clone();
            bad[at] ^= 0x10;
            let (records, damage) = read_frames(&bad, Some(1));
            assert_eq!(records, vec![(1, &b"one"[..])], "flip at {at}");
            assert_eq!(damage.expect("reported").offset, start as u64);
        }
        // A corrupted length is caught too (as torn, impossible or by the checksum).
        let mut bad = bytes.clone();
        bad[start] ^= 0x01;
        let (records, damage) = read_frames(&bad, Some(1));
        assert_eq!(records.len(), 1);
        assert!(damage.is_some());
    }

    #[test]
    fn a_gap_in_the_sequence_is_damage() {
        let bytes = frames(&[(1, b"a"), (3, b"c")]);
        let (records, damage) = read_frames(&bytes, Some(1));
        assert_eq!(records.len(), 1);
        assert!(damage.unwrap().reason.contains("expected"));
        let (records, _) = read_frames(&bytes, Some(5));
        assert!(records.is_empty());
    }

    fn read_dir_records(dir: &Path) -> Vec<(Lsn, Vec<u8>)> {
        let mut out = Vec::new();
        for (first, path) in list_segments(dir).unwrap() {
            let bytes = std::fs::read(path).unwrap();
            let (records, damage) = read_frames(&bytes, Some(first));
            assert_eq!(damage, None);
            out.extend(records.into_iter().map(|(l, p)| (l, p.to_vec())));
        }
        out
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_appends_are_acknowledged_in_order_under_every_policy() {
        for policy in [FsyncPolicy::Always, interval(5), FsyncPolicy::Never] {
            let dir = tempfile::tempdir().unwrap();
            let wal = Arc::new(Wal::open(dir.path(), 1, policy).unwrap());
            let mut tasks = Vec::new();
            for t in 0..8u8 {
                let wal = wal.clone();
                tasks.push(tokio::spawn(async move {
                    for i in 0..50u8 {
                        let payload = [t, i];
                        let lsn = wal.append(&payload, &payload_crc(&payload));
                        wal.wait(lsn).await.unwrap();
                        assert!(wal.commit().written >= lsn);
                    }
                }));
            }
            for task in tasks {
                task.await.unwrap();
            }
            wal.close();
            let records = read_dir_records(dir.path());
            assert_eq!(records.len(), 400, "{policy:?}");
            assert!(records.iter().zip(1..).all(|((lsn, _), want)| *lsn == want));
            if policy == FsyncPolicy::Always {
                assert_eq!(wal.commit().synced, 400);
            }
        }
    }

    #[test]
    fn appends_wait_for_the_writer_once_the_buffer_is_full_and_lose_nothing() {
        let dir = tempfile::tempdir().unwrap();
        // a bound of one byte: every append meets a buffer the writer has not taken yet
        let wal = Arc::new(Wal::open_bounded(dir.path(), 1, FsyncPolicy::Never, 1).unwrap());
        let threads: Vec<_> = (0..4u8)
            .map(|t| {
                let wal = wal.clone();
                std::thread::spawn(move || {
                    for i in 0..250u8 {
                        let payload = [t, i];
                        wal.append(&payload, &payload_crc(&payload));
                    }
                })
            })
            .collect();
        for thread in threads {
            thread.join().unwrap();
        }
        assert!(wal.backpressure_waits() > 0, "no append waited");
        wal.close();
        let records = read_dir_records(dir.path());
        assert_eq!(records.len(), 1000);
        assert!(records.iter().zip(1..).all(|((lsn, _), want)| *lsn == want));
    }

    #[test]
    fn rotation_starts_a_new_segment_at_the_next_lsn() {
        let dir = tempfile::tempdir().unwrap();
        let wal = Wal::open(dir.path(), 7, FsyncPolicy::Never).unwrap();
        for i in 0..3u8 {
            wal.append(&[i], &payload_crc(&[i]));
        }
        assert_eq!(wal.rotate().unwrap(), 10);
        wal.append(b"x", &payload_crc(b"x"));
        wal.close();
        let segments: Vec<Lsn> = list_segments(dir.path())
            .unwrap()
            .into_iter()
            .map(|(f, _)| f)
            .collect();
        assert_eq!(segments, [7, 10]);
        let lsns: Vec<Lsn> = read_dir_records(dir.path())
            .into_iter()
            .map(|(l, _)| l)
            .collect();
        assert_eq!(lsns, [7, 8, 9, 10]);
    }
}
