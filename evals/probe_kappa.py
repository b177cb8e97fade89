"""`python -m evals.probe_kappa --task T --low η_s --high η_h --variants '{}' '{"kappa": 2}' …`:
paired comparison of `tracking` variants against the two static bases of a tabular task, on the
TUNING seeds (1000–1004 by default; nothing here is meant for test seeds).

For each variant (session fields as JSON over the `tracking` preset) and each base it prints
the paired relative difference against the static learner of the same base (+ is better), the
mean applied η over the moving phase, the share of moving-phase ticks on which drift was
detected, and, from the stationary-tuned base `--low`, the share of the gap between the two
statics that was recovered. Round 10 of the policy tuning chose κ with it
(evals/results-policy-tuning/round10/README.md).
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


def _job(x):
    kind, eta, seed, variant = x
    task, url = _STATE["task"], _STATE["url"]
    base = {"eta": eta}
    if kind == "static":
        return x, task.run(None, base, seed, True)["metric"], float("nan"), float("nan")
    mc = service.method_config(_STATE["cfg"], task.cfg, "tracking", base)
    mc["session_config"].update(json.loads(variant))
    out = task.run(mc, base, seed, True, url)
    hist = out["history"]
    moving = np.array(hist["tick"]) > task.cfg["burn_in"]
    eta_applied = np.array(out["eta_applied"], float)[-int(moving.sum()):]
    detected = np.array(hist["drift_detected"], bool)[moving]
    return x, out["metric"], float(eta_applied.mean()), float(detected.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(HERE / "config.json"))
    ap.add_argument("--task", required=True)
    ap.add_argument("--low", type=float, required=True, help="the stationary-tuned η")
    ap.add_argument("--high", type=float, required=True, help="the hindsight-tuned η")
    ap.add_argument("--variants", nargs="+", default=["{}"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002, 1003, 1004])
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()

    from htsched.server import ServerProcess

    cfg = json.loads(pathlib.Path(args.config).read_text())
    assert not set(args.seeds) & set(cfg["seeds"]["test"]), "tuning seeds only"
    task = harness.tabular_tasks(cfg, False, None)[args.task]
    sign = 1.0 if task.higher_is_better else -1.0
    bases = sorted({args.low, args.high})
    with ServerProcess() as srv:
        _STATE.update(task=task, url=srv.url, cfg=cfg)
        jobs = [("static", b, s, "") for b in bases for s in args.seeds]
        jobs += [("tracking", b, s, v) for v in args.variants for b in bases for s in args.seeds]
        with mp.get_context("fork").Pool(args.workers) as pool:
            res = {r[0]: r[1:] for r in pool.map(_job, jobs)}
    static = {(b, s): res[("static", b, s, "")][0] for b in bases for s in args.seeds}
    gap = np.mean([sign * (static[(args.high, s)] - static[(args.low, s)]) for s in args.seeds])
    print(f"{args.task}: static {args.low} → {np.mean([static[(args.low, s)] for s in args.seeds]):.4g}, "
          f"{args.high} → {np.mean([static[(args.high, s)] for s in args.seeds]):.4g}, gap {gap:.4g}")
    for v in args.variants:
        for b in bases:
            runs = [res[("tracking", b, s, v)] for s in args.seeds]
            rel = np.array([sign * (r[0] - static[(b, s)]) / abs(static[(b, s)])
                            for r, s in zip(runs, args.seeds)])
            se = rel.std(ddof=1) / np.sqrt(len(rel))
            line = (f"  {v} base {b}: vs static {100 * rel.mean():+.1f} ± {100 * se:.1f} %, "
                    f"mean η moving {np.mean([r[1] for r in runs]):.3f}, "
                    f"detected {100 * np.mean([r[2] for r in runs]):.0f} %")
            if b == args.low and gap != 0:
                rec = np.mean([sign * (r[0] - static[(args.low, s)]) for r, s in zip(runs, args.seeds)]) / gap
                line += f", recovered {100 * rec:.0f} %"
            print(line, flush=True)


if __name__ == "__main__":
    main()
