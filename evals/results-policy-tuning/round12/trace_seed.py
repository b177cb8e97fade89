"""Round 12's trace of one deep run (a tuning seed) through the service, from the repository root:

    PYTHONPATH=. python evals/results-policy-tuning/round12/trace_seed.py acrobot 1e-3 1000 '{}'

Arguments: the task, the base lr, the seed and the session fields over the `tracking` preset (as
JSON). Prints the learning-curve area, the vector reference ρ̃_ref, the quantiles of ρ̃/ρ̃_ref
over the run, the share of ticks with detected drift, every tick at which η changed, and when the
trainer applied a multiplier other than 1.
"""

import json
import sys

import numpy as np

from evals import harness
from evals.probe_deep_variants import run_variant
from htsched.server import ServerProcess

task_name, lr, seed, variant = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
cfg = json.load(open("evals/config.json"))
assert seed not in cfg["seeds"]["test"] and seed not in cfg["full_deep"]["test"], "tuning seeds only"
with ServerProcess() as srv:
    harness.worker_init(cfg, False, None, srv.url)
    task = harness.deep_tasks(cfg, False)[0][task_name]
    out = run_variant(cfg, task, lr, seed, variant, srv.url)

h = out["history"]
print("metric", out["metric"])
ratio = np.array([np.nan if x is None else x for x in h["drift_smoothed_ratio"]], float)
refs = [x for x in h["drift_ratio_reference"] if x]
if refs:
    q = np.nanquantile(ratio / refs[0], [0.1, 0.5, 0.9])
    print("ref", refs[0], "ratio/ref quantiles (10, 50, 90 %)", q, end=" ")
print("detected", np.mean([bool(x) for x in h["drift_detected"]]))
previous = None
for i, eta in enumerate(h["eta"]):
    if eta != previous:
        print("tick", h["tick"][i], "step", h["step"][i], "eta", eta,
              "det", h["drift_detected"][i], "ratio", h["drift_smoothed_ratio"][i],
              "ref", h["drift_ratio_reference"][i], "m", h["drift_noise_multiplier"][i])
    previous = eta
trace = out["schedule_trace"]
print("applied multipliers ≠ 1:", [(s, m) for s, m in zip(trace["step"], trace["eta_mult"]) if m != 1.0])
