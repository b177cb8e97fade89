#!/usr/bin/env python3
"""Is one replica's certificate pool enough? A burst of jobs against one real server.

    python3 scripts/certificate_burst.py [--bin target/release/htsched] [--kind ring|dense]
        [--jobs 12] [--states 200] [--knots 11] [--max-secs 300]

Starts the real server (loopback, a random port, the default `certify.workers = 1` and
`certify.queue_capacity = 8` unless `--workers`/`--queue` say otherwise), then submits `--jobs`
certificates back to back through `POST /v1/certificates` (no retry: a 429 is counted, not
resent), polls every job to the end and prints per job the queue wait (submitted → running),
the engine's `meta.wall_ms`, and overall the jobs per hour the pool sustained over the burst and
how many submissions were refused with 429. `ring` is the paper's ring path (n = 20, K = 101,
`GET /v1/examples/ring`), `dense` a seeded random dense path of `--states` states, 4 actions
and `--knots` knots. Bounded by `--max-secs`; loopback only.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "clients" / "python"))

from htsched import Client, RateLimited  # noqa: E402
from htsched.server import ServerProcess  # noqa: E402


def dense_path(states: int, knots: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(knots):
        p = 0.05 + rng.random((states, 4, states))
        p /= p.sum(axis=2, keepdims=True)
        out.append({"tau": float(k), "rewards": rng.random((states, 4)).round(6).tolist(), "transitions": p.tolist()})
    return {"gamma": 0.9, "n_states": states, "n_actions": 4, "path": {"kind": "knots", "knots": out}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default=str(REPO / "target" / "release" / "htsched"))
    ap.add_argument("--kind", choices=["ring", "dense"], default="ring")
    ap.add_argument("--jobs", type=int, default=12)
    ap.add_argument("--states", type=int, default=200)
    ap.add_argument("--knots", type=int, default=11)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--queue", type=int, default=None)
    ap.add_argument("--max-secs", type=float, default=300.0)
    args = ap.parse_args()

    env = {"HTSCHED_LOG__FILTER": "htsched=warn"}
    if args.workers is not None:
        env["HTSCHED_CERTIFY__WORKERS"] = str(args.workers)
    if args.queue is not None:
        env["HTSCHED_CERTIFY__QUEUE_CAPACITY"] = str(args.queue)
    with ServerProcess(binary=args.bin, env=env) as srv:
        c = Client(srv.url, timeout=120.0, retries=0)
        if args.kind == "ring":
            path = c.ring_example("length", n=20, k=101)
        else:
            path = dense_path(args.states, args.knots)
        body_mb = len(json.dumps(path)) / 1e6
        print(f"{args.kind} path, {body_mb:.1f} MB of JSON; {args.jobs} submissions back to back")
        start = time.monotonic()
        submitted: dict[str, float] = {}
        refused = 0
        for _ in range(args.jobs):
            try:
                submitted[c.submit_certificate(path)] = time.monotonic()
            except RateLimited:
                refused += 1
        submit_secs = time.monotonic() - start
        running_at: dict[str, float] = {}
        done_at: dict[str, float] = {}
        walls: dict[str, float] = {}
        deadline = start + args.max_secs
        while len(done_at) < len(submitted) and time.monotonic() < deadline:
            for jid in submitted:
                if jid in done_at:
                    continue
                job = c.certificate(jid)
                now = time.monotonic()
                if job["status"] != "queued":
                    running_at.setdefault(jid, now)
                if job["status"] in ("done", "failed"):
                    done_at[jid] = now
                    result = job.get("result") or {}
                    walls[jid] = float(result.get("meta", {}).get("wall_ms", float("nan")))
                    if job["status"] == "failed":
                        print(f"  job {jid} failed: {job.get('error')}")
            time.sleep(0.05)
        elapsed = max(done_at.values(), default=start) - start
        for i, jid in enumerate(submitted):
            wait = running_at.get(jid, float("nan")) - submitted[jid]
            total = done_at.get(jid, float("nan")) - submitted[jid]
            print(f"  job {i}: queued {wait:6.2f} s, engine {walls.get(jid, float('nan')) / 1e3:6.2f} s, "
                  f"submit→done {total:6.2f} s")
        done = len(done_at)
        mean_wall = float(np.nanmean(list(walls.values()))) / 1e3 if walls else float("nan")
        print(f"submitted in {submit_secs:.2f} s: {len(submitted)} accepted, {refused} refused with 429")
        print(f"{done} done in {elapsed:.1f} s = {3600 * done / elapsed if elapsed else float('nan'):.0f} "
              f"certificates/hour over the burst; mean engine time {mean_wall:.2f} s "
              f"(= {3600 / mean_wall if mean_wall else float('nan'):.0f}/hour of one worker)")
        return 0 if done == len(submitted) else 1


if __name__ == "__main__":
    sys.exit(main())
