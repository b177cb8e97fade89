#!/usr/bin/env python3
"""Soak test of the online API (not in CI): many sessions ingesting for a long time.

    python3 scripts/soak.py [--sessions 1000] [--minutes 30] [--writers 4] [--batch 64]
        [--bin target/release/htsched] [--data-dir DIR] [--config FILE] [--out soak.json]

Starts the real server (loopback only, a random port) with `--data-dir` (a fresh temporary
folder unless given, so durability is on) and optional extra TOML, creates `--sessions` tabular
sessions and has `--writers` threads post batches of `--batch` transitions into them round-robin,
each thread reading one schedule after every tenth batch, until `--minutes` have passed. Every
minute it prints and records: batches and transitions per second, ingest p50/p99/max latency,
schedule-read p99, errors, the server's resident memory (VmRSS) and the data folder's size.

At the end it reports whether memory stayed flat (the RSS of the last minute within 10 % of the
first minute after the warm-up, i.e. after every session has reached its window capacity) and p99
stayed stable (the last minute's ingest p99 within 3× of the first), and exits 1 on any error or
on either failing. Bounded in time by construction and stops by itself.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import random
import sys
import tempfile
import threading
import time

REPORT_S = float(os.environ.get("SOAK_REPORT_S", "60"))  # seconds between reports
REPO = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "clients" / "python"))

from htsched import Client, HtschedError  # noqa: E402
from htsched.server import ServerProcess  # noqa: E402


def rss_bytes(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def folder_bytes(path: pathlib.Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, round((len(s) - 1) * q))]


class Minute:
    """What the writers measured since the last report (guarded by `lock`)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        self.ingest_ms: list[float] = []
        self.read_ms: list[float] = []
        self.errors: list[str] = []


def writer(url: str, ids: list[str], batch: int, seed: int, stop: threading.Event, minute: Minute) -> None:
    rng = random.Random(seed)
    client = Client(url, timeout=30.0, retries=0)
    state = {sid: rng.randrange(100) for sid in ids}
    i = 0
    while not stop.is_set():
        sid = ids[i % len(ids)]
        s, a, r, s_next = [], [], [], []
        cur = state[sid]
        for _ in range(batch):
            act = rng.randrange(4)
            nxt = (cur + act + rng.randrange(3)) % 100
            s.append(cur)
            a.append(act)
            r.append(round(rng.gauss(0.0, 1.0) + 0.01 * cur, 4))
            s_next.append(nxt)
            cur = nxt
        state[sid] = cur
        t0 = time.perf_counter()
        try:
            client.session(sid).post_transitions(s=s, a=a, r=r, s_next=s_next)
            dt = (time.perf_counter() - t0) * 1e3
            read = None
            if i % 10 == 0:
                t1 = time.perf_counter()
                client.session(sid).schedule()
                read = (time.perf_counter() - t1) * 1e3
            with minute.lock:
                minute.ingest_ms.append(dt)
                if read is not None:
                    minute.read_ms.append(read)
        except (HtschedError, OSError) as e:
            with minute.lock:
                minute.errors.append(f"{sid}: {type(e).__name__}: {e}")
        i += 1
    client.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sessions", type=int, default=1000)
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--writers", type=int, default=4)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--bin", default=os.environ.get("HTSCHED_BIN", str(REPO / "target/release/htsched")))
    ap.add_argument("--data-dir", default=None, help="default: a fresh temporary folder")
    ap.add_argument("--config", default=None, help="extra TOML for the server (e.g. [durability])")
    ap.add_argument("--out", default=None, help="write the per-minute figures as JSON here")
    args = ap.parse_args(argv)

    data_dir = pathlib.Path(args.data_dir or tempfile.mkdtemp(prefix="htsched-soak-"))
    config = pathlib.Path(args.config) if args.config else None
    server = ServerProcess(args.bin, args=["--data-dir", str(data_dir)], config_toml=config)
    server.start()
    pid = server.process.pid
    print(f"server {server.url} pid {pid}, data_dir {data_dir}", flush=True)
    client = Client(server.url)
    ids = [f"soak-{i}" for i in range(args.sessions)]
    for sid in ids:
        client.create_session(id=sid, config={"features": {"tabular": {"n_states": 100, "n_actions": 4}},
                                              "w1": 2000, "w2": 4000, "h": 500})
    stop = threading.Event()
    minute = Minute()
    shares = [ids[w::args.writers] for w in range(args.writers)]
    threads = [threading.Thread(target=writer, args=(server.url, share, args.batch, w, stop, minute), daemon=True)
               for w, share in enumerate(shares)]
    started = time.monotonic()
    for t in threads:
        t.start()
    rows = []
    errors: list[str] = []
    last = started
    try:
        while time.monotonic() - started < args.minutes * 60:
            time.sleep(min(REPORT_S, max(0.0, args.minutes * 60 - (time.monotonic() - started))))
            now = time.monotonic()
            interval, last = now - last, now
            with minute.lock:
                ingest, read, errs = minute.ingest_ms, minute.read_ms, minute.errors
                minute.reset()
            errors.extend(errs)
            row = {
                "minute": round((time.monotonic() - started) / 60, 2),
                "batches_per_s": len(ingest) / interval,
                "transitions": len(ingest) * args.batch,
                "transitions_per_s": len(ingest) * args.batch / interval,
                "ingest_p50_ms": percentile(ingest, 0.5),
                "ingest_p99_ms": percentile(ingest, 0.99),
                "ingest_max_ms": max(ingest, default=float("nan")),
                "schedule_p99_ms": percentile(read, 0.99),
                "errors": len(errs),
                "rss_mib": rss_bytes(pid) / 2**20,
                "data_mib": folder_bytes(data_dir) / 2**20,
            }
            rows.append(row)
            print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
        server.stop()

    # Warm-up: until every session's windows are full (w1 + w2 = 6,000 transitions each).
    fed, warm = 0, len(rows)
    for i, row in enumerate(rows):
        fed += row["transitions"]
        if fed >= 6000 * args.sessions:
            warm = i + 1
            break
    flat = stable = False
    if warm < len(rows) - 1:
        first, last = rows[warm], rows[-1]
        flat = last["rss_mib"] <= 1.10 * first["rss_mib"]
        stable = last["ingest_p99_ms"] <= 3.0 * first["ingest_p99_ms"]
        print(f"after warm-up (minute {first['minute']}): RSS {first['rss_mib']:.0f} → {last['rss_mib']:.0f} MiB "
              f"({'flat' if flat else 'GREW'}), ingest p99 {first['ingest_p99_ms']:.2f} → "
              f"{last['ingest_p99_ms']:.2f} ms ({'stable' if stable else 'UNSTABLE'}), {len(errors)} errors")
    else:
        print("too short to judge memory and p99 after the warm-up (every session must fill its windows)")
    for e in errors[:10]:
        print("error:", e)
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps({"args": vars(args), "minutes": rows, "errors": errors[:100]},
                                                     indent=1))
    return 0 if (not errors and flat and stable) else 1


if __name__ == "__main__":
    sys.exit(main())
