"""Checks of the deep tasks: seeded drift, physics, the DQN gradient, the harness entry points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evals.deep import CONTROLS, TASKS, run_episode_task, session_config, spec_of, tune_grid
from evals.deep.envs import PHYSICS, drift_path, make_env


def test_drift_path_depends_only_on_the_seed():
    z1, v1 = drift_path(3, 20_000)
    z2, v2 = drift_path(3, 20_000)
    z3, _ = drift_path(4, 20_000)
    assert np.array_equal(z1, z2) and np.array_equal(v1, v2)
    assert not np.array_equal(z1, z3)
    t0 = int(0.25 * 20_000)
    assert np.all(z1[:t0] == 0) and np.any(z1[t0:] != 0)
    assert np.all(np.abs(z1) <= 1.0)
    # the signed speed is the step of z, except at the few steps that reflect at ±1
    match = np.isclose(np.diff(z1[t0 - 1:]), v1[t0:], atol=1e-12)
    assert match.mean() > 0.99
    speeds = np.unique(np.round(np.abs(v1[t0:]), 15))
    assert len(speeds) >= 3  # the speed varies between segments
    z, v = drift_path(3, 20_000, drifting=False)
    assert not z.any() and not v.any()


@pytest.mark.parametrize("task", sorted(TASKS))
def test_the_physics_follow_z(task):
    env, z, _ = make_env(task, 5, 8_000)
    env.reset(seed=5)
    u = env.unwrapped
    for t in range(8_000):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if t in (100, 4_000, 7_999):
            p = PHYSICS[task](float(z[t]))
            if task == "cartpole":
                assert u.length == pytest.approx(p["length"])
                assert u.polemass_length == pytest.approx(u.masspole * u.length)
                assert u.force_mag == 10.0
            elif task == "cartpole_push":
                assert u.force_mag == pytest.approx(p["force_mag"])
                assert u.length == 0.5
            else:
                k = p["torque"]
                assert u.AVAIL_TORQUE == pytest.approx([-k, 0.0, k])
                assert u.LINK_MASS_2 == pytest.approx(p["LINK_MASS_2"])
            if t == 4_000:
                assert z[t] != 0
        if term or trunc:
            env.reset()


def test_the_written_out_gradient_is_autograds():
    torch = pytest.importorskip("torch")
    from evals.deep.dqn import Agent, DQNConfig, Replay

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    buf = Replay(500, 4)
    for _ in range(500):
        buf.add(rng.normal(size=4), rng.integers(2), 3 * rng.normal(), rng.normal(size=4),
                float(rng.random() < 0.1))
    for lam, double in [(0.0, False), (1e-3, True)]:
        a1 = Agent(DQNConfig(lam=lam, double=double), 4, 2, 0)
        a2 = Agent(DQNConfig(lam=lam, double=double), 4, 2, 0)
        for _ in range(30):
            b = buf.sample(rng, 64)
            r1, r2 = a1.train_step(*b), a2.autograd_step(*b)
            assert r1 == pytest.approx(r2, rel=1e-5)
        assert torch.allclose(a1.net.flat, a2.net.flat, atol=1e-6)
        assert torch.allclose(a1.target.flat, a2.target.flat, atol=1e-6)


def test_session_config_forms():
    sc, retry, apply = session_config("cartpole", {"preset": "paper", "apply": ["eta"]},
                                      {"lr": 1e-3, "nu": 5e-3}, 7)
    assert apply == ("eta",) and retry is None and "apply" not in sc
    assert sc["eta0"] == 1e-3 and sc["eta_min"] == pytest.approx(1e-5)
    assert sc["eta_max"] == pytest.approx(0.1)
    assert sc["nu_min"] == pytest.approx(5e-5) and sc["nu_max"] == pytest.approx(0.5)
    assert sc["features"] == {"vector": {"dim": 4, "keying": {"simhash": 8}}}
    assert sc["seed"] == 7 and sc["h"] == 500
    sc, retry, apply = session_config(
        "acrobot", {"session_config": {"preset": "tracking", "w1": 1000, "h": 250, "w2": 500},
                    "retry_session_config": {"preset": "tracking", "eta_min": 1e-3,
                                             "eta_max": 4e-3},
                    "apply": ["eta"]}, {"lr": 1e-3}, 0)
    assert "eta_min" not in sc and sc["w1"] == 1000 and sc["eta0"] == 1e-3
    assert retry["eta_max"] == 4e-3 and apply == ("eta",)
    assert sc["features"]["vector"]["dim"] == 6


def test_tune_grid():
    for task in TASKS:
        grid = tune_grid(task)
        assert len(grid) >= 3 and all("lr" in g for g in grid)


@pytest.mark.parametrize("drifting", [True, False])
def test_a_quick_static_run(drifting):
    pytest.importorskip("torch")
    r = run_episode_task("cartpole", None, {"lr": 1e-3, "nu": 5e-3}, 1, None, True, drifting)
    for k in ("curve", "area", "final", "diverged", "history", "true_drift", "schedule_trace"):
        assert k in r
    assert r["history"] is None and not r["diverged"]
    assert len(r["curve"]) == len(r["true_drift"]) == len(r["episode_end_step"]) > 10
    assert math.isfinite(r["area"]) and r["area"] == pytest.approx(np.mean(r["curve"]))
    assert (max(abs(x) for x in r["true_drift"]) > 0) == drifting
    again = run_episode_task("cartpole", None, {"lr": 1e-3, "nu": 5e-3}, 1, None, True, drifting)
    assert again["curve"] == r["curve"]  # seeded end to end


def test_a_stationary_control_keeps_the_initial_physics_even_when_asked_to_drift():
    pytest.importorskip("torch")
    # a held-out task has no control of its own: it would repeat its environment's at z = 0
    assert sorted(CONTROLS) == sorted(f"{t}_stationary" for t, s in TASKS.items()
                                      if not s.get("held_out"))
    assert spec_of("acrobot_stationary")["control"] and not spec_of("acrobot").get("control")
    r = run_episode_task("cartpole_stationary", None, {"lr": 1e-3, "nu": 5e-3}, 1, None, True,
                         drifting=True)
    assert len(r["true_drift"]) > 10 and max(abs(x) for x in r["true_drift"]) == 0
    same = run_episode_task("cartpole", None, {"lr": 1e-3, "nu": 5e-3}, 1, None, True,
                            drifting=False)
    assert same["curve"] == r["curve"]
    with pytest.raises(KeyError, match="unknown deep task"):
        spec_of("pendulum")


def test_a_quick_run_with_the_service():
    pytest.importorskip("torch")
    server = pytest.importorskip("htsched.server")
    with server.ServerProcess() as srv:
        r = run_episode_task("cartpole", {"preset": "paper"}, {"lr": 1e-3, "nu": 5e-3}, 2,
                             srv.url, True)
    assert r["failures"] == 0
    assert r["history"] is not None and len(r["history"]["tick"]) == 10
    tr = r["schedule_trace"]
    assert len(tr["step"]) >= 10 and len(tr["step"]) == len(set(tr["step"]))
    assert all(0 < m < 1e3 for m in tr["eta_mult"])


def test_config_deep_tasks_restricts_the_suite_and_names_unknown_tasks():
    from evals.harness import deep_tasks

    tasks, note = deep_tasks({"deep": {"tasks": ["acrobot", "acrobot_stationary"]}}, quick=True)
    assert note is None and sorted(tasks) == ["acrobot", "acrobot_stationary"]
    tasks, note = deep_tasks({}, quick=True)
    held_out = {t for t, s in TASKS.items() if s.get("held_out")}
    assert held_out == {"cartpole_push"}
    assert note is None and set(tasks) == (set(TASKS) - held_out) | set(CONTROLS)
    tasks, note = deep_tasks({"deep": {"tasks": ["cartpole_push"]}}, quick=True)
    assert note is None and list(tasks) == ["cartpole_push"]
    tasks, note = deep_tasks({"deep": {"tasks": ["acrobat"]}}, quick=True)
    assert tasks == {} and "acrobat" in note
