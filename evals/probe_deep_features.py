"""`python -m evals.probe_deep_features --out DIR [--seeds 1003 1004] [--tasks …]`: can another
next-state feature tell the learner's own policy change from a drift of the physics?

A diagnosis on TUNING seeds only. The Acrobot control changes its `tracking` schedule about six
times per 100 ticks because the next-state statistic `z_transition` leaves the dead band after
`hold_steps`: as the policy improves, the states visited inside each coarse cell change, and with
them the mean next state of the cell. This probe records every transition of a static DQN run
(lr 3e-4, the suite's base; the run is unchanged by the recording) and recomputes the statistic
offline, as docs/tracking.md defines it (windows of w1 = 2000, ticks every h = 500, clusters of
100 steps, keys with ν ≥ 5), for three features of a transition (s, a, s'):

- `next`: s' (what the suite sends today);
- `disp`: s' − s, which removes the first-order part of a shift of s inside a cell;
- `resid`: s' − (J_a s + c_a), the residual of a least-squares linear model per action fitted on
  the two windows together, which removes a shift of s wherever the dynamics are linear.

Keys are a 10-bit simhash of the scaled state × the action, like the suite's Acrobot sessions
(other random hyperplanes). It prints, per run, the mean z after `hold_steps` (8000) and the
share of those ticks with z > 3 (the band's upper edge), and writes `DIR/summary.md`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import pathlib
import sys

import numpy as np

W1, H, BLOCK, HOLD = 2000, 500, 100, 8000
FEATURES = ("next", "disp", "resid")


class _Recorder:
    """Takes the place of the scheduler in `evals.deep.dqn.train` and keeps every transition."""

    trace = None

    def __init__(self):
        self.s, self.a, self.n = [], [], []

    def observe(self, *, state, a, r, phi_next, t):
        self.s.append(state)
        self.a.append(a)
        self.n.append(phi_next)

    def step(self, snapshot=None):
        pass

    def flush(self, snapshot=None):
        pass


def record(job):
    from .deep import dqn, spec_of

    task, seed, lr = job
    spec = spec_of(task)
    kw = dict(spec["dqn"])
    kw.update(lr=lr, nu=5e-3, max_episode_steps=spec["max_episode_steps"], n_steps=spec["steps"])
    kw = {k: v for k, v in kw.items() if k in dqn.DQNConfig.__dataclass_fields__}
    rec = _Recorder()
    out = dqn.train(spec.get("env_task", task), dqn.DQNConfig(**kw), seed=seed,
                    drifting=not spec.get("control", False), scheduler_factory=lambda _: rec)
    return job, np.array(rec.s), np.array(rec.a), np.array(rec.n), float(np.mean(out["curve"]))


def cell_keys(s, a, bits=10, n_actions=3):
    proj = np.random.default_rng(7).standard_normal((bits, s.shape[1]))
    code = (s @ proj.T > 0).astype(np.int64) @ (1 << np.arange(bits))
    return code * n_actions + a


def z_statistic(keys, feat, blocks, lo, mid, hi):
    """Σ_k (q_k − E q_k)/√(Σ_k Var q_k) between O = [lo, mid) and R = [mid, hi), with the
    cluster-robust (batch-means) variance of each key's window mean."""
    per_key = {}
    for wi, (a, b) in enumerate(((lo, mid), (mid, hi))):
        k, f, bl = keys[a:b], feat[a:b], blocks[a:b]
        order = np.lexsort((bl, k))
        k, f, bl = k[order], f[order], bl[order]
        uk, start = np.unique(k, return_index=True)
        for key, s0, e0 in zip(uk, start, np.r_[start[1:], len(k)]):
            fk, bk = f[s0:e0], bl[s0:e0]
            n = e0 - s0
            ub, bs = np.unique(bk, return_index=True)
            g = len(ub)
            if g < 2:
                continue
            mu = fk.mean(axis=0)
            csum = np.add.reduceat(fk, bs, axis=0)
            cn = (np.r_[bs[1:], n] - bs)[:, None]
            v = ((csum - cn * mu) ** 2).sum() * g / (g - 1) / n**2
            per_key.setdefault(key, {})[wi] = (mu, v, g)
    q, nus = [], []
    for d in per_key.values():
        if 0 in d and 1 in d:
            (m0, v0, g0), (m1, v1, g1) = d[0], d[1]
            nu = g0 + g1 - 2
            if nu >= 5 and v0 + v1 > 1e-12:
                q.append(((m1 - m0) ** 2).sum() / (v0 + v1))
                nus.append(nu)
    if not q:
        return np.nan
    q, nu = np.array(q), np.array(nus, float)
    mean = nu / (nu - 2)
    var = 2 * nu**2 * (nu - 1) / ((nu - 2) ** 2 * (nu - 4))
    return float((q - mean).sum() / np.sqrt(var.sum()))


def linear_residual(s, a, n):
    out = np.empty_like(n)
    for act in np.unique(a):
        m = a == act
        x = np.c_[s[m], np.ones(m.sum())]
        coef, *_ = np.linalg.lstsq(x, n[m], rcond=None)
        out[m] = n[m] - x @ coef
    return out


def z_per_tick(s, a, n):
    keys = cell_keys(s, a)
    blocks = np.arange(len(s)) // BLOCK
    ticks, z = [], {f: [] for f in FEATURES}
    for t in range(2 * W1, len(s) + 1, H):
        lo, mid, hi = t - 2 * W1, t - W1, t
        ticks.append(t)
        z["next"].append(z_statistic(keys, n, blocks, lo, mid, hi))
        z["disp"].append(z_statistic(keys, n - s, blocks, lo, mid, hi))
        resid = np.zeros_like(n)
        resid[lo:hi] = linear_residual(s[lo:hi], a[lo:hi], n[lo:hi])
        z["resid"].append(z_statistic(keys, resid, blocks, lo, mid, hi))
    return np.array(ticks), {f: np.array(v) for f, v in z.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evals.probe_deep_features", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1003, 1004])
    ap.add_argument("--tasks", nargs="+", default=["acrobot_stationary", "acrobot"])
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(t, s, args.lr) for t in args.tasks for s in args.seeds]
    lines = [f"z after hold_steps ({HOLD}) per run, static DQN at lr {args.lr:g}, tuning seeds"
             f" {args.seeds}; share = ticks with z > 3", "",
             "| run | area | " + " | ".join(f"{f}: mean z, share > 3" for f in FEATURES) + " |",
             "|---|---|" + "---|" * len(FEATURES)]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for (task, seed, _), s, a, n, area in pool.imap(record, jobs):
            ticks, z = z_per_tick(s, a, n)
            post = ticks > HOLD
            cells = " | ".join(f"{np.nanmean(z[f][post]):.2f}, {np.nanmean(z[f][post] > 3):.2f}"
                               for f in FEATURES)
            lines.append(f"| {task} {seed} | {area:.1f} | {cells} |")
            print(lines[-1], flush=True)
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
