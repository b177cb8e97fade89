//! Service configuration: embedded defaults, then an optional TOML file, then `HTSCHED_*`
//! environment variables (`HTSCHED_BIND`, `HTSCHED_DATA_DIR`, and any key as
//! `HTSCHED_SECTION__KEY`, e.g. `HTSCHED_LIMITS__MAX_SESSIONS=100`).

use std::path::{Path, PathBuf};

use figment::providers::{Env, Format, Serialized, Toml};
use figment::Figment;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub server: ServerConfig,
    pub limits: LimitsConfig,
    pub metrics: MetricsConfig,
    pub certify: CertifyConfig,
    pub storage: StorageConfig,
    pub auth: AuthConfig,
    pub log: LogConfig,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Address to listen on; port 0 picks a free port.
    pub bind: String,
    /// Where the write-ahead log, snapshots and certificates are kept (see `[storage]`); unset,
    /// the service keeps everything in memory and loses it at exit.
    pub data_dir: Option<PathBuf>,
    /// Longest `wait_ms` a long-poll may ask for.
    pub max_long_poll_ms: u64,
    /// Longest an NDJSON stream may go without completing a line (408 `idle_timeout`; the
    /// lines before stay applied).
    pub ndjson_idle_timeout_ms: u64,
    /// A connection must send a request's headers within this of opening or of its previous
    /// answer: half-open and idle keep-alive connections are closed after it.
    pub header_read_timeout_ms: u64,
    /// A request's (JSON) body must arrive whole within this of its headers (408 past it).
    pub request_timeout_ms: u64,
    /// On SIGTERM/SIGINT, connections still open after this are closed.
    pub shutdown_grace_ms: u64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            bind: "127.0.0.1:8080".into(),
            data_dir: None,
            max_long_poll_ms: 60_000,
            ndjson_idle_timeout_ms: 60_000,
            header_read_timeout_ms: 30_000,
            request_timeout_ms: 60_000,
            shutdown_grace_ms: 10_000,
        }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LimitsConfig {
    /// Live sessions at most; creating one more is refused with 429.
    pub max_sessions: usize,
    /// Largest JSON request body (413 past it). NDJSON streams apply it per line.
    pub max_body_bytes: usize,
    /// A session whose windows could hold more than this is refused at creation (400).
    pub max_session_bytes: u64,
    /// Per-tick history entries kept per session (a ring).
    pub history_len: usize,
    /// Bytes all live sessions may reserve together (each reserves its full-window estimate, a
    /// full history ring and its labels); a creation past it is refused with 429. 0 = three
    /// quarters of the memory this process may use (its cgroup's limit, else the machine's).
    pub max_total_session_bytes: u64,
    /// Labels per session at most (400 past it).
    pub max_labels: usize,
    /// Bytes of one label, key plus value, at most (400 past it).
    pub max_label_bytes: usize,
    /// Open connections at most; more wait in the listen backlog until one closes.
    pub max_connections: usize,
    /// Requests handled at once at most; one more answers 503 `overloaded` with Retry-After
    /// (`/healthz` and `/readyz` are exempt).
    pub max_concurrent_requests: usize,
    /// A session with no accepted request (create, batch, snapshot) for this long is deleted
    /// (counted in `htsched_sessions_expired_total`); 0 keeps sessions until deleted.
    pub session_ttl_ms: u64,
    /// With authentication on: a tenant's ingest work (batches, NDJSON lines, Q snapshots) runs
    /// on at most this many cores at once, so one tenant's flood leaves the others a core
    /// (`api::tenant_share`); 0 = all cores but one (at least one). Without authentication
    /// there is one tenant and no share.
    pub tenant_parallelism: usize,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        LimitsConfig {
            max_sessions: 10_000,
            max_body_bytes: 64 * 1024 * 1024,
            max_session_bytes: 512 * 1024 * 1024,
            history_len: 4096,
            max_total_session_bytes: 0,
            max_labels: crate::online::DEFAULT_MAX_LABELS,
            max_label_bytes: crate::online::DEFAULT_MAX_LABEL_BYTES,
            max_connections: 1024,
            max_concurrent_requests: 512,
            session_ttl_ms: 0,
            tenant_parallelism: 0,
        }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsConfig {
    /// Export the per-session series (label `session`); switch off with many sessions.
    pub per_session: bool,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        MetricsConfig { per_session: true }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct CertifyConfig {
    /// Worker threads computing certificates (kept off the async runtime).
    pub workers: usize,
    /// Jobs queued or running at most; one more is refused with 429.
    pub queue_capacity: usize,
    /// Finished jobs kept for `GET` before the oldest is dropped.
    pub keep_finished: usize,
    /// Threads faer may use inside one solve.
    pub faer_threads: usize,
    /// MDP solves one job may make: its planned evaluation points are checked at submission
    /// (422 past it), and the solves it actually makes (kinks add some) while it runs.
    pub max_solves: u64,
    /// Planned solves × S × A of one job (422 past it).
    pub max_work: u64,
    /// Predicted peak memory of one job in bytes (422 past it).
    pub max_job_bytes: u64,
    /// Largest binary path body (`application/vnd.htsched.path`) on `POST /v1/certificates`
    /// (413 past it); JSON bodies keep `limits.max_body_bytes`. The body is held while it is
    /// decoded, so plan on about twice this per concurrent upload.
    pub max_binary_body_bytes: usize,
}

impl Default for CertifyConfig {
    fn default() -> Self {
        CertifyConfig {
            workers: 1,
            queue_capacity: 8,
            keep_finished: 256,
            faer_threads: 1,
            max_solves: 1_000_000,
            max_work: 200_000_000,
            max_job_bytes: 2 << 30,
            max_binary_body_bytes: 512 << 20,
        }
    }
}

/// Durability under `server.data_dir` (ignored without it).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct StorageConfig {
    /// When the write-ahead log is forced to the disk.
    pub fsync: FsyncMode,
    /// With `fsync = "interval"`: the longest a written record waits for its fsync.
    pub fsync_interval_ms: u64,
    /// Snapshot the sessions and truncate the log once it has grown by this many bytes.
    pub snapshot_log_bytes: u64,
}

impl Default for StorageConfig {
    fn default() -> Self {
        StorageConfig {
            fsync: FsyncMode::Interval,
            fsync_interval_ms: 100,
            snapshot_log_bytes: 64 << 20,
        }
    }
}

/// `storage.fsync`. Every mode writes a request's record to the log file before it is
/// acknowledged, so killing the process (`kill -9`, a panic, the OOM killer) loses nothing that
/// was acknowledged; they differ in what a crash of the machine or a power cut can lose.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum FsyncMode {
    /// fsync before every acknowledgement (concurrent requests share one): loses nothing.
    Always,
    /// fsync at most `fsync_interval_ms` after a write: loses up to that much acknowledged work.
    #[default]
    #[serde(alias = "interval_ms")]
    Interval,
    /// Leave write-back to the kernel (typically up to 30 s of acknowledged work at risk).
    Never,
}

impl StorageConfig {
    pub fn fsync_policy(&self) -> crate::durability::FsyncPolicy {
        use crate::durability::FsyncPolicy;
        match self.fsync {
            FsyncMode::Always => FsyncPolicy::Always,
            FsyncMode::Interval => FsyncPolicy::Interval {
                every: std::time::Duration::from_millis(self.fsync_interval_ms),
            },
            FsyncMode::Never => FsyncPolicy::Never,
        }
    }
}

/// Bearer-token authentication and tenancy (off by default, for local use on loopback).
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    /// Every route but `/healthz`, `/readyz`, `/v1/openapi.json` (and `/metrics` unless
    /// `metrics = "token"`) needs `Authorization: Bearer <token>` of a configured tenant.
    pub enabled: bool,
    /// Who may read `/metrics` while auth is enabled.
    pub metrics: MetricsAccess,
    /// The tenants and the SHA-256 of their tokens.
    pub tenants: Vec<TenantConfig>,
}

/// `/metrics` under authentication.
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum MetricsAccess {
    /// Anyone who reaches the port reads every series (protect the port instead).
    #[default]
    Open,
    /// A tenant's token is needed; a tenant sees the service-wide series and its own sessions'
    /// series only, unless it has `scrape_all`.
    Token,
}

/// One tenant: a namespace of sessions and certificates, and the hash of its bearer token.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TenantConfig {
    /// 1–64 characters of `[A-Za-z0-9._-]`.
    pub name: String,
    /// Lower- or upper-case hex of SHA-256 of the token (`printf %s "$TOKEN" | sha256sum`).
    pub token_sha256: String,
    /// May read every session's series on a token-protected `/metrics` (the scraper's tenant).
    #[serde(default)]
    pub scrape_all: bool,
}

/// Longest tenant name.
pub const MAX_TENANT_NAME: usize = 64;

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct LogConfig {
    /// `tracing` filter directives, overridden by `RUST_LOG`.
    pub filter: String,
    /// One JSON object per line instead of human-readable text.
    pub json: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            filter: "htsched=info,tower_http=info".into(),
            json: false,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file or the environment could not be read or does not parse (names the key).
    #[error("configuration: {0}")]
    Load(#[from] Box<figment::Error>),
    /// A value parses but is out of range.
    #[error("configuration: `{key}`: {message}")]
    Invalid { key: String, message: String },
}

fn invalid(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.to_owned(),
        message: message.into(),
    }
}

impl LimitsConfig {
    /// `max_total_session_bytes` resolved: the configured value, or for 0 three quarters of
    /// [`usable_memory_bytes`] (no budget when that cannot be read).
    pub fn total_session_budget(&self) -> u64 {
        match self.max_total_session_bytes {
            0 => usable_memory_bytes().map_or(u64::MAX, |bytes| bytes / 4 * 3),
            bytes => bytes,
        }
    }
}

/// The memory this process may use: its cgroup's limit (v2 `memory.max`, v1
/// `memory.limit_in_bytes`) when one is set, else the machine's `MemTotal`; `None` where
/// neither can be read (not Linux).
pub fn usable_memory_bytes() -> Option<u64> {
    let read = |path: &str| std::fs::read_to_string(path).ok();
    let machine = read("/proc/meminfo").and_then(|text| {
        let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib * 1024)
    });
    // "max" (v2) or a huge sentinel (v1) mean no limit: keep the machine's figure then
    let cgroup = read("/sys/fs/cgroup/memory.max")
        .or_else(|| read("/sys/fs/cgroup/memory/memory.limit_in_bytes"))
        .and_then(|text| text.trim().parse::<u64>().ok());
    match (cgroup, machine) {
        (Some(limit), Some(total)) => Some(limit.min(total)),
        (limit, total) => limit.or(total),
    }
}

impl Config {
    /// Defaults, then `file` (if given), then the environment; then [`Config::validate`].
    pub fn load(file: Option<&Path>) -> Result<Config, ConfigError> {
        let config: Config = Self::figment(file)
            .extract()
            .map_err(|e| ConfigError::Load(Box::new(e)))?;
        config.validate()?;
        Ok(config)
    }

    /// Values that parse but make no sense, refused by key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let (s, l) = (&self.server, &self.limits);
        for (key, value) in [
            ("server.ndjson_idle_timeout_ms", s.ndjson_idle_timeout_ms),
            ("server.header_read_timeout_ms", s.header_read_timeout_ms),
            ("server.request_timeout_ms", s.request_timeout_ms),
            ("limits.max_connections", l.max_connections as u64),
            (
                "limits.max_concurrent_requests",
                l.max_concurrent_requests as u64,
            ),
        ] {
            if value == 0 {
                return Err(invalid(key, "must be at least 1"));
            }
        }
        if l.tenant_parallelism > 4096 {
            return Err(invalid(
                "limits.tenant_parallelism",
                format!(
                    "must be at most 4096 (0 = all cores but one), got {}",
                    l.tenant_parallelism
                ),
            ));
        }
        let c = &self.certify;
        for (key, value) in [
            ("certify.max_solves", c.max_solves),
            ("certify.max_work", c.max_work),
            ("certify.max_job_bytes", c.max_job_bytes),
            (
                "certify.max_binary_body_bytes",
                c.max_binary_body_bytes as u64,
            ),
        ] {
            if value == 0 {
                return Err(invalid(
                    key,
                    "must be at least 1 (0 would refuse every certificate)",
                ));
            }
        }
        let st = &self.storage;
        if st.fsync == FsyncMode::Interval && st.fsync_interval_ms == 0 {
            return Err(invalid(
                "storage.fsync_interval_ms",
                "must be at least 1 with fsync = \"interval\" (use fsync = \"always\" to sync every write)",
            ));
        }
        if st.snapshot_log_bytes < 1 << 20 {
            return Err(invalid(
                "storage.snapshot_log_bytes",
                format!(
                    "must be at least 1048576 (1 MiB), got {}: every snapshot writes every session",
                    st.snapshot_log_bytes
                ),
            ));
        }
        self.auth.validate()
    }
}

impl AuthConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if self.enabled && self.tenants.is_empty() {
            return Err(invalid(
                "auth.tenants",
                "auth is enabled but no tenant is configured, so every request would be refused",
            ));
        }
        for (i, tenant) in self.tenants.iter().enumerate() {
            let name = &tenant.name;
            let ok = !name.is_empty()
                && name.len() <= MAX_TENANT_NAME
                && name
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
            if !ok {
                return Err(invalid(
                    &format!("auth.tenants[{i}].name"),
                    format!(
                        "must be 1..={MAX_TENANT_NAME} characters of [A-Za-z0-9._-], got {name:?}"
                    ),
                ));
            }
            let hash = &tenant.token_sha256;
            if hash.len() != 64 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(invalid(
                    &format!("auth.tenants[{i}].token_sha256"),
                    format!(
                        "must be the 64 hex digits of SHA-256 of the token, got {} characters",
                        hash.len()
                    ),
                ));
            }
            for (j, earlier) in self.tenants[..i].iter().enumerate() {
                if earlier.name == *name {
                    return Err(invalid(
                        &format!("auth.tenants[{i}].name"),
                        format!("tenant {name:?} is configured twice (also auth.tenants[{j}])"),
                    ));
                }
                if earlier.token_sha256.eq_ignore_ascii_case(hash) {
                    return Err(invalid(
                        &format!("auth.tenants[{i}].token_sha256"),
                        format!("the same token as auth.tenants[{j}] ({:?}): a token must name one tenant", earlier.name),
                    ));
                }
            }
        }
        Ok(())
    }
}

impl Config {
    fn figment(file: Option<&Path>) -> Figment {
        let mut figment = Figment::from(Serialized::defaults(Config::default()));
        if let Some(path) = file {
            figment = figment.merge(Toml::file_exact(path));
        }
        const SECTIONS: [&str; 7] = [
            "server", "limits", "metrics", "certify", "storage", "auth", "log",
        ];
        // Keys reach `filter` and `map` in the case they were written (figment lowercases later).
        let env = Env::prefixed("HTSCHED_")
            .filter(|key| {
                let key = key.as_str().to_ascii_lowercase();
                key == "bind"
                    || key == "data_dir"
                    || SECTIONS
                        .iter()
                        .any(|s| key.strip_prefix(s).is_some_and(|r| r.starts_with("__")))
            })
            .map(|key| match key.as_str().to_ascii_lowercase().as_str() {
                "bind" => "server.bind".into(),
                "data_dir" => "server.data_dir".into(),
                other => other.replace("__", ".").into(),
            });
        figment.merge(env)
    }
}

#[cfg(test)]
#[allow(clippy::result_large_err)] // figment::Jail fixes its closure's error type
mod tests {
    use super::*;

    #[test]
    fn environment_overrides_the_file_and_the_defaults() {
        figment::Jail::expect_with(|jail| {
            jail.create_file(
                "htsched.toml",
                "[limits]\nmax_sessions = 5\n[server]\nbind = \"127.0.0.1:9000\"\n",
            )?;
            jail.set_env("HTSCHED_BIND", "127.0.0.1:9100");
            jail.set_env("HTSCHED_CERTIFY__WORKERS", "3");
            jail.set_env("HTSCHED_UNRELATED", "ignored");
            let config = Config::load(Some(Path::new("htsched.toml"))).expect("config loads");
            assert_eq!(config.limits.max_sessions, 5);
            assert_eq!(config.server.bind, "127.0.0.1:9100");
            assert_eq!(config.certify.workers, 3);
            assert_eq!(config.log, LogConfig::default());
            Ok(())
        });
    }

    #[test]
    fn the_shipped_example_config_spells_the_embedded_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/htsched.toml");
        let text = std::fs::read_to_string(path).expect("deploy/htsched.toml exists");
        let config: Config = figment::Figment::from(Toml::string(&text))
            .extract()
            .expect("the example config parses");
        let mut expected = Config::default();
        expected.server.bind = "0.0.0.0:8080".into();
        assert_eq!(config, expected);
    }

    #[test]
    fn storage_settings_are_read_and_bad_ones_refused_by_key() {
        figment::Jail::expect_with(|jail| {
            jail.set_env("HTSCHED_STORAGE__FSYNC", "always");
            let config = Config::load(None).unwrap();
            assert_eq!(
                config.storage.fsync_policy(),
                crate::durability::FsyncPolicy::Always
            );
            jail.set_env("HTSCHED_STORAGE__FSYNC", "interval_ms");
            jail.set_env("HTSCHED_STORAGE__FSYNC_INTERVAL_MS", "0");
            let err = Config::load(None).unwrap_err();
            assert!(
                err.to_string().contains("storage.fsync_interval_ms"),
                "{err}"
            );
            jail.set_env("HTSCHED_STORAGE__FSYNC", "sometimes");
            let err = Config::load(None).unwrap_err();
            assert!(err.to_string().contains("sometimes"), "{err}");
            Ok(())
        });
    }

    #[test]
    fn a_zero_certificate_limit_is_refused_by_key() {
        figment::Jail::expect_with(|jail| {
            jail.set_env("HTSCHED_CERTIFY__MAX_SOLVES", "0");
            let err = Config::load(None).unwrap_err();
            assert!(err.to_string().contains("certify.max_solves"), "{err}");
            Ok(())
        });
    }

    const HASH_A: &str = "9f86d081884c7d659a2feaa0c55ad015a3bf4f1b2b0b822cd15d6c15b0f00a08";
    const HASH_B: &str = "60303ae22b998861bce3b28f33eec1be758a213c86c93c076dbe9f558c11c752";

    #[test]
    fn tenants_are_read_from_the_file_and_auth_is_switched_on_from_the_environment() {
        figment::Jail::expect_with(|jail| {
            jail.create_file(
                "auth.toml",
                &format!(
                    "[auth]\nmetrics = \"token\"\n[[auth.tenants]]\nname = \"team-a\"\ntoken_sha256 = \"{HASH_A}\"\n\
                     [[auth.tenants]]\nname = \"prometheus\"\ntoken_sha256 = \"{HASH_B}\"\nscrape_all = true\n"
                ),
            )?;
            let config = Config::load(Some(Path::new("auth.toml"))).expect("config loads");
            assert!(!config.auth.enabled, "off unless switched on");
            jail.set_env("HTSCHED_AUTH__ENABLED", "true");
            let config = Config::load(Some(Path::new("auth.toml"))).expect("config loads");
            assert!(config.auth.enabled);
            assert_eq!(config.auth.metrics, MetricsAccess::Token);
            assert_eq!(config.auth.tenants.len(), 2);
            assert!(config.auth.tenants[1].scrape_all && !config.auth.tenants[0].scrape_all);
            Ok(())
        });
    }

    #[test]
    fn bad_auth_settings_are_refused_by_key() {
        let tenant = |name: &str, hash: &str| TenantConfig {
            name: name.into(),
            token_sha256: hash.into(),
            scrape_all: false,
        };
        let check = |enabled: bool, tenants: Vec<TenantConfig>| {
            let mut config = Config::default();
            config.auth.enabled = enabled;
            config.auth.tenants = tenants;
            config.validate().err().map(|e| e.to_string())
        };
        assert_eq!(check(false, vec![]), None);
        assert!(check(true, vec![]).unwrap().contains("auth.tenants"));
        assert_eq!(check(true, vec![tenant("team-a", HASH_A)]), None);
        let err = check(true, vec![tenant("team a", HASH_A)]).unwrap();
        assert!(err.contains("auth.tenants[0].name"), "{err}");
        let err = check(true, vec![tenant("team-a", "abc")]).unwrap();
        assert!(err.contains("auth.tenants[0].token_sha256"), "{err}");
        let err = check(true, vec![tenant("a", HASH_A), tenant("a", HASH_B)]).unwrap();
        assert!(err.contains("auth.tenants[1].name"), "{err}");
        let upper = HASH_A.to_ascii_uppercase();
        let err = check(true, vec![tenant("a", HASH_A), tenant("b", &upper)]).unwrap();
        assert!(err.contains("auth.tenants[1].token_sha256"), "{err}");
    }

    #[test]
    fn an_unknown_key_in_the_file_is_refused_by_name() {
        figment::Jail::expect_with(|jail| {
            jail.create_file("bad.toml", "[limits]\nmax_sesions = 5\n")?;
            let err = Config::load(Some(Path::new("bad.toml"))).unwrap_err();
            assert!(err.to_string().contains("max_sesions"), "{err}");
            Ok(())
        });
    }
}
