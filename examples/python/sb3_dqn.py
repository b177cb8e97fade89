#!/usr/bin/env python3
"""Stable-Baselines3 DQN on CartPole with a growing pole, scheduled by htsched through
:class:`htsched.sb3.HTSchedCallback`.

The callback streams every new replay-buffer transition (raw observations, integer actions,
rewards, explicit steps) and a Q snapshot once per scheduler period, and applies the answer:
η scales the learning rate (it replaces ``model.lr_schedule``, so SB3's own per-train-step
update keeps the scheduled value) and ν scales ``model.tau`` (soft target updates every step
here, so ν means what it says). The pole's half-length is 0.5 m for the first 40 % of the run,
then grows to 1.5 m by 70 %. Under the ``tracking`` preset a vector session holds its base lr
and reports the drift signal (docs/tracking.md, round 13); ``--eta-range 4`` lets detected
drift raise the lr up to 4×.

    python examples/python/sb3_dqn.py --short        # 3k steps, ~10-20 s
    python examples/python/sb3_dqn.py                # 50k steps, a few minutes
    python examples/python/sb3_dqn.py --url http://127.0.0.1:8080 --preset robust
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time
from contextlib import ExitStack

import gymnasium as gym
import numpy as np
import torch

try:
    import htsched
except ImportError:  # run from a checkout without `pip install ./clients/python`
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "clients" / "python"))
    import htsched
from htsched.server import ServerProcess

try:
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
except ImportError:
    sys.exit("this example needs stable-baselines3: pip install stable-baselines3")
from htsched.sb3 import HTSchedCallback


class GrowingPole(gym.Wrapper):
    """CartPole whose pole half-length follows the run's step count."""

    def __init__(self, env: gym.Env, n_steps: int) -> None:
        super().__init__(env)
        self.n_steps, self.t = n_steps, 0

    def length(self) -> float:
        a, b = 0.4 * self.n_steps, 0.7 * self.n_steps
        return 0.5 if self.t <= a else 0.5 + min(1.0, (self.t - a) / (b - a))

    def step(self, action):
        self.t += 1
        cp = self.env.unwrapped
        cp.length = self.length()
        cp.polemass_length = cp.masspole * cp.length
        return self.env.step(action)


class Progress(BaseCallback):
    """Prints the learning curve next to what the htsched callback applied."""

    def __init__(self, ht: HTSchedCallback, pole: GrowingPole, every: int) -> None:
        super().__init__()
        self.ht, self.pole, self.every = ht, pole, every

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0 and self.model.ep_info_buffer:
            ret = np.mean([e["r"] for e in list(self.model.ep_info_buffer)[-10:]])
            s = self.ht.schedule or {}
            z = ((s.get("proxies") or {}).get("drift") or {}).get("smoothed_z")
            print(f"step {self.num_timesteps:6d}  pole {self.pole.length():.2f} m  "
                  f"return(last 10) {ret:6.1f}  lr "
                  f"{self.model.policy.optimizer.param_groups[0]['lr']:.2e}  tau "
                  f"{self.model.tau:.1e}  v{self.ht.version}  drift z~ "
                  f"{'n/a' if z is None else f'{z:.2f}'}", flush=True)
        return True


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--short", action="store_true", help="a run of a few seconds")
    p.add_argument("--url", help="an htsched server (default: start one with ServerProcess)")
    p.add_argument("--steps", type=int, help="environment steps (default 50k, --short 3k)")
    p.add_argument("--preset", default="tracking", help="the session preset (default tracking)")
    p.add_argument("--eta-range", type=float,
                   help="tracking: let detected drift raise the lr up to this multiple")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    n_steps = args.steps or (3_000 if args.short else 50_000)
    h, w1 = (250, 500) if args.short else (500, 2000)

    pole = GrowingPole(gym.make("CartPole-v1"), n_steps)
    model = DQN("MlpPolicy", pole, learning_rate=1e-3, buffer_size=20_000,
                learning_starts=500 if args.short else 1_000, batch_size=64, train_freq=2,
                target_update_interval=1, tau=5e-3, exploration_fraction=0.2,
                exploration_final_eps=0.05, policy_kwargs={"net_arch": [64, 64]},
                seed=args.seed, device="cpu")
    t0 = time.monotonic()
    with ExitStack() as stack:
        url = args.url or stack.enter_context(ServerProcess()).url
        client = stack.enter_context(htsched.Client(url, timeout=10.0, retries=1))
        # eta0/nu0 default to the model's learning rate and tau; features to the raw
        # observation keyed by a 12-bit SimHash
        config = {"preset": args.preset, "w1": w1, "w2": 2 * w1, "h": h, "min_samples": 8}
        if args.eta_range is not None:
            config["eta_range"] = args.eta_range
        ht = HTSchedCallback(client, config=config, labels={"example": "sb3_dqn"}, verbose=1)
        progress = Progress(ht, pole, every=1_000 if args.short else 2_500)
        model.learn(n_steps, callback=CallbackList([ht, progress]))
        total = ht.session.detail()["transitions_total"] if ht.session is not None else 0
        print(f"session {ht.session.id if ht.session else None} on {url}: preset "
              f"{args.preset}, {total} transitions received")
        if ht.session is not None:
            ht.session.delete()

    rets = [e["r"] for e in model.ep_info_buffer] or [0.0]
    print(f"done: {model.num_timesteps} steps, mean return of the last {len(rets)} episodes "
          f"{np.mean(rets):.1f}, schedule v{ht.version}, lr "
          f"{model.policy.optimizer.param_groups[0]['lr']:.2e}, tau {model.tau:.1e}, "
          f"failures {ht.failures} ({time.monotonic() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
