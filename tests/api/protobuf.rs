//! Protobuf on the wire (issue 10): `application/x-protobuf` bodies for transition batches and
//! Q snapshots, protobuf answers when `Accept` asks for them, and the same validation and error
//! bodies as JSON. Every test talks to the real server on a loopback port.

use htsched::wire::pb;
use prost::Message;
use serde_json::{json, Value};

use crate::helpers::*;

const PROTOBUF: &str = "application/x-protobuf";

fn batch_pb(transitions: &[Transition]) -> pb::TransitionBatch {
    pb::TransitionBatch {
        t: transitions.iter().map(|x| x.t).collect(),
        s: transitions.iter().map(|x| x.s).collect(),
        a_ids: transitions.iter().map(|x| x.a).collect(),
        r: transitions.iter().map(|x| x.r).collect(),
        s_next: transitions.iter().map(|x| x.s_next).collect(),
        ..Default::default()
    }
}

fn rows(rows: &[Vec<f64>]) -> Vec<pb::Row> {
    rows.iter()
        .map(|values| pb::Row {
            values: values.clone(),
        })
        .collect()
}

/// POST `body` with a content type and an optional `Accept`; the status, the answer's content
/// type and its bytes.
async fn post(
    app: &TestApp,
    path: &str,
    content_type: &str,
    accept: Option<&str>,
    body: Vec<u8>,
) -> (u16, String, Vec<u8>) {
    let mut request = app
        .client
        .post(app.url(path))
        .header("content-type", content_type)
        .body(body);
    if let Some(accept) = accept {
        request = request.header("accept", accept);
    }
    let response = request.send().await.expect("request sent");
    let status = response.status().as_u16();
    let content_type = response
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_owned())
        .unwrap_or_default();
    let bytes = response.bytes().await.expect("body").to_vec();
    (status, content_type, bytes)
}

fn json_of(bytes: &[u8]) -> Value {
    serde_json::from_slice(bytes)
        .unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(bytes)))
}

/// A JSON value without its null members (a protobuf `optional` that is unset serialises as
/// null; the JSON answer omits some and sends others as null).
fn without_nulls(value: &Value) -> Value {
    match value {
        Value::Object(map) => Value::Object(
            map.iter()
                .filter(|(_, v)| !v.is_null())
                .map(|(k, v)| (k.clone(), without_nulls(v)))
                .collect(),
        ),
        Value::Array(items) => Value::Array(items.iter().map(without_nulls).collect()),
        other => other.clone(),
    }
}

const CONFIG: &str = r#"{"w1": 200, "w2": 200, "h": 100, "min_samples": 2, "seed": 7}"#;

#[tokio::test]
async fn a_stream_sent_as_protobuf_and_as_json_gives_a_bit_identical_history() {
    let app = spawn_app().await;
    let config: Value = serde_json::from_str(CONFIG).unwrap();
    app.create(json!({"id": "as-json", "config": config})).await;
    app.create(json!({"id": "as-pb", "config": config})).await;
    let stream = noisy_stream(6, 3, 3000, 11, 1e-4);
    let mut answers = 0;
    for (i, chunk) in stream.chunks(257).enumerate() {
        // Every third batch carries a Q snapshot taken at its last step (the combined request);
        // every fifth is followed by a separate Q snapshot.
        let snapshot_rows = vec![vec![1.0 + i as f64 * 0.01, 0.5], vec![0.25, 0.75]];
        let mut json_batch = batch_json(chunk);
        let mut pb_batch = batch_pb(chunk);
        if i % 3 == 0 {
            json_batch["snapshot"] = json!({"q": snapshot_rows});
            pb_batch.snapshot = Some(pb::QSnapshot {
                q: rows(&snapshot_rows),
                ..Default::default()
            });
        }
        let (status, json_answer) = app
            .post_json("/v1/sessions/as-json/transitions", &json_batch)
            .await;
        assert_eq!(status, 200, "{json_answer}");
        let (status, content_type, bytes) = post(
            &app,
            "/v1/sessions/as-pb/transitions",
            PROTOBUF,
            Some(PROTOBUF),
            pb_batch.encode_to_vec(),
        )
        .await;
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&bytes));
        assert_eq!(content_type, PROTOBUF);
        let pb_answer = pb::IngestResponse::decode(&bytes[..]).expect("an IngestResponse");
        // The protobuf answer carries exactly the JSON answer's values.
        assert_eq!(
            without_nulls(&serde_json::to_value(&pb_answer).unwrap()),
            without_nulls(&json_answer),
            "batch {i}"
        );
        answers += 1;
        if i % 5 == 4 {
            let t = chunk.last().unwrap().t;
            let weights = vec![1.0, 2.0];
            let (status, json_snap) = app
                .post_json(
                    "/v1/sessions/as-json/q-snapshots",
                    &json!({"t": t, "candidates": [[0.5, 0.1, 0.3], [0.2, 0.25]], "weights": weights}),
                )
                .await;
            assert_eq!(status, 200, "{json_snap}");
            let message = pb::QSnapshot {
                t: Some(t),
                candidates: rows(&[vec![0.5, 0.1, 0.3], vec![0.2, 0.25]]),
                weights,
                ..Default::default()
            };
            // Answered in JSON: no `Accept`.
            let (status, content_type, bytes) = post(
                &app,
                "/v1/sessions/as-pb/q-snapshots",
                PROTOBUF,
                None,
                message.encode_to_vec(),
            )
            .await;
            assert_eq!(status, 200, "{}", String::from_utf8_lossy(&bytes));
            assert!(
                content_type.starts_with("application/json"),
                "{content_type}"
            );
            assert_eq!(json_of(&bytes), json_snap);
        }
    }
    assert_eq!(answers, 12);
    let json_history = app.history("as-json").await;
    let pb_history = app.history("as-pb").await;
    assert!(json_history.len() >= 29, "{} entries", json_history.len());
    // The serialised history, byte for byte.
    assert_eq!(
        serde_json::to_string(&json_history).unwrap(),
        serde_json::to_string(&pb_history).unwrap()
    );
    assert_eq!(app.schedule("as-json").await, app.schedule("as-pb").await);
}

#[tokio::test]
async fn vector_batches_with_action_vectors_match_their_json_form() {
    let app = spawn_app().await;
    let config = json!({"w1": 40, "w2": 40, "h": 20, "min_samples": 1,
        "features": {"vector": {"dim": 2, "state_dim": 2, "action_dim": 1,
            "keying": {"grid": 0.25}}}});
    let created = app.create(json!({"id": "v-json", "config": config})).await;
    app.create(json!({"id": "v-pb", "config": created["config"]}))
        .await;
    for round in 0..6u64 {
        let n = 50;
        let state: Vec<Vec<f64>> = (0..n)
            .map(|i| vec![((i + round) % 7) as f64 / 7.0 - 0.5, 0.25])
            .collect();
        let a: Vec<Vec<f64>> = (0..n).map(|i| vec![(i % 3) as f64 / 3.0]).collect();
        let r: Vec<f64> = (0..n)
            .map(|i| (i as f64 * 0.1).sin() + round as f64 * 0.01)
            .collect();
        let phi: Vec<Vec<f64>> = (0..n).map(|i| vec![i as f64 * 0.01, 0.5]).collect();
        let (status, json_answer) = app
            .post_json(
                "/v1/sessions/v-json/transitions",
                &json!({"state": state, "a": a, "r": r, "phi_next": phi}),
            )
            .await;
        assert_eq!(status, 200, "{json_answer}");
        let message = pb::TransitionBatch {
            state: rows(&state),
            a_vectors: rows(&a),
            r,
            phi_next: rows(&phi),
            ..Default::default()
        };
        let (status, _, bytes) = post(
            &app,
            "/v1/sessions/v-pb/transitions",
            PROTOBUF,
            None,
            message.encode_to_vec(),
        )
        .await;
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&bytes));
        assert_eq!(json_of(&bytes), json_answer);
    }
    let json_history = app.history("v-json").await;
    assert!(json_history.len() >= 10);
    assert_eq!(json_history, app.history("v-pb").await);
}

#[tokio::test]
async fn malformed_protobuf_is_a_400_that_names_the_problem() {
    let app = spawn_app().await;
    app.create(json!({"id": "m"})).await;
    // Field 4 (`r`, packed doubles) claiming 100 bytes of which 3 follow.
    let truncated = vec![0x22, 100, 1, 2, 3];
    // Field 2 (`s`) with wire type 1 (fixed64) and no payload.
    let wrong_wire_type = vec![0x11];
    for (body, expect) in [
        (truncated, "buffer underflow"),
        (wrong_wire_type, "TransitionBatch.s"),
    ] {
        let (status, content_type, bytes) = post(
            &app,
            "/v1/sessions/m/transitions",
            PROTOBUF,
            Some(PROTOBUF),
            body,
        )
        .await;
        assert_eq!(status, 400);
        // Errors stay JSON, whatever `Accept` asked for.
        assert!(
            content_type.starts_with("application/json"),
            "{content_type}"
        );
        let error = json_of(&bytes);
        assert_eq!(error["error"]["code"], "malformed_protobuf", "{error}");
        let message = error["error"]["message"].as_str().unwrap();
        assert!(message.contains(expect), "{message}");
    }
    let (status, _, bytes) = post(
        &app,
        "/v1/sessions/m/q-snapshots",
        PROTOBUF,
        None,
        vec![0x12, 9, 0x0a],
    )
    .await;
    assert_eq!(status, 400);
    assert_eq!(json_of(&bytes)["error"]["code"], "malformed_protobuf");
    // Nothing was applied.
    assert_eq!(app.schedule("m").await["step"], 0);
}

#[tokio::test]
async fn invalid_batches_get_the_same_error_body_as_json() {
    let app = spawn_app().await;
    app.create(
        json!({"id": "e", "config": {"features": {"tabular": {"n_states": 4, "n_actions": 2}}}}),
    )
    .await;
    let good = cycle_stream(4, 4, |_| 0.5);
    let mut short_s = batch_pb(&good);
    short_s.s.pop();
    let mut json_short_s = batch_json(&good);
    json_short_s["s"].as_array_mut().unwrap().pop();
    let mut bad_action = batch_pb(&good);
    bad_action.a_ids[2] = 7;
    let mut json_bad_action = batch_json(&good);
    json_bad_action["a"][2] = json!(7);
    let mut nan = batch_pb(&good);
    nan.r[1] = f64::INFINITY;
    let mut json_nan = batch_json(&good);
    // JSON has no infinity: the closest refused value is one beyond 1e100.
    json_nan["r"][1] = json!(1e101);
    let mut backwards = batch_pb(&good);
    backwards.t[3] = 1;
    let mut json_backwards = batch_json(&good);
    json_backwards["t"][3] = json!(1);
    for (message, json_body, status) in [
        (short_s, json_short_s, 422),
        (bad_action, json_bad_action, 422),
        (backwards, json_backwards, 422),
    ] {
        let (json_status, json_error) = app
            .post_json("/v1/sessions/e/transitions", &json_body)
            .await;
        assert_eq!(json_status, status, "{json_error}");
        let (pb_status, _, bytes) = post(
            &app,
            "/v1/sessions/e/transitions",
            PROTOBUF,
            None,
            message.encode_to_vec(),
        )
        .await;
        assert_eq!(pb_status, status);
        assert_eq!(json_of(&bytes), json_error);
    }
    let (status, _, bytes) = post(
        &app,
        "/v1/sessions/e/transitions",
        PROTOBUF,
        None,
        nan.encode_to_vec(),
    )
    .await;
    assert_eq!(status, 422);
    let error = json_of(&bytes);
    assert_eq!(error["error"]["field"], "r[1]", "{error}");
    assert!(error["error"]["message"]
        .as_str()
        .unwrap()
        .contains("infinite"));
    let (status, json_error) = app.post_json("/v1/sessions/e/transitions", &json_nan).await;
    assert_eq!(status, 422);
    assert_eq!(json_error["error"]["field"], "r[1]");

    // The protobuf-only checks: the JSON-only `a`, and two forms of the action column.
    let mut json_only = batch_pb(&good);
    json_only.a_ids.clear();
    json_only.a = vec![pb::Any {}; 4];
    let mut both = batch_pb(&good);
    let zeros: Vec<Vec<f64>> = (0..4).map(|_| vec![0.0]).collect();
    both.a_vectors = rows(&zeros);
    for (message, field) in [(json_only, "a"), (both, "a_vectors")] {
        let (status, _, bytes) = post(
            &app,
            "/v1/sessions/e/transitions",
            PROTOBUF,
            None,
            message.encode_to_vec(),
        )
        .await;
        assert_eq!(status, 422);
        let error = json_of(&bytes);
        assert_eq!(error["error"]["code"], "invalid_input");
        assert_eq!(error["error"]["field"], field, "{error}");
    }
    // And a ragged snapshot, as in JSON.
    let ragged = pb::QSnapshot {
        q: rows(&[vec![1.0, 0.0], vec![1.0]]),
        ..Default::default()
    };
    let (status, _, bytes) = post(
        &app,
        "/v1/sessions/e/q-snapshots",
        PROTOBUF,
        None,
        ragged.encode_to_vec(),
    )
    .await;
    let (json_status, json_error) = app
        .post_json(
            "/v1/sessions/e/q-snapshots",
            &json!({"q": [[1.0, 0.0], [1.0]]}),
        )
        .await;
    assert_eq!(status, json_status);
    assert_eq!(status, 422);
    assert_eq!(json_of(&bytes), json_error);
    // Nothing refused was applied.
    assert_eq!(app.schedule("e").await["step"], 0);
}

#[tokio::test]
async fn accept_chooses_the_answer_and_other_routes_refuse_protobuf() {
    let app = spawn_app().await;
    app.create(json!({"id": "n"})).await;
    let mut t = 0;
    for (accept, protobuf) in [
        (None, false),
        (Some("application/json"), false),
        (Some("*/*"), false),
        (Some(PROTOBUF), true),
        (Some("application/json;q=0.5, application/x-protobuf"), true),
        (
            Some("application/x-protobuf;q=0.2, application/json"),
            false,
        ),
        (Some("application/x-protobuf;q=0"), false),
        (Some("text/html, application/x-protobuf;q=0.9"), true),
    ] {
        t += 4;
        let batch = batch_pb(&cycle_stream(4, t, |_| 0.5)[t as usize - 4..]).encode_to_vec();
        let (status, content_type, bytes) =
            post(&app, "/v1/sessions/n/transitions", PROTOBUF, accept, batch).await;
        assert_eq!(status, 200, "{accept:?}");
        if protobuf {
            assert_eq!(content_type, PROTOBUF, "{accept:?}");
            let answer = pb::IngestResponse::decode(&bytes[..]).unwrap();
            assert_eq!(answer.accepted, 4);
            assert_eq!(answer.step, t);
        } else {
            assert!(content_type.starts_with("application/json"), "{accept:?}");
            assert_eq!(json_of(&bytes)["step"], t);
        }
    }
    // A JSON body may ask for a protobuf answer too.
    let (status, content_type, bytes) = post(
        &app,
        "/v1/sessions/n/transitions",
        "application/json",
        Some(PROTOBUF),
        serde_json::to_vec(&json!({"s": [0], "a": [0], "r": [1.0], "s_next": [1]})).unwrap(),
    )
    .await;
    assert_eq!(status, 200);
    assert_eq!(content_type, PROTOBUF);
    assert_eq!(pb::IngestResponse::decode(&bytes[..]).unwrap().accepted, 1);
    // Routes without a protobuf form stay 415 in the error shape; the ingest routes name it.
    let (status, _, bytes) = post(&app, "/v1/sessions", PROTOBUF, None, vec![]).await;
    assert_eq!(status, 415);
    let error = json_of(&bytes);
    assert_eq!(error["error"]["code"], "unsupported_media_type");
    let (status, _, bytes) = post(
        &app,
        "/v1/sessions/n/transitions",
        "text/plain",
        None,
        vec![],
    )
    .await;
    assert_eq!(status, 415);
    let error = json_of(&bytes);
    assert_eq!(error["error"]["field"], "content-type");
    assert!(
        error["error"]["message"]
            .as_str()
            .unwrap()
            .contains("application/x-protobuf"),
        "{error}"
    );
    // The JSON API refuses the protobuf-only fields.
    let (status, error) = app
        .post_json(
            "/v1/sessions/n/transitions",
            &json!({"s": [0], "a_ids": [0], "r": [1.0], "s_next": [1]}),
        )
        .await;
    assert_eq!(status, 422, "{error}");
    assert_eq!(error["error"]["code"], "invalid_json");
}

#[tokio::test]
async fn protobuf_batches_are_journaled_and_recovered() {
    let dir = tempfile::tempdir().unwrap();
    let data_dir = dir.path().to_owned();
    let configure = |config: &mut htsched::config::Config| {
        config.server.data_dir = Some(data_dir.clone());
    };
    let app = spawn_app_with(configure).await;
    let config: Value = serde_json::from_str(CONFIG).unwrap();
    app.create(json!({"id": "d", "config": config})).await;
    let stream = noisy_stream(5, 2, 1200, 3, 1e-4);
    for (i, chunk) in stream.chunks(300).enumerate() {
        let mut message = batch_pb(chunk);
        if i == 1 {
            message.snapshot = Some(pb::QSnapshot {
                q: rows(&[vec![1.0, 0.2], vec![0.3, 0.9]]),
                ..Default::default()
            });
        }
        let (status, _, bytes) = post(
            &app,
            "/v1/sessions/d/transitions",
            PROTOBUF,
            None,
            message.encode_to_vec(),
        )
        .await;
        assert_eq!(status, 200, "{}", String::from_utf8_lossy(&bytes));
    }
    let snapshot = pb::QSnapshot {
        t: Some(1200),
        q: rows(&[vec![0.5, 0.1]]),
        ..Default::default()
    };
    let (status, _, _) = post(
        &app,
        "/v1/sessions/d/q-snapshots",
        PROTOBUF,
        None,
        snapshot.encode_to_vec(),
    )
    .await;
    assert_eq!(status, 200);
    let history = app.history("d").await;
    let schedule = app.schedule("d").await;
    assert!(history.len() >= 11);
    app.stop().await;
    let app = spawn_app_with(configure).await;
    assert_eq!(app.history("d").await, history);
    assert_eq!(app.schedule("d").await, schedule);
}
