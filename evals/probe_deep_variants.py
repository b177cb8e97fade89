"""`python -m evals.probe_deep_variants --tasks acrobot_stationary acrobot --lr 1e-3 --variants '{}' '{"eta_range_down": 1}'`:
paired comparison of `tracking` variants against the static DQN learner of the same base, on
the TUNING seeds (1000–1002 by default; nothing here is meant for test seeds).

For each task, variant (session fields as JSON over the `tracking` preset) and seed it runs the
deep task through the service and prints the paired relative change of the learning-curve area
against the static learner (+ is better), the schedule changes per 100 ticks, and which branch
moved η (ticks with detected drift, ticks with the noise multiplier below 1). Round 11 of the
policy tuning used it (evals/results-policy-tuning/round11/README.md).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import pathlib

import numpy as np

from . import harness, service

HERE = pathlib.Path(__file__).resolve().parent
_STATE: dict = {}


def _col(hist: dict, name: str) -> np.ndarray:
    return np.array([np.nan if v is None else float(v) for v in hist.get(name, [])], float)


def run_variant(cfg: dict, task, lr: float, seed: int, variant: str | None,
                url: str | None) -> dict:
    """One run of a deep `task` at base lr `lr`: the static learner when `variant` is None,
    else `tracking` with the session fields of `variant` (JSON) over the preset."""
    # the grid point of this lr (the suite's bases carry the grid's other fields, e.g. nu)
    base = next((dict(g) for g in task.grid if g.get("lr") == lr), {"lr": lr})
    drifting = not task.control
    if variant is None:
        return task.run(None, base, seed, drifting)
    mc = service.method_config(cfg, task.cfg, "tracking", base)
    mc["session_config"].update(json.loads(variant))
    return task.run(mc, base, seed, drifting, url)


def _job(x):
    task_name, lr, seed, variant = x
    if "tasks" not in _STATE:  # once per worker process
        _STATE["tasks"] = harness.deep_tasks(_STATE["cfg"], False)[0]
    task = _STATE["tasks"][task_name]
    out = run_variant(_STATE["cfg"], task, lr, seed, variant, _STATE["url"])
    if variant is None:
        return x, out["metric"], {}
    h = out["history"] or {}
    eta = _col(h, "eta")
    info = {
        "changes_per_100_ticks": 100.0 * int(np.sum(np.diff(eta) != 0)) / max(1, len(eta)),
        "detected": float(np.nanmean(_col(h, "drift_detected"))) if len(eta) else np.nan,
        "noise_cut": float(np.nanmean(_col(h, "drift_noise_multiplier") < 1)) if len(eta) else np.nan,
        "mean_eta_rel": float(np.nanmean(eta) / lr) if len(eta) else np.nan,
        "diverged": bool(out.get("diverged")),
    }
    return x, out["metric"], info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(HERE / "config.json"))
    ap.add_argument("--tasks", nargs="+", required=True)
    ap.add_argument("--lr", type=float, required=True, help="the base learning rate (both arms)")
    ap.add_argument("--variants", nargs="+", default=["{}"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()

    from htsched.server import ServerProcess

    cfg = json.loads(pathlib.Path(args.config).read_text())
    assert not set(args.seeds) & set(cfg["seeds"]["test"]), "tuning seeds only"
    assert not set(args.seeds) & set(cfg["full_deep"]["test"]), "tuning seeds only"
    with ServerProcess() as srv:
        _STATE.update(url=srv.url, cfg=cfg)
        jobs = [(t, args.lr, s, v) for t in args.tasks for s in args.seeds
                for v in [None] + list(args.variants)]
        with mp.get_context("fork").Pool(args.workers, initializer=harness.worker_init,
                                         initargs=(cfg, False, None, srv.url)) as pool:
            res = {r[0]: r[1:] for r in pool.map(_job, jobs)}
    for t in args.tasks:
        static = {s: res[(t, args.lr, s, None)][0] for s in args.seeds}
        print(f"{t} (lr {args.lr:g}): static area " + ", ".join(f"{static[s]:.1f}" for s in args.seeds))
        for v in args.variants:
            runs = [res[(t, args.lr, s, v)] for s in args.seeds]
            rel = np.array([(m - static[s]) / abs(static[s]) for (m, _), s in zip(runs, args.seeds)])
            se = rel.std(ddof=1) / np.sqrt(len(rel)) if len(rel) > 1 else np.nan
            infos = [i for _, i in runs]
            mean = lambda k: np.mean([i[k] for i in infos])  # noqa: E731
            print(f"  {v}: vs static {100 * rel.mean():+.1f} ± {100 * se:.1f} % "
                  f"(per seed {', '.join(f'{100 * r:+.1f}' for r in rel)}), "
                  f"changes/100 ticks {mean('changes_per_100_ticks'):.2f}, detected "
                  f"{100 * mean('detected'):.0f} %, noise cut {100 * mean('noise_cut'):.0f} %, "
                  f"mean η {mean('mean_eta_rel'):.2f}×, diverged {sum(i['diverged'] for i in infos)}",
                  flush=True)


if __name__ == "__main__":
    main()
