//! Load script for the online API, loopback only, bounded in count and time.
//!
//! ```sh
//! cargo run --release --example load -- [--addr 127.0.0.1:PORT] [--batches 200] [--batch 4096]
//!     [--writers 2] [--sessions 1000] [--gets 20000] [--readers 4] [--max-secs 60]
//! ```
//!
//! Without `--addr` it starts the real server in-process on 127.0.0.1:0 (same runtime, so the
//! figures include both sides of the socket on the same cores). Two phases:
//! (a) tabular transitions per second end to end with JSON batches of `--batch` rows, `--writers`
//!     sessions fed in parallel (one session's batches are serialised by its mutex anyway);
//! (b) `GET /v1/sessions/{id}/schedule` latency, p50/p99, over `--sessions` live sessions while
//!     a writer keeps ingesting small batches into them round-robin.
//! Each phase stops after its count or after `--max-secs`, whichever comes first.

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

struct Args {
    addr: Option<String>,
    batches: usize,
    batch: usize,
    writers: usize,
    sessions: usize,
    gets: usize,
    readers: usize,
    max_secs: u64,
}

fn parse_args() -> Args {
    let mut args = Args {
        addr: None,
        batches: 200,
        batch: 4096,
        writers: 2,
        sessions: 1000,
        gets: 20_000,
        readers: 4,
        max_secs: 60,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--addr" => args.addr = Some(value()),
            "--batches" => args.batches = value().parse().expect("--batches N"),
            "--batch" => args.batch = value().parse().expect("--batch N"),
            "--writers" => args.writers = value().parse().expect("--writers N"),
            "--sessions" => args.sessions = value().parse().expect("--sessions N"),
            "--gets" => args.gets = value().parse().expect("--gets N"),
            "--readers" => args.readers = value().parse().expect("--readers N"),
            "--max-secs" => args.max_secs = value().parse().expect("--max-secs N"),
            other => panic!("unknown flag {other}"),
        }
    }
    let addr_ok = args
        .addr
        .as_deref()
        .is_none_or(|a| a.starts_with("127.0.0.1:") || a.starts_with("localhost:"));
    assert!(addr_ok, "loopback addresses only");
    args
}

/// A tabular batch body without `t` (numbered after the session's step), so one body can be
/// posted again and again: 100 states × 4 actions, a noisy random walk.
fn batch_body(rows: usize, seed: u64) -> String {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut s, mut ss, mut aa, mut rr, mut nn) = (0u64, vec![], vec![], vec![], vec![]);
    for _ in 0..rows {
        let a = rng.random_range(0..4u64);
        let next = (s + a + rng.random_range(0..3u64)) % 100;
        ss.push(s);
        aa.push(a);
        rr.push((rng.random_range(-1.0..1.0f64) * 1e4).round() / 1e4);
        nn.push(next);
        s = next;
    }
    json!({"s": ss, "a": aa, "r": rr, "s_next": nn}).to_string()
}

async fn create(client: &reqwest::Client, base: &str, id: &str) {
    let response = client
        .post(format!("{base}/v1/sessions"))
        .json(&json!({"id": id, "config": {"features": {"tabular": {"n_states": 100, "n_actions": 4}}}}))
        .send()
        .await
        .expect("create");
    assert_eq!(
        response.status(),
        201,
        "{}",
        response.text().await.unwrap_or_default()
    );
}

async fn post_batch(client: &reqwest::Client, url: &str, body: &str) {
    let response = client
        .post(url)
        .header("content-type", "application/json")
        .body(body.to_owned())
        .send()
        .await
        .expect("ingest");
    let status = response.status();
    let bytes = response.bytes().await.expect("body");
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&bytes));
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let index = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[index.min(sorted.len() - 1)]
}

#[tokio::main]
async fn main() {
    let args = parse_args();
    let deadline = Duration::from_secs(args.max_secs);
    let (base, _server) = match &args.addr {
        Some(addr) => (format!("http://{addr}"), None),
        None => {
            let mut config = htsched::config::Config::default();
            config.server.bind = "127.0.0.1:0".into();
            let app = htsched::startup::Application::build(config)
                .await
                .expect("bind");
            let base = format!("http://{}", app.local_addr());
            let (tx, rx) = tokio::sync::oneshot::channel::<()>();
            let server = tokio::spawn(app.run_until(async {
                let _ = rx.await;
            }));
            (base, Some((tx, server)))
        }
    };
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(64)
        .build()
        .expect("client");

    // (a) throughput with large JSON batches.
    let body = batch_body(args.batch, 1);
    println!(
        "(a) {} batches of {} tabular transitions ({} KB each) over {} writer session(s)",
        args.batches,
        args.batch,
        body.len() / 1024,
        args.writers
    );
    for w in 0..args.writers {
        create(&client, &base, &format!("tput-{w}")).await;
    }
    let started = Instant::now();
    let mut tasks = Vec::new();
    for w in 0..args.writers {
        let (client, body) = (client.clone(), body.clone());
        let url = format!("{base}/v1/sessions/tput-{w}/transitions");
        let share = args.batches / args.writers + usize::from(w < args.batches % args.writers);
        tasks.push(tokio::spawn(async move {
            let mut sent = 0;
            while sent < share && started.elapsed() < deadline {
                post_batch(&client, &url, &body).await;
                sent += 1;
            }
            sent
        }));
    }
    let mut sent = 0;
    for task in tasks {
        sent += task.await.expect("writer");
    }
    let secs = started.elapsed().as_secs_f64();
    let transitions = sent * args.batch;
    println!(
        "    {transitions} transitions in {secs:.2} s = {:.0} transitions/s ({:.2} ms per batch per writer)",
        transitions as f64 / secs,
        secs * 1e3 * args.writers as f64 / sent as f64
    );

    // (b) GET /schedule latency over many live sessions under concurrent ingest.
    println!(
        "(b) {} sessions, {} GET /schedule from {} reader(s) while one writer ingests batches of 64",
        args.sessions, args.gets, args.readers
    );
    for i in 0..args.sessions {
        create(&client, &base, &format!("live-{i}")).await;
    }
    let small = batch_body(64, 2);
    // Fill every session once so the schedules are not all trivially at version 0 reads.
    for i in 0..args.sessions {
        post_batch(
            &client,
            &format!("{base}/v1/sessions/live-{i}/transitions"),
            &small,
        )
        .await;
    }
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let writer = {
        let (client, base, stop, sessions) =
            (client.clone(), base.clone(), stop.clone(), args.sessions);
        tokio::spawn(async move {
            let mut posted = 0usize;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let url = format!("{base}/v1/sessions/live-{}/transitions", posted % sessions);
                post_batch(&client, &url, &small).await;
                posted += 1;
            }
            posted
        })
    };
    let started = Instant::now();
    let mut readers = Vec::new();
    for r in 0..args.readers {
        let (client, base) = (client.clone(), base.clone());
        let (count, sessions) = (args.gets / args.readers, args.sessions);
        readers.push(tokio::spawn(async move {
            let mut rng = ChaCha8Rng::seed_from_u64(100 + r as u64);
            let mut latencies = Vec::with_capacity(count);
            while latencies.len() < count && started.elapsed() < deadline {
                let url = format!(
                    "{base}/v1/sessions/live-{}/schedule",
                    rng.random_range(0..sessions)
                );
                let t0 = Instant::now();
                let response = client.get(&url).send().await.expect("get");
                assert_eq!(response.status(), 200);
                let schedule: Value = response.json().await.expect("json");
                latencies.push(t0.elapsed().as_secs_f64() * 1e3);
                assert!(schedule["eta"].is_number());
            }
            latencies
        }));
    }
    let mut latencies = Vec::new();
    for reader in readers {
        latencies.extend(reader.await.expect("reader"));
    }
    let secs = started.elapsed().as_secs_f64();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let posted = writer.await.expect("writer");
    latencies.sort_by(f64::total_cmp);
    println!(
        "    {} GETs in {secs:.2} s ({:.0}/s) with {posted} concurrent ingest batches: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        latencies.len(),
        latencies.len() as f64 / secs,
        percentile(&latencies, 0.5),
        percentile(&latencies, 0.99),
        latencies.last().copied().unwrap_or(f64::NAN)
    );
    if let Some((tx, server)) = _server {
        let _ = tx.send(());
        let _ = server.await;
    }
}
