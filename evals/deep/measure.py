"""Sanity measurements of the deep tasks (one run at a time, one thread).

    python -m evals.deep.measure timing            # time per run: full and quick, static and service
    python -m evals.deep.measure grid --seeds 0 1 2  # static lr grid, drifting vs stationary

Results are appended to ``evals/deep/results/<what>.jsonl`` (one JSON object per run, without
the per-tick history) and summarised on stdout.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from . import TASKS, run_episode_task, tune_grid

RESULTS = pathlib.Path(__file__).resolve().parent / "results"


def _record(path: pathlib.Path, row: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")


def _slim(r: dict) -> dict:
    keep = ("area", "final", "diverged", "diverged_at", "n_steps", "wall_s", "cpu_s", "failures",
            "snapshot_mode", "base")
    out = {k: r.get(k) for k in keep}
    out["episodes"] = len(r["curve"])
    c = np.asarray(r["curve"])
    out["curve_deciles"] = [round(float(x.mean()), 2) for x in np.array_split(c, 10)] if len(c) >= 10 else c.tolist()
    ends = np.asarray(r["episode_end_step"])
    n = r["n_steps"]
    # mean return of the episodes ending in each quarter of the run (stationary phase = Q1)
    out["quarter_means"] = [
        round(float(c[(ends > q * n / 4) & (ends <= (q + 1) * n / 4)].mean()), 2)
        if np.any((ends > q * n / 4) & (ends <= (q + 1) * n / 4)) else None for q in range(4)]
    tr = r["schedule_trace"]
    if len(tr["eta_mult"]) > 1:
        out["eta_mult_mean"] = float(np.mean(tr["eta_mult"]))
        out["nu_mult_mean"] = float(np.mean(tr["nu_mult"]))
    return out


def timing(args) -> None:
    from htsched.server import ServerProcess

    path = RESULTS / "timing.jsonl"
    with ServerProcess() as srv:
        for task in args.tasks:
            for quick in (True, False):
                for method in (None, {"preset": "paper"}, {"preset": "robust"}):
                    t0 = time.perf_counter()
                    r = run_episode_task(task, method, TASKS[task]["default_base"], args.seed,
                                         srv.url if method else None, quick)
                    wall = time.perf_counter() - t0
                    row = {"task": task, "quick": quick,
                           "method": None if method is None else method["preset"],
                           "seed": args.seed, "call_wall_s": wall, **_slim(r)}
                    _record(path, row)
                    print(json.dumps({k: row[k] for k in ("task", "quick", "method", "call_wall_s",
                                                          "cpu_s", "area", "final", "failures")}),
                          flush=True)


def grid(args) -> None:
    path = RESULTS / "grid.jsonl"
    for task in args.tasks:
        for base in tune_grid(task):
            for drifting in ((True,) if args.only_drifting else (True, False)):
                for seed in args.seeds:
                    r = run_episode_task(task, None, base, seed, None, args.quick, drifting)
                    row = {"task": task, "drifting": drifting, "seed": seed, "quick": args.quick,
                           **_slim(r)}
                    _record(path, row)
                    print(json.dumps({k: row[k] for k in ("task", "drifting", "seed", "base",
                                                          "area", "final", "cpu_s",
                                                          "quarter_means")}), flush=True)


def summarise(args) -> None:
    path = RESULTS / "grid.jsonl"
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    by = {}
    for r in rows:
        key = (r["task"], r["base"]["lr"], r["base"]["nu"], r["drifting"], r.get("quick", False))
        by.setdefault(key, []).append(r)
    print("task lr nu drifting | n | area mean±se | final mean±se | Q1..Q4 means | cpu_s")
    for key in sorted(by):
        rs = by[key]
        a = np.array([r["area"] for r in rs])
        f = np.array([r["final"] for r in rs])
        q = np.array([[np.nan if x is None else x for x in r["quarter_means"]] for r in rs])
        se = lambda x: x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")  # noqa: E731
        print(f"{key[0]} {key[1]:g} {key[2]:g} {'drift' if key[3] else 'stat '}{' quick' if key[4] else ''} | "
              f"{len(rs)} | {a.mean():8.1f}±{se(a):5.1f} | {f.mean():8.1f}±{se(f):5.1f} | "
              + " ".join(f"{x:7.1f}" for x in np.nanmean(q, axis=0))
              + f" | {np.mean([r['cpu_s'] for r in rs]):.1f}")
    print("\npaired by seed, drifting − stationary (area): mean ± se, seeds worse under drift")
    for key in sorted(by):
        if not key[3]:
            continue
        stat = {r["seed"]: r for r in by.get((key[0], key[1], key[2], False, key[4]), [])}
        d = np.array([r["area"] - stat[r["seed"]]["area"] for r in by[key] if r["seed"] in stat])
        s = np.array([stat[r["seed"]]["area"] for r in by[key] if r["seed"] in stat])
        if len(d):
            print(f"{key[0]} {key[1]:g}: {d.mean():+7.1f} ± {d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float('nan'):5.1f}"
                  f"  ({100 * d.mean() / abs(s.mean()):+.0f} % of |stationary|), {int((d < 0).sum())}/{len(d)} worse")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["timing", "grid", "summary"])
    p.add_argument("--tasks", nargs="+", default=sorted(TASKS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--only-drifting", action="store_true",
                   help="grid: only the drifting runs (the stationary ones do not depend on the drift)")
    args = p.parse_args()
    {"timing": timing, "grid": grid, "summary": summarise}[args.what](args)


if __name__ == "__main__":
    main()
