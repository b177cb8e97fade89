"""The tabular tasks: drifting ring (Q-learning), cliff walking with drifting slip and the windy
gridworld with a drifting wind (Q-learning), and planning on the drifting ring (online model +
sampled depth-limited lookahead).

Every task follows the same protocol (`Task`): `grid` (base configs to tune over),
`run(method_cfg, base, seed, drifting, server_url) -> dict`, `metric`, `higher_is_better`.
`method_cfg` is None for a static learner, else `{"method", "session_config", ...}` built by the
harness from `evals/config.json`; the task adds its `features` and talks to the service through
`evals.service`. All metrics are exact: computed by DP on the true MDP M_τ at every check.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from . import dp, service
from .envs import Cliff, Ring, Windy, drift_path, rngs


class Task:
    name: str
    metric: str
    higher_is_better: bool
    control: bool = False  # a stationary control task (no drift whatever `drifting` says)
    group: str
    grid: list

    def __init__(self, name: str, tcfg: dict):
        self.name = name
        self.cfg = tcfg
        self.group = tcfg.get("group", tcfg["kind"])
        self.grid = [dict(g) for g in tcfg["grid"]]
        self.control = bool(tcfg.get("control", False))

    def run(self, method_cfg, base, seed, drifting, server_url=None) -> dict:  # pragma: no cover
        raise NotImplementedError


_TRUTH: "OrderedDict[tuple, dict]" = OrderedDict()


def _cache_get(key, make):
    if key in _TRUTH:
        _TRUTH.move_to_end(key)
        return _TRUTH[key]
    val = make()
    _TRUTH[key] = val
    while len(_TRUTH) > 8:
        _TRUTH.popitem(last=False)
    return val


def _diverged(Qa: np.ndarray, scale: float) -> bool:
    return (not np.all(np.isfinite(Qa))) or float(np.max(np.abs(Qa))) > 1e6 * scale


class _Schedule:
    """The learner's side of a session: open, send each period, close, collect history."""

    def __init__(self, method_cfg, server_url, features):
        self.sess = None
        self.method_cfg = method_cfg
        self.local = {"tick": [], "eta": [], "depth": [], "budget": [], "nu": [], "lambda": []}
        if method_cfg is not None:
            self.sess = service.create(server_url, method_cfg, features)
            self.base_schedule = self.sess.created["schedule"]

    def step(self, batch, q, weights, tick):
        sch = service.send(self.sess, batch, q, weights)
        for k in ("eta", "depth", "budget", "nu", "lambda"):
            self.local[k].append(float(sch.get(k, math.nan)))
        self.local["tick"].append(tick)
        return sch

    def close(self):
        if self.sess is None:
            return None
        hist = service.history(self.sess)
        try:
            self.sess.delete()
        except Exception:  # noqa: BLE001 - a failed delete does not change the run
            pass
        return hist or self.local


def _drifts(Qs: np.ndarray, taus: np.ndarray):
    """True drift per check: ‖Q*_k − Q*_{k−1}‖∞ and |Δτ| (first check against τ_0)."""
    dq = np.r_[0.0, np.max(np.abs(np.diff(Qs, axis=0)), axis=(1, 2))]
    dtau = np.abs(np.diff(np.r_[0.0, taus]))
    return dq, dtau


def _phase_split(regret: list, checks, h: int, burn_in: int, diverged: bool) -> dict:
    """The run's regret split at the end of the stationary burn-in (checks ≤ burn_in, then the
    moving phase). A schedule held at base on a stationary stream cannot change the first part,
    so the report shows the share of a gap that lies in each (SPEC 1.5, evals/README.md)."""
    if diverged:
        return {"regret_burn_in": math.nan, "regret_moving": math.nan}
    x = np.asarray(checks[: len(regret)])
    c = np.asarray(regret, float) * h
    return {"regret_burn_in": float(c[x <= burn_in].sum()), "regret_moving": float(c[x > burn_in].sum())}


# --------------------------------------------------------------------------------------------
# Ring + Q-learning
# --------------------------------------------------------------------------------------------


class RingTask(Task):
    metric = "regret"
    higher_is_better = False

    def __init__(self, name, tcfg):
        super().__init__(name, tcfg)
        self.env = Ring(regime=tcfg["regime"], n=tcfg["n"], eps=tcfg["eps_mix"],
                        p_move=tcfg["p_move"], kappa=tcfg["kappa"], gamma=tcfg["gamma"],
                        r_scale=tcfg.get("r_scale", 1.0), r_shift=tcfg.get("r_shift", 0.0))
        if self.env.regime == "stationary":
            self.control = True

    def tau(self, seed, drifting):
        c = self.cfg
        if not drifting or self.control:
            return np.zeros(c["steps"] + 1)
        return drift_path(rngs(seed)[1], c["steps"], c["burn_in"], c["seg_len"], c["v0"], c["speed_factor"])

    def truth(self, seed, drifting):
        """Q*, V*, P, r of M_τ at every check step k·h (cached per seed)."""
        c = self.cfg
        key = (self.name, int(seed), bool(drifting and not self.control), c["steps"], c["h"])

        def make():
            tau = self.tau(seed, drifting)
            checks = np.arange(c["h"], c["steps"] + 1, c["h"])
            Ps, rs, Qs, Vs = [], [], [], []
            pi = None
            for t in checks:
                P, r = self.env.mdp(tau[t])
                Q, V, pi = dp.q_star(P, r, self.env.gamma, pi)
                Ps.append(P), rs.append(r), Qs.append(Q), Vs.append(V)
            Qs = np.array(Qs)
            dq, dtau = _drifts(Qs, tau[checks])
            return {"tau": tau, "checks": checks, "P": Ps, "r": rs, "Q": Qs, "V": np.array(Vs),
                    "drift_q": dq, "drift_tau": dtau}

        return _cache_get(key, make)

    def run(self, method_cfg, base, seed, drifting, server_url=None):
        c = self.cfg
        env = self.env
        n, T, h = env.n, c["steps"], c["h"]
        gamma = env.gamma
        tr = self.truth(seed, drifting)
        tau = tr["tau"]
        env_rng, _, lrn_rng = rngs(seed)
        s = int(env_rng.integers(n))
        umix = env_rng.random(T).tolist()
        umixs = env_rng.integers(0, n, T).tolist()
        umove = env_rng.random(T).tolist()
        ubias = env_rng.random(T).tolist()
        noise = (c["sigma_r"] * env.reward_scale * env_rng.standard_normal(T)).tolist()
        uexp = lrn_rng.random(T).tolist()
        uact = lrn_rng.integers(0, 3, T).tolist()
        eps_g, eps_mix, p_move = c["eps_greedy"], env.eps, env.p_move

        eta = float(base["eta"])
        sched = _Schedule(method_cfg, server_url, {"tabular": {"n_states": n, "n_actions": 3}})
        Q = [[0.0, 0.0, 0.0] for _ in range(n)]
        regret, track, ret, etas = [], [], [], []
        diverged = False
        for k, t_check in enumerate(tr["checks"]):
            t0 = t_check - h  # steps t0+1 .. t_check, τ index = step
            R = env.rewards(tau[t0 + 1 : t_check + 1]).reshape(h, n * 3).tolist()
            bias = env.bias(tau[t0 + 1 : t_check + 1]).tolist()
            bs, ba, br, bn = [0] * h, [0] * h, [0.0] * h, [0] * h
            visits = [0] * n
            rsum = 0.0
            for i in range(h):
                j = t0 + i
                q = Q[s]
                if uexp[j] < eps_g:
                    a = uact[j]
                else:
                    a = 0
                    best = q[0]
                    if q[1] > best:
                        a, best = 1, q[1]
                    if q[2] > best:
                        a = 2
                r = R[i][s * 3 + a] + noise[j]
                if umix[j] < eps_mix:
                    s2 = umixs[j]
                else:
                    if a == 1 or umove[j] >= p_move:
                        s2 = s
                    else:
                        s2 = (s + a - 1) % n
                    if ubias[j] < bias[i]:
                        s2 = (s2 + 1) % n
                qn = Q[s2]
                m = qn[0] if qn[0] > qn[1] else qn[1]
                if qn[2] > m:
                    m = qn[2]
                q[a] += eta * (r + gamma * m - q[a])
                bs[i], ba[i], br[i], bn[i] = s, a, r, s2
                visits[s] += 1
                rsum += r
                s = s2
            Qa = np.array(Q)
            if _diverged(Qa, env.reward_scale):
                diverged = True
                break
            V_pi = dp.policy_eval(tr["P"][k], tr["r"][k], gamma, dp.greedy(Qa))
            regret.append(float(np.mean(tr["V"][k] - V_pi)))
            track.append(float(np.max(np.abs(Qa - tr["Q"][k]))))
            ret.append(rsum / h)
            etas.append(eta)
            if sched.sess is not None:
                vis = np.array(visits)
                sent = np.nonzero(vis)[0]
                batch = {"t": np.arange(t0 + 1, t_check + 1), "s": np.array(bs), "a": np.array(ba),
                         "r": np.array(br), "s_next": np.array(bn)}
                sch = sched.step(batch, Qa[sent], vis[sent], int(t_check))
                eta = float(sch["eta"])
                if not (math.isfinite(eta) and eta > 0):
                    diverged = True
                    break
        hist = sched.close()
        total = float(np.sum(regret) * h) if not diverged else math.nan
        return {
            "metric": total,
            "regret": total,
            "tracking_error_mean": float(np.mean(track)) if track else math.nan,
            "mean_reward": float(np.mean(ret)) if ret else math.nan,
            "curve": regret,
            "curve_x": tr["checks"][: len(regret)].tolist(),
            **_phase_split(regret, tr["checks"], h, c["burn_in"], diverged),
            "tracking_error": track,
            "eta_applied": etas,
            "diverged": diverged,
            "history": hist,
            "true_drift": {"tick": tr["checks"].tolist(), "q": tr["drift_q"].tolist(),
                           "tau": tr["drift_tau"].tolist()},
        }


# --------------------------------------------------------------------------------------------
# Cliff walking with drifting slip + Q-learning (and the windy gridworld, the same episodic loop)
# --------------------------------------------------------------------------------------------


class CliffTask(Task):
    """Episodic Q-learning on a grid whose kernel drifts: the environment gives `mover`, `mdp`,
    `start`, `goal`, `n_states`, `gamma` and `reward_scale`."""

    metric = "area"
    higher_is_better = True

    def __init__(self, name, tcfg):
        super().__init__(name, tcfg)
        self.env = Cliff(slip_max=tcfg["slip_max"], gamma=tcfg["gamma"],
                         slip_start=tcfg.get("slip_start", 0.0))

    def tau(self, seed, drifting):
        c = self.cfg
        if not drifting or self.control:
            return np.zeros(c["steps"] + 1)
        return drift_path(rngs(seed)[1], c["steps"], c["burn_in"], c["seg_len"], 1.0,
                          c["speed_factor"], normalize_to=1.0)

    def truth(self, seed, drifting):
        c = self.cfg
        key = (self.name, int(seed), bool(drifting and not self.control), c["steps"], c["h"])

        def make():
            tau = self.tau(seed, drifting)
            checks = np.arange(c["h"], c["steps"] + 1, c["h"])
            Ps, rs, Qs, Vs = [], [], [], []
            pi = None
            for t in checks:
                P, r = self.env.mdp(tau[t])
                Q, V, pi = dp.q_star(P, r, self.env.gamma, pi)
                Ps.append(P), rs.append(r), Qs.append(Q), Vs.append(V)
            Qs = np.array(Qs)
            dq, dtau = _drifts(Qs, tau[checks])
            return {"tau": tau, "checks": checks, "P": Ps, "r": rs, "Q": Qs, "V": np.array(Vs),
                    "drift_q": dq, "drift_tau": dtau}

        return _cache_get(key, make)

    def run(self, method_cfg, base, seed, drifting, server_url=None):
        c = self.cfg
        env = self.env
        S, T, h, gamma = env.n_states, c["steps"], c["h"], env.gamma
        start, goal, tmax = env.start, env.goal, c["max_episode_steps"]
        tr = self.truth(seed, drifting)
        env_rng, _, lrn_rng = rngs(seed)
        move = env.mover(env_rng, tr["tau"])
        uexp = lrn_rng.random(T).tolist()
        uact = lrn_rng.integers(0, 4, T).tolist()
        eps_g = c["eps_greedy"]

        eta = float(base["eta"])
        sched = _Schedule(method_cfg, server_url, {"tabular": {"n_states": S, "n_actions": 4}})
        Q = [[0.0] * 4 for _ in range(S)]
        s, ep_ret, ep_len = start, 0.0, 0
        returns, ends, regret, etas = [], [], [], []
        diverged = False
        for k, t_check in enumerate(tr["checks"]):
            t0 = t_check - h
            bs, ba, br, bn = [0] * h, [0] * h, [0.0] * h, [0] * h
            visits = [0] * S
            for i in range(h):
                j = t0 + i
                q = Q[s]
                if uexp[j] < eps_g:
                    a = uact[j]
                else:
                    a, best = 0, q[0]
                    for b in (1, 2, 3):
                        if q[b] > best:
                            a, best = b, q[b]
                s2, r = move(j, s, a)
                if s2 == goal:
                    target = r
                else:
                    qn = Q[s2]
                    target = r + gamma * max(qn)
                q[a] += eta * (target - q[a])
                bs[i], ba[i], br[i], bn[i] = s, a, r, s2
                visits[s] += 1
                ep_ret += r
                ep_len += 1
                if s2 == goal or ep_len >= tmax:
                    returns.append(ep_ret)
                    ends.append(int(j) + 1)
                    s, ep_ret, ep_len = start, 0.0, 0
                else:
                    s = s2
            Qa = np.array(Q)
            if _diverged(Qa, env.reward_scale):
                diverged = True
                break
            V_pi = dp.policy_eval(tr["P"][k], tr["r"][k], gamma, dp.greedy(Qa))
            regret.append(float(tr["V"][k][start] - V_pi[start]))
            etas.append(eta)
            if sched.sess is not None:
                vis = np.array(visits)
                sent = np.nonzero(vis)[0]
                batch = {"t": np.arange(t0 + 1, t_check + 1), "s": np.array(bs), "a": np.array(ba),
                         "r": np.array(br), "s_next": np.array(bn)}
                sch = sched.step(batch, Qa[sent], vis[sent], int(t_check))
                eta = float(sch["eta"])
                if not (math.isfinite(eta) and eta > 0):
                    diverged = True
                    break
        hist = sched.close()
        n_final = max(1, len(returns) // 10)
        area = float(np.mean(returns)) if returns and not diverged else math.nan
        return {
            "metric": area,
            "area": area,
            "final": float(np.mean(returns[-n_final:])) if returns and not diverged else math.nan,
            "regret": float(np.sum(regret) * h) if not diverged else math.nan,
            "episodes": len(returns),
            "curve": returns,
            "curve_x": ends,
            "regret_curve": regret,
            "eta_applied": etas,
            "diverged": diverged,
            "history": hist,
            "true_drift": {"tick": tr["checks"].tolist(), "q": tr["drift_q"].tolist(),
                           "tau": tr["drift_tau"].tolist()},
        }


class WindyTask(CliffTask):
    def __init__(self, name, tcfg):
        Task.__init__(self, name, tcfg)
        self.env = Windy(shift_max=tcfg["shift_max"], gamma=tcfg["gamma"])


# --------------------------------------------------------------------------------------------
# Planning on the drifting ring: online model + sampled depth-limited lookahead
# --------------------------------------------------------------------------------------------


class PlanningTask(RingTask):
    """The agent learns P̂ (counts with exponential forgetting `model_forget` per visit of (s,a),
    from a uniform prior) and r̂ (EMA with the same rate) online, and acts ε-greedily on a sampled
    depth-limited lookahead: for each root action, B/3 simulated trajectories of depth D through
    the learned model with a rollout policy greedy in r̂ + γP̂V̂ (`rollout: "greedy"`, or uniform
    with `"random"`), leaf value γ^D·V̂(s_D) with V̂ learned
    by TD(0) on the real transitions (`leaf: "td"`) or 0 (`leaf: "zero"`).

    With a schedule, D_t = D_fixed + (depth_t − depth_base) (the service's change in depth, so
    its base equals the fixed setting's) and B is rescaled so that the run's total simulated
    transitions Σ B_t·D_t match the fixed setting's B·D per decision: the compute the service
    asks for, c_t = (budget_t/budget_base)·B·D, is normalised by its running mean, and B_t =
    round(c_t/mean(c)/D_t·B·D). The realised ratio is reported as `compute_ratio`.

    Metric: dynamic regret of the planner's greedy (ε = 0) decision at every state, evaluated
    exactly by DP on M_τ at every check (the decisions use a separate RNG so evaluation does not
    perturb the run).
    """

    metric = "regret"
    higher_is_better = False

    def run(self, method_cfg, base, seed, drifting, server_url=None):
        c = self.cfg
        env = self.env
        n, T, h, gamma = env.n, c["steps"], c["h"], env.gamma
        A = 3
        tr = self.truth(seed, drifting)
        tau = tr["tau"]
        env_rng, _, lrn_rng = rngs(seed)
        plan_rng = np.random.default_rng([int(seed), 4])
        eval_rng = np.random.default_rng([int(seed), 5])
        s = int(env_rng.integers(n))
        umix = env_rng.random(T)
        umixs = env_rng.integers(0, n, T)
        umove = env_rng.random(T)
        ubias = env_rng.random(T)
        noise = c["sigma_r"] * env.reward_scale * env_rng.standard_normal(T)
        uexp = lrn_rng.random(T)
        uact = lrn_rng.integers(0, A, T)
        eps_g, rho, td_lr = c["eps_greedy"], c["model_forget"], c["leaf_td_lr"]
        leaf_td = c.get("leaf", "td") == "td"
        rollout_greedy = c.get("rollout", "greedy") == "greedy"

        D_fix, B_fix = int(base["depth"]), int(base["budget"])
        C_fix = D_fix * A * max(1, B_fix // A)  # simulated transitions per decision
        D, B = D_fix, B_fix
        sched = _Schedule(method_cfg, server_url, {"tabular": {"n_states": n, "n_actions": A}})
        if sched.sess is not None:
            d_base = float(sched.base_schedule["depth"])
            b_base = float(sched.base_schedule["budget"])
        c_sum, c_n, spent = 0.0, 0, 0.0
        req_c = float(C_fix)

        counts = np.full((n, A, n), 1.0 / n)
        cdf = np.cumsum(counts / counts.sum(axis=2, keepdims=True), axis=2)
        rhat = np.zeros((n, A))
        V = np.zeros(n)
        regret, ret, depths, budgets = [], [], [], []
        diverged = False

        def plan(states, D, B, rng):
            """Greedy lookahead action for each state in `states` (vectorised over sims)."""
            m = max(1, B // A)
            k = len(states)
            s0 = np.repeat(np.asarray(states), A * m)
            a0 = np.tile(np.repeat(np.arange(A), m), k)
            G = rhat[s0, a0].copy()
            cur, act, disc = s0, a0, 1.0
            if rollout_greedy:  # one-step model lookahead on the leaf values picks rollout actions
                Pm = counts / counts.sum(axis=2, keepdims=True)
                greedy_a = np.argmax(rhat + gamma * (Pm @ V), axis=1)
            for d in range(D):
                u = rng.random(len(cur))
                nx = (cdf[cur, act] < u[:, None]).sum(axis=1)
                np.minimum(nx, n - 1, out=nx)
                cur = nx
                disc *= gamma
                if d + 1 < D:
                    act = greedy_a[cur] if rollout_greedy else rng.integers(0, A, len(cur))
                    G += disc * rhat[cur, act]
            if leaf_td:
                G += disc * V[cur]
            est = G.reshape(k, A, m).mean(axis=2)
            return np.argmax(est, axis=1)

        for k, t_check in enumerate(tr["checks"]):
            t0 = t_check - h
            R = env.rewards(tau[t0 + 1 : t_check + 1])  # (h, n, 3)
            bias = env.bias(tau[t0 + 1 : t_check + 1])
            bs, ba, br, bn = (np.zeros(h, int), np.zeros(h, int), np.zeros(h), np.zeros(h, int))
            visits = np.zeros(n, int)
            for i in range(h):
                j = t0 + i
                if uexp[j] < eps_g:
                    a = int(uact[j])
                else:
                    a = int(plan([s], D, B, plan_rng)[0])
                spent += D * A * max(1, B // A)
                r = R[i, s, a] + noise[j]
                if umix[j] < env.eps:
                    s2 = int(umixs[j])
                else:
                    s2 = s if (a == 1 or umove[j] >= env.p_move) else (s + a - 1) % n
                    if ubias[j] < bias[i]:
                        s2 = (s2 + 1) % n
                row = counts[s, a]
                row *= 1.0 - rho
                row[s2] += 1.0
                cdf[s, a] = np.cumsum(row / row.sum())
                rhat[s, a] += rho * (r - rhat[s, a])
                V[s] += td_lr * (r + gamma * V[s2] - V[s])
                bs[i], ba[i], br[i], bn[i] = s, a, r, s2
                visits[s] += 1
                s = s2
            pi = plan(np.arange(n), D, B, eval_rng)
            V_pi = dp.policy_eval(tr["P"][k], tr["r"][k], gamma, pi)
            regret.append(float(np.mean(tr["V"][k] - V_pi)))
            ret.append(float(np.mean(br)))
            depths.append(D)
            budgets.append(B)
            if not np.all(np.isfinite(V)):
                diverged = True
                break
            if sched.sess is not None:
                sent = np.nonzero(visits)[0]
                qsnap = rhat + gamma * (counts / counts.sum(axis=2, keepdims=True)) @ V
                batch = {"t": np.arange(t0 + 1, t_check + 1), "s": bs, "a": ba, "r": br, "s_next": bn}
                sch = sched.step(batch, qsnap[sent], visits[sent], int(t_check))
                D = max(1, int(round(D_fix + float(sch["depth"]) - d_base)))
                req_c = float(sch["budget"]) / b_base * C_fix
                c_sum += req_c
                c_n += 1
                alloc = req_c / (c_sum / c_n) * C_fix
                B = max(A, int(round(alloc / D)))
        hist = sched.close()
        total = float(np.sum(regret) * h) if not diverged else math.nan
        return {
            "metric": total,
            "regret": total,
            "mean_reward": float(np.mean(ret)) if ret else math.nan,
            "curve": regret,
            "curve_x": tr["checks"][: len(regret)].tolist(),
            **_phase_split(regret, tr["checks"], h, c["burn_in"], diverged),
            "depth_applied": depths,
            "budget_applied": budgets,
            "compute_ratio": spent / (C_fix * T),
            "diverged": diverged,
            "history": hist,
            "true_drift": {"tick": tr["checks"].tolist(), "q": tr["drift_q"].tolist(),
                           "tau": tr["drift_tau"].tolist()},
        }


KINDS = {"ring": RingTask, "cliff": CliffTask, "windy": WindyTask, "planning": PlanningTask}
