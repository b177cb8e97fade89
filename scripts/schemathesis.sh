#!/usr/bin/env bash
# Schemathesis (PyPI) against the live /v1/openapi.json with all checks (issue 9, point 5).
#
# Installs schemathesis with pip, starts the real server on a random loopback port, runs every
# check with a bounded number of examples per operation and a bounded wall time, and stops the
# server. Not part of CI: generated inputs make its run time vary (minutes).
#
# Every check runs. scripts/schemathesis.toml lets the positive-data check (ST202) accept the one
# status that six operations give for rules JSON Schema cannot state (cross-field bounds of a
# session config, a path of MDPs, columns that depend on the session's features, the ring
# example's joint size), as `st explain ST202` advises; nothing else is relaxed.
#
# Last run (2026-12-15, commit 78a3819: the JSON wire types and the query extractor's int64
# bounds; MAX_EXAMPLES=10, release build, 2 cores, 18 operations): 2,288 cases, all passed.
# Before it (the same day, before those changes, debug build): 2,287 cases, all passed. Before the toml
# covered those two: 2 ST202 (a config's cross-field rule on PUT; random bytes as a binary path).
# Earlier, before the toml and the int64 query fix: 4 ST202 (the cross-field rules) and 1 ST201
# (a `wait_ms` past i64::MAX was accepted; now 400 naming it).
#
#   bash scripts/schemathesis.sh                # HTSCHED_BIN, else target/debug/htsched
#   MAX_EXAMPLES=50 TIME_LIMIT=600 bash scripts/schemathesis.sh
set -euo pipefail
cd "$(dirname "$0")/.."

BIN="${HTSCHED_BIN:-target/debug/htsched}"
MAX_EXAMPLES="${MAX_EXAMPLES:-20}"
TIME_LIMIT="${TIME_LIMIT:-300}"

if ! command -v schemathesis >/dev/null 2>&1; then
    python3 -m pip install --quiet 'schemathesis>=4,<5'
fi
[ -x "$BIN" ] || cargo build --quiet

PORT="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
LOG="$(mktemp)"
# Long-polls capped at 2 s, below the per-request timeout (an `after_version` in the future
# otherwise waits the default 60 s and reads as a network error).
HTSCHED_BIND="127.0.0.1:$PORT" HTSCHED_SERVER__MAX_LONG_POLL_MS=2000 RUST_LOG=warn "$BIN" serve >"$LOG" 2>&1 &
SERVER=$!
trap 'kill "$SERVER" 2>/dev/null || true; wait "$SERVER" 2>/dev/null || true; rm -f "$LOG"' EXIT
for _ in $(seq 100); do
    curl -fs "http://127.0.0.1:$PORT/healthz" >/dev/null 2>&1 && break
    sleep 0.1
done

timeout "$TIME_LIMIT" schemathesis --config-file scripts/schemathesis.toml run "http://127.0.0.1:$PORT/v1/openapi.json" \
    --url "http://127.0.0.1:$PORT" \
    --checks all \
    --max-examples "$MAX_EXAMPLES" \
    --request-timeout 10 \
    --generation-deterministic
