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
    pub log: LogConfig,
}

#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Address to listen on; port 0 picks a free port.
    pub bind: String,
    /// Where certificates and snapshots may be written; nothing is written when unset.
    pub data_dir: Option<PathBuf>,
    /// Longest `wait_ms` a long-poll may ask for.
    pub max_long_poll_ms: u64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            bind: "127.0.0.1:8080".into(),
            data_dir: None,
            max_long_poll_ms: 60_000,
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
}

impl Default for LimitsConfig {
    fn default() -> Self {
        LimitsConfig {
            max_sessions: 10_000,
            max_body_bytes: 64 * 1024 * 1024,
            max_session_bytes: 512 * 1024 * 1024,
            history_len: 4096,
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
        }
    }
}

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
        let c = &self.certify;
        for (key, value) in [
            ("certify.max_solves", c.max_solves),
            ("certify.max_work", c.max_work),
            ("certify.max_job_bytes", c.max_job_bytes),
        ] {
            if value == 0 {
                return Err(invalid(
                    key,
                    "must be at least 1 (0 would refuse every certificate)",
                ));
            }
        }
        Ok(())
    }

    fn figment(file: Option<&Path>) -> Figment {
        let mut figment = Figment::from(Serialized::defaults(Config::default()));
        if let Some(path) = file {
            figment = figment.merge(Toml::file_exact(path));
        }
        const SECTIONS: [&str; 5] = ["server", "limits", "metrics", "certify", "log"];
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
    fn a_zero_certificate_limit_is_refused_by_key() {
        figment::Jail::expect_with(|jail| {
            jail.set_env("HTSCHED_CERTIFY__MAX_SOLVES", "0");
            let err = Config::load(None).unwrap_err();
            assert!(err.to_string().contains("certify.max_solves"), "{err}");
            Ok(())
        });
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
