#!/usr/bin/env bash
# The project's whole test suite (the README's test command; CI runs it after fmt and clippy).
#   1. cargo test: unit, property and real-socket integration tests of the service;
#   2. the Python client, its PyTorch integration and the evaluation suite's own tests (pytest),
#      with the suite's `--quick` run end to end, against the real server binary that step 1 built;
#   3. the dashboards and alerts against a real Prometheus scraping a live server;
#   4. sharded replicas behind Debian's nginx (three, a SIGKILL, a restart, a fourth), and the
#      Kubernetes manifests validated offline.
# It installs what the Python, Prometheus and nginx tests need from the package registries.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo test"
cargo test

echo "== Python test dependencies"
python3 -m pip install --quiet --disable-pip-version-check -r scripts/requirements-test.txt
python3 -m pip install --quiet --disable-pip-version-check -e ./clients/python

echo "== pytest (client, integrations, evals)"
# The debug binary from `cargo test` is the server under test (newer than any release build).
export HTSCHED_BIN="$PWD/target/debug/htsched"
python3 -m pytest -q clients/python/tests evals/tests evals/deep/tests

echo "== Prometheus: dashboard queries and alert rules against a live server"
bash deploy/test_prometheus.sh

echo "== nginx: three replicas sharded by session id, a kill, a restart, a fourth replica"
bash deploy/nginx/test.sh

echo "== Kubernetes manifests (offline: kubectl decodes them, the real binary serves the ConfigMap)"
if command -v kubectl >/dev/null; then
  bash deploy/k8s/validate.sh
else
  echo "kubectl not installed: deploy/k8s not validated (https://kubernetes.io/docs/tasks/tools/)"
fi
