//! Throughput of `Session::ingest` (SPEC targets: ≥ 1,000,000 tabular transitions/s per core
//! with batches of 4,096 and the default config; ≥ 300,000/s with 32-dim φ) and the cost of
//! one tick. Batches are built outside the timed region; each iteration feeds a fresh window's
//! worth of steps into a session that has been warmed to full windows.

use std::collections::BTreeMap;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use htsched::online::{Session, SessionConfig, SessionConfigInput, TransitionBatch};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

const BATCH: usize = 4096;

fn session(config: serde_json::Value) -> Session {
    let input: SessionConfigInput = serde_json::from_value(config).unwrap();
    Session::new(
        "bench".into(),
        BTreeMap::new(),
        SessionConfig::resolve(&input).unwrap(),
    )
}

fn tabular_batches(n_batches: usize, seed: u64) -> Vec<TransitionBatch> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n_batches)
        .map(|_| {
            let s: Vec<u64> = (0..BATCH).map(|_| rng.random_range(0..100)).collect();
            TransitionBatch {
                a: Some(
                    json!((0..BATCH)
                        .map(|_| rng.random_range(0..4u64))
                        .collect::<Vec<_>>())
                    .into(),
                ),
                r: (0..BATCH).map(|_| rng.random::<f64>()).collect(),
                s_next: Some(
                    s.iter()
                        .map(|x| (x + rng.random_range(0..3)) % 100)
                        .collect(),
                ),
                s: Some(s),
                ..TransitionBatch::default()
            }
        })
        .collect()
}

fn vector_batches(n_batches: usize, dim: usize, seed: u64) -> Vec<TransitionBatch> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n_batches)
        .map(|_| TransitionBatch {
            key: Some((0..BATCH).map(|_| rng.random_range(0..400u64)).collect()),
            r: (0..BATCH).map(|_| rng.random::<f64>()).collect(),
            phi_next: Some(
                (0..BATCH)
                    .map(|_| (0..dim).map(|_| rng.random::<f64>()).collect())
                    .collect(),
            ),
            ..TransitionBatch::default()
        })
        .collect()
}

fn bench_ingest(c: &mut Criterion) {
    let mut group = c.benchmark_group("ingest");
    group
        .measurement_time(Duration::from_secs(3))
        .sample_size(10)
        .throughput(Throughput::Elements(BATCH as u64));

    let mut tab = session(json!({}));
    for b in tabular_batches(4, 1) {
        tab.ingest(b).unwrap();
    }
    let batches = tabular_batches(8, 2);
    let mut i = 0;
    group.bench_function("tabular_default_4096", |bench| {
        bench.iter_batched(
            || {
                i += 1;
                batches[i % batches.len()].clone()
            },
            |b| tab.ingest(b).unwrap(),
            BatchSize::SmallInput,
        )
    });

    let mut vec32 = session(json!({"features": {"vector": {"dim": 32}}}));
    for b in vector_batches(4, 32, 3) {
        vec32.ingest(b).unwrap();
    }
    let batches = vector_batches(4, 32, 4);
    let mut i = 0;
    group.bench_function("vector32_default_4096", |bench| {
        bench.iter_batched(
            || {
                i += 1;
                batches[i % batches.len()].clone()
            },
            |b| vec32.ingest(b).unwrap(),
            BatchSize::SmallInput,
        )
    });
    group.finish();
}

/// Time `ingest` of 4,096-row tabular batches into each configured session, warmed to full
/// windows; `per_batch` is the throughput unit each batch counts for.
fn bench_sessions(
    c: &mut Criterion,
    group: &str,
    cases: &[(&str, serde_json::Value)],
    per_batch: u64,
) {
    let mut group = c.benchmark_group(group);
    group
        .measurement_time(Duration::from_secs(5))
        .sample_size(10);
    for (name, cfg) in cases {
        let mut s = session(cfg.clone());
        for b in tabular_batches(3, 5) {
            s.ingest(b).unwrap();
        }
        let batches = tabular_batches(2, 6);
        let mut i = 0;
        group.throughput(Throughput::Elements(per_batch));
        group.bench_function(*name, |bench| {
            bench.iter_batched(
                || {
                    i += 1;
                    batches[i % batches.len()].clone()
                },
                |b| s.ingest(b).unwrap(),
                BatchSize::SmallInput,
            )
        });
    }
    group.finish();
}

fn bench_tick(c: &mut Criterion) {
    // h = 1 makes every transition a tick: the per-tick cost at full default windows.
    let cases = [
        ("tabular_minibatch256", json!({"h": 1, "w2": 15000})),
        (
            "tabular_all_keys",
            json!({"h": 1, "w2": 15000, "minibatch": 0}),
        ),
    ];
    bench_sessions(c, "tick", &cases, BATCH as u64);
}

fn bench_tracking_tick(c: &mut Criterion) {
    // The `tracking` preset solves each window's empirical model at every tick (tabular
    // sessions): 400 keys, 1,200 (key, next state) pairs. h = 512 makes a batch of 4,096 close
    // eight ticks, so the time per batch over eight is the time per tick plus the ingest.
    let tracking = |gamma: f64| json!({"preset": "tracking", "h": 512, "w1": 2048, "w2": 6144, "gamma": gamma});
    let cases = [("gamma_0.9", tracking(0.9)), ("gamma_0.99", tracking(0.99))];
    bench_sessions(c, "tick_tracking", &cases, (BATCH / 512) as u64);
}

fn bench_memory(_: &mut Criterion) {
    // Not a timing: report memory per session at full windows against the raw transitions.
    let mut s = session(json!({}));
    for b in tabular_batches(4, 7) {
        s.ingest(b).unwrap();
    }
    let w = s.window_memory_bytes();
    let held = s.detail().window_transitions;
    let keys = s.detail().window_keys;
    println!(
        "memory: windows+accumulators {w} B for {held} transitions and {keys} keys \
         ({:.1} B/transition; raw (t,s,a,r,s') = 40 B)",
        w as f64 / held as f64
    );
    let mut v = session(json!({"features": {"vector": {"dim": 32}}}));
    for b in vector_batches(4, 32, 8) {
        v.ingest(b).unwrap();
    }
    let w = v.window_memory_bytes();
    let held = v.detail().window_transitions;
    println!(
        "memory: vector dim 32: {w} B for {held} transitions and {} keys \
         ({:.1} B/transition; raw (t,key,r,phi) = {} B)",
        v.detail().window_keys,
        w as f64 / held as f64,
        8 * 3 + 8 * 32
    );
}

criterion_group!(
    benches,
    bench_ingest,
    bench_tick,
    bench_tracking_tick,
    bench_memory
);
criterion_main!(benches);
