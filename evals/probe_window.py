"""Does a longer window let `tracking` see a slow drift, and what does it then ask for?

A diagnosis on the tuning seeds of a held-out ring task (evals/config-heldout.json), never on
its test seeds: the two static bases the suite tuned there, and `tracking` from each of them with
the session's w1 (and w2 = 3·w1) varied. Prints, per window and base, the paired change against
the static learner of the same base, the share of moving-phase ticks on which drift was
detected, the mean applied η, and (from the lower base) the share of the gap between the two
statics that was recovered.

    python -m evals.probe_window --task ring_big --low 0.15 --high 0.3 --w1 2000 4000 8000
"""

from __future__ import annotations

import argparse
import copy
import json
import pathlib

import numpy as np

from . import harness, service

HERE = pathlib.Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(HERE / "config-heldout.json"))
    ap.add_argument("--task", default="ring_big")
    ap.add_argument("--low", type=float, default=0.15, help="the stationary-tuned η")
    ap.add_argument("--high", type=float, default=0.3, help="the hindsight-tuned η")
    ap.add_argument("--w1", type=int, nargs="+", default=[2000, 4000, 8000])
    args = ap.parse_args()

    from htsched.server import ServerProcess

    cfg = json.loads(pathlib.Path(args.config).read_text())
    task = harness.tabular_tasks(cfg, False, None)[args.task]
    seeds = cfg["seeds"]["tuning"]
    bases = [{"eta": args.low}, {"eta": args.high}]
    static = {(b["eta"], s): task.run(None, b, s, True)["metric"] for b in bases for s in seeds}
    gap = np.mean([static[(args.low, s)] - static[(args.high, s)] for s in seeds])
    with ServerProcess() as srv:
        for w1 in args.w1:
            c = copy.deepcopy(cfg)
            c["common_session"].update(w1=w1, w2=3 * w1)
            for b in bases:
                rel, det, eta, gain = [], [], [], []
                for s in seeds:
                    out = task.run(service.method_config(c, task.cfg, "tracking", b), b, s, True, srv.url)
                    h = out["history"]
                    moving = np.array(h["tick"]) > task.cfg["burn_in"]
                    det.append(np.array(h["drift_detected"], bool)[moving].mean())
                    rel.append(out["metric"] / static[(b["eta"], s)] - 1.0)
                    eta.append(np.mean(out["eta_applied"]))
                    gain.append(static[(args.low, s)] - out["metric"])
                se = np.std(rel, ddof=1) / np.sqrt(len(rel))
                line = (f"w1 {w1} base {b['eta']}: vs static {100 * np.mean(rel):+.1f} ± {100 * se:.1f} %, "
                        f"detected {100 * np.mean(det):.0f} % of moving ticks, mean η {np.mean(eta):.3f}")
                if b["eta"] == args.low:
                    line += f", recovered {100 * np.mean(gain) / gap:.0f} % of the gap"
                print(line, flush=True)


if __name__ == "__main__":
    main()
