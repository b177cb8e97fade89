"""Fast checks of the exact DP and of the drift process (no server needed)."""

import numpy as np
import pytest

from evals import dp
from evals.envs import Cliff, Ring, Windy, drift_path, rngs
from evals.harness import pearson


@pytest.mark.parametrize("regime", ["length", "curvature", "kink", "transition", "stationary"])
@pytest.mark.parametrize("tau", [0.0, 0.137, 0.5, 1.73])
def test_q_star_satisfies_the_bellman_optimality_equation(regime, tau):
    ring = Ring(regime=regime)
    P, r = ring.mdp(tau)
    assert P.shape == (20, 3, 20) and r.shape == (20, 3)
    np.testing.assert_allclose(P.sum(axis=2), 1.0, atol=1e-14)
    assert (P >= ring.eps / ring.n * (1 - 1e-12)).all()
    Q, V, pi = dp.q_star(P, r, ring.gamma)
    assert dp.bellman_residual(P, r, ring.gamma, Q) < 1e-10
    np.testing.assert_allclose(V, Q.max(axis=1), atol=0)


def test_cliff_q_star_satisfies_bellman_and_slip_rows_are_stochastic():
    cliff = Cliff()
    for tau in (0.0, 0.4, 1.0):
        P, r = cliff.mdp(tau)
        np.testing.assert_allclose(P.sum(axis=2), 1.0, atol=1e-14)
        Q, V, pi = dp.q_star(P, r, cliff.gamma)
        assert dp.bellman_residual(P, r, cliff.gamma, Q) < 1e-10
        assert V[cliff.goal] == 0.0
    # deterministic optimum: 13 steps along the cliff edge, −1 each
    Q, V, _ = dp.q_star(*cliff.mdp(0.0), cliff.gamma)
    want = -sum(cliff.gamma**k for k in range(13))
    assert abs(V[cliff.start] - want) < 1e-10


def test_transition_regime_moves_only_the_kernel_and_scaled_rewards_are_affine():
    moving, frozen = Ring(regime="transition"), Ring(regime="stationary")
    for tau in (0.0, 0.3, 0.77):
        np.testing.assert_array_equal(moving.rewards(tau), frozen.rewards(tau))
    assert np.abs(moving.mdp(0.5)[0] - frozen.mdp(0.5)[0]).max() > 0.1
    scaled = Ring(regime="length", r_scale=100.0, r_shift=20.0)
    np.testing.assert_allclose(scaled.rewards(0.4), 100.0 * Ring().rewards(0.4) + 20.0, rtol=1e-15)
    assert scaled.reward_scale == 100.0


def test_cliff_slip_runs_from_its_start_to_its_end():
    calm = Cliff(slip_start=0.3, slip_max=0.0)
    np.testing.assert_allclose(calm.slip([0.0, 0.5, 1.0, 2.0]), [0.3, 0.15, 0.0, 0.0], atol=1e-15)
    np.testing.assert_array_equal(Cliff().slip([0.0, 0.5, 1.0]), 0.3 * np.array([0.0, 0.5, 1.0]))


def test_windy_kernel_is_stochastic_its_optimum_is_fifteen_steps_and_the_sampler_follows_it():
    windy = Windy()
    for tau in (0.0, 0.25, 0.5, 1.0):
        P, r = windy.mdp(tau)
        np.testing.assert_allclose(P.sum(axis=2), 1.0, atol=1e-14)
        Q, V, _ = dp.q_star(P, r, windy.gamma)
        assert dp.bellman_residual(P, r, windy.gamma, Q) < 1e-10
        assert abs(V[windy.goal]) < 1e-12
    # Sutton & Barto's windy gridworld: 15 moves from start to goal with four actions
    _, V, _ = dp.q_star(*windy.mdp(0.0), windy.gamma)
    assert abs(V[windy.start] + sum(windy.gamma**k for k in range(15))) < 1e-10
    # the sampled next states follow the kernel where the wind is mixed (shift 1.5, column 7)
    tau = np.full(40_001, 0.5)
    move = windy.mover(np.random.default_rng(7), tau)
    P, _ = windy.mdp(0.5)
    s, a = 47, 0  # row 4, column 7, up: pushed one row or two
    seen = np.bincount([move(j, s, a)[0] for j in range(40_000)], minlength=windy.n_states) / 40_000
    assert set(np.nonzero(seen)[0]) == set(np.nonzero(P[s, a])[0]) and len(np.nonzero(seen)[0]) == 2
    np.testing.assert_allclose(seen, P[s, a], atol=0.01)


@pytest.mark.parametrize("regime", ["length", "curvature", "kink"])
def test_policy_evaluation_matches_iterative_evaluation(regime):
    ring = Ring(regime=regime)
    P, r = ring.mdp(0.3)
    rng = np.random.default_rng(7)
    for _ in range(3):
        pi = rng.integers(0, 3, ring.n)
        v_solve = dp.policy_eval(P, r, ring.gamma, pi)
        v_iter = dp.policy_eval_iterative(P, r, ring.gamma, pi)
        np.testing.assert_allclose(v_solve, v_iter, atol=1e-10)


@pytest.mark.parametrize("regime", ["length", "curvature", "kink"])
def test_regret_of_the_optimal_policy_is_zero_and_of_others_positive(regime):
    ring = Ring(regime=regime)
    P, r = ring.mdp(0.61)
    Q, V, pi = dp.q_star(P, r, ring.gamma)
    V_pi = dp.policy_eval(P, r, ring.gamma, dp.greedy(Q))
    assert abs(float(np.mean(V - V_pi))) < 1e-12
    bad = (pi + 1) % 3
    assert float(np.mean(V - dp.policy_eval(P, r, ring.gamma, bad))) > 1e-3
    # and every policy's value is at most V*
    rng = np.random.default_rng(0)
    for _ in range(5):
        assert (dp.policy_eval(P, r, ring.gamma, rng.integers(0, 3, ring.n)) <= V + 1e-12).all()


def test_drift_schedule_is_reproducible_by_seed_and_differs_across_seeds():
    args = dict(n_steps=20000, burn_in=4000, seg_len=1000, v0=1e-5, factor=4.0)
    a = drift_path(rngs(3)[1], **args)
    b = drift_path(rngs(3)[1], **args)
    c = drift_path(rngs(4)[1], **args)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert (a[: 4001] == 0).all() and a[4001] > 0
    speeds = np.diff(a)[4000:]
    assert speeds.min() >= 1e-5 / 4 * (1 - 1e-12) and speeds.max() <= 1e-5 * 4 * (1 + 1e-12)
    assert (np.diff(a) >= 0).all()
    norm = drift_path(rngs(3)[1], normalize_to=1.0, **args)
    assert abs(norm[-1] - 1.0) < 1e-12


def test_environment_and_learner_streams_are_separate():
    env1, drift1, lrn1 = rngs(5)
    env2, drift2, lrn2 = rngs(5)
    assert env1.random() == env2.random()
    assert lrn1.random() == lrn2.random()
    e, d, l = rngs(5)
    assert len({e.random(), d.random(), l.random()}) == 3


def test_ring_static_run_is_deterministic_by_seed():
    from evals.tasks import RingTask
    import json, pathlib

    cfg = json.loads((pathlib.Path(__file__).parents[1] / "config.json").read_text())
    tc = dict(cfg["task_defaults"]["ring"])
    tc.update(cfg["tasks"]["ring_curvature"])
    tc.update(steps=3000, burn_in=1000, seg_len=500, v0=1e-4)
    task = RingTask("ring_curvature", tc)
    a = task.run(None, {"eta": 0.1}, 11, True)
    b = task.run(None, {"eta": 0.1}, 11, True)
    assert a["metric"] == b["metric"] and np.isfinite(a["metric"]) and a["metric"] > 0
    assert len(a["curve"]) == 3000 // tc["h"]
    assert a["true_drift"]["q"][0] == 0.0 and max(a["true_drift"]["q"]) > 0


def test_pearson_handles_constant_and_nan():
    assert np.isnan(pearson([1, 1, 1, 1], [1, 2, 3, 4]))
    assert abs(pearson([1, 2, np.nan, 4], [2, 4, 100, 8]) - 1.0) < 1e-12
