"""Transitions (columnar and NDJSON) and Q snapshots, against the real server and a capture."""

from __future__ import annotations

import json
import threading
import time
import warnings

import numpy as np
import pytest

import htsched
from conftest import drift_batch, skip_if_unknown_field

Q = np.array([[1.0, 0.5], [2.0, 1.99], [0.3, 0.1]])


# -- columnar batches -------------------------------------------------------------------------


def test_a_numpy_batch_is_applied_whole(new_session):
    s = new_session()
    rng = np.random.default_rng(0)
    n = 1000
    out = s.post_transitions(
        s=rng.integers(0, 10, n),
        a=rng.integers(0, 2, n).astype(np.int32),
        r=rng.normal(size=n).astype(np.float32),
        s_next=rng.integers(0, 10, n),
    )
    assert out["accepted"] == n and out["step"] == n
    assert out["ticks"] == n // 10 and out["updates"] + out["holds"] == out["ticks"]
    assert out["schedule"]["step"] == n
    assert s.detail()["transitions_total"] == n


def test_explicit_steps_and_lists_work_too(new_session):
    s = new_session()
    out = s.post_transitions(t=[10, 11, 13], s=[0, 1, 2], a=[1, 0, 1], r=[0, 1, 2], s_next=[1, 2, 0])
    assert out["accepted"] == 3 and out["step"] == 13


def test_a_vector_session_takes_phi_next_and_keys(new_session):
    s = new_session({"w1": 20, "w2": 40, "h": 10, "features": {"vector": {"dim": 3}}})
    phi = np.arange(12, dtype=np.float64).reshape(4, 3) / 10
    out = s.post_transitions(key=np.array([1, 2, 1, 2]), a=[0, 1, 0, 1], r=np.ones(4), phi_next=phi)
    assert out["accepted"] == 4
    with pytest.raises(htsched.Unprocessable) as info:
        s.post_transitions(key=[1], a=[0], r=[0.0], phi_next=[[0.1, 0.2]])
    assert info.value.field is not None and info.value.field.startswith("phi_next")


def test_ints_go_as_ints_floats_as_floats_and_none_is_omitted(fake_server):
    srv = fake_server([(200, {}, {"accepted": 3})])
    c = htsched.Client(srv.url, retries=0)
    c.session("x").post_transitions(
        s=np.array([0, 1, 2], dtype=np.uint8),
        a=np.array([1.0, 0.0, 1.0]),  # integral floats are actions: sent as ints
        r=np.array([0, 1, 2]),  # integer rewards are sent as floats
        s_next=[np.int64(1), np.int64(2), np.int64(0)],
    )
    method, path, headers, raw = srv.requests[0]
    assert (method, path) == ("POST", "/v1/sessions/x/transitions")
    assert headers["Content-Type"] == "application/json"
    assert raw == b'{"s":[0,1,2],"a":[1,0,1],"r":[0.0,1.0,2.0],"s_next":[1,2,0]}'


def test_floats_round_trip_exactly(fake_server):
    srv = fake_server([(200, {}, {"accepted": 3})])
    r = np.array([0.1, 1 / 3, 2.0**-1074, 1e308], dtype=np.float64)
    htsched.Client(srv.url).session("x").post_transitions(s=[0] * 4, a=[0] * 4, r=r, s_next=[0] * 4)
    sent = json.loads(srv.requests[0][3])["r"]
    assert np.array_equal(np.array(sent), r)


# -- NDJSON streams ---------------------------------------------------------------------------


def test_a_stream_of_single_transitions_and_batches(new_session):
    s = new_session()

    def items():
        for i in range(50):
            yield {"s": np.int64(i % 3), "a": i % 2, "r": np.float32(0.5), "s_next": (i + 1) % 3}
        yield drift_batch(50, 30, 1.0)  # a columnar batch line, with numpy columns

    out = s.stream_transitions(items(), chunk_lines=7)
    assert out["accepted"] == 80 and out["lines"] == 51 and out["step"] == 80
    assert out["ticks"] == 8
    assert s.detail()["transitions_total"] == 80


def test_a_stream_is_applied_while_it_is_still_being_sent(client, new_session):
    s = new_session()
    seen = []

    def items():
        for i in range(20):
            yield {"s": i % 3, "a": 0, "r": 0.0, "s_next": 0}
        # the first 20 lines went out as two chunks of 10: the server applies them now
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            total = client.get_session(s.id)["transitions_total"]
            if total >= 20:
                break
            time.sleep(0.01)
        seen.append(total)
        yield {"s": 0, "a": 0, "r": 0.0, "s_next": 0}

    out = s.stream_transitions(items(), chunk_lines=10)
    assert seen == [20]
    assert out["accepted"] == 21


def test_a_bad_line_ends_the_stream_and_says_what_was_applied(new_session):
    s = new_session()
    good = {"s": 0, "a": 0, "r": 0.0, "s_next": 1}
    bad = {"s": 0, "a": 0, "r": "oops", "s_next": 1}
    with pytest.raises(htsched.Unprocessable) as info:
        s.stream_transitions([good] * 4 + [bad] + [good] * 100, chunk_lines=2)
    e = info.value
    assert e.line == 5 and e.applied_lines == 4 and e.applied_transitions == 4
    assert e.field == "r[0]"
    assert s.detail()["transitions_total"] == 4  # the lines before it stay applied


def test_a_stream_is_chunked_ndjson_on_the_wire(fake_server):
    srv = fake_server([(200, {}, {"accepted": 3, "lines": 3})])
    htsched.Client(srv.url).session("x").stream_transitions(
        [{"s": 0, "a": 0, "r": 1, "s_next": 1}, {"s": [1, 2], "a": [0, 0], "r": [1, 2], "s_next": [0, 0]}],
        chunk_lines=1,
    )
    _, _, headers, body = srv.requests[0]
    assert headers["Content-Type"] == "application/x-ndjson"
    assert headers["Transfer-Encoding"] == "chunked"
    lines = body.decode().splitlines()
    assert [json.loads(line) for line in lines] == [
        {"s": 0, "a": 0, "r": 1.0, "s_next": 1},
        {"s": [1, 2], "a": [0, 0], "r": [1.0, 2.0], "s_next": [0, 0]},
    ]


# -- Q snapshots -------------------------------------------------------------------------------


def test_a_q_snapshot_gives_the_gap(new_session):
    s = new_session()
    out = s.post_q_snapshot(Q)
    assert out["gap"] == pytest.approx(0.01)
    assert out["kink"] is True or out["kink"] is False
    assert "schedule" in out
    out = s.post_q_snapshot(candidates=[[1.0, 0.2, 0.1], [3.0, 2.0]])
    assert out["gap"] == pytest.approx(0.8)
    assert s.detail()["snapshots_total"] == 2


def test_a_diverged_snapshot_is_refused_or_skipped(new_session):
    s = new_session()
    with pytest.raises(htsched.InvalidInput) as info:
        s.post_q_snapshot(np.array([[1.0, np.inf], [0.0, 1.0]]))
    assert info.value.field == "q[0][1]" and info.value.code == "invalid_input"
    with pytest.raises(htsched.InvalidInput) as info:
        s.post_q_snapshot(candidates=[[1.0], [0.0, -1e101]])
    assert info.value.field == "candidates[1][1]"
    with pytest.warns(UserWarning, match="1e\\+101|exceeds"):
        assert s.post_q_snapshot([[1e101, 0.0]], on_invalid="skip") is None
    assert s.detail()["snapshots_total"] == 0
    with pytest.raises(ValueError):
        s.post_q_snapshot(Q, on_invalid="ignore")


def test_the_servers_own_divergence_limit_matches_the_clients(client, new_session):
    s = new_session()
    with pytest.raises(htsched.Unprocessable) as info:
        client._transport.request(
            "POST", f"/v1/sessions/{s.id}/q-snapshots", body=b'{"q": [[1e101, 0.0]]}'
        )
    assert info.value.field == "q[0][0]"
    assert s.post_q_snapshot([[1e100, 0.0]])["gap"] == 1e100


def test_a_skipped_snapshot_leaves_the_batch_to_be_sent(new_session):
    s = new_session()
    with pytest.warns(UserWarning, match="snapshot"):
        out = s.post_transitions(
            **drift_batch(0, 10, 0.0), snapshot={"q": [[np.nan, 1.0]]}, on_invalid="skip"
        )
    assert out["accepted"] == 10 and "snapshot" not in out
    with pytest.raises(htsched.InvalidInput) as info:
        s.post_transitions(**drift_batch(10, 10, 0.0), snapshot={"q": [[np.nan, 1.0]]})
    assert info.value.field == "snapshot.q[0][0]"
    assert s.detail()["transitions_total"] == 10


def test_the_snapshot_field_is_sent_in_the_body(fake_server):
    srv = fake_server([(200, {}, {"accepted": 2, "snapshot": {"gap": 0.5, "kink": False, "tick": 10}})])
    s = htsched.Client(srv.url).session("x")
    out = s.post_transitions(
        s=[0, 1], a=[0, 1], r=[0.0, 0.0], s_next=[1, 0],
        snapshot={"q": np.array([[1.0, 0.5]], dtype=np.float32), "weights": np.array([2])},
    )
    assert out["snapshot"]["tick"] == 10
    s.post_q_snapshot(candidates=[[1.0, 0.5], [2.0]], t=7, weights=[1, 3])
    first, second = srv.bodies()
    assert first["snapshot"] == {"q": [[1.0, 0.5]], "weights": [2.0]}
    assert second == {"t": 7, "candidates": [[1.0, 0.5], [2.0]], "weights": [1.0, 3.0]}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s.post_transitions(s=[0], a=[0], r=[0.0], s_next=[0])  # no snapshot, no warning
    assert "snapshot" not in srv.bodies()[2]


# -- the server's new snapshot fields (skipped until the server has them) -----------------------


def test_a_batch_carries_its_q_snapshot(new_session):
    s = new_session()
    try:
        out = s.post_transitions(**drift_batch(0, 25, 0.0), snapshot={"q": Q})
    except htsched.Unprocessable as e:
        skip_if_unknown_field(e, "snapshot")
        raise
    assert out["accepted"] == 25
    snap = out["snapshot"]
    assert set(snap) >= {"gap", "kink", "tick"}
    assert snap["gap"] == pytest.approx(0.01)
    assert snap["tick"] == 30  # the tick at the batch's last step (25) is 30 with h = 10
    assert s.detail()["snapshots_total"] == 1


def test_a_batch_snapshot_with_weights_and_candidates(new_session):
    s = new_session()
    try:
        out = s.post_transitions(
            **drift_batch(0, 10, 0.0),
            snapshot={"candidates": [[1.0, 0.5, 0.0], [2.0, 1.0]], "weights": [1.0, 3.0]},
        )
    except htsched.Unprocessable as e:
        skip_if_unknown_field(e, "snapshot")
        skip_if_unknown_field(e, "weights")
        raise
    assert set(out["snapshot"]) >= {"gap", "kink", "tick"}
    assert s.detail()["snapshots_total"] == 1


def test_a_q_snapshot_with_weights_answers_its_tick(new_session):
    s = new_session()
    s.post_transitions(**drift_batch(0, 15, 0.0))
    try:
        out = s.post_q_snapshot(Q, weights=[1.0, 1.0, 2.0])
    except htsched.Unprocessable as e:
        skip_if_unknown_field(e, "weights")
        raise
    assert out["tick"] == 20
    assert "gap" in out and "schedule" in out


def test_a_bad_batch_snapshot_refuses_the_batch_whole(new_session):
    s = new_session()
    try:
        s.post_transitions(**drift_batch(0, 5, 0.0), snapshot={"q": [[1.0, 0.5]]})
    except htsched.Unprocessable as e:
        skip_if_unknown_field(e, "snapshot")
        raise
    before = s.detail()["transitions_total"]
    with pytest.raises(htsched.Unprocessable) as info:
        s.post_transitions(**drift_batch(5, 5, 0.0), snapshot={"q": [[1.0, 0.5], [1.0]]})
    assert info.value.field is not None and "q" in info.value.field
    assert s.detail()["transitions_total"] == before


def test_posting_from_a_second_thread_is_safe(client, new_session):
    s = new_session()
    errors = []

    def post(offset):
        try:
            for _ in range(5):
                client.session(s.id).post_transitions(s=[offset], a=[0], r=[0.0], s_next=[0])
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=post, args=(i,)) for i in range(3)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors
    assert s.detail()["transitions_total"] == 15


def test_a_stream_line_can_carry_a_snapshot(fake_server):
    srv = fake_server([(200, {}, {"accepted": 2, "lines": 2})])
    s = htsched.Client(srv.url).session("x")
    with pytest.warns(UserWarning, match="snapshot"):
        s.stream_transitions(
            [
                {"s": 0, "a": 0, "r": 1.0, "s_next": 1, "snapshot": {"q": np.array([[1.0, 0.5]])}},
                {"s": 1, "a": 0, "r": 1.0, "s_next": 0, "snapshot": {"q": [[np.nan, 0.5]]}},
            ],
            on_invalid="skip",
        )
    lines = [json.loads(line) for line in srv.requests[0][3].decode().splitlines()]
    assert lines[0]["snapshot"] == {"q": [[1.0, 0.5]]}
    assert "snapshot" not in lines[1] and lines[1]["s"] == 1


def test_a_stream_line_snapshot_on_the_real_server(new_session):
    s = new_session()
    items = [{"s": i % 3, "a": 0, "r": 0.0, "s_next": 0} for i in range(14)]
    items.append({"s": 0, "a": 0, "r": 0.0, "s_next": 0, "snapshot": {"q": Q}})
    try:
        out = s.stream_transitions(items)
    except htsched.Unprocessable as e:
        skip_if_unknown_field(e, "snapshot")
        raise
    assert out["accepted"] == 15
    assert s.detail()["snapshots_total"] == 1
