"""A PyTorch learning-rate scheduler driven by an htsched session.

:class:`HTScheduler` has the shape of the schedulers in ``torch.optim.lr_scheduler``: it wraps an
optimizer, is stepped by the training loop, and sets each param group's ``lr``. It also carries
the two other hyperparameters of the service's schedule: the Polyak rate ν of a target network
(:attr:`HTScheduler.nu`, applied with :meth:`HTScheduler.polyak_update`) and a regulariser
weight λ (:attr:`HTScheduler.lam`)::

    import torch
    from htsched import Client
    from htsched.torch import HTScheduler

    sess = Client("http://127.0.0.1:8080").create_session(config={
        "preset": "robust", "w1": 2000, "w2": 4000, "h": 500,
        "eta0": 1e-3, "eta_min": 1e-5, "eta_max": 1e-1, "nu0": 5e-3, "nu_min": 5e-5, "nu_max": 0.5,
        "features": {"vector": {"dim": 4, "keying": {"simhash": 8}}}})
    opt = torch.optim.Adam(q_net.parameters(), lr=1e-3)
    sched = HTScheduler(opt, sess, mode="multiplier", nu0=5e-3, lambda0=1e-4, update_every=250)
    for t in range(1, n_steps + 1):
        ...                                                   # act, env.step
        sched.observe(state=obs, a=action, r=reward, phi_next=next_obs, t=t)
        ...                                                   # gradient step with opt
        sched.polyak_update(target_net, q_net)                # target ← (1 − ν)·target + ν·online
        sched.step(snapshot=lambda batch: q_net(torch.as_tensor(batch["state"])).detach().numpy())

Modes: ``"multiplier"`` sets ``lr = initial_lr × multipliers.eta`` for every param group (each
group keeps its own base), ``ν = nu0 × multipliers.nu`` and ``λ = lambda0 × multipliers.lambda``
— the trainer keeps its own base schedule and the service only scales it. ``"absolute"`` uses
the schedule's ``eta``, ``nu`` and ``lambda`` as they are. Where no trainer base is known for ν or
λ (no ``nu0``/``lambda0`` and no ``nu``/``lam`` attribute on ``polyak``/``regularizer``),
the schedule's absolute value is used.

Outages: when the service cannot be reached (:class:`~htsched.ConnectionFailed`, a timeout, any
5xx, 429, or a 404 because the session is gone, e.g. after a server restart) the scheduler keeps
training at the last good schedule, emits one :func:`warnings.warn` per outage, counts every
failed request in :attr:`HTScheduler.failures` and the transitions it could not deliver in
:attr:`HTScheduler.dropped`, and tries again after ``update_every × 2^k`` further transitions
(k consecutive failures, capped at ``2^max_backoff_exp``), so a dead service costs little time.
Other refusals (400, 409, 413, 422: bad data or a bad config) are raised — they are bugs, not
outages — except that a server which does not know the combined ``snapshot`` field of a
transitions batch (422 naming it) is answered by posting the snapshot separately, from then on.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Union

import numpy as np
import torch

from .errors import (ConnectionFailed, HtschedError, InvalidInput, NotFound, RateLimited,
                     Unprocessable)

__all__ = ["HTScheduler", "polyak_update", "ServiceOutageWarning"]

_COLUMNS = ("t", "key", "state", "s", "a", "r", "s_next", "phi_next")


class ServiceOutageWarning(RuntimeWarning):
    """Emitted once per outage: the service could not be reached; training goes on."""


def _is_outage(exc: BaseException) -> bool:
    if isinstance(exc, ConnectionFailed):
        return True
    if isinstance(exc, (TimeoutError, OSError)):
        return True
    if isinstance(exc, HtschedError):
        status = exc.status
        if status is None:
            return True
        if status >= 500 or isinstance(exc, (RateLimited, NotFound)):
            return True
    return False


def _params(x: Union[torch.nn.Module, Iterable[torch.Tensor]]) -> List[torch.Tensor]:
    if isinstance(x, torch.nn.Module):
        return list(x.parameters())
    return list(x)


def _float_buffers(x: Any) -> List[torch.Tensor]:
    if isinstance(x, torch.nn.Module):
        return [b for b in x.buffers() if torch.is_floating_point(b)]
    return []


@torch.no_grad()
def polyak_update(target: Union[torch.nn.Module, Iterable[torch.Tensor]],
                  online: Union[torch.nn.Module, Iterable[torch.Tensor]],
                  nu: float) -> None:
    """In place: ``target ← (1 − nu)·target + nu·online`` for every parameter (and, for
    modules, every floating-point buffer such as batch-norm statistics)."""
    tp, op = _params(target), _params(online)
    if len(tp) != len(op):
        raise ValueError(f"target has {len(tp)} parameters, online has {len(op)}")
    tp += _float_buffers(target)
    op += _float_buffers(online)
    if not tp:
        return
    nu = float(nu)
    if nu >= 1.0:
        for a, b in zip(tp, op):
            a.copy_(b)
        return
    if hasattr(torch, "_foreach_lerp_"):
        torch._foreach_lerp_(tp, op, nu)
    else:  # pragma: no cover - very old torch
        for a, b in zip(tp, op):
            a.lerp_(b, nu)


def _as_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


class HTScheduler:
    """Apply an htsched session's schedule (η, ν, λ) to a PyTorch training loop.

    Args:
        optimizer: the ``torch.optim.Optimizer`` whose param groups get η.
        session: an :class:`htsched.Session` (anything with ``post_transitions``,
            ``post_q_snapshot`` and ``schedule``), or ``None`` for a constant schedule (the base
            values; handy for a static baseline with the same training loop).
        mode: ``"multiplier"`` (η, ν, λ = the trainer's base × the schedule's multipliers) or
            ``"absolute"`` (the schedule's values as they are).
        polyak: where ν goes: a callable ``polyak(nu)``, or an object whose ``nu`` attribute is
            set. Its ``nu`` at construction is the base ν in multiplier mode (unless ``nu0``).
        regularizer: where λ goes: a callable ``regularizer(lam)``, or an object whose ``lam``
            (or ``weight``) attribute is set; likewise its value is the base λ.
        update_every: send the buffered transitions once at least this many are buffered (at a
            :meth:`step`). ``1`` sends whatever is buffered at every step.
        nu0, lambda0: the trainer's base ν and λ for multiplier mode.
        fetch_initial: read the session's current schedule at construction and apply it.
        max_backoff_exp: cap on the back-off exponent while the service is unreachable.
        apply: which of ``"eta"``, ``"nu"``, ``"lambda"`` follow the schedule; the others stay
            at their base (the optimizer's initial lr, ``nu0``, ``lambda0``).
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        session: Any,
        mode: str = "multiplier",
        polyak: Any = None,
        regularizer: Any = None,
        update_every: int = 1,
        *,
        nu0: Optional[float] = None,
        lambda0: Optional[float] = None,
        fetch_initial: bool = True,
        max_backoff_exp: int = 6,
        apply: Iterable[str] = ("eta", "nu", "lambda"),
    ) -> None:
        if mode not in ("multiplier", "absolute"):
            raise ValueError(f"mode must be 'multiplier' or 'absolute', got {mode!r}")
        self.apply = tuple(apply)
        bad = set(self.apply) - {"eta", "nu", "lambda"}
        if bad:
            raise ValueError(f"apply takes eta, nu, lambda; got {sorted(bad)}")
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise TypeError(f"{type(optimizer).__name__} is not an Optimizer")
        self.optimizer = optimizer
        self.session = session
        self.mode = mode
        self.polyak = polyak
        self.regularizer = regularizer
        self.update_every = max(1, int(update_every))
        self.max_backoff_exp = int(max_backoff_exp)
        for group in optimizer.param_groups:
            group.setdefault("initial_lr", group["lr"])
        self.base_lrs: List[float] = [float(g["initial_lr"]) for g in optimizer.param_groups]
        self._last_lr: List[float] = [float(g["lr"]) for g in optimizer.param_groups]
        if nu0 is None and polyak is not None and not callable(polyak):
            nu0 = getattr(polyak, "nu", None)
        if lambda0 is None and regularizer is not None and not callable(regularizer):
            lambda0 = getattr(regularizer, "lam", getattr(regularizer, "weight", None))
        self.nu0: Optional[float] = None if nu0 is None else float(nu0)
        self.lambda0: Optional[float] = None if lambda0 is None else float(lambda0)
        #: the Polyak rate and regulariser weight now in force (None until known)
        self.nu: Optional[float] = self.nu0
        self.lam: Optional[float] = self.lambda0
        #: the last schedule object received from the service (None before any)
        self.schedule: Optional[Dict[str, Any]] = None
        self.multipliers: Dict[str, float] = {"eta": 1.0, "nu": 1.0, "lambda": 1.0}
        self.version: Optional[int] = None
        self.last_epoch = 0          # step() calls
        self.t = 0                   # last trainer step observed or sent
        self.failures = 0            # failed requests
        self.outages = 0             # distinct outages (one warning each)
        self.dropped = 0             # transitions that could not be delivered
        self.sent = 0                # transitions delivered
        self.requests = 0            # successful requests
        self.trace: Dict[str, List[float]] = {
            "step": [], "version": [], "eta_mult": [], "nu_mult": [], "lambda_mult": []}
        self.combined_snapshots = True  # False once the server refused the `snapshot` field
        self._snapshot_weights = True   # False once q-snapshots refused `weights`
        self._in_outage = False
        self._consecutive = 0
        self._hold = 0  # transitions to buffer before the next attempt during an outage
        self._buf: Dict[str, list] = {}
        self._n = 0
        self._pending_snapshot: Any = None
        self._apply_values()
        if session is not None and fetch_initial:
            self._call(lambda: session.schedule(), n_transitions=0)

    # -- buffering ---------------------------------------------------------------------------

    def observe(self, *, r: float, phi_next: Any = None, key: Optional[int] = None,
                state: Any = None, a: Any = None, s: Optional[int] = None,
                s_next: Optional[int] = None, t: Optional[int] = None) -> None:
        """Buffer one transition (vector: ``phi_next`` with ``key`` or ``state``, and ``a``;
        tabular: ``s``, ``a``, ``s_next``). ``t`` defaults to the previous step + 1."""
        row = {"key": key, "state": state, "s": s, "a": a, "r": r, "s_next": s_next,
               "phi_next": phi_next}
        cols = {k: v for k, v in row.items() if v is not None}
        if t is None:
            t = self.t + 1
        cols["t"] = int(t)
        if self._n and set(cols) != set(self._buf):
            raise ValueError(f"transition has columns {sorted(cols)}, the buffered ones have "
                             f"{sorted(self._buf)}")
        if not self._n:
            self._buf = {k: [] for k in cols}
        for k, v in cols.items():
            self._buf[k].append(_as_numpy(v) if k in ("state", "phi_next") else v)
        self._n += 1
        self.t = max(self.t, int(t))

    def observe_batch(self, batch: Mapping[str, Any]) -> None:
        """Buffer a columnar batch (the columns of ``post_transitions``); ``t`` optional."""
        cols = {k: v for k, v in batch.items() if v is not None}
        unknown = set(cols) - set(_COLUMNS)
        if unknown:
            raise ValueError(f"unknown batch columns {sorted(unknown)}")
        n = len(cols["r"])
        if "t" not in cols:
            cols["t"] = np.arange(self.t + 1, self.t + 1 + n)
        if self._n and set(cols) != set(self._buf):
            raise ValueError(f"batch has columns {sorted(cols)}, the buffered ones have "
                             f"{sorted(self._buf)}")
        if not self._n:
            self._buf = {k: [] for k in cols}
        for k, v in cols.items():
            arr = _as_numpy(v)
            if len(arr) != n:
                raise ValueError(f"column {k} has {len(arr)} rows, r has {n}")
            self._buf[k].extend(list(arr))
        self._n += n
        if n:
            self.t = max(self.t, int(np.max(_as_numpy(cols["t"]))))

    @property
    def buffered(self) -> int:
        """Transitions observed and not yet sent."""
        return self._n

    def _take_batch(self) -> Dict[str, np.ndarray]:
        out: Dict[str, np.ndarray] = {}
        for k, v in self._buf.items():
            if k in ("state", "phi_next"):
                out[k] = np.asarray(np.stack([np.asarray(x, dtype=np.float64) for x in v]))
            elif k == "r":
                out[k] = np.asarray(v, dtype=np.float64)
            elif k == "a" and v and np.ndim(v[0]) > 0:
                out[k] = np.asarray(np.stack([np.asarray(x, dtype=np.float64) for x in v]))
            else:
                out[k] = np.asarray(v, dtype=np.int64)
        self._buf = {}
        self._n = 0
        return out

    # -- stepping ------------------------------------------------------------------------------

    def step(self, batch: Optional[Mapping[str, Any]] = None, snapshot: Any = None
             ) -> Optional[Dict[str, Any]]:
        """Advance one training step.

        ``batch`` (columns as for ``post_transitions``) is added to the buffer; once
        ``update_every`` transitions are buffered they are sent, with ``snapshot`` — a B×A Q
        array, ``{"q": ..., "weights": ...}``, or a callable ``snapshot(batch) -> either`` that
        is only called when something is sent (so a Q forward pass costs nothing otherwise).
        A non-callable snapshot given at a step that sends nothing is kept for the next send.
        The answered schedule is applied at once. Returns the new schedule, or ``None``.
        """
        self.last_epoch += 1
        if batch is not None:
            self.observe_batch(batch)
        if snapshot is not None:
            self._pending_snapshot = snapshot
        if self.session is None:
            self._buf, self._n = {}, 0
            return None
        if self._n < max(self.update_every, self._hold):
            return None
        return self.flush()

    def flush(self, snapshot: Any = None) -> Optional[Dict[str, Any]]:
        """Send whatever is buffered now (with ``snapshot`` or the pending one)."""
        if snapshot is not None:
            self._pending_snapshot = snapshot
        if self.session is None or (self._n == 0 and self._pending_snapshot is None):
            return None
        snap = self._pending_snapshot
        self._pending_snapshot = None
        if self._n == 0:
            if callable(snap):
                return None  # a callable snapshot describes a batch; there is none
            q, w = self._resolve_snapshot(snap, {})
            if q is None:
                return None
            return self._post_snapshot(q, self.t, w)
        batch = self._take_batch()
        n = len(batch["r"])
        q, w = self._resolve_snapshot(snap, batch) if snap is not None else (None, None)
        last_t = int(batch["t"][-1])
        if q is None:
            return self._call(lambda: self.session.post_transitions(**batch), n_transitions=n)
        if self.combined_snapshots:
            snap_obj = {"q": q} if w is None else {"q": q, "weights": w}
            try:
                return self._call(
                    lambda: self.session.post_transitions(**batch, snapshot=snap_obj),
                    n_transitions=n, reraise_422=True)
            except (Unprocessable, TypeError) as exc:
                # 422 naming `snapshot`: a server without the field; TypeError: a client
                # without the keyword. Either way: separate snapshots from now on.
                if isinstance(exc, Unprocessable) and not self._refuses_snapshot_field(exc):
                    raise
                self.combined_snapshots = False
        out = self._call(lambda: self.session.post_transitions(**batch), n_transitions=n)
        if out is None:
            return None
        return self._post_snapshot(q, last_t, w) or out

    def _post_snapshot(self, q: np.ndarray, t: int, w: Optional[np.ndarray]
                       ) -> Optional[Dict[str, Any]]:
        """``post_q_snapshot``; without the weights if this server (or client) refuses them."""
        if w is not None and self._snapshot_weights:
            try:
                return self._call(lambda: self.session.post_q_snapshot(q=q, t=t, weights=w),
                                  n_transitions=0)
            except (TypeError, Unprocessable) as exc:
                if isinstance(exc, Unprocessable) and "weight" not in (
                        (exc.field or "") + (exc.message or "")):
                    raise
                self._snapshot_weights = False
        return self._call(lambda: self.session.post_q_snapshot(q=q, t=t), n_transitions=0)

    @staticmethod
    def _refuses_snapshot_field(exc: HtschedError) -> bool:
        if isinstance(exc, InvalidInput):  # refused by the client itself, not by the server
            return False
        field = (exc.field or "")
        return field.startswith("snapshot") or "snapshot" in (exc.message or "")

    @staticmethod
    def _resolve_snapshot(snap: Any, batch: Mapping[str, np.ndarray]):
        if callable(snap):
            snap = snap(batch)
        if snap is None:
            return None, None
        if isinstance(snap, Mapping):
            q, w = snap.get("q"), snap.get("weights")
        else:
            q, w = snap, None
        q = _as_numpy(q).astype(np.float64)
        if q.ndim == 1:
            q = q[None, :]
        if q.size == 0 or not np.all(np.isfinite(q)) or np.max(np.abs(q)) > 1e100:
            return None, None  # a diverged learner's Q: the server would refuse it (422)
        return q, (None if w is None else _as_numpy(w).astype(np.float64))

    # -- calls and outages -------------------------------------------------------------------

    def _call(self, fn: Callable[[], Any], *, n_transitions: int,
              reraise_422: bool = False) -> Optional[Dict[str, Any]]:
        try:
            out = fn()
        except Exception as exc:  # noqa: BLE001 - classified below
            if reraise_422 and (isinstance(exc, TypeError) or (
                    isinstance(exc, Unprocessable) and self._refuses_snapshot_field(exc))):
                raise
            if not _is_outage(exc):
                raise
            self.failures += 1
            self.dropped += n_transitions
            self._consecutive += 1
            self._hold = self.update_every * 2 ** min(self._consecutive, self.max_backoff_exp)
            if not self._in_outage:
                self._in_outage = True
                self.outages += 1
                what = ("the session is gone" if isinstance(exc, NotFound)
                        else "the service is unreachable")
                warnings.warn(
                    f"htsched: {what} ({exc}); training continues at the last good schedule "
                    f"(eta multiplier {self.multipliers['eta']:.4g}) and retries with back-off",
                    ServiceOutageWarning, stacklevel=3)
            return None
        self.requests += 1
        self.sent += n_transitions
        self._in_outage = False
        self._consecutive = 0
        self._hold = 0
        sched = out.get("schedule", out) if isinstance(out, Mapping) else None
        if isinstance(sched, Mapping) and "multipliers" in sched:
            self._apply_schedule(sched)
            return dict(sched)
        return None

    # -- applying ----------------------------------------------------------------------------

    def _apply_schedule(self, sched: Mapping[str, Any]) -> None:
        m = sched.get("multipliers") or {}
        mult = {k: float(m.get(k, 1.0)) for k in ("eta", "nu", "lambda")}
        if not all(math.isfinite(v) for v in mult.values()):
            return  # never apply a non-finite schedule
        self.schedule = dict(sched)
        self.multipliers = mult
        self.version = sched.get("version")
        self._apply_values()
        tr = self.trace
        if tr["step"] and tr["step"][-1] == self.t:  # batch + snapshot at one step: one row
            for k in tr:
                tr[k].pop()
        tr["step"].append(self.t)
        tr["version"].append(self.version if self.version is not None else -1)
        tr["eta_mult"].append(mult["eta"])
        tr["nu_mult"].append(mult["nu"])
        tr["lambda_mult"].append(mult["lambda"])

    def _apply_values(self) -> None:
        s = self.schedule
        m = {k: (v if k in self.apply else 1.0) for k, v in self.multipliers.items()}
        if self.mode == "multiplier" or s is None or "eta" not in self.apply:
            lrs = [b * m["eta"] for b in self.base_lrs]
        else:
            lrs = [float(s["eta"])] * len(self.base_lrs)
        for group, lr in zip(self.optimizer.param_groups, lrs):
            group["lr"] = lr
        self._last_lr = list(lrs)
        absolute = self.mode == "absolute" and s is not None
        if self.nu0 is not None and (not absolute or "nu" not in self.apply):
            self.nu = self.nu0 * m["nu"]
        elif s is not None and s.get("nu") is not None and "nu" in self.apply:
            self.nu = float(s["nu"])
        if self.lambda0 is not None and (not absolute or "lambda" not in self.apply):
            self.lam = self.lambda0 * m["lambda"]
        elif s is not None and s.get("lambda") is not None and "lambda" in self.apply:
            self.lam = float(s["lambda"])
        if self.polyak is not None and self.nu is not None:
            if callable(self.polyak):
                self.polyak(self.nu)
            else:
                self.polyak.nu = self.nu
        if self.regularizer is not None and self.lam is not None:
            if callable(self.regularizer):
                self.regularizer(self.lam)
            elif hasattr(self.regularizer, "weight") and not hasattr(self.regularizer, "lam"):
                self.regularizer.weight = self.lam
            else:
                self.regularizer.lam = self.lam

    def polyak_update(self, target: Union[torch.nn.Module, Iterable[torch.Tensor]],
                      online: Union[torch.nn.Module, Iterable[torch.Tensor]]) -> None:
        """``target ← (1 − ν)·target + ν·online`` with the ν now in force."""
        if self.nu is None:
            raise RuntimeError("no Polyak rate known: pass nu0 (or a polyak object with nu), "
                               "or use absolute mode")
        polyak_update(target, online, self.nu)

    # -- the lr_scheduler protocol -----------------------------------------------------------

    def get_last_lr(self) -> List[float]:
        """The learning rate of each param group as last set."""
        return list(self._last_lr)

    _STATE = ("mode", "apply", "update_every", "max_backoff_exp", "base_lrs", "_last_lr", "nu0",
              "lambda0", "nu", "lam", "schedule", "multipliers", "version", "last_epoch", "t",
              "failures", "outages", "dropped", "sent", "requests", "trace",
              "combined_snapshots")

    def state_dict(self) -> Dict[str, Any]:
        """Everything but the optimizer, the session, the hooks and unsent transitions."""
        import copy
        return {k: copy.deepcopy(getattr(self, k)) for k in self._STATE}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` and re-apply the schedule to the optimizer and hooks."""
        import copy
        for k in self._STATE:
            if k in state_dict:
                setattr(self, k, copy.deepcopy(state_dict[k]))
        for group, base in zip(self.optimizer.param_groups, self.base_lrs):
            group["initial_lr"] = base
        self._apply_values()

    def __repr__(self) -> str:
        return (f"HTScheduler(mode={self.mode!r}, lr={self._last_lr}, nu={self.nu}, "
                f"lam={self.lam}, version={self.version}, failures={self.failures})")
