//! Shared helpers for the real-socket integration tests: start the real server on a random
//! loopback port and talk HTTP to it. Logs are printed only when `TEST_LOG` is set.

#![allow(dead_code)]

use std::net::SocketAddr;

use htsched::config::Config;
use htsched::startup::{AppState, Application};
use htsched::telemetry::{get_subscriber, init_subscriber};
use serde_json::{json, Value};
use tokio::sync::oneshot;

pub struct TestApp {
    pub addr: SocketAddr,
    pub base: String,
    pub client: reqwest::Client,
    /// The running server's state, for tests that watch what HTTP cannot show (a worker
    /// becoming free after the server stopped).
    pub state: AppState,
    shutdown: Option<oneshot::Sender<()>>,
    server: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
}

impl TestApp {
    pub fn url(&self, path: &str) -> String {
        format!("{}{}", self.base, path)
    }

    /// Stop the server gracefully and wait for it to finish.
    pub async fn stop(mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(server) = self.server.take() {
            server
                .await
                .expect("server task joins")
                .expect("server ran cleanly");
        }
    }
}

impl Drop for TestApp {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }
}

/// Start the server with the default config on 127.0.0.1:0.
pub async fn spawn_app() -> TestApp {
    spawn_app_with(|_| {}).await
}

/// Start the server with a config adjusted by `configure`, always on a random loopback port.
pub async fn spawn_app_with(configure: impl FnOnce(&mut Config)) -> TestApp {
    if std::env::var_os("TEST_LOG").is_some() {
        init_subscriber(get_subscriber("htsched=debug,tower_http=debug", false));
    }
    let mut config = Config::default();
    configure(&mut config);
    config.server.bind = "127.0.0.1:0".into();
    let app = Application::build(config).await.expect("server binds");
    let addr = app.local_addr();
    let state = app.state().clone();
    let (tx, rx) = oneshot::channel::<()>();
    let server = tokio::spawn(app.run_until(async {
        let _ = rx.await;
    }));
    TestApp {
        addr,
        base: format!("http://{addr}"),
        client: reqwest::Client::new(),
        state,
        shutdown: Some(tx),
        server: Some(server),
    }
}

/// A dense path of `s` states, 3 actions and `k` knots with pseudo-random (seeded, reproducible)
/// rewards and stochastic rows: a workload whose size the tests choose.
pub fn dense_path(s: usize, k: usize, options: Value) -> Value {
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut uniform = move || {
        // xorshift64*: enough for test data, no dependency.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    };
    let knots: Vec<Value> = (0..k)
        .map(|i| {
            let rewards: Vec<Vec<f64>> = (0..s)
                .map(|_| (0..3).map(|_| uniform()).collect())
                .collect();
            let transitions: Vec<Vec<Vec<f64>>> = (0..s)
                .map(|_| {
                    (0..3)
                        .map(|_| {
                            let row: Vec<f64> = (0..s).map(|_| 0.05 + uniform()).collect();
                            let total: f64 = row.iter().sum();
                            row.iter().map(|p| p / total).collect()
                        })
                        .collect()
                })
                .collect();
            json!({"tau": i as f64, "rewards": rewards, "transitions": transitions})
        })
        .collect();
    json!({
        "gamma": 0.9,
        "n_states": s,
        "n_actions": 3,
        "path": {"kind": "knots", "knots": knots},
        "options": options,
    })
}
