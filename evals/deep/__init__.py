"""Deep RL part of the evaluation suite: DQN on classic-control tasks whose physics drift.

The harness (``evals/run.py``) uses exactly four names:

* ``TASKS``: task name → description (environment, drift, run length, DQN hyperparameters, the
  service features);
* ``CONTROLS``: the stationary control of each task (``<task>_stationary``: the same learner and
  environment with the initial physics throughout, ``control = True``);
* ``tune_grid(task)``: the base configs a static learner is tuned over;
* ``run_episode_task(task, method_cfg, base, seed, server_url, quick, drifting=True)``: one run.

See ``evals/deep/README.md`` for the tasks, the protocol and measured timings.
"""

from __future__ import annotations

import copy
import math
import uuid
from typing import Any

import numpy as np

from .envs import PATH_LENGTH, STATIONARY_FRAC

__all__ = ["TASKS", "CONTROLS", "spec_of", "tune_grid", "run_episode_task", "session_config"]

_COMMON_DQN = {
    "hidden": 64, "batch": 64, "gamma": 0.99, "buffer": 20_000, "learning_starts": 1_000,
    "train_every": 2, "eps_start": 1.0, "eps_end": 0.05, "eps_frac": 0.2, "grad_clip": 10.0,
    "double": True, "lam": 1e-4,
}

TASKS: dict[str, dict] = {
    "cartpole": {
        "env": "CartPole-v1",
        "obs_dim": 4,
        "n_actions": 2,
        "drift": ("pole half-length 0.5·3^z m (0.17 … 1.5; a policy trained at 0.5 and frozen "
                  "falls from ≈ 500 to 40 at 1.5); z ∈ [-1, 1]"),
        "drift_parameter": "z",
        "steps": 40_000,
        "quick_steps": 5_000,
        "stationary_frac": STATIONARY_FRAC,
        "drift_path_length": PATH_LENGTH["cartpole"],
        "max_episode_steps": 500,
        "keying": {"simhash": 8},
        "obs_scale": [2.4, 3.0, 0.21, 3.0],
        "default_base": {"lr": 1e-3, "nu": 5e-3},
        "dqn": dict(_COMMON_DQN),
        "group": "deep",
    },
    "acrobot": {
        "env": "Acrobot-v1",
        "obs_dim": 6,
        "n_actions": 3,
        "drift": ("motor torque 2^(-0.75z) N·m (1.68 … 0.59) and outer-link mass 2^(0.5z) kg "
                  "(0.71 … 1.41): the swing-up gets harder for z > 0; z ∈ [-1, 1]"),
        "drift_parameter": "z",
        "steps": 40_000,
        "quick_steps": 5_000,
        "stationary_frac": STATIONARY_FRAC,
        "drift_path_length": PATH_LENGTH["acrobot"],
        "max_episode_steps": 500,
        "keying": {"simhash": 10},
        "obs_scale": [1.0, 1.0, 1.0, 1.0, 4 * math.pi, 9 * math.pi],
        "default_base": {"lr": 1e-3, "nu": 5e-3},
        "dqn": dict(_COMMON_DQN),
        "group": "deep",
    },
}

# A held-out task (evals/config-heldout.json): CartPole's learner and features, another drift.
TASKS["cartpole_push"] = dict(
    TASKS["cartpole"],
    drift=("push force 10·3^z N (3.3 … 30; a policy trained at 10 N and frozen keeps ≈ 500 "
           "under ×0.3 … ×3); z ∈ [-1, 1]"),
    drift_path_length=PATH_LENGTH["cartpole_push"],
    dqn=dict(_COMMON_DQN),
    held_out=True,
)

# The stationary controls: the same environment and learner with the initial physics throughout,
# so a schedule's false alarms (the learner's own policy change read as drift) are measured.
CONTROLS: dict[str, dict] = {
    f"{name}_stationary": dict(spec, control=True, env_task=name,
                               drift=f"none: the initial physics of {name} throughout")
    for name, spec in TASKS.items() if not spec.get("held_out")
}


def spec_of(task: str) -> dict:
    """The description of a deep task or of a stationary control."""
    spec = TASKS.get(task) or CONTROLS.get(task)
    if spec is None:
        raise KeyError(f"unknown deep task {task!r}; known: {sorted(TASKS) + sorted(CONTROLS)}")
    return spec


# Session defaults for a 40k-step run (the harness' common block, when it sends one, wins).
_SESSION_DEFAULTS = {"w1": 2000, "w2": 6000, "h": 500, "gamma": 0.99}
_UPDATE_EVERY = 250  # transitions per POST (two per tick at h = 500)


def tune_grid(task: str) -> list[dict]:
    """Base configs for the static learner: Adam's lr at the Polyak rate ν = 5e-3.

    Three points keep the harness' tuning affordable (a full run is ~30–40 s of one core);
    ``tune_grid_wide`` adds ν = 2e-2.
    """
    spec_of(task)
    return [{"lr": lr, "nu": 5e-3} for lr in (3e-4, 1e-3, 3e-3)]


def tune_grid_wide(task: str) -> list[dict]:
    """lr × ν ∈ {5e-3, 2e-2}: six points."""
    return [dict(b, nu=nu) for b in tune_grid(task) for nu in (5e-3, 2e-2)]


def _base_values(task: str, base: dict) -> tuple[float, float, float]:
    d = spec_of(task)["default_base"]
    lr = float(base.get("lr", base.get("eta", d["lr"])))
    nu = float(base.get("nu", d["nu"]))
    lam = float(base.get("lambda", base.get("lam", spec_of(task)["dqn"]["lam"])))
    return lr, nu, lam


def session_config(task: str, method_cfg: dict, base: dict, seed: int,
                   hold_steps: int | None = None) -> tuple[dict, dict | None, tuple]:
    """(session config, retry config or None, applied params) for ``method_cfg``.

    ``method_cfg`` is either a session config (``{"preset": "paper", "w1": …}``; an optional
    ``"apply"`` list is taken out of it) or the harness' form ``{"session_config": …,
    "retry_session_config": …, "apply": […]}``. The base goes in as eta0/nu0/lambda0; unless the
    config names them, eta_min/eta_max = eta0/100, 100·eta0 and nu_min/nu_max = nu0/100,
    min(1, 100·nu0), so the server never clips the base (the ``tracking`` preset derives its own
    bounds from the base and gets none); ``hold_steps`` (the run's ε-decay steps) is sent to
    ``tracking`` sessions, which stay at base while the learner's own exploration moves its
    data. Features are the raw observation (scaled by fixed
    constants), keyed by the task's quantiser; never a learned representation (SPEC §1.2).
    """
    spec = spec_of(task)
    lr, nu, lam = _base_values(task, base)
    if "session_config" in method_cfg:
        sc = copy.deepcopy(method_cfg["session_config"])
        retry = copy.deepcopy(method_cfg.get("retry_session_config"))
        apply = tuple(method_cfg.get("apply") or ("eta", "nu", "lambda"))
    else:
        sc = copy.deepcopy(method_cfg)
        retry = None
        apply = tuple(sc.pop("apply", None) or ("eta", "nu", "lambda"))

    def fill(c: dict, bounds: bool) -> dict:
        c = dict(c)
        for k, v in _SESSION_DEFAULTS.items():
            c.setdefault(k, v)
        c["eta0"] = lr
        c["nu0"] = nu
        c["lambda0"] = lam
        if bounds and c.get("preset") != "tracking":
            c.setdefault("eta_min", lr / 100)
            c.setdefault("eta_max", lr * 100)
            c.setdefault("nu_min", nu / 100)
            c.setdefault("nu_max", min(1.0, nu * 100))
        c.setdefault("lambda_max", max(lam * 100, c.get("lambda_max", 0.0) or 0.0))
        c.setdefault("seed", int(seed))
        if hold_steps and c.get("preset") == "tracking":
            # the learner's own exploration phase (ε decay), declared as the trainer knows it
            c.setdefault("hold_steps", int(hold_steps))
        c.setdefault("features", {"vector": {"dim": spec["obs_dim"], "keying": dict(spec["keying"])}})
        return c

    sc = fill(sc, bounds=True)
    if retry is not None:
        retry = fill(retry, bounds=False)
    return sc, retry, apply


def _create_session(server_url: str, sc: dict, retry: dict | None):
    from htsched import Client, HtschedError

    client = Client(server_url, timeout=30.0)
    sid = f"deep-{uuid.uuid4().hex[:12]}"
    try:
        return client.create_session(id=sid, config=sc)
    except HtschedError as e:
        field = str(getattr(e, "field", "") or "")
        if getattr(e, "status", None) == 400 and retry is not None and ("eta" in field or "nu" in field):
            return client.create_session(id=sid, config=retry)
        raise


def _tolist(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        if v.dtype.kind == "f":
            return [None if not math.isfinite(x) else float(x) for x in v.tolist()]
        return v.tolist()
    return v


def run_episode_task(task: str, method_cfg: dict | None, base: dict, seed: int,
                     server_url: str | None, quick: bool, drifting: bool = True) -> dict:
    """One DQN run of ``task``; ``method_cfg`` None = the static learner (no service).

    Returns ``{"curve", "area", "final", "diverged", "history", "true_drift",
    "schedule_trace", …}``: ``curve`` the episode returns in order, ``area`` their mean,
    ``final`` the mean of the last 10 % of episodes, ``true_drift`` the drift coordinate z at the
    end of each episode (``episode_end_step`` gives that step; ``drift_trace`` z and its speed
    every 100 steps), ``history`` the session's per-tick history (None when static).
    """
    from .dqn import DQNConfig, train

    spec = spec_of(task)
    lr, nu, lam = _base_values(task, base)
    dqn_kw = dict(spec["dqn"])
    dqn_kw.update({k: v for k, v in base.items() if k in DQNConfig.__dataclass_fields__
                   and k not in ("lr", "nu", "lam")})
    dqn_kw.update(lr=lr, nu=nu, lam=lam, max_episode_steps=spec["max_episode_steps"],
                  n_steps=spec["quick_steps"] if quick else spec["steps"])
    cfg = DQNConfig(**dqn_kw)

    sess = None
    factory = None
    sc = None
    if method_cfg is not None:
        if not server_url:
            raise ValueError("a method_cfg needs a server_url")
        sc, retry, apply = session_config(task, method_cfg, base, seed,
                                          hold_steps=int(cfg.eps_frac * cfg.n_steps))
        sess = _create_session(server_url, sc, retry)

        def factory(agent):
            from htsched.torch import HTScheduler

            return HTScheduler(agent.opt, sess, mode="multiplier", polyak=agent,
                               regularizer=agent, update_every=_UPDATE_EVERY,
                               nu0=nu, lambda0=lam, apply=apply)

    try:
        out = train(spec.get("env_task", task), cfg, seed=seed,
                    drifting=drifting and not spec.get("control", False), scheduler_factory=factory)
        history = None
        if sess is not None:
            try:
                h = sess.history_arrays()
                history = {k: _tolist(v) for k, v in h.items()}
            except Exception as e:  # noqa: BLE001 - the run's result stands without it
                history = {"error": [str(e)]}
    finally:
        if sess is not None:
            try:
                sess.delete()
            except Exception:  # noqa: BLE001
                pass

    curve = [float(x) for x in out["curve"]]
    c = np.asarray(curve) if curve else np.zeros(1)
    k = max(1, int(round(0.1 * len(c))))
    sched = out["scheduler"]
    if sched is not None:
        tr = sched.trace
        trace = {"step": list(tr["step"]), "eta_mult": list(tr["eta_mult"]),
                 "nu_mult": list(tr["nu_mult"]), "lambda_mult": list(tr["lambda_mult"])}
    else:
        trace = {"step": [0], "eta_mult": [1.0], "nu_mult": [1.0], "lambda_mult": [1.0]}
    z, v = out["z"], out["speed"]
    every = 100
    idx = np.arange(every - 1, len(z), every)
    return {
        "curve": curve,
        "area": float(c.mean()),
        "final": float(c[-k:].mean()),
        "diverged": bool(out["diverged"]),
        "diverged_at": out["diverged_at"],
        "history": history,
        "true_drift": [float(x) for x in out["episode_z"]],
        "episode_end_step": [int(x) for x in out["episode_end_step"]],
        "drift_trace": {"step": (idx + 1).tolist(), "z": z[idx].tolist(), "speed": v[idx].tolist()},
        "schedule_trace": trace,
        "n_steps": cfg.n_steps,
        "wall_s": out["wall_s"],
        "cpu_s": out["cpu_s"],
        "failures": 0 if sched is None else sched.failures,
        "snapshot_mode": None if sched is None else (
            "inline" if sched.combined_snapshots else "separate"),
        "session_config": sc,
        "base": {"lr": lr, "nu": nu, "lambda": lam},
    }
