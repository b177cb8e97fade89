//! Connection and request bounds (issue 9): the header-read timeout closes half-open and idle
//! connections, the connection cap holds extra connections in the backlog, a request body must
//! arrive within the request timeout, an NDJSON stream may not stall between lines, past the
//! concurrency limit requests get 503 with Retry-After while the probes answer, labels are
//! capped and counted, and a shutdown ends within its grace period despite a stalled client.

use std::time::{Duration, Instant};

use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::helpers::{batch_json, cycle_stream, spawn_app_with, TestApp};

/// Reads until the server closes the connection (or `limit` passes); returns what was read and
/// how long it took.
async fn read_until_closed(stream: &mut TcpStream, limit: Duration) -> (Vec<u8>, Duration) {
    let started = Instant::now();
    let mut seen = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout_at((started + limit).into(), stream.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return (seen, started.elapsed()),
            Ok(Ok(n)) => seen.extend_from_slice(&buf[..n]),
            Err(_) => panic!("the connection was still open after {limit:?}"),
        }
    }
}

fn streamed_body() -> (
    tokio::sync::mpsc::Sender<Result<Vec<u8>, std::io::Error>>,
    reqwest::Body,
) {
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Vec<u8>, std::io::Error>>(4);
    let body = reqwest::Body::wrap_stream(tokio_stream::wrappers::ReceiverStream::new(rx));
    (tx, body)
}

async fn healthz(app: &TestApp) -> u16 {
    app.client
        .get(app.url("/healthz"))
        .timeout(Duration::from_secs(5))
        .send()
        .await
        .expect("healthz answers")
        .status()
        .as_u16()
}

#[tokio::test]
async fn half_open_and_idle_connections_are_closed_by_the_header_read_timeout() {
    let app = spawn_app_with(|c| c.server.header_read_timeout_ms = 300).await;
    // a socket that never sends a byte
    let mut silent = TcpStream::connect(app.addr).await.unwrap();
    // one that stalls inside its headers
    let mut partial = TcpStream::connect(app.addr).await.unwrap();
    partial
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    // one that finished a request and then sits idle on keep-alive
    let mut idle = TcpStream::connect(app.addr).await.unwrap();
    idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let mut answered = false;
    let mut buf = [0u8; 1024];
    let n = idle.read(&mut buf).await.unwrap();
    if String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 200") {
        answered = true;
    }
    assert!(answered, "the keep-alive request was answered");
    for (name, stream) in [
        ("silent", &mut silent),
        ("partial headers", &mut partial),
        ("idle keep-alive", &mut idle),
    ] {
        let (_, took) = read_until_closed(stream, Duration::from_secs(5)).await;
        assert!(
            took < Duration::from_secs(3),
            "{name}: closed after {took:?}"
        );
        println!("{name}: closed after {took:?}");
    }
    assert_eq!(healthz(&app).await, 200);
}

#[tokio::test]
async fn past_the_connection_cap_a_connection_waits_until_one_closes() {
    let app = spawn_app_with(|c| c.limits.max_connections = 3).await;
    let mut held = Vec::new();
    for _ in 0..3 {
        held.push(TcpStream::connect(app.addr).await.unwrap());
    }
    // give the accept loop time to take all three
    tokio::time::sleep(Duration::from_millis(100)).await;
    let client = app.client.clone();
    let url = app.url("/healthz");
    let started = Instant::now();
    let waiting = tokio::spawn(async move {
        client
            .get(url)
            .timeout(Duration::from_secs(10))
            .send()
            .await
            .map(|r| (r.status().as_u16(), started.elapsed()))
    });
    tokio::time::sleep(Duration::from_millis(400)).await;
    assert!(
        !waiting.is_finished(),
        "a fourth connection was served past the cap of 3"
    );
    drop(held.pop());
    let (status, took) = waiting
        .await
        .unwrap()
        .expect("answered once a connection closed");
    assert_eq!(status, 200);
    assert!(took >= Duration::from_millis(400), "{took:?}");
    println!("the capped connection was answered {took:?} after it was opened");
}

#[tokio::test]
async fn a_request_body_that_does_not_arrive_within_the_request_timeout_is_refused_with_408() {
    let app = spawn_app_with(|c| c.server.request_timeout_ms = 300).await;
    let (tx, body) = streamed_body();
    tx.send(Ok(b"{\"id\": ".to_vec())).await.unwrap();
    let started = Instant::now();
    let response = app
        .client
        .post(app.url("/v1/sessions"))
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .expect("answered");
    let took = started.elapsed();
    assert_eq!(response.status(), 408);
    assert_eq!(
        response
            .headers()
            .get("connection")
            .map(|v| v.to_str().unwrap()),
        Some("close")
    );
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "request_timeout", "{body}");
    assert!(took < Duration::from_secs(3), "{took:?}");
    drop(tx);
    let (status, list) = app.get_json("/v1/sessions").await;
    assert_eq!(
        (status, list),
        (200, json!({"sessions": []})),
        "nothing was created"
    );
    // a body that arrives in time is served as always
    let (status, _) = app.post_json("/v1/sessions", &json!({"id": "ok"})).await;
    assert_eq!(status, 201);
}

#[tokio::test]
async fn an_ndjson_stream_that_stalls_between_lines_is_ended_with_408_and_keeps_its_lines() {
    let app = spawn_app_with(|c| c.server.ndjson_idle_timeout_ms = 600).await;
    let (status, _) = app.post_json("/v1/sessions", &json!({"id": "s"})).await;
    assert_eq!(status, 201);
    let (tx, body) = streamed_body();
    let line = |from: u64| {
        let batch: Vec<_> = cycle_stream(4, from + 10, |_| 0.5)
            .into_iter()
            .skip(from as usize)
            .collect();
        let mut text = serde_json::to_vec(&batch_json(&batch)).unwrap();
        text.push(b'\n');
        text
    };
    let pending = tokio::spawn(
        app.client
            .post(app.url("/v1/sessions/s/transitions"))
            .header("content-type", "application/x-ndjson")
            .body(body)
            .send(),
    );
    // two lines 100 ms apart (each well within the idle timeout), then a half line, then silence
    tx.send(Ok(line(0))).await.unwrap();
    tokio::time::sleep(Duration::from_millis(100)).await;
    tx.send(Ok(line(10))).await.unwrap();
    tx.send(Ok(b"{\"s\": [1".to_vec())).await.unwrap();
    let started = Instant::now();
    assert_eq!(
        healthz(&app).await,
        200,
        "other requests are served meanwhile"
    );
    let response = tokio::time::timeout(Duration::from_secs(5), pending)
        .await
        .expect("the stalled stream was ended")
        .unwrap()
        .unwrap();
    let took = started.elapsed();
    assert_eq!(response.status(), 408);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "idle_timeout", "{body}");
    assert_eq!(body["error"]["line"], 3);
    assert_eq!(body["error"]["applied_lines"], 2);
    assert_eq!(body["error"]["applied_transitions"], 20);
    assert!(took < Duration::from_secs(2), "{took:?}");
    drop(tx);
    let (_, detail) = app.get_json("/v1/sessions/s").await;
    assert_eq!(
        detail["transitions_total"], 20,
        "the applied lines stay applied"
    );
}

#[tokio::test]
async fn past_the_concurrency_limit_requests_get_503_with_retry_after_and_probes_answer() {
    let app = spawn_app_with(|c| c.limits.max_concurrent_requests = 2).await;
    let (status, _) = app.post_json("/v1/sessions", &json!({"id": "p"})).await;
    assert_eq!(status, 201);
    // two long-polls hold both permits
    let polls: Vec<_> = (0..2)
        .map(|_| {
            tokio::spawn(
                app.client
                    .get(app.url("/v1/sessions/p/schedule?after_version=0&wait_ms=3000"))
                    .send(),
            )
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let response = app
        .client
        .get(app.url("/v1/sessions"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 503);
    assert_eq!(
        response
            .headers()
            .get("retry-after")
            .map(|v| v.to_str().unwrap()),
        Some("1")
    );
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "overloaded", "{body}");
    assert_eq!(healthz(&app).await, 200, "/healthz is exempt");
    let response = app.client.get(app.url("/readyz")).send().await.unwrap();
    assert_eq!(response.status(), 200, "/readyz is exempt");
    for poll in polls {
        assert_eq!(poll.await.unwrap().unwrap().status(), 200);
    }
    let (status, _) = app.get_json("/v1/sessions").await;
    assert_eq!(status, 200, "permits are returned");
}

#[tokio::test]
async fn a_429_carries_retry_after() {
    let app = spawn_app_with(|c| c.limits.max_sessions = 1).await;
    let (status, _) = app.post_json("/v1/sessions", &json!({})).await;
    assert_eq!(status, 201);
    let response = app
        .client
        .post(app.url("/v1/sessions"))
        .json(&json!({}))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 429);
    assert_eq!(
        response
            .headers()
            .get("retry-after")
            .map(|v| v.to_str().unwrap()),
        Some("1")
    );
}

#[tokio::test]
async fn labels_are_capped_in_count_and_size_and_counted_in_the_sessions_memory() {
    let app = spawn_app_with(|_| {}).await;
    // the issue's 10,000 labels of 1 KiB
    let many: serde_json::Map<String, Value> = (0..10_000)
        .map(|i| (format!("k{i:05}"), Value::from("x".repeat(1018))))
        .collect();
    let (status, body) = app
        .post_json("/v1/sessions", &json!({"labels": many}))
        .await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["field"], "labels");
    assert!(body["error"]["message"]
        .as_str()
        .unwrap()
        .contains("limits.max_labels"));
    let (status, body) = app
        .post_json(
            "/v1/sessions",
            &json!({"labels": {"big": "y".repeat(2000)}}),
        )
        .await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["field"], "labels.big");
    let (status, list) = app.get_json("/v1/sessions").await;
    assert_eq!((status, list), (200, json!({"sessions": []})));
    // within the caps: created, and the labels count in memory_bytes
    let (_, bare) = app.post_json("/v1/sessions", &json!({"id": "bare"})).await;
    let labels: serde_json::Map<String, Value> = (0..64)
        .map(|i| (format!("k{i:02}"), Value::from("z".repeat(1000))))
        .collect();
    let (status, _) = app
        .post_json("/v1/sessions", &json!({"id": "labelled", "labels": labels}))
        .await;
    assert_eq!(status, 201);
    let _ = bare;
    let memory = |id: &'static str| {
        let app = &app;
        async move {
            app.get_json(&format!("/v1/sessions/{id}")).await.1["memory_bytes"]
                .as_u64()
                .unwrap()
        }
    };
    let (bare, labelled) = (memory("bare").await, memory("labelled").await);
    assert!(labelled >= bare + 64 * 1000, "{bare} → {labelled}");
}

#[tokio::test]
async fn a_shutdown_ends_within_its_grace_period_despite_a_stalled_client() {
    let app = spawn_app_with(|c| {
        c.server.shutdown_grace_ms = 300;
        c.server.request_timeout_ms = 60_000;
    })
    .await;
    // a request whose body never finishes: graceful shutdown would wait for it forever
    let (tx, body) = streamed_body();
    tx.send(Ok(b"{\"id\": ".to_vec())).await.unwrap();
    let stalled = tokio::spawn(
        app.client
            .post(app.url("/v1/sessions"))
            .header("content-type", "application/json")
            .body(body)
            .send(),
    );
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = Instant::now();
    tokio::time::timeout(Duration::from_secs(5), app.stop())
        .await
        .expect("the server stopped");
    let took = started.elapsed();
    assert!(took < Duration::from_secs(2), "{took:?}");
    assert!(
        took >= Duration::from_millis(250),
        "it waited for the grace period: {took:?}"
    );
    println!("stopped {took:?} after the signal with a stalled client");
    drop(tx);
    let _ = stalled.await;
}

#[tokio::test]
async fn the_header_read_timeout_does_not_cut_long_polls_or_event_streams() {
    let app = spawn_app_with(|c| {
        c.server.header_read_timeout_ms = 200;
        c.server.request_timeout_ms = 200;
    })
    .await;
    let config = json!({"w1": 100, "w2": 200, "h": 100, "min_samples": 2, "minibatch": 0});
    let (status, _) = app
        .post_json("/v1/sessions", &json!({"id": "w", "config": config}))
        .await;
    assert_eq!(status, 201);
    // a long-poll that waits 800 ms, four header timeouts
    let started = Instant::now();
    let response = app
        .client
        .get(app.url("/v1/sessions/w/schedule?after_version=0&wait_ms=800"))
        .send()
        .await
        .expect("the long-poll answers");
    assert_eq!(response.status(), 200);
    assert!(started.elapsed() >= Duration::from_millis(700));
    // an event stream stays open past the timeouts: its first event, then another after 600 ms
    let mut response = app
        .client
        .get(app.url("/v1/sessions/w/schedule/stream"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let first = response
        .chunk()
        .await
        .unwrap()
        .expect("the current schedule");
    assert!(String::from_utf8_lossy(&first).contains("event: schedule"));
    tokio::time::sleep(Duration::from_millis(600)).await;
    // a drifting batch makes a schedule update
    let (status, body) = app
        .post_json(
            "/v1/sessions/w/transitions",
            &batch_json(&cycle_stream(4, 2000, |t| if t > 1000 { 5.0 } else { 0.0 })),
        )
        .await;
    assert_eq!(status, 200, "{body}");
    assert!(body["updates"].as_u64().unwrap() > 0, "{body}");
    let next = tokio::time::timeout(Duration::from_secs(5), response.chunk())
        .await
        .expect("the stream is still open")
        .unwrap();
    assert!(
        next.is_some_and(|b| String::from_utf8_lossy(&b).contains("event: schedule")),
        "the stream was closed"
    );
}

#[tokio::test]
async fn the_openapi_document_lists_the_408_and_503_of_the_bounds() {
    let app = spawn_app_with(|_| {}).await;
    let (status, doc) = app.get_json("/v1/openapi.json").await;
    assert_eq!(status, 200);
    let post = &doc["paths"]["/v1/sessions/{id}/transitions"]["post"]["responses"];
    assert!(post["408"].is_object() && post["503"].is_object(), "{post}");
    let get = &doc["paths"]["/v1/sessions"]["get"]["responses"];
    assert!(get["503"].is_object() && get["408"].is_null(), "{get}");
    assert!(doc["paths"]["/healthz"]["get"]["responses"]["503"].is_null());
}

#[tokio::test]
async fn concurrent_scrapes_share_a_rendering_and_a_later_scrape_sees_what_came_before_it() {
    let app = spawn_app_with(|_| {}).await;
    for i in 0..50 {
        let (status, _) = app
            .post_json("/v1/sessions", &json!({"id": format!("m-{i}")}))
            .await;
        assert_eq!(status, 201);
    }
    let scrape = || {
        let client = app.client.clone();
        let url = app.url("/metrics");
        async move {
            let response = client.get(url).send().await.unwrap();
            assert_eq!(response.status(), 200);
            response.text().await.unwrap()
        }
    };
    let texts = futures::future::join_all((0..8).map(|_| scrape())).await;
    for text in &texts {
        assert!(text.contains(r#"session="m-49""#));
    }
    // one more session, then a scrape: it must not be served an older rendering
    let (status, _) = app.post_json("/v1/sessions", &json!({"id": "late"})).await;
    assert_eq!(status, 201);
    assert!(scrape().await.contains(r#"session="late""#));
    let response = app
        .client
        .delete(app.url("/v1/sessions/late"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 204);
    assert!(!scrape().await.contains(r#"session="late""#));
}

#[tokio::test]
async fn idle_sessions_expire_after_the_ttl_and_are_counted_while_active_ones_stay() {
    let app = spawn_app_with(|c| c.limits.session_ttl_ms = 400).await;
    for id in ["idle", "active"] {
        let (status, _) = app.post_json("/v1/sessions", &json!({"id": id})).await;
        assert_eq!(status, 201);
    }
    // keep one session busy for 1.2 s (three TTLs) while the other says nothing
    let started = Instant::now();
    let mut t = 0;
    while started.elapsed() < Duration::from_millis(1200) {
        t += 1;
        let batch = batch_json(&cycle_stream(4, t, |_| 0.0)[t as usize - 1..]);
        let (status, body) = app
            .post_json("/v1/sessions/active/transitions", &batch)
            .await;
        assert_eq!(status, 200, "{body}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let (status, _) = app.get_json("/v1/sessions/idle").await;
    assert_eq!(status, 404, "the idle session expired");
    let (status, _) = app.get_json("/v1/sessions/active").await;
    assert_eq!(status, 200, "the active one stays");
    let metrics = app
        .client
        .get(app.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        metrics.contains("htsched_sessions_expired_total 1"),
        "{metrics}"
    );
    assert!(
        !metrics.contains(r#"session="idle""#),
        "its series are gone"
    );
    assert!(metrics.contains(r#"session="active""#));
}
