//! Shared helpers for the real-socket integration tests: start the real server on a random
//! loopback port and talk HTTP to it. Logs are printed only when `TEST_LOG` is set.

#![allow(dead_code)]

use std::net::SocketAddr;

use htsched::config::Config;
use htsched::startup::{AppState, Application};
use htsched::telemetry::{get_subscriber, init_subscriber};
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
