"""Classic-control tasks whose physics drift during training.

A run of ``n_steps`` environment steps has a dimensionless drift coordinate ``z[t]`` in [-1, 1]
for every global step ``t`` (not reset between episodes):

* a stationary phase, ``z = 0`` for the first ``stationary_frac`` of the run;
* then a drift at a random, varying speed: the rest of the run is cut into segments of random
  length (4–12 % of the run each); each segment has its own speed, log-uniform in
  [0.25, 2.5] × ``base_speed`` with a random sign; ``z`` integrates the speed and reflects at ±1.

The realisation depends only on ``(seed, n_steps)`` and the task's path length (its own
``numpy`` generator), so runs of different methods with the same seed see exactly the same
physics at the same step.

``DriftWrapper`` writes the task's physical parameters as a function of ``z[t]`` into the
unwrapped environment before every step. ``drifting=False`` keeps ``z = 0`` (the initial physics)
throughout: the stationary control.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

STATIONARY_FRAC = 0.25
# Mean |speed| is about 0.85 * base_speed; with base_speed = 6 / n_drift the coordinate travels
# ≈ 5 units over the drift phase: two or three crossings of the whole range.
BASE_SPEED_PATH = 6.0


def drift_path(seed: int, n_steps: int, drifting: bool = True,
               stationary_frac: float = STATIONARY_FRAC,
               path_length: float = BASE_SPEED_PATH) -> tuple[np.ndarray, np.ndarray]:
    """(z, speed) per global step 1..n_steps (index 0 = step 1), both float64 arrays.

    ``path_length`` sets the base speed (``path_length / drift steps``): z travels about
    0.85 × ``path_length`` over the drift phase."""
    z = np.zeros(n_steps)
    v = np.zeros(n_steps)
    if not drifting:
        return z, v
    rng = np.random.default_rng([seed, 0x5EED, 17])
    t0 = int(round(stationary_frac * n_steps))
    n_drift = n_steps - t0
    if n_drift <= 0:
        return z, v
    base = path_length / n_drift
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
# The physics of each task as a function of z (z = 0 is gymnasium's default physics).
#
# Chosen by measurement (README): a DQN policy trained at z = 0 and then frozen keeps ≈ 500 on
# CartPole under a pole mass ×0.3 … ×10, a push force ×0.3 … ×3 or a shorter pole, but falls to
# 66 at a pole half-length of 1.0 and to 40 at 1.5: the pole length is the drift that forces
# relearning. On Acrobot a frozen policy (an energy pump) shrugs off link masses, lengths and a
# bias torque; what matters is the motor's strength, so Acrobot's drift is mostly a drift of
# difficulty.

CARTPOLE_LENGTH_RATIO = 3.0   # half-length 0.5·3^z: 0.17 … 1.5 m
ACROBOT_TORQUE_EXP = -0.75    # motor torque 2^(-0.75z): 1.68 … 0.59 N·m
ACROBOT_MASS_EXP = 0.5        # outer-link mass 2^(0.5z): 0.71 … 1.41 kg


def cartpole_physics(z: float) -> dict:
    """The pole's half-length 0.5·3^z m (gymnasium's 0.5 at z = 0)."""
    return {"length": 0.5 * CARTPOLE_LENGTH_RATIO ** z}


def apply_cartpole(env, z: float, action=None) -> None:
    env.length = cartpole_physics(z)["length"]
    env.polemass_length = env.masspole * env.length


CARTPOLE_FORCE_RATIO = 3.0    # push force 10·3^z: 3.3 … 30 N (held-out task)


def cartpole_push_physics(z: float) -> dict:
    """The push force 10·3^z N (gymnasium's 10 at z = 0). A held-out task
    (evals/config-heldout.json): a frozen policy keeps ≈ 500 under ×0.3 … ×3 (above), so the
    drift is real in the next states but does not force relearning."""
    return {"force_mag": 10.0 * CARTPOLE_FORCE_RATIO ** z}


def apply_cartpole_push(env, z: float, action=None) -> None:
    env.force_mag = cartpole_push_physics(z)["force_mag"]


def acrobot_physics(z: float) -> dict:
    """Motor torque 2^(-0.75z) N·m (weaker for z > 0) and outer-link mass 2^(0.5z) kg."""
    return {"torque": 2.0 ** (ACROBOT_TORQUE_EXP * z), "LINK_MASS_2": 2.0 ** (ACROBOT_MASS_EXP * z)}


def apply_acrobot(env, z: float, action=None) -> None:
    p = acrobot_physics(z)
    env.AVAIL_TORQUE = [-p["torque"], 0.0, p["torque"]]
    env.LINK_MASS_2 = p["LINK_MASS_2"]


class DriftWrapper(gym.Wrapper):
    """Sets the physics from ``z[t]`` before each step; ``t`` counts steps over the whole run."""

    def __init__(self, env, z: np.ndarray, apply):
        super().__init__(env)
        self.z = z
        self.apply = apply
        self.t = 0  # steps taken so far

    @property
    def z_now(self) -> float:
        return float(self.z[min(self.t, len(self.z) - 1)]) if len(self.z) else 0.0

    def step(self, action):
        self.apply(self.env.unwrapped, self.z_now, action)
        self.t += 1
        return self.env.step(action)


# Fixed per-dimension scales: the features sent to the service are the raw observation divided
# by these constants (a fixed map of the raw observation, never a learned representation).
OBS_SCALE = {
    "cartpole": np.array([2.4, 3.0, 0.21, 3.0]),
    "cartpole_push": np.array([2.4, 3.0, 0.21, 3.0]),
    "acrobot": np.array([1.0, 1.0, 1.0, 1.0, 4 * math.pi, 9 * math.pi]),
}
GYM_ID = {"cartpole": "CartPole-v1", "cartpole_push": "CartPole-v1", "acrobot": "Acrobot-v1"}
# CartPole's learner re-adapts fast: at path 6 a static learner at its best lr lost only ≈ 3 % of
# its area to the drift (6 seeds); at 12 it lost 9–13 % (README).
PATH_LENGTH = {"cartpole": 12.0, "cartpole_push": 12.0, "acrobot": BASE_SPEED_PATH}
APPLY = {"cartpole": apply_cartpole, "cartpole_push": apply_cartpole_push, "acrobot": apply_acrobot}
PHYSICS = {"cartpole": cartpole_physics, "cartpole_push": cartpole_push_physics,
           "acrobot": acrobot_physics}


def make_env(task: str, seed: int, n_steps: int, drifting: bool = True,
             fixed_z: float | None = None, max_episode_steps: int = 500):
    """The wrapped environment and the drift realisation (z, speed) per step.

    ``fixed_z`` (calibration only) holds the physics at that z for the whole run."""
    z, v = drift_path(seed, n_steps, drifting, path_length=PATH_LENGTH[task])
    if fixed_z is not None:
        z, v = np.full(n_steps, float(fixed_z)), np.zeros(n_steps)
    env = gym.make(GYM_ID[task], max_episode_steps=max_episode_steps)
    env = DriftWrapper(env, z, APPLY[task])
    env.action_space.seed(seed)
    return env, z, v
