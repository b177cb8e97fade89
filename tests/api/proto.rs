//! `proto/htsched.proto` stays in step with the JSON API: real responses and domain values are
//! serialised and their keys compared with the proto messages' fields, recursively. No protoc:
//! the .proto text is parsed here (messages, fields, `optional`, `repeated`, `map`).

use std::collections::BTreeMap;

use htsched::certify::output::*;
use serde_json::{json, Value};

use crate::helpers::*;

#[derive(Debug, Clone)]
struct Field {
    type_name: String,
    optional: bool,
    repeated: bool,
    map: bool,
}

type Schema = BTreeMap<String, BTreeMap<String, Field>>;

/// Parse the messages of a proto3 file: `message Name { [optional|repeated] type name = N; … }`
/// and `map<K, V> name = N;`. Nested messages, oneofs and enums are not used by our schema and
/// are refused so the parser never silently misreads one.
fn parse_proto(text: &str) -> Schema {
    let stripped: String = text
        .lines()
        .map(|line| line.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n");
    let mut schema = Schema::new();
    let mut rest = stripped.as_str();
    while let Some(start) = rest.find("message ") {
        rest = &rest[start + "message ".len()..];
        let open = rest.find('{').expect("message body");
        let name = rest[..open].trim().to_owned();
        let close = rest.find('}').expect("message end");
        let body = &rest[open + 1..close];
        assert!(
            !body.contains('{'),
            "nested blocks are not supported (in {name})"
        );
        let mut fields = BTreeMap::new();
        for statement in body.split(';').map(str::trim).filter(|s| !s.is_empty()) {
            let (declaration, _number) = statement.split_once('=').expect("field number");
            let tokens: Vec<&str> = declaration.split_whitespace().collect();
            let (field, name_token) = if declaration.trim_start().starts_with("map<") {
                let ty = declaration
                    [declaration.find('<').expect("<")..declaration.find('>').expect(">") + 1]
                    .to_owned();
                let field_name = declaration[declaration.find('>').expect(">") + 1..].trim();
                (
                    Field {
                        type_name: ty,
                        optional: false,
                        repeated: false,
                        map: true,
                    },
                    field_name,
                )
            } else {
                match tokens.as_slice() {
                    ["optional", ty, n] => (
                        Field {
                            type_name: (*ty).into(),
                            optional: true,
                            repeated: false,
                            map: false,
                        },
                        *n,
                    ),
                    ["repeated", ty, n] => (
                        Field {
                            type_name: (*ty).into(),
                            optional: false,
                            repeated: true,
                            map: false,
                        },
                        *n,
                    ),
                    [ty, n] => (
                        Field {
                            type_name: (*ty).into(),
                            optional: false,
                            repeated: false,
                            map: false,
                        },
                        *n,
                    ),
                    other => panic!("cannot parse field `{other:?}` in {name}"),
                }
            };
            assert!(
                fields.insert(name_token.to_owned(), field).is_none(),
                "duplicate field in {name}"
            );
        }
        schema.insert(name, fields);
        rest = &rest[close + 1..];
    }
    schema
}

/// The fields whose comment says `protobuf only` (they never appear in JSON), per message.
fn protobuf_only(text: &str) -> BTreeMap<String, Vec<String>> {
    let mut out: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let (mut message, mut marked) = (String::new(), false);
    for line in text.lines().map(str::trim) {
        if let Some(rest) = line.strip_prefix("message ") {
            message = rest.trim_end_matches('{').trim().to_owned();
        } else if line.starts_with("//") {
            marked |= line.contains("protobuf only");
        } else if line.starts_with('}') || message.is_empty() {
            // outside a message (the file's header comment mentions the marker too)
            marked = false;
        } else if marked && line.contains('=') {
            let declaration = line.split('=').next().unwrap_or("");
            let name = declaration.split_whitespace().last().expect("a field name");
            out.entry(message.clone())
                .or_default()
                .push(name.to_owned());
            marked = false;
        }
    }
    out
}

fn proto_text() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/proto/htsched.proto"))
        .expect("proto/htsched.proto")
}

fn schema() -> Schema {
    parse_proto(&proto_text())
}

/// Messages whose JSON form is not an object (bare arrays, free-form values).
const OPAQUE: [&str; 3] = ["Row", "Matrix", "Any"];

/// Check `value` against message `message`: its keys are fields of the message, every field that
/// is neither `optional`, `repeated` nor a map is present, null only where `optional`; with
/// `strict` the key set must equal the field set. Recurses into message-typed fields.
fn check(schema: &Schema, message: &str, value: &Value, strict: bool, at: &str) {
    let fields = schema
        .get(message)
        .unwrap_or_else(|| panic!("{at}: no message {message} in the proto"));
    let object = value
        .as_object()
        .unwrap_or_else(|| panic!("{at}: {message} should be a JSON object, got {value}"));
    for key in object.keys() {
        assert!(
            fields.contains_key(key),
            "{at}: JSON key `{key}` is not a field of {message}"
        );
    }
    for (name, field) in fields {
        let path = format!("{at}.{name}");
        let Some(inner) = object.get(name) else {
            assert!(
                !strict,
                "{path}: field of {message} missing in the JSON (strict)"
            );
            assert!(
                field.optional || field.repeated || field.map,
                "{path}: required field of {message} missing"
            );
            continue;
        };
        if inner.is_null() {
            assert!(
                field.optional || field.repeated,
                "{path}: null in a non-optional field"
            );
            continue;
        }
        if field.map
            || OPAQUE.contains(&field.type_name.as_str())
            || !schema.contains_key(&field.type_name)
        {
            continue;
        }
        if field.repeated {
            let items = inner
                .as_array()
                .unwrap_or_else(|| panic!("{path}: repeated field should be an array"));
            for (i, item) in items.iter().enumerate() {
                check(
                    schema,
                    &field.type_name,
                    item,
                    strict,
                    &format!("{path}[{i}]"),
                );
            }
        } else {
            check(schema, &field.type_name, inner, strict, &path);
        }
    }
}

#[test]
fn the_proto_parser_reads_fields_and_their_labels() {
    let schema = parse_proto(
        "// c\nmessage A { optional uint64 x = 1; repeated Row y = 2; // note\n map<string, string> z = 3; B b = 4; }\nmessage B {}",
    );
    let a = &schema["A"];
    assert!(a["x"].optional && !a["x"].repeated);
    assert!(a["y"].repeated && a["y"].type_name == "Row");
    assert!(a["z"].map);
    assert_eq!(a["b"].type_name, "B");
    assert!(schema["B"].is_empty());
}

#[test]
#[should_panic(expected = "is not a field of")]
fn a_json_key_missing_from_the_proto_is_caught() {
    let schema = parse_proto("message A { double x = 1; }");
    check(&schema, "A", &json!({"x": 1.0, "y": 2}), false, "A");
}

#[test]
#[should_panic(expected = "required field")]
fn a_proto_field_missing_from_the_json_is_caught() {
    let schema = parse_proto("message A { double x = 1; double y = 2; }");
    check(&schema, "A", &json!({"x": 1.0}), false, "A");
}

/// The keys of a prost message as serialised (every field, set or not).
fn keys<T: serde::Serialize>(value: &T) -> Vec<String> {
    let value = serde_json::to_value(value).expect("serialises");
    value
        .as_object()
        .expect("an object")
        .keys()
        .cloned()
        .collect()
}

#[test]
fn the_compiled_protobuf_messages_have_exactly_the_fields_of_the_proto_file() {
    use htsched::wire::pb;
    let schema = schema();
    let compiled = [
        ("TransitionBatch", keys(&pb::TransitionBatch::default())),
        ("QSnapshot", keys(&pb::QSnapshot::default())),
        ("Row", keys(&pb::Row::default())),
        ("IngestResponse", keys(&pb::IngestResponse::default())),
        ("SnapshotResponse", keys(&pb::SnapshotResponse::default())),
        ("Schedule", keys(&pb::Schedule::default())),
        ("Proxies", keys(&pb::Proxies::default())),
        ("DriftSignal", keys(&pb::DriftSignal::default())),
        ("HistoryEntry", keys(&pb::HistoryEntry::default())),
        ("ErrorDetail", keys(&pb::ErrorDetail::default())),
    ];
    for (message, mut fields) in compiled {
        fields.sort();
        let declared: Vec<String> = schema[message].keys().cloned().collect();
        assert_eq!(fields, declared, "{message}");
    }
}

#[test]
fn the_protobuf_only_markers_are_read() {
    let marked = protobuf_only(&proto_text());
    assert_eq!(marked["TransitionBatch"], ["a_ids", "a_vectors"]);
    assert_eq!(marked.len(), 1, "{marked:?}");
}

#[tokio::test]
async fn every_session_response_matches_its_proto_message() {
    let schema = schema();
    let app = spawn_app().await;
    let created = app.create(json!({"id": "p-1", "config": {"w1": 100, "w2": 100, "h": 50, "min_samples": 2}, "labels": {"a": "b"}})).await;
    check(&schema, "CreateSessionResponse", &created, false, "create");
    // The resolved config carries every SessionConfig field.
    check(&schema, "SessionConfig", &created["config"], true, "config");

    let batch = batch_json(&cycle_stream(4, 450, |t| t as f64 * 1e-3));
    check(&schema, "TransitionBatch", &batch, false, "batch");
    // The protobuf-only fields are fields of the message, never JSON keys: the JSON API refuses
    // each as an unknown field.
    for (message, fields) in protobuf_only(&proto_text()) {
        assert_eq!(message, "TransitionBatch");
        for field in fields {
            assert!(schema[&message].contains_key(&field));
            let mut body = batch_json(&cycle_stream(4, 4, |_| 0.0));
            body[&field] = json!([0]);
            let (status, error) = app.post_json("/v1/sessions/p-1/transitions", &body).await;
            assert_eq!(status, 422, "{field}: {error}");
            assert_eq!(error["error"]["code"], "invalid_json", "{field}: {error}");
        }
    }
    let (status, ingest) = app.post_json("/v1/sessions/p-1/transitions", &batch).await;
    assert_eq!(status, 200, "{ingest}");
    check(&schema, "IngestResponse", &ingest, false, "ingest");
    let snapshot = json!({"t": 460, "q": [[1.0, 0.5], [0.2, 0.1]]});
    check(&schema, "QSnapshot", &snapshot, false, "snapshot");
    let (status, snap) = app
        .post_json("/v1/sessions/p-1/q-snapshots", &snapshot)
        .await;
    assert_eq!(status, 200, "{snap}");
    check(
        &schema,
        "SnapshotResponse",
        &snap,
        false,
        "snapshot response",
    );
    app.ingest("p-1", &cycle_stream(4, 500, |_| 0.0)[460..])
        .await;

    let schedule = app.schedule("p-1").await;
    check(&schema, "Schedule", &schedule, true, "schedule");
    let (_, history) = app.get_json("/v1/sessions/p-1/history").await;
    check(&schema, "HistoryResponse", &history, false, "history");
    let entries = history["entries"].as_array().expect("entries");
    assert!(entries.len() >= 10);
    for entry in entries {
        check(&schema, "HistoryEntry", entry, true, "history entry");
    }
    let (_, detail) = app.get_json("/v1/sessions/p-1").await;
    check(&schema, "SessionDetail", &detail, true, "detail");
    let (_, list) = app.get_json("/v1/sessions").await;
    check(&schema, "SessionList", &list, true, "list");

    let (status, error) = app
        .post_json(
            "/v1/sessions/p-1/transitions",
            &json!({"r": [1.0], "s": [-1]}),
        )
        .await;
    assert!(status >= 400);
    check(&schema, "ErrorBody", &error, false, "error");
    let (status, error) = app
        .post_raw(
            "/v1/sessions/p-1/transitions",
            "application/x-ndjson",
            b"{\"r\": \"x\"}\n".to_vec(),
        )
        .await;
    assert!(status >= 400);
    check(&schema, "ErrorBody", &error, true, "NDJSON error");
}

#[test]
fn every_resolved_config_field_is_accepted_back_as_input() {
    let schema = schema();
    let resolved =
        htsched::online::SessionConfig::resolve(&Default::default()).expect("defaults are valid");
    let resolved = serde_json::to_value(resolved).expect("serialises");
    check(&schema, "SessionConfig", &resolved, true, "resolved config");
    let input: htsched::online::SessionConfigInput =
        serde_json::from_value(resolved.clone()).expect("the resolved config is a valid input");
    let input = serde_json::to_value(input).expect("serialises");
    check(&schema, "SessionConfig", &input, true, "config input");
    assert_eq!(input, resolved);
}

/// A real certificate with every optional part present (directions give the ellipsoid and the
/// cone, `include_q` the values), so the check follows whatever the engine emits.
fn full_certificate() -> Certificate {
    let input = json!({
        "gamma": 0.9, "n_states": 2, "n_actions": 2,
        "path": {"kind": "knots", "interpolation": "linear", "knots": [
            {"tau": 0.0, "rewards": [[1.0, 0.0], [0.0, 0.5]],
             "transitions": [[[0.9, 0.1], [0.1, 0.9]], [[0.5, 0.5], [0.2, 0.8]]]},
            {"tau": 1.0, "rewards": [[0.0, 1.0], [0.3, 0.5]],
             "transitions": [[[0.8, 0.2], [0.1, 0.9]], [[0.5, 0.5], [0.3, 0.7]]]}]},
        "options": {"grid": 4, "refine": 2, "tube_epsilons": [0.5], "include_q": true, "directions": [
            {"name": "d", "at_tau": 0.25, "d_rewards": [[1.0, 0.0], [0.0, 0.0]],
             "d_transitions": [[[0.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]]}]}
    });
    let input: htsched::certify::PathInput = serde_json::from_value(input).expect("a valid input");
    htsched::certify::certify(&input, &htsched::certify::NoProgress).expect("certifies")
}

#[test]
fn a_full_certificate_matches_its_proto_message() {
    let schema = schema();
    let value = serde_json::to_value(full_certificate()).expect("serialises");
    check(&schema, "Certificate", &value, true, "certificate");
}

#[test]
fn a_certificate_request_matches_its_proto_message() {
    let schema = schema();
    let input = json!({
        "gamma": 0.9, "n_states": 2, "n_actions": 1, "metric": "ring",
        "path": {"kind": "knots", "interpolation": "smoothstep", "knots": [
            {"tau": 0.0, "rewards": [[0.0], [1.0]], "transitions": [[[1.0, 0.0]], [[0.0, 1.0]]]},
            {"tau": 1.0, "rewards": [[1.0], [0.0]], "transitions": [[[1.0, 0.0]], [[0.0, 1.0]]]}]},
        "options": {"grid": 4, "tube_epsilons": [0.1], "include_q": true, "directions": [
            {"name": "d", "at_tau": 0.5, "d_rewards": [[1.0], [0.0]], "d_transitions": [[[0.0, 0.0]], [[0.0, 0.0]]]}]}
    });
    let parsed: htsched::certify::input::PathInput =
        serde_json::from_value(input).expect("a valid input");
    let value = serde_json::to_value(parsed).expect("serialises");
    check(&schema, "PathInput", &value, true, "path input");
}
