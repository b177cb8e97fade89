//! Session life cycle, configuration errors, metrics series, history CSV and the OpenAPI document.

use serde_json::{json, Value};

use crate::helpers::*;

#[tokio::test]
async fn a_created_session_answers_its_resolved_config_and_the_base_schedule() {
    let app = spawn_app().await;
    let created = app
        .create(json!({"id": "run-1", "config": {"w1": 100, "w2": 200, "h": 50}, "labels": {"env": "ring"}}))
        .await;
    assert_eq!(created["id"], "run-1");
    assert_eq!(created["labels"], json!({"env": "ring"}));
    let config = &created["config"];
    assert_eq!(config["w1"], 100);
    assert_eq!(
        config["ema_beta"], 0.9,
        "defaults are resolved into the answer"
    );
    let schedule = &created["schedule"];
    assert_eq!(schedule["version"], 0);
    // SPEC §1.4: the base schedule is the formulas at X̃ = 0 with the gap unknown.
    assert_eq!(f(&schedule["eta"]), f(&config["eta0"]));
    assert_eq!(f(&schedule["nu"]), f(&config["nu0"]));
    assert_eq!(f(&schedule["lambda"]), f(&config["lambda0"]));
    let depth = (f(&config["depth0"]) + f(&config["g1"]) + f(&config["g2"])).round();
    assert_eq!(f(&schedule["depth"]), depth);
    assert_eq!(f(&schedule["budget"]), f(&config["budget0"]));
    assert!(schedule["proxies"]["raw"]["gap"].is_null());

    let (status, body) = app.post_json("/v1/sessions", &json!({"id": "run-1"})).await;
    assert_eq!(status, 409, "{body}");
    assert_eq!(body["error"]["code"], "session_exists");

    let (status, list) = app.get_json("/v1/sessions").await;
    assert_eq!(status, 200);
    let sessions = list["sessions"].as_array().expect("sessions");
    assert_eq!(sessions.len(), 1);
    for key in ["id", "step", "regime", "version", "last_activity_ms"] {
        assert!(sessions[0].get(key).is_some(), "list entry lacks {key}");
    }
    let (status, detail) = app.get_json("/v1/sessions/run-1").await;
    assert_eq!(status, 200);
    assert_eq!(detail["config"], created["config"]);
    assert_eq!(detail["schedule"], created["schedule"]);

    let response = app
        .client
        .delete(app.url("/v1/sessions/run-1"))
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 204);
    let (status, body) = app.get_json("/v1/sessions/run-1").await;
    assert_eq!(status, 404, "{body}");
    let response = app
        .client
        .delete(app.url("/v1/sessions/run-1"))
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 404);
}

#[tokio::test]
async fn a_bad_config_is_refused_with_400_naming_the_field() {
    let app = spawn_app().await;
    let cases = [
        (json!({"config": {"w2": 1500, "h": 1000}}), "w2"),
        (json!({"config": {"ema_beta": 1.0}}), "ema_beta"),
        (json!({"config": {"eta_min": 1.0, "eta_max": 0.1}}), "eta"),
        (json!({"config": {"w1": "many"}}), "config.w1"),
        (json!({"config": {"no_such_field": 1}}), "config"),
        (json!({"config": {"w1": 100000000000u64}}), "w1"),
    ];
    for (body, field) in cases {
        let (status, response) = app.post_json("/v1/sessions", &body).await;
        assert_eq!(status, 400, "{body} → {response}");
        let got = response["error"]["field"]
            .as_str()
            .unwrap_or_else(|| panic!("no field: {response}"));
        assert!(
            got.contains(field),
            "{body}: field `{got}` should name `{field}`"
        );
    }
    let (status, response) = app
        .post_raw(
            "/v1/sessions",
            "application/json",
            b"{\"config\": {".to_vec(),
        )
        .await;
    assert_eq!(status, 400, "{response}");
    assert_eq!(response["error"]["code"], "malformed_json");
    assert_eq!(
        app.get_json("/v1/sessions").await.1["sessions"],
        json!([]),
        "nothing was created"
    );
}

#[tokio::test]
async fn creating_past_the_session_cap_is_refused_with_429() {
    let app = spawn_app_with(|c| c.limits.max_sessions = 2).await;
    app.create(json!({})).await;
    app.create(json!({})).await;
    let (status, body) = app.post_json("/v1/sessions", &json!({})).await;
    assert_eq!(status, 429, "{body}");
    assert_eq!(body["error"]["code"], "limit_exceeded");
}

async fn metrics_text(app: &TestApp) -> String {
    app.client
        .get(app.url("/metrics"))
        .send()
        .await
        .expect("sent")
        .text()
        .await
        .expect("text")
}

#[tokio::test]
async fn per_session_metric_series_appear_on_ingest_and_disappear_on_delete() {
    let app = spawn_app().await;
    app.create(json!({"id": "m-1", "config": {"w1": 100, "w2": 100, "h": 50}}))
        .await;
    app.ingest("m-1", &cycle_stream(4, 120, |_| 1.0)).await;
    let text = metrics_text(&app).await;
    assert!(
        text.contains(r#"htsched_transitions_total{session="m-1"} 120"#),
        "{text}"
    );
    for series in [
        r#"htsched_schedule{param="eta",session="m-1"}"#,
        r#"htsched_geometric_load{session="m-1"}"#,
        r#"htsched_proxy{proxy="pl",session="m-1",stage="smoothed"}"#,
    ] {
        assert!(text.contains(series), "missing {series}");
    }
    assert!(
        text.contains("htsched_ingest_batch_size_count 1"),
        "one accepted batch"
    );
    let response = app
        .client
        .delete(app.url("/v1/sessions/m-1"))
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 204);
    let text = metrics_text(&app).await;
    assert!(
        !text.contains(r#"session="m-1""#),
        "series left behind:\n{text}"
    );
}

#[tokio::test]
async fn history_csv_has_a_flat_header_and_one_parsable_row_per_tick() {
    let app = spawn_app().await;
    app.create(json!({"id": "c-1", "config": {"w1": 100, "w2": 100, "h": 50, "min_samples": 4}}))
        .await;
    app.ingest("c-1", &noisy_stream(4, 2, 600, 5, 1e-3)).await;
    let json_history = app.history("c-1").await;
    let response = app
        .client
        .get(app.url("/v1/sessions/c-1/history?format=csv"))
        .send()
        .await
        .expect("sent");
    assert_eq!(response.status(), 200);
    assert!(response.headers()["content-type"]
        .to_str()
        .expect("ascii")
        .starts_with("text/csv"));
    let text = response.text().await.expect("text");
    let mut rows = text.lines();
    let header: Vec<&str> = rows.next().expect("header").split(',').collect();
    assert_eq!(&header[..4], ["tick", "applied", "version", "step"]);
    for column in [
        "eta",
        "raw_pl",
        "raw_gap",
        "smoothed_curv",
        "regime",
        "gap_age",
    ] {
        assert!(header.contains(&column), "no column {column}");
    }
    let rows: Vec<Vec<&str>> = rows.map(|r| r.split(',').collect()).collect();
    assert_eq!(rows.len(), json_history.len());
    assert_eq!(rows.len(), 12);
    let col = |name: &str| header.iter().position(|h| *h == name).expect("column");
    for (row, entry) in rows.iter().zip(&json_history) {
        assert_eq!(row.len(), header.len());
        assert_eq!(
            row[col("tick")].parse::<u64>().expect("tick"),
            entry["tick"].as_u64().expect("tick")
        );
        // serde_json (without `float_roundtrip`) may parse 1 ulp off; Rust's parser is exact.
        assert!(close(
            row[col("eta")].parse::<f64>().expect("eta"),
            f(&entry["eta"]),
            1e-15
        ));
        match entry["proxies"]["raw"]["pl"].as_f64() {
            None => assert_eq!(row[col("raw_pl")], "", "null is an empty cell"),
            Some(pl) => assert!(close(
                row[col("raw_pl")].parse::<f64>().expect("pl"),
                pl,
                1e-15
            )),
        }
        assert_eq!(row[col("raw_gap")], "", "no snapshot: the gap is unknown");
        assert_eq!(Value::from(row[col("regime")]), entry["regime"]);
    }
    let (status, body) = app.get_json("/v1/sessions/c-1/history?format=xml").await;
    assert_eq!(status, 400, "{body}");
    assert_eq!(body["error"]["code"], "bad_query", "{body}");
    assert_eq!(body["error"]["field"], "format", "{body}");
}

#[tokio::test]
async fn the_openapi_document_lists_every_route_the_router_serves() {
    let app = spawn_app().await;
    let (status, doc) = app.get_json("/v1/openapi.json").await;
    assert_eq!(status, 200);
    let paths = doc["paths"].as_object().expect("paths");
    let expected: [(&str, &[&str]); 8] = [
        ("/v1/sessions", &["get", "post"]),
        ("/v1/sessions/{id}", &["get", "put", "delete"]),
        ("/v1/sessions/{id}/transitions", &["post"]),
        ("/v1/sessions/{id}/q-snapshots", &["post"]),
        ("/v1/sessions/{id}/schedule", &["get"]),
        ("/v1/sessions/{id}/schedule/stream", &["get"]),
        ("/v1/sessions/{id}/history", &["get"]),
        ("/healthz", &["get"]),
    ];
    for (path, methods) in expected {
        let item = paths
            .get(path)
            .unwrap_or_else(|| panic!("{path} not documented"));
        for method in methods {
            assert!(
                item.get(*method).is_some(),
                "{method} {path} not documented"
            );
        }
    }
    // The bodies are described by the same types the handlers serialise.
    let schemas = doc["components"]["schemas"].as_object().expect("schemas");
    for schema in [
        "Schedule",
        "TransitionBatch",
        "QSnapshot",
        "SessionDetail",
        "CreateSession",
        "CreateSessionAt",
    ] {
        assert!(schemas.contains_key(schema), "no schema {schema}");
    }
    // And every documented session operation is really served (no 404/405 from the router).
    app.create(json!({"id": "o-1"})).await;
    for (path, item) in paths.iter().filter(|(p, _)| p.starts_with("/v1/sessions")) {
        for method in item.as_object().expect("item").keys() {
            let url = app.url(&path.replace("{id}", "o-1"));
            let method =
                reqwest::Method::from_bytes(method.to_uppercase().as_bytes()).expect("method");
            if method == reqwest::Method::DELETE {
                continue;
            }
            let mut request = app.client.request(method.clone(), &url);
            if path.ends_with("/stream") {
                request = request.timeout(std::time::Duration::from_millis(300));
            }
            let response = request
                .header("content-type", "application/json")
                .body("{}")
                .send()
                .await;
            if let Ok(response) = response {
                let status = response.status().as_u16();
                assert!(status != 404 && status != 405, "{method} {path} → {status}");
            }
        }
    }
}
