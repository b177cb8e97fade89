//! Ingest (SPEC §1.6): columnar transition batches as one JSON document or as a long-lived NDJSON
//! stream, and Q-value snapshots.
//!
//! Invariants kept here (the core keeps "a refused batch changes nothing"):
//! - a JSON batch is one `ingest` call, so it is validated whole before anything is applied;
//! - an NDJSON body is read incrementally and each line is its own `ingest` call, applied as it
//!   arrives, so the schedule is current while the body still streams; the first bad line ends
//!   the request with its 4xx, and the lines before it stay applied;
//! - CPU work of a large batch (parsing and ticks) runs on the blocking pool, so a 4,096-row batch
//!   does not stall the runtime's worker threads;
//! - every accepted batch and snapshot is recorded in the metrics.

use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use futures::StreamExt;
use serde::Serialize;
use serde_json::Value;

use crate::api::auth::Sessions;
use crate::api::error::error_response;
use crate::api::extract::{
    body_kind, decode, decode_protobuf, read_body, run_for_tenant, wants_protobuf, Accepts,
    BodyKind, Path, Protobuf,
};
use crate::api::{ApiError, Json};
use crate::online::{
    IngestOutcome, QSnapshot, Schedule, SessionHandle, SnapshotOutcome, TransitionBatch,
};
use crate::state::AppState;
use crate::wire::{self, ingest as json_wire, pb};

/// Ingest transitions: a columnar JSON batch (validated whole) or an NDJSON stream (per line).
#[utoipa::path(post, path = "/v1/sessions/{id}/transitions", tag = "sessions",
    params(("id" = String, Path, description = "session id")),
    request_body(
        description = "`application/json`: one columnar batch `{t?, s, a, r, s_next}` (tabular) or `{t?, key?|state?, a, r, phi_next}` (vector). `application/x-ndjson`: one batch or one transition object per line. `application/x-protobuf`: one `TransitionBatch` of proto/htsched.proto (actions in `a_ids` or `a_vectors`).",
        content(
            (json_wire::TransitionBatch = "application/json"),
            (String = "application/x-ndjson"),
        )),
    responses(
        (status = 200, description = "`{accepted, step, ticks, updates, holds, snapshot?, schedule}` (NDJSON adds `lines`; `snapshot: {gap, kink, tick}` when the batch carried one); an `IngestResponse` in protobuf when `Accept` asks for `application/x-protobuf`", body = IngestOutcome),
        (status = 400, description = "malformed JSON (`field` is the path) or protobuf"),
        (status = 404, description = "unknown session"),
        (status = 409, description = "a step below the session's step"),
        (status = 413, description = "body (JSON) or line (NDJSON) larger than `limits.max_body_bytes`"),
        (status = 415, description = "none of `application/json`, `application/x-ndjson`, `application/x-protobuf`"),
        (status = 422, description = "invalid batch: non-finite, ragged, wrong dimension, out-of-range id"),
    ))]
pub async fn post_transitions(
    State(state): State<AppState>,
    sessions: Sessions,
    Path(id): Path<String>,
    request: Request,
) -> Result<Response, ApiError> {
    let handle = sessions.get(&id)?;
    let protobuf_answer = wants_protobuf(request.headers());
    let kind = body_kind(request.headers(), INGEST_BODIES)?;
    let decode_batch: fn(&[u8]) -> Result<TransitionBatch, ApiError> = match kind {
        BodyKind::Json => |bytes: &[u8]| Ok(decode::<json_wire::TransitionBatch>(bytes)?.into()),
        // Packed numeric columns straight into the domain batch; prost for everything else.
        BodyKind::Protobuf => |bytes: &[u8]| match wire::decode_packed_batch(bytes) {
            Some(batch) => Ok(batch),
            None => {
                let message: pb::TransitionBatch = decode_protobuf(bytes)?;
                Ok(TransitionBatch::try_from(message)?)
            }
        },
        BodyKind::Ndjson => {
            return Ok(ingest_ndjson(state, sessions, handle, request.into_body()).await)
        }
    };
    let bytes = read_body(request).await?;
    // The CPU work under the tenant's share of the cores (authentication on).
    let outcome = {
        let handle = handle.clone();
        run_for_tenant(
            &state.tenant_shares,
            sessions.tenant.name(),
            bytes.len(),
            move || Ok(handle.ingest(decode_batch(&bytes)?)?),
        )
        .await?
    };
    record(&state, &sessions, &id, &outcome);
    // Acknowledged only once durable (per `storage.fsync`, with a data directory).
    handle.durable(outcome.lsn).await?;
    Ok(if protobuf_answer {
        Protobuf(pb::IngestResponse::from(&outcome)).into_response()
    } else {
        Json(outcome).into_response()
    })
}

/// The bodies the ingest routes take beside JSON (NDJSON only for transitions).
const INGEST_BODIES: Accepts = Accepts {
    ndjson: true,
    protobuf: true,
};

fn record(state: &AppState, sessions: &Sessions, id: &str, outcome: &IngestOutcome) {
    let series = sessions.series(id);
    state.metrics.record_ingest(
        &series,
        outcome.accepted,
        outcome.updates,
        outcome.holds,
        &outcome.tick_seconds,
        &outcome.schedule,
    );
    // A DELETE that raced this request must not leave series behind.
    if sessions.get(id).is_err() {
        state.metrics.remove_session(&series);
    }
}

/// The answer to a fully applied NDJSON stream.
#[derive(Serialize)]
struct NdjsonOutcome {
    accepted: usize,
    step: u64,
    ticks: u64,
    updates: u64,
    holds: u64,
    /// Non-empty lines applied.
    lines: u64,
    schedule: Schedule,
}

/// The error body of a stream that ended at a bad line: our usual `{"error": {code, message,
/// field}}` plus where it stopped, so a client can resume after the applied lines.
#[derive(Serialize)]
struct NdjsonErrorBody {
    error: NdjsonErrorDetail,
}

#[derive(Serialize)]
struct NdjsonErrorDetail {
    code: &'static str,
    message: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    field: Option<String>,
    /// 1-based physical line of the body that failed.
    line: u64,
    /// Non-empty lines before it that were applied (and stay applied).
    applied_lines: u64,
    applied_transitions: usize,
}

struct NdjsonProgress {
    accepted: usize,
    ticks: u64,
    updates: u64,
    holds: u64,
    lines: u64,
    last: Option<IngestOutcome>,
}

/// Read `body` incrementally, apply each line as it completes, stop at the first bad one.
async fn ingest_ndjson(
    state: AppState,
    sessions: Sessions,
    handle: Arc<SessionHandle>,
    body: Body,
) -> Response {
    let limit = state.config.limits.max_body_bytes;
    // A stream may live for hours, but not stall: each line must complete within the idle
    // timeout of the one before it (or of the stream's start), however the bytes trickle in.
    let idle = Duration::from_millis(state.config.server.ndjson_idle_timeout_ms);
    let mut deadline = tokio::time::Instant::now() + idle;
    let mut stream = body.into_data_stream();
    let mut buffer: Vec<u8> = Vec::new();
    let mut line_no: u64 = 0;
    let mut progress = NdjsonProgress {
        accepted: 0,
        ticks: 0,
        updates: 0,
        holds: 0,
        lines: 0,
        last: None,
    };
    let fail = |error: ApiError, line: u64, progress: &NdjsonProgress| -> Response {
        let message = format!(
            "line {line}: {}; {} line(s) before it ({} transitions) were applied and stay applied",
            error.message, progress.lines, progress.accepted
        );
        let body = NdjsonErrorBody {
            error: NdjsonErrorDetail {
                code: error.code,
                message,
                field: error.field,
                line,
                applied_lines: progress.lines,
                applied_transitions: progress.accepted,
            },
        };
        error_response(error.status, body)
    };
    // Every answer, success or a bad line, reports lines as applied: they are durable first.
    let fail = |error: ApiError, line: u64, progress: &NdjsonProgress| {
        let lsn = progress.last.as_ref().map_or(0, |o| o.lsn);
        let handle = handle.clone();
        let response = fail(error, line, progress);
        async move {
            match handle.durable(lsn).await {
                Ok(()) => response,
                Err(error) => ApiError::from(error).into_response(),
            }
        }
    };
    loop {
        let next = tokio::select! {
            next = stream.next() => next,
            () = tokio::time::sleep_until(deadline) => {
                let error = ApiError::new(
                    StatusCode::REQUEST_TIMEOUT,
                    "idle_timeout",
                    format!(
                        "no complete line for {} ms (`server.ndjson_idle_timeout_ms`); resend the \
                         rest of the stream",
                        idle.as_millis()
                    ),
                );
                let mut response = fail(error, line_no + 1, &progress).await;
                response.headers_mut().insert(
                    axum::http::header::CONNECTION,
                    axum::http::HeaderValue::from_static("close"),
                );
                return response;
            }
            () = state.shutdown.wait() => {
                let error = ApiError::new(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "shutting_down",
                    "the server is stopping; resend the rest of the stream",
                );
                return fail(error, line_no + 1, &progress).await;
            }
        };
        let chunk = match next {
            Some(Ok(chunk)) => chunk,
            Some(Err(error)) => {
                let error = ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "bad_body",
                    format!("reading the request body failed: {error}"),
                );
                return fail(error, line_no + 1, &progress).await;
            }
            None => break,
        };
        let scan_from = buffer.len();
        buffer.extend_from_slice(&chunk);
        let mut start = 0;
        let mut search = scan_from;
        while let Some(offset) = buffer[search..].iter().position(|&b| b == b'\n') {
            let end = search + offset;
            line_no += 1;
            let line = &buffer[start..end];
            if line.len() > limit {
                return fail(line_too_long(limit), line_no, &progress).await;
            }
            if let Err(error) = apply_line(&state, &sessions, &handle, line, &mut progress).await {
                return fail(error, line_no, &progress).await;
            }
            deadline = tokio::time::Instant::now() + idle;
            start = end + 1;
            search = start;
        }
        buffer.drain(..start);
        if buffer.len() > limit {
            return fail(line_too_long(limit), line_no + 1, &progress).await;
        }
    }
    if !buffer.is_empty() {
        line_no += 1;
        if let Err(error) = apply_line(&state, &sessions, &handle, &buffer, &mut progress).await {
            return fail(error, line_no, &progress).await;
        }
    }
    if let Err(error) = handle
        .durable(progress.last.as_ref().map_or(0, |o| o.lsn))
        .await
    {
        return ApiError::from(error).into_response();
    }
    let schedule = match progress.last {
        Some(outcome) => outcome.schedule,
        None => handle.schedule(),
    };
    Json(NdjsonOutcome {
        accepted: progress.accepted,
        step: schedule.step,
        ticks: progress.ticks,
        updates: progress.updates,
        holds: progress.holds,
        lines: progress.lines,
        schedule,
    })
    .into_response()
}

fn line_too_long(limit: usize) -> ApiError {
    ApiError::new(
        StatusCode::PAYLOAD_TOO_LARGE,
        "line_too_large",
        format!("NDJSON line longer than `limits.max_body_bytes` ({limit} bytes)"),
    )
}

/// Parse one NDJSON line (a batch, or one transition) and apply it. Blank lines are skipped.
async fn apply_line(
    state: &AppState,
    sessions: &Sessions,
    handle: &Arc<SessionHandle>,
    line: &[u8],
    progress: &mut NdjsonProgress,
) -> Result<(), ApiError> {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    if line.iter().all(u8::is_ascii_whitespace) {
        return Ok(());
    }
    let outcome = {
        let (handle, line) = (handle.clone(), line.to_vec());
        run_for_tenant(
            &state.tenant_shares,
            sessions.tenant.name(),
            line.len(),
            move || Ok(handle.ingest(line_batch(&line)?)?),
        )
        .await?
    };
    record(state, sessions, handle.id(), &outcome);
    progress.accepted += outcome.accepted;
    progress.ticks += outcome.ticks;
    progress.updates += outcome.updates;
    progress.holds += outcome.holds;
    progress.lines += 1;
    progress.last = Some(outcome);
    Ok(())
}

/// A line is a columnar batch when its `r` is an array, decoded straight into the typed
/// columns; otherwise it is one transition (`{t?, s, a, r, s_next}` or the vector form), turned
/// into a batch of one by wrapping every value in a one-element array, so both forms go through
/// the same validation (and name fields as `r[0]`). Both are strict: an object, no key twice.
pub fn line_batch(line: &[u8]) -> Result<TransitionBatch, ApiError> {
    if crate::json::top_level_is_array(line, "r") == Some(true) {
        return Ok(decode::<json_wire::TransitionBatch>(line)?.into());
    }
    let value: Value = decode(line)?;
    let Value::Object(object) = value else {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid_json",
            "an NDJSON line must be a JSON object (a batch or one transition), not an array or \
             a scalar",
        ));
    };
    // A single transition's snapshot is an object, not a column: it is not wrapped.
    let wrapped = object
        .into_iter()
        .map(|(key, value)| {
            if key == "snapshot" {
                (key, value)
            } else {
                (key, Value::Array(vec![value]))
            }
        })
        .collect();
    let batch: json_wire::TransitionBatch =
        crate::json::from_value(Value::Object(wrapped)).map_err(ApiError::from)?;
    Ok(batch.into())
}

/// Record a Q snapshot: `{t?, q: [[..]]}` (B×A) or `{t?, candidates: [[..]]}` (ragged).
#[utoipa::path(post, path = "/v1/sessions/{id}/q-snapshots", tag = "sessions",
    params(("id" = String, Path, description = "session id")),
    request_body(content = json_wire::QSnapshot, description = "`{t?, q: [[..]]}` or `{t?, candidates: [[..]]}`, optional `weights` (one per state, ≥ 0); or a protobuf `QSnapshot` as `application/x-protobuf`", content_type = "application/json"),
    responses(
        (status = 200, description = "`{gap, kink, tick, schedule}`: `tick` is where the gap counts; a `SnapshotResponse` in protobuf when `Accept` asks for `application/x-protobuf`", body = SnapshotOutcome),
        (status = 400, description = "malformed JSON or protobuf"),
        (status = 404, description = "unknown session"),
        (status = 409, description = "a step below the session's step"),
        (status = 415, description = "neither `application/json` nor `application/x-protobuf`"),
        (status = 422, description = "invalid snapshot"),
    ))]
pub async fn post_q_snapshot(
    State(state): State<AppState>,
    sessions: Sessions,
    Path(id): Path<String>,
    request: Request,
) -> Result<Response, ApiError> {
    let handle = sessions.get(&id)?;
    let protobuf_answer = wants_protobuf(request.headers());
    let kind = body_kind(
        request.headers(),
        Accepts {
            ndjson: false,
            protobuf: true,
        },
    )?;
    let bytes = read_body(request).await?;
    // Decoding and the gap under the tenant's share, off the runtime for a large snapshot.
    let outcome = {
        let handle = handle.clone();
        run_for_tenant(
            &state.tenant_shares,
            sessions.tenant.name(),
            bytes.len(),
            move || {
                let snapshot = match kind {
                    BodyKind::Protobuf => {
                        QSnapshot::from(decode_protobuf::<pb::QSnapshot>(&bytes)?)
                    }
                    _ => decode::<json_wire::QSnapshot>(&bytes)?.into(),
                };
                Ok(handle.q_snapshot(snapshot)?)
            },
        )
        .await?
    };
    handle.durable(outcome.lsn).await?;
    let series = sessions.series(&id);
    state.metrics.record_schedule(&series, &outcome.schedule);
    if sessions.get(&id).is_err() {
        state.metrics.remove_session(&series);
    }
    Ok(if protobuf_answer {
        Protobuf(pb::SnapshotResponse::from(&outcome)).into_response()
    } else {
        Json(outcome).into_response()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_single_transition_line_becomes_a_batch_of_one() {
        let batch = line_batch(br#"{"t": 7, "s": 1, "a": 0, "r": 0.5, "s_next": 2}"#).unwrap();
        assert_eq!(batch.t, Some(vec![7]));
        assert_eq!(batch.s, Some(vec![1]));
        assert_eq!(batch.a, Some(crate::online::ActionColumn::Ids(vec![0])));
        assert_eq!(batch.r, vec![0.5]);
        assert_eq!(batch.s_next, Some(vec![2]));
        let vector =
            line_batch(br#"{"key": 3, "a": 1, "r": 1.0, "phi_next": [0.1, 0.2]}"#).unwrap();
        assert_eq!(vector.key, Some(vec![3]));
        assert_eq!(vector.phi_next, Some(vec![vec![0.1, 0.2]]));
    }

    #[test]
    fn a_batch_line_is_read_as_it_is() {
        let batch =
            line_batch(br#"{"s": [1, 2], "a": [0, 1], "r": [0.5, 0.25], "s_next": [2, 3]}"#)
                .unwrap();
        assert_eq!(batch.s, Some(vec![1, 2]));
        assert_eq!(batch.r, vec![0.5, 0.25]);
        assert_eq!(batch.t, None);
    }

    #[test]
    fn a_line_that_is_not_an_object_or_has_a_bad_value_names_the_problem() {
        let error = line_batch(b"[1, 2]").unwrap_err();
        assert_eq!(error.status, StatusCode::UNPROCESSABLE_ENTITY);
        let error = line_batch(br#"{"s": 1, "a": 0, "r": "x", "s_next": 2}"#).unwrap_err();
        assert_eq!(error.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(error.field.as_deref(), Some("r[0]"));
        let error = line_batch(br#"{"s": 1, "r": NaN}"#).unwrap_err();
        assert_eq!(error.status, StatusCode::BAD_REQUEST);
        let error = line_batch(br#"{"s": 1, "a": 0, "r": 1e400, "s_next": 2}"#).unwrap_err();
        assert_eq!(error.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(error.code, "invalid_input");
    }
}
