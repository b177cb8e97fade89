//! Structured logs with `tracing`: human-readable by default, JSON on request. `RUST_LOG`
//! overrides the configured filter.

use tracing::subscriber::set_global_default;
use tracing::Subscriber;
use tracing_subscriber::{fmt, layer::SubscriberExt, EnvFilter, Registry};

/// Build a subscriber; `filter` is used when `RUST_LOG` is unset.
pub fn get_subscriber(filter: &str, json: bool) -> Box<dyn Subscriber + Send + Sync> {
    let env_filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(filter));
    let registry = Registry::default().with(env_filter);
    if json {
        Box::new(registry.with(fmt::layer().json().with_current_span(true)))
    } else {
        let ansi = std::io::IsTerminal::is_terminal(&std::io::stdout());
        Box::new(registry.with(fmt::layer().with_target(true).with_ansi(ansi)))
    }
}

/// Install the subscriber once for the process. A second call is ignored (tests call it often).
pub fn init_subscriber(subscriber: Box<dyn Subscriber + Send + Sync>) {
    let _ = set_global_default(subscriber);
}
