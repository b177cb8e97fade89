"""Classic-control tasks whose physics drift during training.

A run of ``n_steps`` environment steps has a dimensionless drift coordinate ``z[t]`` in [-1, 1]
for every global step ``t`` (not reset between episodes):

* a stationary phase, ``z = 0`` for the first ``stationary_frac`` of the run;
* then a drift at a random, varying speed: the rest of the run is cut into segments of random
  length (4–12 % of the run each); each segment has its own speed, log-uniform in
  [0.25, 2.5] × ``base_speed`` with a random sign; ``z`` integrates the speed and reflects at ±1.

The realisation depends only on ``(seed, n_steps)`` (its own ``numpy`` generator), so runs of
different methods with the same seed see exactly the same physics at the same step.

``DriftWrapper`` writes the task's physical parameters as a function of ``z[t]`` into the
unwrapped environment before every step. ``drifting=False`` keeps ``z = 0`` (the initial physics)
throughout: the stationary control.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

STATIONARY_FRAC = 0.25
# Mean |speed| is about 0.85 * base_speed; with base_speed = 5 / n_drift the coordinate travels
# ≈ 4 units over the drift phase: two to three crossings of the whole range.
BASE_SPEED_PATH = 5.0


def drift_path(seed: int, n_steps: int, drifting: bool = True,
               stationary_frac: float = STATIONARY_FRAC) -> tuple[np.ndarray, np.ndarray]:
    """(z, speed) per global step 1..n_steps (index 0 = step 1), both float64 arrays."""
    z = np.zeros(n_steps)
    v = np.zeros(n_steps)
    if not drifting:
        return z, v
    rng = np.random.default_rng([seed, 0x5EED, 17])
    t0 = int(round(stationary_frac * n_steps))
    n_drift = n_steps - t0
    if n_drift <= 0:
        return z, v
    base = BASE_SPEED_PATH / n_drift
    t = t0
    while t < n_steps:
        seg = int(rng.integers(max(1, int(0.04 * n_steps)), max(2, int(0.12 * n_steps)) + 1))
        speed = base * math.exp(rng.uniform(math.log(0.25), math.log(2.5)))
        speed *= 1.0 if rng.random() < 0.5 else -1.0
        v[t:t + seg] = speed
        t += seg
    cur = 0.0
    sign = 1.0
    for i in range(t0, n_steps):
        cur += sign * v[i]
        if cur > 1.0:
            cur = 2.0 - cur
            sign = -sign
        elif cur < -1.0:
            cur = -2.0 - cur
            sign = -sign
        z[i] = cur
        v[i] = sign * v[i]  # the signed speed actually followed
    return z, v


# ------------------------------------------------------------------------------------------
# The physics of each task as a function of z.

def cartpole_physics(z: float) -> dict:
    """z = -1: a short, light pole pushed hard (fast, twitchy dynamics); z = +1: a long, heavy
    pole on a heavy cart with a weak push (slow, sluggish, easy to over-steer)."""
    return {
        "length": 0.5 * 2.0 ** (1.5 * z),      # half-length 0.18 … 1.41 (default 0.5)
        "masspole": 0.1 * 2.0 ** (1.5 * z),    # 0.035 … 0.28 (default 0.1)
        "masscart": 1.0 * 2.0 ** (0.5 * z),    # 0.71 … 1.41 (default 1.0)
        "force_mag": 10.0 * 2.0 ** (-1.0 * z),  # 20 … 5 (default 10)
    }


def apply_cartpole(env, z: float) -> None:
    p = cartpole_physics(z)
    env.length = p["length"]
    env.masspole = p["masspole"]
    env.masscart = p["masscart"]
    env.force_mag = p["force_mag"]
    env.total_mass = env.masspole + env.masscart
    env.polemass_length = env.masspole * env.length


def acrobot_physics(z: float) -> dict:
    """z = +1: a heavy, long outer link driven by a weak motor (much harder to swing up);
    z = -1: a light, short outer link and a strong motor."""
    return {
        "LINK_MASS_2": 1.0 * 2.0 ** z,           # 0.5 … 2 (default 1)
        "LINK_LENGTH_1": 1.0 * 2.0 ** (0.5 * z),  # 0.71 … 1.41 (default 1)
        "torque": 1.0 * 2.0 ** (-0.6 * z),        # 1.52 … 0.66 (default 1)
    }


def apply_acrobot(env, z: float) -> None:
    p = acrobot_physics(z)
    env.LINK_MASS_2 = p["LINK_MASS_2"]
    env.LINK_LENGTH_1 = p["LINK_LENGTH_1"]
    env.AVAIL_TORQUE = [-p["torque"], 0.0, p["torque"]]


class DriftWrapper(gym.Wrapper):
    """Sets the physics from ``z[t]`` before each step; ``t`` counts steps over the whole run."""

    def __init__(self, env, z: np.ndarray, apply):
        super().__init__(env)
        self.z = z
        self.apply = apply
        self.t = 0  # steps taken so far
        self.apply(self.env.unwrapped, float(z[0]) if len(z) else 0.0)

    def step(self, action):
        i = min(self.t, len(self.z) - 1)
        self.apply(self.env.unwrapped, float(self.z[i]))
        self.t += 1
        return self.env.step(action)


# Fixed per-dimension scales: the features sent to the service are the raw observation divided
# by these constants (a fixed map of the raw observation, never a learned representation).
OBS_SCALE = {
    "cartpole": np.array([2.4, 3.0, 0.21, 3.0]),
    "acrobot": np.array([1.0, 1.0, 1.0, 1.0, 4 * math.pi, 9 * math.pi]),
}
GYM_ID = {"cartpole": "CartPole-v1", "acrobot": "Acrobot-v1"}
APPLY = {"cartpole": apply_cartpole, "acrobot": apply_acrobot}
PHYSICS = {"cartpole": cartpole_physics, "acrobot": acrobot_physics}


def make_env(task: str, seed: int, n_steps: int, drifting: bool = True):
    """The wrapped environment and the drift realisation (z, speed) per step."""
    z, v = drift_path(seed, n_steps, drifting)
    env = gym.make(GYM_ID[task])
    env = DriftWrapper(env, z, APPLY[task])
    env.action_space.seed(seed)
    return env, z, v
