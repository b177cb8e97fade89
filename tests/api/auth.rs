//! Authentication and tenancy (issue 9): bearer tokens bound to tenants, sessions and
//! certificates in their tenant's namespace, 401 in the error body, open health routes, and
//! `/metrics` open or token-protected.

use reqwest::Method;
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use crate::helpers::{batch_json, cycle_stream, spawn_app_with, TestApp};
use htsched::config::{Config, MetricsAccess, TenantConfig};

const TOKEN_A: &str = "token-of-team-a-0123456789";
const TOKEN_B: &str = "token-of-team-b-9876543210";
const TOKEN_SCRAPER: &str = "token-of-the-prometheus-scraper";

fn sha256_hex(token: &str) -> String {
    Sha256::digest(token.as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn with_tenants(config: &mut Config, metrics: MetricsAccess) {
    config.auth.enabled = true;
    config.auth.metrics = metrics;
    config.auth.tenants = [
        ("team-a", TOKEN_A, false),
        ("team-b", TOKEN_B, false),
        ("prometheus", TOKEN_SCRAPER, true),
    ]
    .into_iter()
    .map(|(name, token, scrape_all)| TenantConfig {
        name: name.into(),
        token_sha256: sha256_hex(token),
        scrape_all,
    })
    .collect();
}

async fn spawn_with_auth(metrics: MetricsAccess) -> TestApp {
    spawn_app_with(|config| with_tenants(config, metrics)).await
}

/// One request with an optional bearer token and JSON body: status, headers' `WWW-Authenticate`,
/// and the body (JSON when it parses, else the text as a JSON string).
async fn call(
    app: &TestApp,
    method: Method,
    path: &str,
    token: Option<&str>,
    body: Option<&Value>,
) -> (u16, Option<String>, Value) {
    let mut request = app.client.request(method, app.url(path));
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    if let Some(body) = body {
        request = request.json(body);
    }
    let response = request.send().await.expect("request sent");
    let status = response.status().as_u16();
    let challenge = response
        .headers()
        .get("www-authenticate")
        .map(|v| v.to_str().unwrap().to_owned());
    let text = response.text().await.expect("body");
    let body = serde_json::from_str(&text).unwrap_or(Value::String(text));
    (status, challenge, body)
}

fn small_path() -> Value {
    json!({
        "gamma": 0.9, "n_states": 2, "n_actions": 2,
        "path": {"kind": "knots", "knots": [
            {"tau": 0.0, "rewards": [[1.0, 0.0], [0.0, 1.0]],
             "transitions": [[[0.9, 0.1], [0.1, 0.9]], [[0.8, 0.2], [0.3, 0.7]]]},
            {"tau": 1.0, "rewards": [[0.0, 1.0], [1.0, 0.0]],
             "transitions": [[[0.9, 0.1], [0.1, 0.9]], [[0.8, 0.2], [0.3, 0.7]]]}
        ]},
        "options": {"grid": 2, "refine": 2, "tube_epsilons": [0.1]}
    })
}

#[tokio::test]
async fn a_tenant_cannot_list_read_post_to_or_delete_another_tenants_sessions() {
    let app = spawn_with_auth(MetricsAccess::Open).await;
    let a = Some(TOKEN_A);
    let b = Some(TOKEN_B);
    let (status, _, body) = call(
        &app,
        Method::POST,
        "/v1/sessions",
        a,
        Some(&json!({"id": "run-1", "labels": {"owner": "a"}, "config": {"w1": 20, "w2": 40, "h": 10}})),
    )
    .await;
    assert_eq!(status, 201, "{body}");
    let batch = batch_json(&cycle_stream(5, 30, |t| t as f64));
    let (status, _, body) = call(
        &app,
        Method::POST,
        "/v1/sessions/run-1/transitions",
        a,
        Some(&batch),
    )
    .await;
    assert_eq!(status, 200, "{body}");

    // b's list is empty, and every route of a's session is a 404 for b
    let (status, _, list) = call(&app, Method::GET, "/v1/sessions", b, None).await;
    assert_eq!((status, list), (200, json!({"sessions": []})));
    let (_, _, never) = call(&app, Method::GET, "/v1/sessions/never-made", b, None).await;
    let snapshot = json!({"q": [[1.0, 0.0]]});
    for (method, path, body) in [
        (Method::GET, "/v1/sessions/run-1", None),
        (Method::GET, "/v1/sessions/run-1/schedule", None),
        (
            Method::GET,
            "/v1/sessions/run-1/schedule?after_version=0&wait_ms=10",
            None,
        ),
        (Method::GET, "/v1/sessions/run-1/schedule/stream", None),
        (Method::GET, "/v1/sessions/run-1/history", None),
        (Method::GET, "/v1/sessions/run-1/history?format=csv", None),
        (Method::POST, "/v1/sessions/run-1/transitions", Some(&batch)),
        (
            Method::POST,
            "/v1/sessions/run-1/q-snapshots",
            Some(&snapshot),
        ),
        (Method::DELETE, "/v1/sessions/run-1", None),
    ] {
        let (status, _, body) = call(&app, method.clone(), path, b, body).await;
        assert_eq!(status, 404, "{method} {path}: {body}");
        // no existence oracle: the same answer as for an id that never existed
        assert_eq!(body["error"]["code"], never["error"]["code"], "{path}");
        assert_eq!(
            body["error"]["message"].as_str().unwrap(),
            never["error"]["message"]
                .as_str()
                .unwrap()
                .replace("never-made", "run-1"),
            "{path}"
        );
    }
    // a's session is untouched: same step, its labels, still listed
    let (status, _, detail) = call(&app, Method::GET, "/v1/sessions/run-1", a, None).await;
    assert_eq!(status, 200, "{detail}");
    assert_eq!(detail["transitions_total"], 30);
    assert_eq!(detail["labels"]["owner"], "a");
    // b may use the same id for a session of its own, which a cannot see
    let (status, _, body) = call(
        &app,
        Method::POST,
        "/v1/sessions",
        b,
        Some(&json!({"id": "run-1", "labels": {"owner": "b"}})),
    )
    .await;
    assert_eq!(status, 201, "{body}");
    let (_, _, detail) = call(&app, Method::GET, "/v1/sessions/run-1", a, None).await;
    assert_eq!(
        (
            detail["transitions_total"].clone(),
            detail["labels"]["owner"].clone()
        ),
        (json!(30), json!("a"))
    );
    let (_, _, detail) = call(&app, Method::GET, "/v1/sessions/run-1", b, None).await;
    assert_eq!(
        (
            detail["transitions_total"].clone(),
            detail["labels"]["owner"].clone()
        ),
        (json!(0), json!("b"))
    );
    // deleting b's leaves a's
    let (status, _, _) = call(&app, Method::DELETE, "/v1/sessions/run-1", b, None).await;
    assert_eq!(status, 204);
    let (status, _, _) = call(&app, Method::GET, "/v1/sessions/run-1", a, None).await;
    assert_eq!(status, 200);
}

#[tokio::test]
async fn a_tenant_cannot_read_or_delete_another_tenants_certificates() {
    let app = spawn_with_auth(MetricsAccess::Open).await;
    let (a, b) = (Some(TOKEN_A), Some(TOKEN_B));
    let (status, _, body) = call(
        &app,
        Method::POST,
        "/v1/certificates",
        a,
        Some(&small_path()),
    )
    .await;
    assert_eq!(status, 202, "{body}");
    let id = body["id"].as_str().unwrap().to_owned();
    // wait until a's job is done
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        let (status, _, job) = call(
            &app,
            Method::GET,
            &format!("/v1/certificates/{id}"),
            a,
            None,
        )
        .await;
        assert_eq!(status, 200, "{job}");
        if job["status"] == "done" {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "{job}");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
    let (_, _, never) = call(&app, Method::GET, "/v1/certificates/never-made", b, None).await;
    for (method, path) in [
        (Method::GET, format!("/v1/certificates/{id}")),
        (Method::GET, format!("/v1/certificates/{id}/report")),
        (Method::DELETE, format!("/v1/certificates/{id}")),
    ] {
        let (status, _, body) = call(&app, method.clone(), &path, b, None).await;
        assert_eq!(status, 404, "{method} {path}: {body}");
        assert_eq!(body["error"]["code"], never["error"]["code"]);
        assert_eq!(body["error"]["code"], "certificate_not_found");
    }
    let (status, _, job) = call(
        &app,
        Method::GET,
        &format!("/v1/certificates/{id}"),
        a,
        None,
    )
    .await;
    assert_eq!((status, job["status"].clone()), (200, json!("done")));
    let (status, _, _) = call(
        &app,
        Method::GET,
        &format!("/v1/certificates/{id}/report"),
        a,
        None,
    )
    .await;
    assert_eq!(status, 200);
    // b's own jobs work as usual
    let (status, _, body) = call(
        &app,
        Method::POST,
        "/v1/certificates?wait=true",
        b,
        Some(&small_path()),
    )
    .await;
    assert_eq!(status, 200, "{body}");
    let (status, _, _) = call(
        &app,
        Method::DELETE,
        &format!("/v1/certificates/{id}"),
        a,
        None,
    )
    .await;
    assert_eq!(status, 204);
}

#[tokio::test]
async fn a_missing_or_wrong_token_answers_401_in_the_error_body() {
    let app = spawn_with_auth(MetricsAccess::Open).await;
    let ring = "/v1/examples/ring?n=3&k=2";
    let routes = [
        (Method::GET, "/v1/sessions"),
        (Method::POST, "/v1/sessions"),
        (Method::GET, "/v1/sessions/run-1"),
        (Method::DELETE, "/v1/sessions/run-1"),
        (Method::POST, "/v1/sessions/run-1/transitions"),
        (Method::GET, "/v1/sessions/run-1/schedule/stream"),
        (Method::POST, "/v1/certificates"),
        (Method::GET, "/v1/certificates/some-id"),
        (Method::GET, ring),
        // unknown routes too: no oracle of which routes exist
        (Method::GET, "/v1/nope"),
    ];
    for token in [None, Some("not-a-token"), Some("")] {
        for (method, path) in &routes {
            let (status, challenge, body) =
                call(&app, method.clone(), path, token, Some(&json!({}))).await;
            assert_eq!(status, 401, "{method} {path} with {token:?}: {body}");
            assert!(
                challenge
                    .as_deref()
                    .is_some_and(|c| c.starts_with("Bearer")),
                "{method} {path}: {challenge:?}"
            );
            assert_eq!(body["error"]["code"], "unauthorized", "{body}");
            assert!(body["error"]["message"]
                .as_str()
                .is_some_and(|m| !m.is_empty()));
            assert_eq!(body.as_object().unwrap().len(), 1, "only the error: {body}");
        }
    }
    // another scheme is a 401 as well
    let response = app
        .client
        .get(app.url("/v1/sessions"))
        .header("authorization", format!("Basic {TOKEN_A}"))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 401);
    // nothing was created by the refused POSTs
    let (status, _, list) = call(&app, Method::GET, "/v1/sessions", Some(TOKEN_A), None).await;
    assert_eq!((status, list), (200, json!({"sessions": []})));
    // health, readiness, the API document and (by default) the metrics need no token
    for path in ["/healthz", "/readyz", "/v1/openapi.json", "/metrics"] {
        let (status, _, body) = call(&app, Method::GET, path, None, None).await;
        assert_eq!(status, 200, "{path}: {body}");
    }
    // and a valid token reaches the routes
    let (status, _, _) = call(&app, Method::GET, ring, Some(TOKEN_B), None).await;
    assert_eq!(status, 200);
}

#[tokio::test]
async fn token_protected_metrics_show_a_tenant_only_its_own_sessions() {
    let app = spawn_with_auth(MetricsAccess::Token).await;
    for (token, id) in [(TOKEN_A, "a-1"), (TOKEN_B, "b-1")] {
        let (status, _, body) = call(
            &app,
            Method::POST,
            "/v1/sessions",
            Some(token),
            Some(&json!({"id": id})),
        )
        .await;
        assert_eq!(status, 201, "{body}");
    }
    let (status, challenge, body) = call(&app, Method::GET, "/metrics", None, None).await;
    assert_eq!(status, 401, "{body}");
    assert!(challenge.is_some());
    let scrape = |token| {
        let app = &app;
        async move {
            let (status, _, body) = call(app, Method::GET, "/metrics", Some(token), None).await;
            assert_eq!(status, 200);
            body.as_str().unwrap().to_owned()
        }
    };
    let text = scrape(TOKEN_A).await;
    assert!(text.contains(r#"session="team-a/a-1""#), "{text}");
    assert!(!text.contains("team-b"), "a sees none of b's series");
    assert!(
        text.contains("htsched_http_requests_total"),
        "service-wide series stay"
    );
    let text = scrape(TOKEN_B).await;
    assert!(text.contains(r#"session="team-b/b-1""#) && !text.contains("team-a"));
    let text = scrape(TOKEN_SCRAPER).await;
    assert!(text.contains(r#"session="team-a/a-1""#) && text.contains(r#"session="team-b/b-1""#));
    // health stays open
    let (status, _, _) = call(&app, Method::GET, "/healthz", None, None).await;
    assert_eq!(status, 200);
}

#[tokio::test]
async fn without_auth_tokens_are_ignored_and_series_keep_their_plain_session_label() {
    let app = spawn_app_with(|_| {}).await;
    let (status, _, _) = call(
        &app,
        Method::POST,
        "/v1/sessions",
        Some("anything"),
        Some(&json!({"id": "plain"})),
    )
    .await;
    assert_eq!(status, 201);
    let (status, _, _) = call(&app, Method::GET, "/v1/sessions/plain", None, None).await;
    assert_eq!(status, 200);
    let (_, _, text) = call(&app, Method::GET, "/metrics", None, None).await;
    assert!(text.as_str().unwrap().contains(r#"session="plain""#));
}

#[tokio::test]
async fn the_openapi_document_describes_the_bearer_scheme_and_the_401() {
    let app = spawn_with_auth(MetricsAccess::Open).await;
    let (status, _, doc) = call(&app, Method::GET, "/v1/openapi.json", None, None).await;
    assert_eq!(status, 200);
    assert_eq!(
        doc["components"]["securitySchemes"]["bearer"]["scheme"],
        "bearer"
    );
    for (path, method) in [
        ("/v1/sessions", "get"),
        ("/v1/sessions/{id}/transitions", "post"),
        ("/v1/certificates", "post"),
        ("/v1/certificates/{id}", "delete"),
        ("/metrics", "get"),
    ] {
        let operation = &doc["paths"][path][method];
        assert!(operation["responses"]["401"].is_object(), "{path} {method}");
        assert_eq!(operation["security"], json!([{}, {"bearer": []}]), "{path}");
    }
    for path in ["/healthz", "/readyz"] {
        let operation = &doc["paths"][path]["get"];
        assert!(operation["responses"]["401"].is_null(), "{path}");
        assert!(operation["security"].is_null(), "{path}");
    }
}
