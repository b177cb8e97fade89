//! Certificate jobs over real HTTP against the real server and engine (SPEC §2.5): the job
//! life cycle, the pool's 429, bad inputs, `?wait=true`, the ring example, and the CLI binary.

mod common;

use std::time::{Duration, Instant};

use htsched::certify::{Certificate, PathInput};
use reqwest::StatusCode;
use serde_json::{json, Value};

/// Two states, two actions, γ = 0.9; the rewards of the two actions swap between τ = 0 and
/// τ = 1, so the optimal action switches somewhere inside (a kink).
fn small_path() -> Value {
    json!({
        "gamma": 0.9,
        "n_states": 2,
        "n_actions": 2,
        "path": {
            "kind": "knots",
            "interpolation": "linear",
            "knots": [
                {
                    "tau": 0.0,
                    "rewards": [[1.0, 0.0], [0.0, 1.0]],
                    "transitions": [[[0.9, 0.1], [0.1, 0.9]], [[0.8, 0.2], [0.3, 0.7]]]
                },
                {
                    "tau": 1.0,
                    "rewards": [[0.0, 1.0], [1.0, 0.0]],
                    "transitions": [[[0.9, 0.1], [0.1, 0.9]], [[0.8, 0.2], [0.3, 0.7]]]
                }
            ]
        },
        "options": {"grid": 4, "refine": 4, "tube_epsilons": [0.1]}
    })
}

/// A path that keeps one worker busy for a noticeable while (about a second or more).
fn slow_path() -> Value {
    common::dense_path(40, 9, json!({"grid": 16, "refine": 32}))
}

async fn post(app: &common::TestApp, query: &str, body: &Value) -> reqwest::Response {
    app.client
        .post(app.url(&format!("/v1/certificates{query}")))
        .json(body)
        .send()
        .await
        .expect("request is sent")
}

async fn get_json(app: &common::TestApp, path: &str) -> (StatusCode, Value) {
    let response = app.client.get(app.url(path)).send().await.unwrap();
    let status = response.status();
    (status, response.json().await.unwrap_or(Value::Null))
}

/// Poll a job until it is finished; checks every intermediate view on the way.
async fn wait_done(app: &common::TestApp, id: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut last_progress = 0.0;
    loop {
        let (status, job) = get_json(app, &format!("/v1/certificates/{id}")).await;
        assert_eq!(status, StatusCode::OK, "{job}");
        let progress = job["progress"].as_f64().expect("progress is a number");
        assert!((0.0..=1.0).contains(&progress), "{progress}");
        assert!(progress >= last_progress, "progress went back");
        last_progress = progress;
        match job["status"].as_str().unwrap() {
            "done" | "failed" => return job,
            "queued" | "running" => {}
            other => panic!("unexpected status {other}"),
        }
        assert!(Instant::now() < deadline, "job {id} did not finish");
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

async fn metrics(app: &common::TestApp) -> String {
    app.client
        .get(app.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap()
}

#[tokio::test]
async fn a_certificate_job_runs_to_done_serves_its_report_and_is_gone_after_delete() {
    let app = common::spawn_app().await;
    let response = post(&app, "", &small_path()).await;
    assert_eq!(response.status(), StatusCode::ACCEPTED);
    let location = response.headers()["location"].to_str().unwrap().to_owned();
    let accepted: Value = response.json().await.unwrap();
    let id = accepted["id"].as_str().unwrap().to_owned();
    assert_eq!(location, format!("/v1/certificates/{id}"));
    assert!(matches!(
        accepted["status"].as_str(),
        Some("queued" | "running" | "done")
    ));

    let job = wait_done(&app, &id).await;
    assert_eq!(job["status"], "done", "{job}");
    assert_eq!(job["progress"], 1.0);
    let submitted = job["submitted_ms"].as_u64().unwrap();
    let started = job["started_ms"].as_u64().unwrap();
    let finished = job["finished_ms"].as_u64().unwrap();
    assert!(submitted <= started && started <= finished);
    assert!(job.get("error").is_none());
    let certificate: Certificate = serde_json::from_value(job["result"].clone()).unwrap();
    assert_eq!(certificate.meta.n_states, 2);
    assert!(certificate.summary.true_drift > 0.0);

    let report = app
        .client
        .get(app.url(&format!("{location}/report")))
        .send()
        .await
        .unwrap();
    assert_eq!(report.status(), StatusCode::OK);
    assert!(report.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/html"));
    let html = report.text().await.unwrap();
    assert!(html.contains("<svg"));
    assert!(!html.contains("<script"));

    let text = metrics(&app).await;
    assert!(
        text.contains(r#"htsched_certificates_total{status="done"} 1"#),
        "{text}"
    );
    assert!(text.contains("htsched_certificate_queue_depth 0"));
    assert!(text.contains("htsched_certificate_duration_seconds_count 1"));

    let deleted = app.client.delete(app.url(&location)).send().await.unwrap();
    assert_eq!(deleted.status(), StatusCode::NO_CONTENT);
    let (status, body) = get_json(&app, &location).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(body["error"]["code"], "certificate_not_found");
    let (status, _) = get_json(&app, &format!("{location}/report")).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    let again = app.client.delete(app.url(&location)).send().await.unwrap();
    assert_eq!(again.status(), StatusCode::NOT_FOUND);
    app.stop().await;
}

#[tokio::test]
async fn a_full_pool_refuses_with_429_and_accepts_again_once_it_drains() {
    let app = common::spawn_app_with(|config| {
        config.certify.workers = 1;
        config.certify.queue_capacity = 1;
    })
    .await;
    let slow = slow_path();
    let first = post(&app, "", &slow).await;
    assert_eq!(first.status(), StatusCode::ACCEPTED);
    let first: Value = first.json().await.unwrap();
    let id = first["id"].as_str().unwrap().to_owned();

    // While the slow job is in flight: no report yet, and no room for another job.
    let (status, body) = get_json(&app, &format!("/v1/certificates/{id}/report")).await;
    assert_eq!(status, StatusCode::CONFLICT, "{body}");
    assert_eq!(body["error"]["code"], "certificate_not_done");
    let refused = post(&app, "", &small_path()).await;
    assert_eq!(refused.status(), StatusCode::TOO_MANY_REQUESTS);
    let refused: Value = refused.json().await.unwrap();
    assert_eq!(refused["error"]["code"], "queue_full");
    assert!(refused["error"]["message"]
        .as_str()
        .unwrap()
        .contains("1 of 1 jobs are queued or running"));

    let done = wait_done(&app, &id).await;
    assert_eq!(done["status"], "done", "{done}");
    let again = post(&app, "", &small_path()).await;
    assert_eq!(again.status(), StatusCode::ACCEPTED);
    let text = metrics(&app).await;
    assert!(text.contains(r#"htsched_certificates_total{status="refused"} 1"#));
    app.stop().await;
}

#[tokio::test]
async fn wait_true_on_a_small_path_answers_200_with_the_certificate() {
    let app = common::spawn_app().await;
    let response = post(&app, "?wait=true", &small_path()).await;
    assert_eq!(response.status(), StatusCode::OK);
    let certificate: Certificate = response.json().await.unwrap();
    assert_eq!(certificate.meta.n_actions, 2);
    assert_eq!(certificate.meta.input_sha256.len(), 64);
    assert!(!certificate.points.is_empty());
    app.stop().await;
}

#[tokio::test]
async fn wait_true_on_a_large_path_answers_202_without_waiting() {
    // The slow job occupies the only worker, so the large one stays queued and never runs.
    let app = common::spawn_app_with(|config| {
        config.certify.workers = 1;
        config.certify.queue_capacity = 2;
    })
    .await;
    let slow: Value = post(&app, "", &slow_path()).await.json().await.unwrap();
    // Estimated cost with P = 40·8·1024 points: P·20²·3 + 80000·P + 730·41·20²·3 ≈ 2.7e10 > 2e10.
    let large = common::dense_path(20, 41, json!({"grid": 8, "refine": 1024}));
    let response = post(&app, "?wait=true", &large).await;
    assert_eq!(response.status(), StatusCode::ACCEPTED);
    assert!(response.headers().contains_key("location"));
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["status"], "queued");
    assert!(
        body["note"].as_str().unwrap().contains("estimated cost"),
        "{body}"
    );
    for id in [&body["id"], &slow["id"]] {
        let deleted = app
            .client
            .delete(app.url(&format!("/v1/certificates/{}", id.as_str().unwrap())))
            .send()
            .await
            .unwrap();
        assert_eq!(deleted.status(), StatusCode::NO_CONTENT);
        let (status, _) =
            get_json(&app, &format!("/v1/certificates/{}", id.as_str().unwrap())).await;
        assert_eq!(status, StatusCode::NOT_FOUND);
    }
    app.stop().await;
}

/// Send a raw body and return (status, error object).
async fn refused_with(app: &common::TestApp, body: String) -> (StatusCode, Value) {
    let response = app
        .client
        .post(app.url("/v1/certificates"))
        .header("content-type", "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    let status = response.status();
    let body: Value = response.json().await.unwrap();
    (status, body["error"].clone())
}

#[tokio::test]
async fn bad_paths_are_refused_with_a_message_that_names_the_culprit() {
    let app = common::spawn_app().await;
    type Mutation = fn(&mut Value);
    // (what, mutation, the field named, words the message must contain)
    let cases: [(&str, Mutation, &str, &[&str]); 8] = [
        (
            "a row that does not sum to 1",
            |p| p["path"]["knots"][1]["transitions"][1][0] = json!([0.5, 0.4]),
            "path.knots[1].transitions[1][0]",
            &["knot 1 (τ=1), state 1, action 0", "sum to 0.9"],
        ),
        (
            "a negative probability",
            |p| p["path"]["knots"][0]["transitions"][0][1] = json!([1.2, -0.2]),
            "path.knots[0].transitions[0][1]",
            &["knot 0 (τ=0), state 0, action 1", "negative"],
        ),
        (
            "rewards of the wrong shape",
            |p| p["path"]["knots"][0]["rewards"] = json!([[1.0, 0.0]]),
            "path.knots[0].rewards",
            &["S×A = 2×2", "got 1 rows"],
        ),
        (
            "transitions of the wrong shape",
            |p| p["path"]["knots"][1]["transitions"][0] = json!([[1.0, 0.0, 0.0], [0.0, 1.0]]),
            "path.knots[1].transitions[0][0]",
            &["state 0, action 0", "S = 2 entries, got 3"],
        ),
        (
            "γ = 1",
            |p| p["gamma"] = json!(1.0),
            "gamma",
            &["(0,1)", "got 1"],
        ),
        (
            "γ = 0",
            |p| p["gamma"] = json!(0.0),
            "gamma",
            &["(0,1)", "got 0"],
        ),
        (
            "τ not increasing",
            |p| p["path"]["knots"][1]["tau"] = json!(0.0),
            "path.knots[1].tau",
            &["strictly increasing"],
        ),
        (
            "an asymmetric metric",
            |p| p["metric"] = json!({"matrix": [[0.0, 1.0], [2.0, 0.0]]}),
            "metric.matrix[1][0]",
            &["symmetric"],
        ),
    ];
    for (what, mutate, field, mentions) in cases {
        let mut path = small_path();
        mutate(&mut path);
        let (status, error) = refused_with(&app, path.to_string()).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{what}: {error}");
        assert_eq!(error["code"], "invalid_input", "{what}");
        assert_eq!(error["field"], field, "{what}: {error}");
        let message = error["message"].as_str().unwrap_or_default();
        for words in mentions {
            assert!(
                message.contains(words),
                "{what}: `{message}` lacks `{words}`"
            );
        }
    }
    // A wrong JSON type is named by its path too.
    let mut path = small_path();
    path["path"]["knots"][0]["rewards"][1][0] = json!("high");
    let (status, error) = refused_with(&app, path.to_string()).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{error}");
    assert_eq!(error["code"], "invalid_json");
    assert_eq!(error["field"], "path.knots[0].rewards[1][0]", "{error}");
    // Inside the kernels, and in `path` itself, types are named at the element that is wrong.
    let cases: [(&str, Mutation, &str, &str); 4] = [
        (
            "a probability given as a string",
            |p| p["path"]["knots"][0]["transitions"][1][0][1] = json!("half"),
            "path.knots[0].transitions[1][0][1]",
            "a probability or an [s', p] pair",
        ),
        (
            "a sparse row among dense ones",
            |p| p["path"]["knots"][1]["transitions"][1][0] = json!([[0, 1.0]]),
            "path.knots[1].transitions[1][0]",
            "entry 0 is an [s', p] pair where this knot's transitions hold probabilities",
        ),
        (
            "a sparse entry with three numbers",
            |p| p["path"]["knots"][1]["transitions"] = json!([[[[0, 0.5, 1]]]]),
            "path.knots[1].transitions[0][0][0]",
            "[s', p] pair",
        ),
        (
            "samples with an interpolation",
            |p| {
                p["path"]["kind"] = json!("samples");
                p["path"]["interpolation"] = json!("smoothstep");
            },
            "path",
            "samples are always read as linear",
        ),
    ];
    for (what, mutate, field, words) in cases {
        let mut path = small_path();
        mutate(&mut path);
        let (status, error) = refused_with(&app, path.to_string()).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{what}: {error}");
        assert_eq!(error["code"], "invalid_json", "{what}: {error}");
        assert_eq!(error["field"], field, "{what}: {error}");
        let message = error["message"].as_str().unwrap_or_default();
        assert!(
            message.contains(words),
            "{what}: `{message}` lacks `{words}`"
        );
    }

    // A token JSON does not allow is a syntax error, a number beyond f64 the 422 `invalid_input`
    // it is on every route; both at a named field.
    let text = small_path().to_string();
    for (what, body, status, code) in [
        (
            "a NaN token",
            text.replacen("0.9,", "NaN,", 1),
            StatusCode::BAD_REQUEST,
            "malformed_json",
        ),
        (
            "1e400",
            text.replacen("0.9,", "1e400,", 1),
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_input",
        ),
    ] {
        let (got, error) = refused_with(&app, body).await;
        assert_eq!(got, status, "{what}: {error}");
        assert_eq!(error["code"], code, "{what}");
        assert_eq!(error["field"], "gamma", "{what}: {error}");
    }
    let (status, error) = refused_with(&app, "{\"gamma\": 0.9".into()).await;
    assert_eq!(status, StatusCode::BAD_REQUEST, "{error}");
    let form = app
        .client
        .post(app.url("/v1/certificates"))
        .header("content-type", "application/x-www-form-urlencoded")
        .body(small_path().to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(form.status(), StatusCode::UNSUPPORTED_MEDIA_TYPE);
    // Nothing refused was queued.
    let text = metrics(&app).await;
    assert!(text.contains("htsched_certificate_queue_depth 0"), "{text}");
    app.stop().await;
}

#[tokio::test]
async fn an_oversized_body_is_refused_with_413() {
    let app = common::spawn_app_with(|config| config.limits.max_body_bytes = 4096).await;
    let mut path = small_path();
    path["padding"] = json!("x".repeat(8192));
    let (status, error) = refused_with(&app, path.to_string()).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE, "{error}");
    assert_eq!(error["code"], "body_too_large");
    app.stop().await;
}

#[tokio::test]
async fn the_ring_example_serves_a_valid_path_for_each_regime() {
    let app = common::spawn_app().await;
    for regime in ["length", "curvature", "kink"] {
        let response = app
            .client
            .get(app.url(&format!("/v1/examples/ring?regime={regime}&n=8&k=6")))
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), StatusCode::OK, "{regime}");
        let path: PathInput = response.json().await.unwrap();
        assert_eq!(path.n_states, 8, "{regime}");
        assert_eq!(path.n_actions, 3, "{regime}");
        let knots = match &path.path {
            htsched::certify::PathSpec::Knots { knots, .. }
            | htsched::certify::PathSpec::Samples { knots } => knots.len(),
        };
        assert_eq!(knots, 6, "{regime}");
        htsched::certify::validate(&path).expect("the example validates");
        // And the server accepts it back.
        let posted = post(&app, "", &serde_json::to_value(&path).unwrap()).await;
        assert_eq!(posted.status(), StatusCode::ACCEPTED, "{regime}");
    }
    for (query, field) in [
        ("regime=spiral", "regime"),
        ("n=1", "n"),
        ("n=abc", "n"),
        ("k=0", "k"),
        ("n=400&k=201", "k"),
        ("k=202", "k"),
    ] {
        let (status, body) = get_json(&app, &format!("/v1/examples/ring?{query}")).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{query}: {body}");
        assert_eq!(body["error"]["field"], field, "{query}: {body}");
        assert_eq!(body["error"]["code"], "bad_query", "{query}: {body}");
    }
    app.stop().await;
}

#[tokio::test]
async fn the_openapi_document_lists_the_certificate_routes() {
    let app = common::spawn_app().await;
    let (status, doc) = get_json(&app, "/v1/openapi.json").await;
    assert_eq!(status, StatusCode::OK);
    let paths = doc["paths"].as_object().unwrap();
    for path in [
        "/v1/certificates",
        "/v1/certificates/{id}",
        "/v1/certificates/{id}/report",
        "/v1/examples/ring",
    ] {
        assert!(paths.contains_key(path), "{path} missing");
    }
    assert!(doc["paths"]["/v1/certificates/{id}"]["delete"].is_object());
    app.stop().await;
}

fn htsched() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_htsched"))
}

#[test]
fn the_cli_certifies_the_ring_example_into_json_and_html_files() {
    let dir = tempfile::tempdir().unwrap();
    let example = htsched()
        .args([
            "example", "ring", "--regime", "kink", "--n", "6", "--k", "5",
        ])
        .output()
        .unwrap();
    assert!(
        example.status.success(),
        "{}",
        String::from_utf8_lossy(&example.stderr)
    );
    let path: PathInput = serde_json::from_slice(&example.stdout).expect("the example is JSON");
    assert_eq!(path.n_states, 6);
    let path_file = dir.path().join("ring.json");
    std::fs::write(&path_file, &example.stdout).unwrap();
    let out = dir.path().join("c.json");
    let report = dir.path().join("r.html");
    let certify = htsched()
        .arg("certify")
        .arg(&path_file)
        .arg("--out")
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(
        certify.status.success(),
        "{}",
        String::from_utf8_lossy(&certify.stderr)
    );
    assert!(
        certify.stdout.is_empty(),
        "with --out nothing goes to stdout"
    );
    let certificate: Certificate =
        serde_json::from_slice(&std::fs::read(&out).unwrap()).expect("the certificate is JSON");
    assert_eq!(certificate.meta.n_states, 6);
    let html = std::fs::read_to_string(&report).unwrap();
    assert!(html.contains("<svg"));
    // Without --out the certificate goes to standard output.
    let to_stdout = htsched().arg("certify").arg(&path_file).output().unwrap();
    assert!(to_stdout.status.success());
    let again: Certificate = serde_json::from_slice(&to_stdout.stdout).unwrap();
    assert_eq!(again.meta.input_sha256, certificate.meta.input_sha256);
}

#[test]
fn the_cli_refuses_a_bad_path_with_a_clear_message_and_a_failing_exit() {
    let dir = tempfile::tempdir().unwrap();
    let mut path = small_path();
    path["gamma"] = json!(1.5);
    let file = dir.path().join("bad.json");
    std::fs::write(&file, path.to_string()).unwrap();
    let output = htsched().arg("certify").arg(&file).output().unwrap();
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("gamma"), "{stderr}");
    assert!(output.stdout.is_empty());
    let missing = htsched()
        .args(["certify", "/nonexistent/path.json"])
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("cannot read"));
}
