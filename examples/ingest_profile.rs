//! The ingest hot path without the socket, for instruction counts under callgrind (issue 10,
//! "measured limits"): decode a tabular batch body (protobuf or JSON), convert it to the domain
//! batch, apply it to a session with the default config, and encode the answer, `--batches`
//! times after `--warmup` batches that fill the windows. Protobuf bodies are decoded as the
//! server decodes them (the packed fast path, `wire::decode_packed_batch`); `--prost` takes the
//! general path (prost, then `TryFrom`) instead.
//!
//! ```sh
//! cargo build --release --example ingest_profile
//! valgrind --tool=callgrind --callgrind-out-file=/tmp/pb-20.out \
//!     target/release/examples/ingest_profile --protobuf --batches 20
//! valgrind --tool=callgrind --callgrind-out-file=/tmp/pb-40.out \
//!     target/release/examples/ingest_profile --protobuf --batches 40
//! scripts/callgrind_stages.sh /tmp/pb-20.out /tmp/pb-40.out 4096 20
//! (cd / && callgrind_annotate /tmp/pb-40.out | head -40)
//! ```
//!
//! Instructions per transition: the difference of the totals of two runs (`--batches 20` and
//! `--batches 40`) divided by 20 × `--batch`, so start-up and warm-up cancel; per stage, the same
//! difference of the inclusive count of the stage's function (`scripts/callgrind_stages.sh`;
//! the figures and the stages are in docs/capacity.md, "Ingest hot path (callgrind)").

use std::collections::BTreeMap;

use htsched::online::{Session, SessionConfig, SessionConfigInput, TransitionBatch};
use htsched::wire::pb;
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// The load example's batch: 100 states × 4 actions, a noisy random walk, no `t`.
fn columns(rows: usize, seed: u64) -> pb::TransitionBatch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut batch = pb::TransitionBatch::default();
    let mut s = 0u64;
    for _ in 0..rows {
        let a = rng.random_range(0..4u64);
        let next = (s + a + rng.random_range(0..3u64)) % 100;
        batch.s.push(s);
        batch.a_ids.push(a);
        batch
            .r
            .push((rng.random_range(-1.0..1.0f64) * 1e4).round() / 1e4);
        batch.s_next.push(next);
        s = next;
    }
    batch
}

fn main() {
    let (mut protobuf, mut prost) = (false, false);
    let (mut batches, mut warmup, mut rows) = (20usize, 8usize, 4096usize);
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--protobuf" => protobuf = true,
            "--prost" => prost = true,
            "--batches" => batches = value().parse().expect("--batches N"),
            "--warmup" => warmup = value().parse().expect("--warmup N"),
            "--batch" => rows = value().parse().expect("--batch N"),
            other => panic!("unknown flag {other}"),
        }
    }
    let message = columns(rows, 1);
    let body: Vec<u8> = if protobuf {
        message.encode_to_vec()
    } else {
        serde_json::to_vec(&json!({
            "s": message.s, "a": message.a_ids, "r": message.r, "s_next": message.s_next
        }))
        .unwrap()
    };
    let config: SessionConfigInput =
        serde_json::from_value(json!({"features": {"tabular": {"n_states": 100, "n_actions": 4}}}))
            .unwrap();
    let mut session = Session::new(
        "profile".into(),
        BTreeMap::new(),
        SessionConfig::resolve(&config).unwrap(),
    );
    let mut answer_bytes = 0usize;
    let started = std::time::Instant::now();
    for _ in 0..warmup + batches {
        let batch: TransitionBatch = if protobuf {
            // As the server decodes it (src/api/ingest.rs); `--prost` for the general path.
            match htsched::wire::decode_packed_batch(&body).filter(|_| !prost) {
                Some(batch) => batch,
                None => TransitionBatch::try_from(pb::TransitionBatch::decode(&body[..]).unwrap())
                    .unwrap(),
            }
        } else {
            htsched::json::from_slice(&body).unwrap()
        };
        let outcome = session.ingest(batch).unwrap();
        answer_bytes += if protobuf {
            pb::IngestResponse::from(&outcome).encoded_len()
        } else {
            serde_json::to_vec(&outcome).unwrap().len()
        };
    }
    let secs = started.elapsed().as_secs_f64();
    println!(
        "{} {} batches of {rows} ({} B each): {:.0} transitions/s, answers {answer_bytes} B",
        if protobuf { "protobuf" } else { "json" },
        warmup + batches,
        body.len(),
        ((warmup + batches) * rows) as f64 / secs
    );
}
