"""htsched.sb3.HTSchedCallback: a real SB3 DQN on CartPole-v1 against the real server."""

from __future__ import annotations

import warnings
from typing import Any, Dict, List

import numpy as np
import pytest

pytest.importorskip(
    "stable_baselines3",
    reason="stable-baselines3 is not installed (pip install stable-baselines3; "
    "pinned in scripts/requirements-test.txt)",
)

import gymnasium as gym  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import DQN  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback, CallbackList  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.logger import KVWriter, Logger  # noqa: E402

import htsched  # noqa: E402
from htsched.sb3 import DivergentQWarning, HTSchedCallback, ScheduledLR  # noqa: E402
from htsched.server import ServerProcess  # noqa: E402
from htsched.torch import ServiceOutageWarning  # noqa: E402

torch.set_num_threads(1)

#: ticks every 50 steps, proxies from step 200 on: a 1,500-step run sees ~30 ticks
CONFIG: Dict[str, Any] = {"preset": "paper", "w1": 100, "w2": 200, "h": 50, "min_samples": 2,
                          "hysteresis": 1e-6}
LR, TAU = 1e-3, 0.1


def dqn(env: Any = "CartPole-v1", **kwargs: Any) -> DQN:
    params = dict(learning_rate=LR, buffer_size=5_000, learning_starts=200, batch_size=32,
                  train_freq=4, target_update_interval=10, tau=TAU, seed=0, device="cpu",
                  policy_kwargs={"net_arch": [32]})
    params.update(kwargs)
    return DQN("MlpPolicy", env, **params)


class MemoryWriter(KVWriter):
    """Keeps every dump of the SB3 logger."""

    def __init__(self) -> None:
        self.dumps: List[Dict[str, Any]] = []

    def write(self, key_values: Dict[str, Any], key_excluded: Any, step: int = 0) -> None:
        self.dumps.append(dict(key_values))


class Recorder(gym.Wrapper):
    """Records every transition the environment produced: (obs, action, reward, next obs)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.rows: List[tuple] = []
        self._obs: Any = None

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        return obs, info

    def step(self, action: Any):
        obs, r, term, trunc, info = self.env.step(action)
        self.rows.append((np.array(self._obs), int(action), float(r), np.array(obs)))
        self._obs = obs
        return obs, r, term, trunc, info


class RecordingSession:
    """A real session that also keeps every batch posted through it."""

    def __init__(self, session: htsched.Session) -> None:
        self.inner = session
        self.client = session.client
        self.id = session.id
        self.batches: List[Dict[str, Any]] = []

    @property
    def config(self) -> Dict[str, Any]:
        return self.inner.config

    def schedule(self, **kwargs: Any) -> Dict[str, Any]:
        return self.inner.schedule(**kwargs)

    def post_transitions(self, **kwargs: Any) -> Dict[str, Any]:
        self.batches.append({k: np.array(v) for k, v in kwargs.items()
                             if k in ("t", "state", "a", "r", "phi_next")})
        return self.inner.post_transitions(**kwargs)

    def post_q_snapshot(self, *args: Any, **kwargs: Any) -> Dict[str, Any]:
        return self.inner.post_q_snapshot(*args, **kwargs)


@pytest.fixture()
def callbacks(client):
    made: List[HTSchedCallback] = []

    def make(*args: Any, **kwargs: Any) -> HTSchedCallback:
        cb = HTSchedCallback(*args, **kwargs)
        made.append(cb)
        return cb

    yield make
    for cb in made:
        if cb.session is not None:
            try:
                client.delete_session(cb.session.id)
            except htsched.HtschedError:
                pass


def test_dqn_streams_every_step_and_applies_the_schedule(client, callbacks):
    model = dqn()
    writer = MemoryWriter()
    model.set_logger(Logger(folder=None, output_formats=[writer]))
    cb = callbacks(client, config=CONFIG, snapshot_states=64)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ServiceOutageWarning)
        model.learn(1_500, callback=cb, log_interval=1)

    detail = cb.session.detail()
    assert model.num_timesteps == 1_500
    assert detail["transitions_total"] == 1_500 == cb.sent
    assert detail["snapshots_total"] == 1_500 // 50  # one combined snapshot per request
    assert cb.failures == 0 and cb.dropped == 0 and cb.lost == 0
    assert cb.session.config["eta0"] == LR and cb.session.config["nu0"] == TAU
    # the ε decay (exploration_fraction of the run) is declared as the learner's own phase
    assert cb.session.config["hold_steps"] == int(model.exploration_fraction * 1_500)

    sched = cb.session.schedule()
    assert sched["version"] > 0 and cb.version == sched["version"]
    m = sched["multipliers"]
    assert m["eta"] < 1.0  # the paper's η falls with drift: the lr visibly moved
    lr = model.policy.optimizer.param_groups[0]["lr"]
    assert lr == pytest.approx(LR * m["eta"])
    assert isinstance(model.lr_schedule, ScheduledLR)
    # SB3 resets the optimizer's lr from lr_schedule at every train step: the value sticks
    model._update_learning_rate(model.policy.optimizer)
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(lr)
    assert model.tau == pytest.approx(TAU * m["nu"])

    logged = [d for d in writer.dumps if "htsched/eta" in d]
    assert logged, "the callback logs htsched/eta, nu, version"
    last = logged[-1]
    assert {"htsched/nu", "htsched/version", "htsched/lr", "htsched/tau"} <= set(last)
    assert any(d.get("train/learning_rate", LR) < LR for d in writer.dumps)


@pytest.mark.parametrize("optimize_memory", [False, True])
def test_small_buffer_wraps_without_loss_or_duplicates(client, callbacks, optimize_memory):
    """buffer_size 60 over 2 envs (30 rows) and 600 steps: the buffer wraps 10 times."""
    recorders: List[Recorder] = []

    def wrap(env: gym.Env) -> gym.Env:
        rec = Recorder(env)
        recorders.append(rec)
        return rec

    env = make_vec_env("CartPole-v1", n_envs=2, seed=1, wrapper_class=wrap)
    extra = {}
    if optimize_memory:
        extra = {"optimize_memory_usage": True,
                 "replay_buffer_kwargs": {"handle_timeout_termination": False}}
    model = dqn(env, buffer_size=60, learning_starts=100, **extra)
    session = RecordingSession(client.create_session(config=CONFIG | {
        "features": {"vector": {"dim": 4, "keying": {"simhash": 12}}}}))
    cb = callbacks(session, update_every=40)
    model.learn(600, callback=cb)

    t = np.concatenate([b["t"] for b in session.batches])
    assert model.num_timesteps == 600
    assert np.array_equal(t, np.arange(1, 601)), "every step once, in order"
    assert session.inner.detail()["transitions_total"] == 600 == cb.sent
    assert cb.lost == 0
    cols = {k: np.concatenate([b[k] for b in session.batches]) for k in ("state", "a", "r",
                                                                          "phi_next")}
    for i, rec in enumerate(recorders):  # env i's steps are t ≡ i + 1 (mod 2)
        mine = (t - 1) % 2 == i
        assert mine.sum() == len(rec.rows) == 300
        obs, act, rew, nxt = (np.array(x) for x in zip(*rec.rows))
        assert np.array_equal(cols["state"][mine], obs.astype(np.float64))
        assert np.array_equal(cols["a"][mine], act)
        assert np.array_equal(cols["r"][mine], rew)
        assert np.array_equal(cols["phi_next"][mine], nxt.astype(np.float64))


def test_training_continues_when_the_server_stops():
    with ServerProcess() as srv:
        c = htsched.Client(srv.url, timeout=2.0, retries=0)

        class StopServer(BaseCallback):
            def _on_step(self) -> bool:
                if self.num_timesteps == 600:
                    self.lr_at_stop = self.model.policy.optimizer.param_groups[0]["lr"]
                    srv.stop()
                return True

        stopper = StopServer()
        cb = HTSchedCallback(c, config=CONFIG)
        model = dqn()
        with pytest.warns(ServiceOutageWarning) as caught:
            model.learn(1_500, callback=CallbackList([cb, stopper]))
    assert model.num_timesteps == 1_500
    assert cb.failures > 0 and cb.outages == 1
    assert len([w for w in caught if issubclass(w.category, ServiceOutageWarning)]) == 1
    assert cb.sent == 550  # the batches before the stop (the one ending at 600 is sent after)
    assert cb.sent + cb.dropped == 1_500
    # the last good schedule stays in force
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(stopper.lr_at_stop)


def test_divergent_q_snapshots_are_skipped(client, callbacks):
    class Diverge(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == 300:
                with torch.no_grad():
                    self.model.q_net.q_net[-1].bias.fill_(float("nan"))
            return True

    model = dqn(learning_starts=10_000)  # no gradient steps: only the snapshots diverge
    cb = callbacks(client, config=CONFIG)
    with pytest.warns(DivergentQWarning) as caught:
        model.learn(500, callback=CallbackList([cb, Diverge()]))
    assert len([w for w in caught if issubclass(w.category, DivergentQWarning)]) == 1
    # the batches ending at 50 … 250 carry a snapshot; those ending at 300 … 500 (sent after
    # the NaN) go without theirs
    assert cb.skipped_snapshots == 5
    detail = cb.session.detail()
    assert detail["transitions_total"] == 500
    assert detail["snapshots_total"] == 5


def test_a_given_session_over_two_learn_calls(client, callbacks, new_session):
    """Steps continue after the session's, even when SB3 resets num_timesteps."""
    session = new_session(CONFIG | {"features": {"vector": {"dim": 4, "keying": {"simhash": 8}}}})
    model = dqn(learning_starts=10_000)
    cb = callbacks(session, mode="absolute")
    model.learn(300, callback=cb)
    model.learn(300, callback=cb, reset_num_timesteps=True)
    assert session.detail()["transitions_total"] == 600
    assert session.schedule()["step"] == 600
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(cb.schedule["eta"])


def test_discrete_observations_use_a_tabular_session(client, callbacks):
    model = dqn("FrozenLake-v1", learning_starts=10_000)
    cb = callbacks(client, config={"w1": 100, "w2": 200, "h": 50, "min_samples": 2})
    model.learn(300, callback=cb)
    detail = cb.session.detail()
    assert "tabular" in detail["config"]["features"]
    assert detail["transitions_total"] == 300 and cb.failures == 0


class FlakySession:
    """A scripted stand-in for a session: the posts numbered in ``fail`` raise ConnectionFailed."""

    def __init__(self, fail: set) -> None:
        self.id = "flaky"
        self.config = {"h": 50, "features": {"vector": {"dim": 4, "keying": {"simhash": 8}}}}
        self.fail = fail
        self.calls: List[Dict[str, Any]] = []
        self.version = 0

    def schedule(self) -> Dict[str, Any]:
        return {"version": 0, "step": 0, "eta": LR, "nu": TAU,
                "multipliers": {"eta": 1.0, "nu": 1.0, "lambda": 1.0}}

    def post_transitions(self, **kwargs: Any) -> Dict[str, Any]:
        self.calls.append(kwargs)
        if len(self.calls) in self.fail:
            raise htsched.ConnectionFailed("scripted outage", sent=True)
        self.version += 1
        return {"schedule": {"version": self.version, "step": int(kwargs["t"][-1]),
                             "eta": LR / 2, "nu": TAU,
                             "multipliers": {"eta": 0.5, "nu": 1.0, "lambda": 1.0}}}


def test_held_transitions_go_in_bounded_requests_after_an_outage():
    session = FlakySession(fail={2, 3, 4})
    cb = HTSchedCallback(session, max_batch=200)
    model = dqn(learning_starts=10_000)
    with pytest.warns(ServiceOutageWarning):
        model.learn(1_000, callback=cb)
    sizes = [len(c["t"]) for c in session.calls]
    # 50 sent; 50, 100, 200 lost while the back-off doubles; the next 400 in two requests
    assert sizes[:6] == [50, 50, 100, 200, 200, 200]
    assert max(sizes) <= 200
    assert cb.failures == 3 and cb.outages == 1 and cb.dropped == 350
    assert cb.sent + cb.dropped == 1_000
    t = np.concatenate([c["t"] for c in session.calls])
    assert np.array_equal(t, np.arange(1, 1_001)), "each step offered once, in order"
    snap = [("snapshot" in c) for c in session.calls[4:6]]
    assert snap == [False, True], "the snapshot rides on the last request"
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(LR / 2)
