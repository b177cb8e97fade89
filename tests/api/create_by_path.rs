//! `PUT /v1/sessions/{id}`: creating a session named by the path, so that a proxy hashing the
//! path (deploy/nginx, deploy/k8s) sends the creation to the replica that will own the session.
//! It must answer exactly as `POST /v1/sessions` does for the same id and body.

use reqwest::Method;
use serde_json::{json, Value};

use crate::helpers::*;

async fn call(app: &TestApp, method: Method, path: &str, body: Option<&Value>) -> (u16, Value) {
    let mut request = app.client.request(method, app.url(path));
    if let Some(body) = body {
        request = request.json(body);
    }
    let response = request.send().await.expect("request sent");
    let status = response.status().as_u16();
    (status, response.json().await.expect("JSON body"))
}

#[tokio::test]
async fn a_session_created_by_put_answers_as_one_created_by_post() {
    let app = spawn_app().await;
    let config = json!({"w1": 100, "w2": 200, "h": 50, "eta0": 0.14});
    let labels = json!({"env": "ring"});

    let response = app
        .client
        .put(app.url("/v1/sessions/by-put"))
        .json(&json!({"config": config, "labels": labels}))
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 201);
    assert_eq!(
        response.headers()["location"].to_str().unwrap(),
        "/v1/sessions/by-put"
    );
    let put: Value = response.json().await.expect("JSON body");
    let post = app
        .create(json!({"id": "by-post", "config": config, "labels": labels}))
        .await;

    assert_eq!(put["id"], "by-put");
    for key in ["config", "labels", "schedule", "derived_bounds"] {
        assert_eq!(put[key], post[key], "`{key}` differs between PUT and POST");
    }
    assert!(
        !put["derived_bounds"].as_array().expect("bounds").is_empty(),
        "eta0 alone derives eta_min/eta_max, and PUT lists them like POST"
    );
    let (status, detail) = call(&app, Method::GET, "/v1/sessions/by-put", None).await;
    assert_eq!(status, 200, "{detail}");
    assert_eq!(detail["config"], put["config"]);
    assert_eq!(detail["labels"], labels);
}

#[tokio::test]
async fn putting_an_existing_id_is_the_same_conflict_post_gives_and_changes_nothing() {
    let app = spawn_app().await;
    let (status, first) = call(
        &app,
        Method::PUT,
        "/v1/sessions/run-1",
        Some(&json!({"config": {"w1": 100, "w2": 200, "h": 50}})),
    )
    .await;
    assert_eq!(status, 201, "{first}");

    let (put_status, put_conflict) = call(
        &app,
        Method::PUT,
        "/v1/sessions/run-1",
        Some(&json!({"config": {"w1": 300, "w2": 600, "h": 100}})),
    )
    .await;
    let (post_status, post_conflict) = app.post_json("/v1/sessions", &json!({"id": "run-1"})).await;
    assert_eq!(put_status, 409, "{put_conflict}");
    assert_eq!(post_status, 409, "{post_conflict}");
    assert_eq!(put_conflict, post_conflict, "one conflict answer for both");
    assert_eq!(put_conflict["error"]["code"], "session_exists");

    // A session made by POST conflicts with a PUT of its id just the same.
    app.create(json!({"id": "run-2"})).await;
    let (status, body) = call(&app, Method::PUT, "/v1/sessions/run-2", Some(&json!({}))).await;
    assert_eq!(status, 409, "{body}");

    let (_, detail) = call(&app, Method::GET, "/v1/sessions/run-1", None).await;
    assert_eq!(
        detail["config"]["w1"], 100,
        "the refused PUT did not replace it"
    );
    // Deleted, the id may be created again by PUT.
    let (status, _) = app
        .client
        .delete(app.url("/v1/sessions/run-1"))
        .send()
        .await
        .map(|r| (r.status().as_u16(), ()))
        .expect("sent");
    assert_eq!(status, 204);
    let (status, again) = call(&app, Method::PUT, "/v1/sessions/run-1", Some(&json!({}))).await;
    assert_eq!(status, 201, "{again}");
    assert_eq!(again["config"]["w1"], 5000, "a fresh session with defaults");
}

#[tokio::test]
async fn an_empty_put_body_takes_every_default() {
    let app = spawn_app().await;
    let response = app
        .client
        .put(app.url("/v1/sessions/empty-body"))
        .header("content-type", "application/json")
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 201);
    let body: Value = response.json().await.expect("JSON");
    assert_eq!(body["id"], "empty-body");
    assert_eq!(body["config"]["w1"], 5000);
    assert_eq!(body["labels"], json!({}));
}

#[tokio::test]
async fn a_bad_put_is_refused_naming_the_problem_and_creates_nothing() {
    let app = spawn_app().await;
    let long = "x".repeat(129);
    let cases: Vec<(String, Value, u16, &str, &str)> = vec![
        // (path id, body, status, code, field)
        (
            "has-id".into(),
            json!({"id": "has-id"}),
            400,
            "invalid_config",
            "id",
        ),
        (
            "other-id".into(),
            json!({"id": "something-else", "config": {}}),
            400,
            "invalid_config",
            "id",
        ),
        (
            "bad-config".into(),
            json!({"config": {"w2": 1500, "h": 1000}}),
            400,
            "invalid_config",
            "w2",
        ),
        (
            "bad-type".into(),
            json!({"config": {"w1": "many"}}),
            400,
            "invalid_config",
            "config.w1",
        ),
        (
            "unknown-key".into(),
            json!({"confg": {}}),
            400,
            "invalid_config",
            "confg",
        ),
        ("bad%20id".into(), json!({}), 400, "invalid_config", "id"),
        (long, json!({}), 400, "invalid_config", "id"),
    ];
    for (id, body, status, code, field) in cases {
        let (got, answer) = call(
            &app,
            Method::PUT,
            &format!("/v1/sessions/{id}"),
            Some(&body),
        )
        .await;
        assert_eq!(got, status, "PUT {id} {body} → {answer}");
        assert_eq!(answer["error"]["code"], code, "{answer}");
        let named = answer["error"]["field"]
            .as_str()
            .unwrap_or_else(|| panic!("no field: {answer}"));
        assert!(
            named.contains(field),
            "{body}: field `{named}` should name `{field}`"
        );
        assert!(
            !answer["error"]["message"].as_str().unwrap_or("").is_empty(),
            "{answer}"
        );
    }
    let (_, with_id) = call(
        &app,
        Method::PUT,
        "/v1/sessions/has-id",
        Some(&json!({"id": "has-id"})),
    )
    .await;
    let message = with_id["error"]["message"].as_str().unwrap();
    assert!(
        message.contains("path"),
        "says the id is the path's: {message}"
    );

    // No content type, or another one: 415 as on POST.
    let response = app
        .client
        .put(app.url("/v1/sessions/no-type"))
        .body("{}")
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 415);
    let response = app
        .client
        .put(app.url("/v1/sessions/text"))
        .header("content-type", "text/plain")
        .body("{}")
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 415);
    let (status, body) = app
        .post_raw("/v1/sessions", "application/json", b"{".to_vec())
        .await;
    assert_eq!(
        (status, body["error"]["code"].as_str()),
        (400, Some("malformed_json"))
    );
    let response = app
        .client
        .put(app.url("/v1/sessions/half"))
        .header("content-type", "application/json")
        .body("{\"config\": {")
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 400);
    let body: Value = response.json().await.expect("JSON");
    assert_eq!(body["error"]["code"], "malformed_json", "{body}");

    assert_eq!(
        app.get_json("/v1/sessions").await.1["sessions"],
        json!([]),
        "no refused PUT created a session"
    );
}

#[tokio::test]
async fn put_counts_against_the_session_cap_like_post() {
    let app = spawn_app_with(|c| c.limits.max_sessions = 1).await;
    let (status, _) = call(&app, Method::PUT, "/v1/sessions/one", Some(&json!({}))).await;
    assert_eq!(status, 201);
    let (status, body) = call(&app, Method::PUT, "/v1/sessions/two", Some(&json!({}))).await;
    assert_eq!(status, 429, "{body}");
    assert_eq!(body["error"]["code"], "limit_exceeded");
}
