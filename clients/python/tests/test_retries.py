"""The retry policy, against fake servers that count requests."""

from __future__ import annotations

import socket
import time

import pytest

import htsched
from htsched._http import parse_retry_after

OK = {"accepted": 1, "step": 1, "ticks": 0, "updates": 0, "holds": 0, "schedule": {}}
BUSY = {"error": {"code": "shutting_down", "message": "busy"}}
BAD = {"error": {"code": "invalid_input", "message": "bad r", "field": "r[0]"}}


def batch(session: htsched.Session):
    return session.post_transitions(s=[0], a=[0], r=[0.0], s_next=[0])


def recording_client(url: str, **kwargs) -> "tuple[htsched.Client, list]":
    kwargs.setdefault("retries", 3)
    kwargs.setdefault("backoff", 0.01)
    c = htsched.Client(url, timeout=5.0, **kwargs)
    pauses: list = []
    c._transport._sleep = pauses.append
    return c, pauses


def test_503_twice_then_200_is_one_success(fake_server):
    srv = fake_server([(503, {}, BUSY), (503, {}, BUSY), (200, {}, OK)])
    c, pauses = recording_client(srv.url)
    assert batch(c.session("x"))["accepted"] == 1
    assert len(srv.requests) == 3
    assert len(pauses) == 2 and pauses[1] > pauses[0]  # exponential back-off
    # the same body both times: a refused-whole batch is resent as it was
    assert len({r[3] for r in srv.requests}) == 1


def test_retry_after_is_honoured(fake_server):
    srv = fake_server([(429, {"Retry-After": "0.5"}, BUSY), (200, {}, OK)])
    c, pauses = recording_client(srv.url)
    batch(c.session("x"))
    assert pauses == [0.5]


def test_429_after_the_retries_raises_rate_limited(fake_server):
    srv = fake_server([(429, {"Retry-After": "0"}, {"error": {"code": "queue_full", "message": "full", "field": "certify.queue_capacity"}})])
    c, pauses = recording_client(srv.url, retries=2)
    with pytest.raises(htsched.RateLimited) as info:
        c.submit_certificate({"gamma": 0.9})
    assert len(srv.requests) == 3 and pauses == [0.0, 0.0]
    e = info.value
    assert e.status == 429 and e.code == "queue_full" and e.field == "certify.queue_capacity"
    assert e.retry_after == 0.0


def test_a_503_after_the_retries_raises_service_unavailable(fake_server):
    srv = fake_server([(503, {}, BUSY)])
    c, _ = recording_client(srv.url, retries=1)
    with pytest.raises(htsched.ServiceUnavailable) as info:
        c.healthz()
    assert len(srv.requests) == 2 and info.value.code == "shutting_down"


def test_a_422_is_sent_exactly_once(fake_server):
    srv = fake_server([(422, {}, BAD)])
    c, pauses = recording_client(srv.url)
    with pytest.raises(htsched.Unprocessable) as info:
        batch(c.session("x"))
    assert len(srv.requests) == 1 and pauses == []
    assert info.value.field == "r[0]" and info.value.code == "invalid_input"


@pytest.mark.parametrize(
    "status, cls",
    [
        (400, htsched.BadRequest),
        (404, htsched.NotFound),
        (409, htsched.Conflict),
        (413, htsched.PayloadTooLarge),
        (415, htsched.UnsupportedMediaType),
        (500, htsched.ServerError),
        (502, htsched.ServerError),
        (418, htsched.HtschedError),
    ],
)
def test_every_other_refusal_is_raised_at_once_with_its_type(fake_server, status, cls):
    body = {"error": {"code": f"code_{status}", "message": f"m{status}", "field": "f"}}
    srv = fake_server([(status, {}, body)])
    c, pauses = recording_client(srv.url)
    with pytest.raises(cls) as info:
        c.get_session("x")
    assert type(info.value) is cls
    assert len(srv.requests) == 1 and pauses == []
    e = info.value
    assert (e.status, e.code, e.message, e.field, e.body) == (status, f"code_{status}", f"m{status}", "f", body)


def test_a_non_json_error_body_still_raises_its_type(fake_server):
    srv = fake_server([(502, {}, b"<html>bad gateway</html>")])
    c, _ = recording_client(srv.url)
    with pytest.raises(htsched.ServerError) as info:
        c.healthz()
    assert info.value.code is None and "bad gateway" in info.value.message


def test_a_batch_is_not_resent_after_the_connection_dropped_post_send(drop_server):
    c, pauses = recording_client(drop_server.url)
    with pytest.raises(htsched.ConnectionFailed) as info:
        batch(c.session("x"))
    assert len(drop_server.requests) == 1 and pauses == []
    e = info.value
    assert e.sent is True and e.status is None
    assert "may or may not" in str(e)
    assert drop_server.requests[0].startswith(b"POST /v1/sessions/x/transitions")
    with pytest.raises(htsched.ConnectionFailed):
        c.session("x").post_q_snapshot([[1.0, 0.0]])
    assert len(drop_server.requests) == 2


def test_a_get_is_retried_after_a_drop(drop_server):
    c, pauses = recording_client(drop_server.url, retries=2)
    with pytest.raises(htsched.ConnectionFailed) as info:
        c.get_session("x")
    assert len(drop_server.requests) == 3 and len(pauses) == 2
    assert info.value.sent is True


def test_connection_refused_is_retried_then_raised():
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there now
    c, pauses = recording_client(f"http://127.0.0.1:{port}", retries=2)
    with pytest.raises(htsched.ConnectionFailed) as info:
        batch(c.session("x"))  # even a batch: nothing was sent
    assert len(pauses) == 2 and info.value.sent is False
    assert isinstance(info.value.cause, ConnectionRefusedError)


def test_a_stream_is_not_resent_after_a_drop(drop_server):
    c, pauses = recording_client(drop_server.url)
    with pytest.raises(htsched.ConnectionFailed):
        c.session("x").stream_transitions([{"s": 0, "a": 0, "r": 0.0, "s_next": 0}])
    time.sleep(0.05)
    assert len(drop_server.requests) <= 1 and pauses == []


def test_keep_alive_reuses_one_connection(fake_server):
    srv = fake_server([(200, {}, {"status": "ok"})])
    c, _ = recording_client(srv.url)
    for _ in range(5):
        c.healthz()
    assert len(srv.requests) == 5 and len(set(srv.peers)) == 1
    assert len(c._transport._idle) == 1


def test_an_expired_idle_connection_is_not_reused(fake_server):
    srv = fake_server([(200, {}, {"status": "ok"})])
    c = htsched.Client(srv.url, keepalive_expiry=0.0)
    c.healthz()
    time.sleep(0.01)
    c.healthz()
    assert len(set(srv.peers)) == 2


def test_a_connection_is_not_reused_after_an_error_answer(fake_server):
    srv = fake_server([(404, {}, {"error": {"code": "not_found", "message": "x"}}), (200, {}, OK)])
    c, _ = recording_client(srv.url)
    with pytest.raises(htsched.NotFound):
        batch(c.session("x"))
    batch(c.session("x"))
    assert len(set(srv.peers)) == 2


def test_a_connection_closed_while_idle_is_replaced_not_failed(server):
    # The real server: close the pooled socket's peer side by restarting nothing; instead shut
    # the pooled connection's socket for reading, which makes it look dropped to the pool check.
    c = htsched.Client(server.url, retries=0)
    c.healthz()
    ((conn, _),) = c._transport._idle
    conn.sock.shutdown(socket.SHUT_RDWR)
    s = c.create_session()  # a POST, not retryable after sending: must use a fresh connection
    s.delete()


def test_retry_after_parsing():
    assert parse_retry_after("3") == 3.0
    assert parse_retry_after(None) is None
    assert parse_retry_after("soon") is None
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT") == 0.0
