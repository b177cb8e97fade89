//! Durable storage under `server.data_dir`: a checksummed write-ahead log with group commit
//! ([`wal`]) and snapshots that let it be truncated ([`snapshot`]). Both deal in opaque byte
//! records; what a record means (a session created, a batch applied…) and how it is replayed is
//! the domain's business (`online::journal`). Nothing here knows about HTTP.
//!
//! Layout of the data directory:
//! - `wal/{first_lsn:020}.log`: log segments; a new one starts at every start-up and snapshot;
//! - `snapshot-{base_lsn:020}.snap`: the state as of every record before `base_lsn`; only the
//!   newest is kept, and the segments it covers are deleted once it is on disk;
//! - `certificates/`: finished certificate jobs and the inputs of unfinished ones.

pub mod snapshot;
pub mod wal;

use std::io;
use std::path::{Path, PathBuf};
use std::time::Duration;

pub use wal::{Damage, Lsn, Wal, WalError};

/// When the log is forced to the disk (`storage.fsync`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FsyncPolicy {
    /// Before every acknowledgement (shared by concurrent requests): survives a power cut.
    Always,
    /// At most `every` after a write; an acknowledgement waits only for the write, so a crash
    /// of the process loses nothing, a crash of the machine up to `every` of acknowledged work.
    Interval { every: Duration },
    /// Never; the kernel writes back when it likes (a process crash still loses nothing).
    Never,
}

/// The records of the log from `from` on, in order, and the damage met on the way.
pub struct LogRead {
    pub records: Vec<(Lsn, Vec<u8>)>,
    /// Where reading stopped early: the segment and what was wrong there.
    pub damage: Option<(PathBuf, Damage)>,
    /// Segments after the damaged one, not read (they no longer follow on).
    pub skipped_segments: Vec<PathBuf>,
    /// The LSN after the last valid record (`from` when there is none).
    pub next_lsn: Lsn,
}

/// Read every valid record with LSN ≥ `from` from the segments in `wal_dir`. Reading stops at
/// the first damaged frame (a torn or corrupt tail); a later segment is read only if it starts
/// right after the last valid record (the segment started by the next start-up).
pub fn read_log(wal_dir: &Path, from: Lsn) -> io::Result<LogRead> {
    let mut out = LogRead {
        records: Vec::new(),
        damage: None,
        skipped_segments: Vec::new(),
        next_lsn: from,
    };
    let mut last: Option<Lsn> = None;
    for (first, path) in wal::list_segments(wal_dir)? {
        let follows = match last {
            None => true,
            Some(last) => first == last + 1,
        };
        if !follows {
            if out.damage.is_none() {
                let reason = format!(
                    "segment starts at record {first}, not right after record {}",
                    last.unwrap_or(0)
                );
                let dropped_bytes = std::fs::metadata(&path)?.len();
                out.damage = Some((
                    path.clone(),
                    Damage {
                        offset: 0,
                        dropped_bytes,
                        reason,
                    },
                ));
            }
            out.skipped_segments.push(path);
            continue;
        }
        let bytes = std::fs::read(&path)?;
        let (records, damage) = wal::read_frames(&bytes, Some(first));
        for (lsn, payload) in records {
            last = Some(lsn);
            if lsn >= from {
                out.records.push((lsn, payload.to_vec()));
            }
        }
        if last.is_none() {
            // An empty first segment: the next one may start anywhere at or after it.
            last = Some(first - 1);
        }
        if let Some(damage) = damage {
            if out.damage.is_none() {
                out.damage = Some((path, damage));
            }
        }
    }
    out.next_lsn = last.map_or(from, |l| (l + 1).max(from));
    Ok(out)
}

/// Delete the segments whose records all precede `base` (covered by a snapshot at `base`).
pub fn remove_segments_before(wal_dir: &Path, base: Lsn) -> io::Result<usize> {
    let segments = wal::list_segments(wal_dir)?;
    let mut removed = 0;
    for (i, (first, path)) in segments.iter().enumerate() {
        let next_first = segments.get(i + 1).map(|(f, _)| *f);
        if *first < base && next_first.is_some_and(|n| n <= base) {
            std::fs::remove_file(path)?;
            removed += 1;
        }
    }
    if removed > 0 {
        wal::sync_dir(wal_dir)?;
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::durability::wal::{frame_into, payload_crc, segment_name};

    fn write_segment(dir: &Path, first: Lsn, n: u64) -> PathBuf {
        let mut bytes = Vec::new();
        for lsn in first..first + n {
            let payload = lsn.to_string();
            frame_into(
                &mut bytes,
                lsn,
                payload.as_bytes(),
                &payload_crc(payload.as_bytes()),
            );
        }
        let path = dir.join(segment_name(first));
        std::fs::write(&path, bytes).unwrap();
        path
    }

    #[test]
    fn the_log_is_read_across_segments_and_from_a_snapshot_base() {
        let dir = tempfile::tempdir().unwrap();
        write_segment(dir.path(), 1, 3);
        write_segment(dir.path(), 4, 2);
        let read = read_log(dir.path(), 3).unwrap();
        let lsns: Vec<Lsn> = read.records.iter().map(|(l, _)| *l).collect();
        assert_eq!(lsns, [3, 4, 5]);
        assert!(read.damage.is_none());
        assert_eq!(read.next_lsn, 6);
        assert_eq!(remove_segments_before(dir.path(), 4).unwrap(), 1);
        assert_eq!(read_log(dir.path(), 4).unwrap().records.len(), 2);
    }

    #[test]
    fn a_torn_segment_is_followed_only_by_the_segment_that_continues_it() {
        let dir = tempfile::tempdir().unwrap();
        let torn = write_segment(dir.path(), 1, 3);
        let len = std::fs::metadata(&torn).unwrap().len();
        let file = std::fs::OpenOptions::new().write(true).open(&torn).unwrap();
        file.set_len(len - 3).unwrap();
        // The start-up after the crash began at 3, right after the last valid record.
        write_segment(dir.path(), 3, 2);
        let read = read_log(dir.path(), 1).unwrap();
        let lsns: Vec<Lsn> = read.records.iter().map(|(l, _)| *l).collect();
        assert_eq!(lsns, [1, 2, 3, 4]);
        let (path, damage) = read.damage.unwrap();
        assert_eq!(path, torn);
        assert!(damage.reason.contains("torn"));
        // A segment that does not follow on is not read.
        write_segment(dir.path(), 9, 1);
        let read = read_log(dir.path(), 1).unwrap();
        assert_eq!(read.records.len(), 4);
        assert_eq!(read.skipped_segments.len(), 1);
        assert_eq!(read.next_lsn, 5);
    }
}
