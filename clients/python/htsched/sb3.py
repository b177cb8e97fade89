"""A Stable-Baselines3 callback that streams a DQN's experience to htsched and applies the schedule.

:class:`HTSchedCallback` follows SB3's ``BaseCallback`` conventions: pass it to ``model.learn``
and it reads ``self.model`` (the replay buffer, the Q-network, the optimizer) at every
environment step::

    from stable_baselines3 import DQN
    from htsched import Client
    from htsched.sb3 import HTSchedCallback

    model = DQN("MlpPolicy", "CartPole-v1", learning_rate=1e-3, tau=0.05,
                target_update_interval=10)
    cb = HTSchedCallback(Client("http://127.0.0.1:8080"),
                         config={"preset": "tracking", "w1": 2000, "w2": 4000, "h": 500})
    model.learn(50_000, callback=cb)
    cb.session.history_arrays()                       # what the service saw, tick by tick

What it sends. The replay buffer's *new* rows since the last call (SB3 stores a step's
transition right after the callback's ``on_step``, so every row is read once, the circular
buffer's wrap and several environments included): the observation as ``state``, the next
observation as ``phi_next`` (raw observations — SPEC §1.2: never the network's hidden layer,
which drifts while it learns), the action as integer ``a``, the reward ``r`` and an explicit
step ``t`` per environment step (``num_timesteps`` counts them; with ``n_envs`` environments one
``env.step`` covers ``n_envs`` consecutive steps). Every ``update_every`` steps (default: the
session's ``h``, so each batch ends on a tick) they go in one request together with a Q snapshot
(``q_net`` evaluated on the ``snapshot_states`` most recent observations). Box observations use
the session features ``{"vector": {"dim": obs_dim, "keying": {"simhash": 12}}}`` by default,
Discrete observations ``{"tabular": {...}}``.

What it applies. η → the learning rate: SB3 sets the optimizer's lr from ``model.lr_schedule``
at each train step, so the callback replaces ``model.lr_schedule`` by a callable that returns
the trainer's own schedule × the multiplier (``mode="multiplier"``, the default: the service
only scales the trainer's base, linear schedules included) or the schedule's absolute ``eta``
(``mode="absolute"``). ν → ``model.tau`` (Polyak rate of the target update, which DQN applies
every ``target_update_interval`` steps; with SB3's default hard update ``tau = 1`` a multiplier
below 1 turns it into a partial update — pass ``apply=("eta",)`` to leave ``tau`` alone). The
values are logged as ``htsched/eta``, ``htsched/nu``, ``htsched/version``, ``htsched/lr``,
``htsched/tau``, ``htsched/failures`` (and ``htsched/drift_z`` when the service reports it).

Outages. Connection failures, timeouts, 5xx, 429 and a vanished session (404) never stop
training: the last good schedule stays in force, one :class:`~htsched.torch.ServiceOutageWarning`
is emitted per outage, :attr:`HTSchedCallback.failures` counts failed requests and
:attr:`HTSchedCallback.dropped` the transitions they carried, and the next attempt waits
``update_every × 2^k`` steps (k failures in a row, capped; what arrived meanwhile goes with that
attempt, at most ``max_batch`` transitions a request). A batch whose request may have been
applied is never resent (explicit steps make a resend detectable, not necessary). Divergent Q
values (non-finite or ``|Q| > 1e100``) are not sent: the batch goes without its snapshot and a
:class:`DivergentQWarning` is emitted (once per run of divergent snapshots). Other refusals
(400, 409, 413, 422) are bugs in the data or the config and are raised.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Dict, Iterable, List, Mapping, Optional

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import update_learning_rate

from .client import Client, Session
from .errors import HtschedError, InvalidInput, Unprocessable
from .torch import ServiceOutageWarning, _is_outage

__all__ = ["HTSchedCallback", "ScheduledLR", "DivergentQWarning", "ServiceOutageWarning",
           "default_features"]

#: Q values beyond this magnitude are refused by the server (a diverged learner)
Q_LIMIT = 1e100
#: the service's default scheduler period (SPEC §1.1), used when a session's ``h`` is unknown
DEFAULT_H = 1000


class DivergentQWarning(RuntimeWarning):
    """A Q snapshot with non-finite values or ``|Q| > 1e100`` was not sent (training goes on)."""


class ScheduledLR:
    """SB3's ``lr_schedule`` with the service's η applied: ``base(progress) × scale`` (multiplier
    mode), or ``value`` (absolute mode, once a schedule arrived).

    A plain picklable object (``model.save`` stores it); ``base`` is the trainer's own schedule
    and ``tau0`` the trainer's own Polyak rate, kept so a second callback does not compound them.
    """

    def __init__(self, base: Any, tau0: float) -> None:
        self.base = base
        self.tau0 = float(tau0)
        self.scale = 1.0
        self.value: Optional[float] = None

    def __call__(self, progress_remaining: float) -> float:
        if self.value is not None:
            return float(self.value)
        return float(self.base(progress_remaining)) * self.scale

    def __repr__(self) -> str:
        return f"ScheduledLR(base={self.base!r}, scale={self.scale}, value={self.value})"


def default_features(observation_space: spaces.Space, action_space: spaces.Space,
                     simhash_bits: int = 12) -> Dict[str, Any]:
    """The session features for an SB3 observation space: Box → raw-vector features keyed by
    a ``simhash_bits``-bit SimHash of the observation; Discrete → tabular."""
    if isinstance(observation_space, spaces.Discrete):
        return {"tabular": {"n_states": int(observation_space.n),
                            "n_actions": int(action_space.n)}}
    if isinstance(observation_space, spaces.Box):
        dim = int(np.prod(observation_space.shape))
        return {"vector": {"dim": dim, "keying": {"simhash": int(simhash_bits)}}}
    raise TypeError(f"HTSchedCallback supports Box and Discrete observations, not "
                    f"{type(observation_space).__name__}")


class HTSchedCallback(BaseCallback):
    """Stream a DQN's replay-buffer transitions and Q snapshots to an htsched session and apply
    its schedule (η → learning rate, ν → ``tau``).

    Args:
        session_or_client: an :class:`htsched.Session` to use as it is, or an
            :class:`htsched.Client` on which a session is created when training starts.
        config: the config of the session to create (SPEC §1.1), e.g. ``{"preset":
            "tracking", "h": 500}``. Missing ``eta0``/``nu0`` are set from the model's initial
            learning rate and ``tau``; missing ``features`` from ``features``.
        features: ``"auto"`` (:func:`default_features`) or a features object for the session
            to create. With a given session its own features decide what is sent.
        update_every: environment steps per request (default: the session's ``h``).
        snapshot_states: how many of the most recent observations the Q snapshot covers
            (``0``: no snapshots).
        mode: ``"multiplier"`` (lr = the trainer's lr schedule × ``multipliers.eta``, ``tau =
            tau0 × multipliers.nu``) or ``"absolute"`` (the schedule's ``eta`` and ``nu``).
        apply: which of ``"eta"``, ``"nu"`` follow the schedule.
        session_id, labels: for the session to create.
        max_backoff_exp: cap on the back-off exponent while the service is unreachable.
        max_batch: most transitions per request (default ``8 × update_every``): the
            transitions held back during an outage go in several requests.
        verbose: SB3's verbosity (1 prints each applied schedule version).

    Attributes:
        session: the session (``None`` until created).
        schedule: the last schedule answered (``None`` before any).
        failures, outages, dropped: failed requests, distinct outages, transitions not delivered.
        sent, requests: transitions delivered, successful requests.
        skipped_snapshots: divergent Q snapshots not sent.
        lost: transitions overwritten in the replay buffer before they could be read (0 in
            SB3's normal loop; only a buffer changed outside ``learn`` can cause it).
        trace: per applied schedule ``{"step", "version", "eta", "nu", "lr", "tau"}`` lists.
    """

    def __init__(
        self,
        session_or_client: Any,
        config: Optional[Mapping[str, Any]] = None,
        features: Any = "auto",
        update_every: Optional[int] = None,
        snapshot_states: int = 256,
        mode: str = "multiplier",
        *,
        apply: Iterable[str] = ("eta", "nu"),
        session_id: Optional[str] = None,
        labels: Optional[Mapping[str, str]] = None,
        max_backoff_exp: int = 6,
        max_batch: Optional[int] = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        if mode not in ("multiplier", "absolute"):
            raise ValueError(f"mode must be 'multiplier' or 'absolute', got {mode!r}")
        self.apply = tuple(apply)
        bad = set(self.apply) - {"eta", "nu"}
        if bad:
            raise ValueError(f"apply takes 'eta' and 'nu'; got {sorted(bad)}")
        if isinstance(session_or_client, Client):
            self.client: Optional[Client] = session_or_client
            self.session: Optional[Session] = None
        elif hasattr(session_or_client, "post_transitions"):
            self.client = getattr(session_or_client, "client", None)
            self.session = session_or_client
        else:
            raise TypeError("session_or_client must be an htsched Client or Session, not "
                            f"{type(session_or_client).__name__}")
        self.config = dict(config or {})
        self.features = features
        self.update_every: Optional[int] = (
            None if update_every is None else max(1, int(update_every)))
        self.snapshot_states = max(0, int(snapshot_states))
        self.mode = mode
        self.session_id = session_id
        self.labels = None if labels is None else dict(labels)
        self.max_backoff_exp = int(max_backoff_exp)
        self.max_batch = None if max_batch is None else max(1, int(max_batch))

        self.schedule: Optional[Dict[str, Any]] = None
        self.multipliers: Dict[str, float] = {"eta": 1.0, "nu": 1.0, "lambda": 1.0}
        self.version: Optional[int] = None
        self.failures = 0
        self.outages = 0
        self.dropped = 0
        self.sent = 0
        self.requests = 0
        self.skipped_snapshots = 0
        self.lost = 0
        self.trace: Dict[str, List[float]] = {
            "step": [], "version": [], "eta": [], "nu": [], "lr": [], "tau": []}
        self.combined_snapshots = True  # False once a server refused the `snapshot` field

        self._tabular = False
        self._last_t = 0          # the last step read from the buffer (session steps)
        self._next_send = 0
        self._pending: List[Dict[str, np.ndarray]] = []
        self._n_pending = 0
        self._in_outage = False
        self._consecutive = 0
        self._lr: Optional[ScheduledLR] = None
        self._warned_buffer = False
        self._q_divergent = False

    # -- set-up ------------------------------------------------------------------------------

    def _on_training_start(self) -> None:
        model = self.model
        if not hasattr(model, "q_net") or getattr(model, "replay_buffer", None) is None:
            raise TypeError("HTSchedCallback needs a DQN-like model with `q_net` and a "
                            f"`replay_buffer`; {type(model).__name__} has not")
        if not isinstance(model.action_space, spaces.Discrete):
            raise TypeError("HTSchedCallback supports Discrete actions (DQN), not "
                            f"{type(model.action_space).__name__}")
        buf = model.replay_buffer
        if isinstance(buf.observations, dict):
            raise TypeError("HTSchedCallback does not support Dict observations "
                            "(DictReplayBuffer); flatten them first")
        self._n_envs = int(model.n_envs)
        self._obs_shape = tuple(buf.obs_shape)
        self._obs_dim = int(np.prod(self._obs_shape)) if self._obs_shape else 1
        self._tabular = isinstance(model.observation_space, spaces.Discrete)

        # the trainer's own base schedule and Polyak rate (unwrapped if a callback ran before)
        current = model.lr_schedule
        if isinstance(current, ScheduledLR):
            base, tau0 = current.base, current.tau0
        else:
            base, tau0 = current, float(model.tau)
        self._lr = ScheduledLR(base, tau0)
        model.lr_schedule = self._lr
        if self.schedule is not None:
            self._apply_values()  # a later learn() call: keep the last good schedule

        if self.session is None:
            self._create_session()
        else:
            self._check_features(self._session_features(self.session))
            sched = self._call(lambda: self.session.schedule(), n=0)
            if sched is not None:
                self._last_t = max(self._last_t, int(sched.get("step") or 0))
        if self.update_every is None:
            self.update_every = self._session_h()

        # steps continue after the session's: a second learn() that resets num_timesteps
        # still sends increasing steps
        self._start_ts = int(model.num_timesteps)
        self._t_offset = max(0, self._last_t - self._start_ts)
        self._rows_done = 0
        self._last_pos = int(buf.pos)
        self._next_send = (self._last_t // self.update_every + 1) * self.update_every

    def _features_for_new_session(self) -> Dict[str, Any]:
        if self.features != "auto" and self.features is not None:
            return self.features
        if "features" in self.config:
            return self.config["features"]
        return default_features(self.model.observation_space, self.model.action_space)

    def _create_session(self) -> None:
        assert self.client is not None
        cfg = dict(self.config)
        cfg["features"] = self._features_for_new_session()
        self._check_features(cfg["features"])
        assert self._lr is not None
        cfg.setdefault("eta0", float(self._lr.base(1.0)))
        cfg.setdefault("nu0", float(self._lr.tau0))
        # DQN's ε decay is the learner's own exploration phase: its changing policy moves the
        # data of every key, which the tracking policy must not read as drift.
        fraction = getattr(self.model, "exploration_fraction", None)
        total = int(getattr(self.model, "_total_timesteps", 0) or 0)
        if fraction is not None and total > 0:
            cfg.setdefault("hold_steps", int(float(fraction) * total))
        out = self._call(lambda: self.client.create_session(  # type: ignore[union-attr]
            config=cfg, id=self.session_id, labels=self.labels), n=0, raw=True)
        if out is not None:
            self.session = out
            self._check_features(self._session_features(out))
            self._apply_schedule(out.created["schedule"])

    @staticmethod
    def _session_features(session: Any) -> Any:
        try:
            return session.config.get("features")
        except Exception as exc:  # noqa: BLE001 - unreachable service: decided later
            if _is_outage(exc):
                return None
            raise

    def _check_features(self, features: Any) -> None:
        if features is None:
            return
        if features == "tabular" or (isinstance(features, Mapping) and "tabular" in features):
            if not isinstance(self.model.observation_space, spaces.Discrete):
                raise ValueError("a tabular session needs Discrete observations; this model "
                                 f"has {self.model.observation_space}")
            self._tabular = True
            return
        vec = features.get("vector") if isinstance(features, Mapping) else None
        if vec is None:
            raise ValueError(f"unknown session features {features!r}")
        if "keying" not in vec:
            raise ValueError("the session's vector features have no `keying`: HTSchedCallback "
                             "sends `state` rows and needs the service to key them (e.g. "
                             '{"keying": {"simhash": 12}})')
        if int(vec.get("dim", -1)) != self._obs_dim:
            raise ValueError(f"the session's features have dim {vec.get('dim')}, the "
                             f"observations have {self._obs_dim} values (phi_next is the raw "
                             "next observation; use phi_map for random features)")
        self._tabular = False

    def _session_h(self) -> int:
        if self.session is not None:
            try:
                return max(1, int(self.session.config["h"]))
            except Exception as exc:  # noqa: BLE001
                if not _is_outage(exc):
                    raise
        h = self.config.get("h")
        if h is not None:
            return max(1, int(h))
        warnings.warn(f"htsched: the session's h is unknown (service unreachable); sending "
                      f"every {DEFAULT_H} steps", ServiceOutageWarning, stacklevel=3)
        return DEFAULT_H

    # -- reading the replay buffer -----------------------------------------------------------

    def _collect(self, vec_steps_stored: Optional[int]) -> None:
        """Read the buffer rows added since the last call.

        ``vec_steps_stored``: how many ``env.step`` calls of this ``learn`` are in the buffer
        now (``None``: unknown, at the end of training; the buffer position decides).
        """
        buf = self.model.replay_buffer
        size = int(buf.buffer_size)
        pos = int(buf.pos)
        if vec_steps_stored is None:
            full = (self.num_timesteps - self._start_ts) // self._n_envs - self._rows_done
            # the last step is stored unless training was stopped at its on_step
            k = full if (self._last_pos + full) % size == pos else max(0, full - 1)
        else:
            k = vec_steps_stored - self._rows_done
        if k < 0 or (self._last_pos + k) % size != pos:
            if not self._warned_buffer:
                self._warned_buffer = True
                warnings.warn("htsched: the replay buffer changed outside the training loop; "
                              "following its position", RuntimeWarning, stacklevel=3)
            k = (pos - self._last_pos) % size
        if k == 0:
            return
        keep = min(k, size)
        if k > size:  # overwritten before they could be read
            self.lost += (k - size) * self._n_envs
        idx = (self._last_pos + np.arange(k - keep, k)) % size
        n_envs = self._n_envs
        obs = np.array(buf.observations[idx])
        if getattr(buf, "optimize_memory_usage", False):
            nxt = np.array(buf.observations[(idx + 1) % size])
        else:
            nxt = np.array(buf.next_observations[idx])
        rows = keep * n_envs
        first = self._start_ts + self._t_offset + (self._rows_done + k - keep) * n_envs + 1
        chunk = {
            "t": np.arange(first, first + rows, dtype=np.int64),
            "obs": obs.reshape((rows, *self._obs_shape)),
            "next": nxt.reshape((rows, *self._obs_shape)),
            "a": np.asarray(buf.actions[idx]).reshape(rows, -1)[:, 0].astype(np.int64),
            "r": np.asarray(buf.rewards[idx], dtype=np.float64).reshape(rows),
        }
        self._pending.append(chunk)
        self._n_pending += rows
        self._last_t = int(chunk["t"][-1])
        self._rows_done += k
        self._last_pos = pos

    def _take(self) -> Dict[str, np.ndarray]:
        cols = {k: np.concatenate([c[k] for c in self._pending]) for k in self._pending[0]}
        self._pending, self._n_pending = [], 0
        return cols

    # -- the SB3 hooks -----------------------------------------------------------------------

    def _on_step(self) -> bool:
        # this step's transition is stored after the callback: the buffer holds the ones before
        self._collect((self.num_timesteps - self._start_ts) // self._n_envs - 1)
        self._maybe_send()
        return True

    def _on_rollout_end(self) -> None:
        self._collect((self.model.num_timesteps - self._start_ts) // self._n_envs)
        self._maybe_send()

    def _on_training_end(self) -> None:
        self.num_timesteps = self.model.num_timesteps
        self._collect(None)
        if self._n_pending:
            self._flush()

    def _maybe_send(self) -> None:
        if self._n_pending and self._last_t >= self._next_send:
            self._flush()

    # -- sending -----------------------------------------------------------------------------

    def _q_snapshot(self, obs: np.ndarray) -> Optional[np.ndarray]:
        if self.snapshot_states == 0 or len(obs) == 0:
            return None
        recent = obs[-self.snapshot_states:]
        q_net = self.model.q_net
        with th.no_grad():
            q = q_net(th.as_tensor(recent, device=self.model.device))
        q = q.detach().cpu().numpy().astype(np.float64).reshape(len(recent), -1)
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(q) | (np.abs(q) > Q_LIMIT)
        if np.any(bad):
            self.skipped_snapshots += 1
            if not self._q_divergent:  # one warning per run of divergent snapshots
                self._q_divergent = True
                warnings.warn(
                    f"htsched: divergent Q values (e.g. {q[bad].flat[0]!r}) at step "
                    f"{self._last_t}: snapshots are not sent until Q is finite again; the "
                    "transitions are", DivergentQWarning, stacklevel=4)
            return None
        self._q_divergent = False
        return q

    def _flush(self) -> None:
        cols = self._take()
        n = len(cols["r"])
        if self.session is None:  # creation failed during an outage: try again now
            self._create_session()
            if self.session is None:
                self.dropped += n
                self._schedule_next()
                return
        q = self._q_snapshot(cols["obs"])
        if self._tabular:
            batch = {"t": cols["t"], "s": cols["obs"].reshape(n).astype(np.int64),
                     "a": cols["a"], "r": cols["r"],
                     "s_next": cols["next"].reshape(n).astype(np.int64)}
        else:
            batch = {"t": cols["t"], "state": cols["obs"].reshape(n, -1).astype(np.float64),
                     "a": cols["a"], "r": cols["r"],
                     "phi_next": cols["next"].reshape(n, -1).astype(np.float64)}
        # after an outage the held transitions may be many: at most `max_batch` rows a request
        # (the snapshot goes with the last one); after a failure the rest is dropped
        cap = max(1, int(self.max_batch or 8 * int(self.update_every or DEFAULT_H)))
        for start in range(0, n, cap):
            chunk = {k: v[start:start + cap] for k, v in batch.items()}
            last = start + cap >= n
            if not self._post(chunk, q if last else None):
                self.dropped += max(0, n - start - cap)
                break
        self._schedule_next()

    def _post(self, batch: Dict[str, np.ndarray], q: Optional[np.ndarray]) -> bool:
        """One batch (and the snapshot, combined when the server knows the field); False when
        the service could not be reached."""
        session, n = self.session, len(batch["r"])
        if q is not None and self.combined_snapshots:
            try:
                return self._call(lambda: session.post_transitions(
                    **batch, snapshot={"q": q}, on_invalid="skip"), n=n,
                    reraise_snapshot=True) is not None
            except Unprocessable as exc:  # a server without the combined `snapshot` field
                self.combined_snapshots = False
                if self.verbose:
                    print(f"htsched: {exc}; posting snapshots separately")
        out = self._call(lambda: session.post_transitions(**batch), n=n)
        if out is not None and q is not None:
            last_t = int(batch["t"][-1])
            self._call(lambda: session.post_q_snapshot(q, t=last_t, on_invalid="skip"), n=0)
        return out is not None

    def _schedule_next(self) -> None:
        every = int(self.update_every or DEFAULT_H)
        periods = 2 ** min(self._consecutive, self.max_backoff_exp) if self._in_outage else 1
        self._next_send = (self._last_t // every + periods) * every

    @staticmethod
    def _refuses_snapshot_field(exc: HtschedError) -> bool:
        if isinstance(exc, InvalidInput):
            return False
        return (exc.field or "").startswith("snapshot") or "snapshot" in (exc.message or "")

    def _call(self, fn: Any, *, n: int, raw: bool = False,
              reraise_snapshot: bool = False) -> Any:
        try:
            out = fn()
        except Exception as exc:  # noqa: BLE001 - classified below
            if reraise_snapshot and isinstance(exc, Unprocessable) and \
                    self._refuses_snapshot_field(exc):
                raise
            if not _is_outage(exc):
                raise
            self.failures += 1
            self.dropped += n
            self._consecutive += 1
            if not self._in_outage:
                self._in_outage = True
                self.outages += 1
                what = ("the session is gone" if getattr(exc, "status", None) == 404
                        else "the service is unreachable")
                warnings.warn(
                    f"htsched: {what} ({exc}); training continues at the last good schedule "
                    f"(lr {self._current_lr():.4g}, tau {float(self.model.tau):.4g}) and "
                    "retries with back-off", ServiceOutageWarning, stacklevel=4)
            self._record()
            return None
        self.requests += 1
        self.sent += n
        self._in_outage = False
        self._consecutive = 0
        if raw:
            return out
        sched = out.get("schedule", out) if isinstance(out, Mapping) else None
        if isinstance(sched, Mapping) and "multipliers" in sched:
            self._apply_schedule(sched)
        return out

    # -- applying ----------------------------------------------------------------------------

    def _apply_schedule(self, sched: Mapping[str, Any]) -> None:
        m = sched.get("multipliers") or {}
        mult = {k: float(m.get(k, 1.0)) for k in ("eta", "nu", "lambda")}
        values = list(mult.values()) + [float(sched.get("eta", 1.0)), float(sched.get("nu", 1.0))]
        if not all(math.isfinite(v) for v in values):
            return  # never apply a non-finite schedule
        self.schedule = dict(sched)
        self.multipliers = mult
        self.version = sched.get("version")
        self._apply_values()
        tr = self.trace
        if tr["step"] and tr["step"][-1] == self._last_t:
            for k in tr:
                tr[k].pop()
        tr["step"].append(self._last_t)
        tr["version"].append(self.version if self.version is not None else -1)
        tr["eta"].append(float(sched.get("eta", math.nan)))
        tr["nu"].append(float(sched.get("nu", math.nan)))
        tr["lr"].append(self._current_lr())
        tr["tau"].append(float(self.model.tau))
        self._record()
        if self.verbose >= 1 and len(tr["version"]) >= 2 and tr["version"][-1] != tr["version"][-2]:
            print(f"htsched: step {self._last_t}: schedule v{self.version} lr "
                  f"{self._current_lr():.4g} tau {float(self.model.tau):.4g}")

    def _apply_values(self) -> None:
        model, lr, s = self.model, self._lr, self.schedule
        if lr is None or s is None:
            return
        if "eta" in self.apply:
            if self.mode == "multiplier":
                lr.scale, lr.value = self.multipliers["eta"], None
            else:
                lr.scale, lr.value = 1.0, float(s["eta"])
        else:
            lr.scale, lr.value = 1.0, None
        update_learning_rate(model.policy.optimizer, lr(model._current_progress_remaining))
        if "nu" in self.apply:
            tau = lr.tau0 * self.multipliers["nu"] if self.mode == "multiplier" else float(s["nu"])
            model.tau = float(min(1.0, max(0.0, tau)))

    def _current_lr(self) -> float:
        return float(self.model.policy.optimizer.param_groups[0]["lr"])

    def _record(self) -> None:
        log = self.logger
        s = self.schedule
        if s is not None:
            log.record("htsched/eta", float(s.get("eta", math.nan)))
            log.record("htsched/nu", float(s.get("nu", math.nan)))
            log.record("htsched/version", int(s.get("version") or 0))
            drift = (s.get("proxies") or {}).get("drift") or {}
            if drift.get("smoothed_z") is not None:
                log.record("htsched/drift_z", float(drift["smoothed_z"]))
        log.record("htsched/lr", self._current_lr())
        log.record("htsched/tau", float(self.model.tau))
        log.record("htsched/failures", self.failures)

    def __repr__(self) -> str:
        sid = None if self.session is None else self.session.id
        return (f"HTSchedCallback(session={sid!r}, mode={self.mode!r}, version={self.version}, "
                f"sent={self.sent}, failures={self.failures})")

