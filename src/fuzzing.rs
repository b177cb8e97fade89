//! What each fuzz target runs (`fuzz/`, `scripts/fuzz.sh`), kept here so that the targets and
//! the replay of kept inputs (`tests/fuzz_regressions.rs`) run exactly the same code: each entry
//! point the service reads hostile bytes through, called as the server calls it. Every function
//! returns whether the input was accepted; none may panic, whatever the bytes.

use figment::providers::{Format, Serialized, Toml};
use figment::Figment;

use crate::certify::{self, input::PathInput, Limits, NoProgress};
use crate::config::Config;
use crate::online::{
    CreateSession, SessionConfig, SessionConfigInput, SessionStore, StoreLimits, TransitionBatch,
};

/// Far below the service's defaults: a fuzz input must be certified in milliseconds (a kink
/// alone takes ~65 solves of its Φ window, so a small path needs a few hundred).
pub const CERTIFY_LIMITS: Limits = Limits {
    max_solves: 2_000,
    max_work: 200_000,
    max_bytes: 16 << 20,
};

/// The server's TOML configuration, read as `Config::load` reads a file (embedded defaults, then
/// the TOML), then validated.
pub fn config_toml(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else {
        return false;
    };
    let figment = Figment::from(Serialized::defaults(Config::default())).merge(Toml::string(text));
    figment
        .extract::<Config>()
        .is_ok_and(|config| config.validate().is_ok())
}

/// A session's JSON configuration, decoded strictly as `POST /v1/sessions` decodes it, and
/// resolved; a resolved config validates and has a memory estimate.
pub fn session_config(data: &[u8]) -> bool {
    let Ok(input) = crate::json::from_slice::<SessionConfigInput>(data) else {
        return false;
    };
    let Ok(config) = SessionConfig::resolve(&input) else {
        return false;
    };
    assert!(
        config.validate().is_ok(),
        "resolve returned an invalid config"
    );
    let _ = config.memory_estimate_bytes();
    true
}

/// An uploaded path of tabular MDPs, decoded as `POST /v1/certificates` decodes it, validated
/// and sized; paths within [`CERTIFY_LIMITS`] are certified.
pub fn certificate_path(data: &[u8]) -> bool {
    let Ok(input) = PathInput::from_json(data) else {
        return false;
    };
    let Ok(estimate) = certify::engine::validate(&input) else {
        return false;
    };
    CERTIFY_LIMITS.check(&estimate).is_ok()
        && certify::certify_within(&input, &NoProgress, &CERTIFY_LIMITS).is_ok()
}

/// Small windows, so that a few transitions already make ticks, proxies and schedules.
const TABULAR: &str = r#"{"w1": 16, "w2": 32, "h": 8, "min_samples": 2,
    "features": {"tabular": {"n_states": 8, "n_actions": 3}}}"#;
const VECTOR: &str = r#"{"w1": 16, "w2": 32, "h": 8, "min_samples": 2, "preset": "tracking",
    "features": {"vector": {"dim": 3, "keying": {"simhash": 4}}}}"#;

/// A transition batch: the first byte chooses the session (tabular or vector, even or odd) and
/// the form (bit 1: a JSON body, else an NDJSON line); the rest is the body, applied to a fresh
/// session as `POST /v1/sessions/{id}/transitions` applies it, twice (the second batch meets
/// full windows and the step check).
pub fn ingest(data: &[u8]) -> bool {
    let Some((&selector, body)) = data.split_first() else {
        return false;
    };
    let decode = |body: &[u8]| -> Option<TransitionBatch> {
        if selector & 2 == 0 {
            crate::json::from_slice::<crate::wire::ingest::TransitionBatch>(body)
                .ok()
                .map(TransitionBatch::from)
        } else {
            crate::api::ingest::line_batch(body).ok()
        }
    };
    let Some(batch) = decode(body) else {
        return false;
    };
    let store = SessionStore::new(StoreLimits {
        max_sessions: 1,
        max_session_bytes: 64 << 20,
        max_labels: 4,
        max_label_bytes: 64,
        max_total_session_bytes: u64::MAX,
    });
    let config = if selector & 1 == 0 { TABULAR } else { VECTOR };
    let config: SessionConfigInput = serde_json::from_str(config).expect("a valid config");
    let handle = store
        .create(
            "fuzz",
            CreateSession {
                id: Some("fuzz".into()),
                config,
                labels: Default::default(),
            },
        )
        .expect("a fresh store takes one session");
    let accepted = handle.ingest(batch).is_ok();
    if let Some(again) = decode(body) {
        let _ = handle.ingest(again);
    }
    let _ = handle.schedule();
    let _ = handle.history();
    accepted
}

/// One fuzz target's check: whether the input was accepted.
pub type Check = fn(&[u8]) -> bool;

/// The targets by name, for the replay of kept inputs.
pub const TARGETS: [(&str, Check); 4] = [
    ("config_toml", config_toml),
    ("session_config", session_config),
    ("certificate_path", certificate_path),
    ("ingest", ingest),
];
