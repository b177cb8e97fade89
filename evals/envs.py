"""Environments of the suite: the drifting ring MDP (paper App. F) and cliff walking with a
drifting slip, plus the seeded drift (speed) process shared by every task.

Everything here is deterministic given its seed. The random streams of an environment (mixing,
moves, reward noise, slips) are drawn per step index from the *environment* seed, the drift path
τ_t from the *drift* seed; the learner draws its exploration from a third seed. So for one test
seed every method sees the same drift and the same per-step environment noise (common random
numbers); only what the learner does with them differs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def rngs(seed: int):
    """(env, drift, learner) generators for one seed: separate, reproducible streams."""
    return (
        np.random.default_rng([int(seed), 1]),
        np.random.default_rng([int(seed), 2]),
        np.random.default_rng([int(seed), 3]),
    )


def drift_path(
    rng: np.random.Generator,
    n_steps: int,
    burn_in: int,
    seg_len: int,
    v0: float,
    factor: float,
    normalize_to: float | None = None,
) -> np.ndarray:
    """τ_t for t = 0..n_steps (τ_0 = 0): zero during the burn-in, then a piecewise-constant speed
    re-drawn log-uniformly in [v0/factor, v0·factor] every `seg_len` steps. With `normalize_to`
    the moving phase is rescaled so that τ_T equals it (the shape of the speed stays random)."""
    tau = np.zeros(n_steps + 1)
    moving = max(0, n_steps - burn_in)
    if moving == 0 or v0 == 0.0:
        return tau
    n_seg = -(-moving // seg_len)
    logs = rng.uniform(-math.log(factor), math.log(factor), size=n_seg)
    speeds = np.repeat(v0 * np.exp(logs), seg_len)[:moving]
    tau[burn_in + 1 :] = np.cumsum(speeds)
    if normalize_to is not None:
        tau *= normalize_to / tau[-1]
    return tau


# --------------------------------------------------------------------------------------------
# Ring MDP
# --------------------------------------------------------------------------------------------

W0 = np.array([0.8, 1.0, 0.9])
W1 = np.array([0.9, 1.0, 0.8])
REGIMES = ("length", "curvature", "kink", "transition", "stationary")


@dataclass(frozen=True)
class Ring:
    """The paper's ring (App. F) with the service's smooth construction (src/certify/ring.rs):
    actions L, N, R move −1, 0, +1 (a move succeeds with `p_move`, else stay), then with
    probability bias(τ) the outcome is shifted one step clockwise, then ε-uniform mixing.
    Rewards: a von Mises bump b(s; c) = exp(κ(cos(2π(s − c)/n) − 1)) with a continuous centre.

    τ is unbounded here (the drift process keeps moving it), so every regime is periodic in τ:
    * length:     c(τ) = n/4 + n·τ (τ counts turns), w(τ) = W0 + (W1 − W0)(1 − cos 2πτ)/2
    * curvature:  c(τ) = n/4 + (n/4)·sin 2πτ (back and forth: the same mean |dc/dτ| = n as
                  `length`, with a large second derivative), w as above, bias 0.15(1 − cos 2πτ)
    * kink:       two fixed bumps compete: r(s,L) = α b(s; 3n/8), r(s,R) = (1 − α) b(s; 5n/8),
                  r(s,N) = their mean, α(τ) = 0.5 − 0.2 cos 2πτ crosses ½ twice per unit τ
    * transition: the rewards of `length` at τ = 0, fixed; only the dynamics move, with the
                  bias 0.15(1 − cos 2πτ) of `curvature` (a held-out task: evals/config-heldout.json)
    * stationary: `length` frozen at τ = 0 (the control).

    Rewards are r_scale·r + r_shift (noise scales with r_scale): a task in other reward units.
    """

    regime: str = "length"
    n: int = 20
    eps: float = 0.1
    p_move: float = 0.9
    kappa: float = 2.0
    gamma: float = 0.9
    r_scale: float = 1.0
    r_shift: float = 0.0

    def _bump(self, c: np.ndarray) -> np.ndarray:
        """b(s; c) for centres c of shape (T,) → (T, n)."""
        s = np.arange(self.n)
        ang = 2.0 * np.pi * (s[None, :] - np.asarray(c, float)[:, None]) / self.n
        return np.exp(self.kappa * (np.cos(ang) - 1.0))

    def rewards(self, taus) -> np.ndarray:
        """Mean rewards r_τ(s, a) for a vector of τ → (T, n, 3)."""
        taus = np.atleast_1d(np.asarray(taus, float))
        return self.r_scale * self._unit_rewards(taus) + self.r_shift

    def _unit_rewards(self, taus: np.ndarray) -> np.ndarray:
        n = self.n
        regime = self.regime
        if regime in ("stationary", "transition"):
            taus = np.zeros_like(taus)
            regime = "length"
        if regime in ("length", "curvature"):
            mix = 0.5 * (1.0 - np.cos(2.0 * np.pi * taus))
            w = W0[None, :] + (W1 - W0)[None, :] * mix[:, None]  # (T, 3)
            if regime == "length":
                c = n / 4.0 + n * taus
            else:
                c = n / 4.0 + (n / 4.0) * np.sin(2.0 * np.pi * taus)
            return self._bump(c)[:, :, None] * w[:, None, :]
        if regime == "kink":
            alpha = 0.5 - 0.2 * np.cos(2.0 * np.pi * taus)
            bl = self._bump(np.array([0.375 * n]))[0]
            br = self._bump(np.array([0.625 * n]))[0]
            L = alpha[:, None] * bl[None, :]
            R = (1.0 - alpha)[:, None] * br[None, :]
            return np.stack([L, 0.5 * (L + R), R], axis=2)
        raise ValueError(f"unknown ring regime {self.regime!r}")

    def bias(self, taus) -> np.ndarray:
        taus = np.atleast_1d(np.asarray(taus, float))
        if self.regime in ("curvature", "transition"):
            return 0.15 * (1.0 - np.cos(2.0 * np.pi * taus))
        return np.zeros_like(taus)

    def kernel(self, bias: float) -> np.ndarray:
        """P(·|s, a) → (n, 3, n), rows exactly stochastic (same formula as ring.rs)."""
        n = self.n
        P = np.full((n, 3, n), self.eps / n)
        for s in range(n):
            for a, step in enumerate((-1, 0, 1)):
                k = np.zeros(n)
                if step == 0:
                    k[s] = 1.0
                else:
                    k[(s + step) % n] += self.p_move
                    k[s] += 1.0 - self.p_move
                P[s, a] += (1.0 - self.eps) * ((1.0 - bias) * k + bias * np.roll(k, 1))
        P /= P.sum(axis=2, keepdims=True)
        return P

    def mdp(self, tau: float):
        """(P, r) of M_τ."""
        return self.kernel(float(self.bias(tau)[0])), self.rewards(tau)[0]

    @property
    def reward_scale(self) -> float:
        return self.r_scale


# --------------------------------------------------------------------------------------------
# Cliff walking with a drifting slip
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cliff:
    """4×12 cliff walking (Sutton & Barto ex. 6.6): start bottom-left, goal bottom-right, the
    bottom row between them is the cliff (−100 and back to the start), −1 per step otherwise.
    Actions up, right, down, left. With probability slip(τ) = slip_start + (slip_max −
    slip_start)·τ the executed action is uniform over the four (the intended one included):
    `slip_max` is the slip at the end of the drift, and the held-out `cliff_calm` runs it from
    0.3 down to 0. The goal is terminal (absorbing, reward 0 in the DP). Discount γ for the
    learner and for the exact DP (episode returns are undiscounted).
    """

    rows: int = 4
    cols: int = 12
    slip_max: float = 0.3
    gamma: float = 0.95
    slip_start: float = 0.0

    @property
    def n_states(self) -> int:
        return self.rows * self.cols

    @property
    def start(self) -> int:
        return (self.rows - 1) * self.cols

    @property
    def goal(self) -> int:
        return self.rows * self.cols - 1

    @property
    def reward_scale(self) -> float:
        return 100.0

    def deterministic(self):
        """det_next (S, 4) ints and det_reward (S, 4) for the intended move."""
        S = self.n_states
        nxt = np.zeros((S, 4), dtype=np.int64)
        rew = np.full((S, 4), -1.0)
        moves = [(-1, 0), (0, 1), (1, 0), (0, -1)]
        for s in range(S):
            r0, c0 = divmod(s, self.cols)
            for a, (dr, dc) in enumerate(moves):
                r1 = min(max(r0 + dr, 0), self.rows - 1)
                c1 = min(max(c0 + dc, 0), self.cols - 1)
                s1 = r1 * self.cols + c1
                if r1 == self.rows - 1 and 0 < c1 < self.cols - 1:  # the cliff
                    rew[s, a] = -100.0
                    s1 = self.start
                nxt[s, a] = s1
            if s == self.goal:
                nxt[s, :] = s
                rew[s, :] = 0.0
        return nxt, rew

    def slip(self, tau) -> np.ndarray:
        x = np.clip(np.atleast_1d(np.asarray(tau, float)), 0.0, 1.0)
        return self.slip_start + (self.slip_max - self.slip_start) * x

    def mover(self, env_rng: np.random.Generator, tau: np.ndarray):
        """move(j, s, a) -> (s', r) for step j + 1 of a run on the drift path τ, from the
        environment's own streams (drawn here, once per run, in a fixed order)."""
        T = len(tau) - 1
        slip = self.slip(tau).tolist()
        uslip = env_rng.random(T).tolist()
        slipa = env_rng.integers(0, 4, T).tolist()
        nxt_a, rew_a = self.deterministic()
        nxt, rew = nxt_a.tolist(), rew_a.tolist()

        def move(j, s, a):
            ae = slipa[j] if uslip[j] < slip[j + 1] else a
            return nxt[s][ae], rew[s][ae]

        return move

    def mdp(self, tau: float):
        nxt, rew = self.deterministic()
        S = self.n_states
        p = float(self.slip(tau)[0])
        onehot = np.zeros((S, 4, S))
        onehot[np.arange(S)[:, None], np.arange(4)[None, :], nxt] = 1.0
        P = (1.0 - p) * onehot + p * onehot.mean(axis=1, keepdims=True)
        r = (1.0 - p) * rew + p * rew.mean(axis=1, keepdims=True)
        return P, r


# --------------------------------------------------------------------------------------------
# Windy gridworld with a drifting wind (a held-out task: evals/config-heldout.json)
# --------------------------------------------------------------------------------------------

WIND = (0, 0, 0, 1, 1, 1, 2, 2, 1, 0)


@dataclass(frozen=True)
class Windy:
    """7×10 windy gridworld (Sutton & Barto ex. 6.5): start (3, 0), goal (3, 7), −1 per step,
    actions up, right, down, left; the wind of the current column pushes the agent up by its
    strength. The wind pattern drifts sideways: at shift x(τ) = shift_max·τ the column c has the
    wind of column c − k (cyclically) with probability 1 − f and of c − k − 1 with probability f,
    where k = ⌊x⌋ and f = x − k, so the kernel moves continuously with τ. The goal is terminal."""

    rows: int = 7
    cols: int = 10
    shift_max: float = 3.0
    gamma: float = 0.95

    @property
    def n_states(self) -> int:
        return self.rows * self.cols

    @property
    def start(self) -> int:
        return 3 * self.cols

    @property
    def goal(self) -> int:
        return 3 * self.cols + 7

    @property
    def reward_scale(self) -> float:
        return 1.0

    def table(self, k: int) -> np.ndarray:
        """Next states (S, 4) with the wind pattern shifted k columns."""
        S = self.n_states
        nxt = np.zeros((S, 4), dtype=np.int64)
        moves = [(-1, 0), (0, 1), (1, 0), (0, -1)]
        for s in range(S):
            r0, c0 = divmod(s, self.cols)
            wind = WIND[(c0 - k) % self.cols]
            for a, (dr, dc) in enumerate(moves):
                r1 = min(max(r0 + dr - wind, 0), self.rows - 1)
                c1 = min(max(c0 + dc, 0), self.cols - 1)
                nxt[s, a] = r1 * self.cols + c1
        nxt[self.goal, :] = self.goal
        return nxt

    def shift(self, tau) -> np.ndarray:
        return self.shift_max * np.clip(np.atleast_1d(np.asarray(tau, float)), 0.0, 1.0)

    def mdp(self, tau: float):
        x = float(self.shift(tau)[0])
        k = int(math.floor(x))
        f = x - k
        S = self.n_states
        P = np.zeros((S, 4, S))
        rows, acts = np.arange(S)[:, None], np.arange(4)[None, :]
        P[rows, acts, self.table(k)] += 1.0 - f
        P[rows, acts, self.table(k + 1)] += f
        r = np.full((S, 4), -1.0)
        r[self.goal, :] = 0.0
        return P, r

    def mover(self, env_rng: np.random.Generator, tau: np.ndarray):
        """move(j, s, a) -> (s', r) for step j + 1 (see `Cliff.mover`)."""
        T = len(tau) - 1
        x = self.shift(tau)
        k = np.floor(x).astype(np.int64)
        frac = (x - k).tolist()
        k = k.tolist()
        uwind = env_rng.random(T).tolist()
        tables = [self.table(i).tolist() for i in range(int(math.ceil(self.shift_max)) + 2)]

        def move(j, s, a):
            nxt = tables[k[j + 1] + (uwind[j] < frac[j + 1])]
            return nxt[s][a], -1.0

        return move
