"""`python -m evals.probe_bellman_z`: would the Bellman reading detect drift better than the
per-key statistic? On the TUNING seeds 1000–1004 only, `tracking` from the ring's
stationary-tuned base η 0.15.

The history reports ρ_Q = max(0, X)/D and its upper end (max(0, X) + 2·sd X)/D, so
z_Q = max(0, X)/sd X is read back from them. It prints, per task, the share of ticks with
z_Q > 3 and > 6 and its median (the moving phase of the drifting rings; every tick after the
first 6,000 steps of the stationary ring), beside the share on which the present dead band
detects drift. Round 11 of the policy tuning looked at it
(evals/results-policy-tuning/round11/README.md).
"""

from __future__ import annotations

import json
import pathlib

import numpy as np

from . import harness, service

HERE = pathlib.Path(__file__).resolve().parent
SEEDS = [1000, 1001, 1002, 1003, 1004]
BASE = {"eta": 0.15}


def main() -> None:
    from htsched.server import ServerProcess

    cfg = json.loads((HERE / "config.json").read_text())
    assert not set(SEEDS) & set(cfg["seeds"]["test"]), "tuning seeds only"
    tasks = harness.tabular_tasks(cfg, False, None)
    with ServerProcess() as srv:
        for name in ("ring_stationary", "ring_length", "ring_curvature"):
            task = tasks[name]
            rows = []
            for seed in SEEDS:
                mc = service.method_config(cfg, task.cfg, "tracking", BASE)
                h = task.run(mc, BASE, seed, True, srv.url)["history"]
                tick = np.array(h["tick"])
                ratio = np.array(h["drift_q_ratio"])
                sd = (np.array(h["drift_q_ratio_upper"]) - ratio) / 2
                z = np.where(sd > 0, ratio / np.where(sd > 0, sd, 1), np.nan)
                sel = tick > (6000 if task.control else task.cfg["burn_in"])
                detected = np.array(h["drift_detected"])[sel]
                rows.append((np.nanmean(z[sel] > 3), np.nanmean(z[sel] > 6),
                             np.nanmedian(z[sel]), np.nanmean(detected)))
            a = np.array(rows)
            print(f"{name}: z_Q > 3 on {100 * a[:, 0].mean():.0f} % of ticks "
                  f"(per seed {', '.join(f'{100 * v:.0f}' for v in a[:, 0])}), > 6 on "
                  f"{100 * a[:, 1].mean():.0f} %, median {a[:, 2].mean():.2f}; "
                  f"the dead band detects on {100 * a[:, 3].mean():.0f} %", flush=True)


if __name__ == "__main__":
    main()
