//! Wiring: the router with its layers, and the server's life cycle. The shared state lives in
//! [`crate::state`], so handlers never import this module.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::routing::get;
use axum::Router;
use tokio::net::TcpListener;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::{DefaultOnResponse, TraceLayer};
use utoipa::OpenApi;
use utoipa_axum::router::OpenApiRouter;

use crate::api;
use crate::api::auth::authenticate;
use crate::api::limits::request_limits;
use crate::config::Config;
use crate::metrics::Metrics;
use crate::online::journal::{Journal, JournalOptions};
use crate::server::ConnectionLimits;
pub use crate::state::{AppState, Shutdown};

#[derive(OpenApi)]
#[openapi(info(
    title = "htsched",
    description = "Drift-aware hyperparameter schedules for RL trainers, and geometry certificates for paths of tabular MDPs."
))]
struct ApiDoc;

/// The full router: every resource, the OpenAPI document generated from the same routes, and
/// the middleware stack.
pub fn router(state: AppState) -> Router {
    let (routes, openapi) = OpenApiRouter::with_openapi(ApiDoc::openapi())
        .merge(api::ops::router())
        .merge(api::sessions::router())
        .merge(api::certificates::router())
        .split_for_parts();
    let mut openapi = openapi;
    api::auth::document(&mut openapi);
    api::limits::document(&mut openapi);
    api::error::document(&mut openapi);
    let openapi = Arc::new(openapi);
    let body_limit = state.config.limits.max_body_bytes;
    routes
        .route(
            "/v1/openapi.json",
            get(move || {
                let openapi = openapi.clone();
                async move { axum::Json(openapi.as_ref().clone()) }
            }),
        )
        // Every answer of the router itself in our error body too: 405 (with `Allow`) and the
        // 404 of a route that does not exist.
        .method_not_allowed_fallback(api::error::method_not_allowed)
        .fallback(api::error::no_route)
        // Innermost first: the per-request bounds, then auth (an unauthenticated request takes
        // no concurrency permit), both inside the metrics layer so their 401/408/503 answers
        // are counted under their route like any other.
        .layer(middleware::from_fn_with_state(
            state.request_limits.clone(),
            request_limits,
        ))
        .layer(middleware::from_fn_with_state(
            state.auth.clone(),
            authenticate,
        ))
        // Outside auth and the limits, so their early refusals close the connection too.
        .layer(middleware::from_fn(api::extract::close_unread_bodies))
        .layer(middleware::from_fn_with_state(
            state.metrics.clone(),
            track_http,
        ))
        // Outermost first: a request id is assigned before the trace span opens, so every log
        // line of a request carries it; it is copied back onto the response; panics become 500s.
        .layer((
            SetRequestIdLayer::x_request_id(MakeRequestUuid),
            TraceLayer::new_for_http()
                .on_response(DefaultOnResponse::new().level(tracing::Level::INFO))
                .make_span_with(|request: &Request| {
                    let route = request
                        .extensions()
                        .get::<MatchedPath>()
                        .map(MatchedPath::as_str)
                        .unwrap_or("unmatched");
                    let request_id = request
                        .headers()
                        .get("x-request-id")
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("-");
                    tracing::info_span!("http", method = %request.method(), route, request_id)
                }),
            PropagateRequestIdLayer::x_request_id(),
            CatchPanicLayer::custom(api::error::panicked),
            DefaultBodyLimit::max(body_limit),
        ))
        .with_state(state)
}

/// Count and time every request under its route template.
async fn track_http(State(metrics): State<Arc<Metrics>>, request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".to_owned());
    let method = request.method().as_str().to_owned();
    let started = Instant::now();
    let response = next.run(request).await;
    metrics
        .http_requests_total
        .with_label_values(&[&route, &method, response.status().as_str()])
        .inc();
    metrics
        .http_request_duration_seconds
        .with_label_values(&[&route])
        .observe(started.elapsed().as_secs_f64());
    response
}

/// A bound, not yet running server.
pub struct Application {
    listener: TcpListener,
    router: Router,
    state: AppState,
}

impl Application {
    /// Bind the configured address (port 0 picks a free one) and build the router.
    pub async fn build(config: Config) -> std::io::Result<Application> {
        // `Config::load` validates too; a config built in code (tests, embedders) is checked here.
        config
            .validate()
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string()))?;
        // faer's rayon pool and tokio share the cores: one setting for the whole process.
        faer::set_global_parallelism(match config.certify.faer_threads {
            0 | 1 => faer::Par::Seq,
            n => faer::Par::rayon(n),
        });
        if let Some(dir) = &config.server.data_dir {
            std::fs::create_dir_all(dir)?;
        }
        let listener = TcpListener::bind(&config.server.bind).await?;
        let state = AppState::new(config);
        open_storage(&state)?;
        Ok(Application {
            listener,
            router: router(state.clone()),
            state,
        })
    }

    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound listener has an address")
    }

    pub fn port(&self) -> u16 {
        self.local_addr().port()
    }

    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// Serve until SIGINT or SIGTERM, then finish in-flight requests.
    pub async fn run_until_stopped(self) -> std::io::Result<()> {
        self.run_until(shutdown_signal()).await
    }

    /// Serve until `signal` resolves, then finish in-flight requests.
    pub async fn run_until(
        self,
        signal: impl Future<Output = ()> + Send + 'static,
    ) -> std::io::Result<()> {
        let addr = self.local_addr();
        // What the service keeps is said before the address: whoever waits for "listening"
        // (a supervisor, a test reading the log) has then read it too.
        tracing::info!("{}", storage_notice(&self.state.config));
        tracing::info!(
            budget_bytes = self.state.sessions.limits().max_total_session_bytes,
            "sessions may reserve this much memory together (`limits.max_total_session_bytes`)"
        );
        tracing::info!(%addr, "htsched listening");
        let state = self.state.clone();
        match auth_notice(&self.state.config, addr) {
            AuthNotice::Warn(message) => tracing::warn!(%addr, "{message}"),
            AuthNotice::Info(message) => tracing::info!(%addr, "{message}"),
        }
        let shutdown = self.state.shutdown.clone();
        let certificates = self.state.certificates.clone();
        let config = &self.state.config;
        if config.limits.session_ttl_ms > 0 {
            tokio::spawn(expire_idle_sessions(self.state.clone()));
        }
        let limits = ConnectionLimits {
            max_connections: config.limits.max_connections,
            header_read_timeout: Duration::from_millis(config.server.header_read_timeout_ms),
            grace: Duration::from_millis(config.server.shutdown_grace_ms),
        };
        let served = crate::server::serve(self.listener, self.router, limits, async move {
            signal.await;
            shutdown.trigger();
            // Running certificates stop at their next checkpoint (well within a second),
            // so `?wait=true` requests answer and the drain is not held up by a job.
            certificates.shutdown();
        })
        .await;
        if let Some(journal) = state.sessions.journal() {
            journal.close();
        }
        served
    }
}

/// With `server.data_dir`: recover the sessions kept there, then log every accepted change to
/// its write-ahead log. Damage found at the log's tail is reported here and in the metrics.
fn open_storage(state: &AppState) -> std::io::Result<()> {
    let Some(dir) = &state.config.server.data_dir else {
        state.metrics.durable.set(0);
        return Ok(());
    };
    let options = JournalOptions {
        fsync: state.config.storage.fsync_policy(),
        snapshot_log_bytes: state.config.storage.snapshot_log_bytes,
    };
    let (_, report) = Journal::open(dir, options, &state.sessions).map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!("recovering the sessions in {}: {e}", dir.display()),
        )
    })?;
    let jobs = state
        .certificates
        .persist_in(&dir.join("certificates"))
        .map_err(|e| {
            std::io::Error::new(
                e.kind(),
                format!("recovering the certificates in {}: {e}", dir.display()),
            )
        })?;
    tracing::info!(
        finished = jobs.finished,
        requeued = jobs.requeued,
        failed = jobs.failed,
        "certificate jobs recovered"
    );
    let m = &state.metrics;
    m.durable.set(1);
    m.recovery_records_replayed_total
        .inc_by(report.records_replayed);
    m.recovery_sessions.set(report.sessions as i64);
    m.recovery_duration_seconds.set(report.seconds);
    m.sessions.set(state.sessions.len() as i64);
    if let Some((segment, damage)) = &report.damage {
        m.recovery_damaged_tails_total.inc();
        m.recovery_dropped_bytes_total.inc_by(damage.dropped_bytes);
        tracing::warn!(
            segment = %segment.display(),
            offset = damage.offset,
            dropped_bytes = damage.dropped_bytes,
            reason = %damage.reason,
            skipped_segments = report.skipped_segments.len(),
            "write-ahead log: a damaged tail was dropped; every record before it was recovered"
        );
    }
    for (tenant, handle) in state.sessions.handles() {
        m.record_schedule(
            &api::auth::series_label(&tenant, handle.id()),
            &handle.schedule(),
        );
    }
    tracing::info!(
        data_dir = %dir.display(),
        sessions = report.sessions,
        from_snapshot = report.from_snapshot,
        records_replayed = report.records_replayed,
        records_skipped = report.records_skipped,
        seconds = report.seconds,
        "sessions recovered"
    );
    Ok(())
}

/// What the startup log says about durability.
pub fn storage_notice(config: &Config) -> String {
    match &config.server.data_dir {
        None => "storage: in memory only (server.data_dir is unset): every session and \
                 certificate is lost when the process exits"
            .into(),
        Some(dir) => {
            let s = &config.storage;
            let fsync = match s.fsync {
                crate::config::FsyncMode::Always => "fsync before every answer".to_owned(),
                crate::config::FsyncMode::Interval => {
                    format!("fsync every {} ms", s.fsync_interval_ms)
                }
                crate::config::FsyncMode::Never => "no fsync".to_owned(),
            };
            format!(
                "storage: durable in {} (write-ahead log, {fsync}; snapshot every {} MiB of log)",
                dir.display(),
                s.snapshot_log_bytes >> 20
            )
        }
    }
}

/// Delete the sessions idle past `limits.session_ttl_ms`, sweeping a few times per TTL (at
/// most every minute), until the server stops.
async fn expire_idle_sessions(state: AppState) {
    let ttl = state.config.limits.session_ttl_ms;
    let every = Duration::from_millis((ttl / 4).clamp(50, 60_000));
    let mut ticks = tokio::time::interval(every);
    ticks.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tokio::select! {
            _ = ticks.tick() => {}
            () = state.shutdown.wait() => return,
        }
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as u64);
        let expired = state.sessions.expire_idle(now, ttl);
        for (tenant, id) in &expired {
            state
                .metrics
                .remove_session(&api::auth::series_label(tenant, id));
            state.metrics.sessions_expired_total.inc();
        }
        if !expired.is_empty() {
            tracing::info!(
                sessions = expired.len(),
                ttl_ms = ttl,
                "idle sessions expired"
            );
        }
    }
}

/// What the startup log says about authentication.
#[derive(Debug, PartialEq)]
pub enum AuthNotice {
    Info(String),
    Warn(String),
}

/// A warning when auth is off on an address other than loopback: anyone who reaches the port
/// can then read, change and delete every session and certificate.
pub fn auth_notice(config: &Config, addr: SocketAddr) -> AuthNotice {
    let auth = &config.auth;
    if auth.enabled {
        AuthNotice::Info(format!(
            "authentication on: {} tenant(s); /metrics is {}",
            auth.tenants.len(),
            match auth.metrics {
                crate::config::MetricsAccess::Open => "open",
                crate::config::MetricsAccess::Token => "token-protected",
            }
        ))
    } else if addr.ip().is_loopback() {
        AuthNotice::Info("authentication off (listening on loopback only)".into())
    } else {
        AuthNotice::Warn(
            "authentication is OFF on a non-loopback address: anyone who reaches this port can              list, read, change and delete every session and certificate; set [auth] enabled =              true with tenants (README, \"Authentication\"), or bind to 127.0.0.1"
                .into(),
        )
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = terminate => {},
    }
    tracing::info!("shutdown signal received; draining in-flight requests");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_startup_log_warns_when_auth_is_off_on_a_non_loopback_address() {
        let mut config = Config::default();
        let addr = |s: &str| s.parse::<SocketAddr>().unwrap();
        assert!(matches!(
            auth_notice(&config, addr("0.0.0.0:8080")),
            AuthNotice::Warn(m) if m.contains("OFF")
        ));
        assert!(matches!(
            auth_notice(&config, addr("[::]:8080")),
            AuthNotice::Warn(_)
        ));
        assert!(matches!(
            auth_notice(&config, addr("127.0.0.1:8080")),
            AuthNotice::Info(_)
        ));
        assert!(matches!(
            auth_notice(&config, addr("[::1]:8080")),
            AuthNotice::Info(_)
        ));
        config.auth.enabled = true;
        assert!(matches!(
            auth_notice(&config, addr("0.0.0.0:8080")),
            AuthNotice::Info(m) if m.contains("authentication on")
        ));
    }
}
