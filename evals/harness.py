"""The generic harness: tuning on tuning seeds, paired test runs, statistics, targets.

A task is anything with `name`, `group`, `grid` (list of base dicts), `metric`,
`higher_is_better`, `control` and `run(method_cfg, base, seed, drifting, server_url) -> dict`
(the result carries at least `metric` and `diverged`, optionally `curve`, `history`,
`true_drift`). The tabular tasks live in `evals.tasks`; deep tasks are adapted from
`evals.deep` by `DeepTask`.
"""

from __future__ import annotations

import copy
import inspect
import json
import math
import time
import traceback
from typing import Any

import numpy as np

from . import service
from .tasks import KINDS, Task

STATIC = "static"


# --------------------------------------------------------------------------------------------
# configuration and tasks
# --------------------------------------------------------------------------------------------


def task_config(cfg: dict, name: str, quick: bool) -> dict:
    tc = cfg["tasks"][name]
    d = copy.deepcopy(cfg["task_defaults"].get(tc["kind"], {}))
    d.update(copy.deepcopy(tc))
    if quick:
        d.update(copy.deepcopy(cfg.get("quick", {}).get(tc["kind"], {})))
        d.update(copy.deepcopy(tc.get("quick", {})))
    return d


def tabular_tasks(cfg: dict, quick: bool, groups: set[str] | None) -> dict[str, Task]:
    out = {}
    for name, tc in cfg["tasks"].items():
        group = tc.get("group", tc["kind"])
        if groups is not None and group not in groups:
            continue
        out[name] = KINDS[tc["kind"]](name, task_config(cfg, name, quick))
    return out


class DeepTask(Task):
    """Adapter of an `evals.deep` task to the harness protocol (metric "area", higher is better).

    `evals.deep.run_episode_task(task, method_cfg, base, seed, server_url, quick)` is called; if it
    also takes a `drifting` keyword, stationary runs (for the stationary-tuned base) are possible,
    otherwise they are reported as n/a.
    """

    metric = "area"
    higher_is_better = True

    def __init__(self, name: str, spec: Any, quick: bool, cfg: dict):
        import evals.deep as deep

        self.name = name
        self.group = "deep"
        self.spec = spec
        self.quick = quick
        self.cfg = {"session_overrides": cfg.get("deep", {}).get("session_overrides", {})}
        self.cfg["session_overrides"].update(_spec_get(spec, "session_overrides", {}) or {})
        self.grid = [dict(g) for g in deep.tune_grid(name)]
        self.control = bool(_spec_get(spec, "control", False))
        # A DQN run costs ~30 s (40k steps): config "full_deep" / "quick_deep" may give the deep
        # tasks their own (fewer) seeds and a sub-grid so the deep part fits its time budget.
        qd = cfg.get("quick_deep" if quick else "full_deep", {}) or {}
        self.seeds = {"tuning": qd.get("tuning"), "test": qd.get("test")}
        if True:
            if qd.get("grid_max") and len(self.grid) > qd["grid_max"]:
                idx = np.linspace(0, len(self.grid) - 1, qd["grid_max"]).round().astype(int)
                self.grid = [self.grid[i] for i in sorted(set(idx.tolist()))]
        self._fn = deep.run_episode_task
        try:
            self._takes_drifting = "drifting" in inspect.signature(self._fn).parameters
        except (TypeError, ValueError):
            self._takes_drifting = False

    def run(self, method_cfg, base, seed, drifting, server_url=None):
        kwargs = {}
        if self._takes_drifting:
            kwargs["drifting"] = bool(drifting and not self.control)
        elif not drifting and not self.control:
            raise service.NotAvailable("n/a (deep task has no stationary variant)")
        try:
            out = dict(self._fn(self.name, method_cfg, base, seed, server_url, self.quick, **kwargs))
        except Exception as e:  # a config the server refuses is "n/a", as for the tabular tasks
            if getattr(e, "status", None) in (400, 422) and method_cfg is not None:
                raise service.NotAvailable(service._reason(e)) from e
            raise
        out.setdefault("metric", out.get("area", math.nan))
        out.setdefault("diverged", False)
        if out.get("episode_end_step") is not None:
            out.setdefault("curve_x", out["episode_end_step"])
        # per-tick true drift from the drift trace (|speed| of the drift coordinate, and z)
        tr = out.get("drift_trace")
        if isinstance(tr, dict) and tr.get("step"):
            out["true_drift_episode"] = out.get("true_drift")
            td = {"tick": tr["step"]}
            if tr.get("speed") is not None:
                td["speed"] = [abs(float(v)) for v in tr["speed"]]
            if tr.get("z") is not None:
                td["z"] = [float(v) for v in tr["z"]]
            out["true_drift"] = td
        out["history"] = normalise_history(out.get("history"))
        return out


def normalise_history(h):
    """Accept the client's `history_arrays` names (pl, curv, kink smoothed) as well as ours."""
    if not isinstance(h, dict) or not h.get("tick"):
        return h if isinstance(h, dict) and h.get("tick") else None
    h = dict(h)
    for p in ("pl", "curv", "kink"):
        if "smoothed_" + p not in h and p in h:
            h["smoothed_" + p] = h[p]
    return h


def _spec_get(spec, key, default=None):
    if isinstance(spec, dict):
        return spec.get(key, default)
    return getattr(spec, key, default)


def deep_tasks(cfg: dict, quick: bool) -> tuple[dict[str, Task], str | None]:
    """The deep tasks (config `deep.tasks` names them; by default every task that is not held
    out, with its control), or ({}, why not)."""
    try:
        import evals.deep as deep  # noqa: F401 - lazy: may need torch
    except Exception as e:  # noqa: BLE001 - any import failure means "skip with a note"
        return {}, f"evals.deep not importable ({type(e).__name__}: {e})"
    try:
        specs = dict(deep.TASKS)
        specs.update(getattr(deep, "CONTROLS", {}))
        only = cfg.get("deep", {}).get("tasks")
        if only is not None:
            unknown = sorted(set(only) - set(specs))
            if unknown:
                return {}, f"config deep.tasks names unknown deep tasks {unknown}; known: {sorted(specs)}"
            specs = {n: s for n, s in specs.items() if n in only}
        else:
            specs = {n: s for n, s in specs.items() if not _spec_get(s, "held_out", False)}
        return {n: DeepTask(n, spec, quick, cfg) for n, spec in specs.items()}, None
    except Exception as e:  # noqa: BLE001
        return {}, f"evals.deep failed to describe its tasks ({type(e).__name__}: {e})"


def all_tasks(cfg: dict, quick: bool, groups: set[str] | None):
    tasks = tabular_tasks(cfg, quick, groups)
    note = None
    if groups is None or "deep" in groups:
        dt, note = deep_tasks(cfg, quick)
        tasks.update(dt)
    return tasks, note


# --------------------------------------------------------------------------------------------
# jobs (run in worker processes)
# --------------------------------------------------------------------------------------------

_W: dict[str, Any] = {}


def worker_init(cfg: dict, quick: bool, groups, url: str | None):
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:  # one BLAS thread per worker: two workers already fill the two cores
        import threadpoolctl  # type: ignore

        threadpoolctl.threadpool_limits(1)
    except Exception:  # noqa: BLE001
        pass
    _W["cfg"], _W["quick"], _W["groups"], _W["url"] = cfg, quick, groups, url
    _W["tasks"] = None


def _tasks():
    if _W.get("tasks") is None:
        _W["tasks"], _ = all_tasks(_W["cfg"], _W["quick"], _W["groups"])
    return _W["tasks"]


def job_key(task: str, method: str, base: dict, seed: int, drifting: bool) -> str:
    return json.dumps([task, method, base, int(seed), bool(drifting)], sort_keys=True)


def run_job(key: str) -> tuple[str, dict]:
    task_name, method, base, seed, drifting = json.loads(key)
    t0, c0 = time.time(), time.process_time()
    try:
        task = _tasks()[task_name]
        mcfg = None
        if method != STATIC and not _W["url"]:
            raise service.NotAvailable("n/a (no server)")
        if method != STATIC:
            mcfg = service.method_config(_W["cfg"], task.cfg, method, base)
        out = task.run(mcfg, base, seed, drifting, _W["url"])
        if mcfg is not None:
            out["session_config"] = mcfg["session_config"]
            out["snapshot_mode"] = service.snapshot_mode()
    except service.NotAvailable as e:
        out = {"na": str(e)}
    except Exception as e:  # noqa: BLE001 - one failed run must not stop the suite
        out = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()[-2000:]}
    out["wall_s"] = time.time() - t0
    out["worker_cpu_s"] = time.process_time() - c0  # this worker's CPU (not the server's)
    return key, out


def run_jobs(keys: list[str], pool, log, label: str, transform=None, cache=None, sink=None,
             fingerprint=None, counts: dict | None = None) -> dict[str, dict]:
    """Run `keys` (in the pool, or in-process without one). `transform(key, out)` slims each
    result as it arrives; with `cache` ({key: (fingerprint, result)}) a key whose fingerprint
    matches is not run again, and `counts["reused"]` (if given) grows by their number; `sink`
    (a text file) gets one JSON line per finished run, so an interrupted run can be resumed
    (`--resume`)."""
    results: dict[str, dict] = {}
    todo = []
    for k in keys:
        hit = (cache or {}).get(k)
        if hit is not None and fingerprint is not None and hit[0] == fingerprint(k):
            results[k] = hit[1]
        else:
            todo.append(k)
    if counts is not None:
        counts["reused"] = counts.get("reused", 0) + len(keys) - len(todo)
    if len(todo) < len(keys):
        log(f"  [{label}] {len(keys) - len(todo)} runs reused from the resume file")
    if not todo:
        return results
    t0 = time.time()
    n = len(todo)
    it = pool.imap_unordered(run_job, todo) if pool is not None else map(run_job, todo)
    for i, (key, out) in enumerate(it, 1):
        if "error" in out:
            log(f"  [{label}] ERROR {key}: {out['error']}")
        out = transform(key, out) if transform is not None else out
        results[key] = out
        if sink is not None:
            sink.write(json.dumps({"key": key, "fp": fingerprint(key) if fingerprint else None,
                                   "out": _json_safe(out)}) + "\n")
            sink.flush()
        if i == n or i % max(1, n // 10) == 0:
            log(f"  [{label}] {i}/{n} runs, {time.time() - t0:.0f} s")
    return results


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None if math.isnan(obj) else (1e308 if obj > 0 else -1e308)
    return obj


# --------------------------------------------------------------------------------------------
# tuning
# --------------------------------------------------------------------------------------------


def task_seeds(task: Task, seeds: list[int], which: str) -> list[int]:
    """The task's own seeds when it has an override (quick deep runs), else the common ones."""
    own = getattr(task, "seeds", None) or {}
    return list(own.get(which) or seeds)


def tuning_keys(tasks: dict[str, Task], seeds: list[int]) -> list[str]:
    keys = []
    for name, task in tasks.items():
        modes = [False] if task.control else [True, False]
        for g in task.grid:
            for s in task_seeds(task, seeds, "tuning"):
                for drifting in modes:
                    keys.append(job_key(name, STATIC, g, s, drifting))
    return keys


def choose(task: Task, res: dict, seeds: list[int], drifting: bool):
    """Best grid point on the tuning seeds (mean metric; a diverged/failed run counts as worst)."""
    seeds = task_seeds(task, seeds, "tuning")
    rows = []
    for g in task.grid:
        vals = []
        for s in seeds:
            out = res.get(job_key(task.name, STATIC, g, s, drifting), {})
            if "na" in out:
                vals = None
                break
            m = out.get("metric", math.nan)
            vals.append(m if (m is not None and math.isfinite(m) and not out.get("diverged")) else math.nan)
        if vals is None:
            rows.append({"base": g, "mean": None, "na": True})
            continue
        v = np.array(vals, float)
        worst = np.isnan(v).any()
        rows.append({"base": g, "mean": None if worst else float(v.mean()), "values": vals})
    ok = [r for r in rows if r.get("mean") is not None]
    if not ok:
        return None, rows
    sign = -1.0 if task.higher_is_better else 1.0
    best = min(ok, key=lambda r: sign * r["mean"])
    return best["base"], rows


# --------------------------------------------------------------------------------------------
# test runs
# --------------------------------------------------------------------------------------------


def test_plan(tasks, bases: dict, cfg: dict, seeds: list[int]):
    """{task: {label: {seed: key}}} and the unique keys. Labels: static_hindsight,
    static_stationary and `<method>@<base>` for every schedule method and base."""
    plan: dict[str, dict[str, dict[int, str | None]]] = {}
    keys: list[str] = []
    for name, task in tasks.items():
        drifting = not task.control
        b = bases[name]
        labels: dict[str, tuple[str, dict | None]] = {
            "static_hindsight": (STATIC, b.get("hindsight")),
            "static_stationary": (STATIC, b.get("stationary")),
        }
        for m in cfg["schedule_methods"]:
            for which in cfg["bases"]:
                labels[f"{m}@{which}"] = (m, b.get(which))
        plan[name] = {}
        for label, (method, base) in labels.items():
            plan[name][label] = {}
            for s in task_seeds(task, seeds, "test"):
                if base is None:
                    plan[name][label][s] = None
                    continue
                k = job_key(name, method, base, s, drifting)
                plan[name][label][s] = k
                if k not in keys:
                    keys.append(k)
    return plan, keys


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------


def mean_se(x) -> tuple[float, float]:
    x = np.asarray([v for v in x if v is not None and math.isfinite(v)], float)
    if len(x) == 0:
        return math.nan, math.nan
    if len(x) == 1:
        return float(x[0]), math.nan
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(len(x)))


def pearson(x, y) -> float:
    x, y = np.asarray(x, float), np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if len(x) < 3 or x.std() == 0 or y.std() == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


PROXIES = ["raw_pl", "raw_curv", "raw_kink", "smoothed_pl", "smoothed_curv", "smoothed_kink",
           "raw_drift_z", "smoothed_drift_z", "drift_q_ratio"]


def true_drift_series(td, hist_ticks) -> dict[str, np.ndarray]:
    """Normalise a task's `true_drift` to {name: values aligned with the history's ticks}."""
    out: dict[str, np.ndarray] = {}
    if td is None or hist_ticks is None:
        return out
    ticks = np.asarray(hist_ticks, float)
    if isinstance(td, dict):
        tt = td.get("tick")
        for name, vals in td.items():
            if name == "tick" or not isinstance(vals, (list, tuple, np.ndarray)):
                continue
            vals = np.asarray(vals, float)
            if tt is not None and len(tt) == len(vals):
                lookup = dict(zip(np.asarray(tt, float).tolist(), vals.tolist()))
                out[name] = np.array([lookup.get(t, math.nan) for t in ticks.tolist()])
            elif len(vals) == len(ticks):
                out[name] = vals
    elif isinstance(td, (list, tuple, np.ndarray)):
        vals = np.asarray(td, float)
        if len(vals) == len(ticks):
            out["drift"] = vals
    return out


def run_summary(out: dict) -> dict:
    """Scalars of one run (kept for every seed in results.json)."""
    s = {k: out[k] for k in out if isinstance(out[k], (int, float, bool, str)) or out[k] is None}
    s.pop("traceback", None)
    hist = out.get("history")
    if isinstance(hist, dict) and hist.get("tick"):
        applied = np.asarray(hist.get("applied", []), float)
        n_ticks = len(hist["tick"])
        s["ticks"] = n_ticks
        s["changes"] = int(np.nansum(applied)) if len(applied) else None
        s["changes_per_100_ticks"] = (100.0 * s["changes"] / n_ticks) if n_ticks and s["changes"] is not None else None
        for k in ("eta", "depth", "budget"):
            v = np.asarray(hist.get(k, []), float)
            if len(v) and np.isfinite(v).any():
                s[f"{k}_mean"] = float(np.nanmean(v))
        td = true_drift_series(out.get("true_drift"), hist["tick"])
        corr = {}
        for dname, dvals in td.items():
            for p in PROXIES:
                if p in hist:
                    corr[f"{p}~{dname}"] = pearson(hist[p], dvals)
        s["corr"] = corr
    return s


def _better(m, ref, hib):
    return (m > ref) if hib else (m < ref)


def compare(task: Task, plan_t: dict, results: dict, seeds: list[int]) -> dict:
    """Per label: metric mean ± se, paired relative difference vs static_hindsight and vs the
    static learner with the same base (± se), seeds better, divergences, changes/100 ticks."""
    hib = task.higher_is_better
    seeds = task_seeds(task, seeds, "test")

    def metric_of(label):
        vals, na, err = [], None, None
        for s in seeds:
            k = plan_t[label].get(s)
            if k is None:
                return None, "n/a (no base: tuning unavailable)", None
            out = results.get(k, {})
            if "na" in out:
                return None, out["na"], None
            if "error" in out:
                err = out["error"]
                vals.append(math.nan)
                continue
            m = out.get("metric", math.nan)
            vals.append(math.nan if out.get("diverged") or m is None else float(m))
        return vals, na, err

    table = {}
    ref_vals, _, _ = metric_of("static_hindsight")
    for label in plan_t:
        vals, na, err = metric_of(label)
        row: dict[str, Any] = {"label": label}
        if vals is None:
            row["na"] = na
            table[label] = row
            continue
        outs = [results.get(plan_t[label][s], {}) for s in seeds]
        row["per_seed"] = vals
        row["diverged"] = int(sum(bool(o.get("diverged")) for o in outs))
        row["errors"] = int(sum("error" in o for o in outs))
        if err:
            row["error"] = err
        row["mean"], row["se"] = mean_se(vals)
        for phase in ("regret_burn_in", "regret_moving"):
            pv = [o.get(phase) for o in outs]
            if all(isinstance(v, (int, float)) for v in pv):
                row[f"{phase}_mean"] = float(np.mean(pv))
        cpt = [o.get("_summary", {}).get("changes_per_100_ticks") for o in outs]
        cpt = [c for c in cpt if c is not None]
        if cpt:
            row["changes_per_100_ticks"] = float(np.mean(cpt))
            row["changes_per_100_ticks_max"] = float(np.max(cpt))
        own = "static_stationary" if label.endswith("@stationary") else "static_hindsight"
        for refname, rv in (("hindsight", ref_vals), ("own", metric_of(own)[0])):
            if rv is None:
                continue
            d = [(m - r) / abs(r) if (math.isfinite(m) and math.isfinite(r) and r != 0) else math.nan
                 for m, r in zip(vals, rv)]
            row[f"rel_{refname}"], row[f"rel_{refname}_se"] = mean_se(d)
            row[f"better_{refname}"] = int(sum(
                1 for m, r in zip(vals, rv) if math.isfinite(m) and math.isfinite(r) and _better(m, r, hib)))
            row["n"] = len(seeds)
        table[label] = row
    return table


def correlations(task: Task, plan_t: dict, results: dict, seeds: list[int]) -> dict:
    """Mean ± se over seeds of Pearson(proxy, true drift) per schedule label."""
    seeds = task_seeds(task, seeds, "test")
    out = {}
    for label in plan_t:
        if label.startswith("static"):
            continue
        per: dict[str, list] = {}
        for s in seeds:
            k = plan_t[label].get(s)
            summ = results.get(k, {}).get("_summary", {}) if k else {}
            for name, v in (summ.get("corr") or {}).items():
                per.setdefault(name, []).append(v)
        if per:
            out[label] = {name: mean_se(v) for name, v in per.items()}
    return out


# --------------------------------------------------------------------------------------------
# targets
# --------------------------------------------------------------------------------------------


def improvement(rel: float, hib: bool) -> float:
    """Relative improvement (positive = better) from a relative difference (m − ref)/|ref|."""
    return rel if hib else -rel


def recovered_se(st: dict, hs: dict, pol: dict) -> float:
    """Standard error of the recovered share R = mean(a)/mean(b), a = static_stationary − policy
    and b = static_stationary − static_hindsight per seed (paired): the ratio estimator's
    first-order (delta-method) error sd(a − R·b)/(√n·|mean b|). NaN without paired seeds."""
    if not all("per_seed" in r for r in (st, hs, pol)):
        return math.nan
    s, h, p = (np.asarray(r["per_seed"], float) for r in (st, hs, pol))
    if not (len(s) == len(h) == len(p)):
        return math.nan
    ok = np.isfinite(s) & np.isfinite(h) & np.isfinite(p)
    a, b = (s - p)[ok], (s - h)[ok]
    if len(a) < 2 or b.mean() == 0:
        return math.nan
    r = a.mean() / b.mean()
    return float((a - r * b).std(ddof=1) / math.sqrt(len(a)) / abs(b.mean()))


def targets(tasks: dict, tables: dict, cfg: dict, results: dict) -> dict:
    tc = cfg["targets"]
    out = {}
    drifting = [n for n, t in tasks.items() if not t.control and n in tables]
    controls = [n for n, t in tasks.items() if t.control and n in tables]
    for m in cfg["schedule_methods"]:
        res: dict[str, Any] = {}
        # (a) stationary controls
        cells, verdicts = {}, []
        for n in controls:
            row = tables[n].get(f"{m}@hindsight", {})
            if "na" in row or "rel_own" not in row:
                cells[n] = row.get("na", "n/a")
                continue
            rel = row["rel_own"]
            cpt = row.get("changes_per_100_ticks")
            ok = abs(rel) <= tc["stationary_tolerance"] and (cpt is not None and cpt <= tc["max_changes_per_100_ticks"])
            cells[n] = {"rel": rel, "rel_se": row.get("rel_own_se"), "changes_per_100_ticks": cpt, "pass": ok}
            verdicts.append(ok)
        res["a"] = {"cells": cells, "verdict": _verdict(verdicts)}
        # (b) recovery from the stationary-tuned base
        cells, verdicts = {}, []
        for n in drifting:
            t = tables[n]
            pol, hs, st = t.get(f"{m}@stationary", {}), t.get("static_hindsight", {}), t.get("static_stationary", {})
            if any("na" in r or "mean" not in r for r in (pol, hs, st)):
                cells[n] = next((r["na"] for r in (pol, hs, st) if "na" in r), "n/a")
                continue
            gap = st["mean"] - hs["mean"]
            if not math.isfinite(gap) or abs(gap) < tc["min_gap_for_recovery"] * abs(hs["mean"]):
                cells[n] = {"gap_rel": gap / abs(hs["mean"]) if hs["mean"] else math.nan,
                            "note": "no gap (stationary-tuned base = or ≈ hindsight base)", "pass": None}
                continue
            rec = (st["mean"] - pol["mean"]) / gap
            ok = math.isfinite(rec) and rec >= tc["recover_fraction"]
            cells[n] = {"recovered": rec, "recovered_se": recovered_se(st, hs, pol),
                        "gap_rel": gap / abs(hs["mean"]), "pass": ok}
            # Where the gap lies (regret tasks with a burn-in): the verdict above is the target's
            # own definition; these say how much of the gap a policy at base on the stationary
            # burn-in could not touch, and what it recovered over the moving phase alone.
            if all("regret_moving_mean" in r for r in (pol, hs, st)):
                gap_mv = st["regret_moving_mean"] - hs["regret_moving_mean"]
                cells[n]["burn_in_share"] = (st["regret_burn_in_mean"] - hs["regret_burn_in_mean"]) / gap
                cells[n]["recovered_moving"] = ((st["regret_moving_mean"] - pol["regret_moving_mean"]) / gap_mv
                                                if abs(gap_mv) > 1e-12 * abs(gap) else math.nan)
            verdicts.append(ok)
        res["b"] = {"cells": cells, "verdict": _verdict(verdicts)}
        # (c) from the hindsight-tuned base
        cells, verdicts, n_better = {}, [], 0
        for n in drifting:
            row = tables[n].get(f"{m}@hindsight", {})
            if "na" in row or "rel_hindsight" not in row:
                cells[n] = row.get("na", "n/a")
                continue
            imp = improvement(row["rel_hindsight"], tasks[n].higher_is_better)
            not_worse = math.isfinite(imp) and imp >= -tc["max_worse"]
            better = math.isfinite(imp) and imp >= tc["min_better"]
            n_better += better
            cells[n] = {"improvement": imp, "se": row.get("rel_hindsight_se"), "not_worse": not_worse, "better": better}
            verdicts.append(not_worse)
        v = _verdict(verdicts)
        if v == "PASS" and n_better < tc["min_better_tasks"]:
            v = "MISS"
        res["c"] = {"cells": cells, "n_better": n_better, "verdict": v}
        # (d) divergence
        div, runs, errors = 0, 0, 0
        for n in tables:
            for label, row in tables[n].items():
                if label.startswith(m + "@") and "per_seed" in row:
                    div += row.get("diverged", 0)
                    errors += row.get("errors", 0)
                    runs += len(row["per_seed"]) - row.get("errors", 0)
        res["d"] = {"diverged": div, "runs": runs, "errors": errors,
                    "verdict": ("n/a" if runs == 0 else ("PASS" if div == 0 else "MISS"))}
        out[m] = res
    # (d) for the static learners too (a diverging baseline would make every comparison moot)
    div = sum(tables[n][lab].get("diverged", 0) for n in tables for lab in tables[n] if lab.startswith("static"))
    out["_static_diverged"] = div
    return out


def _verdict(vs: list) -> str:
    if not vs:
        return "n/a"
    return "PASS" if all(vs) else "MISS"
