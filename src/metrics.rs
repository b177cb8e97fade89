//! Prometheus metrics of SPEC §1.7 (prefix `htsched_`). One `Metrics` owns a private registry
//! and registers every family in its constructor; nothing uses the global default registry.
//! Route labels are route templates (`/v1/sessions/{id}`), never raw URIs.

use prometheus::{
    Encoder, Histogram, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, Opts, Registry,
    TextEncoder,
};
use prometheus::{GaugeVec, IntCounter};

use crate::online::Schedule;

pub struct Metrics {
    registry: Registry,
    per_session: bool,
    // per session (label `session`)
    proxy: GaugeVec,
    schedule: GaugeVec,
    geometric_load: GaugeVec,
    schedule_updates_total: IntCounterVec,
    hysteresis_holds_total: IntCounterVec,
    transitions_total: IntCounterVec,
    // service-wide
    pub sessions: IntGauge,
    /// Bytes the live sessions reserve against `limits.max_total_session_bytes`, and that budget.
    pub session_reserved_bytes: IntGauge,
    pub session_budget_bytes: IntGauge,
    pub http_requests_total: IntCounterVec,
    pub http_request_duration_seconds: HistogramVec,
    pub ingest_batch_size: Histogram,
    pub tick_duration_seconds: Histogram,
    pub certificates_total: IntCounterVec,
    pub certificate_duration_seconds: Histogram,
    pub certificate_queue_depth: IntGauge,
    /// Transitions ingested over all sessions (kept even with per-session series off).
    pub transitions_all_total: IntCounter,
    /// Sessions deleted by `limits.session_ttl_ms`.
    pub sessions_expired_total: IntCounter,
    // durability (set once at start-up from the recovery report)
    /// 1 when sessions are kept in a write-ahead log under `server.data_dir`, 0 in memory only.
    pub durable: IntGauge,
    pub recovery_records_replayed_total: IntCounter,
    pub recovery_sessions: IntGauge,
    pub recovery_duration_seconds: prometheus::Gauge,
    /// Damaged log tails (torn or corrupt) found and dropped at start-up.
    pub recovery_damaged_tails_total: IntCounter,
    pub recovery_dropped_bytes_total: IntCounter,
}

/// The `(proxy, stage)` label pairs of the per-session `proxy` gauge.
const PROXY_SERIES: [(&str, &str); 10] = [
    ("pl", "raw"),
    ("curv", "raw"),
    ("kink", "raw"),
    ("gap", "raw"),
    ("pl", "smoothed"),
    ("curv", "smoothed"),
    ("kink", "smoothed"),
    // The tracking signal (docs/tracking.md): drift evidence in null standard deviations, and
    // 1 while the dead band has been left.
    ("drift_z", "raw"),
    ("drift_z", "smoothed"),
    ("drift_detected", "smoothed"),
];

/// The `param` labels of the per-session `schedule` gauge, in `record_schedule`'s order.
const SCHEDULE_PARAMS: [&str; 5] = ["eta", "nu", "lambda", "depth", "budget"];

fn opts(name: &str, help: &str) -> Opts {
    Opts::new(name, help).namespace("htsched")
}

fn hopts(name: &str, help: &str, buckets: Vec<f64>) -> HistogramOpts {
    HistogramOpts::new(name, help)
        .namespace("htsched")
        .buckets(buckets)
}

impl Metrics {
    pub fn new(per_session: bool) -> Metrics {
        let registry = Registry::new();
        macro_rules! reg {
            ($metric:expr) => {{
                let metric = $metric.expect("metric definition is valid");
                registry
                    .register(Box::new(metric.clone()))
                    .expect("metric names are unique");
                metric
            }};
        }
        let session = &["session"];
        Metrics {
            per_session,
            proxy: reg!(GaugeVec::new(
                opts(
                    "proxy",
                    "Drift proxies at the latest tick, raw and smoothed."
                ),
                &["session", "proxy", "stage"]
            )),
            schedule: reg!(GaugeVec::new(
                opts("schedule", "Current schedule parameters."),
                &["session", "param"]
            )),
            geometric_load: reg!(GaugeVec::new(
                opts(
                    "geometric_load",
                    "PL/(1-g)^2 + Curv/(1-g)^3 + Kink/max(gap,delta) of the smoothed proxies."
                ),
                session
            )),
            schedule_updates_total: reg!(IntCounterVec::new(
                opts("schedule_updates_total", "Ticks that changed the schedule."),
                session
            )),
            hysteresis_holds_total: reg!(IntCounterVec::new(
                opts(
                    "hysteresis_holds_total",
                    "Ticks whose schedule was held by hysteresis."
                ),
                session
            )),
            transitions_total: reg!(IntCounterVec::new(
                opts("transitions_total", "Transitions accepted per session."),
                session
            )),
            sessions: reg!(IntGauge::with_opts(opts("sessions", "Live sessions."))),
            session_reserved_bytes: reg!(IntGauge::with_opts(opts(
                "session_reserved_bytes",
                "Bytes the live sessions reserve (full windows, full history ring, labels)."
            ))),
            session_budget_bytes: reg!(IntGauge::with_opts(opts(
                "session_budget_bytes",
                "limits.max_total_session_bytes as resolved: what all sessions may reserve."
            ))),
            http_requests_total: reg!(IntCounterVec::new(
                opts("http_requests_total", "HTTP requests by route template."),
                &["route", "method", "status"]
            )),
            http_request_duration_seconds: reg!(HistogramVec::new(
                hopts(
                    "http_request_duration_seconds",
                    "HTTP request latency by route template.",
                    prometheus::exponential_buckets(0.0001, 2.0, 18).expect("valid buckets")
                ),
                &["route"]
            )),
            ingest_batch_size: reg!(Histogram::with_opts(hopts(
                "ingest_batch_size",
                "Transitions per accepted batch or NDJSON line.",
                prometheus::exponential_buckets(1.0, 4.0, 12).expect("valid buckets")
            ))),
            tick_duration_seconds: reg!(Histogram::with_opts(hopts(
                "tick_duration_seconds",
                "Wall time of one proxy evaluation at a tick.",
                prometheus::exponential_buckets(0.000001, 2.0, 24).expect("valid buckets")
            ))),
            certificates_total: reg!(IntCounterVec::new(
                opts("certificates_total", "Certificate jobs by final status."),
                &["status"]
            )),
            certificate_duration_seconds: reg!(Histogram::with_opts(hopts(
                "certificate_duration_seconds",
                "Wall time of one certificate computation.",
                prometheus::exponential_buckets(0.001, 2.0, 20).expect("valid buckets")
            ))),
            certificate_queue_depth: reg!(IntGauge::with_opts(opts(
                "certificate_queue_depth",
                "Certificate jobs queued or running."
            ))),
            transitions_all_total: reg!(IntCounter::with_opts(opts(
                "transitions_all_total",
                "Transitions accepted over all sessions."
            ))),
            sessions_expired_total: reg!(IntCounter::with_opts(opts(
                "sessions_expired_total",
                "Sessions deleted after limits.session_ttl_ms without an accepted request."
            ))),
            durable: reg!(IntGauge::with_opts(opts(
                "durable",
                "1 when sessions are kept in a write-ahead log under server.data_dir, 0 in memory only."
            ))),
            recovery_records_replayed_total: reg!(IntCounter::with_opts(opts(
                "recovery_records_replayed_total",
                "Write-ahead log records replayed at start-up."
            ))),
            recovery_sessions: reg!(IntGauge::with_opts(opts(
                "recovery_sessions",
                "Sessions recovered at start-up."
            ))),
            recovery_duration_seconds: reg!(prometheus::Gauge::with_opts(opts(
                "recovery_duration_seconds",
                "Wall time of the start-up recovery (snapshot, log replay, fresh snapshot)."
            ))),
            recovery_damaged_tails_total: reg!(IntCounter::with_opts(opts(
                "recovery_damaged_tails_total",
                "Torn or corrupt write-ahead log tails found and dropped at start-up."
            ))),
            recovery_dropped_bytes_total: reg!(IntCounter::with_opts(opts(
                "recovery_dropped_bytes_total",
                "Bytes of damaged write-ahead log tail dropped at start-up."
            ))),
            registry,
        }
    }

    /// Record an accepted batch: per-session counters and the current schedule.
    pub fn record_ingest(
        &self,
        session: &str,
        accepted: usize,
        updates: u64,
        holds: u64,
        tick_seconds: &[f64],
        schedule: &Schedule,
    ) {
        self.ingest_batch_size.observe(accepted as f64);
        self.transitions_all_total.inc_by(accepted as u64);
        for &seconds in tick_seconds {
            self.tick_duration_seconds.observe(seconds);
        }
        if self.per_session {
            self.transitions_total
                .with_label_values(&[session])
                .inc_by(accepted as u64);
            self.schedule_updates_total
                .with_label_values(&[session])
                .inc_by(updates);
            self.hysteresis_holds_total
                .with_label_values(&[session])
                .inc_by(holds);
        }
        self.record_schedule(session, schedule);
    }

    /// Set the per-session gauges from a schedule object.
    pub fn record_schedule(&self, session: &str, schedule: &Schedule) {
        if !self.per_session {
            return;
        }
        let raw = &schedule.proxies.raw;
        let smoothed = &schedule.proxies.smoothed;
        // An undefined raw proxy is exported as NaN, which Prometheus shows as a gap.
        let set = |proxy: &str, stage: &str, value: Option<f64>| {
            self.proxy
                .with_label_values(&[session, proxy, stage])
                .set(value.unwrap_or(f64::NAN));
        };
        set("pl", "raw", raw.pl);
        set("curv", "raw", raw.curv);
        set("kink", "raw", Some(raw.kink));
        set("gap", "raw", raw.gap);
        set("pl", "smoothed", Some(smoothed.pl));
        set("curv", "smoothed", Some(smoothed.curv));
        set("kink", "smoothed", Some(smoothed.kink));
        let drift = &schedule.proxies.drift;
        set("drift_z", "raw", drift.z);
        set("drift_z", "smoothed", Some(drift.smoothed_z));
        set(
            "drift_detected",
            "smoothed",
            Some(f64::from(u8::from(drift.detected))),
        );
        let values = [
            schedule.eta,
            schedule.nu,
            schedule.lambda,
            f64::from(schedule.depth),
            f64::from(schedule.budget),
        ];
        for (param, value) in SCHEDULE_PARAMS.into_iter().zip(values) {
            self.schedule
                .with_label_values(&[session, param])
                .set(value);
        }
        self.geometric_load
            .with_label_values(&[session])
            .set(schedule.geometric_load);
    }

    /// Drop every series of a deleted session (the label combinations `record_*` creates).
    pub fn remove_session(&self, session: &str) {
        for (proxy, stage) in PROXY_SERIES {
            let _ = self.proxy.remove_label_values(&[session, proxy, stage]);
        }
        for param in SCHEDULE_PARAMS {
            let _ = self.schedule.remove_label_values(&[session, param]);
        }
        let _ = self.geometric_load.remove_label_values(&[session]);
        let _ = self.schedule_updates_total.remove_label_values(&[session]);
        let _ = self.hysteresis_holds_total.remove_label_values(&[session]);
        let _ = self.transitions_total.remove_label_values(&[session]);
    }

    /// The Prometheus text exposition of every family.
    pub fn encode(&self) -> String {
        self.encode_sessions(|_| true)
    }

    /// [`Metrics::encode`] keeping only the per-session series whose `session` label passes
    /// `keep` (a tenant's own sessions); service-wide series are always kept.
    pub fn encode_sessions(&self, keep: impl Fn(&str) -> bool) -> String {
        let mut families = self.registry.gather();
        for family in &mut families {
            family.mut_metric().retain(|metric| {
                metric
                    .get_label()
                    .iter()
                    .find(|label| label.name() == "session")
                    .is_none_or(|label| keep(label.value()))
            });
        }
        // the text encoder refuses a family without a series
        families.retain(|family| !family.get_metric().is_empty());
        let mut buffer = Vec::new();
        TextEncoder::new()
            .encode(&families, &mut buffer)
            .expect("text encoding of gathered metrics cannot fail");
        String::from_utf8(buffer).expect("the text format is UTF-8")
    }
}
