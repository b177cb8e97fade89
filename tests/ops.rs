//! Operational endpoints over a real socket: health, readiness, metrics, OpenAPI, request ids,
//! unknown routes and graceful shutdown.

mod common;

use common::spawn_app;

#[tokio::test]
async fn health_and_readiness_answer_ok() {
    let app = spawn_app().await;
    let health = app.client.get(app.url("/healthz")).send().await.unwrap();
    assert_eq!(health.status(), 200);
    let body: serde_json::Value = health.json().await.unwrap();
    assert_eq!(body["status"], "ok");
    let ready = app.client.get(app.url("/readyz")).send().await.unwrap();
    assert_eq!(ready.status(), 200);
    app.stop().await;
}

#[tokio::test]
async fn every_response_carries_a_request_id_and_a_given_one_is_kept() {
    let app = spawn_app().await;
    let fresh = app.client.get(app.url("/healthz")).send().await.unwrap();
    let id = fresh.headers()["x-request-id"].to_str().unwrap().to_owned();
    assert_eq!(id.len(), 36, "a UUID: {id}");
    let kept = app
        .client
        .get(app.url("/healthz"))
        .header("x-request-id", "trainer-42")
        .send()
        .await
        .unwrap();
    assert_eq!(kept.headers()["x-request-id"], "trainer-42");
    app.stop().await;
}

#[tokio::test]
async fn metrics_are_prometheus_text_with_route_templates() {
    let app = spawn_app().await;
    app.client.get(app.url("/healthz")).send().await.unwrap();
    let response = app.client.get(app.url("/metrics")).send().await.unwrap();
    assert_eq!(response.status(), 200);
    assert!(response.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/plain"));
    let text = response.text().await.unwrap();
    for family in [
        "htsched_sessions",
        "htsched_http_requests_total",
        "htsched_http_request_duration_seconds",
        "htsched_certificate_queue_depth",
    ] {
        assert!(text.contains(family), "missing {family} in\n{text}");
    }
    assert!(
        text.contains(
            r#"htsched_http_requests_total{method="GET",route="/healthz",status="200"} 1"#
        ),
        "{text}"
    );
    app.stop().await;
}

#[tokio::test]
async fn an_unknown_route_gets_our_error_body() {
    let app = spawn_app().await;
    let response = app.client.get(app.url("/v1/nope")).send().await.unwrap();
    assert_eq!(response.status(), 404);
    let body: serde_json::Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "not_found");
    assert!(body["error"]["message"]
        .as_str()
        .unwrap()
        .contains("/v1/nope"));
    app.stop().await;
}

#[tokio::test]
async fn the_openapi_document_lists_the_operational_routes() {
    let app = spawn_app().await;
    let doc: serde_json::Value = app
        .client
        .get(app.url("/v1/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    for path in ["/healthz", "/readyz", "/metrics"] {
        assert!(doc["paths"].get(path).is_some(), "{path} missing");
    }
    app.stop().await;
}

#[tokio::test]
async fn a_stopped_server_refuses_new_connections() {
    let app = spawn_app().await;
    let addr = app.addr;
    app.stop().await;
    assert!(tokio::net::TcpStream::connect(addr).await.is_err());
}

#[tokio::test]
async fn graceful_shutdown_ends_open_event_streams_and_long_polls() {
    let app = spawn_app().await;
    let created = app
        .client
        .post(app.url("/v1/sessions"))
        .json(&serde_json::json!({"id": "s"}))
        .send()
        .await
        .unwrap();
    assert_eq!(created.status(), 201);
    let events = app
        .client
        .get(app.url("/v1/sessions/s/schedule/stream"))
        .send()
        .await
        .unwrap();
    assert_eq!(events.status(), 200);
    let poll = tokio::spawn(
        app.client
            .get(app.url("/v1/sessions/s/schedule?after_version=0&wait_ms=60000"))
            .send(),
    );
    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    tokio::time::timeout(std::time::Duration::from_secs(10), app.stop())
        .await
        .expect("shutdown does not wait on open streams");
    let polled = poll.await.unwrap().expect("the long-poll is answered");
    assert_eq!(polled.status(), 200);
    drop(events);
}
