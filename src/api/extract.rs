//! The one place where requests are read (issue 9, "one HTTP layer"): the content type, the
//! body under the router's `DefaultBodyLimit`, strict JSON decoding ([`crate::json`]), and the
//! path and query extractors. Every rejection leaves as an [`ApiError`] through the one mapping
//! in `api/error.rs`, so every route classifies the same input the same way:
//!
//! - no `Content-Type`, or another than `application/json` (or `application/*+json`; NDJSON
//!   where a route streams; `application/x-protobuf` on the ingest routes): 415
//!   `unsupported_media_type`;
//! - protobuf that does not decode (a bad wire type, a truncated field): 400
//!   `malformed_protobuf`;
//! - not JSON (syntax, `NaN`, trailing characters): 400 `malformed_json`;
//! - a number outside the f64 range (`1e400`): 422 `invalid_input`;
//! - JSON of the wrong shape (a wrong type, an array where an object is expected, a duplicate
//!   key, an unknown field): 422 `invalid_json`, with `field` the JSON path;
//! - a query string that does not decode (an integer parameter that is not a whole number or is
//!   past `int64`, a parameter given twice): 400 `bad_query`, with `field` the parameter.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;

use crate::api::tenant_share::TenantShares;
use crate::api::ApiError;
use crate::wire::PROTOBUF;

/// A JSON response (the request side is [`decode`], which is strict).
pub struct Json<T>(pub T);

impl<T: serde::Serialize> IntoResponse for Json<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}

/// axum's `Path`, rejected in our error body (an undecodable segment such as `%FF` is a 400
/// `bad_path`).
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct Path<T>(pub T);

/// The query string decoded as `T` (as axum's `Query` does it), refused in our error body: 400
/// `bad_query` with `field` the parameter at fault (`query` when the string as a whole is). Every
/// integer parameter is an [`Int64`], so a value that is not a whole number, or is past the
/// `int64` the document gives, is refused here alike on every route, never in a handler.
pub struct Query<T>(pub T);

impl<T: DeserializeOwned, S: Send + Sync> FromRequestParts<S> for Query<T> {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        _state: &S,
    ) -> Result<Self, ApiError> {
        let query = parts.uri.query().unwrap_or_default();
        let deserializer =
            serde_urlencoded::Deserializer::new(form_urlencoded::parse(query.as_bytes()));
        serde_path_to_error::deserialize(deserializer)
            .map(Query)
            .map_err(|error| {
                let path = error.path().to_string();
                let field = if path == "." {
                    "query".to_owned()
                } else {
                    path
                };
                ApiError::bad_query(format!("Failed to deserialize query string: {error}"))
                    .with_field(field)
            })
    }
}

/// A query integer: a whole number from 0 to `i64::MAX`, the `int64` of the OpenAPI document
/// (declare the field `#[param(value_type = u64)]`). A larger one is refused by name rather than
/// read (Schemathesis found one past `i64::MAX` accepted).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct Int64(pub u64);

impl<'de> serde::Deserialize<'de> for Int64 {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let value = u64::deserialize(d)?;
        if value > i64::MAX as u64 {
            return Err(serde::de::Error::custom(format_args!(
                "must be at most {} (int64), got {value}",
                i64::MAX
            )));
        }
        Ok(Int64(value))
    }
}

/// The content types a body may declare; anything else is a 415.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BodyKind {
    Json,
    Ndjson,
    /// `application/x-protobuf`: a message of `proto/htsched.proto` (ingest routes only).
    Protobuf,
}

/// Which body kinds beside JSON a route takes.
#[derive(Clone, Copy, Debug, Default)]
pub struct Accepts {
    pub ndjson: bool,
    pub protobuf: bool,
}

/// The media type of `headers`, lower-cased and without parameters (`""` when absent).
fn media_type(headers: &HeaderMap) -> String {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase()
}

/// Whether the request declares an NDJSON body (`application/x-ndjson` or `application/jsonl`).
pub fn is_ndjson(headers: &HeaderMap) -> bool {
    matches!(
        media_type(headers).as_str(),
        "application/x-ndjson" | "application/jsonl"
    )
}

/// Check the declared content type: JSON always, NDJSON where the route streams, protobuf where
/// the route decodes it. A missing content type is refused like a wrong one, on every route.
pub fn body_kind(headers: &HeaderMap, accepts: Accepts) -> Result<BodyKind, ApiError> {
    let media = media_type(headers);
    let json = media == "application/json"
        || (media.starts_with("application/") && media.ends_with("+json"));
    if json {
        return Ok(BodyKind::Json);
    }
    if accepts.ndjson && is_ndjson(headers) {
        return Ok(BodyKind::Ndjson);
    }
    if accepts.protobuf && media == PROTOBUF {
        return Ok(BodyKind::Protobuf);
    }
    let expected = match (accepts.ndjson, accepts.protobuf) {
        (true, true) => "`application/json`, `application/x-ndjson` or `application/x-protobuf`",
        (true, false) => "`application/json` or `application/x-ndjson`",
        (false, true) => "`application/json` or `application/x-protobuf`",
        (false, false) => "`application/json`",
    };
    let got = match headers
        .get(header::CONTENT_TYPE)
        .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned())
    {
        None => "none".to_owned(),
        Some(value) => format!("`{value}`"),
    };
    Err(ApiError::new(
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
        format!("expected Content-Type {expected}, got {got}"),
    )
    .with_field("content-type"))
}

/// Read the whole body under the router's `DefaultBodyLimit` (413 `body_too_large` past it).
pub async fn read_body(request: Request) -> Result<Bytes, ApiError> {
    Bytes::from_request(request, &())
        .await
        .map_err(ApiError::from)
}

/// Check the content type (JSON only) and read the body.
pub async fn json_body(request: Request) -> Result<Bytes, ApiError> {
    body_kind(request.headers(), Accepts::default())?;
    read_body(request).await
}

/// Decode `bytes` as the protobuf message `T`: 400 `malformed_protobuf` naming what failed
/// (prost says which message and field, and why: a bad wire type, a truncated varint…).
pub fn decode_protobuf<T: prost::Message + Default>(bytes: &[u8]) -> Result<T, ApiError> {
    T::decode(bytes).map_err(|error| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            "malformed_protobuf",
            format!("the body is not a valid protobuf message: {error}"),
        )
    })
}

/// Whether the client asked for a protobuf answer: `Accept` lists `application/x-protobuf` with
/// a quality above 0 and at least that of any JSON type it lists (`application/json`,
/// `application/*`, `*/*`). JSON otherwise, also when `Accept` names neither.
pub fn wants_protobuf(headers: &HeaderMap) -> bool {
    let mut protobuf: Option<f32> = None;
    let mut json: Option<f32> = None;
    for value in headers.get_all(header::ACCEPT) {
        let Ok(value) = value.to_str() else { continue };
        for item in value.split(',') {
            let mut parts = item.split(';');
            let media = parts.next().unwrap_or("").trim().to_ascii_lowercase();
            let quality = parts
                .filter_map(|p| p.trim().strip_prefix("q="))
                .filter_map(|q| q.trim().parse::<f32>().ok())
                .next()
                .unwrap_or(1.0);
            let slot = match media.as_str() {
                PROTOBUF => &mut protobuf,
                "application/json" | "application/*" | "*/*" => &mut json,
                _ => continue,
            };
            *slot = Some(slot.map_or(quality, |q: f32| q.max(quality)));
        }
    }
    match protobuf {
        Some(p) if p > 0.0 => json.is_none_or(|j| p >= j),
        _ => false,
    }
}

/// A protobuf answer (`Content-Type: application/x-protobuf`).
pub struct Protobuf<T>(pub T);

impl<T: prost::Message> IntoResponse for Protobuf<T> {
    fn into_response(self) -> Response {
        ([(header::CONTENT_TYPE, PROTOBUF)], self.0.encode_to_vec()).into_response()
    }
}

/// Whether the request declares a binary certificate path: `application/vnd.htsched.path`, or
/// `application/octet-stream` (whose bytes must then carry the binary path's magic).
pub fn is_binary_path(headers: &HeaderMap) -> bool {
    matches!(
        media_type(headers).as_str(),
        crate::certify::binary::MEDIA_TYPE | "application/octet-stream"
    )
}

/// Read a binary body under its own limit `max_bytes` (`certify.max_binary_body_bytes`), not
/// the router's JSON limit: a binary path is raw arrays, not text, and the dense benchmark alone
/// is 352 MB. A declared `Content-Length` above the limit is refused before a byte is read;
/// either way 413 `body_too_large` names the limit in `field`.
pub async fn binary_body(request: Request, max_bytes: usize) -> Result<Bytes, ApiError> {
    let too_large = || {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "body_too_large",
            format!(
                "request body is larger than the server's limit for binary paths \
                 (`certify.max_binary_body_bytes` = {max_bytes} bytes)"
            ),
        )
        .with_field("certify.max_binary_body_bytes")
    };
    let declared = request
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok());
    if declared.is_some_and(|n| n > max_bytes as u64) {
        return Err(too_large());
    }
    match axum::body::to_bytes(request.into_body(), max_bytes).await {
        Ok(bytes) => Ok(bytes),
        Err(error) => {
            let mut source: Option<&(dyn std::error::Error + 'static)> = Some(&error);
            while let Some(e) = source {
                if e.is::<http_body_util::LengthLimitError>() {
                    return Err(too_large());
                }
                source = e.source();
            }
            Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "bad_body",
                format!("the request body could not be read: {error}"),
            ))
        }
    }
}

/// Decode `bytes` strictly as `T` (see the module header for the classification).
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    crate::json::from_slice(bytes).map_err(ApiError::from)
}

/// Bodies (or NDJSON lines) above this size are decoded on the blocking pool. Measured
/// (docs/online-api.md): a 4,096-row tabular batch is ~100 KB and costs well over 1 ms of
/// parsing, a handful of rows a few microseconds, for which a thread hop would cost more.
pub const BLOCKING_THRESHOLD_BYTES: usize = 16 * 1024;

/// Run `work` on the blocking pool inside the caller's tracing span.
pub async fn run_blocking<T: Send + 'static>(
    work: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    let span = tracing::Span::current();
    tokio::task::spawn_blocking(move || span.in_scope(work))
        .await
        .map_err(ApiError::internal)?
}

/// Run `work`, the CPU work of an ingest request whose body (or NDJSON line) is `body_len`
/// bytes, under one of `tenant`'s permits (`api::tenant_share`): on the blocking pool above
/// [`BLOCKING_THRESHOLD_BYTES`], inline below it. The permit is released when the work ends,
/// failed or not, and never held while the caller then waits for durability.
pub async fn run_for_tenant<T: Send + 'static>(
    shares: &TenantShares,
    tenant: &str,
    body_len: usize,
    work: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
) -> Result<T, ApiError> {
    let _permit = shares.acquire(tenant).await;
    if body_len > BLOCKING_THRESHOLD_BYTES {
        run_blocking(work).await
    } else {
        work()
    }
}

/// Marks `Connection: close` on the answer to a request whose body was not read to its end: an
/// early refusal (401, 404, 413, 415, 503, an NDJSON stream cut at a bad line) leaves the
/// client's unread bytes on the socket, so the connection cannot be reused; saying so lets the
/// client open a new one instead of finding this one reset.
pub async fn close_unread_bodies(request: Request, next: axum::middleware::Next) -> Response {
    use http_body::Body as _;
    if request.body().is_end_stream() {
        return next.run(request).await;
    }
    let finished = Arc::new(AtomicBool::new(false));
    let (parts, body) = request.into_parts();
    let body = axum::body::Body::new(WatchedBody {
        inner: body,
        finished: Arc::clone(&finished),
    });
    let mut response = next.run(Request::from_parts(parts, body)).await;
    if !finished.load(Ordering::Relaxed) {
        response.headers_mut().insert(
            header::CONNECTION,
            axum::http::HeaderValue::from_static("close"),
        );
    }
    response
}

/// A request body that records whether it was read to its end.
struct WatchedBody {
    inner: axum::body::Body,
    finished: Arc<AtomicBool>,
}

impl http_body::Body for WatchedBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Bytes>, Self::Error>>> {
        let polled = std::pin::Pin::new(&mut self.inner).poll_frame(cx);
        let ended = match &polled {
            std::task::Poll::Ready(None) => true,
            std::task::Poll::Ready(Some(Ok(_))) => self.inner.is_end_stream(),
            _ => false,
        };
        if ended {
            self.finished.store(true, Ordering::Relaxed);
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    struct Params {
        #[serde(default)]
        since: Option<Int64>,
        #[serde(default)]
        flag: bool,
    }

    async fn query(uri: &str) -> Result<Params, ApiError> {
        let request = axum::http::Request::builder().uri(uri).body(()).unwrap();
        let (mut parts, ()) = request.into_parts();
        Query::<Params>::from_request_parts(&mut parts, &())
            .await
            .map(|Query(params)| params)
    }

    #[tokio::test]
    async fn an_integer_parameter_is_bounded_to_int64_and_refused_by_name() {
        let params = query("/x?since=9223372036854775807&flag=true")
            .await
            .unwrap();
        assert_eq!(params.since, Some(Int64(i64::MAX as u64)));
        assert!(params.flag);
        assert_eq!(query("/x").await.unwrap().since, None);
        for value in [
            "9223372036854775808",
            "-1",
            "1.5",
            "ten",
            "99999999999999999999",
        ] {
            let error = query(&format!("/x?since={value}")).await.unwrap_err();
            assert_eq!(error.status, StatusCode::BAD_REQUEST, "{value}");
            assert_eq!(error.code, "bad_query", "{value}");
            assert_eq!(
                error.field.as_deref(),
                Some("since"),
                "{value}: {}",
                error.message
            );
        }
        let error = query("/x?since=1&since=2").await.unwrap_err();
        assert_eq!(
            (error.code, error.field.as_deref()),
            ("bad_query", Some("query"))
        );
    }
}
