//! Load script for the online API, loopback only, bounded in count and time.
//!
//! ```sh
//! cargo run --release --example load -- [--addr 127.0.0.1:PORT] [--batches 200] [--batch 4096]
//!     [--writers 2] [--sessions 1000] [--gets 20000] [--readers 4] [--max-secs 60]
//!     [--flood-writers 2] [--max-flood-p99-ms 5]
//!     [--tenant-parallelism 0] [--durable] [--skip-tenants] [--protobuf] [--sizes 4096,65536]
//!     [--throughput-only]
//! ```
//!
//! Without `--addr` it starts the real server in-process on 127.0.0.1:0 (same runtime, so the
//! figures include both sides of the socket on the same cores). Three phases:
//! (a) tabular transitions per second end to end with JSON batches of `--batch` rows, `--writers`
//!     sessions fed in parallel (one session's batches are serialised by its mutex anyway); with
//!     `--protobuf` the same batches also as `application/x-protobuf` bodies (answers asked in
//!     protobuf), in the same run, for every batch size of `--sizes` (default: `--batch`), and
//!     the ratio protobuf / JSON. The two encodings take turns in blocks of 10 batches, so that
//!     the machine's changes of speed during the run fall on both alike. `--throughput-only`
//!     stops after this phase;
//! (b) `GET /v1/sessions/{id}/schedule` latency, p50/p99, over `--sessions` live sessions while
//!     a writer keeps ingesting small batches into them round-robin.
//! (c) tenant isolation (in-process only): a second server with authentication and two tenants;
//!     the `quiet` tenant's `GET /schedule` p50/p99 alone, then while the `flood` tenant's
//!     `--flood-writers` post batches of `--batch` rows as fast as they are answered. The script
//!     exits with 1 when the quiet tenant's p99 under the flood exceeds `--max-flood-p99-ms`
//!     (README, "Performance"), so the bound is checked by a run, not by CI timing.
//!     `--tenant-parallelism` sets `limits.tenant_parallelism` (0: all cores but one). (An absolute
//!     bound: the p99 alone is a few tens of µs, so a ratio to it mostly measures the noise.)
//! Each phase stops after its count or after `--max-secs`, whichever comes first.
//!
//! `--durable` gives the in-process server a fresh `server.data_dir` (a temporary directory,
//! removed at the end) with the default `storage.fsync = "interval"`, as a replica runs in
//! deploy/: phases (a) and (b) then pay the write-ahead log, and the script prints the
//! process's peak RSS (server and client share the process) and the data directory's size.
//! This is what the capacity table (docs/capacity.md) is made from. `--skip-tenants` leaves
//! out phase (c).

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

/// The binary's allocator (src/main.rs), so that the in-process server allocates as the binary.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

struct Args {
    addr: Option<String>,
    batches: usize,
    batch: usize,
    writers: usize,
    sessions: usize,
    gets: usize,
    readers: usize,
    max_secs: u64,
    flood_writers: usize,
    max_flood_p99_ms: f64,
    tenant_parallelism: usize,
    durable: bool,
    skip_tenants: bool,
    protobuf: bool,
    sizes: Vec<usize>,
    throughput_only: bool,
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
        flood_writers: 2,
        max_flood_p99_ms: 5.0,
        tenant_parallelism: 0,
        durable: false,
        skip_tenants: false,
        protobuf: false,
        sizes: Vec::new(),
        throughput_only: false,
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
            "--flood-writers" => args.flood_writers = value().parse().expect("--flood-writers N"),
            "--tenant-parallelism" => {
                args.tenant_parallelism = value().parse().expect("--tenant-parallelism N")
            }
            "--durable" => args.durable = true,
            "--skip-tenants" => args.skip_tenants = true,
            "--max-flood-p99-ms" => {
                args.max_flood_p99_ms = value().parse().expect("--max-flood-p99-ms X")
            }
            "--protobuf" => args.protobuf = true,
            "--throughput-only" => args.throughput_only = true,
            "--sizes" => {
                args.sizes = value()
                    .split(',')
                    .map(|n| n.trim().parse().expect("--sizes N,N,.."))
                    .collect()
            }
            other => panic!("unknown flag {other}"),
        }
    }
    let addr_ok = args
        .addr
        .as_deref()
        .is_none_or(|a| a.starts_with("127.0.0.1:") || a.starts_with("localhost:"));
    assert!(addr_ok, "loopback addresses only");
    if args.sizes.is_empty() {
        args.sizes = vec![args.batch];
    }
    args
}

/// The columns of [`batch_body`]: s, a, r, s_next.
type Columns = (Vec<u64>, Vec<u64>, Vec<f64>, Vec<u64>);

fn batch_columns(rows: usize, seed: u64) -> Columns {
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
    (ss, aa, rr, nn)
}

/// The same batch as [`batch_body`], as a protobuf `TransitionBatch`.
fn batch_protobuf(rows: usize, seed: u64) -> Vec<u8> {
    use prost::Message;
    let (s, a_ids, r, s_next) = batch_columns(rows, seed);
    htsched::wire::pb::TransitionBatch {
        s,
        a_ids,
        r,
        s_next,
        ..Default::default()
    }
    .encode_to_vec()
}

/// A tabular batch body without `t` (numbered after the session's step), so one body can be
/// posted again and again: 100 states × 4 actions, a noisy random walk.
fn batch_body(rows: usize, seed: u64) -> String {
    let (ss, aa, rr, nn) = batch_columns(rows, seed);
    json!({"s": ss, "a": aa, "r": rr, "s_next": nn}).to_string()
}

async fn create(client: &reqwest::Client, base: &str, id: &str) {
    create_as(client, base, id, None).await
}

/// `token`: the tenant's bearer token when the server has authentication on.
async fn create_as(client: &reqwest::Client, base: &str, id: &str, token: Option<&str>) {
    let mut request = client.post(format!("{base}/v1/sessions"));
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    let response = request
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
    post_batch_as(client, url, body, None).await
}

async fn post_batch_as(client: &reqwest::Client, url: &str, body: &str, token: Option<&str>) {
    post_encoded(client, url, Body::Json(body.to_owned().into()), token).await;
}

/// A batch body in one of the two encodings.
#[derive(Clone)]
enum Body {
    Json(bytes::Bytes),
    Protobuf(bytes::Bytes),
}

async fn post_encoded(client: &reqwest::Client, url: &str, body: Body, token: Option<&str>) {
    let mut request = client.post(url);
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    let request = match body {
        Body::Json(bytes) => request
            .header("content-type", "application/json")
            .body(bytes),
        Body::Protobuf(bytes) => request
            .header("content-type", "application/x-protobuf")
            .header("accept", "application/x-protobuf")
            .body(bytes),
    };
    let response = request.send().await.expect("ingest");
    let status = response.status();
    let bytes = response.bytes().await.expect("body");
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&bytes));
}

/// The process's peak resident set (VmHWM), 0 where /proc is not available.
fn peak_rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|status| {
            status
                .lines()
                .find(|line| line.starts_with("VmHWM:"))
                .and_then(|line| line.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .map_or(0, |kib| kib * 1024)
}

/// Bytes of the files under `dir`, recursively.
fn folder_bytes(dir: &std::path::Path) -> u64 {
    let mut total = 0;
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let Ok(meta) = entry.metadata() else { continue };
        if meta.is_dir() {
            total += folder_bytes(&entry.path());
        } else {
            total += meta.len();
        }
    }
    total
}

/// Phase (a)'s sessions `tput-{tag}-{w}`, created and fed one warm-up batch each (connections
/// opened, windows allocated).
async fn prepare_writers(
    client: &reqwest::Client,
    base: &str,
    args: &Args,
    body: &Body,
    tag: &str,
) {
    for w in 0..args.writers {
        create(client, base, &format!("tput-{tag}-{w}")).await;
    }
    for w in 0..args.writers {
        let url = format!("{base}/v1/sessions/tput-{tag}-{w}/transitions");
        post_encoded(client, &url, body.clone(), None).await;
    }
}

/// `count` batches spread over the `writers` sessions of `tag`, in parallel: (sent, seconds).
async fn timed_batches(
    client: &reqwest::Client,
    base: &str,
    args: &Args,
    body: &Body,
    tag: &str,
    count: usize,
) -> (usize, f64) {
    let started = Instant::now();
    let mut tasks = Vec::new();
    for w in 0..args.writers {
        let (client, body) = (client.clone(), body.clone());
        let url = format!("{base}/v1/sessions/tput-{tag}-{w}/transitions");
        let share = count / args.writers + usize::from(w < count % args.writers);
        tasks.push(tokio::spawn(async move {
            for _ in 0..share {
                post_encoded(&client, &url, body.clone(), None).await;
            }
            share
        }));
    }
    let mut sent = 0;
    for task in tasks {
        sent += task.await.expect("writer");
    }
    (sent, started.elapsed().as_secs_f64())
}

/// Batches per encoding between switches (and between looks at `--max-secs`): short enough that
/// a change of the machine's speed during the run (another process, the host) falls on both
/// encodings alike, long enough that a switch costs nothing measurable.
const INTERLEAVE_BLOCK: usize = 10;

/// Phase (a) for one size: transitions per second for each encoding, `--batches` batches each
/// or as many as `--max-secs` of its own time allow. The encodings take turns in blocks of
/// [`INTERLEAVE_BLOCK`] batches, so a ratio between them is measured over the same stretch of
/// time.
async fn throughput(
    client: &reqwest::Client,
    base: &str,
    args: &Args,
    rows: usize,
    encodings: &[(Body, String)],
) -> Vec<f64> {
    for (body, tag) in encodings {
        prepare_writers(client, base, args, body, tag).await;
    }
    let deadline = args.max_secs as f64;
    let mut totals = vec![(0usize, 0.0f64); encodings.len()];
    while totals
        .iter()
        .any(|&(sent, secs)| sent < args.batches && secs < deadline)
    {
        for ((body, tag), total) in encodings.iter().zip(&mut totals) {
            let count = INTERLEAVE_BLOCK.min(args.batches - total.0);
            if count == 0 || total.1 >= deadline {
                continue;
            }
            let (sent, secs) = timed_batches(client, base, args, body, tag, count).await;
            total.0 += sent;
            total.1 += secs;
        }
    }
    let mut rates = Vec::new();
    for ((_, tag), &(sent, secs)) in encodings.iter().zip(&totals) {
        let transitions = sent * rows;
        let rate = transitions as f64 / secs;
        println!(
            "    {tag}: {transitions} transitions in {secs:.2} s = {rate:.0} transitions/s ({:.3} ms per batch per writer)",
            secs * 1e3 * args.writers as f64 / sent as f64
        );
        rates.push(rate);
    }
    rates
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let index = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[index.min(sorted.len() - 1)]
}

/// A running in-process server: its base URL, and what stops it (send, then await).
type Running = (
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<std::io::Result<()>>,
);

/// The real server on `config`'s loopback address, in this process.
async fn start_server(config: htsched::config::Config) -> (String, Running) {
    let app = htsched::startup::Application::build(config)
        .await
        .expect("bind");
    let base = format!("http://{}", app.local_addr());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until(async {
        let _ = rx.await;
    }));
    (base, (tx, server))
}

#[tokio::main]
async fn main() {
    let args = parse_args();
    let deadline = Duration::from_secs(args.max_secs);
    assert!(
        !(args.durable && args.addr.is_some()),
        "--durable configures the in-process server; give the external one its own data_dir"
    );
    let data_dir = args.durable.then(|| {
        let dir = std::env::temp_dir().join(format!("htsched-load-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("data dir");
        dir
    });
    let (base, _server) = match &args.addr {
        Some(addr) => (format!("http://{addr}"), None),
        None => {
            let mut config = htsched::config::Config::default();
            config.server.bind = "127.0.0.1:0".into();
            config.server.data_dir = data_dir.clone();
            if let Some(dir) = &data_dir {
                println!(
                    "durability on: data_dir {}, fsync {:?} every {} ms",
                    dir.display(),
                    config.storage.fsync,
                    config.storage.fsync_interval_ms
                );
            }
            let (base, server) = start_server(config).await;
            (base, Some(server))
        }
    };
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(64)
        .build()
        .expect("client");

    // (a) throughput with large batches, JSON (and protobuf) in the same run.
    for &rows in &args.sizes {
        let body = batch_body(rows, 1);
        let encoded = bytes::Bytes::from(batch_protobuf(rows, 1));
        println!(
            "(a) {} batches of {rows} tabular transitions (JSON {} KB, protobuf {} KB each) over {} writer session(s)",
            args.batches,
            body.len() / 1024,
            encoded.len() / 1024,
            args.writers
        );
        let mut encodings = vec![(Body::Json(body.into()), format!("json-{rows}"))];
        if args.protobuf {
            encodings.push((Body::Protobuf(encoded), format!("protobuf-{rows}")));
        }
        let rates = throughput(&client, &base, &args, rows, &encodings).await;
        if let [json_rate, pb_rate] = rates[..] {
            println!("    protobuf / JSON = {:.2}", pb_rate / json_rate);
        }
    }
    if args.throughput_only {
        if let Some(dir) = &data_dir {
            let _ = std::fs::remove_dir_all(dir);
        }
        return;
    }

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
    println!(
        "    process peak RSS {:.0} MiB (server and client), {} live sessions{}",
        peak_rss_bytes() as f64 / (1 << 20) as f64,
        args.sessions + args.writers,
        data_dir.as_ref().map_or(String::new(), |dir| format!(
            ", data_dir {:.1} MiB",
            folder_bytes(dir) as f64 / (1 << 20) as f64
        ))
    );
    if let Some((tx, server)) = _server {
        let _ = tx.send(());
        let _ = server.await;
        if let Some(dir) = &data_dir {
            let _ = std::fs::remove_dir_all(dir);
        }
        if args.skip_tenants {
            return;
        }
        if !tenant_isolation(&client, &args).await {
            std::process::exit(1);
        }
    }
}

const QUIET_TOKEN: &str = "quiet-tenant-token";
const FLOOD_TOKEN: &str = "flood-tenant-token";

fn sha256_hex(token: &str) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(token.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The quiet tenant's schedule latencies (ms) over its `sessions`, `count` GETs from two readers.
async fn quiet_latencies(
    client: &reqwest::Client,
    base: &str,
    sessions: usize,
    count: usize,
    deadline: Duration,
) -> Vec<f64> {
    let started = Instant::now();
    let mut readers = Vec::new();
    for r in 0..2u64 {
        let (client, base) = (client.clone(), base.to_owned());
        readers.push(tokio::spawn(async move {
            let mut rng = ChaCha8Rng::seed_from_u64(200 + r);
            let mut latencies = Vec::with_capacity(count / 2);
            while latencies.len() < count / 2 && started.elapsed() < deadline {
                let url = format!(
                    "{base}/v1/sessions/quiet-{}/schedule",
                    rng.random_range(0..sessions)
                );
                let t0 = Instant::now();
                let response = client
                    .get(&url)
                    .bearer_auth(QUIET_TOKEN)
                    .send()
                    .await
                    .expect("get");
                assert_eq!(response.status(), 200);
                let _ = response.bytes().await.expect("body");
                latencies.push(t0.elapsed().as_secs_f64() * 1e3);
            }
            latencies
        }));
    }
    let mut latencies = Vec::new();
    for reader in readers {
        latencies.extend(reader.await.expect("reader"));
    }
    latencies.sort_by(f64::total_cmp);
    latencies
}

/// Phase (c): does one tenant's flood of ingest slow another tenant's schedule reads beyond
/// `--max-flood-p99-ms`? Returns whether the bound held.
async fn tenant_isolation(client: &reqwest::Client, args: &Args) -> bool {
    let deadline = Duration::from_secs(args.max_secs);
    let mut config = htsched::config::Config::default();
    config.server.bind = "127.0.0.1:0".into();
    config.auth.enabled = true;
    config.limits.tenant_parallelism = args.tenant_parallelism;
    for (name, token) in [("quiet", QUIET_TOKEN), ("flood", FLOOD_TOKEN)] {
        config.auth.tenants.push(htsched::config::TenantConfig {
            name: name.into(),
            token_sha256: sha256_hex(token),
            scrape_all: false,
        });
    }
    let (base, (tx, server)) = start_server(config).await;

    let quiet_sessions = 100;
    let small = batch_body(64, 3);
    for i in 0..quiet_sessions {
        let id = format!("quiet-{i}");
        create_as(client, &base, &id, Some(QUIET_TOKEN)).await;
        let url = format!("{base}/v1/sessions/{id}/transitions");
        post_batch_as(client, &url, &small, Some(QUIET_TOKEN)).await;
    }
    let gets = args.gets.max(2_000);
    let alone = quiet_latencies(client, &base, quiet_sessions, gets, deadline).await;

    let big = batch_body(args.batch, 4);
    for w in 0..args.flood_writers {
        create_as(client, &base, &format!("flood-{w}"), Some(FLOOD_TOKEN)).await;
    }
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut writers = Vec::new();
    for w in 0..args.flood_writers {
        let (client, body, stop) = (client.clone(), big.clone(), stop.clone());
        let url = format!("{base}/v1/sessions/flood-{w}/transitions");
        writers.push(tokio::spawn(async move {
            let mut posted = 0usize;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                post_batch_as(&client, &url, &body, Some(FLOOD_TOKEN)).await;
                posted += 1;
            }
            posted
        }));
    }
    let started = Instant::now();
    // Let the flood reach its pace before measuring.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let flooded = quiet_latencies(client, &base, quiet_sessions, gets, deadline).await;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let mut posted = 0;
    for writer in writers {
        posted += writer.await.expect("flood writer");
    }
    let secs = started.elapsed().as_secs_f64();
    let _ = tx.send(());
    let _ = server.await;

    let (p50_alone, p99_alone) = (percentile(&alone, 0.5), percentile(&alone, 0.99));
    let (p50_flood, p99_flood) = (percentile(&flooded, 0.5), percentile(&flooded, 0.99));
    println!(
        "(c) tenant isolation: the quiet tenant's {} GET /schedule alone p50 {p50_alone:.3} ms, p99 {p99_alone:.3} ms; \
         with {} flood writer(s) of the other tenant ({:.0} transitions/s) p50 {p50_flood:.3} ms, p99 {p99_flood:.3} ms \
         ({:.1}× alone; bound {} ms)",
        alone.len(),
        args.flood_writers,
        (posted * args.batch) as f64 / secs.max(1e-9),
        p99_flood / p99_alone,
        args.max_flood_p99_ms
    );
    p99_flood <= args.max_flood_p99_ms
}
