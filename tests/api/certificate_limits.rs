//! Bounded certificate work (issue 9): a job's size is checked at submission against the
//! server's `certify.max_*` limits, and a running job stops within a second of DELETE or of the
//! server's shutdown.

use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::common::dense_path;
use crate::helpers::{spawn_app, spawn_app_with, TestApp};

/// The request of issue 9: two knots of a 2-state, 2-action MDP with `grid = 10000` and
/// `refine = 1024`, both inside the per-option bounds (10,240,001 evaluation points).
const HEAVY: &str = r#"{"gamma":0.9,"n_states":2,"n_actions":2,"path":{"kind":"knots","interpolation":"linear","knots":[{"tau":0,"rewards":[[1,0],[0,1]],"transitions":[[[0.9,0.1],[0.1,0.9]],[[0.8,0.2],[0.3,0.7]]]},{"tau":1,"rewards":[[0,1],[1,0]],"transitions":[[[0.9,0.1],[0.1,0.9]],[[0.8,0.2],[0.3,0.7]]]}]},"options":{"grid":10000,"refine":1024}}"#;

/// A job inside the default limits that keeps the worker busy for many seconds: 2 knots,
/// S = 100, grid 1000 × refine 200 = 200,001 evaluation points (work 6e7).
fn long_path() -> Value {
    dense_path(
        100,
        2,
        json!({"grid": 1000, "refine": 200, "tube_epsilons": [0.1]}),
    )
}

async fn submit(app: &TestApp, body: &Value) -> (u16, Value) {
    app.post_json("/v1/certificates", body).await
}

/// Poll until the job runs and has made progress into the walk (so it is inside the solver).
/// Returns its progress then: far from 1, the job has most of its work left.
async fn wait_running(app: &TestApp, id: &str) -> f64 {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let (status, job) = app.get_json(&format!("/v1/certificates/{id}")).await;
        assert_eq!(status, 200, "{job}");
        assert_ne!(
            job["status"], "done",
            "the job finished before it could be stopped"
        );
        let progress = job["progress"].as_f64().unwrap();
        if job["status"] == "running" && progress > 0.02 {
            assert!(progress < 0.5, "the job is already half done: {job}");
            return progress;
        }
        assert!(Instant::now() < deadline, "the job never started: {job}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// How long until no certificate job is queued or running.
async fn time_until_idle(app_state: &htsched::startup::AppState, since: Instant) -> Duration {
    let deadline = since + Duration::from_secs(300);
    while app_state.certificates.in_flight() > 0 {
        assert!(Instant::now() < deadline, "the worker never became free");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    since.elapsed()
}

#[tokio::test]
async fn the_383_byte_heavy_certificate_of_issue_9_is_refused_with_422_naming_the_option() {
    assert!(HEAVY.len() <= 383, "{} bytes", HEAVY.len());
    let app = spawn_app().await;
    let (status, body) = app
        .post_raw("/v1/certificates", "application/json", HEAVY.into())
        .await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["code"], "over_limit", "{body}");
    assert_eq!(body["error"]["field"], "options.grid", "{body}");
    let message = body["error"]["message"].as_str().unwrap();
    assert!(message.contains("certify.max_solves"), "{message}");
    assert!(message.contains("10240001"), "{message}");
    assert_eq!(app.state.certificates.in_flight(), 0, "nothing was queued");
}

#[tokio::test]
async fn each_certificate_limit_is_configurable_and_named_when_exceeded() {
    let app = spawn_app_with(|config| {
        config.certify.max_solves = 100;
    })
    .await;
    let small = dense_path(3, 2, json!({"grid": 4, "refine": 4}));
    let (status, body) = submit(&app, &small).await;
    assert_eq!(status, 202, "a 17-point job fits 100 solves: {body}");
    let (status, body) = submit(&app, &dense_path(3, 2, json!({"grid": 4, "refine": 64}))).await;
    assert_eq!(status, 422, "{body}");
    assert_eq!(body["error"]["field"], "options.refine", "{body}");

    let app = spawn_app_with(|config| config.certify.max_work = 1000).await;
    let (status, body) = submit(&app, &small).await;
    assert_eq!(status, 202, "17 points × S·A 9 = 153 fits 1000: {body}");
    let (status, body) = submit(&app, &dense_path(3, 2, json!({}))).await;
    assert_eq!(status, 422, "129 points × 9 = 1161 does not: {body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("certify.max_work"),
        "{body}"
    );

    let app = spawn_app_with(|config| config.certify.max_job_bytes = 1 << 20).await;
    let (status, body) = submit(&app, &dense_path(3, 2, json!({"refine": 1024}))).await;
    assert_eq!(status, 422, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("certify.max_job_bytes"),
        "{body}"
    );
}

#[tokio::test]
async fn a_running_certificate_stops_within_a_second_of_delete_and_frees_the_worker() {
    let app = spawn_app().await;
    let (status, body) = submit(&app, &long_path()).await;
    assert_eq!(status, 202, "accepted under the default limits: {body}");
    let id = body["id"].as_str().unwrap().to_owned();
    let progress = wait_running(&app, &id).await;
    let deleted = Instant::now();
    let response = app
        .client
        .delete(app.url(&format!("/v1/certificates/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 204);
    let stopped = time_until_idle(&app.state, deleted).await;
    assert!(
        stopped < Duration::from_secs(1),
        "stopped after {stopped:?}"
    );
    // the worker is free: a small job runs to done at once
    let (status, body) = app
        .post_json(
            "/v1/certificates?wait=true",
            &dense_path(3, 2, json!({"grid": 2, "refine": 2})),
        )
        .await;
    assert_eq!(status, 200, "{body}");
    let (status, _) = app.get_json(&format!("/v1/certificates/{id}")).await;
    assert_eq!(status, 404, "the deleted job is gone");
    println!("stopped {stopped:?} after DELETE at progress {progress}");
}

#[tokio::test]
async fn a_running_certificate_stops_within_a_second_of_shutdown() {
    let app = spawn_app().await;
    let (status, body) = submit(&app, &long_path()).await;
    assert_eq!(status, 202, "{body}");
    let id = body["id"].as_str().unwrap().to_owned();
    // a second one waits in the queue and is dropped
    let (status, _) = submit(&app, &long_path()).await;
    assert_eq!(status, 202);
    wait_running(&app, &id).await;
    let state = app.state.clone();
    let stopping = Instant::now();
    tokio::time::timeout(Duration::from_secs(5), app.stop())
        .await
        .expect("the server stops");
    let stopped = time_until_idle(&state, stopping).await;
    assert!(
        stopped < Duration::from_secs(1),
        "stopped after {stopped:?}"
    );
    println!("stopped {stopped:?} after shutdown");
}

/// How long the job of the cancellation tests runs when nobody stops it (not run by default:
/// `cargo test --test api -- --ignored the_long_job`), so that "stopped within a second" is
/// measured against a job with seconds of work left.
#[tokio::test]
#[ignore]
async fn the_long_job_runs_for_seconds_when_nobody_stops_it() {
    let app = spawn_app().await;
    let (status, body) = submit(&app, &long_path()).await;
    assert_eq!(status, 202, "{body}");
    let started = Instant::now();
    let elapsed = time_until_idle(&app.state, started).await;
    println!("the long job ran {elapsed:?} uncancelled");
    assert!(elapsed > Duration::from_secs(2), "{elapsed:?}");
}
