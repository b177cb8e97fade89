//! Long-poll and Server-Sent Events on the schedule.

use std::time::{Duration, Instant};

use futures::StreamExt;
use serde_json::{json, Value};

use crate::helpers::*;

fn drifting_config() -> Value {
    json!({"w1": 40, "w2": 40, "h": 20, "min_samples": 2, "minibatch": 0, "hysteresis": 0.01})
}

/// Ingest one period of a steep reward drift at a time until the schedule's version moves.
async fn push_until_update(app: &TestApp, id: &str, next_t: &mut u64) -> u64 {
    let start = app.schedule(id).await["version"].as_u64().expect("version");
    for _ in 0..50 {
        let t0 = *next_t;
        let chunk: Vec<Transition> = cycle_stream(2, t0 + 19, |t| 0.05 * t as f64)
            .into_iter()
            .filter(|x| x.t >= t0)
            .collect();
        *next_t += 20;
        let body = app.ingest(id, &chunk).await;
        let version = body["schedule"]["version"].as_u64().expect("version");
        if version > start {
            return version;
        }
    }
    panic!("the schedule never moved");
}

#[tokio::test]
async fn a_long_poll_returns_when_a_newer_version_appears_and_times_out_otherwise() {
    let app = spawn_app().await;
    let id = app.create(json!({"config": drifting_config()})).await["id"]
        .as_str()
        .expect("id")
        .to_owned();
    // Nothing happens: the poll waits its full wait_ms, then answers the current schedule.
    let started = Instant::now();
    let (status, body) = app
        .get_json(&format!(
            "/v1/sessions/{id}/schedule?after_version=0&wait_ms=300"
        ))
        .await;
    let waited = started.elapsed();
    assert_eq!(status, 200);
    assert_eq!(body["version"], 0);
    assert!(
        waited >= Duration::from_millis(290),
        "returned after {waited:?}"
    );

    // An update arrives while the poll waits: it returns early with the newer version.
    let url = app.url(&format!(
        "/v1/sessions/{id}/schedule?after_version=0&wait_ms=20000"
    ));
    let client = app.client.clone();
    let poll = tokio::spawn(async move {
        let started = Instant::now();
        let body: Value = client
            .get(url)
            .send()
            .await
            .expect("sent")
            .json()
            .await
            .expect("json");
        (body, started.elapsed())
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(
        !poll.is_finished(),
        "the poll must wait for a newer version"
    );
    let mut next_t = 1;
    let version = push_until_update(&app, &id, &mut next_t).await;
    let (body, waited) = poll.await.expect("joins");
    assert!(body["version"].as_u64().expect("version") >= 1);
    assert!(body["version"].as_u64().expect("version") <= version);
    assert!(waited < Duration::from_secs(10), "took {waited:?}");

    // An older after_version answers at once.
    let started = Instant::now();
    let (_, body) = app
        .get_json(&format!(
            "/v1/sessions/{id}/schedule?after_version=0&wait_ms=20000"
        ))
        .await;
    assert!(started.elapsed() < Duration::from_secs(2));
    assert_eq!(body["version"], version);

    let (status, body) = app
        .get_json(&format!("/v1/sessions/{id}/schedule?after_version=x"))
        .await;
    assert_eq!(status, 400, "{body}");
}

/// Read SSE frames until `count` `schedule` events arrived; returns their data.
async fn next_events(
    stream: &mut (impl futures::Stream<Item = reqwest::Result<bytes::Bytes>> + Unpin),
    buffer: &mut String,
    count: usize,
) -> Vec<Value> {
    let mut events = Vec::new();
    while events.len() < count {
        while let Some(end) = buffer.find("\n\n") {
            let frame: String = buffer.drain(..end + 2).collect();
            let is_schedule = frame.lines().any(|l| l == "event: schedule");
            if let Some(data) = frame.lines().find_map(|l| l.strip_prefix("data: ")) {
                if is_schedule {
                    events.push(serde_json::from_str(data).expect("event data is JSON"));
                }
            }
        }
        if events.len() >= count {
            break;
        }
        let chunk = tokio::time::timeout(Duration::from_secs(10), stream.next())
            .await
            .expect("an event within 10 s")
            .expect("the stream is open")
            .expect("chunk");
        buffer.push_str(std::str::from_utf8(&chunk).expect("utf-8"));
    }
    events
}

#[tokio::test]
async fn server_sent_events_deliver_one_event_per_applied_update_and_end_on_delete() {
    let app = spawn_app().await;
    let id = app.create(json!({"config": drifting_config()})).await["id"]
        .as_str()
        .expect("id")
        .to_owned();
    let response = app
        .client
        .get(app.url(&format!("/v1/sessions/{id}/schedule/stream")))
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 200);
    assert!(response.headers()["content-type"]
        .to_str()
        .expect("ascii")
        .starts_with("text/event-stream"));
    let mut stream = response.bytes_stream();
    let mut buffer = String::new();
    let first = next_events(&mut stream, &mut buffer, 1).await;
    assert_eq!(first[0]["version"], 0, "the current schedule comes first");
    let mut next_t = 1;
    for _ in 0..3 {
        let version = push_until_update(&app, &id, &mut next_t).await;
        let event = next_events(&mut stream, &mut buffer, 1).await;
        assert_eq!(
            event[0]["version"], version,
            "one event per applied update, in order"
        );
    }
    let response = app
        .client
        .delete(app.url(&format!("/v1/sessions/{id}")))
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 204);
    let ended = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(chunk) = stream.next().await {
            if chunk.is_err() {
                break;
            }
        }
    })
    .await;
    assert!(ended.is_ok(), "the stream did not end after DELETE");
}
