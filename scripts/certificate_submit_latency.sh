#!/usr/bin/env bash
# How long a durable server takes to accept a large certificate, and to come back with it queued:
# POST PATH (a binary path) to BIN serving a fresh --data-dir on 127.0.0.1:PORT, time the 202,
# kill -9, restart on the same directory and time /readyz. Loopback only.
#   scripts/certificate_submit_latency.sh BIN PATH PORT
set -euo pipefail
bin=$1; path=$2; port=$3
dd=$(mktemp -d /tmp/sublat.XXXX)
$bin serve --bind 127.0.0.1:$port --data-dir $dd > $dd/log 2>&1 &
pid=$!
for i in $(seq 100); do curl -sf localhost:$port/healthz >/dev/null && break; sleep 0.1; done
t0=$(date +%s.%N)
curl -s -o /dev/null -w '%{http_code} ' -X POST localhost:$port/v1/certificates -H 'content-type: application/vnd.htsched.path' --data-binary @$path
t1=$(date +%s.%N)
echo "202 after $(python3 -c "print(round($t1-$t0,2))") s"
kill -9 $pid; wait $pid 2>/dev/null || true
ls -l $dd/certificates/ | tail -n +2
t0=$(date +%s.%N)
$bin serve --bind 127.0.0.1:$port --data-dir $dd > $dd/log2 2>&1 &
pid=$!
for i in $(seq 600); do curl -sf localhost:$port/readyz >/dev/null && break; sleep 0.05; done
t1=$(date +%s.%N)
echo "ready after restart in $(python3 -c "print(round($t1-$t0,2))") s"
kill -9 $pid; wait $pid 2>/dev/null || true
rm -rf $dd
