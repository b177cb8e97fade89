"""`python -m evals.probe_oracle_law [--config C] [--tasks …]`: what the tracking law asks for
when it is read from the truth, on the TUNING seeds.

For every moving-phase check of a drifting tabular task it takes the true MDP and its exact
Q*, V* (dynamic programming), the ε-greedy behaviour of Q*, and that behaviour's stationary
visit rate per key (episodic tasks restart at the start state on reaching the goal). Over the
keys a window of `--w1` steps visits at least `--min-visits` times, pooled by visit rate as the
service pools ρ, it forms

- the TD law: ρ_Q = Σ (ΔQ* per visit)² / Σ σ²_y, with σ²_y the variance of the target
  r + γV*(s') (reward noise and next value, jointly), and g_Q = min(1, (4ρ_Q)^{1/3});
- the reward law: ρ_r = Σ (Δr per visit)² / Σ σ²_r (continuing tasks), g_r = (4ρ_r)^{1/3},

and prints their means over the moving phase beside the task's tuned statics. It is the
diagnosis behind the Bellman magnitude of `tracking` (docs/tracking.md; round 10 of the policy
tuning).
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np

from . import harness

HERE = pathlib.Path(__file__).resolve().parent


def _visit_rate(task, P, Q):
    c, env = task.cfg, task.env
    n, A = Q.shape
    mu = np.full((n, A), c["eps_greedy"] / A)
    mu[np.arange(n), Q.argmax(1)] += 1.0 - c["eps_greedy"]
    Pm = np.einsum("sa,sat->st", mu, P).copy()
    episodic = hasattr(env, "goal")
    if episodic:
        Pm[env.goal] = 0.0
        Pm[env.goal, env.start] = 1.0
    w, vec = np.linalg.eig(Pm.T)
    d = np.real(vec[:, np.argmin(abs(w - 1.0))])
    d /= d.sum()
    rate = d[:, None] * mu
    if episodic:
        rate[env.goal] = 0.0
    return rate


def _target_moments(task, P, r, V, tau):
    """E[y] and E[y²] of y = r + γV(s') per key, the reward and next state drawn jointly."""
    env, g = task.env, task.env.gamma
    if hasattr(env, "deterministic"):  # the cliff: the executed action decides both
        nxt, rew = env.deterministic()
        p = float(env.slip(tau)[0])
        y = rew + g * V[nxt] * (nxt != env.goal)
        return (1 - p) * y + p * y.mean(1, keepdims=True), (1 - p) * y**2 + p * (y**2).mean(1, keepdims=True)
    Vn = V.copy()
    if hasattr(env, "goal"):
        Vn[env.goal] = 0.0
    sigma2 = (task.cfg.get("sigma_r", 0.0) * getattr(env, "r_scale", 1.0)) ** 2
    ev = P @ Vn
    return r + g * ev, r**2 + sigma2 + 2 * r * g * ev + g * g * (P @ Vn**2)


def law(task, seed, w1, min_visits):
    c, h = task.cfg, task.cfg["h"]
    tr = task.truth(seed, True)
    sigma2_r = (c.get("sigma_r", 0.0) * getattr(task.env, "r_scale", 1.0)) ** 2
    rows = []
    for k in range(1, len(tr["checks"])):
        t = tr["checks"][k]
        if t <= c["burn_in"]:
            continue
        P, r, Q, V = tr["P"][k], tr["r"][k], tr["Q"][k], tr["V"][k]
        rate = _visit_rate(task, P, Q)
        m = rate * w1 >= min_visits
        ey, ey2 = _target_moments(task, P, r, V, tr["tau"][t])
        sy2 = np.maximum(ey2 - ey**2, 0.0)
        dq = np.abs(Q - tr["Q"][k - 1]) / h
        dr = np.abs(r - tr["r"][k - 1]) / h
        den_q = (rate[m] * sy2[m]).sum()
        g_q = min(1.0, (4 * (dq[m] ** 2 / rate[m]).sum() / den_q) ** (1 / 3)) if den_q > 0 else 1.0
        g_r = ((4 * (dr[m] ** 2 / rate[m]).sum() / (rate[m].sum() * sigma2_r)) ** (1 / 3)
               if sigma2_r > 0 else float("nan"))
        rows.append((g_q, g_r))
    return np.array(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(HERE / "config.json"))
    ap.add_argument("--tasks", nargs="+", default=["ring_length", "ring_curvature", "ring_kink", "cliff"])
    ap.add_argument("--w1", type=int, default=2000)
    ap.add_argument("--min-visits", type=float, default=5.0)
    args = ap.parse_args()
    cfg = json.loads(pathlib.Path(args.config).read_text())
    tasks = harness.tabular_tasks(cfg, False, None)
    print(f"tuning seeds {cfg['seeds']['tuning']}; keys with ≥ {args.min_visits} visits per window of {args.w1}")
    print("| task | TD law g_Q (mean, median) | reward law g_r | 3·g_r |")
    print("|---|---|---|---|")
    for name in args.tasks:
        rows = np.concatenate([law(tasks[name], s, args.w1, args.min_visits) for s in cfg["seeds"]["tuning"]])
        gq, gr = rows[:, 0], rows[:, 1]
        if np.isnan(gr).all():  # deterministic rewards given the executed action: no ρ_r
            reward = "— | —"
        else:
            reward = f"{np.nanmean(gr):.3f} | {np.nanmean(np.minimum(1.0, 3 * gr)):.3f}"
        print(f"| {name} | {gq.mean():.3f}, {np.median(gq):.3f} | {reward} |", flush=True)


if __name__ == "__main__":
    main()
