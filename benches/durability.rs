//! The ingest cost of each `storage.fsync` policy, measured end to end over HTTP on loopback:
//! the in-process server with no data directory, then with `never`, `interval` (100 ms) and
//! `always`, each fed the same batches by 1 and by 8 concurrent clients (one session each,
//! batches of 256 tabular transitions posted one after another). Prints batches/s per policy
//! and its ratio to the in-memory run of the same concurrency, all from this one run.
//!
//! `cargo bench --bench durability` (README, "Durability", has the figures of one run).

use std::time::{Duration, Instant};

use htsched::config::{Config, FsyncMode};
use htsched::startup::Application;
use serde_json::{json, Value};

const BATCH: u64 = 256;
const BATCHES_PER_CLIENT: u64 = 2000;

fn batch(i: u64) -> Value {
    let steps: Vec<u64> = (i * BATCH + 1..=(i + 1) * BATCH).collect();
    json!({
        "t": steps,
        "s": steps.iter().map(|t| t % 50).collect::<Vec<_>>(),
        "a": steps.iter().map(|t| t % 3).collect::<Vec<_>>(),
        "r": steps.iter().map(|t| ((t * 7919) % 1000) as f64 / 1000.0).collect::<Vec<_>>(),
        "s_next": steps.iter().map(|t| (t * 13) % 50).collect::<Vec<_>>(),
    })
}

async fn run(mode: Option<FsyncMode>, clients: u64, bodies: &[String]) -> f64 {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::default();
    config.server.bind = "127.0.0.1:0".into();
    config.log.filter = "warn".into();
    if let Some(mode) = mode {
        config.server.data_dir = Some(dir.path().to_owned());
        config.storage.fsync = mode;
    }
    let app = Application::build(config).await.unwrap();
    let base = format!("http://{}", app.local_addr());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until(async {
        let _ = stopped.await;
    }));
    let client = reqwest::Client::new();
    for c in 0..clients {
        client
            .post(format!("{base}/v1/sessions"))
            .json(
                &json!({"id": format!("bench-{c}"), "config": {"w1": 2000, "w2": 4000, "h": 500}}),
            )
            .send()
            .await
            .unwrap()
            .error_for_status()
            .unwrap();
    }
    let started = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..clients {
        let (client, base, bodies) = (client.clone(), base.clone(), bodies.to_vec());
        tasks.push(tokio::spawn(async move {
            for body in bodies {
                client
                    .post(format!("{base}/v1/sessions/bench-{c}/transitions"))
                    .header("content-type", "application/json")
                    .body(body)
                    .send()
                    .await
                    .unwrap()
                    .error_for_status()
                    .unwrap();
            }
        }));
    }
    for task in tasks {
        task.await.unwrap();
    }
    let seconds = started.elapsed().as_secs_f64();
    let _ = stop.send(());
    let _ = tokio::time::timeout(Duration::from_secs(10), server).await;
    (clients * BATCHES_PER_CLIENT) as f64 / seconds
}

fn main() {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let bodies: Vec<String> = (0..BATCHES_PER_CLIENT)
        .map(|i| batch(i).to_string())
        .collect();
    let modes = [
        ("memory (no data_dir)", None),
        ("never", Some(FsyncMode::Never)),
        ("interval (100 ms)", Some(FsyncMode::Interval)),
        ("always", Some(FsyncMode::Always)),
    ];
    println!("| policy | clients | batches/s | transitions/s | vs memory |");
    println!("|---|---|---|---|---|");
    for clients in [1, 8] {
        let mut memory = None;
        for (name, mode) in modes {
            let rate = runtime.block_on(run(mode, clients, &bodies));
            let base = *memory.get_or_insert(rate);
            println!(
                "| {name} | {clients} | {rate:.0} | {:.0} | {:.2} |",
                rate * BATCH as f64,
                rate / base
            );
        }
    }
}
