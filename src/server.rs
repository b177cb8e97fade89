//! The accept loop: what `axum::serve` does, plus the connection-level bounds it cannot set.
//!
//! - **Connection cap.** At most `max_connections` connections are open; the next one waits in
//!   the listen backlog until one closes (the kernel holds it, no file descriptor is used), so a
//!   flood of idle sockets can never exhaust the process's descriptors and starve `/healthz`.
//! - **Header-read timeout.** A connection must deliver a request's headers within
//!   `header_read_timeout` of being opened or of finishing its previous response, so half-open
//!   sockets and idle keep-alive connections are closed after that long (hyper's own timer; it
//!   also covers the HTTP/1-or-2 detection at the start).
//! - **Grace period.** On shutdown the loop stops accepting and asks every connection to finish
//!   its request in flight; connections still open after `grace` (a stalled client) are closed,
//!   so a shutdown always ends within the grace period.
//!
//! Everything above the connection (routes, timeouts per request, concurrency) is the router's.

use std::future::Future;
use std::pin::pin;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto::Builder;
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};

/// The connection-level bounds (the `[server]` and `[limits]` keys of the same names).
#[derive(Clone, Copy, Debug)]
pub struct ConnectionLimits {
    pub max_connections: usize,
    pub header_read_timeout: Duration,
    pub grace: Duration,
}

/// Serve `router` on `listener` until `signal` resolves, then drain within the grace period.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: ConnectionLimits,
    signal: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let permits = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    // Dropped when the signal comes: every connection then finishes gracefully.
    let (stop_tx, stop_rx) = watch::channel(());
    tokio::spawn(async move {
        signal.await;
        drop(stop_rx);
    });
    // Dropped when the grace period is over: every connection still open is closed.
    let (abort_tx, abort_rx) = watch::channel(());
    // Each connection holds a receiver; the loop waits until all are gone.
    let (closed_tx, closed_rx) = watch::channel(());

    loop {
        let permit = tokio::select! {
            permit = Arc::clone(&permits).acquire_owned() => {
                permit.expect("the semaphore is never closed")
            }
            () = stop_tx.closed() => break,
        };
        let (stream, remote) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(error) => {
                    // EMFILE and friends: back off instead of spinning; the cap keeps this rare.
                    tracing::warn!(%error, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = stop_tx.closed() => break,
        };
        let _ = stream.set_nodelay(true);
        let service = TowerToHyperService::new(router.clone());
        let stop = stop_tx.clone();
        let abort = abort_tx.clone();
        let closed = closed_rx.clone();
        tokio::spawn(async move {
            let mut builder = Builder::new(TokioExecutor::new());
            builder
                .http1()
                .timer(TokioTimer::new())
                .header_read_timeout(limits.header_read_timeout);
            let mut connection =
                pin!(builder.serve_connection_with_upgrades(TokioIo::new(stream), service));
            let mut stopping = pin!(stop.closed());
            let mut aborted = pin!(abort.closed());
            let mut graceful = false;
            loop {
                tokio::select! {
                    result = connection.as_mut() => {
                        if let Err(error) = result {
                            tracing::debug!(%remote, %error, "connection ended with an error");
                        }
                        break;
                    }
                    () = &mut stopping, if !graceful => {
                        graceful = true;
                        connection.as_mut().graceful_shutdown();
                    }
                    () = &mut aborted => {
                        tracing::debug!(%remote, "connection closed at the end of the grace period");
                        break;
                    }
                }
            }
            drop(permit);
            drop(closed);
        });
    }
    drop(listener);
    drop(closed_rx);
    let open = closed_tx.receiver_count();
    if open > 0 {
        tracing::info!(
            connections = open,
            grace_ms = limits.grace.as_millis() as u64,
            "draining connections"
        );
    }
    if tokio::time::timeout(limits.grace, closed_tx.closed())
        .await
        .is_err()
    {
        tracing::warn!(
            connections = closed_tx.receiver_count(),
            "grace period over: closing the connections still open"
        );
        drop(abort_rx);
        // They close at their next poll; give them a moment so the process exits cleanly.
        let _ = tokio::time::timeout(Duration::from_millis(500), closed_tx.closed()).await;
    }
    Ok(())
}
