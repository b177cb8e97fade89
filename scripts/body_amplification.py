#!/usr/bin/env python3
"""Peak memory per body byte of the server's JSON and NDJSON ingest (issue 9, point 3).

Starts the real server binary on a random loopback port (one fresh process per case, so each
peak is its own), posts one large body, and reads the server's peak resident set (`VmHWM` in
/proc/PID/status) before and after. The amplification factor is
(peak after - peak before) / body bytes.

    python3 scripts/body_amplification.py [--bin target/release/htsched] [--mib 60]

Cases: a tabular JSON batch (integer `s`, `a`, `s_next`, float `r` columns), the same batch as
one NDJSON line, and an `a` column alone dominating the body (small integers, the worst case
per token: "0," is two bytes).
"""

import argparse
import json
import os
import random
import socket
import subprocess
import sys
import time
import urllib.request


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def hwm_kib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    raise RuntimeError("no VmHWM")


def request(base, method, path, body=None, content_type="application/json"):
    data = body if isinstance(body, (bytes, type(None))) else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method)
    if data is not None:
        req.add_header("content-type", content_type)
    try:
        with urllib.request.urlopen(req, timeout=600) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def batch(n, rng):
    # Ids and rewards like a real tabular trainer's: states below 1,000, two actions.
    return {
        "s": [rng.randrange(1000) for _ in range(n)],
        "a": [rng.randrange(2) for _ in range(n)],
        "r": [round(rng.gauss(0, 1), 6) for _ in range(n)],
        "s_next": [rng.randrange(1000) for _ in range(n)],
    }


def run_case(binary, name, body, content_type):
    port = free_port()
    env = dict(os.environ)
    env.update(
        HTSCHED_BIND=f"127.0.0.1:{port}",
        HTSCHED_LIMITS__MAX_BODY_BYTES=str(len(body) + 1024),
        RUST_LOG="warn",
    )
    server = subprocess.Popen([binary, "serve"], env=env, stdout=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(200):
            try:
                if request(base, "GET", "/healthz")[0] == 200:
                    break
            except OSError:
                time.sleep(0.05)
        # Small windows and a long tick period: the session itself stays small, so the peak
        # is the decoding of the body.
        config = {"h": 100000, "w1": 100000, "w2": 100000, "minibatch": 16}
        status, text = request(base, "POST", "/v1/sessions", {"id": "m", "config": config})
        assert status == 201, text
        before = hwm_kib(server.pid)
        started = time.time()
        status, text = request(base, "POST", "/v1/sessions/m/transitions", body, content_type)
        seconds = time.time() - started
        after = hwm_kib(server.pid)
        assert status == 200, text[:500]
        factor = (after - before) * 1024 / len(body)
        print(
            f"{name:<28} body {len(body) / 2**20:6.1f} MiB  peak +{(after - before) / 2**10:7.1f} MiB"
            f"  factor {factor:5.2f}x  ({seconds:.1f} s)"
        )
        return factor
    finally:
        server.terminate()
        server.wait(timeout=30)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bin", default=os.environ.get("HTSCHED_BIN", "target/release/htsched"))
    parser.add_argument("--mib", type=float, default=60.0, help="body size, MiB")
    args = parser.parse_args()
    rng = random.Random(0)
    # ~22 bytes of JSON per transition
    n = int(args.mib * 2**20 / 22)
    whole = json.dumps(batch(n, rng), separators=(",", ":")).encode()
    actions = json.dumps(
        {
            "s": [0] * (n // 8),
            "a": [rng.randrange(2) for _ in range(n // 8)],
            "r": [0.0] * (n // 8),
            "s_next": [0] * (n // 8),
        },
        separators=(",", ":"),
    ).encode()
    factors = [
        run_case(args.bin, "JSON batch", whole, "application/json"),
        run_case(args.bin, "NDJSON, one batch line", whole + b"\n", "application/x-ndjson"),
        run_case(args.bin, "JSON batch, small ids", actions, "application/json"),
    ]
    print(f"largest factor: {max(factors):.2f}x")


if __name__ == "__main__":
    sys.exit(main())
