//! How long a durability snapshot holds one session's lock: the time of
//! `online::journal::encode_image` (the CBOR image of the session, encoded under its lock, as
//! `Journal::snapshot` does for every session in turn), for a default-config tabular session
//! filled to full windows and a full history ring (4,096 ticks, the server's `limits.history_len`
//! default). Two key spaces: every transition its own (s, a) key, the worst case the memory
//! estimate assumes, and 50 states × 3 actions. Prints the median and max over the encodes and
//! the image size, then the latency of one-transition ingests into the same session while another
//! thread encodes it every 50 ms (what a concurrent ingest waits).
//!
//! `cargo run --release --example snapshot_lock` (docs/durability.md has the figures of one run).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use htsched::online::journal::encode_image;
use htsched::online::session::DEFAULT_HISTORY_LEN;
use htsched::online::{
    ActionColumn, CreateSession, SessionHandle, SessionStore, StoreLimits, TransitionBatch,
};

const ENCODES: usize = 50;
const BATCH: u64 = 4096;

/// The columns of steps `from..to` (s, a, s_next from `key`).
fn batch(from: u64, to: u64, key: fn(u64) -> (u64, u64)) -> TransitionBatch {
    let steps: Vec<u64> = (from..to).collect();
    TransitionBatch {
        s: Some(steps.iter().map(|&t| key(t).0).collect()),
        a: Some(ActionColumn::Ids(steps.iter().map(|&t| key(t).1).collect())),
        r: steps
            .iter()
            .map(|&t| ((t * 7919) % 1000) as f64 / 1000.0)
            .collect(),
        s_next: Some(steps.iter().map(|&t| key(t + 1).0).collect()),
        t: Some(steps),
        ..Default::default()
    }
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn run(name: &str, key: fn(u64) -> (u64, u64)) {
    let store = SessionStore::new(StoreLimits {
        max_sessions: 1,
        max_session_bytes: u64::MAX,
        max_labels: 64,
        max_label_bytes: 1024,
        max_total_session_bytes: u64::MAX,
    });
    let handle = store
        .create("", CreateSession::default())
        .expect("a default session");
    let h = handle.detail().config.h;
    // A full history ring, and the windows full long before it.
    let last = (DEFAULT_HISTORY_LEN as u64 + 8) * h;
    let filling = Instant::now();
    let mut step = 1;
    while step <= last {
        let to = (step + BATCH).min(last + 1);
        handle
            .ingest(batch(step, to, key))
            .expect("an accepted batch");
        step = to;
    }
    let detail = handle.detail();
    println!(
        "{name}: {last} steps ingested in {:.1} s; history {} entries; windows hold {} \
         transitions, {} keys; memory_bytes {}",
        filling.elapsed().as_secs_f64(),
        handle.history().len(),
        detail.window_transitions,
        detail.window_keys,
        detail.memory_bytes,
    );

    let mut times = Vec::with_capacity(ENCODES);
    let mut size = 0;
    for _ in 0..ENCODES {
        let started = Instant::now();
        size = encode_image(&handle, "").len();
        times.push(started.elapsed());
    }
    times.sort();
    println!(
        "{name}: image {size} bytes; lock held per encode over {ENCODES}: median {:.2} ms, \
         max {:.2} ms",
        ms(percentile(&times, 0.5)),
        ms(times[times.len() - 1]),
    );

    let (waits, encodes) = ingest_while_encoding(&handle, last + 1, key);
    let waited = waits
        .iter()
        .filter(|w| **w > Duration::from_millis(1))
        .count();
    println!(
        "{name}: one-transition ingests while the session is encoded every {} ms ({} ingests, \
         {encodes} encodes): median {:.3} ms, p99 {:.2} ms, max {:.2} ms; {waited} took over 1 ms",
        ms(ENCODE_EVERY),
        waits.len(),
        ms(percentile(&waits, 0.5)),
        ms(percentile(&waits, 0.99)),
        ms(waits[waits.len() - 1]),
    );
}

/// The encoder's pause between two encodes: a snapshot encodes each session once and writes
/// the frame outside the lock, so the lock is free between two images.
const ENCODE_EVERY: Duration = Duration::from_millis(50);

/// Ingest one transition every 200 µs for two seconds while another thread encodes the
/// session's image every [`ENCODE_EVERY`]; the latencies of the ingests (sorted) and the
/// number of encodes. (Encodes back to back would starve the ingests: `std`'s mutex is not
/// fair, and no snapshot holds one session's lock twice in a row.)
fn ingest_while_encoding(
    handle: &Arc<SessionHandle>,
    mut step: u64,
    key: fn(u64) -> (u64, u64),
) -> (Vec<Duration>, usize) {
    let stop = Arc::new(AtomicBool::new(false));
    let encoder = {
        let (handle, stop) = (Arc::clone(handle), Arc::clone(&stop));
        std::thread::spawn(move || {
            let mut n = 0;
            while !stop.load(Ordering::Relaxed) {
                std::hint::black_box(encode_image(&handle, ""));
                n += 1;
                std::thread::sleep(ENCODE_EVERY);
            }
            n
        })
    };
    let mut waits = Vec::new();
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(2) {
        let one = batch(step, step + 1, key);
        let t = Instant::now();
        handle.ingest(one).expect("an accepted transition");
        waits.push(t.elapsed());
        step += 1;
        std::thread::sleep(Duration::from_micros(200));
    }
    stop.store(true, Ordering::Relaxed);
    let encodes = encoder.join().expect("the encoder thread");
    waits.sort();
    (waits, encodes)
}

fn main() {
    run("distinct keys", |t| (t % (1 << 31), 0));
    run("50 states x 3 actions", |t| (t % 50, t % 3));
}
