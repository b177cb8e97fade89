"""Protobuf ingest bodies: the same stream sent through the protobuf path and through the JSON
path to two sessions of the real server gives the same schedule and a bit-identical history."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import htsched
from htsched import _protobuf
from htsched.server import find_repo_root

pytestmark = pytest.mark.skipif(
    not _protobuf.available(), reason="the `protobuf` package is not installed"
)


def _stream(client: htsched.Client, config, seed: int):
    session = client.create_session(config=config)
    rng = np.random.default_rng(seed)
    answers = []
    for i in range(12):
        n = 97
        batch = dict(
            s=rng.integers(0, 6, n),
            a=rng.integers(0, 3, n),
            r=rng.normal(size=n) + i * 0.05,
            s_next=rng.integers(0, 6, n),
        )
        if i % 3 == 0:
            batch["snapshot"] = {"q": rng.normal(size=(4, 3)), "weights": [1.0, 2.0, 0.5, 1.0]}
        answers.append(session.post_transitions(**batch))
        if i % 4 == 3:
            answers.append(session.post_q_snapshot(candidates=[[0.5, 0.2, 0.1], [0.3, 0.4]]))
    # An empty column cannot be protobuf (it reads as absent): sent as JSON, the same 422.
    with pytest.raises(htsched.Unprocessable) as refused:
        session.post_transitions(s=[], a=[0], r=[1.0], s_next=[0])
    return session, answers, refused.value


def test_protobuf_and_json_paths_give_the_same_schedule_and_history(server):
    config = {"w1": 60, "w2": 60, "h": 30, "min_samples": 2, "seed": 3}
    as_pb = htsched.Client(server.url, wire="protobuf")
    as_json = htsched.Client(server.url, wire="json")
    assert as_pb.wire == "protobuf" and as_json.wire == "json"
    pb_session, pb_answers, pb_error = _stream(as_pb, config, seed=5)
    json_session, json_answers, json_error = _stream(as_json, config, seed=5)
    assert pb_answers == json_answers
    assert (pb_error.field, str(pb_error)) == (json_error.field, str(json_error))
    pb_history = as_pb._transport.request("GET", f"/v1/sessions/{pb_session.id}/history").data
    json_history = as_json._transport.request(
        "GET", f"/v1/sessions/{json_session.id}/history"
    ).data
    # Byte for byte, once the session ids (which differ) are taken out.
    strip = lambda body: body.replace(pb_session.id.encode(), b"ID").replace(
        json_session.id.encode(), b"ID"
    )
    assert len(pb_history) > 1000
    assert strip(pb_history) == strip(json_history)
    assert pb_session.schedule() == json_session.schedule()
    pb_session.delete()
    json_session.delete()


def test_the_client_messages_match_the_proto_file():
    root = find_repo_root()
    if root is None:
        pytest.skip("not in the repository")
    text = Path(root, "proto", "htsched.proto").read_text()
    for name, fields in _protobuf.FIELDS.items():
        body = re.search(r"message %s \{(.*?)\}" % name, text, re.S).group(1)
        declared = {
            m.group(2): int(m.group(3))
            for m in re.finditer(r"^\s*(optional |repeated )?\w+ (\w+) = (\d+);", body, re.M)
        }
        for field_name, number, *_ in fields:
            assert declared.get(field_name) == number, (name, field_name)


def test_auto_uses_protobuf_when_available_and_json_can_be_forced(server, monkeypatch):
    assert htsched.Client(server.url, wire="auto").wire == "protobuf"
    monkeypatch.setenv("HTSCHED_WIRE", "json")
    assert htsched.Client(server.url).wire == "json"
    with pytest.raises(ValueError):
        htsched.Client(server.url, wire="xml")
