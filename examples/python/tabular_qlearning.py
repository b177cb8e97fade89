#!/usr/bin/env python3
"""Tabular Q-learning on a drifting chain, with its step size η from an htsched session.

The task: a chain of ``n`` states, actions left/right (each slips to the other direction with
probability 0.1). Entering the goal pays 1 (plus Gaussian noise, as every step does) and
restarts the agent in a random state. After a burn-in the goal jumps to the other end of the
chain, and keeps jumping every ``--period`` steps: what the agent learned becomes wrong at once.

The learner talks to the service with the raw :class:`htsched.Client`: it creates a session
with the ``tracking`` preset (η0 at rest, up to 4·η0 while drift is detected), sends one
combined request per scheduler period (the period's transitions plus a Q snapshot of the whole
table), applies ``schedule["eta"]`` as its step size and prints the schedule and the drift
signal ``schedule["proxies"]["drift"]`` whenever they change. A static learner at η0 runs on the
same random stream for comparison.

    python examples/python/tabular_qlearning.py --short      # ~20k steps, a few seconds
    python examples/python/tabular_qlearning.py              # 200k steps, three goal jumps
    python examples/python/tabular_qlearning.py --url http://127.0.0.1:8080   # your server
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
from contextlib import ExitStack

import numpy as np

try:
    import htsched
except ImportError:  # run from a checkout without `pip install ./clients/python`
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "clients" / "python"))
    import htsched
from htsched.server import ServerProcess


class DriftingChain:
    """n states in a row; the goal sits at one end and jumps to the other at given steps."""

    def __init__(self, n: int, jumps: list[int], seed: int, noise: float = 0.5,
                 slip: float = 0.1) -> None:
        self.n, self.jumps, self.noise, self.slip = n, sorted(jumps), noise, slip
        self.rng = np.random.default_rng(seed)
        self.t = 0
        self.s = int(self.rng.integers(n))

    @property
    def goal(self) -> int:
        flips = sum(1 for j in self.jumps if self.t >= j)
        return self.n - 1 if flips % 2 == 0 else 0

    def step(self, a: int) -> tuple[int, int, float, int, bool]:
        """One transition (s, a, r, s', reached the goal); the next one starts from a random
        state if s' is the goal, else from s'."""
        goal = self.goal
        move = 1 if a == 1 else -1
        if self.rng.random() < self.slip:
            move = -move
        s = self.s
        s2 = min(self.n - 1, max(0, s + move))
        r = (1.0 if s2 == goal else 0.0) + self.noise * float(self.rng.standard_normal())
        self.t += 1
        self.s = int(self.rng.integers(self.n)) if s2 == goal else s2
        return s, a, r, s2, s2 == goal


def run(n_steps: int, jumps: list[int], n_states: int, eta0: float, h: int, seed: int,
        session: "htsched.Session | None", quiet: bool = False) -> dict:
    """Q-learning for ``n_steps``; η from ``session`` (or η0 throughout when it is None)."""
    env = DriftingChain(n_states, jumps, seed)
    act_rng = np.random.default_rng(seed + 1)
    gamma, eps = 0.9, 0.1
    q = np.zeros((n_states, 2))
    eta = eta0
    buf: dict[str, list] = {"t": [], "s": [], "a": [], "r": [], "s_next": []}
    goal_hits = np.zeros(n_steps, dtype=bool)
    last = {"version": 0, "detected": False}
    etas = []
    for t in range(1, n_steps + 1):
        s = env.s
        if act_rng.random() < eps:
            a = int(act_rng.integers(2))
        else:  # greedy, ties broken at random
            best = np.flatnonzero(q[s] == q[s].max())
            a = int(act_rng.choice(best))
        s, a, r, s2, hit = env.step(a)
        goal_hits[t - 1] = hit
        target = r if hit else r + gamma * q[s2].max()  # reaching the goal ends an episode
        q[s, a] += eta * (target - q[s, a])
        etas.append(eta)
        if session is None:
            continue
        for k, v in zip(buf, (t, s, a, r, s2)):
            buf[k].append(v)
        if t % h == 0:  # one request per period: the batch and a Q snapshot at its last step
            out = session.post_transitions(**{k: np.asarray(v) for k, v in buf.items()},
                                           snapshot={"q": q.copy()}, on_invalid="skip")
            buf = {k: [] for k in buf}
            sched = out["schedule"]
            eta = float(sched["eta"])
            drift = sched["proxies"].get("drift") or {}
            detected = bool(drift.get("detected"))
            if not quiet and (sched["version"] != last["version"] or detected != last["detected"]):
                z = drift.get("smoothed_z")
                print(f"step {t:7d}  goal {env.goal}  schedule v{sched['version']:<3d} "
                      f"eta {eta:.4f} (x{sched['multipliers']['eta']:.2f})  drift z~ "
                      f"{'n/a' if z is None else f'{z:7.2f}'}  detected {detected!s:5}  "
                      f"regime {sched['regime']}", flush=True)
            last = {"version": sched["version"], "detected": detected}
    return {"goal_rate": goal_hits, "eta": np.asarray(etas)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--short", action="store_true", help="a run of a few seconds")
    p.add_argument("--url", help="an htsched server (default: start one with ServerProcess)")
    p.add_argument("--steps", type=int, help="total steps (default 200k, --short 20k)")
    p.add_argument("--period", type=int, help="steps between goal jumps (default 50k / 10k)")
    p.add_argument("--states", type=int, default=8)
    p.add_argument("--eta0", type=float, default=0.05, help="the base step size")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    steps = args.steps or (20_000 if args.short else 200_000)
    period = args.period or (10_000 if args.short else 50_000)
    jumps = list(range(period, steps, period))  # burn-in = the first period
    h, w1 = 250, 1000
    config = {"preset": "tracking", "eta0": args.eta0, "w1": w1, "w2": 2 * w1, "h": h,
              "min_samples": 16, "gamma": 0.9,
              "features": {"tabular": {"n_states": args.states, "n_actions": 2}}}

    t0 = time.monotonic()
    with ExitStack() as stack:
        url = args.url or stack.enter_context(ServerProcess()).url
        client = stack.enter_context(htsched.Client(url))
        session = client.create_session(config=config, labels={"example": "tabular_qlearning"})
        print(f"session {session.id} on {url}: preset tracking, eta in "
              f"[{session.config['eta_min']}, {session.config['eta_max']}], h {h}, w1 {w1}; "
              f"goal jumps at {jumps}", flush=True)
        sched = run(steps, jumps, args.states, args.eta0, h, args.seed, session)
        static = run(steps, jumps, args.states, args.eta0, h, args.seed, None, quiet=True)
        hist = session.history_arrays()
        session.delete()

    print("\nmean goal rate per step after each jump (first 5k steps; higher is better):")
    for j in jumps:
        sl = slice(j, min(j + 5_000, steps))
        print(f"  jump at {j:7d}: htsched {sched['goal_rate'][sl].mean():.3f}  "
              f"static eta0 {static['goal_rate'][sl].mean():.3f}  "
              f"(mean eta {sched['eta'][sl].mean():.4f} vs {args.eta0})")
    detected = hist.get("drift_detected")
    n_det = int(np.sum(detected)) if detected is not None else 0
    print(f"done: {steps} steps, {len(hist['tick'])} ticks, {n_det} with drift detected, "
          f"final schedule v{int(hist['version'][-1])}, overall goal rate htsched "
          f"{sched['goal_rate'].mean():.3f} vs static {static['goal_rate'].mean():.3f} "
          f"({time.monotonic() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
