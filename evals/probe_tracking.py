"""`python -m evals.probe_tracking [--seeds 1000 …] [--tasks …] [--variants …] --out DIR`: why does
`tracking` recover so little of the ring's gap from the stationary-tuned base? A diagnosis on the
TUNING seeds (1000–1004 by default; nothing here is meant for test seeds).

For every (task, variant, seed) it runs the suite's learner exactly as `evals.run` does and keeps
the per-tick history with the whole tracking signal (z, z̃, ρ̃, gain, detected), the per-check
regret, the true drift and τ, in `DIR/runs.jsonl`; `--summary` then prints:

- mean applied η in the burn-in and in the moving phase, and the η the policy asked for before
  its hysteresis (κ·g̃ clipped to [η0, 4η0] while detected, η0 otherwise);
- the lag: ticks from the start of the moving phase to the first detection and the first η > η0;
- the share of moving-phase ticks at η0 (floor) and at 4η0 (cap), and with the applied η below
  or above the target (what the hysteresis holds back, or holds up);
- regret in the burn-in and in the moving phase, paired against the static learners.

Variants: `static:<eta>` (a constant step), `tracking:<json>` (the preset plus session fields)
with base `--base`, `oracle:<eta>` (the base in the burn-in, then `eta` from the first moving
step: what a detector with no lag and a known right step would give), `speed:<eta>:<lag>` (the
tracking law from the true speed, never below base) and `speed2:<p>` (η0·(u/v0)^p in
[η0/4, 4η0] from the true speed: a law that may also lower η, read perfectly). For the
planning task (base `--plan-base D/B`): `static:D/B`, `pdepth:D` (depth D from the first moving
step) and `pbudget:p` (B0·(u/v0)^p simulations in [B0/4, 4·B0] from the true speed; the task
keeps the total simulation count at the fixed setting's).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import pathlib
import sys
import time

import numpy as np

from . import harness, service, tasks
from .run import start_server

HERE = pathlib.Path(__file__).resolve().parent

DRIFT_FIELDS = ("z", "z_reward", "z_transition", "ratio", "smoothed_z", "smoothed_ratio", "gain",
                "detected", "keys", "noise_multiplier")


def _flatten(entries):
    out = _ORIG_FLATTEN(entries)
    for name in DRIFT_FIELDS:
        out["sig_" + name] = []
    for e in entries:
        drift = ((e.get("proxies") or {}).get("drift")) or {}
        for name in DRIFT_FIELDS:
            v = drift.get(name)
            out["sig_" + name].append(math.nan if v is None else float(v))
    return out


_ORIG_FLATTEN = service.flatten_history


class _Oracle:
    """A learner-side schedule: the base until the burn-in ends, then a fixed step."""

    def __init__(self, eta0, eta1, burn_in):
        self.eta0, self.eta1, self.burn_in = eta0, eta1, burn_in
        self.sess = object()
        self.local = {"tick": [], "eta": []}

    def step(self, batch, q, weights, tick):
        if callable(self.eta1):
            eta = self.eta1(tick)
        else:
            eta = self.eta0 if tick < self.burn_in else self.eta1
        self.local["tick"].append(tick)
        self.local["eta"].append(eta)
        return {"eta": eta}

    def close(self):
        return self.local


class _PlanOracle:
    """A planner-side schedule: base (D0, B0) until the burn-in ends, then `rule(tick)`."""

    def __init__(self, d0, b0, rule, burn_in):
        self.base_schedule = {"depth": d0, "budget": b0}
        self.rule, self.burn_in = rule, burn_in
        self.sess = object()
        self.local = {"tick": [], "depth": [], "budget": []}

    def step(self, batch, q, weights, tick):
        d, b = self.rule(tick) if tick > self.burn_in else (self.base_schedule["depth"],
                                                            self.base_schedule["budget"])
        self.local["tick"].append(tick)
        self.local["depth"].append(d)
        self.local["budget"].append(b)
        return {"depth": d, "budget": b}

    def close(self):
        return self.local


def _run_with(schedule, task, base, seed, url):
    """One drifting run of `task` with `schedule` in place of the service session."""
    orig = tasks._Schedule
    tasks._Schedule = lambda *a, **k: schedule
    try:
        return task.run({"method": "oracle"}, base, seed, True, url)
    finally:
        tasks._Schedule = orig


_W: dict = {}


def _init(cfg, url, plan_base):
    harness.worker_init(cfg, False, {"ring", "cliff", "planning"}, url)
    service.flatten_history = _flatten
    _W["cfg"], _W["url"], _W["plan_base"] = cfg, url, plan_base
    _W["tasks"] = harness.tabular_tasks(cfg, False, {"ring", "cliff", "planning"})


def _run(job):
    task_name, variant, base_eta, seed = job
    cfg, url = _W["cfg"], _W["url"]
    task = _W["tasks"][task_name]
    kind, _, arg = variant.partition(":")
    t0 = time.time()
    d_plan, _, b_plan = _W["plan_base"].partition("/")
    base_plan = {"depth": int(d_plan), "budget": int(b_plan)}
    if kind == "static" and task_name.startswith("planning"):
        d, _, b = arg.partition("/")
        base = {"depth": int(d), "budget": int(b)}
        out = task.run(None, base, seed, True, url)
    elif kind == "static":
        base = {"eta": float(arg)}
        out = task.run(None, base, seed, True, url)
    elif kind == "speed":
        # η = eta_ref·(u/v0)^{2/3} clipped to [η0, 4η0] from the true speed u of `lag` ticks ago
        # (0 in the burn-in): the tracking law with a perfect speed reading, delayed or not.
        eta_ref, _, lag = arg.partition(":")
        eta_ref, lag = float(eta_ref), int(lag or 0)
        base = {"eta": base_eta}
        tau = task.tau(seed, True)
        h, v0 = task.cfg["h"], task.cfg["v0"]

        def speed_eta(tick):
            t = tick - lag * h
            if t <= task.cfg["burn_in"]:
                return base_eta
            u = (tau[t] - tau[t - h]) / h
            return float(np.clip(eta_ref * (u / v0) ** (2.0 / 3.0), base_eta, 4 * base_eta))

        out = _run_with(_Oracle(base_eta, speed_eta, task.cfg["burn_in"]), task, base, seed, url)
    elif kind == "speed2":
        # Two-sided: η = η0·(u/v0)^p clipped to [η0/4, 4η0] from the true speed u now (η0 in the
        # burn-in). The moving phase's speeds are log-uniform around v0, so η0 is the step at the
        # typical speed and slower segments get a smaller one: the ceiling of a law that may
        # also lower η, with a perfect, instant speed reading.
        power = float(arg)
        base = {"eta": base_eta}
        tau = task.tau(seed, True)
        h, v0 = task.cfg["h"], task.cfg["v0"]

        def speed2_eta(tick):
            if tick <= task.cfg["burn_in"]:
                return base_eta
            u = (tau[tick] - tau[tick - h]) / h
            return float(np.clip(base_eta * (u / v0) ** power, base_eta / 4, 4 * base_eta))

        out = _run_with(_Oracle(base_eta, speed2_eta, task.cfg["burn_in"]), task, base, seed, url)
    elif kind in ("pdepth", "pbudget"):
        # Planning: `pdepth:D` searches D deep from the first moving step; `pbudget:p` asks for
        # B0·(u/v0)^p simulations (in [B0/4, 4·B0]) from the true speed u. The task rescales B
        # so that the run's simulated transitions stay near the fixed setting's either way.
        base = {"depth": int(base_plan["depth"]), "budget": int(base_plan["budget"])}
        d0, b0 = float(base["depth"]), float(base["budget"])
        tau = task.tau(seed, True)
        h, v0 = task.cfg["h"], task.cfg["v0"]

        def rule(tick):
            if kind == "pdepth":
                return float(arg), b0
            u = (tau[tick] - tau[tick - h]) / h
            return d0, float(np.clip(b0 * (u / v0) ** float(arg), b0 / 4, 4 * b0))

        out = _run_with(_PlanOracle(d0, b0, rule, task.cfg["burn_in"]), task, base, seed, url)
    elif kind == "oracle":
        base = {"eta": base_eta}
        out = _run_with(_Oracle(base_eta, float(arg), task.cfg["burn_in"]), task, base, seed, url)
    else:
        base = dict(base_plan) if task_name.startswith("planning") else {"eta": base_eta}
        name = "probe_" + variant
        session = {"preset": "tracking"}
        session.update(json.loads(arg or "{}"))
        cfg["methods"][name] = {"session": session, "retry_bounds_factor": 4}
        out = task.run(service.method_config(cfg, task.cfg, name, base), base, seed, True, url)
    keep = {k: out.get(k) for k in ("metric", "diverged", "curve", "curve_x", "eta_applied",
                                    "history", "true_drift")}
    keep["job"] = list(job)
    keep["seconds"] = time.time() - t0
    keep["burn_in"] = task.cfg["burn_in"]
    keep["h"] = task.cfg["h"]
    # τ per check (the drift path is seeded, so it is the same for every variant).
    tau = task.tau(seed, True)
    keep["tau"] = [float(tau[int(x)]) for x in (out.get("curve_x") or [])]
    return keep


def summarise(rows, base_eta, out_lines):
    by = {}
    for r in rows:
        t, v, b, s = r["job"]
        by[(t, v, b, s)] = r
    taskset = sorted({k[0] for k in by})
    variants = list(dict.fromkeys(k[1] for k in by))
    eta_max = 4 * base_eta
    kappa = 3.0
    for t in taskset:
        out_lines.append(f"\n### {t} (base η0 = {base_eta})\n")
        out_lines.append("| variant | regret total | burn-in | moving | Δ vs static η0 (moving) | mean η burn-in | mean η moving | target η moving | first detect (ticks after start) | first η>η0 | at floor | at cap | η below / above target |")
        out_lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        seeds = sorted({k[3] for k in by if k[0] == t})
        ref_key = f"static:{base_eta:g}"
        for v in variants:
            cols = {c: [] for c in ("tot", "bi", "mv", "dmv", "eb", "em", "tm", "lag_d", "lag_e", "floor", "cap", "below", "above")}
            for s in seeds:
                r = by.get((t, v, base_eta if not v.startswith("static") else by_b(by, t, v, s), s))
                if r is None or r.get("curve") is None:
                    continue
                h, bi = r["h"], r["burn_in"]
                x = np.asarray(r["curve_x"])
                c = np.asarray(r["curve"]) * h
                burn = x <= bi
                cols["tot"].append(c.sum())
                cols["bi"].append(c[burn].sum())
                cols["mv"].append(c[~burn].sum())
                ref = by.get((t, ref_key, by_b(by, t, ref_key, s), s))
                if ref is not None:
                    rc = np.asarray(ref["curve"]) * h
                    cols["dmv"].append(c[~burn].sum() - rc[~burn].sum())
                hist = r.get("history") or {}
                if "tick" in hist:
                    ht = np.asarray(hist["tick"], float)
                    eta = np.asarray(hist["eta"], float)
                elif r.get("eta_applied"):
                    ht, eta = x.astype(float), np.asarray(r["eta_applied"], float)
                else:
                    continue
                hb = ht <= bi
                cols["eb"].append(np.nanmean(eta[hb]))
                cols["em"].append(np.nanmean(eta[~hb]))
                if "sig_gain" in hist:
                    det = np.asarray(hist["sig_detected"], float) > 0.5
                    g = np.asarray(hist["sig_gain"], float)
                    target = np.where(det, np.clip(np.minimum(1.0, kappa * g), base_eta, eta_max), base_eta)
                    cols["tm"].append(np.nanmean(target[~hb]))
                    mv_idx = np.nonzero(~hb)[0]
                    d_idx = mv_idx[det[mv_idx]]
                    e_idx = mv_idx[eta[mv_idx] > base_eta * 1.0001]
                    cols["lag_d"].append(float(d_idx[0] - mv_idx[0]) if len(d_idx) else math.nan)
                    cols["lag_e"].append(float(e_idx[0] - mv_idx[0]) if len(e_idx) else math.nan)
                    cols["floor"].append(np.mean(eta[~hb] <= base_eta * 1.0001))
                    cols["cap"].append(np.mean(eta[~hb] >= eta_max * 0.9999))
                    cols["below"].append(np.mean(target[~hb] > eta[~hb] * 1.001))
                    cols["above"].append(np.mean(target[~hb] < eta[~hb] * 0.999))
            def f(k, fmt="{:.0f}"):
                v_ = [a for a in cols[k] if a is not None and math.isfinite(a)]
                if not v_:
                    return "—"
                m = np.mean(v_)
                se = np.std(v_, ddof=1) / math.sqrt(len(v_)) if len(v_) > 1 else math.nan
                return (fmt.format(m) + " ± " + fmt.format(se)) if math.isfinite(se) else fmt.format(m)
            nan_lags = sum(1 for a in cols["lag_e"] if not math.isfinite(a))
            out_lines.append(
                f"| {v} | {f('tot')} | {f('bi')} | {f('mv')} | {f('dmv')} | {f('eb', '{:.3f}')} | {f('em', '{:.3f}')} |"
                f" {f('tm', '{:.3f}')} | {f('lag_d', '{:.1f}')} | {f('lag_e', '{:.1f}')}{' (never on ' + str(nan_lags) + ')' if nan_lags else ''} |"
                f" {f('floor', '{:.2f}')} | {f('cap', '{:.2f}')} | {f('below', '{:.2f}')} / {f('above', '{:.2f}')} |")


def signal_lag(rows, base_eta, out_lines, kappa=3.0):
    """For `tracking` runs: the detected share, κ·g̃ while detected, and the correlation of the
    signal at tick t + L with the true drift ‖Q*_t − Q*_(t−h)‖∞ at tick t over moving ticks."""
    lags = list(range(0, 11, 2))
    for r0 in rows:
        r0.setdefault("_k", (r0["job"][0], r0["job"][1]))
    for key in dict.fromkeys(r["_k"] for r in rows):
        runs = [r for r in rows if r["_k"] == key and (r.get("history") or {}).get("sig_z")]
        if not runs:
            continue
        acc = {n: {L: [] for L in lags} for n in ("z", "smoothed_z", "smoothed_ratio")}
        det_share, kg, low = [], [], []
        for r in runs:
            h = r["history"]
            tick = np.asarray(h["tick"], float)
            idx = np.nonzero(tick > r["burn_in"])[0]
            dq = np.asarray(r["true_drift"]["q"], float)
            det = np.asarray(h["sig_detected"], float) > 0.5
            g = np.asarray(h["sig_gain"], float)
            det_share.append(det[idx].mean())
            if det[idx].any():
                kg.append(np.mean(np.minimum(1.0, kappa * g[idx][det[idx]])))
                low.append(np.mean(kappa * g[idx][det[idx]] < base_eta * 1.2))
            for n in acc:
                x = np.asarray(h["sig_" + n], float)
                for L in lags:
                    a, b = idx[L:], idx[: len(idx) - L]
                    acc[n][L].append(np.corrcoef(x[a], dq[b])[0, 1])
        out_lines.append(f"\n{key[0]} {key[1]}: moving ticks detected {np.mean(det_share):.2f}; κ·g̃ while detected"
                         f" {np.mean(kg):.3f}, below 1.2·η0 on {np.mean(low):.2f} of them\n")
        out_lines.append("| corr(signal at t+L, true drift at t) | " + " | ".join(f"L={L}" for L in lags) + " |")
        out_lines.append("|---" * (len(lags) + 1) + "|")
        for n, row in acc.items():
            out_lines.append(f"| {n} | " + " | ".join(f"{np.nanmean(row[L]):.2f}" for L in lags) + " |")


def null_and_bellman(rows, out_lines):
    """The raw z on the stationary burn-in (after the first 8 ticks, when both windows are full),
    and how much larger the drift and the noise of Q-learning's target are than the rewards':
    rms over keys of ‖ΔQ*‖ against ‖Δr‖ for a small step of τ, and (σ_r² + γ²·Var_{s'}V*(s'))/σ_r²,
    exactly on the ring's MDPs at 10 values of τ."""
    from . import dp
    from .envs import Ring

    for key in dict.fromkeys((r["job"][0], r["job"][1]) for r in rows):
        zs = []
        for r in rows:
            h = r.get("history") or {}
            if (r["job"][0], r["job"][1]) != key or "sig_z" not in h:
                continue
            tick = np.asarray(h["tick"], float)
            m = (tick > 8 * r["h"]) & (tick <= r["burn_in"])
            zs.extend(np.asarray(h["sig_z"], float)[m].tolist())
        if zs:
            zs = np.asarray(zs)
            out_lines.append(f"\nburn-in raw z, {key[0]} {key[1]}: mean {np.nanmean(zs):.2f}, sd {np.nanstd(zs):.2f},"
                             f" share > 3 {np.nanmean(zs > 3):.3f} ({len(zs)} ticks)")
    cfg = json.loads((HERE / "config.json").read_text())["task_defaults"]["ring"]
    for regime in sorted({r["job"][0].removeprefix("ring_") for r in rows if r["job"][0].startswith("ring_")}):
        env = Ring(regime=regime, n=cfg["n"], eps=cfg["eps_mix"], p_move=cfg["p_move"], kappa=cfg["kappa"],
                   gamma=cfg["gamma"])
        amp, noise = [], []
        sig2 = (cfg["sigma_r"] * env.reward_scale) ** 2
        for tau in np.linspace(0.05, 0.95, 10):
            P0, r0 = env.mdp(tau)
            P1, r1 = env.mdp(tau + 1e-3)
            Q0, V0, _ = dp.q_star(P0, r0, env.gamma, None)
            Q1, _, _ = dp.q_star(P1, r1, env.gamma, None)
            amp.append(math.sqrt(np.mean((Q1 - Q0) ** 2) / np.mean((r1 - r0) ** 2)))
            ev = np.einsum("san,n->sa", P0, V0)
            var_v = np.einsum("san,n->sa", P0, V0 ** 2) - ev ** 2
            noise.append(float(np.mean(sig2 + env.gamma ** 2 * var_v) / sig2))
        amp, noise = np.asarray(amp), np.asarray(noise)
        out_lines.append(f"\nring {regime}: rms ΔQ*/Δr {amp.mean():.2f}, TD-target noise / reward noise {noise.mean():.2f},"
                         f" gain factor (A²/B)^(1/3) {np.mean((amp ** 2 / noise) ** (1 / 3)):.2f}")


def plot_eta(rows, base_eta, path, seed, kappa=3.0):
    """η of the default `tracking` run and its target before the hysteresis, beside z̃ and the
    true drift, for one seed per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [r for r in rows if r["job"][1] == "tracking:" and r["job"][3] == seed]
    if not runs:
        return
    runs.sort(key=lambda r: r["job"][0], reverse=True)
    fig, axs = plt.subplots(2, len(runs), figsize=(6.5 * len(runs), 7), sharex=True, squeeze=False)
    for j, r in enumerate(runs):
        h = r["history"]
        tick = np.asarray(h["tick"], float)
        det = np.asarray(h["sig_detected"], float) > 0.5
        target = np.where(det, np.clip(kappa * np.asarray(h["sig_gain"], float), base_eta, 4 * base_eta), base_eta)
        ax = axs[0, j]
        ax.plot(tick, h["eta"], label=f"applied η (tracking @{base_eta:g})")
        ax.plot(tick, target, ":", label="target before hysteresis")
        ax.axhline(0.2, color="k", lw=0.6, ls="--", label="hindsight static 0.2")
        ax.axvline(r["burn_in"], color="r", lw=0.6)
        ax.set_title(f"{r['job'][0]}, tuning seed {seed}")
        ax.set_ylabel("η")
        ax.legend(fontsize=7)
        ax = axs[1, j]
        dq = np.asarray(r["true_drift"]["q"], float)
        ax.plot(tick, dq / np.nanmax(dq), label="true drift ‖ΔQ*‖∞ (scaled)")
        ax.plot(tick, np.asarray(h["sig_smoothed_z"], float) / 10, label="z̃/10")
        ax.axhline(0.3, color="grey", lw=0.5, label="z̃ = 3")
        ax.axvline(r["burn_in"], color="r", lw=0.6)
        ax.set_xlabel("step")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


def slim(rows):
    """Per run: the regret split at the burn-in and the mean η, for results JSON."""
    out = []
    for r in rows:
        x = np.asarray(r["curve_x"])
        c = np.asarray(r["curve"]) * r["h"]
        burn = x <= r["burn_in"]
        eta = (r.get("history") or {}).get("eta") or r.get("eta_applied") or []
        out.append({"job": r["job"], "regret": float(c.sum()), "burn_in": float(c[burn].sum()),
                    "moving": float(c[~burn].sum()), "eta_mean": float(np.mean(eta)) if eta else None})
    return out


def paired(rows, out_lines, ref_of):
    """Every variant against the static learner at the base (`ref_of(task)`), paired by seed:
    mean ± se of the relative improvement (+ = better: less regret on the ring and in planning,
    more area on the cliff), with the count of seeds better, over the whole run and over the
    moving phase (regret tasks only)."""
    by = {}
    for r in rows:
        t, v, _, s = r["job"]
        x = np.asarray(r["curve_x"], float)
        c = np.asarray(r["curve"], float)
        moving = float((c[x > r["burn_in"]] * r["h"]).sum()) if not t.startswith("cliff") else math.nan
        by.setdefault((t, v), {})[s] = (r["metric"], moving)
    out_lines.append("\n### paired against the static learner at the base\n")
    out_lines.append("| task | variant | improvement, whole run | better | moving phase only |")
    out_lines.append("|---|---|---|---|---|")

    def mse(a):
        a = np.asarray(a, float)
        if len(a) < 2 or not np.all(np.isfinite(a)):
            return "—"
        return f"{100 * a.mean():+.1f} % ± {100 * a.std(ddof=1) / math.sqrt(len(a)):.1f}"

    for (t, v), d in sorted(by.items()):
        ref = by.get((t, ref_of(t)))
        if ref is None:
            continue
        seeds = sorted(set(d) & set(ref))
        sign = 1.0 if t.startswith("cliff") else -1.0  # regret on the ring and planning
        total = [sign * (d[s][0] - ref[s][0]) / abs(ref[s][0]) for s in seeds]
        moving = [sign * (d[s][1] - ref[s][1]) / abs(ref[s][1]) for s in seeds]
        better = sum(1 for a in total if a > 0)
        out_lines.append(f"| {t} | {v} | {mse(total)} | {better}/{len(seeds)} | {mse(moving)} |")


def _fits(task, variant):
    """Whether a variant applies to a task: D/B schedules to planning, η schedules to the rest."""
    kind, _, arg = variant.partition(":")
    planning_variant = kind in ("pdepth", "pbudget") or (kind == "static" and "/" in arg)
    return kind == "tracking" or planning_variant == task.startswith("planning")


def by_b(by, t, v, s):
    for k in by:
        if k[0] == t and k[1] == v and k[3] == s:
            return k[2]
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m evals.probe_tracking", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002, 1003, 1004])
    ap.add_argument("--tasks", nargs="+", default=["ring_length", "ring_curvature"])
    ap.add_argument("--variants", nargs="+", default=["static:0.15", "static:0.2", "static:0.3", "tracking:"])
    ap.add_argument("--base", type=float, default=0.15)
    ap.add_argument("--plan-base", default="1/192", help="the planning task's base D/B")
    ap.add_argument("--out", required=True)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--summary", action="store_true", help="only summarise DIR/runs.jsonl")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sink = out / "runs.jsonl"
    if not args.summary:
        cfg = json.loads((HERE / "config.json").read_text())
        done = set()
        if sink.exists():
            for line in sink.read_text().splitlines():
                done.add(tuple(json.loads(line)["job"]))
        jobs = []
        for t in args.tasks:
            for v in args.variants:
                if not _fits(t, v):
                    continue
                b = v.partition(":")[2] if v.startswith("static") else args.base
                if v.startswith("static") and not t.startswith("planning"):
                    b = float(b)
                for s in args.seeds:
                    j = (t, v, b, s)
                    if tuple(j) not in done and list(j) not in [list(d) for d in done]:
                        jobs.append(j)
        srv = start_server(print)
        t0 = time.time()
        try:
            with mp.get_context("spawn").Pool(args.workers, initializer=_init, initargs=(cfg, srv.url, args.plan_base)) as pool, \
                    sink.open("a") as fh:
                for i, r in enumerate(pool.imap_unordered(_run, jobs)):
                    fh.write(json.dumps(r, default=float) + "\n")
                    fh.flush()
                    print(f"[{time.time() - t0:6.0f}s] {i + 1}/{len(jobs)} {r['job']} metric {r['metric']:.0f} ({r['seconds']:.0f}s)", flush=True)
        finally:
            srv.stop()
    rows = [json.loads(line) for line in sink.read_text().splitlines()]
    lines = [f"probe of `tracking` on seeds {sorted({r['job'][3] for r in rows})}; regret × h summed, mean ± se over seeds;"
             " η columns over ticks; lags in ticks (h = 500 steps) after the first moving tick"]
    paired(rows, lines, lambda t: f"static:{args.plan_base}" if t.startswith("planning")
           else f"static:{args.base:g}")
    # The per-tick tables read regret per check and η per tick: the ring's tasks only.
    ring = [r for r in rows if r["job"][0].startswith("ring")]
    if ring:
        summarise(ring, args.base, lines)
        signal_lag(ring, args.base, lines)
        null_and_bellman(ring, lines)
    text = "\n".join(lines)
    (out / "summary.md").write_text(text)
    (out / "results.json").write_text(json.dumps({"seeds": sorted({r["job"][3] for r in rows}),
                                                  "runs": slim(rows)}, indent=0))
    if ring:
        plot_eta(ring, args.base, out / "eta.png", min(r["job"][3] for r in ring))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
