//! The one HTTP layer (issue 9): every route reads, checks and decodes bodies the same way, and
//! every answer of the router itself (405, unknown routes, bad paths) is in the error shape.

use std::time::Duration;

use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::helpers::{spawn_app, TestApp};

/// A small certificate path that the engine accepts.
fn small_path() -> Value {
    json!({
        "gamma": 0.9,
        "n_states": 2,
        "n_actions": 2,
        "path": {"kind": "knots", "knots": [
            {"tau": 0.0, "rewards": [[1.0, 0.0], [0.0, 1.0]],
             "transitions": [[[0.9, 0.1], [0.1, 0.9]], [[0.8, 0.2], [0.3, 0.7]]]},
            {"tau": 1.0, "rewards": [[0.0, 1.0], [1.0, 0.0]],
             "transitions": [[[0.9, 0.1], [0.1, 0.9]], [[0.8, 0.2], [0.3, 0.7]]]}
        ]},
        "options": {"grid": 4, "refine": 4}
    })
}

/// POST `body` as it is, with `content_type` unless `None`.
async fn post_raw(
    app: &TestApp,
    path: &str,
    content_type: Option<&str>,
    body: impl Into<String>,
) -> (u16, Value) {
    let mut request = app.client.post(app.url(path)).body(body.into());
    if let Some(content_type) = content_type {
        request = request.header("content-type", content_type);
    }
    let response = request.send().await.expect("request sent");
    let status = response.status().as_u16();
    let text = response.text().await.expect("a body");
    let body = serde_json::from_str(&text)
        .unwrap_or_else(|_| panic!("{path}: not JSON ({status}): {text:?}"));
    (status, body)
}

/// The `error` object of an error body, checked to be in the shape.
fn error_of(body: &Value) -> &Value {
    let error = &body["error"];
    assert!(error["code"].is_string(), "not the error shape: {body}");
    assert!(error["message"].is_string(), "not the error shape: {body}");
    error
}

async fn with_session(app: &TestApp, id: &str) {
    app.create(json!({"id": id})).await;
}

const JSON: Option<&str> = Some("application/json");

#[tokio::test]
async fn a_number_beyond_f64_gets_the_same_status_on_every_route() {
    let app = spawn_app().await;
    with_session(&app, "s").await;
    let path = small_path().to_string().replacen("0.9,", "1e400,", 1);
    let cases = [
        ("/v1/sessions", r#"{"config": {"eta0": 1e400}}"#.to_owned()),
        (
            "/v1/sessions/s/transitions",
            r#"{"s": [0], "a": [0], "r": [1e400], "s_next": [1]}"#.to_owned(),
        ),
        (
            "/v1/sessions/s/q-snapshots",
            r#"{"q": [[1e400, 0.0]]}"#.to_owned(),
        ),
        ("/v1/certificates", path),
    ];
    for (route, body) in cases {
        let (status, body) = post_raw(&app, route, JSON, body).await;
        assert_eq!(status, 422, "{route}: {body}");
        assert_eq!(error_of(&body)["code"], "invalid_input", "{route}: {body}");
        assert!(error_of(&body)["field"].is_string(), "{route}: {body}");
    }
    app.stop().await;
}

#[tokio::test]
async fn a_missing_content_type_is_a_415_on_every_route() {
    let app = spawn_app().await;
    with_session(&app, "s").await;
    let cases = [
        ("/v1/sessions", json!({"id": "t"}).to_string()),
        (
            "/v1/sessions/s/transitions",
            json!({"s": [0], "a": [0], "r": [0.0], "s_next": [1]}).to_string(),
        ),
        (
            "/v1/sessions/s/q-snapshots",
            json!({"q": [[1.0, 0.0]]}).to_string(),
        ),
        ("/v1/certificates", small_path().to_string()),
    ];
    for (route, body) in cases {
        for content_type in [None, Some("text/plain")] {
            let (status, answer) = post_raw(&app, route, content_type, body.clone()).await;
            assert_eq!(status, 415, "{route} {content_type:?}: {answer}");
            assert_eq!(error_of(&answer)["code"], "unsupported_media_type");
        }
        // The same body with the content type is accepted (so the 415 is about the header).
        let (status, answer) = post_raw(&app, route, JSON, body).await;
        assert!(status < 300, "{route}: {answer}");
    }
    app.stop().await;
}

#[tokio::test]
async fn an_array_in_place_of_an_object_is_refused_naming_the_problem() {
    let app = spawn_app().await;
    with_session(&app, "s").await;
    // `["x"]` once created session `x`: serde reads a struct from the sequence of its fields.
    let (status, body) = post_raw(&app, "/v1/sessions", JSON, r#"["x"]"#).await;
    assert_eq!(status, 400, "{body}");
    let message = error_of(&body)["message"].as_str().unwrap().to_owned();
    assert!(message.contains("expected a JSON object"), "{message}");
    let missing = app
        .client
        .get(app.url("/v1/sessions/x"))
        .send()
        .await
        .unwrap();
    assert_eq!(missing.status(), 404);
    for (route, body, field) in [
        ("/v1/sessions", r#"{"config": [0.001]}"#, Some("config")),
        (
            "/v1/sessions/s/transitions",
            r#"[[0], [0], [0.0], [1]]"#,
            None,
        ),
        (
            "/v1/sessions/s/transitions",
            r#"{"s": [0], "a": [0], "r": [0.0], "s_next": [1], "snapshot": [[[1.0, 0.0]]]}"#,
            Some("snapshot"),
        ),
        ("/v1/sessions/s/q-snapshots", r#"[[[1.0, 0.0]]]"#, None),
        ("/v1/certificates", r#"[0.9, 2, 2]"#, None),
    ] {
        let (status, answer) = post_raw(&app, route, JSON, body).await;
        assert!(status == 400 || status == 422, "{route} {body}: {answer}");
        let error = error_of(&answer);
        assert!(
            error["message"]
                .as_str()
                .unwrap()
                .contains("expected a JSON object"),
            "{route} {body}: {answer}"
        );
        assert_eq!(error["field"].as_str(), field, "{route} {body}: {answer}");
    }
    // An NDJSON line that is an array is refused too.
    let (status, answer) = post_raw(
        &app,
        "/v1/sessions/s/transitions",
        Some("application/x-ndjson"),
        "[0, 0, 0.0, 1]\n",
    )
    .await;
    assert_eq!(status, 422, "{answer}");
    assert_eq!(answer["error"]["line"], 1, "{answer}");
    let detail: Value = app
        .client
        .get(app.url("/v1/sessions/s"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(detail["transitions_total"], 0, "{detail}");
    app.stop().await;
}

#[tokio::test]
async fn duplicate_keys_are_refused_in_json_bodies_and_ndjson_lines() {
    let app = spawn_app().await;
    with_session(&app, "s").await;
    for (route, body, field) in [
        ("/v1/sessions", r#"{"id": "a", "id": "b"}"#, "id"),
        (
            "/v1/sessions",
            r#"{"labels": {"k": "1", "k": "2"}}"#,
            "labels.k",
        ),
        (
            "/v1/sessions/s/transitions",
            r#"{"s": [0], "a": [0], "r": [0.0], "r": [1.0], "s_next": [1]}"#,
            "r",
        ),
        (
            "/v1/sessions/s/q-snapshots",
            r#"{"q": [[1.0, 0.0]], "q": [[0.0, 1.0]]}"#,
            "q",
        ),
    ] {
        let (status, answer) = post_raw(&app, route, JSON, body).await;
        assert!(status == 400 || status == 422, "{route} {body}: {answer}");
        let error = error_of(&answer);
        assert!(
            error["message"].as_str().unwrap().contains("duplicate key"),
            "{route} {body}: {answer}"
        );
        assert_eq!(error["field"], field, "{route} {body}: {answer}");
    }
    let path = small_path()
        .to_string()
        .replacen(r#""gamma":0.9"#, r#""gamma":0.9,"gamma":0.5"#, 1);
    assert!(path.contains(r#""gamma":0.5"#), "{path}");
    let (status, answer) = post_raw(&app, "/v1/certificates", JSON, path).await;
    assert_eq!(status, 422, "{answer}");
    assert_eq!(error_of(&answer)["field"], "gamma", "{answer}");
    // NDJSON: a single transition and a batch line, each with a key twice; the line before
    // stays applied.
    for line in [
        r#"{"s": 0, "a": 0, "r": 0.0, "r": 5.0, "s_next": 1}"#,
        r#"{"s": [0], "a": [0], "a": [1], "r": [0.0], "s_next": [1]}"#,
    ] {
        let body = format!(
            "{}\n{line}\n",
            json!({"s": 0, "a": 0, "r": 0.0, "s_next": 1})
        );
        let (status, answer) = post_raw(
            &app,
            "/v1/sessions/s/transitions",
            Some("application/x-ndjson"),
            body,
        )
        .await;
        assert_eq!(status, 422, "{line}: {answer}");
        assert_eq!(answer["error"]["line"], 2, "{answer}");
        assert_eq!(answer["error"]["applied_lines"], 1, "{answer}");
        assert!(
            answer["error"]["message"]
                .as_str()
                .unwrap()
                .contains("duplicate key"),
            "{answer}"
        );
    }
    app.stop().await;
}

#[tokio::test]
async fn the_routers_own_answers_are_in_the_error_shape() {
    let app = spawn_app().await;
    // 405, with the methods allowed.
    let response = app
        .client
        .delete(app.url("/v1/sessions"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 405);
    let allow = response.headers()["allow"].to_str().unwrap().to_owned();
    assert!(allow.contains("GET") && allow.contains("POST"), "{allow}");
    let body: Value = response.json().await.expect("a JSON 405");
    assert_eq!(error_of(&body)["code"], "method_not_allowed", "{body}");
    // 404 of a route that does not exist.
    let response = app.client.get(app.url("/v1/nope")).send().await.unwrap();
    assert_eq!(response.status(), 404);
    let body: Value = response.json().await.expect("a JSON 404");
    assert_eq!(error_of(&body)["code"], "not_found", "{body}");
    // A path segment that is not UTF-8 once decoded.
    for path in [
        "/v1/sessions/%FF",
        "/v1/sessions/%FF/schedule",
        "/v1/certificates/%C3",
    ] {
        let response = app.client.get(app.url(path)).send().await.unwrap();
        assert_eq!(response.status(), 400, "{path}");
        let body: Value = response.json().await.expect("a JSON 400");
        assert_eq!(error_of(&body)["code"], "bad_path", "{path}: {body}");
    }
    // A query that does not decode.
    let response = app
        .client
        .get(app.url("/v1/examples/ring?n=3&n=4"))
        .send()
        .await
        .unwrap();
    let status = response.status();
    let body: Value = response.json().await.expect("a JSON answer");
    assert_eq!(status, 400, "{body}");
    assert_eq!(error_of(&body)["code"], "bad_query", "{body}");
    // Query integers are int64 in the document: one past i64::MAX, or a value that is not a
    // whole number, is refused by name with the same code.
    with_session(&app, "q").await;
    for name in ["after_version", "wait_ms"] {
        for value in ["9223372036854775808", "-1", "soon"] {
            let path = format!("/v1/sessions/q/schedule?{name}={value}");
            let response = app.client.get(app.url(&path)).send().await.unwrap();
            let status = response.status();
            let body: Value = response.json().await.expect("a JSON answer");
            assert_eq!(status, 400, "{name}={value}: {body}");
            assert_eq!(error_of(&body)["code"], "bad_query", "{body}");
            assert_eq!(error_of(&body)["field"], name, "{body}");
        }
    }
    let path = "/v1/sessions/q/schedule?after_version=9223372036854775807&wait_ms=1";
    let response = app.client.get(app.url(path)).send().await.unwrap();
    assert_eq!(response.status(), 200, "i64::MAX itself is accepted");
    app.stop().await;
}

/// Send `head` and then `body_part` on one connection, and read the answer's head.
async fn raw_exchange(app: &TestApp, head: &str, body_part: &[u8]) -> String {
    let mut stream = tokio::net::TcpStream::connect(app.addr).await.unwrap();
    stream.write_all(head.as_bytes()).await.unwrap();
    stream.write_all(body_part).await.unwrap();
    let mut answer = Vec::new();
    let mut buffer = [0u8; 4096];
    let read = async {
        loop {
            let n = stream.read(&mut buffer).await.unwrap_or(0);
            if n == 0 {
                break;
            }
            answer.extend_from_slice(&buffer[..n]);
            if let Some(end) = answer.windows(4).position(|w| w == b"\r\n\r\n") {
                answer.truncate(end);
                break;
            }
        }
    };
    tokio::time::timeout(Duration::from_secs(10), read)
        .await
        .expect("an answer within 10 s");
    String::from_utf8_lossy(&answer).to_ascii_lowercase()
}

#[tokio::test]
async fn an_early_refusal_on_a_keep_alive_connection_says_connection_close() {
    let app = spawn_app().await;
    with_session(&app, "s").await;
    let partial = br#"{"s": [0, 1, 2"#;
    for (target, content_type, status) in [
        // unknown session: refused before a byte of the body is read
        ("/v1/sessions/nope/transitions", "application/json", "404"),
        // wrong content type
        ("/v1/sessions/s/transitions", "text/plain", "415"),
        // an unknown route
        ("/v1/nothing-here", "application/json", "404"),
    ] {
        let head = format!(
            "POST {target} HTTP/1.1\r\nhost: test\r\nconnection: keep-alive\r\n\
             content-type: {content_type}\r\ncontent-length: 100000\r\n\r\n"
        );
        let answer = raw_exchange(&app, &head, partial).await;
        assert!(
            answer.starts_with(&format!("http/1.1 {status}")),
            "{target}: {answer}"
        );
        assert!(
            answer.contains("connection: close"),
            "{target}: no `Connection: close`: {answer}"
        );
    }
    // A body that was read whole keeps the connection open, even when it is refused.
    let body = br#"{"s": [0], "a": [0], "r": ["x"], "s_next": [1]}"#;
    let head = format!(
        "POST /v1/sessions/s/transitions HTTP/1.1\r\nhost: test\r\n\
         content-type: application/json\r\ncontent-length: {}\r\n\r\n",
        body.len()
    );
    let answer = raw_exchange(&app, &head, body).await;
    assert!(answer.starts_with("http/1.1 422"), "{answer}");
    assert!(!answer.contains("connection: close"), "{answer}");
    app.stop().await;
}

/// Read one answer's head from `stream` (up to the blank line), within `within`.
async fn read_head(stream: &mut tokio::net::TcpStream, within: Duration) -> Option<String> {
    let mut answer = Vec::new();
    let mut byte = [0u8; 1];
    let read = async {
        while !answer.ends_with(b"\r\n\r\n") {
            if stream.read(&mut byte).await.unwrap_or(0) == 0 {
                break;
            }
            answer.push(byte[0]);
        }
    };
    tokio::time::timeout(within, read).await.ok()?;
    Some(String::from_utf8_lossy(&answer).to_ascii_lowercase())
}

#[tokio::test]
async fn head_on_the_schedule_stream_answers_the_headers_and_frees_the_connection() {
    let app = spawn_app().await;
    with_session(&app, "s").await;
    let mut stream = tokio::net::TcpStream::connect(app.addr).await.unwrap();
    let head = "HEAD /v1/sessions/s/schedule/stream HTTP/1.1\r\nhost: test\r\n\r\n";
    stream.write_all(head.as_bytes()).await.unwrap();
    let answer = read_head(&mut stream, Duration::from_secs(5))
        .await
        .expect("the HEAD is answered");
    assert!(answer.starts_with("http/1.1 200"), "{answer}");
    assert!(answer.contains("text/event-stream"), "{answer}");
    // An empty body said so: without a length, a client that reads a HEAD answer's body (curl
    // -X HEAD) waited on the connection for the endless stream.
    assert!(answer.contains("content-length: 0"), "{answer}");
    // The connection is free for the next request at once.
    let next = "GET /healthz HTTP/1.1\r\nhost: test\r\n\r\n";
    stream.write_all(next.as_bytes()).await.unwrap();
    let answer = read_head(&mut stream, Duration::from_secs(3))
        .await
        .expect("the next request on the connection is answered within 3 s");
    assert!(answer.starts_with("http/1.1 200"), "{answer}");
    app.stop().await;
}

#[tokio::test]
async fn a_429_asks_for_a_pause_in_retry_after() {
    let app = crate::helpers::spawn_app_with(|config| config.limits.max_sessions = 1).await;
    with_session(&app, "one").await;
    let response = app
        .client
        .post(app.url("/v1/sessions"))
        .json(&json!({"id": "two"}))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 429);
    assert!(response.headers().contains_key("retry-after"));
    app.stop().await;
}

#[tokio::test]
async fn the_openapi_document_has_every_answer_body_and_the_real_bounds() {
    let app = spawn_app().await;
    let document: Value = app
        .client
        .get(app.url("/v1/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    // The JSON 200 of the history sits beside its CSV form (two 200 entries collapsed to one).
    let history = &document["paths"]["/v1/sessions/{id}/history"]["get"]["responses"]["200"];
    assert_eq!(
        history["content"]["application/json"]["schema"]["$ref"],
        "#/components/schemas/HistoryResponse",
        "{history}"
    );
    assert!(history["content"]["text/csv"].is_object(), "{history}");
    // Every 4xx and 5xx response has the error body's schema.
    let mut errors = 0;
    for (path, item) in document["paths"].as_object().unwrap() {
        for (method, operation) in item.as_object().unwrap() {
            for (status, response) in operation["responses"].as_object().unwrap() {
                if status.starts_with('4') || status.starts_with('5') {
                    errors += 1;
                    assert_eq!(
                        response["content"]["application/json"]["schema"]["$ref"],
                        "#/components/schemas/ErrorResponse",
                        "{method} {path} {status}"
                    );
                }
            }
        }
    }
    assert!(errors > 30, "{errors}");
    let schemas = &document["components"]["schemas"];
    assert!(schemas["ErrorObject"]["properties"]["line"].is_object());
    // The ingest body's one always-required column, and bounds of config and query fields.
    let required = schemas["TransitionBatch"]["required"].as_array().unwrap();
    assert!(required.contains(&json!("r")), "{required:?}");
    let config = &schemas["SessionConfigInput"]["properties"];
    assert_eq!(config["w1"]["maximum"], 100_000_000, "{}", config["w1"]);
    assert_eq!(config["w1"]["minimum"], 1);
    assert_eq!(
        config["ema_beta"]["exclusiveMaximum"], 1,
        "{}",
        config["ema_beta"]
    );
    let ring = document["paths"]["/v1/examples/ring"]["get"]["parameters"]
        .as_array()
        .unwrap();
    let n = ring.iter().find(|p| p["name"] == "n").unwrap();
    assert_eq!(n["schema"]["maximum"], 400, "{n}");
    let regime = ring.iter().find(|p| p["name"] == "regime").unwrap();
    assert_eq!(
        regime["schema"]["enum"],
        json!(["length", "curvature", "kink"]),
        "{regime}"
    );
    app.stop().await;
}
