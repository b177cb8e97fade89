"""`python -m evals.run [--quick] [--only ring,cliff,planning,deep] [--out DIR]` (from the repo root).

Phases: (1) tuning of the static learners on the tuning seeds, under drift (→ the hindsight-tuned
base) and on the stationary version of each task (→ the stationary-tuned base); (2) paired test
runs on the test seeds: both statics and every schedule method from both bases; (3) statistics,
targets, report.md, results.json and figures in --out.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import multiprocessing as mp
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np

from . import harness, report, service

HERE = pathlib.Path(__file__).resolve().parent
GROUPS = ("ring", "cliff", "planning", "deep")


def git_commit() -> dict:
    def run(*args):
        try:
            return subprocess.run(["git", *args], cwd=HERE.parent, capture_output=True, text=True,
                                  timeout=10).stdout.strip()
        except Exception:  # noqa: BLE001
            return None

    return {"commit": run("rev-parse", "HEAD"),
            "dirty_files": len((run("status", "--porcelain") or "").splitlines())}


def start_server(log):
    """One ServerProcess for the whole run (sessions are independent)."""
    try:
        from htsched.server import ServerProcess
    except Exception as e:  # noqa: BLE001
        log(f"no htsched client/server helper ({e}); schedule methods will be n/a")
        return None
    try:
        srv = ServerProcess()
        srv.start()
        log(f"server {srv.url} (pid {srv.pid})")
        return srv
    except Exception as e:  # noqa: BLE001
        log(f"could not start the server ({type(e).__name__}: {e}); schedule methods will be n/a")
        return None


def _slim(out: dict, keep_curves: bool) -> dict:
    s = harness.run_summary(out)
    if keep_curves:
        for k in ("session_config", "curve", "curve_x", "history", "true_drift", "eta_applied", "tracking_error",
                  "regret_curve", "depth_applied", "budget_applied"):
            if k in out and out[k] is not None:
                s[k] = report.compact(out[k])
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evals.run", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer steps and seeds (≤ 5 min)")
    ap.add_argument("--only", default=None, help="comma list of groups: " + ",".join(GROUPS))
    ap.add_argument("--out", default=None, help="output folder (default evals/results[-quick])")
    ap.add_argument("--config", default=str(HERE / "config.json"))
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--no-server", action="store_true", help="static learners only")
    ap.add_argument("--resume", action="store_true",
                    help="reuse the runs recorded in OUT/runs.jsonl by an interrupted run (same "
                         "task and method configs, same server binary)")
    args = ap.parse_args(argv)

    t_start = time.time()
    cfg = json.loads(pathlib.Path(args.config).read_text())
    groups = None
    if args.only:
        groups = {g.strip() for g in args.only.split(",") if g.strip()}
        bad = groups - set(GROUPS)
        if bad:
            ap.error(f"unknown group(s) {sorted(bad)}; choose from {GROUPS}")
    out_dir = pathlib.Path(args.out or (HERE / ("results-quick" if args.quick else "results")))
    out_dir.mkdir(parents=True, exist_ok=True)
    log_file = open(out_dir / "run.log", "w")

    def log(msg):
        line = f"[{time.time() - t_start:7.1f}s] {msg}"
        print(line, flush=True)
        log_file.write(line + "\n")
        log_file.flush()

    seeds = cfg["seeds"]
    tune_seeds = seeds["quick_tuning"] if args.quick else seeds["tuning"]
    test_seeds = seeds["quick_test"] if args.quick else seeds["test"]
    assert not set(tune_seeds) & set(test_seeds), "tuning and test seeds must be disjoint"

    tasks, deep_note = harness.all_tasks(cfg, args.quick, groups)
    if deep_note:
        log(f"deep tasks skipped: {deep_note}")
    log(f"tasks: {', '.join(tasks)}; tuning seeds {tune_seeds}; test seeds {test_seeds}")

    srv = None if args.no_server else start_server(log)
    url = srv.url if srv is not None else None

    def on_term(signum, frame):  # a SIGTERM stops the pool and the server like Ctrl-C does
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    binary = _binary_identity()
    rep_seed = test_seeds[0]

    def fingerprint(key):
        name, method, base, _seed, _drifting = json.loads(key)
        task = tasks[name]
        parts = [getattr(task, "cfg", {}), args.quick]
        if method != harness.STATIC:
            parts += [service.method_config(cfg, task.cfg, method, base), binary]
        return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()

    resume_path = out_dir / "runs.jsonl"
    cache = {}
    if args.resume and resume_path.exists():
        for line in resume_path.read_text().splitlines():
            try:
                rec = json.loads(line)
                cache[rec["key"]] = (rec["fp"], rec["out"])
            except (ValueError, KeyError):
                continue
        log(f"resume: {len(cache)} recorded runs in {resume_path}")
    sink = open(resume_path, "a" if args.resume else "w")

    def slim_tune(key, out):
        return harness.run_summary(out)

    def slim_test(key, out):
        seed = json.loads(key)[3]
        slim = _slim(out, keep_curves=(seed == rep_seed))
        slim["_summary"] = harness.run_summary(out)
        return slim
    workers = args.workers or int(cfg.get("workers", 2))
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(workers, initializer=harness.worker_init, initargs=(cfg, args.quick, groups, url)) \
        if workers > 1 else None
    if pool is None:
        harness.worker_init(cfg, args.quick, groups, url)
    timings = {}
    try:
        # (1) tuning -----------------------------------------------------------------------
        t0 = time.time()
        keys = harness.tuning_keys(tasks, tune_seeds)
        keys.sort(key=lambda k: _cost_rank(tasks, k))
        log(f"tuning: {len(keys)} static runs")
        counts: dict = {}
        tune_res = harness.run_jobs(keys, pool, log, "tune", slim_tune, cache, sink, fingerprint,
                                    counts)
        timings["tuning_s"] = time.time() - t0
        bases, tuning = {}, {}
        for name, task in tasks.items():
            hb, hrows = harness.choose(task, tune_res, tune_seeds, drifting=not task.control)
            sb, srows = harness.choose(task, tune_res, tune_seeds, drifting=False)
            bases[name] = {"hindsight": hb, "stationary": sb}
            tuning[name] = {"hindsight": hb, "stationary": sb, "grid_drifting": hrows,
                            "grid_stationary": srows, "metric": task.metric,
                            "higher_is_better": task.higher_is_better}
            log(f"  {name}: hindsight base {hb}, stationary base {sb}")
        # (2) test runs --------------------------------------------------------------------
        t0 = time.time()
        plan, keys = harness.test_plan(tasks, bases, cfg, test_seeds)
        keys.sort(key=lambda k: _cost_rank(tasks, k))
        log(f"test: {len(keys)} runs")
        results = harness.run_jobs(keys, pool, log, "test", slim_test, cache, sink, fingerprint,
                                   counts)
        timings["test_s"] = time.time() - t0
        # Runs taken from the resume file make the times above those of this invocation only.
        timings["reused_runs"] = counts.get("reused", 0)
    except KeyboardInterrupt:
        if pool is not None:
            pool.terminate()
            pool = None
        if srv is not None:
            srv.stop()
            srv = None
        log("interrupted")
        return 130
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        server_info = service.server_version(url) if url else None
        if srv is not None:
            srv.stop()

    # (3) statistics, targets, outputs ---------------------------------------------------------
    sink.close()
    tables, corr = {}, {}
    for name, task in tasks.items():
        tables[name] = harness.compare(task, plan[name], results, test_seeds)
        corr[name] = harness.correlations(task, plan[name], results, test_seeds)
    tg = harness.targets(tasks, tables, cfg, results)
    timings["total_s"] = time.time() - t_start
    per_task_wall = {}
    for k, out in results.items():
        per_task_wall[json.loads(k)[0]] = per_task_wall.get(json.loads(k)[0], 0.0) + out.get("wall_s", 0.0)
    for k, out in tune_res.items():
        per_task_wall[json.loads(k)[0]] = per_task_wall.get(json.loads(k)[0], 0.0) + out.get("wall_s", 0.0)
    timings["job_wall_s_per_task"] = per_task_wall
    cpu = {}
    for k, out in list(results.items()) + list(tune_res.items()):
        cpu[json.loads(k)[0]] = cpu.get(json.loads(k)[0], 0.0) + out.get("worker_cpu_s", 0.0)
    timings["worker_cpu_s_per_task"] = cpu

    doc = {
        "quick": args.quick, "groups": sorted(groups) if groups else list(GROUPS),
        "git": git_commit(), "server": server_info, "config": cfg,
        "deep_note": deep_note, "seeds": {"tuning": tune_seeds, "test": test_seeds},
        "representative_seed": rep_seed,
        "tasks": {n: {"metric": t.metric, "higher_is_better": t.higher_is_better, "control": t.control,
                      "group": t.group, "params": getattr(t, "cfg", {})} for n, t in tasks.items()},
        "tuning": tuning, "tables": tables, "correlations": corr, "targets": tg, "timings": timings,
        "plan": plan,
        "runs": {k: {kk: vv for kk, vv in v.items() if kk != "_summary"} for k, v in results.items()},
        "python": sys.version.split()[0],
    }
    (out_dir / "results.json").write_text(json.dumps(report.jsonable(doc), indent=1))
    md = report.markdown(doc, tasks)
    (out_dir / "report.md").write_text(md)
    figs = report.figures(doc, tasks, out_dir)
    log(f"wrote {out_dir}/results.json, report.md and {len(figs)} figures")
    log(f"total {timings['total_s']:.0f} s (tuning {timings['tuning_s']:.0f} s, test {timings['test_s']:.0f} s)")
    print()
    print(report.targets_markdown(doc))
    log_file.close()
    return 0


def _binary_identity():
    """Which server binary answered (path, size, mtime): schedule runs are only reused by
    --resume when the binary is the same."""
    try:
        from htsched.server import find_binary

        path = find_binary()
        st = os.stat(path)
        return [str(path), st.st_size, st.st_mtime_ns]
    except Exception:  # noqa: BLE001
        return None


def _cost_rank(tasks, key):
    """Long jobs first, so the two workers finish together (deep, planning, ring, cliff); then
    by task, seed and drift so consecutive runs reuse a worker's cached exact solutions."""
    name, _method, _base, seed, drifting = json.loads(key)
    group = tasks[name].group if name in tasks else ""
    return ({"deep": 0, "planning": 1, "ring": 2, "cliff": 3}.get(group, 4), name, seed, drifting)


if __name__ == "__main__":
    sys.exit(main())
