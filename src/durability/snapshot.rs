//! Snapshot files: `snapshot-{base_lsn:020}.snap`, the state as of every log record before
//! `base_lsn`. A snapshot is a sequence of frames in the log's format (numbered from 1), ended
//! by a trailer frame `b"end"`, so a snapshot cut short is told from a complete one. It is
//! written to a temporary name, synced, renamed into place and the directory synced; only then
//! are older snapshots (and the log segments it covers) deleted, so a crash at any point leaves
//! one complete snapshot and the log that follows it.

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::durability::wal::{frame_into, payload_crc, read_frames, sync_dir, Lsn};

const TRAILER: &[u8] = b"end";
const TEMP: &str = "snapshot.tmp";

fn name(base: Lsn) -> String {
    format!("snapshot-{base:020}.snap")
}

fn parse_name(path: &Path) -> Option<Lsn> {
    path.file_name()?
        .to_str()?
        .strip_prefix("snapshot-")?
        .strip_suffix(".snap")?
        .parse()
        .ok()
}

/// The snapshots in `dir`, oldest first.
fn list(dir: &Path) -> io::Result<Vec<(Lsn, PathBuf)>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if let Some(base) = parse_name(&path) {
            out.push((base, path));
        }
    }
    out.sort();
    Ok(out)
}

/// Writes one snapshot; nothing is visible until [`SnapshotWriter::finish`].
pub struct SnapshotWriter {
    dir: PathBuf,
    base: Lsn,
    out: BufWriter<File>,
    frame: Vec<u8>,
    count: u64,
    bytes: u64,
}

impl SnapshotWriter {
    pub fn create(dir: &Path, base: Lsn) -> io::Result<SnapshotWriter> {
        let file = File::create(dir.join(TEMP))?;
        Ok(SnapshotWriter {
            dir: dir.to_owned(),
            base,
            out: BufWriter::with_capacity(1 << 20, file),
            frame: Vec::new(),
            count: 0,
            bytes: 0,
        })
    }

    /// Add one item.
    pub fn push(&mut self, payload: &[u8]) -> io::Result<()> {
        self.count += 1;
        self.frame.clear();
        frame_into(&mut self.frame, self.count, payload, &payload_crc(payload));
        self.bytes += self.frame.len() as u64;
        self.out.write_all(&self.frame)
    }

    /// Seal, sync and publish the snapshot, then delete the older ones. Returns its size.
    pub fn finish(mut self) -> io::Result<u64> {
        self.push(TRAILER)?;
        let file = self.out.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(self.dir.join(TEMP), self.dir.join(name(self.base)))?;
        sync_dir(&self.dir)?;
        for (base, path) in list(&self.dir)? {
            if base < self.base {
                std::fs::remove_file(path)?;
            }
        }
        Ok(self.bytes)
    }
}

/// The newest snapshot in `dir`: its base LSN and its items. A damaged newest snapshot is an
/// error, not a fallback: the log it covered may be gone.
pub fn read_latest(dir: &Path) -> io::Result<Option<(Lsn, Vec<Vec<u8>>)>> {
    let Some((base, path)) = list(dir)?.pop() else {
        return Ok(None);
    };
    let bytes = std::fs::read(&path)?;
    let (mut frames, damage) = read_frames(&bytes, Some(1));
    let complete = damage.is_none() && frames.last().is_some_and(|(_, p)| *p == TRAILER);
    if !complete {
        let why = damage.map_or_else(|| "it has no end marker".to_owned(), |d| d.reason);
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!(
                "snapshot {} is damaged ({why}); move it aside to start without it",
                path.display()
            ),
        ));
    }
    frames.pop();
    Ok(Some((
        base,
        frames.into_iter().map(|(_, p)| p.to_vec()).collect(),
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_snapshot_is_read_back_and_older_ones_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        assert!(read_latest(dir.path()).unwrap().is_none());
        let mut w = SnapshotWriter::create(dir.path(), 5).unwrap();
        w.push(b"old").unwrap();
        w.finish().unwrap();
        let mut w = SnapshotWriter::create(dir.path(), 9).unwrap();
        w.push(b"a").unwrap();
        w.push(b"").unwrap();
        w.finish().unwrap();
        let (base, items) = read_latest(dir.path()).unwrap().unwrap();
        assert_eq!(base, 9);
        assert_eq!(items, vec![b"a".to_vec(), Vec::new()]);
        assert_eq!(list(dir.path()).unwrap().len(), 1);
    }

    #[test]
    fn a_snapshot_cut_short_is_refused_and_an_unfinished_one_is_invisible() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = SnapshotWriter::create(dir.path(), 3).unwrap();
        w.push(b"state").unwrap();
        w.finish().unwrap();
        // A writer that never finishes leaves only its temporary file.
        let mut w = SnapshotWriter::create(dir.path(), 4).unwrap();
        w.push(b"half").unwrap();
        drop(w);
        assert_eq!(read_latest(dir.path()).unwrap().unwrap().0, 3);
        let path = dir.path().join(name(3));
        let len = std::fs::metadata(&path).unwrap().len();
        let file = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
        file.set_len(len - 5).unwrap();
        let error = read_latest(dir.path()).unwrap_err();
        assert!(error.to_string().contains("damaged"), "{error}");
    }
}
