//! Certificate jobs, their HTML reports and the ring example (SPEC §2.5).
//!
//! Extract → validate → hand to the bounded pool ([`crate::certify::jobs`]) → map the result.
//! CPU work never runs on the async runtime: parsing and validating the uploaded path,
//! serialising a certificate, rendering a report and building the ring example all go to
//! `spawn_blocking`; certificates themselves run on the pool's own threads.
//!
//! Before a job is queued its size is estimated ([`engine::assess`]: evaluation points, solves,
//! solves × S × A, bytes) and checked against the server's `certify.max_*` limits: over one, the
//! answer is 422 `over_limit` naming the input option to lower in `field` and the limit in the
//! message. `POST /v1/certificates?wait=true` answers 200 with the certificate when the path is
//! small — an estimated cost of at most [`WAIT_COST_LIMIT`] (`Estimate::cost`, about 2 s of one
//! core in a release build) — and it finishes within [`WAIT_TIME_LIMIT`]; otherwise it answers
//! 202 like a plain `POST`.

use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};
use utoipa_axum::{router::OpenApiRouter, routes};

use crate::api::auth::Tenant;
use crate::api::extract::{binary_body, is_binary_path, json_body, Path, Query};
use crate::api::{ApiError, Json};
use crate::certify::jobs::{
    JobError, JobFailure, JobObserver, JobOutcome, JobQueue, JobSnapshot, JobStatus,
};
use crate::certify::report::{self, ReportOptions};
use crate::certify::{self as engine, PathInput, RingRegime};
use crate::metrics::Metrics;
use crate::state::AppState;

/// Largest estimated cost that `?wait=true` waits for: ≈ 2 s of one core in a release build
/// (one cost unit measured at ≈ 0.1 ns, see [`engine::Estimate::cost`]).
pub const WAIT_COST_LIMIT: f64 = 2e10;
/// Longest a `?wait=true` request waits before answering 202 anyway.
pub const WAIT_TIME_LIMIT: Duration = Duration::from_secs(20);
/// Largest ring example served: numbers in its transition tensors, n²·3·k. Past it the JSON
/// would outgrow the default body limit and could not be posted back.
pub const MAX_RING_NUMBERS: usize = 4_000_000;
pub const MAX_RING_STATES: usize = 400;
pub const MAX_RING_KNOTS: usize = engine::ring::MAX_KNOTS;

pub fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::new()
        .routes(routes!(submit_certificate))
        .routes(routes!(get_certificate, delete_certificate))
        .routes(routes!(certificate_report))
        .routes(routes!(ring_example))
}

/// Metrics of SPEC §1.7 fed by the pool.
impl JobObserver for Metrics {
    fn in_flight(&self, jobs: usize) {
        self.certificate_queue_depth.set(jobs as i64);
    }

    fn outcome(&self, outcome: JobOutcome, seconds: Option<f64>) {
        self.certificates_total
            .with_label_values(&[outcome.as_str()])
            .inc();
        if let (JobOutcome::Done | JobOutcome::Failed, Some(seconds)) = (outcome, seconds) {
            self.certificate_duration_seconds.observe(seconds);
        }
    }
}

/// The pool (built in `startup` with the server's metrics and `keep_finished` attached).
fn pool(state: &AppState) -> &Arc<JobQueue> {
    &state.certificates
}

#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct SubmitQuery {
    /// Wait for a small path and answer 200 with the certificate.
    #[serde(default)]
    pub wait: bool,
}

/// The answer to a queued job: where to find it.
#[derive(Serialize, ToSchema)]
pub struct Accepted {
    pub id: String,
    #[schema(value_type = String, example = "queued")]
    pub status: JobStatus,
    pub location: String,
    /// Why a `wait=true` request was answered 202 anyway.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

/// A certificate job as `GET` shows it.
#[derive(Serialize, ToSchema)]
pub struct JobView {
    pub id: String,
    /// `queued`, `running`, `done` or `failed`.
    #[schema(value_type = String, example = "running")]
    pub status: JobStatus,
    /// In [0, 1].
    pub progress: f64,
    /// Unix time in milliseconds.
    pub submitted_ms: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub started_ms: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub finished_ms: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub error: Option<JobFailure>,
    /// The certificate (SPEC §2.3), once done.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub result: Option<SharedCertificate>,
}

/// A certificate shared with the pool, serialised as the certificate itself (serde's `rc`
/// feature would do the same but rebuilds every serde user).
#[derive(Clone, Debug)]
pub struct SharedCertificate(pub Arc<engine::Certificate>);

impl Serialize for SharedCertificate {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.0.as_ref().serialize(serializer)
    }
}

impl From<JobSnapshot> for JobView {
    fn from(job: JobSnapshot) -> Self {
        JobView {
            id: job.id,
            status: job.status,
            progress: job.progress,
            submitted_ms: job.submitted_ms,
            started_ms: job.started_ms,
            finished_ms: job.finished_ms,
            error: job.error,
            result: job.result.map(SharedCertificate),
        }
    }
}

fn location(id: &str) -> String {
    format!("/v1/certificates/{id}")
}

fn job_error(error: JobError) -> ApiError {
    let message = error.to_string();
    match error {
        JobError::QueueFull { .. } => {
            ApiError::new(StatusCode::TOO_MANY_REQUESTS, "queue_full", message)
                .with_field("certify.queue_capacity")
        }
        JobError::ShuttingDown => {
            ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", message)
        }
        JobError::WorkerSpawn { .. } => ApiError::internal(message),
        JobError::Storage { .. } => {
            tracing::error!(%message, "certificate job not queued");
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "storage_unavailable",
                "the job could not be kept in the data directory (see the server log)",
            )
        }
    }
}

fn not_found(id: &str) -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "certificate_not_found",
        format!("no certificate job `{id}` (never submitted, deleted, or dropped after `keep_finished` newer jobs finished)"),
    )
}

fn blocking_failed(error: tokio::task::JoinError) -> ApiError {
    ApiError::internal(format!("blocking task failed: {error}"))
}

/// JSON serialised off the runtime (a certificate can be megabytes).
async fn json_off_runtime<T: Serialize + Send + 'static>(
    status: StatusCode,
    value: T,
) -> Result<Response, ApiError> {
    let bytes = tokio::task::spawn_blocking(move || serde_json::to_vec(&value))
        .await
        .map_err(blocking_failed)?
        .map_err(ApiError::internal)?;
    Ok((
        status,
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        Body::from(bytes),
    )
        .into_response())
}

/// Decode the uploaded path strictly, naming the JSON path of the first error, then
/// validate it with the engine (which names τ, state, action and field); with the engine's
/// estimate of the job's size.
pub fn parse_and_assess(bytes: &[u8]) -> Result<(PathInput, engine::Estimate), ApiError> {
    let input = PathInput::from_json(bytes)?;
    let estimate = engine::assess(&input)?;
    Ok((input, estimate))
}

/// [`parse_and_assess`] for a binary path ([`engine::binary`]): the container is checked, then
/// the same engine validation and estimate as for JSON.
pub fn parse_binary_and_assess(bytes: &[u8]) -> Result<(PathInput, engine::Estimate), ApiError> {
    let input = engine::binary::from_binary(bytes)?;
    let estimate = engine::assess(&input)?;
    Ok((input, estimate))
}

fn accepted(job: &JobSnapshot, note: Option<String>) -> Response {
    let location = location(&job.id);
    let mut response = (
        StatusCode::ACCEPTED,
        Json(Accepted {
            id: job.id.clone(),
            status: job.status,
            location: location.clone(),
            note,
        }),
    )
        .into_response();
    if let Ok(value) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, value);
    }
    response
}

/// A binary path in the OpenAPI document: bytes, not an array of integers.
#[derive(ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)]
pub struct BinaryPath(Vec<u8>);

/// Queue a certificate for a path of tabular MDPs.
///
/// The body is validated before anything is queued. With `wait=true` and a small path (estimated
/// cost ≤ 2e10, about 2 s; see the docs) the answer is 200 with the certificate once it is done.
/// The path comes as JSON or, for large kernels, as a binary path
/// (`application/vnd.htsched.path`, or `application/octet-stream`: a JSON header and raw
/// little-endian arrays, docs/certificates.md "Binary paths"), under its own body limit
/// `certify.max_binary_body_bytes`; both give the same certificate.
#[utoipa::path(
    post,
    path = "/v1/certificates",
    tag = "certificates",
    params(SubmitQuery),
    request_body(
        description = "A path of tabular MDPs (SPEC §2.1): `{gamma, n_states, n_actions, metric?, path, options?}` as JSON, or the same path as a binary path: magic `HTSPATH\\0`, u32 version 1, u32 0, u64 header length, the JSON header (the path with array names for each knot's `rewards` and `transitions`, plus `arrays: [{name, dtype, shape, offset}]`), then the 8-byte-aligned little-endian arrays",
        content(
            (Object = "application/json"),
            (BinaryPath = "application/vnd.htsched.path"),
            (BinaryPath = "application/octet-stream"),
        )
    ),
    responses(
        (status = 202, description = "Queued; poll the Location", body = Accepted),
        (status = 200, description = "`wait=true` on a small path: the certificate", body = Object),
        (status = 400, description = "Malformed JSON, a malformed binary path (`malformed_binary`: bad magic or version, truncated, an array outside the file, misaligned, overlapping or unused), or a bad query"),
        (status = 413, description = "Body above the server's limit: `limits.max_body_bytes` for JSON, `certify.max_binary_body_bytes` for a binary path"),
        (status = 415, description = "Neither JSON nor a binary path"),
        (status = 422, description = "Invalid path (`invalid_input`: the message names τ, state, action and field), or a job over the server's limits (`over_limit`: `field` names the option to lower, the message the `certify.max_solves`, `certify.max_work` or `certify.max_job_bytes` limit)"),
        (status = 429, description = "The certificate pool is full; retry later"),
        (status = 503, description = "The server is shutting down"),
    )
)]
pub async fn submit_certificate(
    State(state): State<AppState>,
    tenant: Tenant,
    Query(query): Query<SubmitQuery>,
    request: Request,
) -> Result<Response, ApiError> {
    let parsed = if is_binary_path(request.headers()) {
        let body = binary_body(request, state.config.certify.max_binary_body_bytes).await?;
        tokio::task::spawn_blocking(move || parse_binary_and_assess(&body)).await
    } else {
        let body = json_body(request).await.map_err(|e| {
            if e.code == "unsupported_media_type" {
                ApiError {
                    message: format!(
                        "{}; a binary path is `{}` or `application/octet-stream`",
                        e.message,
                        engine::binary::MEDIA_TYPE
                    ),
                    ..e
                }
            } else {
                e
            }
        })?;
        tokio::task::spawn_blocking(move || parse_and_assess(&body)).await
    };
    let (input, estimate) = parsed.map_err(blocking_failed)??;
    let queue = pool(&state);
    queue.limits().check(&estimate)?;
    let cost = estimate.cost;
    let job = queue.submit_as(tenant.name(), input).map_err(job_error)?;
    if !query.wait {
        return Ok(accepted(&job, None));
    }
    if cost > WAIT_COST_LIMIT {
        let note = format!(
            "not waited for: estimated cost {cost:.3e} exceeds the wait=true limit {WAIT_COST_LIMIT:.0e}; poll the location"
        );
        return Ok(accepted(&job, Some(note)));
    }
    let Some(done) = queue.subscribe_as(tenant.name(), &job.id) else {
        return Err(not_found(&job.id));
    };
    match tokio::time::timeout(WAIT_TIME_LIMIT, done).await {
        Ok(Ok(finished)) => match (finished.result, finished.error) {
            (Some(certificate), _) => {
                json_off_runtime(StatusCode::OK, SharedCertificate(certificate)).await
            }
            (None, error) => Err(failed_job(&job.id, error)),
        },
        // Deleted by someone else while we waited.
        Ok(Err(_closed)) => Err(not_found(&job.id)),
        Err(_elapsed) => Ok(accepted(
            &job,
            Some(format!(
                "not finished within {} s; poll the location",
                WAIT_TIME_LIMIT.as_secs()
            )),
        )),
    }
}

/// A job that failed while the client waited: its error, with the job named so the client can
/// look it up.
fn failed_job(id: &str, error: Option<JobFailure>) -> ApiError {
    let error = error.unwrap_or(JobFailure {
        code: "internal",
        message: "the job failed without an error".into(),
        field: None,
    });
    match error.code {
        "invalid_input" | "unsupported" | "over_limit" => {
            let code = match error.code {
                "invalid_input" => "invalid_input",
                "unsupported" => "unsupported",
                _ => "over_limit",
            };
            let api = ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, code, error.message);
            match error.field {
                Some(field) => api.with_field(field),
                None => api,
            }
        }
        // stopped by the server's shutdown while the client waited
        "cancelled" => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "cancelled",
            format!("certificate job {id} was cancelled: {}", error.message),
        ),
        _ => ApiError::internal(format!(
            "certificate job {id} failed: {} ({})",
            error.message, error.code
        )),
    }
}

/// A certificate job: status, progress 0–1, timings, and the certificate once done.
#[utoipa::path(
    get,
    path = "/v1/certificates/{id}",
    tag = "certificates",
    params(("id" = String, Path, description = "Job id from the POST")),
    responses(
        (status = 200, body = JobView),
        (status = 404, description = "Unknown job"),
    )
)]
pub async fn get_certificate(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let job = pool(&state)
        .get_as(tenant.name(), &id)
        .ok_or_else(|| not_found(&id))?;
    if job.result.is_some() {
        json_off_runtime(StatusCode::OK, JobView::from(job)).await
    } else {
        Ok(Json(JobView::from(job)).into_response())
    }
}

/// Remove a job. A queued job never runs; a running one is cancelled and its result discarded.
#[utoipa::path(
    delete,
    path = "/v1/certificates/{id}",
    tag = "certificates",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 204, description = "Removed"),
        (status = 404, description = "Unknown job"),
    )
)]
pub async fn delete_certificate(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if pool(&state).delete_as(tenant.name(), &id) {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(not_found(&id))
    }
}

/// The certificate as a self-contained HTML page with SVG figures.
#[utoipa::path(
    get,
    path = "/v1/certificates/{id}/report",
    tag = "certificates",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, description = "HTML report", content_type = "text/html"),
        (status = 404, description = "Unknown job"),
        (status = 409, description = "The job is not done (queued, running or failed)"),
    )
)]
pub async fn certificate_report(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let job = pool(&state)
        .get_as(tenant.name(), &id)
        .ok_or_else(|| not_found(&id))?;
    let certificate = match (job.status, job.result) {
        (JobStatus::Done, Some(certificate)) => certificate,
        (JobStatus::Failed, _) => {
            let reason = job
                .error
                .map(|e| e.message)
                .unwrap_or_else(|| "unknown error".into());
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "certificate_failed",
                format!("certificate job `{id}` failed, so it has no report: {reason}"),
            ));
        }
        (status, _) => {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "certificate_not_done",
                format!(
                    "certificate job `{id}` is {} ({:.0}% done); its report exists once it is done",
                    status.as_str(),
                    job.progress * 100.0
                ),
            ));
        }
    };
    let options: ReportOptions = job.report;
    let html = tokio::task::spawn_blocking(move || report::render_with(&certificate, &options))
        .await
        .map_err(blocking_failed)?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/html; charset=utf-8"),
        )],
        html,
    )
        .into_response())
}

#[derive(Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct RingQuery {
    /// `length`, `curvature` or `kink` (default `kink`).
    #[param(value_type = Option<RingRegimeName>, inline)]
    pub regime: Option<String>,
    /// States on the ring (3–400, default 20).
    #[param(value_type = Option<u32>, minimum = 3, maximum = 400)]
    pub n: Option<String>,
    /// Knots along τ (2–201, default 101; n²·3·k ≤ 4e6).
    #[param(value_type = Option<u32>, minimum = 2, maximum = 201)]
    pub k: Option<String>,
}

// For the document only: the query keeps a `String`, so a bad regime is a 400 naming `regime`.
/// The regime of the ring example.
#[derive(ToSchema)]
#[schema(rename_all = "lowercase")]
#[allow(dead_code)]
pub enum RingRegimeName {
    Length,
    Curvature,
    Kink,
}

fn parse_count(
    value: Option<&str>,
    name: &str,
    default: usize,
    min: usize,
    max: usize,
) -> Result<usize, ApiError> {
    let Some(raw) = value else {
        return Ok(default);
    };
    let n: usize = raw.trim().parse().map_err(|_| {
        ApiError::bad_query(format!(
            "`{name}` must be a whole number from {min} to {max}, got `{raw}`"
        ))
        .with_field(name)
    })?;
    if !(min..=max).contains(&n) {
        return Err(
            ApiError::bad_query(format!("`{name}` must be from {min} to {max}, got {n}"))
                .with_field(name),
        );
    }
    Ok(n)
}

/// Validate the ring example's query: a 400 names the parameter at fault.
pub fn ring_params(query: &RingQuery) -> Result<(RingRegime, usize, usize), ApiError> {
    let regime = match query.regime.as_deref().map(str::trim) {
        None | Some("kink") => RingRegime::Kink,
        Some("length") => RingRegime::Length,
        Some("curvature") => RingRegime::Curvature,
        Some(other) => {
            return Err(ApiError::bad_query(format!(
                "`regime` must be `length`, `curvature` or `kink`, got `{other}`"
            ))
            .with_field("regime"))
        }
    };
    let n = parse_count(query.n.as_deref(), "n", 20, 3, MAX_RING_STATES)?;
    let k = parse_count(query.k.as_deref(), "k", 101, 2, MAX_RING_KNOTS)?;
    let numbers = n.saturating_mul(n).saturating_mul(3).saturating_mul(k);
    if numbers > MAX_RING_NUMBERS {
        return Err(ApiError::bad_query(format!(
            "n = {n} and k = {k} give n²·3·k = {numbers} transition numbers, above the limit of {MAX_RING_NUMBERS}; lower `n` or `k`"
        ))
        .with_field("k"));
    }
    Ok((regime, n, k))
}

/// The paper's ring path (App. F) as an uploadable path JSON.
#[utoipa::path(
    get,
    path = "/v1/examples/ring",
    tag = "certificates",
    params(RingQuery),
    responses(
        (status = 200, description = "A path (SPEC §2.1) ready to POST to /v1/certificates", body = Object),
        (status = 400, description = "A bad parameter, named in `field`"),
    )
)]
pub async fn ring_example(Query(query): Query<RingQuery>) -> Result<Response, ApiError> {
    let (regime, n, k) = ring_params(&query)?;
    let bytes = tokio::task::spawn_blocking(move || {
        let path = engine::ring_example(regime, n, k).map_err(|error| match error {
            // Our own bounds passed, so this is the engine's stricter one: still a bad parameter.
            engine::CertifyError::InvalidInput { field, message } => {
                ApiError::bad_query(format!("`{field}`: {message}")).with_field(field)
            }
            other => ApiError::from(other),
        })?;
        serde_json::to_vec(&path).map_err(ApiError::internal)
    })
    .await
    .map_err(blocking_failed)??;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        Body::from(bytes),
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn query(regime: Option<&str>, n: Option<&str>, k: Option<&str>) -> RingQuery {
        RingQuery {
            regime: regime.map(Into::into),
            n: n.map(Into::into),
            k: k.map(Into::into),
        }
    }

    #[test]
    fn ring_parameters_default_to_the_papers_example() {
        let (regime, n, k) = ring_params(&query(None, None, None)).unwrap();
        assert_eq!((regime, n, k), (RingRegime::Kink, 20, 101));
        let (regime, ..) = ring_params(&query(Some("length"), None, None)).unwrap();
        assert_eq!(regime, RingRegime::Length);
    }

    #[test]
    fn a_bad_ring_parameter_is_refused_by_name() {
        for (q, field) in [
            (query(Some("spiral"), None, None), "regime"),
            (query(None, Some("2"), None), "n"),
            (query(None, Some("twenty"), None), "n"),
            (query(None, None, Some("1")), "k"),
            (query(None, Some("400"), Some("201")), "k"),
            (query(None, None, Some("202")), "k"),
        ] {
            let error = ring_params(&q).unwrap_err();
            assert_eq!(error.status, StatusCode::BAD_REQUEST);
            assert_eq!(error.field.as_deref(), Some(field), "{}", error.message);
        }
    }

    fn parse_path_input(bytes: &[u8]) -> Result<PathInput, ApiError> {
        parse_and_assess(bytes).map(|(input, _)| input)
    }

    #[test]
    fn malformed_json_names_where_it_broke() {
        let error = parse_path_input(br#"{"gamma": 0.9, "n_states": NaN}"#).unwrap_err();
        assert_eq!(error.status, StatusCode::BAD_REQUEST);
        assert_eq!(error.field.as_deref(), Some("n_states"));
        // beyond f64: the 422 `invalid_input` it is on every route
        let error = parse_path_input(br#"{"gamma": 1e400}"#).unwrap_err();
        assert_eq!(
            error.status,
            StatusCode::UNPROCESSABLE_ENTITY,
            "{}",
            error.message
        );
        assert_eq!(error.code, "invalid_input");
        assert_eq!(error.field.as_deref(), Some("gamma"));
        let error = parse_path_input(br#"{"gamma": "high"}"#).unwrap_err();
        assert_eq!(error.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert!(error.message.contains("`gamma`"), "{}", error.message);
    }

    fn one_knot_path(knot: &str) -> String {
        format!(
            r#"{{"gamma": 0.9, "n_states": 2, "n_actions": 1,
                "path": {{"kind": "knots", "knots": [{knot}]}}}}"#
        )
    }

    #[test]
    fn a_type_error_inside_the_tagged_path_is_located_at_the_element() {
        let body = one_knot_path(
            r#"{"tau": 0, "rewards": [[1], ["high"]], "transitions": [[[1, 0]], [[0, 1]]]}"#,
        );
        let error = parse_path_input(body.as_bytes()).unwrap_err();
        assert_eq!(error.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(
            error.field.as_deref(),
            Some("path.knots[0].rewards[1][0]"),
            "{}",
            error.message
        );
        assert!(error.message.contains("expected f64"), "{}", error.message);
    }

    #[test]
    fn a_type_error_inside_the_transitions_is_located_at_the_element() {
        let body = one_knot_path(
            r#"{"tau": 0, "rewards": [[1], [0]], "transitions": [[[1, 0]], [[0, "x"]]]}"#,
        );
        let error = parse_path_input(body.as_bytes()).unwrap_err();
        assert_eq!(
            error.field.as_deref(),
            Some("path.knots[0].transitions[1][0][1]"),
            "{}",
            error.message
        );
    }
}
