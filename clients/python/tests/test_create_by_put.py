"""Creating a session by ``PUT /v1/sessions/{id}`` (the form a sharding proxy can route)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import htsched
from conftest import SMALL_CONFIG


def _fresh_id(tag: str) -> str:
    return f"put-{tag}-{np.random.randint(1 << 30)}"


def test_an_id_makes_the_client_create_by_put_with_the_id_in_the_path(fake_server):
    answer = {"id": "run/1", "config": {"w1": 20}, "labels": {}, "schedule": {"version": 0}}
    srv = fake_server([(201, {}, answer)])
    c = htsched.Client(srv.url, retries=0)
    s = c.create_session(config={"w1": 20}, id="run/1", labels={"env": "x"})
    assert s.id == "run/1" and s.created == answer
    method, path, headers, body = srv.requests[0]
    assert method == "PUT"
    assert path == "/v1/sessions/run%2F1", "the id is one quoted path segment"
    assert headers["Content-Type"] == "application/json"
    assert json.loads(body) == {"config": {"w1": 20}, "labels": {"env": "x"}}, "no id in the body"


def test_without_an_id_or_with_put_false_the_client_posts(fake_server):
    srv = fake_server([(201, {}, {"id": "server-made", "config": {}, "labels": {}})])
    c = htsched.Client(srv.url, retries=0)
    c.create_session()
    c.create_session(id="in-body", put=False)
    (m1, p1, _, b1), (m2, p2, _, b2) = srv.requests
    assert (m1, p1, json.loads(b1)) == ("POST", "/v1/sessions", {})
    assert (m2, p2, json.loads(b2)) == ("POST", "/v1/sessions", {"id": "in-body"})


def test_put_true_needs_an_id():
    c = htsched.Client("http://127.0.0.1:9", retries=0)
    with pytest.raises(ValueError, match="needs an id"):
        c.create_session(put=True)


def test_a_put_creation_is_not_resent_after_the_connection_dropped(drop_server):
    c = htsched.Client(drop_server.url, retries=3, backoff=0.001, timeout=5.0)
    with pytest.raises(htsched.ConnectionFailed):
        c.create_session(id="once")
    assert len(drop_server.requests) == 1, "a creation that may have been applied is never resent"
    assert drop_server.requests[0].startswith(b"PUT /v1/sessions/once ")


def test_against_the_server_put_and_post_create_the_same_session(client):
    sid = _fresh_id("same")
    s = client.create_session(config=SMALL_CONFIG, id=sid, labels={"env": "ring"})
    other = client.create_session(config=SMALL_CONFIG, id=sid + "-post", put=False)
    try:
        assert s.id == sid and s.created is not None
        assert s.created["labels"] == {"env": "ring"}
        assert s.config == other.config
        assert s.created["schedule"] == other.created["schedule"]
        assert client.get_session(sid)["config"] == s.config
        with pytest.raises(htsched.Conflict) as info:
            client.create_session(id=sid)
        assert info.value.status == 409 and info.value.code == "session_exists"
        with pytest.raises(htsched.Conflict):
            client.create_session(id=sid, put=False)
    finally:
        s.delete()
        other.delete()


def test_against_the_server_a_bad_id_or_config_in_a_put_names_the_field(client):
    with pytest.raises(htsched.BadRequest) as info:
        client.create_session(id="not a valid id")
    assert info.value.code == "invalid_config" and info.value.field == "id"
    sid = _fresh_id("bad")
    with pytest.raises(htsched.BadRequest) as info:
        client.create_session(config={"w1": 20, "w2": 45, "h": 10}, id=sid)
    assert (info.value.field or "").endswith("w2")
    with pytest.raises(htsched.NotFound):
        client.get_session(sid)
