"""Talking to htsched through the Python client (`clients/python`, package `htsched`).

Everything that depends on the client or on the server's current shape lives here, so a change
of the wire (e.g. the snapshot carried inside the transitions batch) is a one-place edit:

* `session_config(cfg, task_cfg, method, base)` builds a session config from `evals/config.json`
  only (the common block, the task's overrides, the method's block, the base mapped to `eta0`,
  `depth0`, …, and, for methods with `bounds_factor`, eta_min/eta_max = eta0/f, eta0·f);
* `method_config(...)` is what a task receives as `method_cfg`; `create(url, method_cfg,
  features)` creates the session and turns a refused config ("preset not available") into
  `NotAvailable`;
* `send(sess, batch, q, weights)` posts a batch and the Q snapshot taken at its last step.
"""

from __future__ import annotations

import copy
import json
import math
import urllib.request
from typing import Any

import numpy as np

_CLIENTS: dict[str, Any] = {}
# How the server takes a snapshot: "inline" (snapshot= in the batch), "separate" (q-snapshots
# with weights), "separate_noweights" (q-snapshots without weights). Learned once per process.
_SNAPSHOT_MODE = {"mode": "inline"}


class NotAvailable(Exception):
    """The server refused the method's session config (e.g. a preset it does not have yet)."""


def client(url: str):
    from htsched import Client  # lazy: in-process parts need no client

    if url not in _CLIENTS:
        _CLIENTS[url] = Client(url, timeout=30.0)
    return _CLIENTS[url]


# SPEC §1.1 defaults used when a base has no explicit bounds to widen.
_PARAM_PAIRS = {"eta0": ("eta_min", "eta_max"), "nu0": ("nu_min", "nu_max")}


def session_config(cfg: dict, task_cfg: dict, method: str, base: dict, bounds_factor=None) -> dict:
    """The session config of `method` for a task and a base, from config.json only."""
    mcfg = cfg["methods"][method]
    sc = copy.deepcopy(cfg.get("common_session", {}))
    sc.update(copy.deepcopy(task_cfg.get("session_overrides", {})))
    sc.update(copy.deepcopy(mcfg.get("session", {})))
    base_map = cfg.get("base_to_session", {})
    for k, v in base.items():
        key = base_map.get(k)
        if key:
            sc[key] = v
    f = mcfg.get("bounds_factor") if bounds_factor is None else bounds_factor
    if f:
        for p0, (lo, hi) in _PARAM_PAIRS.items():
            if p0 in sc:
                sc.setdefault(lo, sc[p0] / f)
                sc.setdefault(hi, sc[p0] * f)
    return sc


def method_config(cfg: dict, task_cfg: dict, method: str, base: dict) -> dict:
    """What a task receives as `method_cfg`: the method's name, its ready session config (without
    `features`, which the task adds) and the retry rule for refused bounds."""
    mcfg = cfg["methods"][method]
    return {
        "method": method,
        "session_config": session_config(cfg, task_cfg, method, base),
        "retry_session_config": (
            session_config(cfg, task_cfg, method, base, bounds_factor=mcfg["retry_bounds_factor"])
            if mcfg.get("retry_bounds_factor") else None
        ),
        "apply": mcfg.get("apply", ["eta"]),
    }


def create(url: str, method_cfg: dict, features: dict | None):
    """Create the session of `method_cfg`; raise NotAvailable with the server's reason when the
    server refuses the config (a preset it does not have yet, a base outside its bounds).

    If the refusal names an eta/nu field and the method has `retry_bounds_factor`, retry once with
    eta_min/eta_max (nu likewise) = base/f, base·f.
    """
    from htsched import HtschedError

    def make(sc):
        sc = dict(sc)
        if features is not None:
            sc["features"] = features
        return client(url).create_session(config=sc)

    try:
        return make(method_cfg["session_config"])
    except HtschedError as e:
        status = getattr(e, "status", None)
        field = str(getattr(e, "field", "") or "")
        retry = method_cfg.get("retry_session_config")
        if status == 400 and retry and ("eta" in field or "nu" in field):
            try:
                return make(retry)
            except HtschedError as e2:
                if getattr(e2, "status", None) in (400, 422):
                    raise NotAvailable(_reason(e2)) from e2
                raise
        if status in (400, 422):
            raise NotAvailable(_reason(e)) from e
        raise


def _reason(e) -> str:
    msg = str(getattr(e, "message", "") or e)
    if "preset" in msg or "preset" in str(getattr(e, "field", "") or ""):
        return "n/a (preset not available): " + msg[:160]
    return "n/a (config refused): " + msg[:160]


def _is_unknown_field(e) -> bool:
    status = getattr(e, "status", None)
    if status not in (400, 422):
        return False
    text = (str(getattr(e, "message", "")) + " " + str(getattr(e, "field", ""))).lower()
    return any(w in text for w in ("unknown", "snapshot", "weights", "unexpected"))


def send(sess, batch: dict, q: np.ndarray, weights: np.ndarray) -> dict:
    """Post one batch (columns s, a, r, s_next, t) and the Q snapshot at its last step.

    `q` has one row per state sent, `weights` the visits of those states in the period. Returns
    the schedule dict. Tries the snapshot inside the batch first; if the server does not know that
    field (422 unknown field), posts the batch and then the snapshot separately (with weights, or
    without them if those are refused too). The mode that worked is kept for the process.
    """
    from htsched import HtschedError

    q = np.asarray(q, float)
    weights = np.asarray(weights, float)
    last_t = int(batch["t"][-1])
    mode = _SNAPSHOT_MODE["mode"]
    if mode == "inline":
        try:
            out = sess.post_transitions(
                **batch, snapshot={"q": q.tolist(), "weights": weights.tolist()}
            )
            return out["schedule"]
        except TypeError:  # client without the keyword
            _SNAPSHOT_MODE["mode"] = mode = "separate"
        except HtschedError as e:
            if not _is_unknown_field(e):
                raise
            _SNAPSHOT_MODE["mode"] = mode = "separate"
    out = sess.post_transitions(**batch)
    schedule = out["schedule"]
    if mode == "separate":
        try:
            return sess.post_q_snapshot(q=q, t=last_t, weights=weights)["schedule"]
        except TypeError:
            _SNAPSHOT_MODE["mode"] = mode = "separate_noweights"
        except HtschedError as e:
            if not _is_unknown_field(e):
                raise
            _SNAPSHOT_MODE["mode"] = mode = "separate_noweights"
    out2 = sess.post_q_snapshot(q=q, t=last_t)
    return out2.get("schedule", schedule)


def snapshot_mode() -> str:
    return _SNAPSHOT_MODE["mode"]


def history(sess) -> dict | None:
    """The session's per-tick history as a dict of lists: tick, applied, version, eta, nu, lambda,
    depth, budget, raw_{dr,dp,pl,curv,gap,kink} and smoothed_{pl,curv,kink} (NaN for null)."""
    try:
        return flatten_history(sess.history())
    except Exception:  # noqa: BLE001 - a run without history is still a run
        return None


def flatten_history(entries: list[dict]) -> dict:
    """Per-tick history entries (schedule objects + tick, applied) → dict of lists."""
    keys = ["tick", "applied", "eta", "nu", "lambda", "depth", "budget", "version"]
    out = {k: [] for k in keys}
    for name in ("dr", "dp", "pl", "curv", "gap", "kink"):
        out["raw_" + name] = []
    for name in ("pl", "curv", "kink"):
        out["smoothed_" + name] = []
    for e in entries:
        for k in keys:
            v = e.get(k)
            out[k].append(float(v) if isinstance(v, (int, float, bool)) and v is not None else math.nan)
        prox = e.get("proxies") or {}
        for name in ("dr", "dp", "pl", "curv", "gap", "kink"):
            v = (prox.get("raw") or {}).get(name)
            out["raw_" + name].append(math.nan if v is None else float(v))
        for name in ("pl", "curv", "kink"):
            v = (prox.get("smoothed") or {}).get(name)
            out["smoothed_" + name].append(math.nan if v is None else float(v))
        # The tracking signal (docs/tracking.md), reported under every preset.
        drift = prox.get("drift") or {}
        for key, name in (("raw_drift_z", "z"), ("smoothed_drift_z", "smoothed_z"),
                          ("drift_detected", "detected"), ("drift_q_ratio", "q_ratio"),
                          ("drift_q_ratio_upper", "q_ratio_upper"),
                          ("drift_smoothed_ratio", "smoothed_ratio"),
                          ("drift_smoothed_q_ratio_upper", "smoothed_q_ratio_upper"),
                          ("drift_z_transition", "z_transition"), ("drift_z_reward", "z_reward"),
                          ("drift_smoothed_noise_ratio", "smoothed_noise_ratio"),
                          ("drift_noise_multiplier", "noise_multiplier")):
            v = drift.get(name)
            out.setdefault(key, []).append(math.nan if v is None else float(v))
    return out


def server_version(url: str) -> dict:
    info: dict[str, Any] = {"url": url}
    for path in ("/healthz", "/v1/openapi.json"):
        try:
            with urllib.request.urlopen(url + path, timeout=5) as resp:
                body = json.loads(resp.read().decode())
            if path == "/healthz":
                info["healthz"] = body
            else:
                info["openapi_version"] = (body.get("info") or {}).get("version")
        except Exception as e:  # noqa: BLE001
            info[path] = f"unavailable: {e}"
    return info
