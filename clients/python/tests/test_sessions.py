"""Sessions against the real server: create, list, get, delete, and their refusals."""

from __future__ import annotations

import numpy as np
import pytest

import htsched
from conftest import SMALL_CONFIG


def test_create_returns_the_resolved_config_and_base_schedule(client, new_session):
    s = new_session(labels={"env": "ring"})
    assert isinstance(s, htsched.Session)
    assert s.created is not None and s.created["id"] == s.id
    assert set(s.created) >= {"id", "config", "labels", "schedule"}
    # the resolved config has our fields and the server's defaults for the rest
    assert s.config["w1"] == 20 and s.config["h"] == 10 and s.config["hysteresis"] == 1e-6
    assert "eta0" in s.config
    assert s.created["labels"] == {"env": "ring"}
    assert s.created["schedule"]["version"] == 0


def test_create_without_arguments_lets_the_server_pick_the_id(client):
    s = client.create_session()
    try:
        assert s.id
        assert s.config["w1"] == 5000  # the SPEC default
    finally:
        s.delete()


def test_list_get_and_delete(client, new_session):
    a = new_session()
    b = new_session()
    listed = {row["id"]: row for row in client.list_sessions()}
    assert a.id in listed and b.id in listed
    assert set(listed[a.id]) >= {"id", "step", "regime", "version", "last_activity_ms"}
    detail = client.get_session(a.id)
    assert detail["id"] == a.id and detail["transitions_total"] == 0
    assert a.detail()["config"] == a.config
    a.delete()
    assert a.id not in {row["id"] for row in client.list_sessions()}
    with pytest.raises(htsched.NotFound) as info:
        a.detail()
    assert info.value.status == 404 and info.value.code == "session_not_found"
    with pytest.raises(htsched.NotFound):
        a.delete()


def test_a_handle_makes_no_request_and_fetches_the_config_lazily(client, new_session):
    made = new_session()
    handle = client.session(made.id)
    assert handle.created is None
    assert handle == made
    assert handle.config == made.config
    ghost = client.session("no-such-session")  # no request yet, so no error
    with pytest.raises(htsched.NotFound):
        _ = ghost.config


def test_duplicate_id_is_a_409_conflict(client, new_session):
    s = new_session()
    with pytest.raises(htsched.Conflict) as info:
        client.create_session(id=s.id)
    assert info.value.status == 409
    assert info.value.code == "session_exists"
    assert isinstance(info.value.body, dict) and "error" in info.value.body


def test_a_bad_config_is_a_400_naming_the_field(client):
    with pytest.raises(htsched.BadRequest) as info:
        client.create_session(config={"w1": 20, "w2": 45, "h": 10})
    e = info.value
    assert e.status == 400 and e.code == "invalid_config"
    assert e.field is not None and e.field.endswith("w2")
    with pytest.raises(htsched.BadRequest) as info:
        client.create_session(config={"w1": 20, "no_such_field": 1})
    assert "no_such_field" in (info.value.field or "") + info.value.message


def test_unknown_session_is_a_404_on_every_route(client):
    ghost = client.session("never-created")
    for call in (
        ghost.detail,
        ghost.schedule,
        ghost.history,
        lambda: ghost.post_transitions(s=[0], a=[0], r=[0.0], s_next=[0]),
        lambda: ghost.post_q_snapshot([[1.0, 0.0]]),
        lambda: ghost.stream_transitions([{"s": 0, "a": 0, "r": 0.0, "s_next": 0}]),
        lambda: next(ghost.follow(timeout=2)),
    ):
        with pytest.raises(htsched.NotFound) as info:
            call()
        assert info.value.status == 404


def test_ragged_columns_are_a_422_naming_the_column(new_session):
    s = new_session()
    with pytest.raises(htsched.Unprocessable) as info:
        s.post_transitions(s=[0, 1, 2], a=[0, 1], r=[0.0, 1.0, 2.0], s_next=[1, 2, 0])
    e = info.value
    assert e.status == 422 and e.code == "invalid_input" and e.field == "a"
    assert s.detail()["transitions_total"] == 0  # a refused batch changes nothing


def test_a_wrong_type_is_a_422_naming_the_element(new_session):
    s = new_session()
    with pytest.raises(htsched.Unprocessable) as info:
        s.post_transitions(s=[0, 1], a=[0, 1], r=[0.0, 1.0], s_next=[1.5, 2.5])
    assert info.value.field == "s_next[0]" and info.value.code == "invalid_json"


def test_a_step_below_the_sessions_step_is_a_409_naming_t(new_session):
    s = new_session()
    s.post_transitions(t=[5, 6], s=[0, 1], a=[0, 1], r=[0.0, 0.0], s_next=[1, 0])
    with pytest.raises(htsched.Conflict) as info:
        s.post_transitions(t=[3], s=[0], a=[0], r=[0.0], s_next=[1])
    assert info.value.code == "step_conflict" and info.value.field == "t[0]"


def test_non_finite_values_are_refused_before_sending(new_session):
    s = new_session()
    with pytest.raises(htsched.InvalidInput) as info:
        s.post_transitions(s=[0, 1], a=[0, 1], r=np.array([0.0, np.nan]), s_next=[1, 0])
    e = info.value
    assert isinstance(e, htsched.Unprocessable) and isinstance(e, ValueError)
    assert e.field == "r[1]" and e.status == 422 and e.body is None
    assert s.detail()["transitions_total"] == 0


def test_unsupported_media_type_maps_to_415(client, new_session):
    # The client always sends the right content type, so go through its transport.
    s = new_session()
    with pytest.raises(htsched.UnsupportedMediaType) as info:
        client._transport.request(
            "POST", f"/v1/sessions/{s.id}/transitions", body=b"{}", content_type="text/plain"
        )
    assert info.value.status == 415 and info.value.code == "unsupported_media_type"


def test_malformed_json_maps_to_400(client, new_session):
    s = new_session()
    with pytest.raises(htsched.BadRequest) as info:
        client._transport.request("POST", f"/v1/sessions/{s.id}/transitions", body=b"{")
    assert info.value.code == "malformed_json"


def test_ops_routes(client):
    assert client.healthz()["status"] == "ok"
    assert client.readyz()["status"] == "ready"
    doc = client.openapi()
    assert "/v1/sessions/{id}/transitions" in doc["paths"]
    text = client.metrics()
    assert "htsched_http_requests_total" in text


def test_metrics_carry_the_sessions_series(client, new_session):
    s = new_session()
    s.post_transitions(s=[0, 1], a=[0, 1], r=[0.5, 0.5], s_next=[1, 0])
    assert f'htsched_transitions_total{{session="{s.id}"}} 2' in client.metrics()


def test_small_config_is_the_briefs(new_session):
    assert new_session().config["min_samples"] == SMALL_CONFIG["min_samples"]


def test_resending_an_applied_batch_with_explicit_steps_is_refused(new_session):
    # The recovery the docs give after a ConnectionFailed(sent=True): resend with the same `t`.
    s = new_session()
    steps = np.arange(1, 11)
    batch = dict(t=steps, s=steps % 3, a=steps % 2, r=np.zeros(10), s_next=(steps + 1) % 3)
    s.post_transitions(**batch)
    with pytest.raises(htsched.Conflict) as info:
        s.post_transitions(**batch)
    assert info.value.code == "step_conflict" and info.value.field == "t[0]"
    assert s.detail()["transitions_total"] == 10
