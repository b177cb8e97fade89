"""`python -m evals.tune_policy [--quick] [--only ring,cliff] [--out DIR]`: choose the `tracking`
policy's constants on the TUNING seeds only (never the test seeds).

For each candidate in `config.json` → `policy_tuning.candidates` (session fields added to
`{"preset": "tracking"}`), every tabular task is run from both static bases (chosen, as in
`evals.run`, on the same tuning seeds) and scored against the suite's targets: the stationary
controls within ±2 % and ≤ 1 change per 100 ticks, the share of the gap recovered from the
stationary-tuned base, and the paired change from the hindsight-tuned base. The candidate that
misses fewest targets (ties: the larger worst-case recovery, then the smaller worst loss) is the
one to write into `methods.tracking`; this script only reports, it does not edit the config.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import multiprocessing as mp
import pathlib
import sys
import time

import numpy as np

from . import harness
from .run import start_server

HERE = pathlib.Path(__file__).resolve().parent


def _metric(res, key):
    out = res.get(key, {})
    m = out.get("metric")
    if m is None or not math.isfinite(m) or out.get("diverged"):
        return math.nan
    return float(m)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evals.tune_policy", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="ring,cliff")
    ap.add_argument("--out", default=None)
    ap.add_argument("--config", default=str(HERE / "config.json"))
    args = ap.parse_args(argv)
    t_start = time.time()
    cfg = json.loads(pathlib.Path(args.config).read_text())
    groups = {g.strip() for g in args.only.split(",") if g.strip()}
    seeds = cfg["seeds"]["quick_tuning" if args.quick else "tuning"]
    candidates = cfg["policy_tuning"]["candidates"]
    names = []
    for i, cand in enumerate(candidates):
        name = f"cand{i}"
        session = {"preset": "tracking"}
        session.update(cand)
        cfg["methods"][name] = {"session": session}
        names.append(name)
    out_dir = pathlib.Path(args.out or (HERE / ("results-policy-tuning-quick" if args.quick
                                                else "results-policy-tuning")))
    out_dir.mkdir(parents=True, exist_ok=True)

    def log(msg):
        print(f"[{time.time() - t_start:7.1f}s] {msg}", flush=True)

    tasks = harness.tabular_tasks(cfg, args.quick, groups)
    srv = start_server(log)
    url = srv.url
    pool = mp.get_context("spawn").Pool(int(cfg.get("workers", 2)), initializer=harness.worker_init,
                                        initargs=(cfg, args.quick, groups, url))
    # Static runs do not depend on the policy: keep them between invocations (same task sizes).
    cache_file = out_dir / "static_cache.json"
    cache = json.loads(cache_file.read_text()) if cache_file.exists() else {}
    cache = cache if cache.get("task_cfg") == {n: t.cfg for n, t in tasks.items()} else {}
    try:
        static_keys = harness.tuning_keys(tasks, seeds)
        res = {k: v for k, v in cache.get("runs", {}).items() if k in static_keys}
        res.update(harness.run_jobs([k for k in static_keys if k not in res], pool, log, "static"))
        bases = {}
        for tname, task in tasks.items():
            hb, _ = harness.choose(task, res, seeds, drifting=not task.control)
            sb, _ = harness.choose(task, res, seeds, drifting=False)
            bases[tname] = {"hindsight": hb, "stationary": sb}
            log(f"  {tname}: hindsight {hb}, stationary {sb}")
        keys = []
        for tname, task in tasks.items():
            for which in ("hindsight", "stationary"):
                for s in seeds:
                    drifting = not task.control
                    keys.append(harness.job_key(tname, harness.STATIC, bases[tname][which], s, drifting))
                    for name in names:
                        keys.append(harness.job_key(tname, name, bases[tname][which], s, drifting))
        keys = [k for k in dict.fromkeys(keys) if k not in res]
        log(f"{len(keys)} policy runs on tuning seeds {seeds}")
        res.update(harness.run_jobs(keys, pool, log, "policy"))
        keep = {k: {"metric": v.get("metric"), "diverged": v.get("diverged")} for k, v in res.items()
                if json.loads(k)[1] == harness.STATIC}
        cache_file.write_text(json.dumps({"task_cfg": {n: t.cfg for n, t in tasks.items()}, "runs": keep},
                                         default=str))
    finally:
        pool.close()
        pool.join()
        srv.stop()

    rows = []
    for name, cand in zip(names, candidates):
        row = {"candidate": cand, "tasks": {}, "misses": 0}
        for tname, task in tasks.items():
            sign = 1.0 if task.higher_is_better else -1.0
            drifting = not task.control
            cell = {}
            for which in ("hindsight", "stationary"):
                b = bases[tname][which]
                rel, changes = [], []
                for s in seeds:
                    m = _metric(res, harness.job_key(tname, name, b, s, drifting))
                    ref = _metric(res, harness.job_key(tname, harness.STATIC, b, s, drifting))
                    rel.append(sign * (m - ref) / abs(ref))
                    hist = res.get(harness.job_key(tname, name, b, s, drifting), {}).get("history") or {}
                    applied = hist.get("applied") if isinstance(hist, dict) else None
                    if applied:
                        changes.append(100.0 * float(np.sum(applied)) / len(applied))
                cell[which] = {"improvement": float(np.nanmean(rel)),
                               "se": float(np.nanstd(rel, ddof=1) / math.sqrt(len(rel))) if len(rel) > 1 else math.nan,
                               "better": int(np.sum(np.array(rel) > 0)),
                               "changes_per_100": float(np.mean(changes)) if changes else math.nan}
            if task.control:
                ok = abs(cell["hindsight"]["improvement"]) <= 0.02 and \
                    (not math.isfinite(cell["hindsight"]["changes_per_100"]) or cell["hindsight"]["changes_per_100"] <= 1.0)
                row["misses"] += 0 if ok else 1
            else:
                hb, sb = bases[tname]["hindsight"], bases[tname]["stationary"]
                gaps, recs = [], []
                for s in seeds:
                    st = _metric(res, harness.job_key(tname, harness.STATIC, sb, s, True))
                    hi = _metric(res, harness.job_key(tname, harness.STATIC, hb, s, True))
                    po = _metric(res, harness.job_key(tname, name, sb, s, True))
                    gaps.append(st - hi)
                    recs.append(st - po)
                gap = float(np.mean(gaps))
                cell["recovered"] = float(np.mean(recs) / gap) if abs(gap) > 1e-12 * max(1, abs(np.mean(recs))) and hb != sb else math.nan
                if math.isfinite(cell["recovered"]) and cell["recovered"] < 0.5:
                    row["misses"] += 1
                if cell["hindsight"]["improvement"] < -0.05:
                    row["misses"] += 1
            row["tasks"][tname] = cell
        rows.append(row)
        log(f"{name} {cand}: {row['misses']} misses")

    lines = ["# tracking policy: constants chosen on tuning seeds", "",
             f"tuning seeds {seeds} ({'quick' if args.quick else 'full'} task sizes); bases chosen on the same seeds.",
             "improvement = paired (policy − static base)/|static base|, + = better; recovered = share of the gap"
             " static_stationary → static_hindsight closed from the stationary-tuned base.", ""]
    for row in rows:
        lines.append(f"## {json.dumps(row['candidate'])}: {row['misses']} target misses")
        lines.append("")
        lines.append("| task | from hindsight base | from stationary base | recovered | changes/100 ticks |")
        lines.append("|---|---|---|---|---|")
        for tname, cell in row["tasks"].items():
            h, s = cell["hindsight"], cell["stationary"]
            rec = cell.get("recovered", math.nan)
            lines.append(f"| {tname} | {100 * h['improvement']:+.1f}% ± {100 * h['se']:.1f} ({h['better']}/{len(seeds)}) |"
                         f" {100 * s['improvement']:+.1f}% ± {100 * s['se']:.1f} ({s['better']}/{len(seeds)}) |"
                         f" {'—' if not math.isfinite(rec) else f'{100 * rec:.0f}%'} | {h['changes_per_100']:.1f} |")
        lines.append("")
    (out_dir / "report.md").write_text("\n".join(lines))
    (out_dir / "results.json").write_text(json.dumps({"bases": bases, "rows": rows, "seeds": seeds},
                                                     indent=1, default=str))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
