#!/usr/bin/env bash
# Instructions per transition of the whole server process over HTTP (docs/capacity.md), JSON and
# protobuf: the HTTP layer, the body's collection, auth, limits and metrics included, which
# examples/ingest_profile leaves out. Four loopback runs of `htsched serve` under callgrind, each
# fed by examples/load with one writer and 65,536-row batches: JSON only and JSON + protobuf, each
# with SHORT and 2·SHORT batches. The difference between the two lengths cancels start-up and
# session creation; the JSON-only runs are subtracted from the JSON + protobuf ones.
#
#   scripts/callgrind_server.sh HTSCHED_BIN LOAD_BIN [SHORT=10] [PORT=18192]
#
# e.g. `scripts/callgrind_server.sh target/release/htsched target/release/examples/load`.
# About 90 s on this project's machine. Loopback only; every server is stopped at the end.
set -euo pipefail
bin=$(realpath "$1") load=$(realpath "$2") short=${3:-10} port=${4:-18192}
rows=65536
dir=$(mktemp -d)
trap 'pkill -INT -f "serve --bind 127.0.0.1:$port" 2>/dev/null || true; rm -rf "$dir"' EXIT

total() { awk '/^summary:/ { print $2; exit }' "$1"; }

run() { # mode batches -> callgrind's total instruction count of the server
    local mode=$1 n=$2 out="$dir/$1-$2.out" flag=()
    [ "$mode" = both ] && flag=(--protobuf)
    valgrind --tool=callgrind --callgrind-out-file="$out" "$bin" serve --bind "127.0.0.1:$port" \
        >"$dir/server.log" 2>&1 &
    local up=0
    for _ in $(seq 1 120); do
        if curl -sf "127.0.0.1:$port/healthz" >/dev/null 2>&1; then up=1; break; fi
        sleep 0.5
    done
    [ "$up" = 1 ] || { echo "server did not start: $(tail -3 "$dir/server.log")" >&2; exit 1; }
    "$load" --addr "127.0.0.1:$port" --writers 1 --batches "$n" --sizes "$rows" \
        --throughput-only "${flag[@]}" | grep transitions >&2
    pkill -INT -f "serve --bind 127.0.0.1:$port"
    while pgrep -f "serve --bind 127.0.0.1:$port" >/dev/null; do sleep 0.5; done
    total "$out"
}

j1=$(run json "$short") j2=$(run json $((2 * short)))
b1=$(run both "$short") b2=$(run both $((2 * short)))
awk -v j1="$j1" -v j2="$j2" -v b1="$b1" -v b2="$b2" -v n="$((rows * short))" 'BEGIN {
    json = (j2 - j1) / n; pb = (b2 - b1) / n - json
    printf "server instructions per transition: JSON %.1f, protobuf %.1f, ratio %.2f\n", json, pb, json / pb
}'
