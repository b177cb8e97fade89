#!/usr/bin/env python3
"""A PyTorch DQN on CartPole whose pole grows longer mid-run, with its learning rate (and Polyak
rate) from an htsched session through :class:`htsched.torch.HTScheduler`.

The drift: the pole's half-length is gymnasium's 0.5 m for the first 40 % of the run, then grows
linearly to 1.5 m by 70 % and stays there (a policy learned at 0.5 m and frozen balances a 1.5 m
pole badly: it has to relearn). The service sees raw observations only (``state`` = the
observation, ``phi_next`` = the next observation; SPEC §1.2: never the network's hidden layer)
and answers with the ``tracking`` preset. For a vector session that holds Adam's base lr, and
reports the drift signal beside it (docs/tracking.md, round 13). ``--eta-range 4`` lets
detected drift raise the lr up to 4×. ν stays at its base under that preset; with ``--preset
robust`` or ``paper`` it moves.

    python examples/python/torch_dqn.py --short        # 3k steps, ~10-20 s on one core
    python examples/python/torch_dqn.py                # 40k steps, a few minutes
    python examples/python/torch_dqn.py --static       # the same learner at its base lr
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
from contextlib import ExitStack

import numpy as np
import torch
from torch import nn

try:
    import htsched
except ImportError:  # run from a checkout without `pip install ./clients/python`
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "clients" / "python"))
    import htsched
import gymnasium as gym
from htsched.server import ServerProcess
from htsched.torch import HTScheduler

LR0, NU0 = 1e-3, 5e-3


def pole_half_length(t: int, n_steps: int) -> float:
    """0.5 m until 40 % of the run, a linear ramp to 1.5 m by 70 %, then 1.5 m."""
    a, b = 0.4 * n_steps, 0.7 * n_steps
    if t <= a:
        return 0.5
    return 0.5 + 1.0 * min(1.0, (t - a) / (b - a))


class Replay:
    def __init__(self, size: int, obs_dim: int) -> None:
        self.obs = np.zeros((size, obs_dim), np.float32)
        self.nxt = np.zeros((size, obs_dim), np.float32)
        self.a = np.zeros(size, np.int64)
        self.r = np.zeros(size, np.float32)
        self.done = np.zeros(size, np.float32)
        self.size, self.n, self.i = size, 0, 0

    def add(self, o, a, r, o2, done) -> None:
        self.obs[self.i], self.a[self.i], self.r[self.i] = o, a, r
        self.nxt[self.i], self.done[self.i] = o2, done
        self.i = (self.i + 1) % self.size
        self.n = min(self.n + 1, self.size)

    def sample(self, rng: np.random.Generator, k: int):
        j = rng.integers(self.n, size=k)
        return (torch.as_tensor(self.obs[j]), torch.as_tensor(self.a[j]),
                torch.as_tensor(self.r[j]), torch.as_tensor(self.nxt[j]),
                torch.as_tensor(self.done[j]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--short", action="store_true", help="a run of a few seconds")
    p.add_argument("--url", help="an htsched server (default: start one with ServerProcess)")
    p.add_argument("--steps", type=int, help="environment steps (default 40k, --short 3k)")
    p.add_argument("--preset", default="tracking", help="the session preset (default tracking)")
    p.add_argument("--eta-range", type=float,
                   help="tracking: let detected drift raise the lr up to this multiple")
    p.add_argument("--static", action="store_true", help="no service: the base lr throughout")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    n_steps = args.steps or (3_000 if args.short else 40_000)
    h, w1 = (250, 500) if args.short else (500, 2000)
    learning_starts = 500 if args.short else 1_000
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)

    env = gym.make("CartPole-v1")
    obs_dim, n_actions = env.observation_space.shape[0], env.action_space.n
    q_net = nn.Sequential(nn.Linear(obs_dim, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(),
                          nn.Linear(64, n_actions))
    target = nn.Sequential(nn.Linear(obs_dim, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(),
                           nn.Linear(64, n_actions))
    target.load_state_dict(q_net.state_dict())
    opt = torch.optim.Adam(q_net.parameters(), lr=LR0)
    replay = Replay(20_000, obs_dim)

    t0 = time.monotonic()
    with ExitStack() as stack:
        session = None
        if not args.static:
            url = args.url or stack.enter_context(ServerProcess()).url
            client = stack.enter_context(htsched.Client(url))
            config = {"preset": args.preset, "eta0": LR0, "nu0": NU0, "w1": w1, "w2": 2 * w1,
                      "h": h, "min_samples": 8,
                      "features": {"vector": {"dim": obs_dim, "keying": {"simhash": 8}}}}
            if args.eta_range is not None:
                config["eta_range"] = args.eta_range
            session = client.create_session(config=config, labels={"example": "torch_dqn"})
            print(f"session {session.id} on {url}: preset {args.preset}, lr in "
                  f"[{session.config['eta_min']:g}, {session.config['eta_max']:g}], h {h}",
                  flush=True)
        # session=None: a constant schedule (the base values) with the same training loop
        sched = HTScheduler(opt, session, mode="multiplier", nu0=NU0, update_every=h)

        def snapshot(batch):  # Q of the period's most recent states; only called when sending
            with torch.no_grad():
                x = torch.as_tensor(batch["state"][-256:], dtype=torch.float32)
                return q_net(x).numpy()

        obs, _ = env.reset(seed=args.seed)
        returns, ep_ret, last_print = [], 0.0, 0
        for t in range(1, n_steps + 1):
            env.unwrapped.length = pole_half_length(t, n_steps)
            env.unwrapped.polemass_length = env.unwrapped.masspole * env.unwrapped.length
            eps = max(0.05, 1.0 - t / (0.2 * n_steps))
            if rng.random() < eps:
                a = int(rng.integers(n_actions))
            else:
                with torch.no_grad():
                    a = int(q_net(torch.as_tensor(obs)).argmax())
            obs2, r, term, trunc, _ = env.step(a)
            replay.add(obs, a, r, obs2, float(term))
            ep_ret += r

            if t > learning_starts and t % 2 == 0:
                o, act, rew, o2, done = replay.sample(rng, 64)
                with torch.no_grad():  # double DQN target
                    a2 = q_net(o2).argmax(1, keepdim=True)
                    y = rew + 0.99 * (1 - done) * target(o2).gather(1, a2).squeeze(1)
                loss = nn.functional.smooth_l1_loss(q_net(o).gather(1, act[:, None]).squeeze(1), y)
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(q_net.parameters(), 10.0)
                opt.step()
                sched.polyak_update(target, q_net)  # ν now in force

            sched.observe(state=obs, a=a, r=float(r), phi_next=obs2, t=t)
            sched.step(snapshot=snapshot)  # sends every h steps; sets the optimizer's lr
            obs = obs2
            if term or trunc:
                returns.append(ep_ret)
                ep_ret = 0.0
                obs, _ = env.reset()
            if t - last_print >= (1_000 if args.short else 2_500) and returns:
                last_print = t
                s = sched.schedule or {}
                z = ((s.get("proxies") or {}).get("drift") or {}).get("smoothed_z")
                print(f"step {t:6d}  pole {env.unwrapped.length:.2f} m  return(last 10) "
                      f"{np.mean(returns[-10:]):6.1f}  lr {sched.get_last_lr()[0]:.2e}  "
                      f"nu {sched.nu:.1e}  v{sched.version}  drift z~ "
                      f"{'n/a' if z is None else f'{z:.2f}'}", flush=True)
        sched.flush(snapshot=snapshot)
        if session is not None:
            total = session.detail()["transitions_total"]
            session.delete()
        else:
            total = 0

    tail = returns[-20:] if returns else [0.0]
    print(f"done: {n_steps} steps, {len(returns)} episodes, mean return of the last 20 "
          f"{np.mean(tail):.1f}, {total} transitions sent, schedule v{sched.version}, "
          f"failures {sched.failures} ({time.monotonic() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
