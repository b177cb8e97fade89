"""Schedule, long-poll, Server-Sent Events and history, against the real server."""

from __future__ import annotations

import threading
import time

import numpy as np

import htsched
from conftest import drift_batch

SCHEDULE_KEYS = {
    "version", "step", "next_tick", "eta", "nu", "lambda", "depth", "budget", "multipliers",
    "proxies", "geometric_load", "regime", "warming_up", "gap_age",
}


def stationary_then_drift(s: htsched.Session) -> None:
    """40 stationary steps (no update: every proxy stays 0), then 20 drifting ones."""
    out = s.post_transitions(**drift_batch(0, 40, 0.0))
    assert out["schedule"]["version"] == 0, "a stationary stream must not change the schedule"


def test_schedule_has_the_contract_fields(new_session):
    s = new_session()
    schedule = s.schedule()
    assert set(schedule) >= SCHEDULE_KEYS
    assert schedule["version"] == 0 and schedule["step"] == 0 and schedule["next_tick"] == 10
    assert set(schedule["proxies"]) >= {"raw", "smoothed"}


def test_drift_changes_the_schedule(new_session):
    s = new_session()
    stationary_then_drift(s)
    out = s.post_transitions(**drift_batch(40, 20, 1.0))
    assert out["updates"] >= 1
    schedule = s.schedule()
    assert schedule["version"] >= 1 and schedule["step"] == 60
    assert schedule["proxies"]["smoothed"]["pl"] > 0
    assert schedule["eta"] < s.config["eta0"]  # the paper's η falls with drift


def test_long_poll_returns_when_a_batch_changes_the_schedule(client, new_session):
    s = new_session()
    stationary_then_drift(s)

    def later():
        time.sleep(0.3)
        client.session(s.id).post_transitions(**drift_batch(40, 20, 1.0))

    thread = threading.Thread(target=later)
    started = time.monotonic()
    thread.start()
    schedule = s.schedule(after_version=0, wait_ms=20_000)
    elapsed = time.monotonic() - started
    thread.join()
    assert schedule["version"] >= 1
    assert 0.25 <= elapsed < 10, elapsed
    assert schedule["step"] == 60


def test_long_poll_times_out_with_the_current_schedule(new_session):
    s = new_session()
    started = time.monotonic()
    schedule = s.schedule(after_version=0, wait_ms=300)
    elapsed = time.monotonic() - started
    assert schedule["version"] == 0
    assert 0.25 <= elapsed < 5, elapsed


def test_long_poll_answers_at_once_when_the_version_is_already_newer(new_session):
    s = new_session()
    stationary_then_drift(s)
    s.post_transitions(**drift_batch(40, 20, 1.0))
    started = time.monotonic()
    assert s.schedule(after_version=0, wait_ms=20_000)["version"] >= 1
    assert time.monotonic() - started < 2


def test_follow_yields_the_current_schedule_then_updates_and_ends_on_delete(client, new_session):
    s = new_session()
    stationary_then_drift(s)
    events = s.follow(timeout=20)
    first = next(events)
    assert first["version"] == 0 and set(first) >= SCHEDULE_KEYS
    # one tick per batch, so every update is an event
    for start in range(40, 80, 10):
        s.post_transitions(**drift_batch(start, 10, 1.0 + start / 40))
    second = next(events)
    assert second["version"] >= 1
    target = s.schedule()["version"]
    versions = [second["version"]]
    while versions[-1] < target:
        versions.append(next(events)["version"])
    assert versions == sorted(set(versions)), "versions are strictly increasing"
    started = time.monotonic()
    s.delete()
    assert list(events) == []  # the stream ends when the session is deleted
    assert time.monotonic() - started < 5


def test_follow_stops_quietly_at_its_timeout(new_session):
    s = new_session()
    started = time.monotonic()
    got = list(s.follow(timeout=0.5))
    assert [e["version"] for e in got] == [0]
    assert 0.4 <= time.monotonic() - started < 3


def test_history_arrays_have_one_element_per_tick_and_nan_for_null(new_session):
    s = new_session()
    empty = s.history_arrays()
    assert empty["tick"].shape == (0,) and empty["tick"].dtype == np.int64
    assert empty["raw_gap"].dtype == np.float64
    stationary_then_drift(s)
    s.post_transitions(**drift_batch(40, 30, 1.0))
    entries = s.history()
    arrays = s.history_arrays()
    n = len(entries)
    assert n == 7  # ticks 10, 20, ..., 70
    for name in (
        "tick", "applied", "version", "eta", "nu", "lambda", "depth", "budget", "pl", "curv",
        "kink", "raw_pl", "raw_curv", "raw_dr", "raw_dp", "raw_gap", "geometric_load",
        "step", "multiplier_eta", "raw_kink", "warming_up", "gap_age", "regime",
    ):
        assert arrays[name].shape == (n,), name
    assert arrays["tick"].tolist() == [10, 20, 30, 40, 50, 60, 70]
    assert arrays["tick"].dtype == np.int64 and arrays["applied"].dtype == bool
    assert arrays["applied"].tolist() == [e["applied"] for e in entries]
    assert arrays["version"].tolist() == [e["version"] for e in entries]
    # raw proxies are null before two full windows (40 steps): NaN there, numbers after
    raw_pl = [e["proxies"]["raw"]["pl"] for e in entries]
    for got, want in zip(arrays["raw_pl"], raw_pl):
        assert (np.isnan(got) and want is None) or got == want
    assert np.isnan(arrays["raw_pl"][0]) and not np.isnan(arrays["raw_pl"][-1])
    assert np.all(np.isnan(arrays["raw_gap"]))  # no snapshot was sent
    assert np.all(np.isnan(arrays["gap_age"]))
    smoothed = np.array([e["proxies"]["smoothed"]["pl"] for e in entries])
    assert np.array_equal(arrays["pl"], smoothed)
    assert arrays["pl"][-1] > 0
    assert arrays["eta"].tolist() == [e["eta"] for e in entries]
    assert arrays["regime"].tolist() == [e["regime"] for e in entries]


def test_history_csv_has_the_documented_header(new_session):
    s = new_session()
    s.post_transitions(**drift_batch(0, 20, 0.0))
    lines = s.history_csv().splitlines()
    assert lines[0].startswith("tick,applied,version,step,next_tick,eta")
    assert len(lines) == 3


def test_history_arrays_take_in_fields_a_newer_server_adds():
    from htsched.client import history_to_arrays

    entry = {
        "tick": 10, "applied": True, "version": 1, "step": 10, "next_tick": 20, "eta": 1.0,
        "nu": 1.0, "lambda": 1.0, "depth": 8, "budget": 64,
        "multipliers": {"eta": 1.0, "nu": 1.0, "lambda": 1.0},
        "proxies": {
            "raw": {"dr": None, "dp": None, "pl": None, "curv": None, "gap": 0.5, "kink": 0.0},
            "smoothed": {"pl": 0.0, "curv": 0.0, "kink": 0.0},
            "drift": {"signal": 0.25, "active": False, "label": "x"},
        },
        "geometric_load": 0.0, "regime": "stationary", "warming_up": False, "gap_age": 3,
    }
    arrays = history_to_arrays([entry, dict(entry, tick=20)])
    assert arrays["tick"].tolist() == [10, 20]
    assert arrays["drift_signal"].tolist() == [0.25, 0.25]
    assert arrays["drift_active"].dtype == bool
    assert "drift_label" not in arrays
    assert arrays["raw_gap"].tolist() == [0.5, 0.5] and arrays["gap_age"].tolist() == [3.0, 3.0]
    assert np.isnan(arrays["raw_pl"]).all()
