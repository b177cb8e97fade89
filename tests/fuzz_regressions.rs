//! Every input kept under `fuzz/` goes through the same code as its fuzz target
//! (`htsched::fuzzing`), so a crash once found stays fixed: `fuzz/seeds/<target>/` holds valid
//! inputs (they must be accepted), `fuzz/regressions/<target>/` inputs that once crashed (they
//! must be answered, accepted or refused, without a panic).

use std::path::{Path, PathBuf};

use htsched::fuzzing::TARGETS;

fn inputs(kind: &str, target: &str) -> Vec<(PathBuf, Vec<u8>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz")
        .join(kind)
        .join(target);
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.unwrap().path())
        .filter(|p| p.file_name().is_some_and(|n| n != ".keep"))
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| {
            let bytes = std::fs::read(&p).unwrap();
            (p, bytes)
        })
        .collect()
}

#[test]
fn every_seed_is_accepted() {
    for (target, check) in TARGETS {
        let seeds = inputs("seeds", target);
        assert!(!seeds.is_empty(), "fuzz/seeds/{target} has no seed");
        for (path, bytes) in seeds {
            assert!(check(&bytes), "{}: refused", path.display());
        }
    }
}

#[test]
fn a_refused_input_is_refused_not_accepted() {
    // The checks can fail: a seed followed by bytes that are neither JSON nor TOML is refused.
    for (target, check) in TARGETS {
        for (path, mut bytes) in inputs("seeds", target) {
            bytes.extend_from_slice(b"\n]]}{==");
            assert!(!check(&bytes), "{}: accepted with garbage", path.display());
        }
    }
}

#[test]
fn every_kept_crash_is_answered_without_a_panic() {
    for (target, check) in TARGETS {
        for (path, bytes) in inputs("regressions", target) {
            let outcome = std::panic::catch_unwind(|| check(&bytes));
            assert!(outcome.is_ok(), "{}: panicked", path.display());
        }
    }
}
