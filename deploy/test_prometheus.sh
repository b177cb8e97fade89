#!/usr/bin/env bash
# End-to-end check of the deploy/ monitoring: the Prometheus config and alerting rules are valid,
# the rules behave as documented (promtool unit tests), and every query of the Grafana dashboard
# and every alert expression returns series from a real Prometheus scraping a real htsched that
# is fed a real drifting stream (deploy/feed_demo.py). Loopback only; bounded in time (~1 min).
#
#   bash deploy/test_prometheus.sh
#
# Environment: HTSCHED_BIN (default target/release/htsched), HTSCHED_TEST_TIMEOUT (seconds for
# everything after the tool install, default 180), KEEP_TMP=1 keeps the temporary directory.
# Installs Debian's `prometheus` package (prometheus + promtool) with apt-get if either is missing.
set -euo pipefail

DEPLOY="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(dirname "$DEPLOY")"
BIN="${HTSCHED_BIN:-$ROOT/target/release/htsched}"

say() { printf '== %s\n' "$*"; }
fail() { printf 'FAIL: %s\n' "$*" >&2; exit 1; }

# --- tools (outside the time bound: a first install may take a while) ---------------------------
if ! command -v prometheus >/dev/null || ! command -v promtool >/dev/null; then
  [[ $(id -u) -eq 0 ]] || fail "prometheus/promtool missing and not root: apt-get install prometheus"
  say "installing Debian's prometheus package (prometheus, promtool)"
  apt-get update -qq
  apt-cache show prometheus >/dev/null 2>&1 || fail "apt has no package named prometheus"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends prometheus >/dev/null
fi
command -v python3 >/dev/null || fail "python3 is required"
command -v curl >/dev/null || fail "curl is required"
[[ -x "$BIN" ]] || fail "no htsched binary at $BIN (cargo build --release, or set HTSCHED_BIN)"

# --- the time bound -----------------------------------------------------------------------------
if [[ -z "${HTSCHED_TEST_WRAPPED:-}" ]]; then
  export HTSCHED_TEST_WRAPPED=1
  exec timeout --kill-after=10 "${HTSCHED_TEST_TIMEOUT:-180}" bash "${BASH_SOURCE[0]}" "$@"
fi

START=$SECONDS
TMP="$(mktemp -d "${TMPDIR:-/tmp}/htsched-prom-test.XXXXXX")"
PIDS=()
cleanup() {
  local status=$?
  for pid in "${PIDS[@]}"; do
    kill "$pid" 2>/dev/null || true
  done
  for pid in "${PIDS[@]}"; do
    wait "$pid" 2>/dev/null || true
  done
  if [[ $status -ne 0 ]]; then
    for log in "$TMP"/*.log; do
      [[ -f "$log" ]] || continue
      printf -- '--- last lines of %s\n' "$(basename "$log")" >&2
      tail -n 15 "$log" >&2 || true
    done
    printf 'FAILED after %ss\n' "$((SECONDS - START))" >&2
  fi
  if [[ -n "${KEEP_TMP:-}" ]]; then echo "kept $TMP" >&2; else rm -rf "$TMP"; fi
  exit "$status"
}
trap cleanup EXIT
trap 'exit 143' TERM INT

free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}

wait_http() { # url seconds
  local deadline=$((SECONDS + $2))
  until curl -fsS --max-time 2 -o /dev/null "$1" 2>/dev/null; do
    ((SECONDS < deadline)) || return 1
    sleep 0.2
  done
}

# --- static checks ------------------------------------------------------------------------------
say "promtool check rules deploy/prometheus/alerts.yml"
promtool check rules "$DEPLOY/prometheus/alerts.yml"

say "promtool test rules deploy/prometheus/alerts_test.yml (real thresholds and for: durations)"
promtool test rules "$DEPLOY/prometheus/alerts_test.yml"

say "promtool check config: deploy/prometheus.yml with its container rule path rewritten"
grep -q '/etc/prometheus/rules/alerts.yml' "$DEPLOY/prometheus.yml" \
  || fail "deploy/prometheus.yml no longer loads /etc/prometheus/rules/alerts.yml (the compose mount)"
sed "s#/etc/prometheus/rules/#$DEPLOY/prometheus/#" "$DEPLOY/prometheus.yml" >"$TMP/deploy-prometheus.yml"
promtool check config "$TMP/deploy-prometheus.yml"

say "dashboard, provisioning and compose wiring; metric names against src/metrics.rs"
python3 - "$ROOT" <<'PY'
import json, re, sys
from pathlib import Path

root = Path(sys.argv[1])
deploy = root / "deploy"
errors = []

src = (root / "src/metrics.rs").read_text()
families = set(re.findall(r'\bh?opts\(\s*"([a-z_]+)"', src))
if not families:
    sys.exit("no metric families found in src/metrics.rs")
histograms = set(re.findall(r'\bhopts\(\s*"([a-z_]+)"', src))
names = {f"htsched_{f}" for f in families}
names |= {f"htsched_{h}_{suffix}" for h in histograms for suffix in ("bucket", "sum", "count")}

dash = json.loads((deploy / "grafana/dashboards/htsched.json").read_text())
variables = {v["name"]: v for v in dash["templating"]["list"]}
for needed in ("datasource", "session"):
    if needed not in variables:
        errors.append(f"dashboard: no `{needed}` variable")
ds_default = variables.get("datasource", {}).get("current", {}).get("value")
provisioned = (deploy / "grafana/provisioning/datasources/prometheus.yml").read_text()
if f"uid: {ds_default}" not in provisioned:
    errors.append(f"datasource variable defaults to uid {ds_default!r}, not the provisioned one")
exprs = []
for panel in dash["panels"]:
    if panel["type"] == "row":
        continue
    if panel.get("datasource", {}).get("uid") != "${datasource}":
        errors.append(f"panel {panel['title']!r}: datasource is not ${{datasource}}")
    targets = panel.get("targets", [])
    if not targets:
        errors.append(f"panel {panel['title']!r}: no queries")
    exprs += [t["expr"] for t in targets]
exprs.append(variables["session"]["query"]["query"])
alerts = (deploy / "prometheus/alerts.yml").read_text()
alert_exprs = re.findall(r"^\s*expr:\s*(.+)$", alerts, re.M)
for expr in exprs + alert_exprs:
    for name in re.findall(r"\bhtsched_[a-z_]+\b", expr):
        if name not in names:
            errors.append(f"{name} (in {expr!r}) is not a metric of src/metrics.rs")

provider = (deploy / "grafana/provisioning/dashboards/htsched.yml").read_text()
compose = (deploy / "docker-compose.yml").read_text()
path = re.search(r"path:\s*(\S+)", provider).group(1)
for mount in (f"./grafana/dashboards:{path}", "./grafana/provisioning:/etc/grafana/provisioning",
              "./prometheus.yml:/etc/prometheus/prometheus.yml",
              "./prometheus/alerts.yml:/etc/prometheus/rules/alerts.yml"):
    if mount not in compose:
        errors.append(f"docker-compose.yml does not mount {mount}")
if errors:
    sys.exit("FAIL: " + "\nFAIL: ".join(errors))
print(f"  {len(exprs)} dashboard queries and {len(alert_exprs)} alert expressions use "
      f"only metrics of src/metrics.rs")
PY

if docker compose version >/dev/null 2>&1; then
  say "docker compose config"; docker compose -f "$DEPLOY/docker-compose.yml" config -q
elif command -v docker-compose >/dev/null; then
  say "docker-compose config"; docker-compose -f "$DEPLOY/docker-compose.yml" config -q
else
  say "no docker compose here: compose file checked only by the mount check above"
fi

# --- htsched, and the Dockerfile's HEALTHCHECK against it ---------------------------------------
HPORT=$(free_port)
say "htsched serve on 127.0.0.1:$HPORT"
"$BIN" serve --bind "127.0.0.1:$HPORT" --data-dir "$TMP/data" >"$TMP/htsched.log" 2>&1 &
PIDS+=($!)
wait_http "http://127.0.0.1:$HPORT/healthz" 20 || fail "htsched did not answer /healthz within 20 s"

say "the Dockerfile's HEALTHCHECK command probes the running server"
python3 - "$ROOT/Dockerfile" >"$TMP/healthcheck.json" <<'PY'
import json, re, sys
text = open(sys.argv[1]).read().replace("\\\n", " ")
line = re.search(r"^HEALTHCHECK\b.*?\bCMD\s+(.+)$", text, re.M)
if not line:
    sys.exit("no HEALTHCHECK ... CMD in the Dockerfile")
command = line.group(1).strip()
print(json.dumps(json.loads(command) if command.startswith("[") else ["/bin/sh", "-c", command]))
PY
run_healthcheck() { # HTSCHED_BIND value
  HTSCHED_BIND="$1" python3 -c 'import json, subprocess, sys
sys.exit(subprocess.run(json.load(open(sys.argv[1])), timeout=10).returncode)' "$TMP/healthcheck.json"
}
run_healthcheck "0.0.0.0:$HPORT" || fail "HEALTHCHECK failed against the running server"
DEAD=$(free_port)
if run_healthcheck "0.0.0.0:$DEAD" 2>/dev/null; then
  fail "HEALTHCHECK passed with nothing listening on port $DEAD"
fi

# --- Prometheus: the deploy rules, plus a fast copy whose alerts can fire within the test --------
# The fast copy: group renamed, every `for:` set to 2s, the stall window [1m] shortened to [5s].
sed -e 's/^  - name: htsched$/  - name: htsched-fast/' -e 's/^\( *for:\).*/\1 2s/' \
  -e 's/\[1m\]/[5s]/g' "$DEPLOY/prometheus/alerts.yml" >"$TMP/alerts-fast.yml"
grep -q 'name: htsched-fast' "$TMP/alerts-fast.yml" || fail "could not rename the fast rule group"
grep -q '\[5s\]' "$TMP/alerts-fast.yml" || fail "could not shorten the stall window in the fast copy"
PPORT=$(free_port)
cat >"$TMP/prometheus.yml" <<EOF
global:
  scrape_interval: 1s
  evaluation_interval: 1s
rule_files:
  - $DEPLOY/prometheus/alerts.yml
  - $TMP/alerts-fast.yml
scrape_configs:
  - job_name: htsched
    static_configs:
      - targets: ["127.0.0.1:$HPORT"]
EOF
say "promtool check config (test config)"
promtool check config "$TMP/prometheus.yml" >/dev/null
say "prometheus on 127.0.0.1:$PPORT, scraping every 1s"
prometheus --config.file="$TMP/prometheus.yml" --storage.tsdb.path="$TMP/tsdb" \
  --web.listen-address="127.0.0.1:$PPORT" >"$TMP/prometheus.log" 2>&1 &
PIDS+=($!)
wait_http "http://127.0.0.1:$PPORT/-/ready" 30 || fail "prometheus was not ready within 30 s"

# --- a real stream ------------------------------------------------------------------------------
say "feeding two sessions (t-robust for 45 s, t-paper for 15 s) with drift and near-tie Q snapshots"
timeout 90 python3 "$DEPLOY/feed_demo.py" --url "http://127.0.0.1:$HPORT" --seconds 45 \
  --stop-after 15 --prefix t --htsched-binary "$BIN" >"$TMP/feed.log" 2>&1 &
FEED=$!
PIDS+=("$FEED")

# --- the checks, while t-robust is still being fed ----------------------------------------------
python3 - "http://127.0.0.1:$PPORT" "$DEPLOY" "$FEED" <<'PY'
import json, os, re, sys, time, urllib.parse, urllib.request

prom, deploy, feed_pid = sys.argv[1], sys.argv[2], int(sys.argv[3])
LIVE, STOPPED = "t-robust", "t-paper"
failures = []

def get(path, **params):
    url = f"{prom}{path}?{urllib.parse.urlencode(params, doseq=True)}"
    with urllib.request.urlopen(url, timeout=10) as response:
        body = json.load(response)
    if body.get("status") != "success":
        raise RuntimeError(f"{path} {params}: {body}")
    return body["data"]

def series(expr):
    data = get("/api/v1/query", query=expr)
    return data["result"] if data["resultType"] == "vector" else [data["result"]]

def feed_alive():
    try:
        os.kill(feed_pid, 0)
        return True
    except OSError:
        return False

def active_alerts():
    return {(a["labels"]["alertname"], a["labels"].get("session"), a["state"])
            for g in get("/api/v1/rules", type="alert")["groups"]
            for r in g["rules"] for a in r["alerts"]
            if g["name"] == "htsched-fast"}

# 1. The fast copy's alerts fire as the stream dictates (polled, up to 45 s after the start).
expected = {("HTSchedKinkRegime", LIVE), ("HTSchedKinkRegime", STOPPED),
            ("HTSchedDriftHigh", LIVE), ("HTSchedSessionStalled", STOPPED)}
deadline = time.monotonic() + 45
while True:
    firing = {(name, s) for name, s, state in active_alerts() if state == "firing"}
    if expected <= firing:
        break
    if time.monotonic() > deadline or not feed_alive():
        sys.exit(f"FAIL: fast alerts: expected firing {sorted(expected)}, got {sorted(firing)}"
                 + ("" if feed_alive() else " (the feeder has stopped; see feed.log)"))
    time.sleep(1)
print(f"  fast copy firing: {sorted(firing)}")
for unexpected in (("HTSchedSessionStalled", LIVE), ("HTSchedDown", None)):
    if unexpected in firing:
        failures.append(f"fast alert {unexpected} fires although {LIVE} is live and htsched is up")

# 2. The session variable: label_values(htsched_geometric_load, session).
sessions = get("/api/v1/label/session/values", **{"match[]": "htsched_geometric_load"})
if not {LIVE, STOPPED} <= set(sessions):
    failures.append(f"label_values(htsched_geometric_load, session) = {sessions}")

# 3. Every dashboard query returns series, for one session and for "All".
dash = json.load(open(f"{deploy}/grafana/dashboards/htsched.json"))
def substitute(expr, session):
    for macro, value in (("$__rate_interval", "10s"), ("$__interval", "10s"),
                         ("$__range", "60s"), ("$session", session)):
        expr = expr.replace(macro, value)
    return expr
checked = 0
for panel in dash["panels"]:
    for target in panel.get("targets", []):
        for session in (LIVE, f"({LIVE}|{STOPPED})"):
            expr = substitute(target["expr"], session)
            if "$" in expr:
                failures.append(f"unsubstituted variable in {expr!r}")
                continue
            found = series(expr)
            checked += 1
            if not found:
                failures.append(f"panel {panel['title']!r}: no series for {expr}")
            elif session == LIVE:
                print(f"  {len(found):3d} series  {panel['title']}: {expr}")
print(f"  {checked} dashboard queries checked")

# 4. The deploy rules load with health ok; every alert expression, its comparisons with number
#    literals removed (the rule of this test), returns series.
groups = get("/api/v1/rules")["groups"]
deploy_rules = [r for g in groups if g["name"] == "htsched" for r in g["rules"]]
in_file = re.findall(r"^\s*- alert:\s*(\S+)", open(f"{deploy}/prometheus/alerts.yml").read(), re.M)
if sorted(r["name"] for r in deploy_rules) != sorted(in_file):
    failures.append(f"loaded rules {[r['name'] for r in deploy_rules]} != alerts.yml {in_file}")
for group in groups:
    for rule in group["rules"]:
        if rule.get("health") != "ok":
            failures.append(f"rule {group['name']}/{rule['name']}: health {rule.get('health')} "
                            f"{rule.get('lastError', '')}")
comparison = re.compile(r"\s*(==|!=|>=|<=|>|<)\s*(bool\s+)?-?[0-9.]+([eE][+-]?[0-9]+)?")
for rule in deploy_rules:
    underlying = comparison.sub("", rule["query"])
    found = series(underlying)
    print(f"  {len(found):3d} series  alert {rule['name']}: {underlying}   (rule: {rule['query']})")
    if not found:
        failures.append(f"alert {rule['name']}: {underlying!r} returns no series")
# The real rules are evaluating: the kink and drift conditions hold, so they are pending
# (their `for:` of 10 and 15 minutes has not elapsed).
pending = {(a["labels"]["alertname"], a["labels"].get("session"), a["state"])
           for r in deploy_rules for a in r["alerts"]}
for name in ("HTSchedKinkRegime", "HTSchedDriftHigh"):
    if (name, LIVE, "pending") not in pending:
        failures.append(f"deploy rule {name} is not pending for {LIVE}: {sorted(pending)}")
if not feed_alive():
    print("  note: the feeder finished before the checks did")
if failures:
    sys.exit("FAIL: " + "\nFAIL: ".join(failures))
PY

say "PASS in $((SECONDS - START))s"
