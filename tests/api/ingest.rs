//! Ingest over HTTP: the result does not depend on how a stream is cut, and every bad input is
//! refused with its status and a body naming the field, leaving the session unchanged.

use std::time::Duration;

use serde_json::{json, Value};

use crate::helpers::*;

fn config() -> Value {
    json!({"w1": 200, "w2": 100, "h": 50, "min_samples": 4, "minibatch": 64, "seed": 3})
}

async fn new_session(app: &TestApp, config: Value) -> String {
    let created = app.create(json!({"config": config})).await;
    created["id"].as_str().expect("id").to_owned()
}

fn ndjson(lines: &[Value]) -> Vec<u8> {
    let mut body = Vec::new();
    for line in lines {
        body.extend_from_slice(line.to_string().as_bytes());
        body.push(b'\n');
    }
    body
}

#[tokio::test]
async fn one_stream_cut_four_ways_gives_identical_tick_by_tick_history() {
    let app = spawn_app().await;
    let stream = noisy_stream(5, 3, 6000, 11, 2e-4);
    let mut histories = Vec::new();
    for size in [1usize, 7, 5000] {
        let id = new_session(&app, config()).await;
        for chunk in stream.chunks(size) {
            app.ingest(&id, chunk).await;
        }
        histories.push((format!("batches of {size}"), app.history(&id).await));
    }
    // NDJSON: alternate single-transition lines and batch lines of 13.
    let id = new_session(&app, config()).await;
    let mut lines = Vec::new();
    let mut rest = &stream[..];
    while !rest.is_empty() {
        let (one, tail) = rest.split_at(1);
        lines.push(transition_json(&one[0]));
        let (batch, tail) = tail.split_at(tail.len().min(13));
        if !batch.is_empty() {
            lines.push(batch_json(batch));
        }
        rest = tail;
    }
    let (status, body) = app
        .post_raw(
            &format!("/v1/sessions/{id}/transitions"),
            "application/x-ndjson",
            ndjson(&lines),
        )
        .await;
    assert_eq!(status, 200, "{body}");
    assert_eq!(body["accepted"], 6000);
    assert_eq!(body["lines"], lines.len());
    histories.push(("NDJSON".to_owned(), app.history(&id).await));

    let (_, reference) = &histories[0];
    assert_eq!(
        reference.len(),
        120,
        "one entry per tick of h = 50 over 6000 steps"
    );
    assert!(
        reference.iter().any(|e| e["applied"] == true),
        "the stream moves the schedule"
    );
    for (name, history) in &histories[1..] {
        assert_eq!(history.len(), reference.len(), "{name}");
        for (a, b) in reference.iter().zip(history) {
            assert_eq!(a, b, "{name} differs at tick {}", a["tick"]);
        }
    }
}

/// Everything about a session a refused request must not change.
async fn snapshot_of(app: &TestApp, id: &str) -> (Value, Vec<Value>) {
    let (status, mut detail) = app.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(status, 200);
    detail
        .as_object_mut()
        .expect("object")
        .remove("last_activity_ms");
    (detail, app.history(id).await)
}

fn assert_error(status: u16, body: &Value, expected: u16, field: Option<&str>, what: &str) {
    assert_eq!(status, expected, "{what}: {body}");
    let error = &body["error"];
    assert!(error["code"].is_string(), "{what}: no code in {body}");
    assert!(
        error["message"].as_str().is_some_and(|m| !m.is_empty()),
        "{what}: {body}"
    );
    if let Some(field) = field {
        let got = error["field"]
            .as_str()
            .unwrap_or_else(|| panic!("{what}: no field in {body}"));
        // `a|b`: either column may be the one named (e.g. the two of a length mismatch).
        assert!(
            field.split('|').any(|f| got.contains(f)),
            "{what}: field `{got}` should name `{field}`"
        );
    }
}

/// (what, content type, body, expected status, field the error must name).
type BadCase = (
    &'static str,
    &'static str,
    Vec<u8>,
    u16,
    Option<&'static str>,
);

#[tokio::test]
async fn every_bad_batch_is_refused_precisely_and_leaves_the_session_unchanged() {
    let app = spawn_app_with(|c| c.limits.max_body_bytes = 64 * 1024).await;
    let id = new_session(&app, config()).await;
    let stream = cycle_stream(4, 300, |t| t as f64 * 1e-3);
    app.ingest(&id, &stream).await;
    let before = snapshot_of(&app, &id).await;
    let path = format!("/v1/sessions/{id}/transitions");
    let raw = |text: &str| text.as_bytes().to_vec();

    let cases: Vec<BadCase> = vec![
        (
            "NaN token",
            "application/json",
            raw(r#"{"t":[301,302],"s":[0,1],"a":[0,0],"r":[0.5,NaN],"s_next":[1,2]}"#),
            400,
            Some("r"),
        ),
        (
            "1e400 is infinite",
            "application/json",
            raw(r#"{"t":[301,302],"s":[0,1],"a":[0,0],"r":[0.5,1e400],"s_next":[1,2]}"#),
            422,
            Some("r[1]"),
        ),
        (
            "ragged columns",
            "application/json",
            raw(r#"{"t":[301,302],"s":[0,1],"a":[0,0],"r":[0.5],"s_next":[1,2]}"#),
            422,
            Some("r|s"),
        ),
        (
            "mismatched t",
            "application/json",
            raw(r#"{"t":[301],"s":[0,1],"a":[0,0],"r":[0.5,0.1],"s_next":[1,2]}"#),
            422,
            Some("t|s"),
        ),
        (
            "negative state id",
            "application/json",
            raw(r#"{"t":[301,302],"s":[0,-1],"a":[0,0],"r":[0.5,0.1],"s_next":[1,2]}"#),
            422,
            Some("s[1]"),
        ),
        (
            // Within one batch a decrease is a malformed batch (422); below the session's step
            // it is a conflict with what was already applied (409).
            "decreasing steps within the batch",
            "application/json",
            raw(r#"{"t":[310,305],"s":[0,1],"a":[0,0],"r":[0.5,0.1],"s_next":[1,2]}"#),
            422,
            Some("t[1]"),
        ),
        (
            "a step below the session's",
            "application/json",
            raw(r#"{"t":[100],"s":[0],"a":[0],"r":[0.5],"s_next":[1]}"#),
            409,
            Some("t"),
        ),
        (
            "malformed JSON",
            "application/json",
            raw(r#"{"s":[0,1"#),
            400,
            None,
        ),
        (
            "unknown column",
            "application/json",
            raw(r#"{"s":[0],"a":[0],"r":[0.5],"s_next":[1],"x":[1]}"#),
            422,
            None,
        ),
        (
            "wrong content type",
            "text/plain",
            raw("s=1"),
            415,
            Some("content-type"),
        ),
        (
            "oversized body",
            "application/json",
            {
                let mut body = raw(r#"{"r":["#);
                body.extend(std::iter::repeat_n(b"0.1,".as_slice(), 20_000).flatten());
                body.extend_from_slice(b"0.1]}");
                body
            },
            413,
            None,
        ),
    ];
    for (what, content_type, body, status, field) in cases {
        let (got, response) = app.post_raw(&path, content_type, body).await;
        assert_error(got, &response, status, field, what);
        assert_eq!(
            snapshot_of(&app, &id).await,
            before,
            "{what} changed the session"
        );
    }

    // Q snapshots: ragged discrete rows and non-finite values are refused too.
    let q_path = format!("/v1/sessions/{id}/q-snapshots");
    let (status, body) = app
        .post_raw(&q_path, "application/json", raw(r#"{"q":[[1,2],[1]]}"#))
        .await;
    assert_error(status, &body, 422, Some("q"), "ragged q");
    let (status, body) = app
        .post_raw(&q_path, "application/json", raw(r#"{"q":[[1,1e999]]}"#))
        .await;
    assert_error(status, &body, 422, Some("q[0][1]"), "infinite q");
    assert_eq!(
        snapshot_of(&app, &id).await,
        before,
        "refused snapshots changed the session"
    );

    let (status, body) = app
        .post_json("/v1/sessions/nope/transitions", &batch_json(&stream[..1]))
        .await;
    assert_error(status, &body, 404, None, "unknown session");
}

#[tokio::test]
async fn a_vector_session_refuses_a_wrong_feature_dimension() {
    let app = spawn_app().await;
    let created = app
        .create(
            json!({"config": {"w1": 100, "w2": 100, "h": 50, "features": {"vector": {"dim": 3}}}}),
        )
        .await;
    let id = created["id"].as_str().expect("id");
    let path = format!("/v1/sessions/{id}/transitions");
    let good = json!({"key": [0, 1], "a": [0, 1], "r": [0.1, 0.2], "phi_next": [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]});
    let (status, body) = app.post_json(&path, &good).await;
    assert_eq!(status, 200, "{body}");
    let before = snapshot_of(&app, id).await;
    let bad = json!({"key": [0, 1], "a": [0, 1], "r": [0.1, 0.2], "phi_next": [[0.0, 1.0, 0.0], [1.0, 0.0]]});
    let (status, body) = app.post_json(&path, &bad).await;
    assert_error(status, &body, 422, Some("phi_next[1]"), "short phi row");
    assert_eq!(snapshot_of(&app, id).await, before);
}

#[tokio::test]
async fn an_ndjson_stream_with_a_bad_line_seven_keeps_lines_one_to_six() {
    let app = spawn_app().await;
    let id = new_session(&app, config()).await;
    let stream = cycle_stream(4, 12, |_| 0.5);
    let mut lines: Vec<Value> = stream[..6].iter().map(transition_json).collect();
    lines.push(json!({"t": 7, "s": 0, "a": 0, "r": "high", "s_next": 1}));
    lines.extend(stream[7..].iter().map(transition_json));
    let (status, body) = app
        .post_raw(
            &format!("/v1/sessions/{id}/transitions"),
            "application/x-ndjson",
            ndjson(&lines),
        )
        .await;
    assert_eq!(status, 422, "{body}");
    let error = &body["error"];
    assert_eq!(error["line"], 7);
    assert_eq!(error["applied_lines"], 6);
    assert_eq!(error["applied_transitions"], 6);
    let message = error["message"].as_str().expect("message");
    assert!(message.starts_with("line 7:"), "{message}");
    assert!(message.contains("6 line(s)"), "{message}");
    assert!(
        error["field"].as_str().expect("field").starts_with('r'),
        "{body}"
    );
    let (_, detail) = app.get_json(&format!("/v1/sessions/{id}")).await;
    assert_eq!(detail["transitions_total"], 6);
    assert_eq!(detail["schedule"]["step"], 6);
}

#[tokio::test]
async fn an_ndjson_line_over_the_body_limit_is_refused_with_413() {
    let app = spawn_app_with(|c| c.limits.max_body_bytes = 1024).await;
    let id = new_session(&app, config()).await;
    let small = cycle_stream(4, 3, |_| 0.5);
    let big = cycle_stream(4, 200, |_| 0.5);
    let mut body = ndjson(&[batch_json(&small)]);
    body.extend(ndjson(&[batch_json(&big[3..])]));
    let (status, response) = app
        .post_raw(
            &format!("/v1/sessions/{id}/transitions"),
            "application/x-ndjson",
            body,
        )
        .await;
    assert_error(status, &response, 413, None, "long line");
    assert_eq!(response["error"]["line"], 2);
    assert_eq!(response["error"]["applied_transitions"], 3);
}

#[tokio::test]
async fn the_schedule_is_current_while_an_ndjson_body_still_streams() {
    let app = spawn_app().await;
    let id = new_session(&app, config()).await;
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Vec<u8>, std::io::Error>>(4);
    let body = reqwest::Body::wrap_stream(tokio_stream::wrappers::ReceiverStream::new(rx));
    let request = app
        .client
        .post(app.url(&format!("/v1/sessions/{id}/transitions")))
        .header("content-type", "application/x-ndjson")
        .body(body)
        .send();
    let pending = tokio::spawn(request);
    let stream = cycle_stream(4, 120, |_| 0.5);
    for (k, chunk) in stream.chunks(40).enumerate() {
        tx.send(Ok(ndjson(&[batch_json(chunk)])))
            .await
            .expect("send line");
        let expected = 40 * (k as u64 + 1);
        // The line is applied as soon as it arrives, while the request is still open.
        let mut step = 0;
        for _ in 0..200 {
            step = app.schedule(&id).await["step"].as_u64().expect("step");
            if step == expected {
                break;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        assert_eq!(step, expected, "line {} not applied while streaming", k + 1);
        assert!(!pending.is_finished());
    }
    drop(tx);
    let response = pending.await.expect("joins").expect("response");
    assert_eq!(response.status(), 200);
    let body: Value = response.json().await.expect("json");
    assert_eq!(body["accepted"], 120);
    assert_eq!(body["lines"], 3);
    assert_eq!(body["ticks"], 2);
}
