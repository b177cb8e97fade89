//! Per-request bounds, applied once to every route (issue 9):
//!
//! - **Concurrency.** At most `limits.max_concurrent_requests` requests are handled at once
//!   (from their headers until their answer starts; an SSE stream's events do not count, a
//!   long-poll's wait and an NDJSON stream do). One more answers 503 `overloaded` with
//!   `Retry-After`, at once, instead of queueing. `/healthz` and `/readyz` are exempt so that
//!   probes answer under any load.
//! - **Request body deadline.** A request body (JSON) must arrive whole within
//!   `server.request_timeout_ms` of the request's headers, however slowly it trickles; past it
//!   the answer is 408 `request_timeout` with `Connection: close`. Only the *reading* is timed:
//!   a request whose body arrived is always processed to the end, so a 408 never hides a
//!   batch that was applied. NDJSON streams have their own idle timeout between lines instead
//!   (`server.ndjson_idle_timeout_ms`, in `api::ingest`).

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use http_body::{Body as HttpBody, Frame, SizeHint};
use tokio::sync::Semaphore;

use crate::api::ApiError;

/// The bounds and the permits of the concurrency limit.
pub struct RequestLimits {
    permits: Arc<Semaphore>,
    max_concurrent: usize,
    body_timeout: Duration,
}

impl RequestLimits {
    pub fn new(max_concurrent: usize, body_timeout: Duration) -> RequestLimits {
        RequestLimits {
            permits: Arc::new(Semaphore::new(max_concurrent.max(1))),
            max_concurrent: max_concurrent.max(1),
            body_timeout,
        }
    }

    /// Requests being handled now.
    pub fn in_flight(&self) -> usize {
        self.max_concurrent - self.permits.available_permits()
    }
}

fn is_probe(path: &str) -> bool {
    matches!(path, "/healthz" | "/readyz")
}

/// The middleware (see the module header).
pub async fn request_limits(
    State(limits): State<Arc<RequestLimits>>,
    request: Request,
    next: Next,
) -> Response {
    let _permit = if is_probe(request.uri().path()) {
        None
    } else {
        match Arc::clone(&limits.permits).try_acquire_owned() {
            Ok(permit) => Some(permit),
            Err(_) => {
                return ApiError::new(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "overloaded",
                    format!(
                        "{} requests are being handled (`limits.max_concurrent_requests`); \
                         retry after the pause in Retry-After",
                        limits.max_concurrent
                    ),
                )
                .into_response();
            }
        }
    };
    // NDJSON streams have their idle timeout; an empty body (most GETs) has nothing to time.
    if crate::api::extract::is_ndjson(request.headers()) || request.body().is_end_stream() {
        return next.run(request).await;
    }
    let timed_out = Arc::new(AtomicBool::new(false));
    let (parts, body) = request.into_parts();
    let body = Body::new(DeadlineBody {
        inner: body,
        deadline: Box::pin(tokio::time::sleep(limits.body_timeout)),
        timed_out: Arc::clone(&timed_out),
    });
    let response = next.run(Request::from_parts(parts, body)).await;
    if timed_out.load(Ordering::Relaxed) {
        // Whatever the handler made of the broken body, the cause is the deadline.
        let mut response = ApiError::new(
            StatusCode::REQUEST_TIMEOUT,
            "request_timeout",
            format!(
                "the request body did not arrive within {} ms (`server.request_timeout_ms`); \
                 nothing was applied",
                limits.body_timeout.as_millis()
            ),
        )
        .into_response();
        response
            .headers_mut()
            .insert(header::CONNECTION, HeaderValue::from_static("close"));
        return response;
    }
    response
}

/// The body has not arrived within its deadline.
#[derive(Debug, thiserror::Error)]
#[error("the request body did not arrive within the server's request timeout")]
pub struct BodyTimedOut;

/// A request body that fails once its deadline passes (a total deadline, not one per frame: a
/// body trickling one byte at a time is cut off as surely as a stalled one).
struct DeadlineBody {
    inner: Body,
    deadline: Pin<Box<tokio::time::Sleep>>,
    timed_out: Arc<AtomicBool>,
}

impl HttpBody for DeadlineBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        if let Poll::Ready(frame) = Pin::new(&mut self.inner).poll_frame(cx) {
            return Poll::Ready(frame);
        }
        if self.deadline.as_mut().poll(cx).is_ready() {
            self.timed_out.store(true, Ordering::Relaxed);
            return Poll::Ready(Some(Err(axum::Error::new(BodyTimedOut))));
        }
        Poll::Pending
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// Describe the bounds in the OpenAPI document: every operation but the probes may answer 503
/// `overloaded` (with `Retry-After`), and every one that takes a body 408 `request_timeout`.
pub fn document(openapi: &mut utoipa::openapi::OpenApi) {
    use utoipa::openapi::{RefOr, ResponseBuilder};
    let response = |text: &str| RefOr::T(ResponseBuilder::new().description(text).build());
    for (path, item) in openapi.paths.paths.iter_mut() {
        if is_probe(path) {
            continue;
        }
        for (operation, has_body) in [
            (&mut item.get, false),
            (&mut item.delete, false),
            (&mut item.post, true),
            (&mut item.put, true),
        ] {
            let Some(operation) = operation else { continue };
            let responses = &mut operation.responses.responses;
            responses.entry("503".into()).or_insert_with(|| {
                response(
                    "`overloaded`: `limits.max_concurrent_requests` requests are in flight \
                     (or the server is stopping); retry after `Retry-After` seconds",
                )
            });
            if has_body {
                responses.entry("408".into()).or_insert_with(|| {
                    response(
                        "`request_timeout`: the body did not arrive within \
                         `server.request_timeout_ms` (an NDJSON stream: `idle_timeout`, no line \
                         within `server.ndjson_idle_timeout_ms`); nothing of it was applied",
                    )
                });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body_util::BodyExt;

    #[tokio::test]
    async fn a_body_that_has_arrived_passes_and_a_stalled_one_fails_at_its_deadline() {
        let flag = Arc::new(AtomicBool::new(false));
        let whole = DeadlineBody {
            inner: Body::from("{}"),
            deadline: Box::pin(tokio::time::sleep(Duration::from_millis(50))),
            timed_out: Arc::clone(&flag),
        };
        assert_eq!(whole.collect().await.unwrap().to_bytes(), "{}");
        assert!(!flag.load(Ordering::Relaxed));

        let stalled = DeadlineBody {
            inner: Body::from_stream(futures::stream::pending::<Result<Bytes, std::io::Error>>()),
            deadline: Box::pin(tokio::time::sleep(Duration::from_millis(50))),
            timed_out: Arc::clone(&flag),
        };
        let started = std::time::Instant::now();
        assert!(stalled.collect().await.is_err());
        assert!(flag.load(Ordering::Relaxed));
        assert!(started.elapsed() >= Duration::from_millis(50));
    }
}
