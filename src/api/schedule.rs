//! Reading the schedule (SPEC §1.6): the current schedule with an optional long-poll, a
//! Server-Sent Events stream of every applied update, and the per-tick history as JSON or CSV.
//!
//! Waiting requests hold only the session's `watch` receiver, never the session handle, so a
//! DELETE drops the sender and wakes them; a periodic existence check backs that up.

use std::convert::Infallible;
use std::fmt::Write as _;
use std::time::Duration;

use axum::extract::State;
use axum::http::{header, Method, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures::StreamExt;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::api::auth::Sessions;
use crate::api::extract::{Int64, Path, Query};
use crate::api::{ApiError, Json};
use crate::online::{HistoryEntry, Schedule};
use crate::state::AppState;

/// How often a waiting stream re-checks that its session still exists.
const LIVENESS_CHECK: Duration = Duration::from_millis(500);

/// Long-poll parameters of `GET /v1/sessions/{id}/schedule`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ScheduleQuery {
    /// Answer only once the schedule's `version` is greater than this (or at the timeout).
    #[param(value_type = Option<u64>)]
    pub after_version: Option<Int64>,
    /// How long to wait, in ms; capped at `server.max_long_poll_ms`. Default with
    /// `after_version`: the cap.
    #[param(value_type = Option<u64>)]
    pub wait_ms: Option<Int64>,
}

/// The current schedule; with `after_version=N` wait until a version > N exists or `wait_ms`
/// elapses (then answer the current schedule; the client compares `version`).
#[utoipa::path(get, path = "/v1/sessions/{id}/schedule", tag = "sessions",
    params(("id" = String, Path, description = "session id"), ScheduleQuery),
    responses(
        (status = 200, description = "the schedule object `{version, step, next_tick, eta, nu, lambda, depth, budget, multipliers, proxies, geometric_load, regime, warming_up, gap_age}`", body = Schedule),
        (status = 400, description = "bad query"),
        (status = 404, description = "unknown session (or deleted while waiting)"),
    ))]
pub async fn get_schedule(
    State(state): State<AppState>,
    sessions: Sessions,
    Path(id): Path<String>,
    Query(query): Query<ScheduleQuery>,
) -> Result<Json<Schedule>, ApiError> {
    let handle = sessions.get(&id)?;
    let after_version = query.after_version.map(|v| v.0);
    let wait_ms = query.wait_ms.map(|v| v.0);
    let Some(after) = after_version else {
        return Ok(Json(handle.schedule()));
    };
    let mut receiver = handle.subscribe();
    let current = handle.schedule();
    if current.version > after {
        return Ok(Json(current));
    }
    drop(handle);
    let cap = state.config.server.max_long_poll_ms;
    let wait = Duration::from_millis(wait_ms.unwrap_or(cap).min(cap));
    let deadline = tokio::time::Instant::now() + wait;
    loop {
        let check = tokio::time::sleep(LIVENESS_CHECK.min(wait));
        tokio::select! {
            changed = receiver.wait_for(|s| s.version > after) => {
                if changed.is_err() {
                    return Err(gone(&id));
                }
                break;
            }
            () = tokio::time::sleep_until(deadline) => break,
            () = state.shutdown.wait() => break,
            () = check => {
                if sessions.get(&id).is_err() {
                    return Err(gone(&id));
                }
            }
        }
    }
    // Answer from the session itself so `step` is current, not the value last broadcast.
    Ok(Json(sessions.get(&id).map_err(|_| gone(&id))?.schedule()))
}

fn gone(id: &str) -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "session_not_found",
        format!("session `{id}` not found (deleted while waiting)"),
    )
}

/// Server-Sent Events: one `schedule` event per applied update (id = version), the current
/// schedule first; the stream ends when the session is deleted. A `HEAD` answers the
/// stream's headers with `Content-Length: 0` (axum routes `HEAD` to this `GET` handler; without
/// a length, a client that reads the answer's body waited on the endless stream).
#[utoipa::path(get, path = "/v1/sessions/{id}/schedule/stream", tag = "sessions",
    params(("id" = String, Path, description = "session id")),
    responses(
        (status = 200, description = "`text/event-stream` of `schedule` events", content_type = "text/event-stream"),
        (status = 404, description = "unknown session"),
    ))]
pub async fn schedule_stream(
    State(state): State<AppState>,
    method: Method,
    sessions: Sessions,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let handle = sessions.get(&id)?;
    if method == Method::HEAD {
        return Ok((
            [
                (header::CONTENT_TYPE, "text/event-stream"),
                (header::CACHE_CONTROL, "no-cache"),
            ],
            axum::body::Body::empty(),
        )
            .into_response());
    }
    let mut receiver = handle.subscribe();
    receiver.borrow_and_update();
    let first = handle.schedule();
    drop(handle);
    struct Cursor {
        receiver: tokio::sync::watch::Receiver<Schedule>,
        first: Option<Schedule>,
        last_version: Option<u64>,
    }
    let cursor = Cursor {
        receiver,
        first: Some(first),
        last_version: None,
    };
    let stream = futures::stream::unfold(cursor, move |mut cursor| {
        let sessions = sessions.clone();
        let id = id.clone();
        async move {
            if let Some(first) = cursor.first.take() {
                cursor.last_version = Some(first.version);
                return Some((Ok::<Event, Infallible>(schedule_event(&first)), cursor));
            }
            loop {
                tokio::select! {
                    changed = cursor.receiver.changed() => {
                        changed.ok()?;
                        let schedule = cursor.receiver.borrow_and_update().clone();
                        // The same version twice (a re-broadcast without an update) is not news.
                        if cursor.last_version == Some(schedule.version) {
                            continue;
                        }
                        cursor.last_version = Some(schedule.version);
                        return Some((Ok(schedule_event(&schedule)), cursor));
                    }
                    () = tokio::time::sleep(LIVENESS_CHECK) => {
                        sessions.get(&id).ok()?;
                    }
                }
            }
        }
    });
    // The stream ends when the server stops, so a graceful shutdown does not wait on it.
    let shutdown = state.shutdown.clone();
    let stream = stream.take_until(async move { shutdown.wait().await });
    Ok(Sse::new(stream)
        .keep_alive(KeepAlive::default())
        .into_response())
}

fn schedule_event(schedule: &Schedule) -> Event {
    let data = serde_json::to_string(schedule).expect("a schedule serialises");
    Event::default()
        .event("schedule")
        .id(schedule.version.to_string())
        .data(data)
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct HistoryQuery {
    /// `json` (default) or `csv`.
    #[param(value_type = Option<HistoryFormat>, inline)]
    pub format: Option<String>,
}

// For the document only: the query keeps a `String`, so an unknown format is a 400 naming
// `format` rather than a generic query error.
/// `json` (default) or `csv`.
#[derive(ToSchema)]
#[schema(rename_all = "lowercase")]
#[allow(dead_code)]
pub enum HistoryFormat {
    Json,
    Csv,
}

/// `GET /v1/sessions/{id}/history` as JSON.
#[derive(Serialize, ToSchema)]
pub struct HistoryResponse {
    pub id: String,
    pub entries: Vec<HistoryEntry>,
}

/// The per-tick history (bounded ring, oldest first): JSON `{id, entries}` or `?format=csv`.
#[utoipa::path(get, path = "/v1/sessions/{id}/history", tag = "sessions",
    params(("id" = String, Path, description = "session id"), HistoryQuery),
    responses(
        (status = 200, description = "JSON `{id, entries: [schedule + {tick, applied}]}` (default), or with `format=csv` CSV, one row per tick, header first",
            content(
                (HistoryResponse = "application/json"),
                (String = "text/csv"),
            )),
        (status = 400, description = "unknown format"),
        (status = 404, description = "unknown session"),
    ))]
pub async fn get_history(
    sessions: Sessions,
    Path(id): Path<String>,
    Query(query): Query<HistoryQuery>,
) -> Result<Response, ApiError> {
    let handle = sessions.get(&id)?;
    match query.format.as_deref().unwrap_or("json") {
        "json" => Ok(Json(HistoryResponse {
            id,
            entries: handle.history(),
        })
        .into_response()),
        "csv" => Ok((
            [(header::CONTENT_TYPE, "text/csv; charset=utf-8")],
            history_csv(&handle.history()),
        )
            .into_response()),
        other => Err(ApiError::bad_query(format!(
            "unknown history format `{other}` (expected `json` or `csv`)"
        ))
        .with_field("format")),
    }
}

/// The CSV header: one flat column per scalar of a history entry.
pub const HISTORY_CSV_HEADER: [&str; 26] = [
    "tick",
    "applied",
    "version",
    "step",
    "next_tick",
    "eta",
    "nu",
    "lambda",
    "depth",
    "budget",
    "multiplier_eta",
    "multiplier_nu",
    "multiplier_lambda",
    "raw_dr",
    "raw_dp",
    "raw_pl",
    "raw_curv",
    "raw_gap",
    "raw_kink",
    "smoothed_pl",
    "smoothed_curv",
    "smoothed_kink",
    "geometric_load",
    "regime",
    "warming_up",
    "gap_age",
];

/// Render entries as CSV: a header row, then one row per tick; null is an empty cell. Floats use
/// Rust's shortest round-trip form, so parsing a cell gives back the exact value.
pub fn history_csv(entries: &[HistoryEntry]) -> String {
    fn opt<T: std::fmt::Display>(value: Option<T>) -> String {
        value.map(|v| v.to_string()).unwrap_or_default()
    }
    let mut out = HISTORY_CSV_HEADER.join(",");
    out.push('\n');
    for entry in entries {
        let s = &entry.schedule;
        let raw = &s.proxies.raw;
        let smoothed = &s.proxies.smoothed;
        let cells = [
            entry.tick.to_string(),
            entry.applied.to_string(),
            s.version.to_string(),
            s.step.to_string(),
            s.next_tick.to_string(),
            s.eta.to_string(),
            s.nu.to_string(),
            s.lambda.to_string(),
            s.depth.to_string(),
            s.budget.to_string(),
            s.multipliers.eta.to_string(),
            s.multipliers.nu.to_string(),
            s.multipliers.lambda.to_string(),
            opt(raw.dr),
            opt(raw.dp),
            opt(raw.pl),
            opt(raw.curv),
            opt(raw.gap),
            raw.kink.to_string(),
            smoothed.pl.to_string(),
            smoothed.curv.to_string(),
            smoothed.kink.to_string(),
            s.geometric_load.to_string(),
            // `length+kink` needs no quoting: no comma, quote or newline.
            s.regime.as_str().to_owned(),
            s.warming_up.to_string(),
            opt(s.gap_age),
        ];
        let _ = write!(out, "{}", cells.join(","));
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::online::{Multipliers, ProxyReport, RawProxies, Regime, SmoothedProxies};

    #[test]
    fn a_csv_row_has_one_cell_per_header_column_and_null_as_empty() {
        let schedule = Schedule {
            version: 2,
            step: 1000,
            next_tick: 2000,
            eta: 2.5e-4,
            nu: 5e-3,
            lambda: 1.2e-4,
            depth: 10,
            budget: 70,
            multipliers: Multipliers {
                eta: 0.8,
                nu: 1.0,
                lambda: 1.2,
            },
            proxies: ProxyReport {
                raw: RawProxies {
                    dr: Some(0.2),
                    dp: Some(0.0),
                    pl: Some(0.2),
                    curv: None,
                    gap: None,
                    kink: 0.0,
                },
                smoothed: SmoothedProxies {
                    pl: 0.19,
                    curv: 0.0,
                    kink: 0.0,
                },
                drift: Default::default(),
            },
            geometric_load: 1900.0,
            regime: Regime::LengthKink,
            warming_up: false,
            gap_age: None,
        };
        let entry = HistoryEntry {
            tick: 1000,
            applied: true,
            schedule,
        };
        let csv = history_csv(&[entry]);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 2);
        let cells: Vec<&str> = lines[1].split(',').collect();
        assert_eq!(cells.len(), HISTORY_CSV_HEADER.len());
        let cell = |name: &str| cells[HISTORY_CSV_HEADER.iter().position(|h| *h == name).unwrap()];
        assert_eq!(cell("tick"), "1000");
        assert_eq!(cell("applied"), "true");
        assert_eq!(cell("eta").parse::<f64>().unwrap(), 2.5e-4);
        assert_eq!(cell("raw_curv"), "");
        assert_eq!(cell("raw_gap"), "");
        assert_eq!(cell("gap_age"), "");
        assert_eq!(cell("regime"), "length+kink");
    }
}
