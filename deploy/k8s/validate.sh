#!/usr/bin/env bash
# Offline validation of deploy/k8s (there is no cluster here, and kubeconform is not available
# offline). Run by scripts/test.sh.
#
#   1. `kubectl kustomize deploy/k8s`: the kustomization builds, every file is well-formed YAML;
#   2. `kubectl annotate --local --dry-run=client -o json -f …`: kubectl decodes every manifest
#      into API objects (apiVersion, kind, metadata) without a server. (`kubectl apply/create
#      --dry-run=client` need the server's API discovery even with --validate=false, so they
#      cannot run offline; a kubeconfig pointing at a closed port makes sure nothing is reached);
#   3. deploy/k8s/check_manifests.py: what ties the objects together (selectors and labels,
#      the headless governing Service, the volume at server.data_dir, probe and port names,
#      the ingress's hash annotation and backends, the certificate Service's single pod, the
#      snippet's map equal to deploy/nginx's);
#   4. the ConfigMap's htsched.toml is accepted by the real binary (started on loopback with
#      that file, bind and data_dir overridden to a free port and a temp dir), and /readyz says
#      the storage is durable.
#
# Environment: HTSCHED_BIN (default target/debug/htsched, then target/release/htsched).
# Not checked: field names against the Kubernetes OpenAPI schema (needs a server or kubeconform).
set -euo pipefail

K8S="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(dirname "$(dirname "$K8S")")"
fail() { printf 'FAIL: %s\n' "$*" >&2; exit 1; }
command -v kubectl >/dev/null || fail "kubectl is required (https://kubernetes.io/docs/tasks/tools/)"

TMP="$(mktemp -d "${TMPDIR:-/tmp}/htsched-k8s.XXXXXX")"
SERVER_PID=""
cleanup() {
  if [[ -n "$SERVER_PID" ]]; then kill "$SERVER_PID" 2>/dev/null || true; wait "$SERVER_PID" 2>/dev/null || true; fi
  rm -rf "$TMP"
}
trap cleanup EXIT

cat >"$TMP/kubeconfig" <<'EOF'
apiVersion: v1
kind: Config
clusters: [{name: offline, cluster: {server: "http://127.0.0.1:9"}}]
contexts: [{name: offline, context: {cluster: offline}}]
current-context: offline
EOF
export KUBECONFIG="$TMP/kubeconfig"

echo "== kubectl kustomize deploy/k8s"
timeout 60 kubectl kustomize "$K8S" >"$TMP/built.yaml"

echo "== kubectl annotate --local --dry-run=client -o json (decode every manifest offline)"
files=()
for f in "$K8S"/*.yaml; do
  case "$(basename "$f")" in
    kustomization.yaml | ingress-nginx-http-snippet.yaml) ;;   # not API objects
    *) files+=(-f "$f") ;;
  esac
done
timeout 60 kubectl annotate --local --dry-run=client -o json "${files[@]}" \
  htsched.dev/validated=true >"$TMP/objects.json"
timeout 60 kubectl annotate --local --dry-run=client -o json -f "$TMP/built.yaml" \
  htsched.dev/validated=true >"$TMP/built.json"

echo "== cross-references (deploy/k8s/check_manifests.py)"
python3 "$K8S/check_manifests.py" "$TMP/objects.json" "$TMP/built.json" \
  "$K8S/ingress-nginx-http-snippet.yaml" "$ROOT/deploy/nginx/htsched.conf" "$TMP/htsched.toml"

echo "== the ConfigMap's htsched.toml, served by the real binary"
BIN="${HTSCHED_BIN:-}"
if [[ -z "$BIN" ]]; then
  for candidate in "$ROOT/target/debug/htsched" "$ROOT/target/release/htsched"; do
    if [[ -x "$candidate" ]]; then BIN="$candidate"; break; fi
  done
fi
[[ -n "$BIN" && -x "$BIN" ]] || fail "no htsched binary (cargo build, or set HTSCHED_BIN)"
PORT="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
HTSCHED_BIND="127.0.0.1:$PORT" HTSCHED_DATA_DIR="$TMP/data" \
  "$BIN" serve --config "$TMP/htsched.toml" >"$TMP/server.log" 2>&1 &
SERVER_PID=$!
ready=""
for _ in $(seq 1 300); do
  if ! kill -0 "$SERVER_PID" 2>/dev/null; then
    cat "$TMP/server.log" >&2
    fail "htsched refused the ConfigMap's htsched.toml"
  fi
  if ready="$(curl -fsS --max-time 2 "http://127.0.0.1:$PORT/readyz" 2>/dev/null)"; then break; fi
  sleep 0.1
done
[[ -n "$ready" ]] || { tail -n 20 "$TMP/server.log" >&2; fail "htsched with the ConfigMap's config never became ready"; }
python3 -c 'import json, sys; body = json.loads(sys.argv[1]); assert body.get("storage") == "durable", body' "$ready" \
  || fail "with the ConfigMap's config /readyz should report durable storage, got $ready"
echo "ok: deploy/k8s validated offline ($ready)"
