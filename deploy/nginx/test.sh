#!/usr/bin/env bash
# Three, then four, real htsched replicas behind Debian's nginx on loopback
# (deploy/nginx/test_sharding.py; what it checks is in its docstring). Run by scripts/test.sh.
#
#   bash deploy/nginx/test.sh
#
# Installs Debian's nginx package with apt-get when `nginx` is missing (as root; the system
# service is not used: the test runs its own nginx in the foreground with a temp prefix).
# Environment: HTSCHED_BIN (default: the newer of target/release and target/debug),
# HTSCHED_TEST_TIMEOUT (seconds for the pytest run, default 300), KEEP_TMP=1 keeps the temp dir.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(dirname "$(dirname "$HERE")")"
fail() { printf 'FAIL: %s\n' "$*" >&2; exit 1; }

if ! command -v nginx >/dev/null && [[ ! -x /usr/sbin/nginx ]]; then
  [[ $(id -u) -eq 0 ]] || fail "nginx missing and not root: apt-get install nginx"
  echo "== installing Debian's nginx package"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends nginx >/dev/null
  # The package may start the system service where an init system runs; this test does not use
  # it, and it would hold port 80.
  if command -v systemctl >/dev/null && systemctl is-active --quiet nginx 2>/dev/null; then
    systemctl stop nginx || true
  fi
fi
export PATH="$PATH:/usr/sbin"

cd "$ROOT"
# The client the test drives nginx with is this checkout's (not whatever is installed).
export PYTHONPATH="$ROOT/clients/python${PYTHONPATH:+:$PYTHONPATH}"
exec timeout --kill-after=15 "${HTSCHED_TEST_TIMEOUT:-300}" \
  python3 -m pytest -q -s -p no:cacheprovider "$HERE/test_sharding.py"
