"""Exact dynamic programming on small tabular MDPs (numpy only).

P has shape (S, A, S) (rows stochastic), r has shape (S, A). Terminal states are modelled as
absorbing states with zero reward, so every function here works with one discount γ < 1.
"""

from __future__ import annotations

import numpy as np


def policy_eval(P: np.ndarray, r: np.ndarray, gamma: float, pi: np.ndarray) -> np.ndarray:
    """V^π by one linear solve: (I − γ P_π) V = r_π, π deterministic (S,) ints."""
    S = r.shape[0]
    idx = np.arange(S)
    P_pi = P[idx, pi]  # (S, S)
    r_pi = r[idx, pi]
    return np.linalg.solve(np.eye(S) - gamma * P_pi, r_pi)


def policy_eval_iterative(P, r, gamma, pi, tol=1e-13, max_iter=100_000) -> np.ndarray:
    """V^π by repeated application of the Bellman operator T_π (for tests)."""
    S = r.shape[0]
    idx = np.arange(S)
    P_pi = P[idx, pi]
    r_pi = r[idx, pi]
    V = np.zeros(S)
    for _ in range(max_iter):
        V_new = r_pi + gamma * P_pi @ V
        if np.max(np.abs(V_new - V)) < tol:
            return V_new
        V = V_new
    return V


def q_from_v(P, r, gamma, V) -> np.ndarray:
    return r + gamma * (P @ V)


def q_star(P: np.ndarray, r: np.ndarray, gamma: float, pi0: np.ndarray | None = None):
    """Q*, V*, π* by policy iteration (exact linear solves), then two Bellman sweeps.

    Policy iteration changes an action only when it improves by more than 1e-12, so it stops
    on ties; the returned Q satisfies ‖TQ − Q‖∞ ≲ 1e-13 for γ ≤ 0.99 on small MDPs.
    """
    S, A = r.shape
    pi = np.argmax(r, axis=1) if pi0 is None else np.asarray(pi0).copy()
    idx = np.arange(S)
    for _ in range(1000):
        V = policy_eval(P, r, gamma, pi)
        Q = q_from_v(P, r, gamma, V)
        best = np.argmax(Q, axis=1)
        improve = Q[idx, best] > Q[idx, pi] + 1e-12
        if not improve.any():
            break
        pi = np.where(improve, best, pi)
    # polish: V* = max Q (two sweeps remove the solve's rounding from the fixed point)
    for _ in range(2):
        V = Q.max(axis=1)
        Q = q_from_v(P, r, gamma, V)
    return Q, Q.max(axis=1), np.argmax(Q, axis=1)


def bellman_residual(P, r, gamma, Q) -> float:
    return float(np.max(np.abs(r + gamma * (P @ Q.max(axis=1)) - Q)))


def greedy(Q: np.ndarray) -> np.ndarray:
    """Greedy policy, ties broken to the lowest action index (as the learners do)."""
    return np.argmax(Q, axis=1)
