#!/usr/bin/env python3
"""Feed a running htsched a small, real, drifting stream, so dashboards and alerts have data.

Two tabular sessions (10 states x 2 actions) get columnar transition batches and Q snapshots:
the rewards are stationary for the first `--drift-after` steps, then their mean drifts, and every
Q snapshot has an action gap below the default ε_gap (0.01), so the kink proxy fires. Session
`<prefix>-robust` uses the `robust` preset (warm-up normalised proxies: the drift alert's
threshold is in its units); `<prefix>-paper` uses the default `paper` preset and stops after
`--stop-after` seconds (so a "stopped sending" alert can fire for it). One small certificate job
is submitted so the certificate panels have a series. Standard library only.

    python3 deploy/feed_demo.py --url http://127.0.0.1:8080 --seconds 40
"""

import argparse
import json
import random
import subprocess
import sys
import time
import urllib.error
import urllib.request

STATES, ACTIONS = 10, 2
SESSION_CONFIG = {"w1": 200, "w2": 400, "h": 100, "min_samples": 4}


def call(base, method, path, body=None, timeout=10.0):
    data = None
    headers = {}
    if body is not None:
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        headers["content-type"] = "application/json"
    request = urllib.request.Request(base + path, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            return response.status, json.loads(response.read() or b"null")
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read() or b"null")


def batch(rng, step, n, drift_after, drift_per_step):
    """n tabular transitions from `step` on; the reward mean moves after `drift_after`."""
    s, a, r, s_next = [], [], [], []
    for i in range(n):
        t = step + i
        state, action = rng.randrange(STATES), rng.randrange(ACTIONS)
        mean = max(0, t - drift_after) * drift_per_step * (1 + state % 3)
        s.append(state)
        a.append(action)
        r.append(rng.gauss(mean, 0.1))
        # the dynamics shift too once the drift has started
        shift = 1 if t > drift_after and rng.random() < 0.5 else 0
        s_next.append((state + action + 1 + shift) % STATES)
    return {"s": s, "a": a, "r": r, "s_next": s_next}


def q_snapshot(rng):
    """Q values with near-ties (gap 1e-5) in 3 of the 10 states and clear gaps elsewhere.

    That is a kink for both presets: `paper` takes the min gap over states (≤ ε_gap = 0.01),
    `robust` the 10% quantile against ε_gap times the median Q spread.
    """
    q = []
    for state in range(STATES):
        best = rng.uniform(0, 1)
        gap = 1e-5 if state < 3 else rng.uniform(0.3, 1.0)
        row = [best, best - gap]
        rng.shuffle(row)
        q.append(row)
    return {"q": q}


def submit_certificate(base, binary):
    """One small ring certificate (waited for), so certificate metrics exist."""
    try:
        path = subprocess.run(
            [binary, "example", "ring", "--n", "5", "--k", "3"],
            check=True, capture_output=True, timeout=20,
        ).stdout
    except (OSError, subprocess.SubprocessError) as error:
        print(f"feed_demo: no certificate job ({error})", file=sys.stderr)
        return
    status, _ = call(base, "POST", "/v1/certificates?wait=true", path, timeout=60)
    print(f"feed_demo: certificate job -> {status}", file=sys.stderr)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--url", default="http://127.0.0.1:8080")
    parser.add_argument("--seconds", type=float, default=40.0, help="how long to feed")
    parser.add_argument("--stop-after", type=float, default=15.0,
                        help="seconds after which the paper session stops sending")
    parser.add_argument("--prefix", default="demo")
    parser.add_argument("--batch", type=int, default=250, help="transitions per batch")
    parser.add_argument("--period", type=float, default=0.25, help="seconds between rounds")
    parser.add_argument("--drift-after", type=int, default=4000)
    parser.add_argument("--drift-per-step", type=float, default=2e-4)
    parser.add_argument("--htsched-binary", default="htsched",
                        help="used for `htsched example ring` (the certificate job)")
    args = parser.parse_args()
    base = args.url.rstrip("/")

    sessions = {
        f"{args.prefix}-robust": dict(SESSION_CONFIG, preset="robust"),
        f"{args.prefix}-paper": dict(SESSION_CONFIG, preset="paper"),
    }
    for sid, config in sessions.items():
        status, body = call(base, "POST", "/v1/sessions", {"id": sid, "config": config})
        if status == 409:  # left over from an earlier run: start it afresh
            call(base, "DELETE", f"/v1/sessions/{sid}")
            status, body = call(base, "POST", "/v1/sessions", {"id": sid, "config": config})
        if status != 201:
            sys.exit(f"feed_demo: creating {sid}: HTTP {status} {body}")
    submit_certificate(base, args.htsched_binary)

    rng = random.Random(0)
    steps = dict.fromkeys(sessions, 0)
    start = time.monotonic()
    rounds = 0
    while (elapsed := time.monotonic() - start) < args.seconds:
        for sid in sessions:
            if sid.endswith("-paper") and elapsed >= args.stop_after:
                continue
            status, body = call(base, "POST", f"/v1/sessions/{sid}/q-snapshots", q_snapshot(rng))
            if status != 200:
                sys.exit(f"feed_demo: snapshot for {sid}: HTTP {status} {body}")
            data = batch(rng, steps[sid] + 1, args.batch, args.drift_after, args.drift_per_step)
            status, body = call(base, "POST", f"/v1/sessions/{sid}/transitions", data)
            if status != 200:
                sys.exit(f"feed_demo: batch for {sid}: HTTP {status} {body}")
            steps[sid] = body["step"]
            call(base, "GET", f"/v1/sessions/{sid}/schedule")
        rounds += 1
        time.sleep(max(0.0, start + rounds * args.period - time.monotonic()))
    for sid in sessions:
        status, body = call(base, "GET", f"/v1/sessions/{sid}")
        smoothed = body.get("schedule", {}).get("proxies", {}).get("smoothed") if status == 200 else None
        print(f"feed_demo: {sid} step {steps[sid]} smoothed {smoothed}", file=sys.stderr)


if __name__ == "__main__":
    main()
