//! The state every handler shares ([`AppState`]) and the shutdown signal of long-lived
//! responses. Its own module so that handlers (`api/`) and start-up (`startup`) depend on it
//! and not on each other.

use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::api::auth::Authenticator;
use crate::api::limits::RequestLimits;
use crate::api::tenant_share::TenantShares;
use crate::certify::jobs::JobQueue;
use crate::certify::Limits;
use crate::config::Config;
use crate::metrics::Metrics;
use crate::online::{SessionStore, StoreLimits};

/// Everything a handler may need. Cheap to clone.
#[derive(Clone)]
pub struct AppState {
    pub config: Arc<Config>,
    pub sessions: Arc<SessionStore>,
    pub metrics: Arc<Metrics>,
    pub certificates: Arc<JobQueue>,
    /// The tenants and their token hashes (`[auth]`).
    pub auth: Arc<Authenticator>,
    /// The concurrency limit and the request body deadline.
    pub request_limits: Arc<RequestLimits>,
    /// Each tenant's share of the cores for ingest work (only with authentication on).
    pub tenant_shares: Arc<TenantShares>,
    /// The latest `/metrics` text and when its rendering began (see `api::ops`).
    pub metrics_render: Arc<tokio::sync::Mutex<Option<(Instant, axum::body::Bytes)>>>,
    pub shutdown: Shutdown,
}

/// Tells long-lived responses (SSE, long-polls, NDJSON streams) that the server is stopping, so
/// a graceful shutdown finishes them instead of waiting on their clients forever.
#[derive(Clone, Default)]
pub struct Shutdown(Arc<tokio::sync::watch::Sender<bool>>);

impl Shutdown {
    pub fn trigger(&self) {
        self.0.send_replace(true);
    }

    /// Resolves once `trigger` has been called (at once if it already was).
    pub async fn wait(&self) {
        let mut receiver = self.0.subscribe();
        let _ = receiver.wait_for(|&stopping| stopping).await;
    }
}

impl AppState {
    pub fn new(config: Config) -> AppState {
        let sessions = SessionStore::new(StoreLimits {
            max_sessions: config.limits.max_sessions,
            max_session_bytes: config.limits.max_session_bytes,
            max_labels: config.limits.max_labels,
            max_label_bytes: config.limits.max_label_bytes,
            max_total_session_bytes: config.limits.total_session_budget(),
        })
        .with_history_len(config.limits.history_len);
        let metrics = Arc::new(Metrics::new(config.metrics.per_session));
        let certificates = JobQueue::new(config.certify.workers, config.certify.queue_capacity)
            .with_keep_finished(config.certify.keep_finished)
            .with_limits(Limits {
                max_solves: config.certify.max_solves,
                max_work: config.certify.max_work,
                max_bytes: config.certify.max_job_bytes,
            });
        certificates.set_observer(metrics.clone());
        AppState {
            metrics,
            sessions: Arc::new(sessions),
            certificates: Arc::new(certificates),
            auth: Arc::new(Authenticator::new(&config.auth)),
            tenant_shares: Arc::new(if config.auth.enabled {
                TenantShares::new(
                    config.auth.tenants.iter().map(|t| t.name.as_str()),
                    config.limits.tenant_parallelism,
                )
            } else {
                TenantShares::unlimited()
            }),
            metrics_render: Arc::default(),
            request_limits: Arc::new(RequestLimits::new(
                config.limits.max_concurrent_requests,
                Duration::from_millis(config.server.request_timeout_ms),
            )),
            shutdown: Shutdown::default(),
            config: Arc::new(config),
        }
    }
}
