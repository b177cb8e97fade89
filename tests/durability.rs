//! Durability with the real binary: `kill -9` in the middle of an ingest stream, restart on the
//! same `server.data_dir`, and every acknowledged batch is there, with a history, schedule and
//! counters identical to an uninterrupted run fed the same batches; the same with a torn or
//! corrupt last record of the log, an NDJSON stream cut mid-line, and certificate jobs.

mod common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::{json, Value};

const BATCH: u64 = 50;

/// The real server binary on a random loopback port, its log collected.
struct Server {
    child: Child,
    base: String,
    log: Arc<Mutex<Vec<Value>>>,
}

impl Server {
    fn start(data_dir: Option<&Path>, fsync: &str) -> Server {
        let mut command = Command::new(env!("CARGO_BIN_EXE_htsched"));
        command
            .args(["serve", "--bind", "127.0.0.1:0"])
            .env("HTSCHED_LOG__JSON", "true")
            .env("HTSCHED_LOG__FILTER", "htsched=info")
            .env("HTSCHED_STORAGE__FSYNC", fsync)
            .env_remove("RUST_LOG")
            .env_remove("HTSCHED_DATA_DIR")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        if let Some(dir) = data_dir {
            command.arg("--data-dir").arg(dir);
        }
        let mut child = command.spawn().expect("the server binary starts");
        let stdout = child.stdout.take().unwrap();
        let log = Arc::new(Mutex::new(Vec::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        {
            let log = log.clone();
            std::thread::spawn(move || {
                for line in BufReader::new(stdout).lines() {
                    let Ok(line) = line else { return };
                    let Ok(entry) = serde_json::from_str::<Value>(&line) else {
                        continue;
                    };
                    if let Some(addr) = entry["fields"]["addr"].as_str() {
                        let _ = tx.send(addr.to_owned());
                    }
                    log.lock().unwrap().push(entry);
                }
            });
        }
        let addr = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the server logs its address");
        Server {
            child,
            base: format!("http://{addr}"),
            log,
        }
    }

    fn kill9(&mut self) {
        // `Child::kill` is SIGKILL on Unix: no shutdown code runs.
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    fn logged(&self, message_part: &str) -> Option<Value> {
        self.log
            .lock()
            .unwrap()
            .iter()
            .find(|e| {
                e["fields"]["message"]
                    .as_str()
                    .is_some_and(|m| m.contains(message_part))
            })
            .cloned()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A reproducible drifting stream: batch `i` of session `seed`, steps `i·50+1 ..= (i+1)·50`,
/// with the Q snapshot taken at its last step every fourth batch.
fn batch(seed: u64, i: u64) -> Value {
    let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(i + 1);
    let mut next = move || {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut t, mut s, mut a, mut r, mut s2) = (vec![], vec![], vec![], vec![], vec![]);
    for k in 0..BATCH {
        let step = i * BATCH + k + 1;
        let state = (step * 7 + seed) % 6;
        t.push(step);
        s.push(state);
        a.push(step % 2);
        // the reward of state 0 drifts with the step; the others are noise
        let drift = if state == 0 {
            step as f64 / 2000.0
        } else {
            0.0
        };
        r.push(drift + next() - 0.5);
        s2.push((state + 1 + (next() * 2.0) as u64) % 6);
    }
    let mut body = json!({"t": t, "s": s, "a": a, "r": r, "s_next": s2});
    if i % 4 == 3 {
        let q: Vec<Vec<f64>> = (0..6).map(|_| vec![next(), next() * 0.5]).collect();
        body["snapshot"] = json!({ "q": q });
    }
    body
}

fn session_body(id: &str) -> Value {
    json!({"id": id, "labels": {"env": "ring"},
           "config": {"preset": "robust", "w1": 200, "w2": 400, "h": 50, "min_samples": 2,
                      "hysteresis": 0.01}})
}

async fn post(client: &reqwest::Client, url: String, body: &Value) -> reqwest::Result<Value> {
    client
        .post(url)
        .json(body)
        .send()
        .await?
        .error_for_status()?
        .json()
        .await
}

async fn get(client: &reqwest::Client, url: String) -> Value {
    client
        .get(url)
        .send()
        .await
        .unwrap()
        .error_for_status()
        .unwrap()
        .json()
        .await
        .unwrap()
}

/// Post batches `from..to` of session `id` one after another; returns how many were
/// acknowledged (2xx) before the first failure.
async fn feed(base: &str, id: &str, seed: u64, from: u64, to: u64) -> u64 {
    let client = reqwest::Client::new();
    let mut acked = 0;
    for i in from..to {
        let url = format!("{base}/v1/sessions/{id}/transitions");
        match post(&client, url, &batch(seed, i)).await {
            Ok(_) => acked += 1,
            Err(_) => break,
        }
    }
    acked
}

/// Everything of a session that must be the same after recovery as without a crash.
async fn state_of(base: &str, id: &str) -> Value {
    let client = reqwest::Client::new();
    let detail = get(&client, format!("{base}/v1/sessions/{id}")).await;
    let mut counters = serde_json::Map::new();
    for key in [
        "labels",
        "config",
        "transitions_total",
        "snapshots_total",
        "ticks_total",
        "schedule_updates_total",
        "hysteresis_holds_total",
        "window_transitions",
        "window_keys",
        "schedule",
    ] {
        counters.insert(key.into(), detail[key].clone());
    }
    json!({
        "detail": counters,
        "schedule": get(&client, format!("{base}/v1/sessions/{id}/schedule")).await,
        "history": get(&client, format!("{base}/v1/sessions/{id}/history")).await,
    })
}

/// An uninterrupted in-memory run of session `id` fed batches `0..n`.
async fn reference(id: &str, seed: u64, n: u64) -> (Server, Value) {
    let server = Server::start(None, "interval");
    let client = reqwest::Client::new();
    post(
        &client,
        format!("{}/v1/sessions", server.base),
        &session_body(id),
    )
    .await
    .unwrap();
    assert_eq!(feed(&server.base, id, seed, 0, n).await, n);
    let state = state_of(&server.base, id).await;
    (server, state)
}

async fn metric(base: &str, name: &str) -> f64 {
    let text = reqwest::get(format!("{base}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.trim().parse().ok())
        .unwrap_or_else(|| panic!("{name} not in /metrics"))
}

/// Create sessions, stream batches into each from its own task, and `kill -9` the server once
/// `kill_after` batches are acknowledged in all. Returns, per session, the batches acknowledged.
async fn stream_and_kill(
    server: &mut Server,
    ids: &[&str],
    total: u64,
    kill_after: u64,
) -> Vec<u64> {
    let client = reqwest::Client::new();
    for id in ids {
        post(
            &client,
            format!("{}/v1/sessions", server.base),
            &session_body(id),
        )
        .await
        .unwrap();
    }
    let acked: Vec<Arc<std::sync::atomic::AtomicU64>> =
        ids.iter().map(|_| Arc::default()).collect();
    let mut tasks = Vec::new();
    for (n, id) in ids.iter().enumerate() {
        let (base, id, count) = (server.base.clone(), id.to_string(), acked[n].clone());
        tasks.push(tokio::spawn(async move {
            let client = reqwest::Client::new();
            for i in 0..total {
                let url = format!("{base}/v1/sessions/{id}/transitions");
                if post(&client, url, &batch(n as u64, i)).await.is_err() {
                    break;
                }
                count.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            }
        }));
    }
    let sum = || {
        acked
            .iter()
            .map(|a| a.load(std::sync::atomic::Ordering::SeqCst))
            .sum::<u64>()
    };
    while sum() < kill_after {
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    server.kill9();
    for task in tasks {
        task.await.unwrap();
    }
    let acked: Vec<u64> = acked
        .iter()
        .map(|a| a.load(std::sync::atomic::Ordering::SeqCst))
        .collect();
    for n in &acked {
        assert!(
            *n < total,
            "the kill came before the end of every stream: {acked:?}"
        );
    }
    acked
}

/// Batches of session `id` present on `base` (its step / 50).
async fn batches_present(base: &str, id: &str) -> u64 {
    let client = reqwest::Client::new();
    let schedule = get(&client, format!("{base}/v1/sessions/{id}/schedule")).await;
    let step = schedule["step"].as_u64().unwrap();
    assert_eq!(step % BATCH, 0, "a batch is applied whole or not at all");
    step / BATCH
}

async fn kill_restart_and_compare(fsync: &str) {
    let dir = tempfile::tempdir().unwrap();
    let ids = ["run-a", "run-b", "run-c"];
    let total = 240;
    let mut server = Server::start(Some(dir.path()), fsync);
    let acked = stream_and_kill(&mut server, &ids, total, 300).await;
    drop(server);

    let restarted = Server::start(Some(dir.path()), fsync);
    let ready = get(
        &reqwest::Client::new(),
        format!("{}/readyz", restarted.base),
    )
    .await;
    assert_eq!(ready["storage"], "durable");
    assert_eq!(ready["sessions"], 3);
    assert!(restarted.logged("sessions recovered").is_some());
    for (n, id) in ids.iter().enumerate() {
        let present = batches_present(&restarted.base, id).await;
        // Every acknowledged batch is there; at most the one in flight at the kill besides.
        assert!(
            present == acked[n] || present == acked[n] + 1,
            "{id}: {present} batches recovered, {} acknowledged",
            acked[n]
        );
        let recovered = state_of(&restarted.base, id).await;
        let (reference_server, expected) = reference(id, n as u64, present).await;
        assert_eq!(recovered, expected, "{id} after recovery");
        assert!(
            expected["history"]["entries"].as_array().unwrap().len() > 50,
            "the history is long enough to mean something"
        );
        // And the recovered session goes on exactly as the uninterrupted one.
        let more = (present + 40).min(total);
        assert_eq!(
            feed(&restarted.base, id, n as u64, present, more).await,
            more - present
        );
        assert_eq!(
            feed(&reference_server.base, id, n as u64, present, more).await,
            more - present
        );
        assert_eq!(
            state_of(&restarted.base, id).await,
            state_of(&reference_server.base, id).await,
            "{id} continued after recovery"
        );
    }
    assert!(metric(&restarted.base, "htsched_recovery_records_replayed_total").await > 0.0);
    assert_eq!(
        metric(&restarted.base, "htsched_recovery_damaged_tails_total").await,
        0.0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_acknowledged_batch_survives_kill_9_with_fsync_always() {
    kill_restart_and_compare("always").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_acknowledged_batch_survives_kill_9_without_fsync() {
    // The record is written to the file before the answer, so a process crash loses nothing
    // even when the log is never fsynced.
    kill_restart_and_compare("never").await;
}

/// The newest log segment and the offsets of its frames.
fn last_segment_frames(dir: &Path) -> (PathBuf, Vec<(usize, usize)>) {
    let mut segments: Vec<PathBuf> = std::fs::read_dir(dir.join("wal"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    segments.sort();
    let path = segments.pop().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let mut frames = Vec::new();
    let mut at = 0;
    while at + 8 <= bytes.len() {
        let len = u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
        if at + 8 + len > bytes.len() {
            break;
        }
        frames.push((at, 8 + len));
        at += 8 + len;
    }
    (path, frames)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_torn_or_corrupt_last_record_is_dropped_and_everything_before_it_kept() {
    let dir = tempfile::tempdir().unwrap();
    let id = "run-torn";
    let mut server = Server::start(Some(dir.path()), "interval");
    let acked = stream_and_kill(&mut server, &[id], 200, 80).await[0];
    drop(server);

    // 1. A torn write: half a frame after the last record (the crash came mid-write).
    let (segment, frames) = last_segment_frames(dir.path());
    let (last_at, last_len) = *frames.last().unwrap();
    let mut bytes = std::fs::read(&segment).unwrap();
    let torn = bytes[last_at..last_at + last_len / 2].to_vec();
    bytes.extend_from_slice(&torn);
    std::fs::write(&segment, &bytes).unwrap();
    let server = Server::start(Some(dir.path()), "interval");
    let present = batches_present(&server.base, id).await;
    assert!(
        present == acked || present == acked + 1,
        "{present} vs {acked}"
    );
    let (_reference, expected) = reference(id, 0, present).await;
    assert_eq!(state_of(&server.base, id).await, expected);
    assert_eq!(
        metric(&server.base, "htsched_recovery_damaged_tails_total").await,
        1.0
    );
    assert!(
        metric(&server.base, "htsched_recovery_dropped_bytes_total").await >= torn.len() as f64
    );
    let warning = server
        .logged("damaged tail was dropped")
        .expect("the damage is logged");
    assert!(
        warning["fields"]["reason"]
            .as_str()
            .unwrap()
            .contains("torn"),
        "{warning}"
    );
    // Nothing more is acknowledged in this run: the stream resumes after a kill.
    let mut server = server;
    server.kill9();

    // 2. A corrupt last record: one flipped bit. Start-up rewrote the log as a snapshot, so
    // add more records, kill again, then damage the newest one.
    let mut server = Server::start(Some(dir.path()), "interval");
    assert_eq!(feed(&server.base, id, 0, present, present + 20).await, 20);
    server.kill9();
    let (segment, frames) = last_segment_frames(dir.path());
    assert!(
        frames.len() >= 20,
        "the new records are in the newest segment"
    );
    let (last_at, last_len) = *frames.last().unwrap();
    let mut bytes = std::fs::read(&segment).unwrap();
    bytes[last_at + last_len / 2] ^= 0x04;
    std::fs::write(&segment, &bytes).unwrap();
    let server = Server::start(Some(dir.path()), "interval");
    // The damaged record was the last batch: exactly it is gone, every one before is there.
    let present_now = batches_present(&server.base, id).await;
    assert_eq!(present_now, present + 19);
    let (_reference, expected) = reference(id, 0, present_now).await;
    assert_eq!(state_of(&server.base, id).await, expected);
    assert_eq!(
        metric(&server.base, "htsched_recovery_damaged_tails_total").await,
        1.0
    );
    let warning = server
        .logged("damaged tail was dropped")
        .expect("the damage is logged");
    assert!(
        warning["fields"]["reason"]
            .as_str()
            .unwrap()
            .contains("checksum"),
        "{warning}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_a_data_dir_the_service_says_it_keeps_nothing() {
    let server = Server::start(None, "interval");
    let ready = get(&reqwest::Client::new(), format!("{}/readyz", server.base)).await;
    assert_eq!(ready["storage"], "memory");
    assert!(server.logged("in memory only").is_some());
    assert_eq!(metric(&server.base, "htsched_durable").await, 0.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deleted_sessions_stay_deleted_and_a_reused_id_is_a_new_session_after_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start(Some(dir.path()), "always");
    let client = reqwest::Client::new();
    let base = server.base.clone();
    for id in ["gone", "kept", "reborn"] {
        post(&client, format!("{base}/v1/sessions"), &session_body(id))
            .await
            .unwrap();
        assert_eq!(feed(&base, id, 1, 0, 10).await, 10);
    }
    for id in ["gone", "reborn"] {
        let status = client
            .delete(format!("{base}/v1/sessions/{id}"))
            .send()
            .await
            .unwrap()
            .status();
        assert_eq!(status, 204);
    }
    post(
        &client,
        format!("{base}/v1/sessions"),
        &session_body("reborn"),
    )
    .await
    .unwrap();
    assert_eq!(feed(&base, "reborn", 2, 0, 3).await, 3);
    server.kill9();
    let server = Server::start(Some(dir.path()), "always");
    let list = get(&client, format!("{}/v1/sessions", server.base)).await;
    let ids: Vec<&str> = list["sessions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["kept", "reborn"]);
    assert_eq!(batches_present(&server.base, "kept").await, 10);
    assert_eq!(batches_present(&server.base, "reborn").await, 3);
}

/// Batches `from..to` of session `seed` as NDJSON lines.
fn ndjson(seed: u64, from: u64, to: u64) -> Vec<u8> {
    let mut text = String::new();
    for i in from..to {
        text.push_str(&batch(seed, i).to_string());
        text.push('\n');
    }
    text.into_bytes()
}

async fn step_of(base: &str, id: &str) -> u64 {
    let client = reqwest::Client::new();
    get(&client, format!("{base}/v1/sessions/{id}/schedule")).await["step"]
        .as_u64()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ndjson_stream_cut_by_kill_9_comes_back_as_a_whole_line_prefix() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start(Some(dir.path()), "never");
    let base = server.base.clone();
    let client = reqwest::Client::new();
    post(&client, format!("{base}/v1/sessions"), &session_body("nd"))
        .await
        .unwrap();
    // one whole stream, acknowledged
    let answer = client
        .post(format!("{base}/v1/sessions/nd/transitions"))
        .header("content-type", "application/x-ndjson")
        .body(ndjson(0, 0, 20))
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status(), 200, "{}", answer.text().await.unwrap());

    // a second stream, line by line; the kill comes with ten more lines applied and half a line
    // in flight, before the stream is answered
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Vec<u8>, std::io::Error>>(4);
    let body = reqwest::Body::wrap_stream(tokio_stream::wrappers::ReceiverStream::new(rx));
    let request = client
        .post(format!("{base}/v1/sessions/nd/transitions"))
        .header("content-type", "application/x-ndjson")
        .body(body)
        .send();
    let answered = tokio::spawn(request);
    for i in 20..30 {
        tx.send(Ok(ndjson(0, i, i + 1))).await.unwrap();
        let deadline = std::time::Instant::now() + Duration::from_secs(60);
        while step_of(&base, "nd").await < (i + 1) * BATCH {
            assert!(
                std::time::Instant::now() < deadline,
                "line {i} was not applied"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    }
    let half = ndjson(0, 30, 31);
    tx.send(Ok(half[..half.len() / 2].to_vec())).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    server.kill9();
    assert!(
        answered.await.unwrap().is_err(),
        "the cut stream was never answered"
    );
    drop(tx);

    let server = Server::start(Some(dir.path()), "never");
    let batches = batches_present(&server.base, "nd").await;
    assert!(
        (20..=30).contains(&batches),
        "the acknowledged stream is there and no line past the last applied one: {batches}"
    );
    let (_reference, expected) = reference("nd", 0, batches).await;
    assert_eq!(state_of(&server.base, "nd").await, expected);
}

async fn certificate(base: &str, id: &str) -> Value {
    get(
        &reqwest::Client::new(),
        format!("{base}/v1/certificates/{id}"),
    )
    .await
}

/// Poll certificate `id` until it is done or failed.
async fn finished_certificate(base: &str, id: &str) -> Value {
    let deadline = std::time::Instant::now() + Duration::from_secs(300);
    loop {
        let job = certificate(base, id).await;
        if matches!(job["status"].as_str(), Some("done" | "failed")) {
            return job;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "{id} did not finish: {job}"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn certificates_survive_kill_9_finished_ones_as_they_were_running_ones_run_again() {
    let dir = tempfile::tempdir().unwrap();
    let mut server = Server::start(Some(dir.path()), "always");
    let client = reqwest::Client::new();
    let submit = |base: String, path: Value| {
        let client = client.clone();
        async move {
            post(&client, format!("{base}/v1/certificates"), &path)
                .await
                .unwrap()["id"]
                .as_str()
                .unwrap()
                .to_owned()
        }
    };
    let quick = common::dense_path(6, 3, json!({"grid": 4, "refine": 2}));
    let slow = common::dense_path(40, 9, json!({"grid": 16, "refine": 32}));
    let done_id = submit(server.base.clone(), quick).await;
    let done = finished_certificate(&server.base, &done_id).await;
    assert_eq!(done["status"], "done", "{done}");
    let running_id = submit(server.base.clone(), slow.clone()).await;
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    while certificate(&server.base, &running_id).await["status"] != "running" {
        assert!(
            std::time::Instant::now() < deadline,
            "the slow job never started"
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    server.kill9();

    let server = Server::start(Some(dir.path()), "always");
    assert_eq!(
        certificate(&server.base, &done_id).await,
        done,
        "a finished certificate comes back exactly as it was served"
    );
    // the interrupted one was queued again and runs to the certificate a fresh server computes
    let again = finished_certificate(&server.base, &running_id).await;
    assert_eq!(again["status"], "done", "{again}");
    let fresh = Server::start(None, "always");
    let fresh_id = submit(fresh.base.clone(), slow).await;
    let mut expected = finished_certificate(&fresh.base, &fresh_id).await;
    let mut again = again;
    // the fields that depend on the machine's speed
    for job in [&mut again, &mut expected] {
        let meta = job["result"]["meta"].as_object_mut().unwrap();
        meta.remove("wall_ms");
        meta.remove("phases_ms");
    }
    assert_eq!(again["result"], expected["result"]);
}
