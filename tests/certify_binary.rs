//! Binary certificate paths (issue 10, item 2; `certify::binary`): the same path as JSON and as
//! a binary container gives the same certificate, bit for bit, in the library, the CLI and over
//! HTTP; every malformed container is refused with an error that names what is wrong.
//!
//! The containers here are laid out by this file's own writer (64-byte alignment, `<i4`
//! indices), not by `certify::binary::to_binary`, so the reader is checked against the
//! documented layout rather than against its own twin.

mod common;

use htsched::certify::binary::{from_binary, to_binary, BinaryError};
use htsched::certify::{self, NoProgress, PathInput};
use reqwest::StatusCode;
use serde_json::{json, Value};

/// Three states, two actions, three knots, smoothstep, a metric matrix, a direction and
/// non-default options: every part of the JSON path that the header must carry.
fn dense_path() -> Value {
    let knot = |tau: f64, shift: f64| {
        json!({
            "tau": tau,
            "rewards": [[1.0 - shift, shift], [0.25, 0.5 + shift], [shift, 0.1]],
            "transitions": [
                [[0.8, 0.1, 0.1], [0.1, 0.8 - shift, 0.1 + shift]],
                [[0.3, 0.4, 0.3], [0.5, 0.25, 0.25]],
                [[0.2, 0.2, 0.6], [1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0]]
            ]
        })
    };
    json!({
        "gamma": 0.9,
        "n_states": 3,
        "n_actions": 2,
        "metric": {"matrix": [[0.0, 1.0, 2.0], [1.0, 0.0, 1.0], [2.0, 1.0, 0.0]]},
        "path": {
            "kind": "knots",
            "interpolation": "smoothstep",
            "knots": [knot(0.0, 0.0), knot(0.5, 0.3), knot(1.25, 0.6)]
        },
        "options": {
            "grid": 4, "refine": 4, "tube_epsilons": [0.05, 0.2], "xi": 0.02,
            "directions": [{
                "name": "bump", "at_tau": 0.5,
                "d_rewards": [[1.0, 0.0], [0.0, 0.0], [0.0, -1.0]],
                "d_transitions": [
                    [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                    [[0.1, -0.1, 0.0], [0.0, 0.0, 0.0]],
                    [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
                ]
            }]
        }
    })
}

/// Four states on a ring, two actions, sparse rows, samples.
fn sparse_path() -> Value {
    let knot = |tau: f64, p: f64| {
        let rows: Vec<Value> = (0..4)
            .map(|s| {
                json!([
                    [[(s + 1) % 4, p], [s, 1.0 - p]],
                    [[(s + 3) % 4, 0.5], [(s + 1) % 4, 0.5]]
                ])
            })
            .collect();
        json!({
            "tau": tau,
            "rewards": [[0.0, 0.1], [0.2, p], [1.0, 0.0], [0.5, 0.5]],
            "transitions": rows
        })
    };
    json!({
        "gamma": 0.8,
        "n_states": 4,
        "n_actions": 2,
        "metric": "ring",
        "path": {"kind": "samples", "knots": [knot(0.0, 0.2), knot(1.0, 0.7), knot(2.0, 0.4)]},
        "options": {"grid": 3, "refine": 2}
    })
}

/// One array of a container being built by hand.
struct Arr {
    name: String,
    dtype: &'static str,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

fn f8(name: &str, shape: Vec<usize>, xs: impl IntoIterator<Item = f64>) -> Arr {
    Arr {
        name: name.into(),
        dtype: "<f8",
        shape,
        bytes: xs.into_iter().flat_map(f64::to_le_bytes).collect(),
    }
}

fn i4(name: &str, xs: &[i32]) -> Arr {
    Arr {
        name: name.into(),
        dtype: "<i4",
        shape: vec![xs.len()],
        bytes: xs.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}

fn floats(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(items) => items.iter().flat_map(floats).collect(),
        x => vec![x.as_f64().expect("a number")],
    }
}

/// The documented layout: prelude, header (with `arrays` filled in), arrays at 64-byte offsets.
fn container(mut header: Value, arrays: &[Arr]) -> Vec<u8> {
    let mut room: usize = 0;
    let text = loop {
        let mut at = (24 + room).next_multiple_of(64);
        let table: Vec<Value> = arrays
            .iter()
            .map(|a| {
                let entry =
                    json!({"name": a.name, "dtype": a.dtype, "shape": a.shape, "offset": at});
                at = (at + a.bytes.len()).next_multiple_of(64);
                entry
            })
            .collect();
        header["arrays"] = Value::Array(table);
        let text = serde_json::to_vec(&header).unwrap();
        if text.len() <= room {
            break text;
        }
        room = text.len() + 32;
    };
    let start = (24 + room).next_multiple_of(64);
    let mut out = b"HTSPATH\0".to_vec();
    out.extend_from_slice(&1u32.to_le_bytes());
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&((start - 24) as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.resize(start, b' ');
    for a in arrays {
        out.resize(out.len().div_ceil(64) * 64, 0);
        out.extend_from_slice(&a.bytes);
    }
    out
}

/// A JSON path as a container: every knot's rewards and transitions become arrays (sparse
/// rows as CSR with `<i4` indices, as scipy writes them).
fn to_container(path: &Value) -> Vec<u8> {
    let (s, a) = (
        path["n_states"].as_u64().unwrap() as usize,
        path["n_actions"].as_u64().unwrap() as usize,
    );
    let mut header = path.clone();
    let mut arrays = Vec::new();
    for (k, knot) in header["path"]["knots"]
        .as_array_mut()
        .unwrap()
        .iter_mut()
        .enumerate()
    {
        let r = format!("r{k}");
        arrays.push(f8(&r, vec![s, a], floats(&knot["rewards"])));
        knot["rewards"] = json!(r);
        let sparse = knot["transitions"][0][0][0].is_array();
        if sparse {
            let (mut ptr, mut idx, mut data) = (vec![0i32], Vec::new(), Vec::new());
            for row in knot["transitions"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|x| x.as_array().unwrap())
            {
                for pair in row.as_array().unwrap() {
                    idx.push(pair[0].as_i64().unwrap() as i32);
                    data.push(pair[1].as_f64().unwrap());
                }
                ptr.push(idx.len() as i32);
            }
            arrays.push(i4(&format!("p{k}.indptr"), &ptr));
            arrays.push(i4(&format!("p{k}.indices"), &idx));
            arrays.push(f8(&format!("p{k}.data"), vec![data.len()], data));
            knot["transitions"] = json!({
                "indptr": format!("p{k}.indptr"),
                "indices": format!("p{k}.indices"),
                "data": format!("p{k}.data"),
            });
        } else {
            let p = format!("p{k}");
            arrays.push(f8(&p, vec![s, a, s], floats(&knot["transitions"])));
            knot["transitions"] = json!(p);
        }
    }
    container(header, &arrays)
}

/// The certificate as JSON without its timings (`meta.wall_ms`, `meta.phases_ms`), the only
/// fields that differ between two runs on the same input.
fn untimed(certificate: &certify::Certificate) -> Value {
    let mut v = serde_json::to_value(certificate).unwrap();
    let meta = v["meta"].as_object_mut().unwrap();
    meta.remove("wall_ms");
    meta.remove("phases_ms");
    v
}

fn from_json(path: &Value) -> PathInput {
    PathInput::from_json(path.to_string().as_bytes()).expect("the JSON path parses")
}

#[test]
fn a_binary_path_gives_the_very_certificate_its_json_gives() {
    for path in [dense_path(), sparse_path()] {
        let json_input = from_json(&path);
        let binary_input = from_binary(&to_container(&path)).expect("the container reads");
        // The same input, field for field (floats bit for bit: JSON prints them round-trip).
        assert_eq!(
            serde_json::to_string(&binary_input).unwrap(),
            serde_json::to_string(&json_input).unwrap()
        );
        let a = certify::certify(&json_input, &NoProgress).expect("JSON certifies");
        let b = certify::certify(&binary_input, &NoProgress).expect("binary certifies");
        assert_eq!(a.meta.input_sha256, b.meta.input_sha256);
        assert_eq!(
            serde_json::to_string(&untimed(&a)).unwrap(),
            serde_json::to_string(&untimed(&b)).unwrap()
        );
        assert_eq!(
            b.ellipsoid.is_some(),
            path["options"]["directions"].is_array()
        );
    }
}

#[test]
fn the_library_writer_and_reader_round_trip_every_path_kind() {
    for path in [dense_path(), sparse_path()] {
        let input = from_json(&path);
        let bytes = to_binary(&input).unwrap();
        let again = from_binary(&bytes).unwrap();
        assert_eq!(
            serde_json::to_string(&again).unwrap(),
            serde_json::to_string(&input).unwrap()
        );
    }
    let ring = certify::ring_example(certify::RingRegime::Kink, 6, 4).unwrap();
    let again = from_binary(&to_binary(&ring).unwrap()).unwrap();
    assert_eq!(
        serde_json::to_string(&again).unwrap(),
        serde_json::to_string(&ring).unwrap()
    );
}

/// Refused by `from_binary` (the container) or by the engine's validation (the values).
fn refusal(bytes: &[u8]) -> (String, Option<String>, &'static str) {
    match from_binary(bytes) {
        Err(e @ BinaryError::Malformed { .. }) => {
            (e.to_string(), e.field().map(Into::into), "malformed")
        }
        Err(e @ BinaryError::Header(_)) => (e.to_string(), e.field().map(Into::into), "header"),
        Err(e @ BinaryError::Shape { .. }) => (e.to_string(), e.field().map(Into::into), "shape"),
        Ok(input) => match certify::assess(&input) {
            Err(certify::CertifyError::InvalidInput { field, message }) => {
                (message, Some(field), "engine")
            }
            other => panic!("accepted: {:?}", other.map(|e| e.points)),
        },
    }
}

fn check(bytes: &[u8], kind: &str, field: Option<&str>, words: &str) {
    let (message, got_field, got_kind) = refusal(bytes);
    assert_eq!(got_kind, kind, "{message}");
    assert_eq!(got_field.as_deref(), field, "{message}");
    assert!(message.contains(words), "`{message}` lacks `{words}`");
}

/// Rebuild the dense container with its header or arrays changed by `edit`.
fn edited(edit: impl FnOnce(&mut Value, &mut Vec<Arr>)) -> Vec<u8> {
    let path = dense_path();
    let bytes = to_container(&path);
    // Read back the header this file wrote, and the arrays from their offsets.
    let len = u64::from_le_bytes(bytes[16..24].try_into().unwrap()) as usize;
    let mut header: Value = serde_json::from_slice(&bytes[24..24 + len]).unwrap();
    let mut arrays: Vec<Arr> = header["arrays"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let shape: Vec<usize> = serde_json::from_value(e["shape"].clone()).unwrap();
            let at = e["offset"].as_u64().unwrap() as usize;
            let n: usize = shape.iter().product();
            Arr {
                name: e["name"].as_str().unwrap().into(),
                dtype: "<f8",
                bytes: bytes[at..at + 8 * n].to_vec(),
                shape,
            }
        })
        .collect();
    edit(&mut header, &mut arrays);
    container(header, &arrays)
}

#[test]
fn a_malformed_container_is_refused_naming_what_is_wrong() {
    let good = to_container(&dense_path());
    assert!(from_binary(&good).is_ok());

    check(
        b"{\"gamma\": 0.9}",
        "malformed",
        None,
        "must start with the magic `HTSPATH\\0`, it starts with `{\"gamma\"`",
    );
    check(
        &good[..20],
        "malformed",
        None,
        "truncated: 20 bytes, shorter than the 24-byte prelude",
    );
    let mut v2 = good.clone();
    v2[8] = 2;
    check(&v2, "malformed", None, "format version 2 is not supported");
    let mut reserved = good.clone();
    reserved[12] = 1;
    check(&reserved, "malformed", None, "reserved word");
    check(&good[..100], "malformed", None, "truncated: the header is");
    let cut = good.len() - 8;
    check(
        &good[..cut],
        "malformed",
        Some("arrays[5]"),
        "truncated: array `p2` (dtype <f8, shape [3, 2, 3]) ends at byte",
    );
    let mut longer = good.clone();
    longer.extend_from_slice(&[0; 16]);
    check(&longer, "malformed", None, "16 bytes follow the last array");

    // A shape that does not match the bytes: the header says fewer than the file holds.
    check(
        &edited(|_, arrays| arrays[5].shape = vec![3, 2, 2]),
        "malformed",
        None,
        "bytes follow the last array",
    );
    // …and the path: the engine names the knot, as for JSON.
    check(
        &edited(|_, arrays| {
            arrays[1].shape = vec![2, 3, 3];
        }),
        "engine",
        Some("path.knots[0].transitions"),
        "knot 0 (τ=0): transitions must have S = 3 states, got 2",
    );
    check(
        &edited(|_, arrays| arrays[0].shape = vec![6]),
        "shape",
        Some("path.knots[0].rewards"),
        "array `r0` must have 2 dimensions, its shape is [6]",
    );
    check(
        &edited(|_, arrays| arrays[0].dtype = "<i8"),
        "shape",
        Some("path.knots[0].rewards"),
        "array `r0` must have dtype `<f8`",
    );
    check(
        &edited(|_, arrays| arrays[0].dtype = ">f8"),
        "malformed",
        Some("arrays[0]"),
        "dtype `>f8`; use `<f8`",
    );
    check(
        &edited(|header, _| header["path"]["knots"][2]["rewards"] = json!("r9")),
        "shape",
        Some("path.knots[2].rewards"),
        "no array named `r9`",
    );
    check(
        &edited(|header, _| header["path"]["knots"][2]["rewards"] = json!("r0")),
        "malformed",
        Some("arrays"),
        "array `r2` is not used by any knot",
    );
    check(
        &edited(|_, arrays| arrays[1].name = "r0".into()),
        "malformed",
        Some("arrays[1]"),
        "two arrays are named `r0`",
    );
    check(
        &edited(|header, _| header["path"]["knots"][0]["colour"] = json!("red")),
        "header",
        Some("path.knots[0].colour"),
        "unknown field `colour`",
    );
    // Offsets: misaligned, inside the header, overlapping.
    let with_offsets = |f: &dyn Fn(&mut Vec<Value>)| {
        let len = u64::from_le_bytes(good[16..24].try_into().unwrap()) as usize;
        let mut header: Value = serde_json::from_slice(&good[24..24 + len]).unwrap();
        f(header["arrays"].as_array_mut().unwrap());
        let text = serde_json::to_vec(&header).unwrap();
        assert!(text.len() <= len, "the edit keeps the header's room");
        let mut bytes = good.clone();
        bytes[24..24 + len].fill(b' ');
        bytes[24..24 + text.len()].copy_from_slice(&text);
        bytes
    };
    check(
        &with_offsets(&|t| t[1]["offset"] = json!(t[1]["offset"].as_u64().unwrap() + 4)),
        "malformed",
        Some("arrays[1]"),
        "is not a multiple of 8",
    );
    check(
        &with_offsets(&|t| t[0]["offset"] = json!(8)),
        "malformed",
        Some("arrays[0]"),
        "lies inside the prelude and header",
    );
    check(
        &with_offsets(&|t| t[2]["offset"] = t[1]["offset"].clone()),
        "malformed",
        Some("arrays"),
        "arrays `r1` and `p0` overlap",
    );
}

#[test]
fn bad_values_in_a_binary_path_get_the_json_paths_messages() {
    check(
        &edited(|_, arrays| arrays[2].bytes[8..16].copy_from_slice(&f64::NAN.to_le_bytes())),
        "engine",
        Some("path.knots[1].rewards[0][1]"),
        "knot 1 (τ=0.5), state 0, action 1: reward must be finite, got NaN",
    );
    check(
        &edited(|_, arrays| arrays[3].bytes[0..8].copy_from_slice(&f64::INFINITY.to_le_bytes())),
        "engine",
        Some("path.knots[1].transitions[0][0]"),
        "P(s'=0) must be finite, got inf",
    );
    check(
        &edited(|_, arrays| arrays[5].bytes[24..32].copy_from_slice(&0.5f64.to_le_bytes())),
        "engine",
        Some("path.knots[2].transitions[0][1]"),
        "knot 2 (τ=1.25), state 0, action 1: transition probabilities sum to",
    );
    check(
        &edited(|header, _| header["gamma"] = json!(1.0)),
        "engine",
        Some("gamma"),
        "γ must lie in (0,1)",
    );
    check(
        &edited(|header, _| header["path"]["knots"][1]["tau"] = json!(2.0)),
        "engine",
        Some("path.knots[2].tau"),
        "strictly increasing",
    );
}

#[test]
fn a_sparse_kernel_whose_csr_arrays_do_not_hold_together_is_refused() {
    let path = sparse_path();
    let base = to_container(&path);
    assert!(from_binary(&base).is_ok());
    let with = |edit: &dyn Fn(&mut Vec<Arr>)| {
        let mut header = path.clone();
        let mut arrays = Vec::new();
        for (k, knot) in header["path"]["knots"]
            .as_array_mut()
            .unwrap()
            .iter_mut()
            .enumerate()
        {
            arrays.push(f8(&format!("r{k}"), vec![4, 2], floats(&knot["rewards"])));
            knot["rewards"] = json!(format!("r{k}"));
            let (mut ptr, mut idx, mut data) = (vec![0i32], Vec::new(), Vec::new());
            for row in knot["transitions"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|x| x.as_array().unwrap())
            {
                for pair in row.as_array().unwrap() {
                    idx.push(pair[0].as_i64().unwrap() as i32);
                    data.push(pair[1].as_f64().unwrap());
                }
                ptr.push(idx.len() as i32);
            }
            arrays.push(i4(&format!("ptr{k}"), &ptr));
            arrays.push(i4(&format!("idx{k}"), &idx));
            arrays.push(f8(&format!("p{k}"), vec![data.len()], data));
            knot["transitions"] = json!({"indptr": format!("ptr{k}"), "indices": format!("idx{k}"), "data": format!("p{k}")});
        }
        edit(&mut arrays);
        container(header, &arrays)
    };
    let set_i4 =
        |a: &mut Arr, i: usize, x: i32| a.bytes[4 * i..4 * i + 4].copy_from_slice(&x.to_le_bytes());
    let pop = |a: &mut Arr, size: usize| {
        a.bytes.truncate(a.bytes.len() - size);
        a.shape[0] -= 1;
    };
    check(
        &with(&|arrays| pop(&mut arrays[1], 4)),
        "shape",
        Some("path.knots[0].transitions.indptr"),
        "array `ptr0` must hold S·A + 1 = 9 offsets (one row per state and action), got 8",
    );
    check(
        &with(&|arrays| set_i4(&mut arrays[2], 0, -1)),
        "shape",
        Some("path.knots[0].transitions[0][0]"),
        "state 0, action 0: next state -1 (entry 0 of `idx0`) is negative",
    );
    check(
        &with(&|arrays| set_i4(&mut arrays[6], 3, 7)),
        "engine",
        Some("path.knots[1].transitions[0][1]"),
        "knot 1 (τ=1), state 0, action 1: next state 7 out of range 0..4",
    );
    check(
        &with(&|arrays| set_i4(&mut arrays[1], 2, 1)),
        "shape",
        Some("path.knots[0].transitions.indptr"),
        "array `ptr0` decreases at row 1 (state 0, action 1): 2 then 1",
    );
    check(
        &with(&|arrays| set_i4(&mut arrays[1], 8, 15)),
        "shape",
        Some("path.knots[0].transitions.indptr"),
        "must run from 0 to the number of entries 16, it runs from 0 to 15",
    );
    check(
        &with(&|arrays| pop(&mut arrays[3], 8)),
        "shape",
        Some("path.knots[0].transitions.data"),
        "array `p0` has 15 probabilities but `idx0` has 16 next states",
    );
    check(
        &with(&|arrays| {
            // the same next states as floats: a well-formed float array where integers belong
            let floats: Vec<u8> = arrays[2]
                .bytes
                .chunks(4)
                .flat_map(|b| f64::from(i32::from_le_bytes(b.try_into().unwrap())).to_le_bytes())
                .collect();
            arrays[2].bytes = floats;
            arrays[2].dtype = "<f8";
        }),
        "shape",
        Some("path.knots[0].transitions.indices"),
        "array `idx0` must have an integer dtype",
    );
    // A probability row that does not sum to 1, found by the engine as in JSON.
    check(
        &with(&|arrays| {
            arrays[11].bytes[0..8].copy_from_slice(&0.9f64.to_le_bytes());
        }),
        "engine",
        Some("path.knots[2].transitions[0][0]"),
        "knot 2 (τ=2), state 0, action 0: transition probabilities sum to",
    );
}

async fn post_bytes(
    app: &common::TestApp,
    query: &str,
    content_type: &str,
    token: Option<&str>,
    body: Vec<u8>,
) -> (StatusCode, Value) {
    let mut request = app
        .client
        .post(app.url(&format!("/v1/certificates{query}")))
        .header("content-type", content_type)
        .body(body);
    if let Some(token) = token {
        request = request.bearer_auth(token);
    }
    let response = request.send().await.expect("request is sent");
    let status = response.status();
    (status, response.json().await.unwrap_or(Value::Null))
}

fn untimed_value(mut v: Value) -> String {
    let meta = v["meta"].as_object_mut().expect("a certificate");
    meta.remove("wall_ms");
    meta.remove("phases_ms");
    v.to_string()
}

#[tokio::test]
async fn a_binary_path_posted_over_http_gives_the_json_paths_certificate() {
    let app = common::spawn_app().await;
    for path in [dense_path(), sparse_path()] {
        let (status, json_cert) = post_bytes(
            &app,
            "?wait=true",
            "application/json",
            None,
            path.to_string().into_bytes(),
        )
        .await;
        assert_eq!(status, StatusCode::OK, "{json_cert}");
        for media in ["application/vnd.htsched.path", "application/octet-stream"] {
            let (status, binary_cert) =
                post_bytes(&app, "?wait=true", media, None, to_container(&path)).await;
            assert_eq!(status, StatusCode::OK, "{media}: {binary_cert}");
            assert_eq!(
                untimed_value(binary_cert),
                untimed_value(json_cert.clone()),
                "{media}"
            );
        }
    }
    // Queued like any job, and found at its location.
    let (status, accepted) = post_bytes(
        &app,
        "",
        "application/vnd.htsched.path",
        None,
        to_container(&dense_path()),
    )
    .await;
    assert_eq!(status, StatusCode::ACCEPTED, "{accepted}");
    let location = accepted["location"].as_str().unwrap();
    let job = app.client.get(app.url(location)).send().await.unwrap();
    assert_eq!(job.status(), StatusCode::OK);
    app.stop().await;
}

#[tokio::test]
async fn a_bad_binary_body_is_refused_in_the_error_shape_naming_the_problem() {
    let app = common::spawn_app().await;
    let binary = "application/vnd.htsched.path";
    let (status, body) = post_bytes(
        &app,
        "",
        binary,
        None,
        dense_path().to_string().into_bytes(),
    )
    .await;
    assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
    assert_eq!(body["error"]["code"], "malformed_binary");
    assert!(
        body["error"]["message"].as_str().unwrap().contains("magic"),
        "{body}"
    );
    let good = to_container(&dense_path());
    let (status, body) = post_bytes(&app, "", binary, None, good[..good.len() - 8].to_vec()).await;
    assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
    assert_eq!(body["error"]["field"], "arrays[5]");
    let nan = edited(|_, arrays| arrays[2].bytes[8..16].copy_from_slice(&f64::NAN.to_le_bytes()));
    let (status, body) = post_bytes(&app, "", binary, None, nan).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
    assert_eq!(body["error"]["code"], "invalid_input");
    assert_eq!(body["error"]["field"], "path.knots[1].rewards[0][1]");
    let header = edited(|header, _| header["gamma"] = json!("high"));
    let (status, body) = post_bytes(&app, "", binary, None, header).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
    assert_eq!(body["error"]["field"], "gamma", "{body}");
    let (status, body) = post_bytes(&app, "", "text/plain", None, good).await;
    assert_eq!(status, StatusCode::UNSUPPORTED_MEDIA_TYPE, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("application/vnd.htsched.path"),
        "{body}"
    );
    app.stop().await;
}

#[tokio::test]
async fn a_binary_body_has_its_own_size_limit_and_the_same_cost_limits() {
    let good = to_container(&dense_path());
    assert!(good.len() > 1024);
    // The JSON limit does not bind a binary path…
    let app = common::spawn_app_with(|config| config.limits.max_body_bytes = 1024).await;
    let (status, body) =
        post_bytes(&app, "", "application/vnd.htsched.path", None, good.clone()).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{body}");
    app.stop().await;
    // …its own does, whether the length is declared or not.
    let app = common::spawn_app_with(|config| config.certify.max_binary_body_bytes = 1024).await;
    let (status, body) =
        post_bytes(&app, "", "application/vnd.htsched.path", None, good.clone()).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE, "{body}");
    assert_eq!(body["error"]["code"], "body_too_large");
    assert_eq!(body["error"]["field"], "certify.max_binary_body_bytes");
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
        good.chunks(256).map(|c| Ok(c.to_vec())).collect();
    let response = app
        .client
        .post(app.url("/v1/certificates"))
        .header("content-type", "application/vnd.htsched.path")
        .body(reqwest::Body::wrap_stream(futures::stream::iter(chunks)))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["field"], "certify.max_binary_body_bytes");
    app.stop().await;
    // The job's estimated cost is checked at submission as for JSON.
    let app = common::spawn_app_with(|config| config.certify.max_solves = 10).await;
    let (status, body) = post_bytes(&app, "", "application/vnd.htsched.path", None, good).await;
    assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
    assert_eq!(body["error"]["code"], "over_limit", "{body}");
    app.stop().await;
}

#[tokio::test]
async fn a_binary_path_needs_a_token_and_belongs_to_its_tenant() {
    use sha2::{Digest, Sha256};
    let hex = |t: &str| {
        Sha256::digest(t.as_bytes())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect::<String>()
    };
    let app = common::spawn_app_with(|config| {
        config.auth.enabled = true;
        config.auth.tenants = ["a", "b"]
            .iter()
            .map(|name| htsched::config::TenantConfig {
                name: (*name).into(),
                token_sha256: hex(&format!("token-of-{name}-0123456789")),
                scrape_all: false,
            })
            .collect();
    })
    .await;
    let (token_a, token_b) = ("token-of-a-0123456789", "token-of-b-0123456789");
    let binary = "application/vnd.htsched.path";
    let good = to_container(&dense_path());
    let (status, body) = post_bytes(&app, "", binary, None, good.clone()).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED, "{body}");
    let (status, body) = post_bytes(&app, "", binary, Some(token_a), good).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{body}");
    let location = body["location"].as_str().unwrap();
    let other = app
        .client
        .get(app.url(location))
        .bearer_auth(token_b)
        .send()
        .await
        .unwrap();
    assert_eq!(other.status(), StatusCode::NOT_FOUND);
    let own = app
        .client
        .get(app.url(location))
        .bearer_auth(token_a)
        .send()
        .await
        .unwrap();
    assert_eq!(own.status(), StatusCode::OK);
    app.stop().await;
}

#[tokio::test]
async fn the_openapi_document_offers_the_binary_media_type() {
    let app = common::spawn_app().await;
    let doc: Value = app
        .client
        .get(app.url("/v1/openapi.json"))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let content = &doc["paths"]["/v1/certificates"]["post"]["requestBody"]["content"];
    assert!(content["application/json"].is_object(), "{content}");
    // the binary media types name one schema: a string of format binary
    let schema = &content["application/vnd.htsched.path"]["schema"];
    let name = schema["$ref"]
        .as_str()
        .and_then(|r| r.strip_prefix("#/components/schemas/"))
        .unwrap_or_else(|| panic!("{content}"));
    assert_eq!(
        doc["components"]["schemas"][name]["format"], "binary",
        "{}",
        doc["components"]["schemas"][name]
    );
    assert!(content["application/octet-stream"].is_object(), "{content}");
    app.stop().await;
}

fn htsched() -> std::process::Command {
    std::process::Command::new(env!("CARGO_BIN_EXE_htsched"))
}

fn untimed_file(path: &std::path::Path) -> String {
    untimed_value(serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap())
}

#[test]
fn the_cli_reads_a_binary_path_by_its_magic_or_its_extension() {
    let dir = tempfile::tempdir().unwrap();
    let json_file = dir.path().join("p.json");
    std::fs::write(&json_file, dense_path().to_string()).unwrap();
    let bin_file = dir.path().join("p.htspath");
    std::fs::write(&bin_file, to_container(&dense_path())).unwrap();
    // by the magic alone, whatever the name
    let unnamed = dir.path().join("p.data");
    std::fs::write(&unnamed, to_container(&dense_path())).unwrap();
    let mut certificates = Vec::new();
    for (input, out) in [
        (&json_file, "a.json"),
        (&bin_file, "b.json"),
        (&unnamed, "c.json"),
    ] {
        let out = dir.path().join(out);
        let run = htsched()
            .arg("certify")
            .arg(input)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert!(run.status.success(), "{stderr}");
        let format = if input == &json_file {
            "(JSON)"
        } else {
            "(binary)"
        };
        assert!(stderr.contains(format), "{stderr}");
        certificates.push(untimed_file(&out));
    }
    assert_eq!(certificates[0], certificates[1]);
    assert_eq!(certificates[0], certificates[2]);
    // and from standard input
    let mut child = htsched()
        .args(["certify", "-"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    {
        use std::io::Write;
        let mut stdin = child.stdin.take().unwrap();
        stdin.write_all(&to_container(&dense_path())).unwrap();
    }
    let piped = child.wait_with_output().unwrap();
    assert!(
        piped.status.success(),
        "{}",
        String::from_utf8_lossy(&piped.stderr)
    );
    assert_eq!(
        untimed_value(serde_json::from_slice(&piped.stdout).unwrap()),
        certificates[0]
    );
}

#[test]
fn the_cli_refuses_a_bad_binary_path_with_the_field_and_a_failing_exit() {
    let dir = tempfile::tempdir().unwrap();
    // a JSON text under the binary extension is refused as a binary path
    let named = dir.path().join("p.htspath");
    std::fs::write(&named, dense_path().to_string()).unwrap();
    let run = htsched().arg("certify").arg(&named).output().unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("must start with the magic"), "{stderr}");
    let bad = dir.path().join("bad.htspath");
    std::fs::write(
        &bad,
        edited(|_, arrays| arrays[5].bytes[24..32].copy_from_slice(&0.5f64.to_le_bytes())),
    )
    .unwrap();
    let run = htsched().arg("certify").arg(&bad).output().unwrap();
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("path.knots[2].transitions[0][1]"),
        "{stderr}"
    );
    assert!(run.stdout.is_empty());
    let help = htsched().args(["certify", "--help"]).output().unwrap();
    assert!(String::from_utf8_lossy(&help.stdout).contains("HTSPATH"));
}
