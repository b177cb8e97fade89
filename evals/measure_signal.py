"""`python -m evals.measure_signal [--seeds 0 1 2 …]`: how well each proxy follows the true drift on
the ring, for every preset, over the TEST seeds (a measurement, nothing is chosen from it).

Runs each ring task from the hindsight-tuned base recorded in `evals/results/results.json` (or
η = 0.15 without one) and prints the Pearson correlation of each proxy with the true drift per
tick, ‖Q*_τt − Q*_τ(t−h)‖∞, mean ± se over seeds, as Markdown.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys

import numpy as np

from . import harness, service
from .run import start_server

HERE = pathlib.Path(__file__).resolve().parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evals.measure_signal", description=__doc__)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--methods", nargs="+", default=["paper", "robust", "tracking"])
    args = ap.parse_args(argv)
    cfg = json.loads((HERE / "config.json").read_text())
    tasks = harness.tabular_tasks(cfg, False, {"ring"})
    try:
        bases = json.loads((HERE / "results" / "results.json").read_text())["tuning"]
    except Exception:  # noqa: BLE001
        bases = {}
    srv = start_server(print)
    harness.worker_init(cfg, False, {"ring"}, srv.url)
    rows = {}
    try:
        for name, task in tasks.items():
            if task.control:
                continue
            base = (bases.get(name) or {}).get("hindsight") or {"eta": 0.15}
            for method in args.methods:
                per: dict[str, list] = {}
                for s in args.seeds:
                    out = task.run(service.method_config(cfg, task.cfg, method, base), base, s, True, srv.url)
                    for k, v in harness.run_summary(out).get("corr", {}).items():
                        if k.endswith("~q") and v is not None and math.isfinite(v):
                            per.setdefault(k[:-2], []).append(v)
                rows[(name, method)] = {k: (float(np.mean(v)), float(np.std(v, ddof=1) / math.sqrt(len(v))))
                                        for k, v in per.items() if len(v) > 1}
    finally:
        srv.stop()
    proxies = sorted({p for r in rows.values() for p in r})
    print(f"Pearson correlation with the true drift per tick (test seeds {args.seeds}, hindsight base)\n")
    print("| task | method | " + " | ".join(proxies) + " |")
    print("|---" * (len(proxies) + 2) + "|")
    for (name, method), r in rows.items():
        cells = [f"{r[p][0]:.2f} ± {r[p][1]:.2f}" if p in r else "—" for p in proxies]
        print(f"| {name} | {method} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
