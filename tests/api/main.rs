//! Real-socket integration tests of the session API (SPEC §1.6): every test starts the real
//! server on a random loopback port (`spawn_app`) and talks HTTP to it.

#[path = "../common/mod.rs"]
mod common;

mod auth;
mod certificate_limits;
mod create_by_path;
mod helpers;
mod http_layer;
mod ingest;
mod limits;
mod proto;
mod protobuf;
mod proxies;
mod sessions;
mod streams;
mod tracking;
